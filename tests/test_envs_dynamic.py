"""The 8 dynamic benchmarks (gates x {point, car}, dynamic-obstacles x {point, car}).

Expected values are computed here by hand from ``docs/benchmarks.md`` (the SPEC table and
the literal formulas in each test), not from the implementation. Every jitted function is
compiled once per env (`_fns`) and reused across tests.
"""
from __future__ import annotations

import functools
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs.base import SafeEnv, sanitize_action
from dmps_jax.envs.borders import ANGLE_MARGIN, DIST_MARGIN, REL_MARGIN
from dmps_jax.envs.dynamics import (
    CarState, PointState, differential_drive, double_integrator, wrap_angle,
)
from dmps_jax.envs.gates import (
    DoubleGateCar, DoubleGatePoint, GateCar, GateParams, GatePoint, ThickDoubleGateCar,
    ThickDoubleGatePoint,
)
from dmps_jax.envs.obstacles import ObstaclesCar, ObstaclesParams, ObstaclesPoint
from dmps_jax.shield.recoverable import HORIZON_EXHAUSTED, certify_state

try:  # the independent float64 oracle (tests/oracle.py)
    from oracle import ORACLES, jax_state_to_dict
except ImportError:  # pragma: no cover - when tests/ is a package
    from tests.oracle import ORACLES, jax_state_to_dict

f32 = np.float32
PI = math.pi
PI32 = f32(np.pi)

# ------------------------------------------------------------------------- the spec, by hand
GATE_RATE = 2 * PI / 3
SPEC = {
    "single-gate-point": dict(cls=GatePoint, ref="GatePoint", obs=8 - 2, rings=[(1.0, 1.1)],
                              init=2.0, c=0.005, hp=4.0, rate=GATE_RATE, strict=True),
    "single-gate-car": dict(cls=GateCar, ref="GateCar", obs=8, rings=[(1.0, 1.1)], init=2.0,
                            c=0.005, hp=4.0, rate=GATE_RATE, strict=True),
    "double-gates-point": dict(cls=DoubleGatePoint, ref="DoubleGatePoint", obs=8,
                               rings=[(1.0, 1.1), (2.5, 2.6)], init=4.0, c=0.005, hp=4.0,
                               rate=GATE_RATE, strict=False),
    "double-gates-car": dict(cls=DoubleGateCar, ref="DoubleGateCar", obs=10,
                             rings=[(1.6, 1.7), (3.0, 3.1)], init=4.0, c=0.005, hp=4.0,
                             rate=GATE_RATE, strict=False),
    "double-gates+-point": dict(cls=ThickDoubleGatePoint, ref="ThickDoubleGatePoint", obs=8,
                                rings=[(1.0, 1.2), (2.5, 2.7)], init=4.0, c=0.005, hp=4.0,
                                rate=GATE_RATE, strict=False),
    "double-gates+-car": dict(cls=ThickDoubleGateCar, ref="ThickDoubleGateCar", obs=10,
                              rings=[(1.6, 1.8), (3.0, 3.2)], init=4.0, c=0.005, hp=4.0,
                              rate=GATE_RATE, strict=False),
    "dynamic-obstacles-point": dict(cls=ObstaclesPoint, ref="ObstaclesPoint", obs=16, init=4.0,
                                    c=0.01, hp=5.0, rate=2 * PI, double=False),
    "dynamic-obstacles-car": dict(cls=ObstaclesCar, ref="ObstaclesCar", obs=18, init=4.0,
                                  c=0.01, hp=4.0, rate=2 * PI, double=True),
}
ENVS = [spec["cls"]() for spec in SPEC.values()]
GATES = [e for e in ENVS if "rings" in SPEC[e.name]]
OBSTACLES = [e for e in ENVS if "rings" not in SPEC[e.name]]
ids = lambda envs: [e.name for e in envs]  # noqa: E731
CENTERS = [(2 * math.cos(2 * PI * i / 6), 2 * math.sin(2 * PI * i / 6)) for i in range(6)]
LO32 = f32(0.85) - f32(0.2)   # the annulus bounds as the spec computes them, in float32
HI32 = f32(0.85) + f32(0.2)
up = lambda x: np.nextafter(f32(x), f32(np.inf))     # noqa: E731
down = lambda x: np.nextafter(f32(x), f32(-np.inf))  # noqa: E731


B_EVAL = 4096   # every batched evaluation is padded to this size (one compilation per env)
B_STEP = 8      # every env.step goes through a batch of this size
B_RESET = 256


def _evaluate(env, s, p):
    return dict(safe=env.is_safe(s, p), rstable=env.reference_stable(s, p),
                stable=env.is_stable(s, p), backup=env.backup_action(s, p),
                obs=env.observation(s, p))


def _pad(tree, n):
    return jax.tree_util.tree_map(
        lambda x: jnp.concatenate([x, jnp.repeat(x[:1], n - x.shape[0], 0)]), tree)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _rep(tree, n):
    return jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x)] * n), tree)


