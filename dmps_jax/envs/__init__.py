"""The 13 DMPS benchmarks as pure, jittable JAX environments (see `registry.make`)."""
from dmps_jax.envs.base import EnvParams, SafeEnv, sanitize_action, validate_action
from dmps_jax.envs.registry import (
    BENCHMARKS, DYNAMIC_BENCHMARKS, STATIC_BENCHMARKS, canonical_name, env_class, make,
)

__all__ = [
    "BENCHMARKS", "DYNAMIC_BENCHMARKS", "STATIC_BENCHMARKS", "EnvParams", "SafeEnv",
    "canonical_name", "env_class", "make", "sanitize_action", "validate_action",
]
