"""dmps_jax: provably safe RL by Dynamic Model Predictive Shielding in JAX.

Importing the package first caps XLA's CPU code generation below FMA (`dmps_jax.rounding`: the
shields need one float32 rounding of the model in every compilation), then registers the 13
benchmarks with gymnasium (ids in `dmps_jax.wrappers.registration.GYM_IDS`, e.g.
``dmps_jax/single-gate-point-v0``).
"""
from dmps_jax.rounding import configure_xla_flags as _configure_xla_flags

_configure_xla_flags()

from dmps_jax.wrappers.registration import register_envs as _register_envs  # noqa: E402

_register_envs()