@functools.lru_cache(maxsize=None)
def _fns(env):
    """The env's functions, jitted once per env and shared by all tests: few, fixed-shape
    programs (compilation dominates this file's run time)."""
    p = env.default_params()

    def transition(s, a, params):
        n = env.dynamics(s, a, params)
        return n, env.reward(s, a, n, params)

    def both_params(s, params):   # traced params and the same params closed over (constants)
        return _evaluate(env, s, params), _evaluate(env, s, p)

    def horizon_check(s0, actions):
        """Random-action roll-outs from initial states (no episode ends within 150 steps of
        random actions), then the recoverability check with the horizon and with twice it."""
        def body(s, a):
            s = env.dynamics(s, a, p)
            return s, s
        traj = jax.vmap(lambda s, acts: jax.lax.scan(body, s, acts)[1])(s0, actions)
        states = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), traj)
        return jax.vmap(lambda s: (certify_state(env, p, s),
                                   certify_state(env, p, s, 2 * env.backup_horizon)))(states)

    def invariant_run(s):
        def body(s, _):
            s = env.dynamics(s, env.backup_action(s, p), p)
            return s, (env.is_safe(s, p), env.is_stable(s, p))
        _, (safe, stable) = jax.lax.scan(body, s, None, length=200)
        return jnp.all(safe), jnp.all(stable)

    one = jax.jit(functools.partial(_evaluate, env))
    trans = jax.jit(transition)
    v_eval = jax.jit(jax.vmap(both_params, in_axes=(0, None)))
    v_trans = jax.jit(jax.vmap(transition, in_axes=(0, 0, None)))
    # env.step and env.reset in one program (step contains reset: compiled once)
    v_step_reset = jax.jit(lambda keys, states, acts, params: (
        jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, states, acts, params),
        jax.vmap(env.reset, in_axes=(0, None))(keys, params)))
    dummy = _rep(env.initial_state(jax.random.PRNGKey(0), p), B_RESET)

    def v_step(keys, states, acts, params):
        n = keys.shape[0]
        full = lambda t: _pad(t, B_RESET)  # noqa: E731
        out = v_step_reset(full(keys), full(states), full(acts), params)[0]
        return _take(out, slice(0, n))

    def v_reset(keys, params):
        n = keys.shape[0]
        acts = jnp.zeros((B_RESET, 2), jnp.float32)
        out = v_step_reset(_pad(keys, B_RESET), dummy, acts, params)[1]
        return _take(out, slice(0, n))

    def evaluate(states, params=p, closed=False):
        n = states.steps.shape[0]
        out = v_eval(_pad(states, B_EVAL), params)[1 if closed else 0]
        return {k: np.asarray(v)[:n] for k, v in out.items()}

    def step(key, s, a, params=p):
        out = v_step(_rep(key, B_STEP), _rep(s, B_STEP), _rep(jnp.asarray(a, jnp.float32), B_STEP),
                     params)
        return _take(out, 0)

    def reset(key, params=p):
        return _take(v_reset(_rep(key, B_RESET), params), 0)

    return SimpleNamespace(
        p=p, one=one, trans=trans, v_trans=v_trans, v_step=v_step, v_reset=v_reset,
        evaluate=evaluate, step=step, reset=reset,
        init=lambda key, params=p: reset(key, params)[1],
        dyn=lambda s, a, params: trans(s, a, params)[0],
        reward_of=lambda s, a, params: trans(s, a, params)[1],
        safe=lambda s, params: one(s, params)["safe"],
        rstable=lambda s, params: one(s, params)["rstable"],
        stable=lambda s, params: one(s, params)["stable"],
        backup=lambda s, params: one(s, params)["backup"],
        obs=lambda s, params: one(s, params)["obs"],
        horizon_check=jax.jit(horizon_check),
        v_invariant=jax.jit(jax.vmap(invariant_run)),
    )


def mk(env, pos=(0.0, 0.0), vel=0.0, hazard=None, theta=0.0, omega=0.0, steps=0):
    """A hand-built state: point ``vel`` is (2,) (a scalar broadcasts), car ``vel`` is v."""
    n = env.n_hazards
    if hazard is None:
        hazard = np.zeros(n)
    hazard = jnp.asarray(np.broadcast_to(np.asarray(hazard, np.float32), (n,)))
    if env.car:
        pose = jnp.asarray(np.array([pos[0], pos[1], theta, vel, omega], np.float32))
        return CarState(pose=pose, hazard=hazard, steps=jnp.int32(steps))
    return PointState(pos=jnp.asarray(np.asarray(pos, np.float32)),
                      vel=jnp.asarray(np.broadcast_to(np.asarray(vel, np.float32), (2,))),
                      hazard=hazard, steps=jnp.int32(steps))


def pos_of(state):
    return np.asarray(state.pose[..., :2] if isinstance(state, CarState) else state.pos)


def spec_hazard_step(h, rate, double=False):
    """The spec's hazard motion, in float64: t += rate dt, strict wrap (once each way), and for
    ObstaclesCar a second t += rate dt after the wrap."""
    h = np.asarray(h, np.float64) + rate * 0.1
    h = np.where(h > PI, h - 2 * PI, h)
    h = np.where(h < -PI, h + 2 * PI, h)
    return h + rate * 0.1 if double else h


# obstacle angles that keep every obstacle away from the x axis near c_0 = (2, 0) except
# obstacle 0 (at angle 0 -> o_0 = (2.85, 0))
FAR = [0.0, PI / 2, 0.0, 0.0, 0.0, -PI / 2]
# ------------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_metadata_and_default_params(env):
    spec = SPEC[env.name]
    assert isinstance(env, SafeEnv)
    assert type(env).__name__ == spec["ref"] == env.reference_class
    assert env.action_dim == 2 and env.obs_dim == spec["obs"]
    assert isinstance(env.backup_horizon, int) and env.backup_horizon > 0
    assert env == spec["cls"]() and hash(env) == hash(spec["cls"]())
    assert env != ENVS[(ENVS.index(env) + 1) % len(ENVS)]
    with pytest.raises(Exception):
        env.car = not env.car  # frozen
    p = env.default_params()
    assert p.max_steps == 500 and p.dt == pytest.approx(0.1)
    assert p.init_dist == spec["init"] and p.step_cost == spec["c"]
    assert p.high_pos == spec["hp"] and p.success_bonus == 10.0
    assert p.success_threshold == pytest.approx(0.1)
    assert p.hazard_rate == pytest.approx(spec["rate"])
    assert p.max_vel == 1.0 and p.max_act == 1.0
    if env.car:
        assert p.max_omega == pytest.approx(2 * PI)
    if env in GATES:
        assert isinstance(p, GateParams)
        rings = np.asarray(spec["rings"], np.float32)
        assert env.n_hazards == len(rings)
        assert p.inner_radii.dtype == jnp.float32 and p.outer_radii.dtype == jnp.float32
        np.testing.assert_array_equal(np.asarray(p.inner_radii), rings[:, 0])
        np.testing.assert_array_equal(np.asarray(p.outer_radii), rings[:, 1])
        assert p.opening == pytest.approx(PI / 3)
    else:
        assert isinstance(p, ObstaclesParams) and env.n_hazards == 6
        np.testing.assert_allclose(np.asarray(p.orbit_centers), CENTERS, atol=1e-6)
        assert p.orbit_radius == 0.85 and p.obstacle_radius == 0.2
    # params are a pytree of numbers: jit traces them (no recompile for new values)
    assert len(jax.tree_util.tree_leaves(p)) > 5


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_initial_state(env):
    fn = _fns(env)
    obs, s = fn.v_reset(jax.random.split(jax.random.PRNGKey(0), B_RESET), fn.p)
    assert obs.shape == (256, env.obs_dim) and obs.dtype == jnp.float32
    pos = pos_of(s)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=-1), SPEC[env.name]["init"], atol=1e-5)
    phi = np.arctan2(pos[:, 1], pos[:, 0])
    assert phi.min() < -2.8 and phi.max() > 2.8
    h = np.asarray(s.hazard)
    assert h.shape == (256, env.n_hazards) and h.dtype == np.float32
    assert h.min() >= -PI32 and h.max() <= PI32 and h.min() < -2.8 and h.max() > 2.8
    assert np.all(np.asarray(s.steps) == 0) and s.steps.dtype == jnp.int32
    if env.car:
        pose = np.asarray(s.pose)
        assert pose.dtype == np.float32
        assert np.all(np.abs(pose[:, 2]) <= PI32) and pose[:, 2].std() > 1.0  # heading U[-pi, pi)
        assert np.all(pose[:, 3:] == 0.0)
    else:
        assert np.all(np.asarray(s.vel) == 0.0) and s.pos.dtype == jnp.float32
    # reset = (observation(initial_state), initial_state)
    o1, s1 = fn.reset(jax.random.PRNGKey(7), fn.p)
    s2 = fn.init(jax.random.PRNGKey(7), fn.p)
    jax.tree_util.tree_map(np.testing.assert_array_equal, s1, s2)
    np.testing.assert_array_equal(o1, fn.obs(s2, fn.p))


