"""Shields around a user's own dynamics (`dmps_jax.shield.system`): a 1-D double integrator that
must stay left of a wall, driven by hypothesis-drawn (garbage included) proposals."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra import numpy as hnp

from dmps_jax.shield import certify_state, mps_shield
from dmps_jax.shield.system import make_system

DT, WALL = 0.1, 1.0


def dynamics(s, a, params):
    p, v = s
    return jnp.stack([p + v * DT, jnp.clip(v + a[0] * DT, -1.0, 1.0)])


def is_safe(s, params):
    return jnp.all(jnp.isfinite(s)) & (s[0] < WALL)


def stable(s, params):
    return jnp.abs(s[1]) <= 1e-3


def backup(s, params):
    return jnp.clip(-s[1:2] / DT, -1.0, 1.0)


SYSTEM = make_system(dynamics, is_safe, stable, backup, action_dim=1, backup_horizon=30)


@jax.jit
def shielded_rollout(proposals):
    def step(s, a):
        action, info = mps_shield(SYSTEM, None, s, a)
        s = dynamics(s, action, None)
        return s, (s, certify_state(SYSTEM, None, s).certified, info.triggered)
    return jax.lax.scan(step, jnp.zeros(2), proposals)[1]


@given(hnp.arrays(np.float32, (80, 1), elements=st.one_of(
    st.floats(-1, 1, width=32), st.sampled_from([np.nan, np.inf, -np.inf, 50.0, 1.0]))))
def test_custom_system_shield_is_safe(proposals):
    states, certified, _ = shielded_rollout(jnp.asarray(proposals))
    assert bool(jnp.all(states[:, 0] < WALL))
    assert bool(jnp.all(certified))


def test_full_throttle_triggers_and_stops_before_wall():
    states, _, triggered = shielded_rollout(jnp.ones((80, 1)))
    assert bool(jnp.any(triggered))
    assert float(states[:, 0].max()) > 0.5  # it did get close: the shield is not over-cautious
    assert float(states[:, 0].max()) < WALL


def test_system_validates_its_inputs():
    with pytest.raises(TypeError):
        make_system(None, is_safe, stable, backup, action_dim=1)
    with pytest.raises(ValueError):
        make_system(dynamics, is_safe, stable, backup, action_dim=0)
    with pytest.raises(NotImplementedError, match="reward"):
        SYSTEM.reward(jnp.zeros(2), jnp.zeros(1), jnp.zeros(2), None)
