"""gymnasium adapters: every benchmark as a registered, optionally MPS/DMPS-shielded `gymnasium.Env`.

    import gymnasium, dmps_jax                       # importing dmps_jax registers the ids
    env = gymnasium.make("dmps_jax/double-gates-plus-point-v0", shield="dmps")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(agent_action)
    envs = gymnasium.make_vec("dmps_jax/single-gate-point-v0", num_envs=64)   # one compile

Ids (`dmps_jax.wrappers.registration.GYM_IDS`): ``dmps_jax/<benchmark>-v0`` for the 13
benchmarks, ``+`` spelled ``-plus`` (gymnasium ids cannot hold ``+``): ``obstacle``, ``obstacle2``, ``mount-car``, ``road``,
``road2d``, ``{dynamic-obstacles,single-gate,double-gates,double-gates-plus}-{point,car}``.
``gymnasium.register_envs(dmps_jax)`` is the linter-friendly way to import them.

``make`` kwargs (and `ShieldedGymEnv` arguments):

- ``max_episode_steps``: the time limit; by default the benchmark's own
  (`dmps_jax.wrappers.registration.MAX_EPISODE_STEPS`).
  `ShieldedGymEnv` itself never truncates: ``make`` adds gymnasium's ``TimeLimit`` (``-1``: none).
- ``shield``: ``"mps"`` (default), ``"dmps"``, ``None`` or a shield object
  (`dmps_jax.shield.protocol`: e.g. a trained run's ``Trainer.shield``, with its continuous-time
  or robust certification, planner and planner slots; a registered shield).
  MPS executes the proposal if it is recoverable, else the env's backup action. DMPS plans
  instead of backing up (`dmps_jax.shield.dmps_shield`, ``planner`` default `ShootingPlanner()`)
  with ``critic(obs, action) -> scalar`` and ``actor(obs) -> action``, JAX-traceable callables or
  ``jax.tree_util.Partial`` pytrees. Without them the default critic is 0 and the default actor
  proposes 0, so the planner picks the recoverable plan with the highest ``horizon``-step
  return; the fallback is certified either way, so safety never depends on the critic.
- ``render_mode``: ``None`` or ``"rgb_array"`` (anything else raises ``ValueError``);
  ``metadata["render_fps"]`` is ``1 / dt`` of the benchmark.

Actions: an array of shape ``(action_dim,)`` (anything else raises ``ValueError``). With a
shield, finite actions are clipped to [-1, 1] and non-finite ones are invalid and replaced
(``reason == 4``, `dmps_jax.envs.validate_action`); with ``shield=None`` the env's documented
clamp applies (NaN -> 0, +-inf -> +-1, clip; `dmps_jax.envs.sanitize_action`).
``info["action"]`` is always the executed action.

``info`` of every step: ``cost`` (1.0 if the state entered is unsafe, else 0.0: the per-step
safety cost of safety-gymnasium / OmniSafe), ``unsafe`` (bool), ``episode_cost`` (cost summed
over the episode so far), ``action``; with a shield also every field of the shield's
`dmps_jax.shield.ShieldInfo` (``triggered``, ``reason``, ``backup_steps``, ...; DMPS adds
``plan``, a dict of the planner's `PlanInfo`). A ``step`` after ``terminated`` raises
``RuntimeError`` until ``reset``.

Compilation: all instances with the same benchmark, shield, planner (and DMPS critic / actor
functions; new weights are fine) share one compiled step (``SyncVectorEnv`` copies do not
recompile). JAX and ``fork`` do not mix: an
``AsyncVectorEnv`` must use ``context="spawn"`` (``gymnasium.make_vec(id, n,
vectorization_mode="async", vector_kwargs={"context": "spawn"})``); an env created in a process
forked after JAX started raises ``RuntimeError`` instead of hanging. The native vector env
(`dmps_jax.wrappers.vector.ShieldedVectorEnv`) steps all copies in one call.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs import make, sanitize_action
from dmps_jax.envs.base import MAX_STEPS_COUNT
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.protocol import make_shield

SHIELDS = ("mps", "dmps", None)
RENDER_MODES = (None, "rgb_array")
#: the internal time limit of the single env: the step counter's saturation value, never reached
#: in practice (time limits are gymnasium's ``TimeLimit``)
NO_TIME_LIMIT = MAX_STEPS_COUNT


# ---- fork guard ---------------------------------------------------------------------------
_FORKED_AFTER_JAX_STARTED = False


def _after_fork_in_child() -> None:
    global _FORKED_AFTER_JAX_STARTED
    from jax._src import xla_bridge  # no public API tells this without starting a backend
    started = getattr(xla_bridge, "backends_are_initialized", lambda: True)
    _FORKED_AFTER_JAX_STARTED = started()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def check_not_forked() -> None:
    """Raise ``RuntimeError`` in a process forked after JAX had started (JAX would hang there)."""
    if _FORKED_AFTER_JAX_STARTED:
        raise RuntimeError(
            "dmps_jax envs cannot run in a process forked after JAX started (JAX is "
            "multithreaded and would hang): use AsyncVectorEnv(..., context='spawn'), e.g. "
            "gymnasium.make_vec(id, n, vectorization_mode='async', "
            "vector_kwargs={'context': 'spawn'}), or the native vector env (make_vec's default)")


# ---- the shielded core, shared by the single and the vector env ---------------------------
def _zero_critic(obs, action):
    return jnp.zeros((), jnp.float32)


def _constant_actor(action, obs):
    return action


@dataclasses.dataclass(frozen=True)
class ShieldConfig:
    """The shield the wrapper runs (a `dmps_jax.shield.protocol.Shield` object with all its
    options, or None: unshielded) and, for a planning shield, the critic and actor its planner
    uses (``jax.tree_util.Partial`` pytrees: new weights do not recompile)."""

    shield: Any
    critic: Any
    actor: Any

    @property
    def name(self) -> str | None:
        return None if self.shield is None else self.shield.name

    @classmethod
    def build(cls, env, shield, critic=None, actor=None, planner=None) -> "ShieldConfig":
        """``shield``: None, a name of `SHIELDS` (``"mps"``, ``"dmps"``: built by
        `dmps_jax.shield.protocol.make_shield`, DMPS with ``planner``, default
        `ShootingPlanner()`) or a shield object (e.g. a trained run's, with its continuous-time
        or robust certification, planner and slots: `Trainer.shield`); ``critic`` / ``actor`` /
        ``planner`` only for a planning shield."""
        if isinstance(shield, str) or shield is None:
            if shield not in SHIELDS:
                raise ValueError(f"shield must be one of {SHIELDS} or a shield object, got "
                                 f"{shield!r}")
            if shield is not None:
                shield = make_shield(shield, ShootingPlanner() if planner is None else planner)
        elif not (callable(shield) and hasattr(shield, "batch")
                  and hasattr(shield, "initial_certificate")):
            raise TypeError(f"shield must be one of {SHIELDS} or a shield object "
                            f"(dmps_jax.shield.protocol.Shield), got {type(shield).__name__}")
        elif planner is not None:
            raise ValueError("planner: a shield object brings its own planner")
        plans = shield is not None and shield.plans
        if not plans and (critic is not None or actor is not None or planner is not None):
            raise ValueError("critic, actor and planner are arguments of a planning shield "
                             "(shield='dmps')")
        if not plans:
            return cls(shield, None, None)
        if critic is None:
            critic = jax.tree_util.Partial(_zero_critic)
        if actor is None:
            actor = jax.tree_util.Partial(_constant_actor, jnp.zeros(env.action_dim, jnp.float32))
        for what, fn in (("critic", critic), ("actor", actor)):
            if not callable(fn):
                raise TypeError(f"{what} must be callable, got {type(fn).__name__}")
        as_tree = lambda fn: fn if isinstance(fn, jax.tree_util.Partial) else (
            jax.tree_util.Partial(fn))
        return cls(shield, as_tree(critic), as_tree(actor))


@functools.partial(jax.jit, static_argnames=("env", "shield"))
def shielded_step_batch(env, shield, params, states, actions, key, critic, actor, reset_mask,
                        certs):
    """Shield (``shield``: a protocol shield object, or None: unshielded) and step a batch of
    copies in one call (`Shield.batch`); copies with ``reset_mask`` start a new episode instead
    (their step is dropped: reward 0, not terminated, not unsafe). The step commits the
    successor the shield certified (`SafeEnv.commit`); ``certs`` are the copies' certificates
    (`initial_certificates`, then the previous call's ``certs``).

    Returns a dict: ``key`` (the next key of the chain), ``obs`` / ``states`` (auto-reset: a new
    episode where one ended), ``final_obs`` / ``final_states`` (the states entered, no
    auto-reset), ``reward``, ``terminated``, ``truncated``, ``unsafe``, ``action`` (executed),
    ``shield`` (the shield's `ShieldInfo`, None without a shield) and ``certs``."""
    n = actions.shape[0]
    key, k_plan, k_env, k_reset = jax.random.split(key, 4)
    if shield is None:
        executed, info = jax.vmap(sanitize_action)(actions), None
        successors = jax.vmap(lambda s, a: env.dynamics(s, a, params))(states, executed)
    else:
        executed, info = shield.batch(env, params, states, actions, actor, critic,
                                      jax.random.split(k_plan, n), certificates=certs)
        successors = info.next_state
    obs, nxt, reward, term, trunc, env_info = jax.vmap(
        env.commit, in_axes=(0, 0, 0, 0, None))(jax.random.split(k_env, n), states, executed,
                                                successors, params)
    fresh_obs, fresh = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, n),
                                                              params)
    m = reset_mask
    keep = lambda new, x: jax.tree_util.tree_map(
        lambda a, b: jnp.where(m.reshape((-1,) + (1,) * (b.ndim - 1)), a, b), new, x)
    return {"key": key, "obs": keep(fresh_obs, obs), "states": keep(fresh, nxt),
            "final_obs": keep(fresh_obs, env_info["final_obs"]),
            "final_states": keep(fresh, env_info["final_state"]),
            "reward": jnp.where(m, 0.0, reward), "terminated": term & ~m,
            "truncated": trunc & ~m, "unsafe": env_info["unsafe"] & ~m, "action": executed,
            "shield": None if info is None else info.replace(next_state=None,
                                                             certificate=None),
            "certs": None if info is None else info.certificate}