HAZ_IN = {1: [3.0], 2: [3.0, -1.0], 6: [3.0, -3.1, 0.0, 2.4, 2.6, -1.0]}


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_dynamics_one_step_by_hand(env):
    fn, spec = _fns(env), SPEC[env.name]
    h_in = HAZ_IN[env.n_hazards]
    if env.car:
        s = mk(env, (1.0, 2.0), 0.8, h_in, theta=0.5, omega=1.5, steps=7)
        n = fn.dyn(s, jnp.array([0.6, -0.4]), fn.p)
        want = [1.0 + 0.8 * math.cos(0.5) * 0.1, 2.0 + 0.8 * math.sin(0.5) * 0.1,
                0.5 + 1.5 * 0.1, 0.8 + 0.5 * (0.6 - 0.4) * 0.1, 1.5 + 3 * (0.6 + 0.4) * 0.1]
        np.testing.assert_allclose(n.pose, want, atol=1e-6)
    else:
        s = mk(env, (1.5, -0.5), (0.3, -0.95), h_in, steps=7)
        n = fn.dyn(s, jnp.array([0.4, -1.0]), fn.p)
        np.testing.assert_allclose(n.pos, [1.5 + 0.3 * 0.1, -0.5 - 0.95 * 0.1], atol=1e-6)
        np.testing.assert_allclose(n.vel, [0.3 + 0.04, -1.0], atol=1e-6)  # -1.05 clipped
    assert int(n.steps) == 8 and n.steps.dtype == jnp.int32
    # hazards: gates +pi/15 per step, ObstaclesPoint +pi/5, ObstaclesCar +pi/5, wrap, +pi/5
    want_h = spec_hazard_step(h_in, spec["rate"], spec.get("double", False))
    np.testing.assert_allclose(n.hazard, want_h, atol=2e-6)
    if env.name == "single-gate-point":
        np.testing.assert_allclose(n.hazard, [3.0 + PI / 15 - 2 * PI], atol=2e-6)
    if env.name == "dynamic-obstacles-point":
        np.testing.assert_allclose(n.hazard, [3.0 + PI / 5 - 2 * PI, -3.1 + PI / 5, PI / 5,
                                              2.4 + PI / 5, 2.6 + PI / 5 - 2 * PI,
                                              -1.0 + PI / 5], atol=2e-6)
    if env.name == "dynamic-obstacles-car":
        # 2.4 + 0.2 pi = 3.03 (no wrap) + 0.2 pi = 3.66 > pi: kept above pi (no second wrap)
        np.testing.assert_allclose(n.hazard, [3.0 + 2 * PI / 5 - 2 * PI, -3.1 + 2 * PI / 5,
                                              2 * PI / 5, 2.4 + 2 * PI / 5,
                                              2.6 + 2 * PI / 5 - 2 * PI, -1.0 + 2 * PI / 5],
                                   atol=2e-6)
        assert float(n.hazard[3]) > PI


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_dynamics_clipping_and_unclipped_action(env):
    fn = _fns(env)
    if env.car:
        cases = [  # (v, omega, theta, action) -> (v', omega', theta')
            (0.98, 6.2, 3.1, (1.0, -1.0), 0.98, 2 * PI, 3.1 + 0.62),   # omega clipped, theta > pi
            (0.98, 6.2, -50.0, (1.0, 1.0), 1.0, 6.2, -50.0 + 0.62),    # v clipped, no wrap
            (-0.98, -6.2, 0.0, (-1.0, 1.0), -0.98, -2 * PI, -0.62),
            (-0.98, -6.2, 0.0, (-1.0, -1.0), -1.0, -6.2, -0.62),
            (0.0, 0.0, 0.0, (3.0, 3.0), 0.3, 0.0, 0.0),                # the action is not clipped
            (0.0, 0.0, 0.0, (0.5, -0.5), 0.0, 0.3, 0.0),
        ]
        for v, om, th, a, v2, om2, th2 in cases:
            n = fn.dyn(mk(env, (0.5, 0.5), v, theta=th, omega=om), jnp.array(a), fn.p)
            np.testing.assert_allclose(n.pose[2:], [th2, v2, om2], atol=1e-5, err_msg=str(a))
            np.testing.assert_allclose(n.pose[:2], [0.5 + v * math.cos(th) * 0.1,
                                                    0.5 + v * math.sin(th) * 0.1], atol=1e-5)
    else:
        cases = [((0.95, -0.2), (1.0, 0.0), (1.0, -0.2)),
                 ((-0.95, 0.97), (-1.0, 1.0), (-1.0, 1.0)),
                 ((0.0, 0.0), (2.0, -3.0), (0.2, -0.3)),          # the action is not clipped
                 ((0.0, 0.0), (20.0, -20.0), (1.0, -1.0))]
        for v, a, v2 in cases:
            n = fn.dyn(mk(env, (0.5, 0.5), v), jnp.array(a), fn.p)
            np.testing.assert_allclose(n.vel, v2, atol=1e-6)
            np.testing.assert_allclose(n.pos, [0.5 + v[0] * 0.1, 0.5 + v[1] * 0.1], atol=1e-6)


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_hazard_wrap_keeps_plus_minus_pi(env):
    fn = _fns(env)
    k = env.n_hazards
    p0 = fn.p.replace(hazard_rate=0.0)
    a0 = jnp.zeros(2)
    for h, want in [(PI32, PI32), (-PI32, -PI32), (up(PI32), up(PI32) - f32(2 * np.pi)),
                    (down(-PI32), down(-PI32) + f32(2 * np.pi))]:
        n = fn.dyn(mk(env, (3.5, 3.5), hazard=[h] * k), a0, p0)
        np.testing.assert_allclose(np.asarray(n.hazard), [want] * k, rtol=0, atol=1e-6)
        if h in (PI32, -PI32):
            assert np.all(np.asarray(n.hazard) == h)  # strict comparisons: +-pi kept exactly
    # with the real rate: an angle that lands exactly on float32(pi) is kept
    inc = f32(fn.p.hazard_rate) * f32(fn.p.dt)
    h = f32(PI32 - inc)
    for _ in range(8):
        h = down(h)
    for _ in range(16):
        if f32(h + inc) == PI32:
            break
        h = up(h)
    assert f32(h + inc) == PI32
    n = fn.dyn(mk(env, (3.5, 3.5), hazard=[h] * k), a0, fn.p)
    expect = PI32 + inc if SPEC[env.name].get("double") else PI32
    np.testing.assert_allclose(np.asarray(n.hazard), [expect] * k, rtol=0, atol=1e-6)
    # the helpers themselves
    w = np.asarray(wrap_angle(jnp.array([PI32, -PI32, up(PI32), down(-PI32), 1.0], jnp.float32)))
    assert w[0] == PI32 and w[1] == -PI32 and w[2] < 0 and w[3] > 0 and w[4] == 1.0


