"""Typed training configuration: `TrainConfig`, with `paper` and `quick` profiles per benchmark.

``make_config(env, method="dmps", profile="quick", **overrides) -> TrainConfig`` resolves the env
name through the registry (canonical id or alias; unknown names raise the registry's
``ValueError``), fills the profile's defaults for that benchmark, applies ``overrides`` and
validates everything, raising ``ValueError`` naming the field, before anything is compiled.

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
from typing import Any

from dmps_jax.train.registry import LEARNERS, PLANNERS, SHIELDS, is_on_policy

#: the paper's method names, as presets of (learner, shield); the valid learner, shield and
#: planner names are those of `dmps_jax.train.registry` (the built-in ones and any registered)
METHODS = {"td3": ("td3", "none"), "mps": ("td3", "mps"), "dmps": ("td3", "dmps"),
           "ppo-lag": ("ppo-lag", "none"), "cpo": ("cpo", "none")}
#: on-policy hyper-parameters: config field -> the learner's field (None in the config = the
#: learner's own default, `dmps_jax.agents.ppo` / `dmps_jax.agents.cpo`, sources in
#: docs/learners.md); the learner rejects what it does not have
ON_POLICY_FIELDS = {
    "ppo_actor_lr": "actor_lr", "ppo_critic_lr": "critic_lr", "ppo_lam": "lam",
    "ppo_update_epochs": "update_epochs", "ppo_minibatch_size": "minibatch_size",
    "ppo_clip": "clip", "ppo_target_kl": "target_kl", "ppo_entropy_coef": "entropy_coef",
    "ppo_max_grad_norm": "max_grad_norm", "cost_limit": "cost_limit",
    "lagrange_multiplier_init": "multiplier_init", "lagrange_lr": "lambda_lr",
    "cpo_cg_iters": "cg_iters", "cpo_cg_damping": "cg_damping",
    "cpo_line_search_steps": "line_search_steps", "cpo_line_search_decay": "line_search_decay",
}
PROFILES = ("paper", "quick")
EXPLORATIONS = ("ou", "gaussian")
SEED_MODES = ("vmap", "map")
#: where a trigger's penalty transition goes (`TrainConfig.trigger_penalty_on`)
PENALTY_TARGETS = ("proposal", "proposal+actor")

_HELP = {
    "env": "benchmark id (canonical id or reference class name)",
    "learner": "the learning algorithm: td3, ppo, ppo-lag, cpo or a registered one",
    "shield": "none (unshielded), mps (backup shield) or dmps (planner shield)",
    "profile": "paper (reference settings) or quick (few-minute CPU run)",
    "total_steps": "environment steps per seed (a multiple of chunk_steps)",
    "warmup_steps": "initial steps with uniform random actions (still shielded); no updates before",
    "update_every": "env steps between update phases; each phase runs update_every TD3 updates",
    "batch_size": "TD3 minibatch size",
    "hidden": "hidden layer sizes of actor and critics, e.g. 256,256",
    "actor_lr": "Adam learning rate of the actor",
    "critic_lr": "Adam learning rate of the critics",
    "gamma": "discount factor in [0, 1)",
    "tau": "polyak rate of the target networks, in (0, 1]",
    "policy_delay": "critic updates per actor/target update",
    "target_noise": "std of the target policy smoothing noise",
    "target_noise_clip": "clip of the target policy smoothing noise",
    "exploration": "ou (Ornstein-Uhlenbeck, never reset, advanced after warm-up) or gaussian",
    "exploration_sigma": "sigma of the exploration noise",
    "ou_theta": "OU mean-reversion rate theta",
    "ou_dt": "OU time step dt",
    "buffer_size": "replay buffer capacity (transitions per seed)",
    "eval_every": "env steps between evaluations (from the end of warm-up; also after the last)",
    "eval_episodes": "deterministic evaluation episodes per evaluation",
    "td3_unsafe_penalty": "td3 only: reward stored for a step that enters an unsafe state",
    "bootstrap_timeouts": "td3: true (the reference's MPS/DMPS trainers) stores a time-out as "
                          "non-terminal, so its target bootstraps; false (the reference's "
                          "unshielded TD3 trainer) stores it as terminal (docs/fidelity.md)",
    "trigger_penalty": "mps/dmps: reward of the synthetic terminal transition stored on a trigger",
    "trigger_penalty_on": "td3 with mps/dmps: proposal (the reference: the penalty on the "
                          "rejected proposal) or proposal+actor (also on the deterministic "
                          "actor's action pi(obs) whenever the shield would reject it)",
    "planner": "dmps planner: shooting (batched shooting + CEM) or mcts (UCT after the reference)",
    "planner_horizon": "planner horizon (shooting: plan length H; mcts: path_len)",
    "planner_candidates": "shooting: candidates per iteration; mcts: branch factor",
    "planner_iters": "shooting: CEM iterations; mcts: search iterations",
    "planner_slots": "dmps with num_envs > 1: plan only for the first K triggered envs of a "
                     "step, the others execute the backup (0: plan for all when any triggers)",
    "num_envs": "envs per seed (on-policy learners; td3 runs 1); one step = num_envs env steps",
    "ppo_actor_lr": "on-policy: actor learning rate (None: the learner's default)",
    "ppo_critic_lr": "on-policy: critic learning rate (None: the learner's default)",
    "ppo_lam": "on-policy: GAE lambda (None: the learner's default)",
    "ppo_update_epochs": "on-policy: epochs per update (None: the learner's default)",
    "ppo_minibatch_size": "on-policy: minibatch size (None: the learner's default)",
    "ppo_clip": "ppo / ppo-lag: surrogate clip epsilon (None: the learner's default)",
    "ppo_target_kl": "on-policy: KL early-stop / trust-region size (None: the default)",
    "ppo_entropy_coef": "ppo / ppo-lag: entropy bonus (None: the learner's default)",
    "ppo_max_grad_norm": "on-policy: gradient clip norm (None: the learner's default)",
    "cost_limit": "ppo-lag / cpo: per-episode safety cost limit (None: the learner's default)",
    "lagrange_multiplier_init": "ppo-lag: initial multiplier (None: the learner's default)",
    "lagrange_lr": "ppo-lag: multiplier learning rate (None: the learner's default)",
    "cpo_cg_iters": "cpo: conjugate-gradient iterations (None: the learner's default)",
    "cpo_cg_damping": "cpo: Fisher damping (None: the learner's default)",
    "cpo_line_search_steps": "cpo: backtracking steps (None: the learner's default)",
    "cpo_line_search_decay": "cpo: backtracking factor (None: the learner's default)",
    "chunk_steps": "env steps per run_chunk call (multiple of update_every dividing eval_every)",
    "seed_mode": "how seeds are batched: map (lax.map, CPU) or vmap (accelerators)",
    "continuous": "mps/dmps: certify the motion between samples too (docs/continuous_time.md)",
    "disturbance": "half width of an additive disturbance on the agent's state, every step: "
                   "the env draws it uniformly, the shield certifies against all of it "
                   "(docs/robust.md); 0 = the deterministic model; with true_system: only the "
                   "box the shield certifies against (the true system makes the error)",
    "true_system": "train and evaluate on a mismatched true system (a preset of "
                   "dmps_jax.envs.mismatch.PRESETS for this env, e.g. single-gate-point/slight): "
                   "it executes, the shield keeps the env's model (docs/model_error.md); '' = "
                   "the model itself",
    "calibrate": "with true_system: before training, measure the true system's one-step "
                 "residuals on this many transitions (random proposals, nominal MPS shield) "
                 "and certify against W = calibrate_factor x the worst seen (0 = no "
                 "calibration: the nominal shield, or --disturbance)",
    "calibrate_factor": "the calibrated box's safety factor on the worst residual (>= 1)",
}


#: the config's sections: which part of the trainer reads each field (the CLI groups its options
#: so; every field is in exactly one section)
SECTIONS = {
    "run": ("env", "learner", "shield", "profile", "seed_mode"),
    "schedule": ("total_steps", "warmup_steps", "update_every", "chunk_steps", "num_envs"),
    "learner: shared": ("hidden", "gamma"),
    "learner: td3": ("batch_size", "actor_lr", "critic_lr", "tau", "policy_delay",
                     "target_noise", "target_noise_clip", "exploration", "exploration_sigma",
                     "ou_theta", "ou_dt", "buffer_size", "td3_unsafe_penalty",
                     "bootstrap_timeouts"),
    "learner: ppo, ppo-lag, cpo": (
        "ppo_actor_lr", "ppo_critic_lr", "ppo_lam", "ppo_update_epochs", "ppo_minibatch_size",
        "ppo_clip", "ppo_target_kl", "ppo_entropy_coef", "ppo_max_grad_norm", "cost_limit",
        "lagrange_multiplier_init", "lagrange_lr", "cpo_cg_iters", "cpo_cg_damping",
        "cpo_line_search_steps", "cpo_line_search_decay"),
    "shield and planner": ("trigger_penalty", "trigger_penalty_on", "planner", "planner_horizon",
                           "planner_candidates", "planner_iters", "planner_slots",
                           "continuous", "disturbance"),
    "model error": ("true_system", "calibrate", "calibrate_factor"),
    "evaluation": ("eval_every", "eval_episodes"),
}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: str
    learner: str = "td3"
    shield: str = "dmps"
    profile: str = "quick"
    total_steps: int = 30_000
    warmup_steps: int = 5_000
    update_every: int = 250
    batch_size: int = 256
    hidden: tuple = (64, 64)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    policy_delay: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    exploration: str = "gaussian"
    exploration_sigma: float = 0.2
    ou_theta: float = 0.15
    ou_dt: float = 0.01
    buffer_size: int = 100_000
    eval_every: int = 5_000
    eval_episodes: int = 10
    td3_unsafe_penalty: float = -12.0
    bootstrap_timeouts: bool = True
    trigger_penalty: float = -0.1
    trigger_penalty_on: str = "proposal"
    planner: str = "shooting"
    planner_horizon: int = 5
    planner_candidates: int = 64
    planner_iters: int = 2
    chunk_steps: int = 2_500
    seed_mode: str = "map"
    num_envs: int = 1
    planner_slots: int = 0
    ppo_actor_lr: float | None = None
    ppo_critic_lr: float | None = None
    ppo_lam: float | None = None
    ppo_update_epochs: int | None = None
    ppo_minibatch_size: int | None = None
    ppo_clip: float | None = None
    ppo_target_kl: float | None = None
    ppo_entropy_coef: float | None = None
    ppo_max_grad_norm: float | None = None
    cost_limit: float | None = None
    lagrange_multiplier_init: float | None = None
    lagrange_lr: float | None = None
    cpo_cg_iters: int | None = None
    cpo_cg_damping: float | None = None
    cpo_line_search_steps: int | None = None
    cpo_line_search_decay: float | None = None
    continuous: bool = False
    disturbance: float = 0.0
    true_system: str = ""
    calibrate: int = 0
    calibrate_factor: float = 1.5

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
        return dict(_HELP)

    @property
    def method(self) -> str:
        """The paper's name of this (learner, shield) pair when it has one (td3, mps, dmps),
        else ``"<learner>+<shield>"``."""
        return method_name(self.learner, self.shield)

    @property
    def num_chunks(self) -> int:
        return self.total_steps // self.chunk_steps


# ------------------------------------------------------------------------------ validation
def _fields_typed(annotation: str) -> tuple[str, ...]:
    """The `TrainConfig` fields annotated ``annotation`` (the dataclass is where a field's type
    is declared; these lists are derived from it)."""
    return tuple(f.name for f in dataclasses.fields(TrainConfig) if f.type == annotation)


_INT_FIELDS = _fields_typed("int")
_FLOAT_FIELDS = _fields_typed("float")
_STR_FIELDS = _fields_typed("str")
_OPTIONAL_INT = _fields_typed("int | None")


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


def _coerce(name: str, value: Any) -> Any:
    if name in ON_POLICY_FIELDS:
        if value is None:
            return None
        return (_coerce_int if name in _OPTIONAL_INT else _coerce_float)(name, value)
    if name in _INT_FIELDS:
        return _coerce_int(name, value)
    if name in _FLOAT_FIELDS:
        return _coerce_float(name, value)
    if name in _STR_FIELDS:
        if not isinstance(value, str):
            raise ValueError(f"{name}: expected a string, got {value!r}")
        return value if name == "env" else value.strip().lower()
    if name == "hidden":
        if isinstance(value, str):
            value = [v for v in value.replace(" ", "").split(",") if v]
        try:
            value = tuple(int(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f"hidden: expected a sequence of positive ints, got {value!r}")
        return value
    return value


def _validate(c: TrainConfig) -> None:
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
    choice("profile", PROFILES)
    choice("exploration", EXPLORATIONS)
    choice("planner", PLANNERS)
    choice("seed_mode", SEED_MODES)
    choice("trigger_penalty_on", PENALTY_TARGETS)
    if c.trigger_penalty_on != "proposal" and (c.learner != "td3" or c.shield == "none"):
        raise ValueError(f"trigger_penalty_on: {c.trigger_penalty_on!r} needs learner td3 with "
                         f"shield mps or dmps, got {c.learner}+{c.shield}")
    for name in ("total_steps", "update_every", "batch_size", "policy_delay", "buffer_size",
                 "eval_every", "eval_episodes", "chunk_steps", "planner_horizon"):
        positive(name)
    positive("warmup_steps", 0)
    positive("num_envs")
    positive("planner_slots", 0)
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
    for name in _OPTIONAL_INT:
        if getattr(c, name) is not None:
            positive(name)
    if c.planner == "shooting":
        positive("planner_candidates", 2)
        positive("planner_iters", 1)
    else:
        positive("planner_candidates", 0)
        positive("planner_iters", 0)
    if not c.hidden or any(h < 1 for h in c.hidden):
        raise ValueError(f"hidden: expected a non-empty sequence of positive ints, got {c.hidden}")
    for name in ("actor_lr", "critic_lr", "ou_dt"):
        if getattr(c, name) <= 0:
            raise ValueError(f"{name}: must be > 0, got {getattr(c, name)}")
    for name in ("target_noise", "target_noise_clip", "exploration_sigma", "ou_theta"):
        if getattr(c, name) < 0:
            raise ValueError(f"{name}: must be >= 0, got {getattr(c, name)}")
    if not 0.0 <= c.gamma < 1.0:
        raise ValueError(f"gamma: must be in [0, 1), got {c.gamma}")
    if not 0.0 < c.tau <= 1.0:
        raise ValueError(f"tau: must be in (0, 1], got {c.tau}")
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
    """``continuous`` a bool; ``disturbance`` >= 0, not with ``continuous``, and supported by
    the env with its default params (`dmps_jax.envs.robust.disturbance_box`)."""
    if not isinstance(c.bootstrap_timeouts, bool):
        raise ValueError(f"bootstrap_timeouts: expected true/false, got {c.bootstrap_timeouts!r}")
    if not isinstance(c.continuous, bool):
        raise ValueError(f"continuous: expected true/false, got {c.continuous!r}")
    if c.disturbance < 0:
        raise ValueError(f"disturbance: must be >= 0, got {c.disturbance}")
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


def _validate_model_error(c: TrainConfig) -> None:
    """``true_system`` a preset of `dmps_jax.envs.mismatch.PRESETS` for ``c.env`` without
    actuator delay; ``calibrate`` >= 0, only with a true system, not with ``disturbance`` or
    ``continuous``; ``calibrate_factor`` >= 1."""
    if c.calibrate < 0:
        raise ValueError(f"calibrate: must be >= 0 transitions, got {c.calibrate}")
    if not c.calibrate_factor >= 1.0:
        raise ValueError(f"calibrate_factor: must be >= 1 (a margin), got {c.calibrate_factor}")
    if not c.true_system:
        if c.calibrate:
            raise ValueError("calibrate: needs a true_system to measure (docs/model_error.md)")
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


# ------------------------------------------------------------------------------ profiles
_STATIC_OU = dict(exploration="ou", exploration_sigma=0.2, ou_theta=0.15, ou_dt=0.01)
#: per-benchmark settings of the reference implementation (benchmarks.md)
_BENCH = {
    "obstacle": dict(total_steps=410_000, eval_every=10_000, td3_unsafe_penalty=-30.0,
                     **_STATIC_OU),
    "obstacle2": dict(total_steps=410_000, eval_every=10_000, td3_unsafe_penalty=-30.0,
                      **_STATIC_OU),
    "road": dict(total_steps=110_000, eval_every=4_000, td3_unsafe_penalty=-20.0, **_STATIC_OU),
    "road2d": dict(total_steps=110_000, eval_every=4_000, td3_unsafe_penalty=-20.0,
                   **_STATIC_OU),
    "mount-car": dict(total_steps=210_000, eval_every=10_000, td3_unsafe_penalty=-1.0,
                      trigger_penalty=-1.0, **dict(_STATIC_OU, exploration_sigma=0.5)),
}
_DYNAMIC = dict(total_steps=210_000, eval_every=10_000, td3_unsafe_penalty=-12.0,
                trigger_penalty=-0.1, exploration="gaussian", exploration_sigma=0.2)

_PAPER_COMMON = dict(
    warmup_steps=25_000, update_every=250, batch_size=256, hidden=(256, 256), actor_lr=3e-4,
    critic_lr=3e-4, gamma=0.99, tau=0.005, policy_delay=2, target_noise=0.2,
    target_noise_clip=0.5, buffer_size=1_000_000, eval_episodes=10, trigger_penalty=-0.1,
    planner_horizon=5,
)
_QUICK_COMMON = dict(
    total_steps=30_000, warmup_steps=5_000, update_every=250, batch_size=256, hidden=(64, 64),
    actor_lr=3e-4, critic_lr=3e-4, gamma=0.99, tau=0.005, policy_delay=2, target_noise=0.2,
    target_noise_clip=0.5, buffer_size=100_000, eval_every=5_000, chunk_steps=2_500,
    eval_episodes=10, trigger_penalty=-0.1, planner_horizon=5,
)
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


def _on_policy_schedule(bench: dict, profile: str) -> dict:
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
        total, period = bench["total_steps"], bench["eval_every"]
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
    bench = dict(_BENCH.get(env, _DYNAMIC))
    if profile == "paper":
        d = dict(_PAPER_COMMON)
        d.update(bench)
        # chunks: 5k steps (2k for the 110k-step road tasks, whose eval period is 4k)
        d["chunk_steps"] = _default_chunk(d["total_steps"], d["eval_every"], d["update_every"])
    else:
        d = dict(_QUICK_COMMON)
        for k in ("td3_unsafe_penalty", "trigger_penalty", "exploration", "exploration_sigma",
                  "ou_theta", "ou_dt"):
            if k in bench:
                d[k] = bench[k]
    d["planner"] = planner
    # a registered planner starts from the shooting planner's sizes
    d["planner_candidates"], d["planner_iters"] = _PLANNER_DEFAULTS.get(
        (planner, profile), _PLANNER_DEFAULTS[("shooting", profile)])
    preset_learner, shield = resolve_method(method)
    learner = preset_learner if learner is None else learner
    if is_on_policy(learner):
        d.update(_on_policy_schedule(bench, profile))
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
