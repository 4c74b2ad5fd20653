"""Typed training configuration: `TrainConfig`, with `paper` and `quick` profiles per benchmark.

``make_config(env, method="dmps", profile="quick", **overrides) -> TrainConfig`` resolves the env
name through the registry (canonical id or alias; unknown names raise the registry's
``ValueError``), fills the profile's defaults for that benchmark, applies ``overrides`` and
validates everything, raising ``ValueError`` naming the field, before anything is compiled.

`TrainConfig` is flat, composed of the sections the parts declare in their own modules
(`SECTION_CLASSES`, `dmps_jax.hyperparams`): each field's type, default (the ``quick``
profile's), help, range and ``paper`` value are declared once, there; ``docs/trainer_contract.md``
lists them.

Profiles
- ``paper``: the reference implementation's settings (``docs/benchmarks.md``): training
  steps, evaluation period, TD3 unsafe penalty and exploration noise per benchmark; warm-up
  25,000 steps of uniform random actions, 250 updates every 250 steps, batch 256, buffer 1e6,
  MLPs 256-256, Adam 3e-4, gamma 0.99, tau 0.005, policy delay 2, target noise 0.2 clipped at 0.5,
  10 evaluation episodes; trigger penalty -0.1 (-1 for mount-car).
- ``quick``: a one-to-two-minute CPU run for smoke tests and tutorials: MLPs 64-64, 30,000 steps,
  warm-up 5,000, buffer 1e5, chunks of 2,500 steps, evaluation every 5,000 steps (the first at
  the end of warm-up: the untrained actor through the shield, a baseline), the same penalties
  and noise as ``paper``, a smaller shooting planner (64 candidates x 2 iterations, H = 5)
  (what it reaches: ``tests/test_train_loop.py::test_dmps_quick_single_gate_point_improves``).
- on-policy learners (ppo, ppo-lag, cpo) take the profile's benchmark but their own schedule
  (`_on_policy_schedule`), 16 envs per seed, where one trainer step is 16 env steps: paper:
  the TD3 family's env steps exactly (``total_steps`` = that budget / 16), rollouts of 125
  steps (2,000 env steps per update), an evaluation every TD3 evaluation period; quick:
  rollouts of 128 steps, 81,920 env steps. Hyper-parameters: OmniSafe's (``docs/learners.md``),
  cost limit 1 per episode.

``chunk_steps`` (how many env steps one ``run_chunk`` call advances) must be a multiple of
``update_every`` and divide ``eval_every`` and ``total_steps``; checkpoints can only be taken at
chunk boundaries. ``seed_mode`` picks how seeds are batched: ``"map"`` (``lax.map``, faster on CPU
for 256-256 networks) or ``"vmap"`` (faster on accelerators); the default depends on the backend
at ``make_config`` time.

`make_custom_config(label, ...)` builds a validated config for an env that is not in the registry
(pass the env object to ``make_train(config, env=..., env_params=...)``).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

from dmps_jax.train.registry import LEARNERS, PLANNERS, SHIELDS, is_on_policy, td3_target_max

from dmps_jax.agents.learner import SharedLearnerParams
from dmps_jax.agents.on_policy import OnPolicyParams
from dmps_jax.agents.td3 import TD3Params
from dmps_jax.envs.mismatch import ModelErrorParams
from dmps_jax.hyperparams import check_ranges, fields_of, help_of, paper_values, param
from dmps_jax.shield.planners.types import PlannerParams
from dmps_jax.shield.protocol import ShieldParams

#: the paper's method names, as presets of (learner, shield); the valid learner, shield and
#: planner names are those of `dmps_jax.train.registry` (the built-in ones and any registered)
METHODS = {"td3": ("td3", "none"), "mps": ("td3", "mps"), "dmps": ("td3", "dmps"),
           "ppo-lag": ("ppo-lag", "none"), "cpo": ("cpo", "none")}
PROFILES = ("paper", "quick")
SEED_MODES = ("vmap", "map")


@dataclasses.dataclass(frozen=True)
class RunParams:
    """What runs: the benchmark, the learner, the shield, the profile, the seed batching."""

    TITLE: ClassVar[str] = "run"
    env: str = dataclasses.field(metadata={
        "help": "benchmark id (canonical id or reference class name)"})
    learner: str = param("td3", "the learning algorithm: td3, ppo, ppo-lag, cpo or a "
                         "registered one")
    shield: str = param("dmps", "none (unshielded), mps (backup shield) or dmps (planner "
                        "shield)")
    profile: str = param("quick", "paper (reference settings) or quick (few-minute CPU run)",
                         choices=PROFILES)
    seed_mode: str = param("map", "how seeds are batched: map (lax.map, CPU) or vmap "
                           "(accelerators)", choices=SEED_MODES)
    time_observation: bool = param(False, "append the episode's elapsed time (2 steps / "
                                   "max_steps - 1) to the observation "
                                   "(dmps_jax.envs.time_observation; not the reference's)")


@dataclasses.dataclass(frozen=True)
class ScheduleParams:
    """The trainer's schedule (module docstring: chunks, updates, warm-up)."""

    TITLE: ClassVar[str] = "schedule"
    total_steps: int = param(30_000, "environment steps per seed (a multiple of chunk_steps)",
                             ge=1)
    warmup_steps: int = param(5_000, "initial steps with uniform random actions (still "
                              "shielded); no updates before", ge=0, paper=25_000)
    update_every: int = param(250, "env steps between update phases; each phase runs "
                              "update_every TD3 updates", ge=1)
    chunk_steps: int = param(2_500, "env steps per run_chunk call (multiple of update_every "
                             "dividing eval_every)", ge=1)
    num_envs: int = param(1, "envs per seed (on-policy learners; td3 runs 1); one step = "
                          "num_envs env steps", ge=1)


