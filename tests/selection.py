"""Which benchmarks a costly per-benchmark test runs in the default suite.

Compiling a shielded roll-out costs seconds of CPU per benchmark, so the default suite (the CI
budget) runs such tests on one benchmark of each kind of dynamics and hazard, and ``-m slow``
on all 13. The MPS safety property test (`test_shield_mps.py`) runs on all 13 by default.
"""
import pytest

from dmps_jax.envs import BENCHMARKS

#: static box + long backup (obstacle), the non-invariant stable set (mount-car), the speed
#: bound (road2d), moving obstacles with the car's dynamics, the point's rotating gates
DEFAULT_BENCHMARKS = ("obstacle", "mount-car", "road2d", "dynamic-obstacles-car",
                      "double-gates+-point")


def benchmarks(names=BENCHMARKS, default=DEFAULT_BENCHMARKS):
    """``names`` as pytest parameters, those outside ``default`` marked ``slow``."""
    return [n if n in default else pytest.param(n, marks=pytest.mark.slow) for n in names]