@functools.partial(jax.jit, static_argnames=("env", "shield"))
def initial_certificates(env, shield, params, states):
    """The certificates of a batch of episode-start ``states`` for ``shield`` (None without a
    shield; `Shield.initial_certificate`, with the shield's own certification): the first
    `shielded_step_batch` call's ``certs``."""
    if shield is None:
        return None
    return jax.vmap(lambda s: shield.initial_certificate(env, params, s))(states)


@functools.partial(jax.jit, static_argnames=("env", "num"))
def reset_batch(env, params, key, num):
    """``(key, obs, states)``: the next key of the chain and ``num`` fresh episodes."""
    key, k = jax.random.split(key)
    obs, states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k, num), params)
    return key, obs, states


def host_outputs(out: dict) -> dict:
    """The host-facing part of a `shielded_step_batch` result, fetched in one transfer (the
    shield's fields as a dict, `shield_info_dict`)."""
    wanted = {k: out[k] for k in ("obs", "final_obs", "reward", "terminated", "truncated",
                                  "unsafe", "action")}
    wanted["shield"] = shield_info_dict(out["shield"])
    return jax.device_get(wanted)


def shield_info_dict(info) -> dict:
    """Every field of a `ShieldInfo` as a dict (nested dataclasses as dicts); ``{}`` for None."""
    if info is None:
        return {}
    out = {}
    for field in dataclasses.fields(info):
        value = getattr(info, field.name)
        if value is None:
            continue
        out[field.name] = shield_info_dict(value) if dataclasses.is_dataclass(value) else value
    return out