@dataclasses.dataclass(frozen=True)
class EvalParams:
    """The periodic deterministic evaluation through the shield."""

    TITLE: ClassVar[str] = "evaluation"
    eval_every: int = param(5_000, "env steps between evaluations (from the end of warm-up; "
                            "also after the last)", ge=1)
    eval_episodes: int = param(10, "deterministic evaluation episodes per evaluation", ge=1)


#: the config's sections, in the order of `TrainConfig`'s fields: each part declares its own
#: hyper-parameters (`dmps_jax.hyperparams`) in its own module
SECTION_CLASSES = (RunParams, ScheduleParams, SharedLearnerParams, TD3Params, OnPolicyParams,
                   ShieldParams, PlannerParams, ModelErrorParams, EvalParams)


@dataclasses.dataclass(frozen=True)
class TrainConfig(*reversed(SECTION_CLASSES)):
    """Every hyper-parameter of a run, one flat frozen dataclass composed of the parts'
    sections (`SECTION_CLASSES`; a field's type, default, help, range and paper value are
    declared once, in its section). Values are coerced to the declared type and validated on
    construction (``ValueError`` naming the field)."""

    def __post_init__(self):
        # normalise types first (frozen: go through object.__setattr__), then check values
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            object.__setattr__(self, f.name, _coerce(f.name, value))
        _validate(self)

    # ---- serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict, check_env: bool = True) -> "TrainConfig":
        """Inverse of `to_dict` (validated; the env name is resolved through the registry
        unless ``check_env=False``)."""
        if not isinstance(d, dict):
            raise ValueError(f"TrainConfig.from_dict needs a dict, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)} | {"method"}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s): {', '.join(unknown)}")
        if "env" not in d:
            raise ValueError("env: missing")
        d = dict(d)
        if "method" in d:        # a config written before learner and shield were separate
            learner, shield = resolve_method(d.pop("method"))
            d.setdefault("learner", learner)
            d.setdefault("shield", shield)
        if check_env:
            d["env"] = _canonical_env(d["env"])
        return cls(**d)

    @staticmethod
    def field_help() -> dict:
        """``{field: help line}`` (the sections' declarations)."""
        return help_of(TrainConfig)

    @property
    def method(self) -> str:
        """The paper's name of this (learner, shield) pair when it has one (td3, mps, dmps),
        else ``"<learner>+<shield>"``."""
        return method_name(self.learner, self.shield)

    @property
    def num_chunks(self) -> int:
        return self.total_steps // self.chunk_steps