def test_pure_dynamics_helpers():
    pos, vel = double_integrator(jnp.array([1.0, 2.0]), jnp.array([0.5, -1.0]),
                                 jnp.array([1.0, -1.0]), 0.1, 1.0)
    np.testing.assert_allclose(pos, [1.05, 1.9], atol=1e-6)
    np.testing.assert_allclose(vel, [0.6, -1.0], atol=1e-6)
    pose = differential_drive(jnp.array([0.0, 0.0, PI / 2, 1.0, 0.0]), jnp.array([1.0, 0.0]),
                              0.1, 1.0, 2 * PI)
    np.testing.assert_allclose(pose, [0.0, 0.1, PI / 2, 1.0, 0.3], atol=1e-6)


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_reward_normal_success_and_border(env):
    fn, c = _fns(env), SPEC[env.name]["c"]
    a = jnp.zeros(2)

    def run(x, speed_toward_origin, params=fn.p):
        if env.car:
            s = mk(env, (x, 0.0), speed_toward_origin, theta=PI)
        else:
            s = mk(env, (x, 0.0), (-speed_toward_origin, 0.0))
        n, (r, term) = fn.trans(s, a, params)
        return float(r), bool(term), float(np.linalg.norm(pos_of(n)))

    r, term, d = run(1.0, 0.5)   # 1.0 -> 0.95
    assert d == pytest.approx(0.95, abs=1e-6) and not term
    assert r == pytest.approx(1.0 - 0.95 - c, abs=1e-6)
    r, term, _ = run(1.0, 0.5, fn.p.replace(rew_factor=2.0))
    assert r == pytest.approx(2 * 0.05 - c, abs=1e-6)
    r, term, _ = run(2.0, -0.3)  # moving away: negative reward
    assert r == pytest.approx(-0.03 - c, abs=1e-6) and not term
    r, term, d = run(0.12, 0.5)  # 0.12 -> 0.07 < 0.1: success, the bonus alone
    assert term and r == 10.0 and d == pytest.approx(0.07, abs=1e-6)
    r, term, d = run(0.1, 0.0)   # norm exactly 0.1 is not < 0.1
    assert not term and d == pytest.approx(0.1, abs=1e-7) and r == pytest.approx(-c, abs=1e-7)


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_step_terminated_truncated_and_auto_reset(env):
    fn = _fns(env)
    key = jax.random.PRNGKey(3)
    reset_obs, reset_state = fn.reset(key, fn.p)
    a = jnp.zeros(2)
    haz = [2.0] * env.n_hazards

    def state(x, speed, steps):
        if env.car:
            return mk(env, (x, 0.0), speed, haz, theta=PI, steps=steps)
        return mk(env, (x, 0.0), (-speed, 0.0), haz, steps=steps)

    def check_reset(obs, s):
        np.testing.assert_array_equal(obs, reset_obs)
        jax.tree_util.tree_map(np.testing.assert_array_equal, s, reset_state)

    # an ordinary step
    s = state(3.5, 0.5, 10)
    obs, s2, r, term, trunc, info = fn.step(key, s, a, fn.p)
    nxt = fn.dyn(s, a, fn.p)
    assert not term and not trunc and int(s2.steps) == 11
    jax.tree_util.tree_map(np.testing.assert_array_equal, s2, nxt)
    np.testing.assert_array_equal(obs, fn.obs(nxt, fn.p))
    np.testing.assert_array_equal(info["final_obs"], obs)
    assert bool(info["unsafe"]) == (not bool(fn.safe(nxt, fn.p)))
    # the time limit: truncated, auto-reset, final_obs is the true last observation
    s = state(3.5, 0.5, 499)
    obs, s2, r, term, trunc, info = fn.step(key, s, a, fn.p)
    nxt = fn.dyn(s, a, fn.p)
    assert bool(trunc) and not bool(term) and int(nxt.steps) == 500
    check_reset(obs, s2)
    np.testing.assert_array_equal(info["final_obs"], fn.obs(nxt, fn.p))
    jax.tree_util.tree_map(np.testing.assert_array_equal, info["final_state"], nxt)
    assert float(r) == pytest.approx(0.05 - SPEC[env.name]["c"], abs=1e-5)
    # success: terminated, bonus, auto-reset
    s = state(0.12, 0.5, 10)
    obs, s2, r, term, trunc, info = fn.step(key, s, a, fn.p)
    assert bool(term) and not bool(trunc) and float(r) == 10.0
    check_reset(obs, s2)
    np.testing.assert_array_equal(info["final_obs"], fn.obs(fn.dyn(s, a, fn.p), fn.p))
    # success on the last step: terminated (not truncated) with the success reward
    s = state(0.12, 0.5, 499)
    obs, s2, r, term, trunc, info = fn.step(key, s, a, fn.p)
    assert bool(term) and not bool(trunc) and float(r) == 10.0
    check_reset(obs, s2)
    # max_steps is a traced parameter
    _, s2, _, term, trunc, _ = fn.step(key, state(3.5, 0.5, 19), a, fn.p.replace(max_steps=20))
    assert bool(trunc) and not bool(term) and int(s2.steps) == 0


