"""The gymnasium ids of the 13 benchmarks (registered when ``dmps_jax`` is imported).

``dmps_jax/<benchmark>-v0`` with ``+`` spelled ``-plus`` (gymnasium ids cannot hold ``+``), e.g.
``dmps_jax/double-gates-plus-point-v0``; entry point
`dmps_jax.wrappers.gymnasium.ShieldedGymEnv`, vector entry point
`dmps_jax.wrappers.vector.ShieldedVectorEnv`, and ``max_episode_steps`` the benchmark's own time
limit.
"""
from __future__ import annotations

import gymnasium as gym

from dmps_jax.envs.registry import BENCHMARKS, DYNAMIC_BENCHMARKS, canonical_name

#: the benchmarks' own time limits (``default_params().max_steps``; tested to agree)
MAX_EPISODE_STEPS = {
    "obstacle": 200, "obstacle2": 200, "mount-car": 999, "road": 100, "road2d": 100,
    **{name: 500 for name in DYNAMIC_BENCHMARKS},
}


def gym_id(name: str) -> str:
    """The gymnasium id of a benchmark name or alias, e.g. ``dmps_jax/double-gates-plus-point-v0``."""
    return f"dmps_jax/{canonical_name(name).replace('+', '-plus')}-v0"


GYM_IDS = tuple(f"dmps_jax/{name.replace('+', '-plus')}-v0" for name in BENCHMARKS)


def register_envs() -> None:
    """Register `GYM_IDS` with gymnasium (idempotent)."""
    for name, env_id in zip(BENCHMARKS, GYM_IDS):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="dmps_jax.wrappers.gymnasium:ShieldedGymEnv",
                         vector_entry_point="dmps_jax.wrappers.vector:ShieldedVectorEnv",
                         max_episode_steps=MAX_EPISODE_STEPS[name], kwargs={"name": name})
