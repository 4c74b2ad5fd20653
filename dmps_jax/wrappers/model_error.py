"""A mismatched true system as a `gymnasium.Env`, behind the robust MPS shield and the runtime
monitor (``docs/model_error.md``).

    from dmps_jax.envs.mismatch import make_true
    from dmps_jax.wrappers.model_error import TrueSystemGymEnv
    true, env, params = make_true("single-gate-point/slight")
    gym_env = TrueSystemGymEnv(true, params, W=cal.W)           # cal: a `calibrate` result
    obs, info = gym_env.reset(seed=0)
    obs, reward, terminated, truncated, info = gym_env.step(action)
    info["monitor_outside"], info["monitor_violations"], info["monitor_conservative"]

Each step: the robust MPS shield certifies the proposal with the nominal model against the
monitor's current box (`MonitorState.W`), the monitor's conservative mode may replace the
action (`Monitor.act`), the **true** system steps (`TrueSystem.dynamics`), the monitor checks
the true successor against the certified box (`Monitor.observe`) and `SafeEnv.commit` takes
it (reward, time limit). ``info``: ``cost`` / ``unsafe`` (the true state entered is unsafe),
``episode_cost``, ``action`` (executed), the shield's ``triggered``, ``reason``,
``fallback_certified``, and the monitor's ``monitor_outside`` (this step left the certified
box), ``monitor_violations`` (outside steps since the last calibration), ``monitor_first``,
``monitor_conservative``, ``monitor_backup_only``, ``monitor_W`` (the box certified against
next), ``monitor_residual`` (true minus model successor, agent vector).

The monitor is not reset with the episode (the model error persists); ``reset(options={"W":
new_W})`` re-calibrates it (a fresh `MonitorState` with ``new_W``). Episodes keep the env's
time limit (``params.max_steps``): the robust stable set is invariant until then
(``docs/robust.md``). After ``terminated`` or ``truncated``, call ``reset``.
"""
from __future__ import annotations

import functools

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.shield.monitor import Monitor
from dmps_jax.wrappers.gymnasium import check_action, check_not_forked


@functools.partial(jax.jit, static_argnums=(0, 1))
def _step(true, monitor, params, state, memory, mon, proposal, key):
    """One shielded, monitored step of the true system (see the module docstring)."""
    from dmps_jax.shield import mps_shield
    env = true.env
    action, info = mps_shield(env, params, state, proposal, disturbance=mon.W)
    action = monitor.act(params, state, action, mon)
    nxt, memory = true.dynamics(state, action, params, memory)
    mon, minfo = monitor.observe(params, state, action, nxt, mon)
    _, new_state, reward, term, trunc, einfo = env.commit(key, state, action, nxt, params)
    out = {"obs": einfo["final_obs"], "reward": reward, "terminated": term, "truncated": trunc,
           "unsafe": einfo["unsafe"], "action": action, "triggered": info.triggered,
           "reason": info.reason, "fallback_certified": info.fallback_certified,
           "outside": minfo.outside, "residual": minfo.residual}
    return new_state, memory, mon, out


class TrueSystemGymEnv(gym.Env):
    """``true`` (a `dmps_jax.envs.mismatch.TrueSystem`) behind robust MPS with the box ``W``
    (a scalar, ``(disturbance_dim,)`` or a `Calibration`) and a `Monitor` of ``mode``
    (``"backup"``, ``"widen"``, ``"report"``; ``factor`` and ``w_max`` as there). ``W`` faster
    than the brake raises the shields' ``ValueError`` here. See the module docstring."""

    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, true, params, W, mode: str = "backup", factor: float = 1.5,
                 w_max: tuple | None = None):
        check_not_forked()
        self.true, self.env = true, true.env
        self.params = self.env.validate_params(params)
        self.monitor = Monitor(self.env, mode=mode, factor=factor, w_max=w_max)
        self._mon = self.monitor.init(W, self.params)
        self.action_space = self.env.action_space(params).to_gymnasium()
        self.observation_space = self.env.observation_space(params).to_gymnasium()
        self.metadata = {**self.metadata, "render_fps": max(1, round(1 / float(params.dt)))}
        self._key = jax.random.PRNGKey(0)
        self._state = self._memory = None
        self._done, self._episode_cost = False, 0.0

    @property
    def monitor_state(self):
        """The monitor's `MonitorState` (its counts persist across episodes)."""
        return self._mon

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        if options and "W" in options:
            self._mon = self.monitor.init(options["W"], self.params)
        self._key, k = jax.random.split(self._key)
        obs, self._state = self.env.reset(k, self.params)
        self._memory = self.true.init_memory()
        self._done, self._episode_cost = False, 0.0
        return np.asarray(obs), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended: call reset() before step()")
        proposal = check_action(action, (), self.env.action_dim)
        self._key, k = jax.random.split(self._key)
        self._state, self._memory, self._mon, out = _step(
            self.true, self.monitor, self.params, self._state, self._memory, self._mon,
            jnp.asarray(proposal), k)
        out, mon = jax.device_get((out, self._mon))
        terminated, truncated = bool(out["terminated"]), bool(out["truncated"])
        self._done = terminated or truncated
        cost = float(out["unsafe"])
        self._episode_cost += cost
        info = {"cost": cost, "unsafe": bool(out["unsafe"]), "episode_cost": self._episode_cost,
                "action": np.asarray(out["action"]), "triggered": bool(out["triggered"]),
                "reason": int(out["reason"]),
                "fallback_certified": bool(out["fallback_certified"]),
                "monitor_outside": bool(out["outside"]),
                "monitor_violations": int(mon.violations), "monitor_first": int(mon.first),
                "monitor_conservative": bool(mon.conservative),
                "monitor_backup_only": bool(mon.backup_only), "monitor_W": np.asarray(mon.W),
                "monitor_residual": np.asarray(out["residual"])}
        return np.asarray(out["obs"]), float(out["reward"]), terminated, truncated, info

