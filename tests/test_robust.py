"""Robust certification under a bounded additive disturbance (``docs/robust.md``).

- enclosures: on random boxes near every hazard, every disturbed successor of every sampled
  state of the box lies in `box_step` / `box_backup_step`'s box; every state of a box that
  `box_is_safe` accepts is safe under the float64 oracle; a robustly stable box is safe and its
  backup box is robustly stable again (the set is invariant);
- rollouts: the robust MPS shield, under a random and an adversarial disturbance (each
  component at its bound towards the nearest hazard) with random and steer-into-hazard
  proposals, enters no unsafe state (float64 oracle, the disturbed transitions replayed) and its
  fallback is always certified; the nominal shield under the same disturbance fails;
  DMPS the same way (shorter, ``-m slow``); the nominal-fails check runs with ``-m slow``
  (the default run shows it on a user's system, ``tests/test_robust_system.py``);
- refusals: bad disturbance boxes, continuous + robust, a planner without the option (a system
  without robust certification: ``tests/test_robust_system.py``). The car benchmarks and
  mount-car: ``tests/test_robust_cars.py``.

Quick envs run by default; the others with ``-m slow``.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmps_jax.envs import make
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.planners.mcts import MCTSPlanner
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.recoverable import check_recoverable
from robust_harness import disturbed_shield, make_disturbed_rollout, oracle_unsafe

ROBUST = ("obstacle", "obstacle2", "road", "road2d", "dynamic-obstacles-point",
          "single-gate-point", "double-gates-point", "double-gates+-point")
QUICK = ("obstacle",)
W = 1e-3


def by_speed(names):
    return [n if n in QUICK else pytest.param(n, marks=pytest.mark.slow) for n in names]


def sample_boxes(env, params, n, seed=0):
    """``n`` random boxes (lo, hi states) near the hazards, of half widths up to 0.02 in
    position and 0.05 in speed, random hazard angles and step counts."""
    rng = np.random.default_rng(seed)
    f = np.float32
    if env.name in ("obstacle", "obstacle2"):
        x0, x1, y0, y1 = env.box
        c = np.stack([rng.uniform(x0 - 0.3, x1 + 0.3, n), rng.uniform(y0 - 0.3, y1 + 0.3, n),
                      rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n)], 1)
    elif env.name in ("road", "road2d"):
        k = env.action_dim
        c = np.concatenate([rng.uniform(0, 3, (n, k)), rng.uniform(-10.5, 10.5, (n, k))], 1)
    else:
        hazard = rng.uniform(-np.pi, np.pi, (n, env.n_hazards))
        if hasattr(params, "orbit_centers"):
            obst = (np.asarray(params.orbit_centers)[None] + float(params.orbit_radius)
                    * np.stack([np.cos(hazard), np.sin(hazard)], -1))
            ang = rng.uniform(-np.pi, np.pi, n)
            pos = (obst[np.arange(n), rng.integers(0, 6, n)]
                   + rng.uniform(0.15, 0.6, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1))
        else:
            mid = 0.5 * (np.asarray(params.inner_radii) + np.asarray(params.outer_radii))
            r = mid[rng.integers(0, len(mid), n)] + rng.uniform(-0.3, 0.3, n)
            ang = rng.uniform(-np.pi, np.pi, n)
            pos = r[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        vel = np.where(rng.uniform(size=(n, 1)) < 0.5, rng.uniform(-0.1, 0.1, (n, 2)),
                       rng.uniform(-1, 1, (n, 2)))
        c = np.concatenate([pos, vel], 1)
    half = rng.uniform(0, 1, c.shape) * np.where(np.arange(c.shape[1]) < c.shape[1] // 2,
                                                 0.02, 0.05)
    half *= rng.uniform(size=(n, 1)) < 0.7          # 30% point boxes
    steps = rng.integers(0, int(params.max_steps), n).astype(np.int32)
    _, s0 = env.reset(jax.random.PRNGKey(0), params)

    def state(x, i):
        s = s0.replace(steps=jnp.asarray(steps[i]))
        if hasattr(s0, "pos"):
            s = s.replace(hazard=jnp.asarray(hazard[i], f))
        return env.with_agent_vector(s, jnp.asarray(x, f))

    lo = [state(c[i] - half[i], i) for i in range(n)]
    hi = [state(c[i] + half[i], i) for i in range(n)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    return stack(lo), stack(hi)


@functools.lru_cache(maxsize=None)
def enclosure_fn(name):
    """Compiled once per env: for boxes and per box K sampled states, actions and
    disturbances: (inside box_step, inside box_backup_step, box safe, box stable, stable
    box's backup box stable, sampled states)."""
    env, params = make(name)
    Wv = jnp.full((env.disturbance_dim,), W, jnp.float32)

    def one(lo, hi, u, a, sw):
        xl, xh = env.agent_vector(lo), env.agent_vector(hi)
        xs = xl + u * (xh - xl)                                   # (K, n) states in the box
        pts = jax.vmap(lambda x: env.with_agent_vector(lo, x))(xs)
        w = sw * Wv                                               # (K, n)
        step_lo, step_hi = env.box_step(lo, hi, a, Wv, params)
        back_lo, back_hi = env.box_backup_step(lo, hi, Wv, params)

        def inside(s, blo, bhi):
            x = env.agent_vector(s)
            return jnp.all((x >= env.agent_vector(blo)) & (x <= env.agent_vector(bhi)))

        succ = jax.vmap(lambda s, wi: env.disturb(env.dynamics(s, a, params), wi))(pts, w)
        back = jax.vmap(lambda s, wi: env.disturb(
            env.dynamics(s, env.backup_action(s, params), params), wi))(pts, w)
        in_step = jnp.all(jax.vmap(lambda s: inside(s, step_lo, step_hi))(succ))
        in_back = jnp.all(jax.vmap(lambda s: inside(s, back_lo, back_hi))(back))
        stable = env.box_is_stable(lo, hi, Wv, params)
        return (in_step, in_back, env.box_is_safe(lo, hi, params), stable,
                env.box_is_stable(back_lo, back_hi, Wv, params), pts)

    return jax.jit(jax.vmap(one))


@pytest.mark.parametrize("name", by_speed(ROBUST))
def test_box_enclosures_are_sound(name):
    from oracle import ORACLES, jax_state_to_dict

    env, params = make(name)
    n, k = 256, 8
    lo, hi = sample_boxes(env, params, n)
    rng = np.random.default_rng(1)
    u = jnp.asarray(np.concatenate([np.zeros((n, 1, env.disturbance_dim)),
                                    np.ones((n, 1, env.disturbance_dim)),
                                    rng.uniform(size=(n, k - 2, env.disturbance_dim))], 1),
                    jnp.float32)
    a = jnp.asarray(rng.uniform(-1, 1, (n, env.action_dim)), jnp.float32)
    sw = jnp.asarray(np.where(rng.uniform(size=(n, k, env.disturbance_dim)) < 0.5,
                              np.sign(rng.uniform(-1, 1, (n, k, env.disturbance_dim))),
                              rng.uniform(-1, 1, (n, k, env.disturbance_dim))), jnp.float32)
    in_step, in_back, safe, stable, stable_next, pts = (np.asarray(x) if i < 5 else x for i, x in
                                                        enumerate(enclosure_fn(name)(
                                                            lo, hi, u, a, sw)))
    assert in_step.all() and in_back.all(), (name, (~in_step).sum(), (~in_back).sum())
    assert 0.1 * n < safe.sum() < n, safe.sum()           # not vacuous either way
    assert stable.sum() > 0 and np.all(safe[stable]) and np.all(stable_next[stable])
    oracle = ORACLES[name]
    for i in np.flatnonzero(safe):
        for j in range(k):
            assert oracle.safe(jax_state_to_dict(pts, (i, j))), (name, i, j)


STEPS, BATCH = 120, 8


@functools.lru_cache(maxsize=None)
def rollout_fn(name, shield, steps=STEPS, batch=BATCH):
    """Compiled once per (env, shield); ``W`` is traced. Episodes last ``steps / 2`` (resets
    inside the rollout; road / road2d keep their 100)."""
    env, params = make(name)
    if env.name not in ("road", "road2d"):
        params = params.replace(max_steps=steps // 2)
    fn = disturbed_shield(env, params, shield)
    run = make_disturbed_rollout(env, params, fn, steps, batch)
    modes = jnp.arange(batch) % 2

    def go(seed, w):
        return jax.device_get(run(jax.random.PRNGKey(seed), modes,
                                  (jnp.arange(batch) // 2) % 2, w))
    return go


@pytest.mark.parametrize("name", by_speed(ROBUST))
@settings(max_examples=2)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([0.1, 0.5, 1.0]))
def test_robust_mps_never_unsafe_under_disturbance(name, seed, scale):
    """Half of the rollouts steer into the nearest hazard, half propose at random; half are
    disturbed adversarially, half at random, with ``W = scale * 1e-3``."""
    out = rollout_fn(name, "robust")(seed, scale * W)
    assert not np.asarray(out["unsafe"]).any()
    assert np.asarray(out["fallback"]).all()
    assert np.asarray(out["triggered"]).any()                 # the shield had work to do
    assert oracle_unsafe(name, out) == 0


#: envs where the nominal shield is shown to fail under the same disturbance
NOMINAL_FAILS = ("obstacle", "dynamic-obstacles-point")


@pytest.mark.slow       # the default run shows it on a user system (test_robust_system.py)
@pytest.mark.parametrize("name", NOMINAL_FAILS)
def test_nominal_mps_fails_under_disturbance(name):
    out = rollout_fn(name, "nominal")(3, W)
    assert np.asarray(out["unsafe"]).any()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["obstacle", "dynamic-obstacles-point"])
@settings(max_examples=3)
@given(seed=st.integers(0, 2**31 - 1))
def test_robust_dmps_never_unsafe_under_disturbance(name, seed):
    out = rollout_fn(name, "dmps", 60, 4)(seed, W)
    assert not np.asarray(out["unsafe"]).any()
    assert np.asarray(out["fallback"]).all()
    assert oracle_unsafe(name, out) == 0


def test_bad_disturbances_are_refused():
    env, params = make("obstacle")
    _, s = env.reset(jax.random.PRNGKey(0), params)
    a = jnp.zeros(2)
    with pytest.raises(ValueError, match="shape"):
        check_recoverable(env, params, s, a, disturbance=jnp.zeros(3))
    with pytest.raises(ValueError, match="finite and >= 0"):
        check_recoverable(env, params, s, a, disturbance=-1e-3)
    with pytest.raises(ValueError, match="finite and >= 0"):
        check_recoverable(env, params, s, a, disturbance=jnp.nan)
    with pytest.raises(ValueError, match="velocity disturbance"):
        check_recoverable(env, params, s, a, disturbance=0.1)
    with pytest.raises(ValueError, match="continuous"):
        check_recoverable(env, params, s, a, continuous=True, disturbance=W)
    pi = jax.tree_util.Partial(lambda obs: jnp.zeros(2))
    q = jax.tree_util.Partial(lambda obs, act: jnp.float32(0))
    with pytest.raises(TypeError, match="MCTSPlanner"):
        dmps_shield(env, params, s, a, q, pi, jax.random.PRNGKey(0), MCTSPlanner(),
                    disturbance=W)
    with pytest.raises(ValueError, match="continuous"):
        dataclasses.replace(ShootingPlanner(), continuous=True).plan(
            env, params, s, q, pi, jax.random.PRNGKey(0), disturbance=W)


def test_train_config_safety_options():
    from dmps_jax.train.config import make_config
    c = make_config("obstacle", "mps", disturbance=1e-3)
    assert c.disturbance == 1e-3 and not c.continuous
    assert make_config("single-gate-point", "dmps", continuous=True).continuous
    assert make_config("single-gate-car", "mps", disturbance=1e-3).disturbance == 1e-3
    with pytest.raises(ValueError, match="sample-time only"):
        make_config("obstacle", "mps", disturbance=1e-3, continuous=True)
    with pytest.raises(ValueError, match=">= 0"):
        make_config("obstacle", "mps", disturbance=-1.0)
    with pytest.raises(ValueError, match="velocity disturbance"):
        make_config("obstacle", "mps", disturbance=0.5)
