"""Robust certification of the car benchmarks and mount-car: interval trigonometry
(``docs/robust.md``).

- interval functions: `cos_range` / `sin_range` contain the float64 function on a dense grid of
  every drawn interval and the float32 one at drawn points (intervals across extrema, at large
  headings, of width >= 2 pi); the float32 ``cos`` / ``sin`` error is far below `TRIG_PAD`;
  `mul_range` contains the products;
- enclosures (the key soundness test): on random boxes near the hazards (headings across
  extrema and up to 300 rad, turn rates straddling 0), every disturbed successor of every
  sampled state, computed by the env in float32 *and* by the float64 oracle (``tests/oracle.py``)
  plus the disturbance, lies in `box_step`'s and `box_backup_step`'s boxes; every sampled state
  of a box `box_is_safe` accepts is safe under the oracle; a robustly stable box is safe and (the
  cars) its backup box is robustly stable (mount-car's stable set is the goal, terminal);
- rollouts (``-m slow``: each compiles for ~40 s): robust MPS under the adversarial and the
  random disturbance of ``tests/robust_harness.py`` enters no unsafe state (float64 oracle,
  replayed), the fallback always certified on the cars; the nominal shield under the same
  disturbance enters unsafe states on all five; robust DMPS (shooting planner) on two cars.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmps_jax.envs import make
from dmps_jax.envs.interval import TRIG_PAD, cos_range, mul_range, sin_range
from robust_harness import disturbed_shield, make_disturbed_rollout, oracle_unsafe

CARS = ("dynamic-obstacles-car", "single-gate-car", "double-gates-car", "double-gates+-car")
ENVS = CARS + ("mount-car",)
#: run by default (one compile each, a few seconds); the rest with ``-m slow``
QUICK = ("single-gate-car", "mount-car")
W = 1e-3


def by_speed(names, quick=QUICK):
    return [n if n in quick else pytest.param(n, marks=pytest.mark.slow) for n in names]


# ------------------------------------------------------------------ interval functions
def draw_intervals(rng, n):
    """``n`` float32 intervals: small and large centres, widths from 0 to beyond 2 pi, a
    quarter of them with an end exactly at a float32 extremum of cos or sin."""
    c = np.where(rng.uniform(size=n) < 0.7, rng.uniform(-7, 7, n), rng.uniform(-1e3, 1e3, n))
    w = np.where(rng.uniform(size=n) < 0.5, rng.uniform(0, 0.1, n), rng.uniform(0, 7, n))
    lo, hi = c - w / 2, c + w / 2
    at = rng.uniform(size=n) < 0.25
    k = rng.integers(-8, 8, n) * (np.pi / 2)
    lo = np.where(at & (rng.uniform(size=n) < 0.5), k, lo)
    hi = np.where(at, np.maximum(hi, lo), hi)
    hi = np.where(at & (rng.uniform(size=n) < 0.5), lo, hi)            # degenerate at k pi/2
    return lo.astype(np.float32), np.maximum(hi, lo).astype(np.float32)


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_interval_trig_contains_the_function(seed):
    rng = np.random.default_rng(seed)
    lo, hi = draw_intervals(rng, 2000)
    grid = (lo.astype(np.float64)[:, None]
            + np.linspace(0, 1, 257)[None] * (hi.astype(np.float64) - lo)[:, None])
    pts = (lo[:, None] + rng.uniform(size=(2000, 16)).astype(np.float32)
           * (hi - lo)[:, None]).astype(np.float32)
    pts = np.clip(pts, lo[:, None], hi[:, None])
    for f64, f32, rng_fn in ((np.cos, jnp.cos, cos_range), (np.sin, jnp.sin, sin_range)):
        rlo, rhi = (np.asarray(x, np.float64) for x in jax.jit(rng_fn)(lo, hi))
        exact = f64(grid)
        assert np.all(exact >= rlo[:, None]) and np.all(exact <= rhi[:, None])
        val = np.asarray(jax.jit(f32)(pts), np.float64)
        assert np.all(val >= rlo[:, None]) and np.all(val <= rhi[:, None])
        # not vacuous: within 2 TRIG_PAD of the exact range (the grid's own miss of an
        # extremum is below (width / 256)^2)
        slack = 2.1 * TRIG_PAD + ((hi.astype(np.float64) - lo) / 256) ** 2
        assert np.all(rhi - exact.max(1) <= slack) and np.all(exact.min(1) - rlo <= slack)


def test_float32_trig_error_is_far_below_the_pad():
    x = np.random.default_rng(0).uniform(-1e4, 1e4, 200_000).astype(np.float32)
    for f64, f32 in ((np.cos, jnp.cos), (np.sin, jnp.sin)):
        err = np.abs(np.asarray(jax.jit(f32)(x), np.float64) - f64(x.astype(np.float64)))
        assert err.max() < TRIG_PAD / 10, err.max()


def test_mul_range_contains_products():
    rng = np.random.default_rng(0)
    a, b = np.sort(rng.normal(size=(2, 2, 1000)), axis=1).astype(np.float32)
    plo, phi = (np.asarray(x, np.float64) for x in mul_range(a[0], a[1], b[0], b[1]))
    u, v = rng.uniform(size=(2, 1000, 32))
    x = a[0][:, None] + u * (a[1] - a[0])[:, None]
    y = b[0][:, None] + v * (b[1] - b[0])[:, None]
    p = x * y
    assert np.all(p >= plo[:, None] - 1e-6) and np.all(p <= phi[:, None] + 1e-6)


# ---------------------------------------------------------------------- box enclosures
def sample_boxes(env, params, n, seed):
    """``n`` random boxes (lo, hi states) near the hazards. Cars: positions as for the point
    (near an obstacle or a ring), headings in [-pi, pi] or up to +-300 rad with half widths up
    to 0.05 (a fifth up to 2, across extrema), speeds in [-1, 1], turn rates in [-2 pi, 2 pi]
    or within 0.3 of 0 (straddling the backup's switch). mount-car: p in [-1.1, 0.7], v in
    [-0.07, 0.07]. 30% point boxes."""
    rng = np.random.default_rng(seed)
    f = np.float32
    hazard = None
    if env.name == "mount-car":
        c = np.stack([rng.uniform(-1.1, 0.7, n), rng.uniform(-0.07, 0.07, n)], 1)
        half = rng.uniform(size=c.shape) * np.array([0.02, 0.002])
    else:
        hazard = rng.uniform(-np.pi, np.pi, (n, env.n_hazards))
        ang = rng.uniform(-np.pi, np.pi, n)
        if hasattr(params, "orbit_centers"):
            obst = (np.asarray(params.orbit_centers)[None] + float(params.orbit_radius)
                    * np.stack([np.cos(hazard), np.sin(hazard)], -1))
            pos = (obst[np.arange(n), rng.integers(0, 6, n)]
                   + rng.uniform(0.15, 0.6, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1))
        else:
            mid = 0.5 * (np.asarray(params.inner_radii) + np.asarray(params.outer_radii))
            r = mid[rng.integers(0, len(mid), n)] + rng.uniform(-0.3, 0.3, n)
            pos = r[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        theta = np.where(rng.uniform(size=n) < 0.8, rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(-300, 300, n))
        v = np.where(rng.uniform(size=n) < 0.5, rng.uniform(-0.1, 0.1, n), rng.uniform(-1, 1, n))
        om = np.where(rng.uniform(size=n) < 0.3, rng.uniform(-0.3, 0.3, n),
                      rng.uniform(-2 * np.pi, 2 * np.pi, n))
        c = np.concatenate([pos, np.stack([theta, v, om], 1)], 1)
        half = rng.uniform(size=c.shape) * np.array([0.02, 0.02, 0.05, 0.05, 0.1])
        half[:, 2] = np.where(rng.uniform(size=n) < 0.2, rng.uniform(0, 2, n), half[:, 2])
    half *= rng.uniform(size=(n, 1)) < 0.7          # 30% point boxes
    steps = rng.integers(0, int(params.max_steps), n).astype(np.int32)
    _, s0 = jax.jit(lambda k: env.reset(k, params))(jax.random.PRNGKey(0))
    s = jax.tree_util.tree_map(lambda a: np.broadcast_to(np.asarray(a), (n,) + a.shape), s0)
    s = s.replace(steps=steps)
    if hazard is not None:
        s = s.replace(hazard=hazard.astype(f))
    return (env.with_agent_vector(s, (c - half).astype(f)),       # pose / x: no ops
            env.with_agent_vector(s, (c + half).astype(f)))


@functools.lru_cache(maxsize=None)
def enclosure_fn(name):
    """Compiled once per env: per box and K sampled states, actions and disturbances: (float32
    successors inside box_step / box_backup_step, the boxes, box safe, box stable, stable
    box's backup box stable, sampled states, the backup actions)."""
    env, params = make(name)

    def one(lo, hi, u, a, sw, Wv):
        xl, xh = env.agent_vector(lo), env.agent_vector(hi)
        xs = jnp.clip(xl + u * (xh - xl), xl, xh)                     # (K, n) states in the box
        pts = jax.vmap(lambda x: env.with_agent_vector(lo, x))(xs)
        w = sw * Wv
        step = env.box_step(lo, hi, a, Wv, params)
        back = env.box_backup_step(lo, hi, Wv, params)

        def inside(s, box):
            x = env.agent_vector(s)
            return jnp.all((x >= env.agent_vector(box[0])) & (x <= env.agent_vector(box[1])))

        backup_a = jax.vmap(lambda s: env.backup_action(s, params))(pts)
        succ = jax.vmap(lambda s, wi: env.disturb(env.dynamics(s, a, params), wi))(pts, w)
        bsucc = jax.vmap(lambda s, b, wi: env.disturb(env.dynamics(s, b, params), wi))(
            pts, backup_a, w)
        in_step = jnp.all(jax.vmap(lambda s: inside(s, step))(succ))
        in_back = jnp.all(jax.vmap(lambda s: inside(s, back))(bsucc))
        boxes = tuple(env.agent_vector(b) for b in (*step, *back))
        return (in_step, in_back, boxes, env.box_is_safe(lo, hi, params),
                env.box_is_stable(lo, hi, Wv, params),
                env.box_is_stable(back[0], back[1], Wv, params), pts, backup_a)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, None)))


