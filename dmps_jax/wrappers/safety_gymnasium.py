"""Safety-Gymnasium-style envs: ``step`` returns ``(obs, reward, cost, terminated, truncated,
info)``, ``cost`` as its own return, as Safety-Gymnasium's envs and OmniSafe's adapters expect.

    from dmps_jax.wrappers.safety_gymnasium import make_safety_env, make_safety_vec
    env = make_safety_env("double-gates+-point", shield="dmps")   # any gymnasium.make kwarg
    obs, info = env.reset(seed=0)
    obs, reward, cost, terminated, truncated, info = env.step(action)
    envs = make_safety_vec("single-gate-point", num_envs=64)       # costs: shape (64,)
    obs, rewards, costs, terminateds, truncateds, infos = envs.step(actions)

The conventions of Safety-Gymnasium 1.0's wrappers (``safety_gymnasium.wrappers``):
`SafetyEnv` is its ``Gymnasium2SafetyGymnasium`` over the registered gymnasium env
(`dmps_jax.wrappers.gymnasium.ShieldedGymEnv`, with gymnasium's ``TimeLimit``): ``cost`` is
``info["cost"]`` (1.0 if the state entered is unsafe, else 0.0), a Python float. Safety-Gymnasium's
own envs keep no ``cost`` key in ``info`` (their ``SafetyGymnasium2Gymnasium`` puts it back and
warns when one is there), so here ``info`` loses it too: ``SafetyGymnasium2Gymnasium(env)``
gives back the gymnasium env's step exactly. Everything else of ``info`` is the gymnasium
env's (``unsafe``, ``episode_cost``, ``action``, the shield's fields). The vector env
(`SafetyVectorEnv`) returns ``costs`` as a float64 array of shape ``(num_envs,)``, as
Safety-Gymnasium's vector envs do, and drops ``cost`` / ``_cost`` from ``infos``.

Shielding and stepping are the gymnasium wrappers' own (`shielded_step_batch`: the shield's
certified successor is committed, its certificate threaded), so the 6-tuple changes only the
shape of what is returned. Nothing is registered: the gymnasium ids stay
`dmps_jax.wrappers.registration.GYM_IDS`.

Tested against Safety-Gymnasium's own conversion wrappers where the package is installed
(tests/test_wrappers_safety_gymnasium.py; its release 1.0.0 pins gymnasium 0.28 and pygame
2.1.0, which has no wheel for Python 3.11, so it installs only without its dependencies), and
against the documented contract always.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from dmps_jax.wrappers.registration import gym_id


class SafetyEnv(gym.Wrapper):
    """A gymnasium env whose ``info`` holds ``cost`` with Safety-Gymnasium's 6-tuple ``step``."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        if "cost" not in info:
            raise ValueError("the wrapped env's info has no 'cost' (Safety-Gymnasium needs one)")
        cost = float(info.pop("cost"))
        return obs, reward, cost, terminated, truncated, info


class SafetyVectorEnv(gym.vector.VectorWrapper):
    """A gymnasium vector env whose ``infos`` hold ``cost`` with the 6-tuple ``step``."""

    def step(self, actions):
        obs, rewards, terminateds, truncateds, infos = self.env.step(actions)
        infos = dict(infos)
        if "cost" not in infos:
            raise ValueError("the wrapped env's infos have no 'cost' (Safety-Gymnasium needs "
                             "one)")
        costs = np.asarray(infos.pop("cost"), np.float64)
        infos.pop("_cost", None)
        return obs, rewards, costs, terminateds, truncateds, infos


def make_safety_env(name: str, **kwargs) -> SafetyEnv:
    """``gymnasium.make`` of the benchmark ``name`` (a name, alias or gymnasium id; kwargs as
    `ShieldedGymEnv`'s: ``shield``, ``max_episode_steps``, ...) with the 6-tuple ``step``."""
    return SafetyEnv(gym.make(_env_id(name), **kwargs))


def make_safety_vec(name: str, num_envs: int = 1, **kwargs) -> SafetyVectorEnv:
    """``gymnasium.make_vec`` of the benchmark ``name`` (kwargs as
    `dmps_jax.wrappers.vector.ShieldedVectorEnv`'s) with the 6-tuple ``step``."""
    return SafetyVectorEnv(gym.make_vec(_env_id(name), num_envs, **kwargs))


def _env_id(name: str) -> str:
    return name if name.startswith("dmps_jax/") else gym_id(name)
