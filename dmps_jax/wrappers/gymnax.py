"""A gymnax-compatible functional view of a benchmark, optionally MPS/DMPS-shielded.

    from dmps_jax.wrappers.gymnax import GymnaxEnv
    env = GymnaxEnv("single-gate-point", shield="mps")      # or shield=None / "dmps"
    params = env.default_params
    obs, state = env.reset(key, params)
    obs, state, reward, done, info = env.step(key, state, action, params)   # info["cost"]

gymnax's contract (`gymnax.environments.environment.Environment`): ``reset(key, params=None)
-> (obs, state)`` and ``step(key, state, action, params=None) -> (obs, state, reward, done,
info)`` with ``done = terminated | truncated`` and the auto-reset inside ``step`` (on ``done``
the returned ``obs`` / ``state`` start a new episode); ``params=None`` takes
``default_params``; ``reset_env`` / ``step_env`` are the same without the auto-reset;
``action_space(params)`` / ``observation_space(params)``, ``num_actions``, ``name``. Everything
is pure and jittable, so gymnax / PureJaxRL wrappers (``LogWrapper``, ``FlattenObservationWrapper``,
``ClipAction``, ``VecEnv``: a ``vmap``) and ``lax.scan`` roll-outs apply unchanged
(tests/test_wrappers_gymnax.py runs them with gymnax itself where it is installed).

``info`` of every step (arrays, a fixed structure): ``cost`` (float32: 1.0 if the state
entered is unsafe, the per-step cost of safety-gymnasium / OmniSafe), ``unsafe``,
``terminated`` (success), ``truncated`` (time limit), ``discount`` (0.0 only on success: a time
limit is not a terminal state), ``final_obs`` (the last observation of an episode that ended;
bootstrap time-outs from it), ``action`` (the executed action); with a shield also every field
of its `dmps_jax.shield.ShieldInfo` (``triggered``, ``reason``, ``backup_steps``,
``fallback_certified``, ...; DMPS adds ``plan``, a dict of the planner's `PlanInfo`).

Shielded steps commit what the shield certified: the shield's ``info.next_state`` is executed
with `SafeEnv.commit` (the model is not stepped again) and its ``info.certificate`` travels in
the state (`GymnaxState.certificate`) to the next step, as in the gymnasium wrappers'
`shielded_step_batch`. ``state.env_state`` is the benchmark's own state. DMPS here is the
per-state `dmps_shield` (under a ``vmap`` the planner runs for the whole batch on a step where
any copy triggers; the gymnasium vector env's planner slots avoid that).

``params``: the benchmark's `EnvParams` (``default_params``: the benchmark's own, its time
limit included, validated). Params passed to ``step`` inside ``jit`` are traced and cannot be
range-checked: validate them once on the host (``env.env.validate_params(params)``), or the
shield's guarantee is not the tested one (docs/safety.md).

Spaces: gymnax's own ``spaces.Box`` where gymnax is installed (its wrappers check the type),
else `dmps_jax.envs.spaces.Box` (the same ``low`` / ``high`` / ``shape`` / ``dtype`` /
``sample`` / ``contains``). Nothing here imports gymnax at import time.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.envs import make, sanitize_action
from dmps_jax.envs.base import SafeEnv
from dmps_jax.wrappers.gymnasium import ShieldConfig, shield_info_dict


@struct.dataclass
class GymnaxState:
    """The view's state: the benchmark's ``env_state`` and, with a shield, the certificate of
    that state (`dmps_jax.shield.certificate.Certificate`; None without a shield)."""

    env_state: Any
    certificate: Any = None


class GymnaxEnv:
    """A benchmark (a name, or a `SafeEnv` with its params) behind gymnax's functional API (see
    the module docstring). ``shield``: None (default), ``"mps"``, ``"dmps"`` or a shield object
    (`dmps_jax.shield.protocol`); a planning shield takes ``critic(obs, action) -> scalar``,
    ``actor(obs) -> action`` (and, by name, ``planner``) as
    `dmps_jax.wrappers.gymnasium.ShieldedGymEnv` does."""

    def __init__(self, env: str | SafeEnv, params=None, shield: Any = None,
                 critic=None, actor=None, planner=None):
        if isinstance(env, str):
            env, default = make(env)
        else:
            default = env.default_params()
        self.env = env
        self._params = env.validate_params(default if params is None else params)
        self.shield = ShieldConfig.build(env, shield, critic, actor, planner)

    # ---- gymnax's attributes ---------------------------------------------------------------
    @property
    def default_params(self):
        return self._params

    @property
    def name(self) -> str:
        return self.env.name

    @property
    def num_actions(self) -> int:
        return int(self.env.action_dim)

    def action_space(self, params=None):
        return _gymnax_box(self.env.action_space(self._params if params is None else params))

    def observation_space(self, params=None):
        return _gymnax_box(self.env.observation_space(
            self._params if params is None else params))

    def __repr__(self) -> str:
        return f"GymnaxEnv({self.env.name!r}, shield={self.shield.name!r})"

    # ---- the functional API ----------------------------------------------------------------
    def reset(self, key: jax.Array, params=None):
        """``(obs, state)`` of a new episode (``state``: a `GymnaxState`)."""
        return self.reset_env(key, self._params if params is None else params)

    def step(self, key: jax.Array, state: GymnaxState, action: jax.Array, params=None):
        """One (shielded) step with auto-reset: ``(obs, state, reward, done, info)``."""
        params = self._params if params is None else params
        obs, env_state, reward, info, cert = self._step(key, state, action, params)
        del info["final_state"]
        return obs, GymnaxState(env_state, cert), reward, info.pop("done"), info

    def reset_env(self, key: jax.Array, params):
        obs, env_state = self.env.reset(key, params)
        shield = self.shield.shield
        cert = None if shield is None else shield.initial_certificate(self.env, params,
                                                                       env_state)
        return obs, GymnaxState(env_state, cert)

    def step_env(self, key: jax.Array, state: GymnaxState, action: jax.Array, params):
        """`step` without the auto-reset: the state entered, even where the episode ended."""
        _, _, reward, info, cert = self._step(key, state, action, params)
        done = info.pop("done")
        return (info["final_obs"], GymnaxState(info.pop("final_state"), cert), reward, done,
                info)

    def _step(self, key, state: GymnaxState, action, params):
        env, s = self.env, self.shield
        env.check_action_shape(action)
        k_plan, k_env = jax.random.split(key)
        shield_info = None
        if s.shield is None:
            executed = sanitize_action(action)
        else:
            executed, shield_info = s.shield(env, params, state.env_state, action, s.actor,
                                             s.critic, k_plan, certificate=state.certificate)
        # commit the successor the shield certified; without a shield, the model's own
        successor = (env.dynamics(state.env_state, executed, params) if shield_info is None
                     else shield_info.next_state)
        obs, env_state, reward, term, trunc, env_info = env.commit(
            k_env, state.env_state, executed, successor, params)
        unsafe = env_info["unsafe"]
        info = {"cost": unsafe.astype(jnp.float32), "unsafe": unsafe, "terminated": term,
                "truncated": trunc, "discount": 1.0 - term.astype(jnp.float32),
                "final_obs": env_info["final_obs"], "final_state": env_info["final_state"],
                "action": executed, "done": term | trunc}
        cert = None
        if shield_info is not None:
            cert = shield_info.certificate
            info.update(shield_info_dict(shield_info.replace(next_state=None,
                                                             certificate=None)))
        return obs, env_state, reward, info, cert


def _gymnax_box(box):
    """gymnax's ``spaces.Box`` equal to ``box`` where gymnax is installed, else ``box``."""
    try:
        from gymnax.environments import spaces
    except ImportError:
        return box
    return spaces.Box(low=jnp.asarray(box.low), high=jnp.asarray(box.high), shape=box.shape,
                      dtype=jnp.float32)