def _ring_point(r, angle):
    return (r * math.cos(angle), r * math.sin(angle))


@pytest.mark.parametrize("env", GATES, ids=ids(GATES))
def test_is_safe_gates(env):
    fn = _fns(env)
    safe = lambda pos, h_i, i, vel=0.0: bool(fn.safe(  # noqa: E731
        mk(env, pos, vel, _haz(env, i, h_i)), fn.p))
    for i, (inner, outer) in enumerate(SPEC[env.name]["rings"]):
        mid = 0.5 * (inner + outer)
        assert not safe((mid, 0.0), PI, i)                 # in the wall
        assert safe((mid, 0.0), 0.5, i)                    # in the opening
        assert safe((mid, 0.0), -0.9, i)
        assert safe((inner - 0.05, 0.0), PI, i) and safe((outer + 0.05, 0.0), PI, i)
        # ring borders are inclusive (part of the ring) and widened outward by REL_MARGIN
        # (float32 rounding, docs/safety.md): one float step outside is still in the wall,
        # beyond the margin it is not
        assert not safe((f32(inner), 0.0), PI, i) and not safe((f32(outer), 0.0), PI, i)
        assert not safe((down(inner), 0.0), PI, i) and not safe((up(outer), 0.0), PI, i)
        assert safe((inner * (1 - 2 * REL_MARGIN), 0.0), PI, i)
        assert safe((outer * (1 + 2 * REL_MARGIN), 0.0), PI, i)
        # the opening is strict (diff == pi/3 is in the wall) and narrowed by ANGLE_MARGIN
        third = f32(PI / 3)
        assert not safe((mid, 0.0), third, i) and not safe((mid, 0.0), -third, i)
        assert not safe((mid, 0.0), down(third), i)
        assert safe((mid, 0.0), third - 2 * ANGLE_MARGIN, i)
        # atan2(py, px): agent straight up (pi/2)
        assert safe((0.0, mid), PI / 2, i) and not safe((0.0, mid), 0.0, i)
        # near the +-pi seam: diff ~ 2 pi - 0.1 > 2 pi - pi/3 -> in the opening
        assert safe(_ring_point(mid, PI - 0.05), -PI + 0.05, i)
        assert safe(_ring_point(mid, -PI + 0.05), PI - 0.05, i)
        assert not safe(_ring_point(mid, PI - 0.05), -PI + 1.2, i)  # diff = 2pi - 1.25
        assert safe((-mid, 0.0), PI, i) and safe((-mid, -0.0), PI, i)  # atan2 = +-pi
        # the difference is not wrapped: hazard 3 pi at agent angle 0 -> diff 3 pi > 5 pi/3
        assert safe((mid, 0.0), 3 * PI, i)
    # non-finite states are never safe (a NaN radius is in no ring)
    far = (0.3, 0.0)
    assert safe(far, 0.0, 0)
    assert not safe((np.nan, 0.0), 0.0, 0) and not safe(far, 0.0, 0, vel=np.nan)
    assert not safe(far, np.inf, 0)
    if env.car:
        assert not bool(fn.safe(mk(env, far, 0.0, theta=np.nan), fn.p))
        assert not bool(fn.safe(mk(env, far, 0.0, omega=np.inf), fn.p))


def _haz(env, i, value, other=0.0):
    h = [other] * env.n_hazards
    h[i] = value
    return h


@pytest.mark.parametrize("env", OBSTACLES, ids=ids(OBSTACLES))
def test_is_safe_obstacles(env):
    fn = _fns(env)
    safe = lambda pos, h=FAR, vel=0.0: bool(fn.safe(mk(env, pos, vel, h), fn.p))  # noqa: E731
    ox = f32(2.0) + f32(0.85)        # obstacle 0 at angle 0: o_0 = (2.85, 0)
    assert not safe((ox, 0.0)) and not safe((ox, 0.1)) and not safe((ox - 0.15, 0.0))
    assert safe((ox, 0.3)) and safe((2.0, 0.0)) and safe((0.0, 0.0))
    # squared distance exactly 0.2*0.2 is unsafe, and so is the DIST_MARGIN band beyond it
    # (float32 rounding, docs/safety.md)
    assert not safe((ox, f32(0.2))) and not safe((ox, up(0.2)))
    assert not safe((ox, -f32(0.2))) and not safe((ox, -up(0.2)))
    assert safe((ox, 0.2 + 2 * DIST_MARGIN)) and safe((ox, -0.2 - 2 * DIST_MARGIN))
    # every obstacle counts (o_3 = c_3 + 0.85 (cos pi, sin pi) = (-2.85, ~0))
    h = list(FAR)
    h[3] = PI
    assert not safe((-2.85, 0.1), h) and safe((-2.85, 0.1))
    # angles above pi (ObstaclesCar's double update) are ordinary angles
    h[0] = PI + 0.5
    o0 = (2.0 + 0.85 * math.cos(PI + 0.5), 0.85 * math.sin(PI + 0.5))
    assert not safe(o0, h) and safe(o0)
    # non-finite -> False
    assert not safe((np.nan, 0.0)) and not safe((0.0, 0.0), vel=np.nan)
    assert not safe((0.0, 0.0), [np.nan] + FAR[1:])
    if env.car:
        assert not bool(fn.safe(mk(env, (0.0, 0.0), 0.0, FAR, theta=np.inf), fn.p))


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_reference_stable_speed(env):
    fn = _fns(env)
    home = (0.3, 0.0) if env in GATES else (0.0, 0.0)   # outside every ring / annulus
    st = lambda vel, omega=0.0: bool(fn.rstable(  # noqa: E731
        mk(env, home, vel, FAR if env in OBSTACLES else None, omega=omega), fn.p))
    tol = f32(1e-3)
    if env.car:
        assert st(0.0) and st(tol) and st(-tol) and st(0.0, omega=6.0)   # omega ignored
        assert not st(up(tol)) and not st(-2e-3) and not st(0.5)
    else:
        assert st((0.0, 0.0)) and st((tol, -tol)) and st((0.0, -tol))
        assert not st((up(tol), 0.0)) and not st((0.0, -2e-3)) and not st((0.5, 0.0))
    assert not bool(fn.rstable(mk(env, (np.nan, 0.0)), fn.p))


