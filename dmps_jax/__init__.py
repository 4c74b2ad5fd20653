"""dmps_jax: provably safe RL by Dynamic Model Predictive Shielding in JAX.

Importing the package registers the 13 benchmarks with gymnasium (ids in
`dmps_jax.wrappers.registration.GYM_IDS`, e.g. ``dmps_jax/single-gate-point-v0``).
"""
from dmps_jax.wrappers.registration import register_envs as _register_envs

_register_envs()