def check_action(action, batch_shape: tuple, action_dim: int) -> np.ndarray:
    """``action`` as float32 of shape ``batch_shape + (action_dim,)``, else ``ValueError``."""
    arr = np.asarray(action, dtype=np.float32)
    want = tuple(batch_shape) + (action_dim,)
    if arr.shape != want:
        raise ValueError(f"action must have shape {want}, got {arr.shape}")
    return arr


def render_fps(params) -> int:
    """Frames per second of real time: ``round(1 / params.dt)``."""
    return max(1, int(round(1.0 / float(params.dt))))


# ---- the single env -----------------------------------------------------------------------
_NO_RESET = np.zeros(1, bool)


def validated_params():
    """A ``params`` property that validates on assignment (`SafeEnv.validate_params`): an
    out-of-range or non-finite value raises a one-line ``ValueError`` and the old params stay;
    a value of another type raises ``TypeError``. The wrappers' ``env.unwrapped.params = ...``
    so cannot take params outside the range where the shield's guarantee is tested."""
    def get(self):
        return self._params

    def set(self, value):
        expected = type(self.env.default_params())
        if not isinstance(value, expected):
            raise TypeError(f"{self.env.name}: params must be {expected.__name__}, got "
                            f"{type(value).__name__}")
        self._params = self.env.validate_params(value)

    return property(get, set, doc="The benchmark's params (`dmps_jax.envs.base.EnvParams`), "
                                  "validated on assignment (`validated_params`).")