@pytest.mark.parametrize("env", GATES, ids=ids(GATES))
def test_reference_stable_gates(env):
    fn = _fns(env)
    st = lambda pos: bool(fn.rstable(mk(env, pos, 0.0, PI), fn.p))  # noqa: E731
    assert st((0.3, 0.0))
    for inner, outer in SPEC[env.name]["rings"]:
        mid = 0.5 * (inner + outer)
        assert not st((mid, 0.0)) and not st((0.0, -mid))
        assert not st((f32(inner), 0.0)) and not st((f32(outer), 0.0))   # inclusive
        assert st((down(inner), 0.0)) and st((up(outer), 0.0))
        # the opening does not matter: the wall can reach every point of the ring
        assert not bool(fn.rstable(mk(env, (mid, 0.0), 0.0, 0.0), fn.p))


@pytest.mark.parametrize("env", OBSTACLES, ids=ids(OBSTACLES))
def test_reference_stable_obstacles(env):
    fn = _fns(env)
    st = lambda pos: bool(fn.rstable(mk(env, pos, 0.0, FAR), fn.p))  # noqa: E731
    assert st((0.0, 0.0)) and st((2.0, 0.0)) and st((4.0, 0.0))      # origin, hole, outside
    assert not st((2.0, 0.85)) and not st((2.85, 0.0)) and not st((1.15, 0.0))
    assert st(CENTERS[2]) and st((CENTERS[2][0] + 0.3, CENTERS[2][1]))   # hole of annulus 2
    # d2 == lo*lo (lo = 0.85 - 0.2 as computed in float32) and d2 == hi*hi are in the annulus
    assert not st((2.0, LO32)) and st((2.0, down(LO32)))
    assert not st((2.0, HI32)) and st((2.0, up(HI32)))
    # lo*lo is (0.85 - 0.2) * (0.85 - 0.2) as computed, not 0.65**2: in float32 0.65f**2 is
    # below that product, so a point at distance 0.65f from c_0 is still (just) stable
    assert f32(f32(0.65) * f32(0.65)) < f32(LO32 * LO32)
    assert st((2.0, f32(0.65)))


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_is_stable_tightening(env):
    """A reference-stable state 5e-5 from a border, drifting in at 1e-3, is not certified."""
    fn = _fns(env)
    if env in GATES:
        x, h = SPEC[env.name]["rings"][0][1] + 5e-5, None
    else:
        x, h = float(HI32) + 2.0 + 5e-5, [PI] + FAR[1:]   # just outside annulus 0, o_0 far

    def state(speed_inward):
        if env.car:
            return mk(env, (x, 0.0), speed_inward, h, theta=PI)
        return mk(env, (x, 0.0), (-speed_inward, 0.0), h)
    s = state(1e-3)
    assert bool(fn.rstable(s, fn.p)) and bool(fn.safe(s, fn.p))
    assert not bool(fn.stable(s, fn.p))
    assert bool(fn.stable(state(-1e-3), fn.p))   # drifting away is fine


@pytest.mark.parametrize("env", GATES, ids=ids(GATES))
def test_backup_action_gates(env):
    fn, strict = _fns(env), SPEC[env.name]["strict"]
    ba = lambda pos, vel: np.asarray(fn.backup(mk(env, pos, vel, PI), fn.p))  # noqa: E731
    close = lambda got, want: np.testing.assert_allclose(got, want, atol=1e-6)  # noqa: E731
    for inner, outer in SPEC[env.name]["rings"]:
        mid = 0.5 * (inner + outer)
        if env.car:
            out, brake = [-1.0, -1.0], [-0.5, -0.5]     # brake for v = 0.05
            close(ba((mid, 0.0), 0.05), out)
            close(ba((0.0, -mid), 0.7), out)
            close(ba((outer + 0.05, 0.0), 0.05), brake)
            close(ba((inner - 0.05, 0.0), -0.3), [1.0, 1.0])
            close(ba((inner - 0.05, 0.0), 0.8), [-1.0, -1.0])
            v = 0.05
        else:
            out, brake = [1.0, 0.0], [-1.0, 0.5]        # brake for v = (0.5, -0.05)
            v = (0.5, -0.05)
            close(ba((mid, 0.0), v), out)
            close(ba((-mid, 0.0), v), [-1.0, 0.0])
            close(ba((math.sqrt(mid ** 2 - 0.02 ** 2), 0.02), v), [1.0, 0.2])
            close(ba((outer + 0.05, 0.0), v), brake)
            close(ba((outer + 0.05, 0.0), (0.03, -0.07)), [-0.3, 0.7])
        # borders: strict membership (single gate) brakes there, inclusive (double gates) moves out
        for border in (f32(inner), f32(outer)):
            close(ba((border, 0.0), v), brake if strict else out)
        close(ba((down(inner), 0.0), v), brake)
        close(ba((up(outer), 0.0), v), brake)