def check_enclosures(name, seed, n=128, k=8):
    from oracle import ORACLES, jax_state_to_dict

    env, params = make(name)
    lo, hi = sample_boxes(env, params, n, seed)
    rng = np.random.default_rng(seed + 1)
    d = env.disturbance_dim
    u = np.concatenate([np.zeros((n, 1, d)), np.ones((n, 1, d)), rng.uniform(size=(n, k - 2, d))],
                       1)
    a = rng.uniform(-1, 1, (n, env.action_dim))
    sw = np.where(rng.uniform(size=(n, k, d)) < 0.5, np.sign(rng.uniform(-1, 1, (n, k, d))),
                  rng.uniform(-1, 1, (n, k, d)))
    Wv = jnp.full((d,), W, jnp.float32)
    in_step, in_back, boxes, safe, stable, stable_next, pts, backup_a = enclosure_fn(name)(
        lo, hi, jnp.asarray(u, jnp.float32), jnp.asarray(a, jnp.float32),
        jnp.asarray(sw, jnp.float32), Wv)
    in_step, in_back, safe, stable, stable_next = (np.asarray(x) for x in (
        in_step, in_back, safe, stable, stable_next))
    boxes = [np.asarray(b, np.float64) for b in boxes]
    assert in_step.all() and in_back.all(), (name, (~in_step).sum(), (~in_back).sum())
    assert 0.05 * n < safe.sum() < n, safe.sum()          # not vacuous either way
    assert np.all(safe[stable])
    if name != "mount-car":      # mount-car's stable set is the goal, which ends the episode
        assert np.all(stable_next[stable])
    oracle = ORACLES[name]
    pts = jax.device_get(pts)
    w = np.asarray(sw, np.float64) * W
    field = "x" if name == "mount-car" else "pose"
    for i in range(n):
        for j in range(k):
            s = jax_state_to_dict(pts, (i, j))
            for act, (blo, bhi) in ((a[i], boxes[:2]), (oracle.backup(s), boxes[2:])):
                nxt = oracle.step(s, np.asarray(act, np.float64))[0][field] + w[i, j]
                assert np.all((nxt >= blo[i]) & (nxt <= bhi[i])), (name, i, j, nxt, blo[i], bhi[i])
            if safe[i]:
                assert oracle.safe(s), (name, i, j)
    return stable.sum()