#: the config's sections: title -> its fields (the CLI groups its options so; every field is in
#: exactly one section)
SECTIONS = {cls.TITLE: tuple(f.name for f in fields_of(cls)) for cls in SECTION_CLASSES}


# ------------------------------------------------------------------------------ validation
def _coerce_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    if isinstance(value, float) and (not math.isfinite(value) or value != int(value)):
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    return int(value)


def _coerce_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    return value


def _coerce_str(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name}: expected a string, got {value!r}")
    return value if name == "env" else value.strip().lower()


def _coerce_sizes(name: str, value: Any) -> tuple:
    if isinstance(value, str):
        value = [v for v in value.replace(" ", "").split(",") if v]
    try:
        return tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a sequence of positive ints, got {value!r}")


def _optional(coerce):
    return lambda name, value: None if value is None else coerce(name, value)


#: the coercion of each declared type (`TrainConfig`'s annotations); bools are checked, not
#: coerced (`_validate_safety_options`)
_COERCE = {"int": _coerce_int, "float": _coerce_float, "str": _coerce_str,
           "tuple": _coerce_sizes, "int | None": _optional(_coerce_int),
           "float | None": _optional(_coerce_float)}
_TYPES = {f.name: f.type for f in dataclasses.fields(TrainConfig)}


def _coerce(name: str, value: Any) -> Any:
    coerce = _COERCE.get(_TYPES[name])
    return value if coerce is None else coerce(name, value)


def _validate(c: TrainConfig) -> None:
    """The declared ranges and choices (`dmps_jax.hyperparams.check_ranges`), then what relates
    fields or parts: the registry's names, the learner's schedule, the planner's sizes, the
    chunking, the certification options."""
    def choice(name, options):
        if getattr(c, name) not in options:
            raise ValueError(f"{name}: must be one of {', '.join(options)}; got "
                             f"{getattr(c, name)!r}")

    def positive(name, minimum=1):
        if getattr(c, name) < minimum:
            raise ValueError(f"{name}: must be >= {minimum}, got {getattr(c, name)}")

    if not c.env:
        raise ValueError("env: must be a non-empty name")
    choice("learner", LEARNERS)
    choice("shield", SHIELDS)
    choice("planner", PLANNERS)
    check_ranges(c)
    if c.trigger_penalty_on != "proposal" and (c.learner != "td3" or c.shield == "none"):
        raise ValueError(f"trigger_penalty_on: {c.trigger_penalty_on!r} needs learner td3 with "
                         f"shield mps or dmps, got {c.learner}+{c.shield}")
    if c.planner_slots and (not SHIELDS[c.shield].plans or c.num_envs < 2):
        raise ValueError(f"planner_slots: needs a planning shield (dmps) and num_envs > 1, "
                         f"got shield "
                         f"{c.shield!r} and num_envs {c.num_envs}")
    if is_on_policy(c.learner):
        if c.warmup_steps != 0:
            raise ValueError(f"warmup_steps: must be 0 for {c.learner} (on-policy), "
                             f"got {c.warmup_steps}")
    elif c.num_envs != 1:
        raise ValueError(f"num_envs: {c.learner} runs one env per seed, got {c.num_envs}")
    if c.planner == "shooting":
        positive("planner_candidates", 2)
        positive("planner_iters", 1)
    if not c.hidden or any(h < 1 for h in c.hidden):
        raise ValueError(f"hidden: expected a non-empty sequence of positive ints, got {c.hidden}")
    if c.chunk_steps % c.update_every:
        raise ValueError(f"chunk_steps: must be a multiple of update_every ({c.update_every}), "
                         f"got {c.chunk_steps}")
    if c.eval_every % c.chunk_steps:
        raise ValueError(f"chunk_steps: must divide eval_every ({c.eval_every}), "
                         f"got {c.chunk_steps}")
    if c.total_steps % c.chunk_steps:
        raise ValueError(f"total_steps: must be a multiple of chunk_steps ({c.chunk_steps}), "
                         f"got {c.total_steps}")
    if c.total_steps + c.chunk_steps >= 2 ** 31:
        raise ValueError(f"total_steps: must be < 2**31 - chunk_steps, got {c.total_steps}")
    _validate_safety_options(c)


