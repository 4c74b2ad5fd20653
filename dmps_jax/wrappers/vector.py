"""A native `gymnasium.vector.VectorEnv` over the vmapped JAX env: N copies in one compiled call.

    envs = gymnasium.make_vec("dmps_jax/single-gate-point-v0", num_envs=64, shield="mps")
    obs, info = envs.reset(seed=0)                     # obs (64, obs_dim)
    obs, reward, terminated, truncated, info = envs.step(actions)   # actions (64, action_dim)

``make_vec``'s default for these ids (``vectorization_mode="vector_entry_point"``). Arguments as
`dmps_jax.wrappers.gymnasium.ShieldedGymEnv` (``shield``, ``critic``, ``actor``, ``planner``),
plus ``num_envs``, ``max_episode_steps`` (the per-copy time limit; ``make_vec`` passes the id's,
the benchmark's own) and ``autoreset_mode``:

- ``"next_step"`` (gymnasium's default): a step that ends a copy's episode returns its last
  observation; the next ``step`` resets that copy (its action is ignored, reward 0,
  terminated = truncated = False) and returns the new episode's first observation.
- ``"same_step"``: the step that ends an episode returns the new episode's first observation,
  with the last one in ``info["final_obs"]`` (and ``info["final_info"]``).

Shielding is batched: MPS vmapped, DMPS through `dmps_jax.shield.dmps_shield_batch` with
``planner_slots`` planner slots (`planner_slot_count`; default ``"auto"``): the planner runs
only for the first few copies that triggered, the others execute their certified fallback and
report ``no_slot``; ``planner_slots=None`` plans for the whole batch whenever a copy
triggers. ``autoreset_mode`` also takes gymnasium's `AutoresetMode` enum. ``info`` holds, per copy,
the keys of the single env (``cost``, ``unsafe``, ``episode_cost``, ``action`` and the shield's
fields) as arrays with a leading axis of ``num_envs`` and gymnasium's ``_key`` masks (False for
copies that were being reset). ``reset(seed=s)`` (an int) seeds the whole batch; ``options``
are not supported. Actions must have shape ``(num_envs, action_dim)``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import jax
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from dmps_jax.envs import canonical_name, make
from dmps_jax.wrappers.registration import MAX_EPISODE_STEPS
from dmps_jax.wrappers.gymnasium import (
    ShieldConfig, check_action, check_not_forked, host_outputs, initial_certificates,
    render_fps, reset_batch, shielded_step_batch, validated_params,
)

AUTORESET_MODES = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP}


def planner_slot_count(slots, num_envs: int) -> int | None:
    """The DMPS planner slots of a batch of ``num_envs`` copies: ``"auto"`` (the default)
    ``min(num_envs, max(4, num_envs // 16))`` (4 for 64 copies, 64 for 1,024: a step where a
    few copies trigger pays a few planner calls, not one per copy), an int >= 1 as given
    (capped at ``num_envs``), or None: no slots, the planner runs for the whole batch whenever
    a copy triggers (`dmps_jax.shield.dmps.dmps_shield_batch`)."""
    if slots is None:
        return None
    if slots == "auto":
        return min(num_envs, max(4, num_envs // 16))
    if isinstance(slots, bool) or not isinstance(slots, (int, np.integer)) or slots < 1:
        raise ValueError(f"planner_slots must be 'auto', None or an int >= 1, got {slots!r}")
    return min(int(slots), num_envs)


class ShieldedVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of one benchmark, stepped together (see the module docstring)."""

    params = validated_params()

    def __init__(self, name: str, num_envs: int = 1, shield: Any = "mps",
                 max_episode_steps: int | None = None, autoreset_mode: str = "next_step",
                 critic=None, actor=None, planner=None, render_mode: str | None = None,
                 planner_slots: int | str | None = "auto"):
        check_not_forked()
        if render_mode is not None:
            raise ValueError("ShieldedVectorEnv does not render (render_mode must be None); "
                             "render single envs with render_mode='rgb_array'")
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if isinstance(autoreset_mode, AutoresetMode):      # gymnasium's enum, as make_vec takes
            autoreset_mode = {v: k for k, v in AUTORESET_MODES.items()}.get(autoreset_mode,
                                                                             autoreset_mode)
        if autoreset_mode not in AUTORESET_MODES:
            raise ValueError(f"autoreset_mode must be one of {tuple(AUTORESET_MODES)} (or "
                             f"gymnasium's AutoresetMode.NEXT_STEP / SAME_STEP), got "
                             f"{autoreset_mode!r}")
        self.env, params = make(name)
        if max_episode_steps is None:
            max_episode_steps = MAX_EPISODE_STEPS[canonical_name(name)]
        if not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive int, got "
                             f"{max_episode_steps!r}")
        self.params = self.env.validate_params(params.replace(max_steps=int(max_episode_steps)))
        shield = ShieldConfig.build(self.env, shield, critic, actor, planner)
        self.num_envs = int(num_envs)
        self.planner_slots = planner_slot_count(planner_slots, self.num_envs)
        if (shield.shield is not None and shield.shield.plans and self.planner_slots
                and getattr(shield.shield, "slots", 0) is None):
            # a planning shield without slots of its own plans in this env's planner slots
            shield = dataclasses.replace(
                shield, shield=dataclasses.replace(shield.shield, slots=self.planner_slots))
        self.shield = shield
        self.render_mode = None
        self.metadata = {"autoreset_mode": AUTORESET_MODES[autoreset_mode],
                         "render_fps": render_fps(params), "render_modes": []}
        self.single_action_space = self.env.action_space(params).to_gymnasium()
        self.single_observation_space = self.env.observation_space(params).to_gymnasium()
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._key = jax.random.PRNGKey(0)
        self._states = None
        self._certs = None   # the shield's certificates of _states
        self._needs_reset = np.zeros(self.num_envs, bool)
        self._episode_cost = np.zeros(self.num_envs, np.float32)

    @property
    def states(self):
        """The copies' current env states (a batched pytree; None before ``reset``)."""
        return self._states

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if options is not None:
            raise ValueError("ShieldedVectorEnv.reset does not take options")
        if seed is not None:
            if not isinstance(seed, (int, np.integer)):
                raise TypeError(f"seed must be an int (it seeds the whole batch), got {seed!r}")
            self._key = jax.random.PRNGKey(int(seed))
        self._key, obs, self._states = reset_batch(self.env, self.params, self._key,
                                                   self.num_envs)
        self._certs = initial_certificates(self.env, self.shield.shield, self.params,
                                           self._states)
        self._needs_reset[:] = False
        self._episode_cost[:] = 0.0
        return np.asarray(obs), {}

    def step(self, actions):
        if self._states is None:
            raise RuntimeError("call reset() before step()")
        actions = check_action(actions, (self.num_envs,), self.env.action_dim)
        same_step = self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        reset = self._needs_reset.copy()
        s = self.shield
        out = shielded_step_batch(self.env, s.shield, self.params, self._states, actions,
                                  self._key, s.critic, s.actor, reset, self._certs)
        self._key, self._certs = out["key"], out["certs"]
        self._states = out["states"] if same_step else out["final_states"]
        host = host_outputs(out)
        term, trunc, unsafe = host["terminated"], host["truncated"], host["unsafe"]
        cost = unsafe.astype(np.float32)
        self._episode_cost = np.where(reset, 0.0, self._episode_cost + cost).astype(np.float32)
        info = self._with_masks({"cost": cost, "unsafe": unsafe,
                                 "episode_cost": self._episode_cost.copy(),
                                 "action": host["action"], **host["shield"]}, ~reset)
        done = term | trunc
        if not same_step:
            self._needs_reset = done
            return host["final_obs"], host["reward"], term, trunc, info
        if done.any():
            info["final_obs"], info["_final_obs"] = host["final_obs"], done
            info["final_info"] = self._with_masks(
                {k: v for k, v in info.items() if not k.startswith("_")}, done)
            info["_final_info"] = done.copy()
            self._episode_cost = np.where(done, 0.0, self._episode_cost).astype(np.float32)
        return host["obs"], host["reward"], term, trunc, info

    @staticmethod
    def _with_masks(info: dict, mask: np.ndarray) -> dict:
        out = {}
        for key, value in info.items():
            out[key] = value
            out[f"_{key}"] = mask.copy()
        return out