@pytest.mark.parametrize("name", by_speed(ENVS))
@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**20))
def test_box_enclosures_contain_float32_and_float64_images(name, seed):
    check_enclosures(name, seed)


@pytest.mark.parametrize("name", by_speed(ENVS, ()))
def test_some_boxes_are_robustly_stable(name):
    """Not vacuous: the stable-set closure is exercised (cars: slow boxes clear of the hazard
    regions; mount-car: boxes in the goal)."""
    assert sum(check_enclosures(name, s) for s in range(3)) > 0


# ---------------------------------------------------------------------------- rollouts
STEPS, BATCH = 120, 8


@functools.lru_cache(maxsize=None)
def rollout_fn(name, shield, steps=STEPS):
    """Compiled once per (env, shield: "robust" / "nominal" MPS, "dmps" robust DMPS with a
    shooting planner); ``W`` traced; episodes of ``steps / 2`` (mount-car keeps its 999)."""
    env, params = make(name)
    if name != "mount-car":
        params = params.replace(max_steps=steps // 2)
    fn = disturbed_shield(env, params, shield)
    run = make_disturbed_rollout(env, params, fn, steps, BATCH)
    modes = jnp.arange(BATCH) % 2
    return lambda seed, w: jax.device_get(run(jax.random.PRNGKey(seed), modes,
                                              (jnp.arange(BATCH) // 2) % 2, w))


@pytest.mark.slow
@pytest.mark.parametrize("name", ENVS)
@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([0.1, 1.0]))
def test_robust_mps_never_unsafe_under_disturbance(name, seed, scale):
    """Half of the rollouts steer into the nearest hazard, half propose at random; half are
    disturbed adversarially, half at random, with ``W = scale * 1e-3``."""
    out = rollout_fn(name, "robust")(seed, scale * W)
    assert not np.asarray(out["unsafe"]).any()
    if name != "mount-car":        # mount-car's start is not robustly certifiable (docs)
        assert np.asarray(out["fallback"]).all()
    assert np.asarray(out["triggered"]).any()
    assert oracle_unsafe(name, out) == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ENVS)
def test_nominal_mps_fails_under_disturbance(name):
    """The nominal shield under the same disturbance (W = 1e-3) enters unsafe states on each
    of the five."""
    assert np.asarray(rollout_fn(name, "nominal")(3, W)["unsafe"]).any()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["single-gate-car", "dynamic-obstacles-car"])
@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_robust_dmps_never_unsafe_under_disturbance(name, seed):
    out = rollout_fn(name, "dmps", 60)(seed, W)
    assert not np.asarray(out["unsafe"]).any()
    assert np.asarray(out["fallback"]).all()
    assert oracle_unsafe(name, out) == 0


def test_disturbance_relations():
    """The car's speed disturbance must not outrun its brake (index 3 of the pose); mount-car
    (no brake) has no such relation."""
    from dmps_jax.envs.robust import disturbance_box
    env, params = make("single-gate-car")
    with pytest.raises(ValueError, match="velocity disturbance"):
        disturbance_box(env, jnp.asarray([0, 0, 0, 0.06, 0], jnp.float32), params)
    assert disturbance_box(env, jnp.asarray([1, 1, 1, 0.04, 1], jnp.float32), params).shape == (5,)
    env, params = make("mount-car")
    assert disturbance_box(env, 1e-3, params).shape == (2,)