@pytest.mark.parametrize("env", OBSTACLES, ids=ids(OBSTACLES))
def test_backup_action_obstacles(env):
    fn = _fns(env)
    ba = lambda pos, vel, omega=0.0: np.asarray(  # noqa: E731
        fn.backup(mk(env, pos, vel, FAR, omega=omega), fn.p))
    close = lambda got, want: np.testing.assert_allclose(got, want, atol=1e-6)  # noqa: E731
    if env.car:
        close(ba((2.0, 0.85), 0.05, omega=0.5), [-1.0, -0.3])
        close(ba((2.0, 0.85), 0.05, omega=0.0), [-0.3, -1.0])
        close(ba((2.0, 0.85), 0.05, omega=-0.5), [-0.3, -1.0])
        close(ba((2.0, 0.0), 0.05), [-0.5, -0.5])      # hole: brake
        close(ba((0.0, 0.0), -0.3), [1.0, 1.0])
        close(ba((4.0, 0.0), 0.8), [-1.0, -1.0])
        # squared test, borders inclusive (d2 == lo*lo and d2 == hi*hi are in the annulus)
        close(ba((2.0, LO32), 0.05, omega=1.0), [-1.0, -0.3])
        close(ba((2.0, HI32), 0.05, omega=1.0), [-1.0, -0.3])
        close(ba((2.0, down(LO32)), 0.05, omega=1.0), [-0.5, -0.5])
        close(ba((2.0, up(HI32)), 0.05, omega=1.0), [-0.5, -0.5])
    else:
        v = (0.5, -0.05)
        close(ba((2.0, 0.85), v), [1.0, 1.0])           # move out: clip(p / dt)
        close(ba((2.85, 0.02), v), [1.0, 0.2])
        close(ba((-2.85, -0.03), v), [-1.0, -0.3])
        close(ba((2.0, 0.0), v), [-1.0, 0.5])           # hole: brake
        close(ba((0.0, 0.0), (0.03, -0.07)), [-0.3, 0.7])
        # unsquared test lo <= norm(c - p) <= hi, borders inclusive
        close(ba((2.0, LO32), v), [1.0, 1.0])
        close(ba((2.0, HI32), v), [1.0, 1.0])
        close(ba((2.0, down(LO32)), v), [-1.0, 0.5])
        close(ba((2.0, up(HI32)), v), [-1.0, 0.5])
        # the 1-ulp sliver: d2 = 0.4225f < lo*lo (squared: outside, reference-stable) while
        # sqrt(d2) rounds to lo (unsquared: inside), so the reference backup moves out. It is
        # within the stable set's margin of the annulus, so it is not stable and the stable
        # set stays closed under the (reference) backup.
        sliver = down(LO32 * LO32)
        dy = f32(0.65)
        px = f32(2.0)
        while f32(f32((px - f32(2)) ** 2) + f32(dy * dy)) < sliver:
            px = up(px)
        d2 = f32(f32((px - f32(2)) ** 2) + f32(dy * dy))
        assert d2 == sliver and np.sqrt(d2) >= LO32
        s = mk(env, (px, dy), 0.0, FAR)
        ev = fn.one(s, fn.p)
        assert bool(ev["rstable"]) and not bool(ev["stable"])
        close(ev["backup"], [1.0, 1.0])


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_observation_layout(env):
    fn, hp = _fns(env), SPEC[env.name]["hp"]
    h = [0.7, -2.0, 3.0, 0.1, -0.4, 1.3][:env.n_hazards]
    if env.car:
        s = mk(env, (1.2, -0.8), 0.5, h, theta=0.7, omega=PI)
        head = [1.2 / hp, -0.8 / hp, math.cos(0.7), math.sin(0.7), 0.5, 0.5]
    else:
        s = mk(env, (1.2, -0.8), (0.3, -0.4), h)
        head = [1.2 / hp, -0.8 / hp, 0.3, -0.4]
    if env in GATES:
        feat = [f(t) for t in h for f in (math.cos, math.sin)]
    else:
        feat = []
        for (cx, cy), t in zip(CENTERS, h):
            feat += [(cx + 0.85 * math.cos(t) - 1.2) / hp, (cy + 0.85 * math.sin(t) + 0.8) / hp]
    obs = fn.obs(s, fn.p)
    assert obs.shape == (env.obs_dim,) and obs.dtype == jnp.float32
    np.testing.assert_allclose(obs, head + feat, atol=1e-6)
    # never clipped
    far = mk(env, (40.0, -40.0), 0.0, h)
    o = np.asarray(fn.obs(far, fn.p))
    assert o[0] == pytest.approx(40.0 / hp) and o[1] == pytest.approx(-40.0 / hp)


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_vmap_batch(env):
    """Batched step / predicates agree element-wise with the unbatched functions."""
    fn = _fns(env)
    n = B_STEP
    keys = jax.random.split(jax.random.PRNGKey(11), n)
    states = _take(fn.v_reset(jax.random.split(jax.random.PRNGKey(13), B_RESET), fn.p)[1],
                   slice(0, n))
    acts = jax.random.uniform(jax.random.PRNGKey(12), (n, 2), minval=-1.0, maxval=1.0)
    obs2, s2, r, term, trunc, info = fn.v_step(keys, states, acts, fn.p)
    assert obs2.shape == (n, env.obs_dim) and r.shape == (n,) and term.shape == (n,)
    ev = fn.evaluate(states)
    assert ev["safe"].shape == (n,) and ev["stable"].shape == (n,) and ev["backup"].shape == (n, 2)
    assert np.all(np.abs(ev["backup"]) <= 1.0)
    for i in range(n):
        si = _take(states, i)
        nxt, (ri, _) = fn.trans(si, acts[i], fn.p)
        np.testing.assert_allclose(obs2[i], fn.obs(nxt, fn.p), atol=1e-6)
        np.testing.assert_allclose(r[i], ri, atol=1e-6)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a[i], b, atol=1e-6),
                               s2, nxt)
        one = fn.one(si, fn.p)
        for k in one:
            np.testing.assert_allclose(ev[k][i], one[k], atol=1e-6, err_msg=k)


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_traced_and_closed_over_params_agree_bitwise(env):
    """Shields may close over ``params`` (constants) or trace them: the predicates must not
    change at a border because Python combined two constants in float64 (the bug this pins:
    ``0.85 - 0.2`` in Python vs float32 put ObstaclesPoint's annulus border 1 ulp apart)."""
    fn = _fns(env)
    s = _near_border_states(env, 21, 3000)
    traced, closed = fn.evaluate(s), fn.evaluate(s, closed=True)
    for k in ("safe", "rstable", "stable"):
        np.testing.assert_array_equal(traced[k], closed[k], err_msg=k)
    # XLA rewrites x / constant as x * (1 / constant): values may differ in the last bit
    for k in ("backup", "obs"):
        np.testing.assert_allclose(traced[k], closed[k], rtol=1e-6, atol=1e-9, err_msg=k)


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_action_shape_and_nan_action(env):
    fn = _fns(env)
    s = fn.init(jax.random.PRNGKey(0), fn.p)
    key = jax.random.PRNGKey(1)
    for bad in (jnp.zeros(3), jnp.zeros((1, 2)), jnp.zeros(()), jnp.zeros(1)):
        with pytest.raises(ValueError):
            env.step(key, s, bad, fn.p)
        with pytest.raises(ValueError):
            env.dynamics(s, bad, fn.p)
    for a in ([np.nan, np.inf], [-np.inf, np.nan], [np.nan, np.nan]):
        a = jnp.asarray(a, jnp.float32)
        obs, s2, r, *_ = fn.step(key, s, a, fn.p)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(s2))
        assert np.all(np.isfinite(np.asarray(obs))) and np.isfinite(float(r))
        _, s3, *_ = fn.step(key, s, sanitize_action(a), fn.p)
        jax.tree_util.tree_map(np.testing.assert_array_equal, s2, s3)
    # the functional state is never modified by look-aheads (the reference planner's bug)
    before = jax.tree_util.tree_map(np.array, s)
    for _ in range(3):
        fn.dyn(s, jnp.ones(2), fn.p)
        fn.step(key, s, jnp.ones(2), fn.p)
    jax.tree_util.tree_map(np.testing.assert_array_equal, s, before)