def _validate_safety_options(c: TrainConfig) -> None:
    """The bool fields bools; ``disturbance`` not with ``continuous``, and supported by the env
    with its default params (`dmps_jax.envs.robust.disturbance_box`)."""
    for name, kind in _TYPES.items():
        if kind == "bool" and not isinstance(getattr(c, name), bool):
            raise ValueError(f"{name}: expected true/false, got {getattr(c, name)!r}")
    if c.disturbance and c.continuous:
        raise ValueError("disturbance: robust certification is sample-time only; "
                         "not with continuous=true")
    if c.disturbance:
        from dmps_jax.envs import make
        from dmps_jax.envs.robust import disturbance_box
        try:
            env, params = make(c.env)
        except ValueError:
            return          # an env outside the registry: its shield checks at trace time
        try:
            disturbance_box(env, c.disturbance, params)
        except ValueError as err:
            raise ValueError(f"disturbance: {err}") from None
    _validate_model_error(c)
    if c.td3_clip_targets:
        from dmps_jax.envs import make
        try:
            env, _ = make(c.env)
        except ValueError:
            return          # an env outside the registry: checked when the learner is built
        td3_target_max(c, env)


def _validate_model_error(c: TrainConfig) -> None:
    """``true_system`` a preset of `dmps_jax.envs.mismatch.PRESETS` for ``c.env`` without
    actuator delay; ``calibrate`` only with a true system, not with ``disturbance`` or
    ``continuous``."""
    if not c.true_system:
        if c.calibrate:
            raise ValueError("calibrate: needs a true_system to measure (docs/model_error.md)")
        if c.recalibrate:
            raise ValueError("recalibrate: needs a true_system whose residuals it watches "
                             "(docs/model_error.md)")
        return
    from dmps_jax.envs.mismatch import PRESETS
    if c.true_system not in PRESETS:
        raise ValueError(f"true_system: unknown preset {c.true_system!r}; presets: "
                         f"{', '.join(PRESETS)}")
    bench, _, factors = PRESETS[c.true_system]
    if bench != c.env:
        ours = [k for k, v in PRESETS.items() if v[0] == c.env]
        raise ValueError(f"true_system: {c.true_system} is a true {bench}, the env is {c.env} "
                         f"(presets for {c.env}: {', '.join(ours) or 'none'})")
    if factors.get("delay"):
        raise ValueError(f"true_system: {c.true_system} has actuator delay, whose held action "
                         "the trainer does not carry; its residual is also too large to "
                         "certify (docs/model_error.md)")
    if c.calibrate and (c.disturbance or c.continuous):
        raise ValueError("calibrate: the calibrated box replaces --disturbance and is "
                         "sample-time only (not with disturbance or continuous)")
    if c.recalibrate and (c.continuous or c.shield not in ("mps", "dmps")):
        raise ValueError("recalibrate: the box it widens is the robust mps / dmps shields' "
                         f"(sample-time only); not with shield={c.shield!r}"
                         + (" and continuous=true" if c.continuous else ""))


# ------------------------------------------------------------------------------ profiles
_STATIC_OU = dict(exploration="ou", exploration_sigma=0.2, ou_theta=0.15, ou_dt=0.01)
#: per-benchmark settings of the reference implementation (benchmarks.md): the ``paper``
#: profile's budget and evaluation period ``(total_steps, eval_every)`` ...
_BUDGET = {"obstacle": (410_000, 10_000), "obstacle2": (410_000, 10_000),
           "road": (110_000, 4_000), "road2d": (110_000, 4_000), "mount-car": (210_000, 10_000)}
