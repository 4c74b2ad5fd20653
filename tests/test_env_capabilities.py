"""The envs' optional capabilities: robust certification is a mixin (`RobustEnv`), not methods
of `SafeEnv` that raise. Claims: `SafeEnv` has none of the robust methods; every benchmark is a
`RobustEnv` with ``disturbance_dim > 0`` and its family's pieces in `dmps_jax.envs.robust`; an
env without the capability (the MJX reacher, a `System` without box bounds) is refused by the
robust shield with the one ``NotImplementedError``."""
from __future__ import annotations

import jax.numpy as jnp
import pytest

from dmps_jax.envs.base import SafeEnv
from dmps_jax.envs.registry import BENCHMARKS, make
from dmps_jax.envs.robust import RobustEnv, disturbance_box, supports_robust


ROBUST_METHODS = ("agent_vector", "with_agent_vector", "disturb", "box_step", "box_backup_step",
                  "box_is_safe", "box_is_stable", "_monotone_image", "_box_out")


def test_safe_env_has_no_robust_methods():
    assert not [m for m in ROBUST_METHODS if hasattr(SafeEnv, m)]
    assert SafeEnv.disturbance_dim == 0


@pytest.mark.parametrize("name", BENCHMARKS)
def test_every_benchmark_is_robust_by_its_familys_mixin(name):
    env, params = make(name)
    assert isinstance(env, RobustEnv) and supports_robust(env) and env.disturbance_dim > 0
    family = {c.__module__ for c in type(env).__mro__ if c.__module__.startswith(
        "dmps_jax.envs.robust.")}
    assert family, type(env).__mro__
    assert disturbance_box(env, 0.0, params).shape == (env.disturbance_dim,)


def test_an_env_without_the_capability_is_refused_with_one_error():
    from dmps_jax.envs.system import make_system
    plain = make_system(lambda s, a, p: s + a, lambda s, p: jnp.all(jnp.abs(s) < 1),
                        lambda s, p: jnp.all(s == 0), lambda s, p: -s, action_dim=1)
    assert isinstance(plain, RobustEnv) and not supports_robust(plain)
    with pytest.raises(NotImplementedError, match="robust certification .* not available"):
        disturbance_box(plain, 0.1)
    from dmps_jax.envs.mjx_reacher import MjxReacher
    reacher = MjxReacher()
    assert not isinstance(reacher, RobustEnv) and not supports_robust(reacher)
    with pytest.raises(NotImplementedError, match="robust certification .* not available"):
        disturbance_box(reacher, 0.1)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_continuous_time_pieces_come_from_the_familys_module(name):
    """The gate, obstacle and box tasks judge the motion between samples with their family's
    mixin of `dmps_jax.envs.continuous`; road, road2d and mount-car (convex safe sets, linear
    motion) keep `SafeEnv`'s default."""
    env, _ = make(name)
    where = type(env).is_safe_between.__module__
    if name in ("road", "road2d", "mount-car"):
        assert type(env).is_safe_between is SafeEnv.is_safe_between
    else:
        assert where.startswith("dmps_jax.envs.continuous."), where


def test_gate_benchmarks_are_their_table_rows():
    """Each gate benchmark is its `GATE_BENCHMARKS` row composed with the gate task and its
    agent's robust mixin: the constants come from the row, the agent from its kinematics."""
    from dmps_jax.envs.dynamics import CAR, POINT
    from dmps_jax.envs.gates import GATE_BENCHMARKS, _GateEnv
    from dmps_jax.envs.robust.dynamic import AGENT_ROBUST
    for row in GATE_BENCHMARKS:
        env, params = make(row.name)
        cls = type(env)
        assert cls.__name__ == row.reference_class and cls.__bases__ == (
            AGENT_ROBUST[row.kinematics.name], _GateEnv)
        assert env.kinematics is row.kinematics and env.car == (row.kinematics is CAR)
        assert env.backup_horizon == row.backup_horizon and env.n_hazards == len(row.rings)
        assert env.obs_dim == (4 if row.kinematics is POINT else 6) + 2 * len(row.rings)
        assert [tuple(map(float, r)) for r in zip(params.inner_radii, params.outer_radii)] \
            == [tuple(float(jnp.float32(v)) for v in r) for r in row.rings]
