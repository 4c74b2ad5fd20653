"""Where a `TrainConfig` becomes parts: the learner with its storage, the shield, the planner,
and the tables that name them.

``LEARNERS[name].build(config, env) -> (learner, storage)`` builds a
`dmps_jax.agents.learner.Learner` and the `Storage` it keeps its experience in (the trainer
receives both; it never builds a buffer itself). ``SHIELDS[name].build(config, planner, slots)``
builds a shield of the `dmps_jax.shield.protocol` contract (``planner``: the config's planner
for a shield registered with ``plans=True``, else None), ``PLANNERS[name](config)`` a planner.
`make_env`, `make_learner`, `make_shield`, `make_planner` and `make_actor_check` are what the
trainer and evaluation call.

A part written outside the package joins with `register_learner`, `register_shield` or
`register_planner` (also ``dmps_jax.register_*``), typically at the import of the user's module;
``python -m experiments.run --plugin MODULE`` imports it first (`load_plugins`), and a run folder
records the plugins it trained with, so that resume, evaluation and the report import them again
(`dmps_jax.train.runner.config_from_run`). Registered names are valid config values at once:
``--method mylearner+myshield`` (`docs/trainer_contract.md`, "Adding a part").
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
from typing import Callable

from dmps_jax.agents.buffer import ReplayStorage
from dmps_jax.agents.noise import ExplorationNoise
from dmps_jax.agents.td3 import TD3, TD3Learner
from dmps_jax.shield import protocol


def env_with_options(config, env):
    """``env`` with the config's env options: the elapsed time observed
    (`dmps_jax.envs.time_observation`) when ``config.time_observation``; ``ValueError`` for an
    env without an episode time limit (no ``max_steps`` in its default params)."""
    if not config.time_observation:
        return env
    try:
        params = env.default_params()
    except NotImplementedError:     # e.g. a `dmps_jax.envs.system.System`: params are yours
        params = None
    if not hasattr(params, "max_steps"):
        raise ValueError(f"time_observation: {type(env).__name__} has no episode time limit "
                         "(no max_steps in its params)")
    from dmps_jax.envs.time_observation import with_time_observation
    return with_time_observation(env)


def make_env(config):
    """``(env, default_params)`` of the registry's benchmark ``config.env`` with the config's
    env options (`env_with_options`): what the trainer and a run's evaluation use."""
    from dmps_jax.envs.registry import make
    env, params = make(config.env)
    return env_with_options(config, env), params


def build_td3(config, env):
    """TD3 with a replay buffer of ``buffer_size`` transitions; the unsafe-step penalty only
    when unshielded (the paper's TD3 baseline), the trigger penalty only matters when shielded."""
    td3 = TD3(obs_dim=env.obs_dim, action_dim=env.action_dim, hidden=tuple(config.hidden),
              actor_lr=config.actor_lr, critic_lr=config.critic_lr, gamma=config.gamma,
              tau=config.tau, policy_delay=config.policy_delay,
              target_noise=config.target_noise, target_noise_clip=config.target_noise_clip,
              target_max=td3_target_max(config, env))
    noise = ExplorationNoise(config.exploration, config.exploration_sigma, config.ou_theta,
                             config.ou_dt)
    learner = TD3Learner(
        td3=td3, noise=noise, batch_size=config.batch_size, update_every=config.update_every,
        warmup_steps=config.warmup_steps, trigger_penalty=config.trigger_penalty,
        unsafe_penalty=config.td3_unsafe_penalty if config.shield == "none" else None,
        bootstrap_timeouts=config.bootstrap_timeouts)
    return learner, ReplayStorage(config.buffer_size)


def td3_target_max(config, env):
    """The TD-target clip of ``td3_clip_targets`` (None when off): the task's return bound
    (`dmps_jax.train.health.return_bound` with the env's default params); ``ValueError`` for a
    task without one (the config checks it for the registry's envs)."""
    if not config.td3_clip_targets:
        return None
    from dmps_jax.train.health import return_bound
    bound = return_bound(env, env.default_params())
    if bound is None:
        raise ValueError(f"td3_clip_targets: no return bound is derived for {env.name} "
                         "(dmps_jax.train.health)")
    return float(bound)