_DYNAMIC_BUDGET = (210_000, 10_000)
#: ... and the penalties and exploration noise both profiles take
_SHAPING = {
    "obstacle": dict(td3_unsafe_penalty=-30.0, **_STATIC_OU),
    "obstacle2": dict(td3_unsafe_penalty=-30.0, **_STATIC_OU),
    "road": dict(td3_unsafe_penalty=-20.0, **_STATIC_OU),
    "road2d": dict(td3_unsafe_penalty=-20.0, **_STATIC_OU),
    "mount-car": dict(td3_unsafe_penalty=-1.0, trigger_penalty=-1.0,
                      **dict(_STATIC_OU, exploration_sigma=0.5)),
}
_DYNAMIC_SHAPING = dict(td3_unsafe_penalty=-12.0, trigger_penalty=-0.1, exploration="gaussian",
                        exploration_sigma=0.2)
#: (candidates, iters) per planner and profile
_PLANNER_DEFAULTS = {
    ("shooting", "paper"): (128, 2), ("shooting", "quick"): (64, 2),
    ("mcts", "paper"): (10, 100), ("mcts", "quick"): (10, 50),
}


def _default_chunk(total: int, eval_every: int, update_every: int, cap: int = 5_000) -> int:
    """The largest multiple of ``update_every`` <= ``cap`` dividing ``total`` and ``eval_every``
    (5,000 for the 10k-period tasks, 2,000 for road/road2d)."""
    g = math.gcd(total, eval_every)
    best = g
    for c in range(update_every, min(cap, g) + 1, update_every):
        if g % c == 0:
            best = c
    return best


def _canonical_env(name: Any) -> str:
    from dmps_jax.envs.registry import canonical_name
    if not isinstance(name, str):
        raise ValueError(f"env: expected a benchmark name, got {name!r}")
    return canonical_name(name)   # the registry's ValueError lists the valid names


def resolve_method(method: Any) -> tuple[str, str]:
    """``(learner, shield)`` of a method name: a preset (`METHODS`) or ``"<learner>+<shield>"``;
    ``ValueError`` naming the choices otherwise."""
    name = method.strip().lower() if isinstance(method, str) else method
    if name in METHODS:
        return METHODS[name]
    if isinstance(name, str) and name.count("+") == 1:
        learner, shield = name.split("+")
        if learner in LEARNERS and shield in SHIELDS:
            return learner, shield
    raise ValueError(f"method: must be one of {', '.join(METHODS)} or <learner>+<shield> "
                     f"(learners {', '.join(LEARNERS)}; shields {', '.join(SHIELDS)}); "
                     f"got {method!r}")


def method_name(learner: str, shield: str) -> str:
    """The preset name of ``(learner, shield)`` (td3, mps, dmps, ...) or ``learner+shield``."""
    for name, pair in METHODS.items():
        if pair == (learner, shield):
            return name
    return f"{learner}+{shield}"


def default_seed_mode() -> str:
    """``"map"`` on CPU (lax.map over seeds is the faster there for 256-256 nets,
    ``benchmarks/bench_train.py``), else ``"vmap"``."""
    import jax
    return "map" if jax.default_backend() == "cpu" else "vmap"


#: the on-policy paper schedule: ``_ON_POLICY_ENVS`` envs per seed, rollouts of
#: ``_ON_POLICY_ROLLOUT`` steps each (2,000 env steps per update)
_ON_POLICY_ENVS, _ON_POLICY_ROLLOUT = 16, 125


