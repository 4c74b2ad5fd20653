"""Every non-finite value counts (`dmps_jax.envs.base.all_finite`): a complex state leaf holding
NaN or inf makes a user's `System` state unsafe and never certified, even where the user's own
``is_safe`` / ``stable`` would pass it; a leaf with no notion of finiteness is refused."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs.base import all_finite
from dmps_jax.shield import certify_state, mps_shield
from dmps_jax.shield.recoverable import UNSAFE_NEXT, check_recoverable
from dmps_jax.envs.system import make_system

DT, WALL = 0.1, 1.0
NAN, INF = float("nan"), float("inf")


# a point in the plane as complex numbers: z the position, v the velocity; the user's checks
# look at the real parts only, so they would pass a NaN or inf imaginary part
def dynamics(s, a, params):
    z, v = s["z"], s["v"]
    # a[1] = 1 drives the imaginary velocity to +inf (a successor that is not finite)
    dv = a[0] + 1j * (a[1] / (1.0 - a[1]))
    return {"z": z + v * DT, "v": (v + dv * DT).astype(jnp.complex64)}


def is_safe(s, params):
    return jnp.real(s["z"]) < WALL


def stable(s, params):
    return jnp.abs(jnp.real(s["v"])) <= 1e-3


def backup(s, params):
    return jnp.stack([jnp.clip(-jnp.real(s["v"]) / DT, -1.0, 1.0), jnp.float32(0.0)])


SYSTEM = make_system(dynamics, is_safe, stable, backup, action_dim=2, backup_horizon=30)


def state(z, v=0.0):
    return {"z": jnp.complex64(z), "v": jnp.complex64(v)}


@pytest.mark.parametrize("bad", [complex(0, NAN), complex(NAN, 0), complex(0, INF),
                                 complex(-INF, 0), complex(NAN, NAN)])
def test_non_finite_complex_state_is_unsafe_and_never_certified(bad):
    for s in (state(bad), state(0.0, bad)):
        assert not bool(all_finite(s))
        assert not bool(SYSTEM.is_safe(s, None))
        assert not bool(SYSTEM.is_stable(s, None))
        rec = certify_state(SYSTEM, None, s)
        assert not bool(rec.certified) and int(rec.reason) == UNSAFE_NEXT


def test_finite_complex_state_is_certified():
    s = state(0.2 + 0.5j, 0.0)
    assert bool(all_finite(s)) and bool(certify_state(SYSTEM, None, s).certified)


def test_a_proposal_into_a_non_finite_complex_state_is_never_entered():
    s = state(0.0)
    a = jnp.array([0.0, 1.0])                    # the successor's imaginary velocity is +inf
    assert not bool(all_finite(dynamics(s, a, None)))
    assert not bool(check_recoverable(SYSTEM, None, s, a).certified)
    action, info = jax.jit(lambda s, a: mps_shield(SYSTEM, None, s, a))(s, a)
    assert bool(info.triggered) and bool(info.fallback_certified)
    np.testing.assert_array_equal(np.asarray(action), np.asarray(backup(s, None)))
    assert bool(all_finite(dynamics(s, action, None)))


def test_leaves_without_finiteness_are_refused():
    assert bool(all_finite({"n": jnp.int32(3), "b": jnp.bool_(True), "u": np.uint8(7)}))
    assert not bool(all_finite((1.0, complex(0, NAN))))     # Python scalars count too
    for leaf in (jax.random.key(0), "text", np.array(["a"])):
        with pytest.raises(TypeError, match="neither floating, complex, integer nor bool"):
            all_finite({"x": jnp.float32(0.0), "odd": leaf})
    with pytest.raises(TypeError, match="key"):
        SYSTEM.is_safe({"z": jnp.complex64(0), "v": jnp.complex64(0),
                        "k": jax.random.key(0)}, None)