def build_on_policy(config, env):
    """PPO (``ppo``), PPO-Lagrangian (``ppo-lag``) or CPO (``cpo``) on ``num_envs`` envs per
    seed with a rollout of ``update_every`` steps; hyper-parameters the config leaves at None
    are the learner's own defaults. PPO's actor learning rate decays linearly to 0 over the
    run's updates (OmniSafe's ``linear_lr_decay``)."""
    import dataclasses

    from dmps_jax.agents.cpo import CPO
    from dmps_jax.agents.on_policy import OnPolicyLearner, OnPolicyParams
    from dmps_jax.agents.ppo import PPO
    from dmps_jax.hyperparams import targets

    cls = CPO if config.learner == "cpo" else PPO
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for field, name in targets(OnPolicyParams).items():
        value = getattr(config, field)
        if value is None:
            continue
        if name not in names:
            raise ValueError(f"{field}: {config.learner} has no {name}")
        kwargs[name] = value
    if cls is PPO:
        kwargs.update(lagrangian=config.learner == "ppo-lag",
                      total_updates=config.total_steps // config.update_every)
    algo = cls(obs_dim=env.obs_dim, action_dim=env.action_dim, hidden=tuple(config.hidden),
               gamma=config.gamma, **kwargs)
    learner = OnPolicyLearner(algo=algo, num_envs=config.num_envs,
                              num_steps=config.update_every, warmup_steps=config.warmup_steps)
    return learner, learner.storage()


@dataclasses.dataclass(frozen=True)
class LearnerEntry:
    """``build(config, env) -> (learner, storage)``; ``on_policy``: the learner runs
    ``num_envs`` envs per seed with no warm-up and takes the on-policy profile schedule."""
    build: Callable
    on_policy: bool = False


@dataclasses.dataclass(frozen=True)
class ShieldEntry:
    """``build(config, planner, slots) -> shield``; ``plans``: the shield uses a planner (it
    gets the config's, `make_planner`, and its planner slots)."""
    build: Callable
    plans: bool = False


def _builtin_shield(name: str) -> Callable:
    def build(config, planner, slots):
        return protocol.make_shield(name, planner, slots, config.continuous,
                                    shield_disturbance(config))
    return build


def build_shooting(config):
    from dmps_jax.shield.planners.shooting import ShootingPlanner
    return ShootingPlanner(horizon=config.planner_horizon,
                           num_candidates=config.planner_candidates,
                           num_iters=config.planner_iters, gamma=config.gamma)


def build_mcts(config):
    from dmps_jax.shield.planners.mcts import MCTSPlanner
    return MCTSPlanner(branch_factor=config.planner_candidates, num_iters=config.planner_iters,
                       path_len=config.planner_horizon, gamma=config.gamma)


LEARNERS: dict[str, LearnerEntry] = {
    "td3": LearnerEntry(build_td3),
    "ppo": LearnerEntry(build_on_policy, on_policy=True),
    "ppo-lag": LearnerEntry(build_on_policy, on_policy=True),
    "cpo": LearnerEntry(build_on_policy, on_policy=True),
}
SHIELDS: dict[str, ShieldEntry] = {
    "none": ShieldEntry(_builtin_shield("none")),
    "mps": ShieldEntry(_builtin_shield("mps")),
    "dmps": ShieldEntry(_builtin_shield("dmps"), plans=True),
}
PLANNERS: dict[str, Callable] = {"shooting": build_shooting, "mcts": build_mcts}
BUILTIN = {"learner": tuple(LEARNERS), "shield": tuple(SHIELDS), "planner": tuple(PLANNERS)}
#: the plugin modules imported by `load_plugins`, in order
PLUGINS: list[str] = []


def _register(table: dict, kind: str, name: str, entry, build: Callable) -> None:
    if not isinstance(name, str) or not name or name != name.strip().lower() or "+" in name:
        raise ValueError(f"register_{kind}: the name must be a non-empty lower-case string "
                         f"without '+', got {name!r}")
    if not callable(build):
        raise TypeError(f"register_{kind}({name!r}): build must be callable, got "
                        f"{type(build).__name__}")
    if name in BUILTIN[kind]:
        raise ValueError(f"register_{kind}: {name!r} is a built-in {kind}")
    old = table.get(name)
    old_build = getattr(old, "build", old)
    # the same module imported again (e.g. under another name) registers the same part again
    if old is not None and getattr(old_build, "__qualname__", None) != build.__qualname__:
        raise ValueError(f"register_{kind}: a {kind} called {name!r} is already registered "
                         f"({old_build.__module__}.{old_build.__qualname__})")
    table[name] = entry


def register_learner(name: str, build: Callable, *, on_policy: bool = False) -> None:
    """Make ``name`` a learner: ``build(config, env) -> (learner, storage)`` (a
    `dmps_jax.agents.learner.Learner` and its `Storage`). ``on_policy``: see `LearnerEntry`."""
    _register(LEARNERS, "learner", name, LearnerEntry(build, bool(on_policy)), build)


def register_shield(name: str, build: Callable, *, plans: bool = False) -> None:
    """Make ``name`` a shield: ``build(config, planner, slots) -> shield`` (the
    `dmps_jax.shield.protocol` contract: ``__call__``, ``batch``, ``initial_certificate``, a
    ``name`` and ``plans``; subclass `protocol.Shield` for the batch and certificate defaults).
    ``plans``: see `ShieldEntry`."""
    _register(SHIELDS, "shield", name, ShieldEntry(build, bool(plans)), build)


def register_planner(name: str, build: Callable) -> None:
    """Make ``name`` a planner (``--planner name``): ``build(config) -> planner`` (the
    `dmps_jax.shield.planners.types` contract)."""
    _register(PLANNERS, "planner", name, build, build)


def load_plugins(modules) -> list[str]:
    """Import each module of ``modules`` (dotted names on ``sys.path``), which registers its
    parts; `PLUGINS` remembers them. ``ValueError`` (one line) for a module that cannot be
    imported. Returns `PLUGINS`."""
    for name in modules or ():
        try:
            importlib.import_module(name)
        except Exception as e:   # an ImportError, or the plugin's own error at import
            raise ValueError(f"plugin {name}: cannot import it ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''})") from None
        if name not in PLUGINS:
            PLUGINS.append(name)
    return PLUGINS


def plugin_modules(config) -> list[str]:
    """The modules that define ``config``'s registered (not built-in) learner, shield and
    planner: what a run folder records (``run.json``'s ``plugins``) so that another process can
    import them again (`load_plugins`). A part defined in ``__main__`` (a script, a notebook)
    cannot be re-imported and is left out: that process must register it again."""
    used = [("learner", LEARNERS, config.learner), ("shield", SHIELDS, config.shield)]
    if config.shield in SHIELDS and SHIELDS[config.shield].plans:
        used.append(("planner", PLANNERS, config.planner))
    out = []
    for kind, table, name in used:
        if name in BUILTIN[kind] or name not in table:
            continue
        module = getattr(getattr(table[name], "build", table[name]), "__module__", None)
        if module and module != "__main__" and module not in out:
            out.append(module)
    return out


def is_on_policy(learner: str) -> bool:
    """Whether ``learner`` (a registered name) is on-policy (`LearnerEntry.on_policy`)."""
    return LEARNERS[learner].on_policy if learner in LEARNERS else False


def make_learner(config, env):
    """``(learner, storage)`` for ``config.learner``."""
    if config.learner not in LEARNERS:
        raise ValueError(f"learner must be one of {', '.join(LEARNERS)}, got {config.learner!r}")
    return LEARNERS[config.learner].build(config, env)


def make_planner(config):
    """The planner a config describes for its shield (None unless the shield plans)."""
    if not SHIELDS[config.shield].plans:
        return None
    return _planner_of(config)


def _planner_of(config):
    """The planner of ``config``'s planner fields, whatever its shield."""
    return PLANNERS[config.planner](config)


def make_actor_check(config):
    """The check the trainer also runs on the deterministic actor's action when
    ``config.trigger_penalty_on == "proposal+actor"`` (the MPS shield with the config's
    continuous-time and disturbance settings, whose trigger flag is all that is read); None
    otherwise."""
    if config.trigger_penalty_on != "proposal+actor":
        return None
    return protocol.make_shield("mps", None, None, config.continuous,
                                shield_disturbance(config))


def make_true_system(config):
    """The mismatched true system the trainer steps (``config.true_system``, a preset of
    `dmps_jax.envs.mismatch.PRESETS`), or None: the env's model executes."""
    if not config.true_system:
        return None
    from dmps_jax.envs.mismatch import make_true
    return make_true(config.true_system)[0]


def make_monitor(config, env, params):
    """The online re-calibration of ``config.recalibrate`` (`dmps_jax.shield.monitor.Monitor`
    in ``"widen"`` mode, ``factor = config.calibrate_factor``, ``w_max`` the env's
    `brake_limit`), or None."""
    if not config.recalibrate:
        return None
    from dmps_jax.shield.monitor import Monitor, brake_limit
    return Monitor(env, mode="widen", factor=float(config.calibrate_factor),
                   w_max=tuple(float(w) for w in brake_limit(env, params)))


def calibration(config):
    """The `dmps_jax.shield.calibrate.Calibration` of a run with ``config.calibrate > 0``:
    residuals of ``config.calibrate`` transitions of the true system (random proposals through
    the nominal MPS shield, `collect_transitions` with ``PRNGKey(0)``, runs of the env's time
    limit), ``method="max"``, ``factor=config.calibrate_factor``; None without calibration.
    Deterministic in the config (computed once per process and setting)."""
    if not config.calibrate:
        return None
    return _calibrate(config.true_system, int(config.calibrate), float(config.calibrate_factor))


@functools.lru_cache(maxsize=None)
def _calibrate(preset: str, transitions: int, factor: float):
    import jax

    from dmps_jax.envs.mismatch import make_true
    from dmps_jax.shield.calibrate import calibrate, collect_transitions, residuals
    true, env, params = make_true(preset)
    steps = int(params.max_steps)
    batch = -(-transitions // steps)
    data = collect_transitions(true, params, jax.random.PRNGKey(0), batch, steps)
    data = jax.tree_util.tree_map(lambda x: x[:transitions], data)
    return calibrate(residuals(env, params, *data), "max", factor)


def shield_disturbance(config):
    """The box the config's mps / dmps shields certify against: the calibrated ``W`` (a tuple
    of float32 values, `calibration`), else ``config.disturbance`` (None when 0: the
    deterministic model; with ``recalibrate`` 0.0, a robust box to widen; the trainer's
    `make_monitor` carries it from there)."""
    cal = calibration(config)
    if cal is not None:
        return tuple(float(w) for w in cal.W)
    if config.recalibrate:
        return float(config.disturbance)
    return config.disturbance or None


def make_shield(config, shield: str | None = None, planner=None):
    """The training and evaluation shield of ``config`` with all its options: its planner for
    a planning shield, the planner slots, continuous time and the disturbance. ``shield`` (a
    name) replaces ``config.shield`` and nothing else: the certification options stay (the
    ``none`` shield has none), a planning shield gets the config's planner (and its slots only
    if the config's own shield plans). ``planner`` replaces the planner. E.g. a robust dmps run
    evaluated with ``shield="mps"`` gets the robust MPS shield, not the plain one."""
    name = config.shield if shield is None else shield
    if name not in SHIELDS:
        raise ValueError(f"shield must be one of {', '.join(SHIELDS)}, got {name!r}")
    entry = SHIELDS[name]
    if entry.plans and planner is None:
        planner = _planner_of(config)
    slots = (config.planner_slots or None) if SHIELDS[config.shield].plans else None
    return entry.build(config, planner if entry.plans else None, slots)