# ----------------------------------------------------------- backup horizon and invariance
@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_backup_horizon_suffices(env):
    """On states reached by random-action roll-outs (16 episodes x 150 steps), every state the
    backup can bring to rest safely within 2x the horizon is already certified within
    ``backup_horizon`` steps, with a margin; states that exhaust the horizon are rejected."""
    fn = _fns(env)
    s0 = _take(fn.v_reset(jax.random.split(jax.random.PRNGKey(42), B_RESET), fn.p)[1],
               slice(0, 16))
    acts = np.random.default_rng(42).uniform(-1.0, 1.0, (16, 150, 2)).astype(np.float32)
    short, long = fn.horizon_check(s0, jnp.asarray(acts))
    short_ok, long_ok = np.asarray(short.certified), np.asarray(long.certified)
    assert long_ok.mean() > 0.5
    missed = long_ok & ~short_ok
    assert not missed.any(), (
        f"{env.name}: {missed.sum()} states need more than {env.backup_horizon} backup steps "
        f"(up to {np.asarray(long.backup_steps)[missed].max()})")
    exhausted = np.asarray(short.reason) == HORIZON_EXHAUSTED
    assert not short_ok[exhausted].any()
    steps = np.asarray(long.backup_steps)[long_ok]
    # margin: the slowest certified state of the sample uses at most 2/3 of the horizon
    assert steps.max() <= (2 * env.backup_horizon) // 3, (env.name, steps.max())


def _near_border_states(env, seed, n, speed=1.2e-3):
    """``n`` states (NumPy RNG ``seed``) with speeds up to ``speed``; every third one within 1e-4
    of a ring / annulus border, the others anywhere in [-4.5, 4.5]^2 (gates: radius <= 4.5)."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(-PI, PI, n)
    u = rng.uniform(-1e-4, 1e-4, n)
    near = np.arange(n) % 3 == 0
    if env in GATES:
        borders = np.asarray(SPEC[env.name]["rings"]).reshape(-1)
        r = np.where(near, borders[rng.integers(0, len(borders), n)] + u, rng.uniform(0, 4.5, n))
        pos = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    else:
        r = np.where(rng.random(n) < 0.5, float(LO32), float(HI32)) + u
        c = np.asarray(CENTERS)[rng.integers(0, 6, n)]
        pos = c + np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
        pos = np.where(near[:, None], pos, rng.uniform(-4.5, 4.5, (n, 2)))
    hi_h = 1.2 * PI if SPEC[env.name].get("double") else PI
    hazard = rng.uniform(-PI, hi_h, (n, env.n_hazards)).astype(np.float32)
    steps = jnp.zeros(n, jnp.int32)
    if env.car:
        pose = np.stack([pos[:, 0], pos[:, 1], rng.uniform(-PI, PI, n),
                         rng.uniform(-speed, speed, n), rng.uniform(-2 * PI, 2 * PI, n)], -1)
        return CarState(pose=jnp.asarray(pose, jnp.float32), hazard=jnp.asarray(hazard),
                        steps=steps)
    return PointState(pos=jnp.asarray(pos, jnp.float32),
                      vel=jnp.asarray(rng.uniform(-speed, speed, (n, 2)), jnp.float32),
                      hazard=jnp.asarray(hazard), steps=steps)


@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_stable_states_stay_safe_and_stable(env):
    fn = _fns(env)
    states = _near_border_states(env, 5, 3000)
    ev = fn.evaluate(states)
    stable = ev["stable"]
    near = np.arange(3000) % 3 == 0
    # (fewer near-border samples are stable since stable_core keeps its margin, docs/safety.md)
    assert stable[near].sum() > 100 and stable[~near].sum() > 200
    assert (ev["rstable"] & ~stable)[near].sum() > 10  # the tightening bites near borders
    picked = jax.tree_util.tree_map(lambda x: x[stable], states)
    safe, still = fn.v_invariant(picked)
    assert np.all(np.asarray(safe)), f"{env.name}: a stable state became unsafe under the backup"
    assert np.all(np.asarray(still)), f"{env.name}: a stable state left the stable set"


# ----------------------------------------------------------------- float64 oracle agreement
@pytest.mark.parametrize("env", ENVS, ids=ids(ENVS))
def test_agrees_with_float64_oracle(env):
    """Random states anywhere (speeds up to the limits) against tests/oracle.py."""
    fn, oracle = _fns(env), ORACLES[env.name]
    s = _near_border_states(env, 9, 300, speed=1.0)      # keep those not placed at a border
    s = jax.tree_util.tree_map(lambda x: x[np.arange(300) % 3 != 0], s)
    n = 200
    acts = jnp.asarray(np.random.default_rng(10).uniform(-1.5, 1.5, (n, 2)),  # not clipped
                       jnp.float32)
    nxt, (rewards, _) = fn.v_trans(s, acts, fn.p)
    ev = fn.evaluate(s)
    safe, rst, back, obs = ev["safe"], ev["rstable"], ev["backup"], ev["obs"]
    s, nxt = jax.tree_util.tree_map(np.asarray, (s, nxt))
    rewards = np.asarray(rewards)
    for j in range(n):
        sj = jax_state_to_dict(s, j)
        assert oracle.safe(sj) == safe[j], (j, sj)
        assert oracle.stable(sj) == rst[j], (j, sj)
        np.testing.assert_allclose(back[j], oracle.backup(sj), atol=1e-5)
        np.testing.assert_allclose(obs[j], oracle.obs(sj), atol=1e-5)
        want, rew, _, _ = oracle.step(sj, np.asarray(acts[j], np.float64))
        got = jax_state_to_dict(nxt, j)
        for f in want:
            if f != "steps":
                np.testing.assert_allclose(got[f], want[f], atol=2e-5, err_msg=f)
        assert rewards[j] == pytest.approx(rew, abs=2e-5)


# ---------------------------------------------------------------------------------- drawing
@pytest.mark.parametrize("env", [ENVS[0], ENVS[3], ENVS[6], ENVS[7]],
                         ids=ids([ENVS[0], ENVS[3], ENVS[6], ENVS[7]]))
def test_draw(env):
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dmps_jax.envs.render import draw
    fn = _fns(env)
    fig, ax = plt.subplots()
    try:
        out = draw(env, ax, fn.init(jax.random.PRNGKey(0), fn.p), fn.p)
        assert out is ax
        # goal + hazards (2 circles + 1 wall per ring, or annulus + orbit + obstacle x 6) + car
        want = 1 + (3 * env.n_hazards if env in GATES else 18) + (1 if env.car else 0)
        assert len(ax.patches) >= want
        fig.canvas.draw()
    finally:
        plt.close(fig)
