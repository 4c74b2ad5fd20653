"""dmps_jax: provably safe RL by Dynamic Model Predictive Shielding in JAX.

Importing the package registers the 13 benchmarks with gymnasium (ids in
`dmps_jax.wrappers.registration.GYM_IDS`, e.g. ``dmps_jax/single-gate-point-v0``) and changes
nothing else outside it: no environment variable, no attribute of ``jax``.

`configure_cpu_rounding()` (from `dmps_jax.rounding`) is the one process-wide setting, made
explicitly, before the program's first JAX computation: it caps XLA's CPU code generation below
FMA (``--xla_cpu_max_isa=AVX`` appended to ``XLA_FLAGS``) so that every compilation rounds the
model once per float32 operation: reproducible numbers, not the guarantee (the shields commit
the successor they certified, ``docs/safety.md``). The package's own entry
points (``experiments``, ``benchmarks``, ``examples``, the notebooks, the test session) call it.

`register_learner`, `register_shield` and `register_planner` (`dmps_jax.train.registry`,
imported on first use) add a part of your own to the trainer (``docs/trainer_contract.md``).
"""
from dmps_jax.rounding import configure_cpu_rounding  # noqa: F401  (re-exported)
from dmps_jax.wrappers.registration import register_envs as _register_envs

_register_envs()

#: the registration functions of `dmps_jax.train.registry`, imported on first use (importing the
#: trainer's parts is not needed to use an env or a shield)
_REGISTRATION = ("register_learner", "register_shield", "register_planner")


def __getattr__(name):
    if name in _REGISTRATION:
        from dmps_jax.train import registry
        return getattr(registry, name)
    raise AttributeError(f"module 'dmps_jax' has no attribute {name!r}")
