"""The robust certificate's time limit is reported before it expires (``docs/robust.md``,
"Reporting the time limit before it expires"): `certify_box`'s ``time_limited`` and the
shields' ``ShieldInfo.fallback_time_limited`` are True on every step whose certificate rests on
the episode's time limit, from the episode's first step, and False where the robust stable set
holds for ever; the deterministic model reports None."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs import make
from dmps_jax.shield import mps_shield
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.protocol import make_shield
from dmps_jax.shield.recoverable import check_fallback

W = 1e-4


def _start(name):
    env, params = make(name)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    return env, params, state


@pytest.mark.parametrize("name, limited", [("obstacle", True), ("single-gate-point", True),
                                           ("road", False)])
def test_check_reports_time_limited_certificates(name, limited):
    env, params, state = _start(name)
    rec = jax.jit(lambda s: check_fallback(env, params, s, disturbance=W))(state)
    assert bool(rec.certified)
    assert bool(rec.time_limited) is limited          # at step 0: long before the limit
    assert check_fallback(env, params, state).time_limited is None   # deterministic model


def test_uncertified_is_not_time_limited():
    env, params, state = _start("mount-car")          # its start is never certified robustly
    rec = check_fallback(env, params, state, disturbance=W)
    assert not bool(rec.certified) and not bool(rec.time_limited)


def test_at_the_limit_the_flag_still_says_so():
    """At the time limit the drift allowance is zero, so a braked, clear box passes
    `box_is_stable`; the certificate covers nothing after it, and the flag says so."""
    env, params, state = _start("obstacle")
    late = state.replace(steps=jnp.asarray(params.max_steps, state.steps.dtype))
    rec = check_fallback(env, params, late, disturbance=W)
    assert bool(rec.certified) and bool(rec.time_limited)


@jax.jit
def _robust_rollout(proposals):
    env, params, state = _start("obstacle")

    def step(c, a):
        s, key = c
        key, k = jax.random.split(key)
        action, info = mps_shield(env, params, s, a, disturbance=W)
        _, s2, *_ = env.step(k, s, action, params, W)          # the disturbed system
        return (s2, key), (info.fallback_certified, info.fallback_time_limited, s2.steps)

    return jax.lax.scan(step, (state, jax.random.PRNGKey(1)), proposals)[1]


def test_mps_reports_it_on_every_step():
    certified, limited, steps = _robust_rollout(jnp.ones((60, 2)))
    assert np.all(certified) and np.all(limited)
    assert np.any(steps < 5) and np.any(steps > 20)   # the first steps of an episode too


def test_shields_surface_it():
    env, params, state = _start("obstacle")
    a = jnp.zeros(2)
    _, nominal = mps_shield(env, params, state, a)
    assert nominal.fallback_time_limited is None
    _, robust = make_shield("mps", disturbance=W)(env, params, state, a)
    assert bool(robust.fallback_time_limited)
    q = jax.tree_util.Partial(lambda obs, act: jnp.float32(0.0))
    pi = jax.tree_util.Partial(lambda obs: jnp.zeros(2))
    _, info = dmps_shield(env, params, state, a, q, pi, jax.random.PRNGKey(0),
                          planner=ShootingPlanner(horizon=1, num_candidates=4, num_iters=1),
                          disturbance=W)
    assert bool(info.fallback_time_limited)
    road, rparams, rstate = _start("road")
    _, info = mps_shield(road, rparams, rstate, jnp.zeros(road.action_dim), disturbance=W)
    assert not bool(info.fallback_time_limited)
