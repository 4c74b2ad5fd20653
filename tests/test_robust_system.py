"""Robust certification of a user's own `System` (``docs/robust.md``): a 1-D double integrator
left of a wall at ``p = 1``, disturbed by ``|w| <= W`` on position and velocity every step.

Its robust backup brakes to a slow leftward creep (``v -> -CREEP``), so the set "creeping left,
left of the wall" is robustly invariant for ever (the creep outruns the disturbance's drift);
the package derives the box bounds of the dynamics (`monotone_box_step`,
`monotone_box_backup_step`). Hypothesis-drawn seeds and disturbance sizes; jitted and vmapped
rollouts with adversarial (full throttle at the wall, the disturbance pushing right) and random
proposals and disturbances never reach the wall; the nominal shield of the braking system under
the same disturbance does. `affine_box_step` encloses random affine maps.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmps_jax.shield import mps_shield
from dmps_jax.envs.system import (
    affine_box_step, make_system, monotone_box_backup_step, monotone_box_step,
)

DT, WALL, CREEP = 0.1, 1.0, 0.05


def dynamics(s, a, params):
    return jnp.stack([s[0] + s[1] * DT, jnp.clip(s[1] + a[0] * DT, -1.0, 1.0)])


def is_safe(s, params):
    return s[0] < WALL


def creep_backup(s, params):
    return jnp.clip(-(s[1:2] + CREEP) / DT, -1.0, 1.0)


def creeping(s, params):
    return jnp.abs(s[1] + CREEP) <= 1e-3


def box_is_safe(lo, hi, params):
    return hi[0] < WALL


def box_is_stable(lo, hi, W, params):
    """Left of the wall, within one backup step of the creep, and moving left faster than the
    position disturbance pushes right (so ``hi[0]`` never grows): invariant, since one backup
    step brings every speed to ``-CREEP +- W_v``."""
    return ((hi[0] < WALL) & (lo[1] >= -CREEP - DT) & (hi[1] <= -CREEP + DT)
            & (hi[1] * DT + W[0] + 1e-5 <= 0.0))


ROBUST = make_system(dynamics, is_safe, creeping, creep_backup, action_dim=1, backup_horizon=30,
                     disturbance_dim=2, box_step=monotone_box_step(dynamics),
                     box_backup_step=monotone_box_backup_step(dynamics, creep_backup),
                     box_is_safe=box_is_safe, box_is_stable=box_is_stable)
NOMINAL = make_system(dynamics, is_safe, lambda s, p: jnp.abs(s[1]) <= 1e-3,
                      lambda s, p: jnp.clip(-s[1:2] / DT, -1.0, 1.0), action_dim=1,
                      backup_horizon=30)


def rollout(system, robust):
    def one(key, W, adversarial):
        def step(s, k):
            k1, k2 = jax.random.split(k)
            prop = jnp.where(adversarial, jnp.ones(1), jax.random.uniform(k1, (1,), minval=-1,
                                                                           maxval=1))
            action, info = mps_shield(system, None, s, prop,
                                      disturbance=W if robust else None)
            w = jnp.where(adversarial, W, jax.random.uniform(k2, (2,), minval=-1, maxval=1) * W)
            s = dynamics(s, action, None) + w
            return s, (s, info.fallback_certified, info.triggered)
        return jax.lax.scan(step, jnp.zeros(2), jax.random.split(key, 200))[1]
    return jax.jit(jax.vmap(one, in_axes=(0, None, 0)))


RUN_ROBUST, RUN_NOMINAL = rollout(ROBUST, True), rollout(NOMINAL, False)
ADV = jnp.arange(8) % 2 == 0


@settings(max_examples=3)
@given(seed=st.integers(0, 2**31 - 1), w=st.sampled_from([1e-4, 1e-3, 3e-3]))
def test_robust_user_system_never_reaches_the_wall(seed, w):
    W = jnp.full((2,), w, jnp.float32)
    states, fallback, triggered = RUN_ROBUST(jax.random.split(jax.random.PRNGKey(seed), 8), W, ADV)
    assert float(states[..., 0].max()) < WALL
    assert bool(fallback.all()) and bool(triggered.any())
    assert float(states[..., 0].max()) > 0.5        # it did get close: not over-cautious


def test_nominal_user_system_fails_under_the_same_disturbance():
    W = jnp.full((2,), 1e-3, jnp.float32)
    states, _, _ = RUN_NOMINAL(jax.random.split(jax.random.PRNGKey(0), 8), W, ADV)
    assert float(states[..., 0].max()) >= WALL


def test_affine_box_step_encloses_random_affine_maps():
    rng = np.random.default_rng(0)
    A, B, c = rng.normal(size=(3, 3)), rng.normal(size=(3, 2)), rng.normal(size=3)
    box_step = jax.jit(affine_box_step(A, B, c))
    W = jnp.asarray([1e-3, 0.0, 2e-2], jnp.float32)
    for _ in range(20):
        m, r = rng.normal(size=3), rng.uniform(0, 0.5, 3)
        a = rng.uniform(-1, 1, 2)
        lo, hi = box_step(jnp.asarray(m - r, jnp.float32), jnp.asarray(m + r, jnp.float32),
                          jnp.asarray(a, jnp.float32), W, None)
        xs = jnp.asarray(m - r + rng.uniform(size=(64, 3)) * 2 * r, jnp.float32)
        ws = jnp.asarray(rng.uniform(-1, 1, (64, 3)), jnp.float32) * W
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        nxt = xs @ f32(A).T + f32(B) @ f32(a) + f32(c) + ws
        assert bool(jnp.all((nxt >= lo) & (nxt <= hi)))


def test_incomplete_robust_bounds_are_refused():
    with pytest.raises(ValueError, match="all of box_step"):
        make_system(dynamics, is_safe, creeping, creep_backup, action_dim=1, disturbance_dim=2,
                    box_step=monotone_box_step(dynamics))
    with pytest.raises(NotImplementedError, match="robust certification"):
        mps_shield(NOMINAL, None, jnp.zeros(2), jnp.zeros(1), disturbance=1e-3)
    with pytest.raises(ValueError, match="shape"):
        mps_shield(ROBUST, None, jnp.zeros(2), jnp.zeros(1), disturbance=jnp.zeros(3))
