"""Shields around a user's own dynamics (`dmps_jax.envs.system`): a 1-D double integrator that
must stay left of a wall, driven by hypothesis-drawn (garbage included) proposals."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra import numpy as hnp

from dmps_jax.shield import certify_state, mps_shield
from dmps_jax.envs.system import make_system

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


def test_non_finite_states_are_never_safe_whatever_is_safe_says():
    """A careless ``is_safe`` that returns True for NaN: a finite action whose successor is NaN
    is still not certified, and the shield replaces it."""
    nan_dyn = lambda s, a, params: jnp.where(a[0] > 0.5, jnp.nan, 1.0) * dynamics(s, a, params)
    careless = make_system(nan_dyn, lambda s, params: s[0] < WALL + 100, stable, backup,
                           action_dim=1, backup_horizon=30)
    nan_state = jnp.array([jnp.nan, 0.0])
    assert not bool(careless.is_safe(nan_state, None))
    assert not bool(careless.reference_stable(nan_state, None))
    action, info = mps_shield(careless, None, jnp.zeros(2), jnp.ones(1))
    assert bool(info.triggered) and float(action[0]) == 0.0
    assert bool(info.fallback_certified)


@pytest.mark.parametrize("bad,match", [
    (lambda s, params: (s[0] < WALL).astype(jnp.int32), "boolean scalar, got .*int32"),
    (lambda s, params: s[0] - WALL, "boolean scalar, got .*float32"),
    (lambda s, params: s < WALL, r"boolean scalar, got shape \(2,\)"),
    (lambda s, params: 1, "boolean scalar, got int"),
])
def test_predicates_must_return_a_boolean_scalar(bad, match):
    for system in (make_system(dynamics, bad, stable, backup, action_dim=1),
                   make_system(dynamics, is_safe, bad, backup, action_dim=1)):
        with pytest.raises(TypeError, match=match):
            jax.jit(lambda s, a: mps_shield(system, None, s, a))(jnp.zeros(2), jnp.zeros(1))


def test_python_bool_predicates_work():
    """A plain Python bool is read as the bool it is (``~True`` would be -2, truthy)."""
    always = make_system(dynamics, lambda s, params: True, lambda s, params: True, backup,
                         action_dim=1)
    action, info = mps_shield(always, None, jnp.zeros(2), jnp.full((1,), 0.3))
    assert not bool(info.triggered) and float(action[0]) == pytest.approx(0.3)


def test_backup_of_the_wrong_shape_is_refused():
    wrong = make_system(dynamics, is_safe, stable, lambda s, params: jnp.zeros(3), action_dim=1)
    with pytest.raises(ValueError, match="shape"):
        mps_shield(wrong, None, jnp.zeros(2), jnp.zeros(1))


def test_fallback_from_an_uncertified_start_is_reported():
    """Started inside the wall's braking distance at full speed (not through the shield), the
    proposal and the fallback both fail, and ShieldInfo says the fallback is uncertified."""
    _, info = mps_shield(SYSTEM, None, jnp.array([0.95, 1.0]), jnp.ones(1))
    assert bool(info.triggered) and not bool(info.fallback_certified)
    _, info = mps_shield(SYSTEM, None, jnp.zeros(2), jnp.ones(1))
    assert bool(info.fallback_certified)
