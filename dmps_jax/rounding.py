"""One float32 rounding per operation on the CPU: reproducible arithmetic, not the guarantee.

XLA's CPU backend contracts a multiply feeding an add into one fused multiply-add (one rounding
instead of two) wherever its code generator chooses, and the choice differs between
compilations of the same function and between CPU models. The shields do not depend on it: they
commit the successor they certified (`dmps_jax.shield.certificate`, ``docs/safety.md``), so no
state is computed twice. What the flag buys is reproducibility: without contraction every XLA CPU
elementwise operation is rounded once, as IEEE specifies, so the planner's batched look-ahead
equals the executed steps bit for bit and a training run gives the same numbers on another x86
CPU (the golden trainer values of the tests were recorded under it).

`configure_cpu_rounding()` (also `dmps_jax.configure_cpu_rounding`) caps XLA's CPU instruction
set at AVX, the last x86 level without FMA instructions, by appending ``--xla_cpu_max_isa=AVX``
to ``os.environ["XLA_FLAGS"]``. It is an explicit call, like numpyro's
``set_host_device_count``: importing `dmps_jax` changes nothing outside the package. XLA reads
the flag when JAX starts its first backend (the first computation, not ``import jax``), so call
it first thing in a program; this package's entry points do (``experiments``, ``benchmarks``,
``examples``, the notebooks' first cell, ``tests/conftest.py``), and child processes inherit
it. It leaves ``XLA_FLAGS`` alone when it already names ``xla_cpu_max_isa``, on a machine that
is not x86-64, and when ``DMPS_JAX_ALLOW_FMA=1`` is set (the user's choice: faster, and just as
safe), and raises ``RuntimeError`` when a JAX backend
is already running (the flag could no longer act). Its cost is measured by
``benchmarks/bench_rounding.py`` (``benchmarks/results/rounding_cpu.md``).

`fma_contraction()` tests the running backend: True when it contracts (the flag was not set
before JAX started, was overridden, or the backend is a GPU, whose compiler always contracts);
``provenance.json`` records the result.
"""
from __future__ import annotations

import functools
import os
import platform
import sys

FLAG = "--xla_cpu_max_isa=AVX"
OPT_OUT = "DMPS_JAX_ALLOW_FMA"


def _backend_started() -> bool:
    """Whether JAX has started a backend in this process (then XLA has read its flags). Never
    imports jax nor starts a backend itself."""
    if "jax" not in sys.modules:
        return False
    bridge = sys.modules.get("jax._src.xla_bridge")
    if bridge is None:
        return False
    started = getattr(bridge, "backends_are_initialized", None)
    if callable(started):
        return bool(started())
    return bool(getattr(bridge, "_backends", None))


def configure_cpu_rounding(environ=None) -> bool:
    """One float32 rounding per operation on XLA's CPU backend: append `FLAG` to
    ``environ["XLA_FLAGS"]`` (default ``os.environ``, read when JAX starts its first backend)
    unless `OPT_OUT` is ``"1"``, ``XLA_FLAGS`` names ``xla_cpu_max_isa`` already, or the machine
    is not x86-64. Returns whether it appended.

    Call it before the process's first JAX computation (importing jax and dmps_jax first is
    fine). With the default ``environ``, if a JAX backend is already running it raises
    ``RuntimeError`` instead (the flag could no longer act; restart the process, or set
    ``XLA_FLAGS`` before it starts). Another mapping (e.g. the environment of a child process
    about to be started) is only edited."""
    own = environ is None
    environ = os.environ if own else environ
    flags = environ.get("XLA_FLAGS", "")
    if environ.get(OPT_OUT) == "1" or "xla_cpu_max_isa" in flags:
        return False
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    if own and _backend_started():
        raise RuntimeError(
            "dmps_jax.configure_cpu_rounding() was called after JAX started a backend in this "
            f"process, so {FLAG} can no longer take effect: call it before the first JAX "
            f"computation, or start the process with XLA_FLAGS={FLAG} (or {OPT_OUT}=1 to allow "
            "FMA contraction knowingly)")
    environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True


@functools.lru_cache(maxsize=None)
def fma_contraction() -> bool:
    """Whether the default JAX backend contracts ``v + a * c`` into one rounding (compiles one
    tiny probe once per process, eagerly even when called while a function is being traced;
    imports jax)."""
    import jax
    import numpy as np

    rng = np.random.default_rng(0)
    v = rng.uniform(-1.0, 1.0, 1024).astype(np.float32)
    a = rng.uniform(-1.0, 1.0, 1024).astype(np.float32)
    c = np.float32(0.1)
    with jax.ensure_compile_time_eval():
        got = np.asarray(jax.jit(lambda v, a: v + a * c)(v, a))
    return bool(np.any(got != v + a * c))