def _on_policy_schedule(budget: tuple[int, int], profile: str) -> dict:
    """The on-policy schedule (MLPs 64-64, OmniSafe's; no warm-up). ``total_steps`` and
    ``eval_every`` count trainer steps, each ``num_envs`` env steps.

    - paper: the TD3 family's budget in env steps exactly: 16 envs per seed, rollouts of 125
      steps (2,000 env steps per update, the largest size dividing every benchmark's budget
      and evaluation period), ``total_steps = bench total / 16`` (210,000 env steps: 13,125
      steps, 105 updates) and an evaluation every TD3 evaluation period (10,000 env steps;
      road, road2d 4,000). 2,000 is no multiple of PPO's 64 or CPO's 128 minibatches: each
      epoch leaves out a fresh random 16 / 80 samples (`dmps_jax.agents.ppo`).
    - quick: 16 envs, rollouts of 128 steps (2,048 env steps per update), 81,920 env steps."""
    if profile == "paper":
        n, t = _ON_POLICY_ENVS, _ON_POLICY_ROLLOUT
        total, period = budget
        if total % (n * t) or period % (n * t):
            raise ValueError(f"the on-policy paper schedule needs the budget ({total:,}) and "
                             f"evaluation period ({period:,}) in multiples of {n * t:,} env steps")
        return dict(num_envs=n, update_every=t, warmup_steps=0, total_steps=total // n,
                    eval_every=period // n, hidden=(64, 64),
                    chunk_steps=_default_chunk(total // n, period // n, t, cap=period // n))
    return dict(num_envs=16, update_every=128, warmup_steps=0, total_steps=5_120,
                eval_every=1_280, chunk_steps=1_280, hidden=(64, 64))


def profile_defaults(env: str, method: str = "dmps", profile: str = "quick",
                     planner: str = "shooting", learner: str | None = None) -> dict:
    """The profile's field values for a canonical benchmark id (before overrides);
    ``learner`` (default: the method's) picks the on-policy schedule for ppo / ppo-lag / cpo."""
    if profile not in PROFILES:
        raise ValueError(f"profile: must be one of {', '.join(PROFILES)}; got {profile!r}")
    if planner not in PLANNERS:
        raise ValueError(f"planner: must be one of {', '.join(PLANNERS)}; got {planner!r}")
    # the quick profile is the declared defaults; paper takes the declared paper values
    d = {f.name: f.default for f in dataclasses.fields(TrainConfig)
         if f.default is not dataclasses.MISSING}
    budget = _BUDGET.get(env, _DYNAMIC_BUDGET)
    if profile == "paper":
        d.update(paper_values(TrainConfig))
        d["total_steps"], d["eval_every"] = budget
        # chunks: 5k steps (2k for the 110k-step road tasks, whose eval period is 4k)
        d["chunk_steps"] = _default_chunk(d["total_steps"], d["eval_every"], d["update_every"])
    d.update(_SHAPING.get(env, _DYNAMIC_SHAPING))
    d["planner"] = planner
    # a registered planner starts from the shooting planner's sizes
    d["planner_candidates"], d["planner_iters"] = _PLANNER_DEFAULTS.get(
        (planner, profile), _PLANNER_DEFAULTS[("shooting", profile)])
    preset_learner, shield = resolve_method(method)
    learner = preset_learner if learner is None else learner
    if is_on_policy(learner):
        d.update(_on_policy_schedule(budget, profile))
    d.update(env=env, learner=learner, shield=shield, profile=profile)
    return d


def _build(env: str, method, profile, overrides: dict) -> TrainConfig:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s): {', '.join(unknown)}")
    for key in ("env", "method", "profile"):
        if key in overrides:
            raise ValueError(f"{key}: pass it positionally, not as an override")
    resolve_method(method)
    if not isinstance(profile, str) or profile.strip().lower() not in PROFILES:
        raise ValueError(f"profile: must be one of {', '.join(PROFILES)}; got {profile!r}")
    planner = overrides.get("planner", "shooting")
    planner = planner.strip().lower() if isinstance(planner, str) else planner
    learner = overrides.get("learner")
    learner = learner.strip().lower() if isinstance(learner, str) else learner
    d = profile_defaults(env, method.strip().lower(), profile.strip().lower(), planner, learner)
    d["seed_mode"] = default_seed_mode()
    d.update(overrides)
    return TrainConfig(**d)


def make_config(env: str, method: str = "dmps", profile: str = "quick",
                **overrides) -> TrainConfig:
    """A validated `TrainConfig` for benchmark ``env`` (see the module docstring)."""
    return _build(_canonical_env(env), method, profile, overrides)


def make_custom_config(label: str, method: str = "dmps", profile: str = "quick",
                       **overrides) -> TrainConfig:
    """A validated `TrainConfig` for an env outside the registry (dynamic-task defaults:
    Gaussian exploration 0.2, trigger penalty -0.1). ``label`` is only a name; give the env
    object to ``make_train(config, env=..., env_params=...)``."""
    if not isinstance(label, str) or not label:
        raise ValueError(f"env: expected a non-empty label, got {label!r}")
    return _build(label, method, profile, overrides)