def _scalar(x):
    x = np.asarray(x)
    return x.item() if x.ndim == 0 else x


class ShieldedGymEnv(gym.Env):
    """One benchmark as a `gymnasium.Env` (see the module docstring for every argument)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, name: str, shield: Any = "mps", render_mode: str | None = None,
                 critic=None, actor=None, planner=None):
        check_not_forked()
        if render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
        self.env, params = make(name)
        self.params = self.env.validate_params(params.replace(max_steps=NO_TIME_LIMIT))
        self.shield = ShieldConfig.build(self.env, shield, critic, actor, planner)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": render_fps(params)}
        self.action_space = self.env.action_space(params).to_gymnasium()
        self.observation_space = self.env.observation_space(params).to_gymnasium()
        self._key = jax.random.PRNGKey(0)
        self._states = None  # a batch of one
        self._certs = None   # the shield's certificates of _states
        self._done = False
        self._episode_cost = 0.0

    params = validated_params()

    @property
    def state(self):
        """The current env state pytree (None before the first ``reset``)."""
        if self._states is None:
            return None
        return jax.tree_util.tree_map(lambda x: x[0], self._states)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, obs, self._states = reset_batch(self.env, self.params, self._key, 1)
        self._certs = initial_certificates(self.env, self.shield.shield, self.params,
                                           self._states)
        self._done, self._episode_cost = False, 0.0
        return np.asarray(obs[0]), {}

    def step(self, action):
        if self._states is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has terminated: call reset() before step()")
        action = check_action(action, (), self.env.action_dim)
        s = self.shield
        out = shielded_step_batch(self.env, s.shield, self.params, self._states, action[None],
                                  self._key, s.critic, s.actor, _NO_RESET, self._certs)
        self._key, self._states, self._certs = out["key"], out["final_states"], out["certs"]
        host = host_outputs(out)
        terminated = bool(host["terminated"][0])
        self._done = terminated
        cost = float(host["unsafe"][0])
        self._episode_cost += cost
        info = {"cost": cost, "unsafe": bool(host["unsafe"][0]),
                "episode_cost": self._episode_cost, "action": host["action"][0]}
        info.update(jax.tree_util.tree_map(lambda x: _scalar(x[0]), host["shield"]))
        return (host["final_obs"][0], float(host["reward"][0]), terminated,
                bool(host["truncated"][0]), info)

    def render(self):
        """An RGB image (H, W, 3) uint8 of the current state (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None: nothing to render")
            return None
        if self._states is None:
            raise RuntimeError("call reset() before render()")
        import matplotlib.pyplot as plt
        from dmps_jax.envs.render import render_state
        fig = render_state(self.env, self.state, self.params)
        fig.canvas.draw()
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return image
