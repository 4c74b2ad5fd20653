"""A `gymnasium.Env` around any of the 13 benchmarks, optionally MPS-shielded.

    env = ShieldedGymEnv("double-gates+-point", shield="mps")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(agent_action)

For agents that are not written in JAX. Each call runs one jitted step (compiled once per
instance). ``shield="mps"`` passes every action through `dmps_jax.shield.mps_shield` (non-finite
actions are replaced by the backup action and flagged, finite ones clipped to [-1, 1]);
``shield=None`` applies the env's own clamp (`dmps_jax.envs.sanitize_action`). ``info`` holds
``triggered``, ``reason`` (a code of `dmps_jax.shield.recoverable`), ``unsafe`` and the executed
``action``. Episodes end with gymnasium's terminated/truncated; call ``reset`` afterwards.
"""
from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs import make
from dmps_jax.shield import mps_shield


class ShieldedGymEnv(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, name: str, shield: str | None = "mps", render_mode: str | None = None):
        if shield not in ("mps", None):
            raise ValueError(f"shield must be 'mps' or None, got {shield!r}")
        self.env, self.params = make(name)
        self.shield, self.render_mode = shield, render_mode
        d = self.env.action_dim
        self.action_space = gym.spaces.Box(-1.0, 1.0, (d,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.env.obs_dim,), np.float32)
        env, params = self.env, self.params

        def step(key, state, action):
            if shield == "mps":
                action, info = mps_shield(env, params, state, action)
                triggered, reason = info.triggered, info.reason
            else:
                triggered, reason = jnp.array(False), jnp.array(0, jnp.int32)
            obs, nxt, r, term, trunc, env_info = env.step(key, state, action, params)
            return (env_info["final_obs"], env_info["final_state"], r, term, trunc,
                    env_info["unsafe"], triggered, reason, action)

        self._step = jax.jit(step)
        self._reset = jax.jit(lambda key: env.reset(key, params))
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._reset(k)
        return np.asarray(obs), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, np.float32).reshape(self.env.action_dim)
        self._key, k = jax.random.split(self._key)
        obs, self._state, r, term, trunc, unsafe, trig, reason, executed = self._step(
            k, self._state, jnp.asarray(action))
        info = {"triggered": bool(trig), "reason": int(reason), "unsafe": bool(unsafe),
                "action": np.asarray(executed)}
        return np.asarray(obs), float(r), bool(term), bool(trunc), info

    def render(self):
        from dmps_jax.envs.render import render_state
        fig = render_state(self.env, self._state, self.params)
        fig.canvas.draw()
        image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        import matplotlib.pyplot as plt
        plt.close(fig)
        return image
