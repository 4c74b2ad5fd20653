"""Shared test configuration: hypothesis profiles (derandomized on CI), XLA's persistent
compilation cache, so that a program compiled once (by another xdist worker, or by the many
subprocesses of the runner and grid tests) is loaded rather than compiled again, and one float32
rounding per operation on the CPU (`dmps_jax.configure_cpu_rounding`, before any test starts
JAX: the golden trainer values were recorded under it, and the subprocesses inherit the flag
through ``XLA_FLAGS``; ``DMPS_JAX_ALLOW_FMA=1`` or an explicit ``xla_cpu_max_isa`` overrides
it). The cache is keyed by the program and the compiler's flags, so it never serves another
program; set ``JAX_COMPILATION_CACHE_DIR`` to move it, or to an empty string to turn it off."""
import os
import tempfile

# before jax is imported here or in a subprocess (they inherit the environment)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), "dmps_jax_test_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

from dmps_jax import configure_cpu_rounding  # noqa: E402

# the test session is an entry point: before any JAX computation (XLA reads XLA_FLAGS then)
configure_cpu_rounding()

from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "ci", derandomize=True, deadline=None, max_examples=25, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "dev", deadline=None, max_examples=25,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "thorough", deadline=None, max_examples=500,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))


import subprocess  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture
def tmpfs(tmp_path):
    """A fresh 1 MiB tmpfs mounted at ``tmp_path / "tmpfs"`` (a full disk or, remounted
    read-only, a read-only folder: real OS errors, no patching); skipped where mounting is not
    allowed; unmounted after the test."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if p.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({p.stderr.strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=True)
