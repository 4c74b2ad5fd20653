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
  and noise as ``paper``, a smaller shooting planner (64 candidates x 2 iterations, H = 5).
  DMPS on single-gate-point, seed 0: evaluation return -60 at 5k -> about -1.5 to +2.5 from 10k
  on (some episodes reach the goal, +11.5), zero unsafe steps, ~40 s of CPU time.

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

METHODS = ("td3", "mps", "dmps")
PROFILES = ("paper", "quick")
EXPLORATIONS = ("ou", "gaussian")
PLANNERS = ("shooting", "mcts")
SEED_MODES = ("vmap", "map")

_HELP = {
    "env": "benchmark id (canonical id or reference class name)",
    "method": "td3 (unshielded), mps (backup shield) or dmps (planner shield)",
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
    "trigger_penalty": "mps/dmps: reward of the synthetic terminal transition stored on a trigger",
    "planner": "dmps planner: shooting (batched shooting + CEM) or mcts (UCT after the reference)",
    "planner_horizon": "planner horizon (shooting: plan length H; mcts: path_len)",
    "planner_candidates": "shooting: candidates per iteration; mcts: branch factor",
    "planner_iters": "shooting: CEM iterations; mcts: search iterations",
    "chunk_steps": "env steps per run_chunk call (multiple of update_every dividing eval_every)",
    "seed_mode": "how seeds are batched: map (lax.map, CPU) or vmap (accelerators)",
    "continuous": "mps/dmps: certify the motion between samples too (docs/continuous_time.md)",
    "disturbance": "half width of an additive disturbance on the agent's state, every step: "
                   "the env draws it uniformly, the shield certifies against all of it "
                   "(docs/robust.md); 0 = the deterministic model",
}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: str
    method: str = "dmps"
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
    trigger_penalty: float = -0.1
    planner: str = "shooting"
    planner_horizon: int = 5
    planner_candidates: int = 64
    planner_iters: int = 2
    chunk_steps: int = 2_500
    seed_mode: str = "map"
    continuous: bool = False
    disturbance: float = 0.0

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
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s): {', '.join(unknown)}")
        if "env" not in d:
            raise ValueError("env: missing")
        d = dict(d)
        if check_env:
            d["env"] = _canonical_env(d["env"])
        return cls(**d)

    @staticmethod
    def field_help() -> dict:
        return dict(_HELP)

    @property
    def num_chunks(self) -> int:
        return self.total_steps // self.chunk_steps


# ------------------------------------------------------------------------------ validation
_INT_FIELDS = ("total_steps", "warmup_steps", "update_every", "batch_size", "policy_delay",
               "buffer_size", "eval_every", "eval_episodes", "planner_horizon",
               "planner_candidates", "planner_iters", "chunk_steps")
_FLOAT_FIELDS = ("actor_lr", "critic_lr", "gamma", "tau", "target_noise", "target_noise_clip",
                 "exploration_sigma", "ou_theta", "ou_dt", "td3_unsafe_penalty",
                 "trigger_penalty", "disturbance")
_STR_FIELDS = ("env", "method", "profile", "exploration", "planner", "seed_mode")


def _coerce(name: str, value: Any) -> Any:
    if name in _INT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name}: expected an integer, got {value!r}")
        if isinstance(value, float):
            if not math.isfinite(value) or value != int(value):
                raise ValueError(f"{name}: expected an integer, got {value!r}")
        return int(value)
    if name in _FLOAT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name}: must be finite, got {value!r}")
        return value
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
    choice("method", METHODS)
    choice("profile", PROFILES)
    choice("exploration", EXPLORATIONS)
    choice("planner", PLANNERS)
    choice("seed_mode", SEED_MODES)
    for name in ("total_steps", "update_every", "batch_size", "policy_delay", "buffer_size",
                 "eval_every", "eval_episodes", "chunk_steps", "planner_horizon"):
        positive(name)
    positive("warmup_steps", 0)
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
        except (NotImplementedError, ValueError) as err:
            raise ValueError(f"disturbance: {err}") from None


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


def default_seed_mode() -> str:
    """``"map"`` on CPU (lax.map over seeds measured faster for 256-256 nets), else ``"vmap"``."""
    import jax
    return "map" if jax.default_backend() == "cpu" else "vmap"


def profile_defaults(env: str, method: str = "dmps", profile: str = "quick",
                     planner: str = "shooting") -> dict:
    """The profile's field values for a canonical benchmark id (before overrides)."""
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
    d["planner_candidates"], d["planner_iters"] = _PLANNER_DEFAULTS[(planner, profile)]
    d.update(env=env, method=method, profile=profile)
    return d


def _build(env: str, method, profile, overrides: dict) -> TrainConfig:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s): {', '.join(unknown)}")
    for key in ("env", "method", "profile"):
        if key in overrides:
            raise ValueError(f"{key}: pass it positionally, not as an override")
    if not isinstance(method, str) or method.strip().lower() not in METHODS:
        raise ValueError(f"method: must be one of {', '.join(METHODS)}; got {method!r}")
    if not isinstance(profile, str) or profile.strip().lower() not in PROFILES:
        raise ValueError(f"profile: must be one of {', '.join(PROFILES)}; got {profile!r}")
    planner = overrides.get("planner", "shooting")
    planner = planner.strip().lower() if isinstance(planner, str) else planner
    d = profile_defaults(env, method.strip().lower(), profile.strip().lower(), planner)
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
