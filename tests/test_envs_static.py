"""Tests of the five static benchmarks (dmps_jax/envs/static.py).

Hand-computed values use the benchmark tables (docs/benchmarks.md) with literal constants,
not the env's params, so that a wrong default would show. Every env function is jitted once per env
(`J`) and reused.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs.base import SafeEnv
from dmps_jax.envs.registry import STATIC_BENCHMARKS, env_class
from dmps_jax.envs.static import (
    MountainCar, Obstacle, Obstacle2, Road, Road2d, StaticParams, StaticState,
)

NAMES = ["obstacle", "obstacle2", "mount-car", "road", "road2d"]
LINEAR = ["obstacle", "obstacle2", "road", "road2d"]
KEY = jax.random.PRNGKey(0)

# spec table, literal: (pos gain, vel gain, episode length, success bonus, target)
SPEC = {
    "obstacle": dict(kp=2.0, kv=5.0, T=200, bonus=30.0, target=(3.0, 0.0)),
    "obstacle2": dict(kp=1.0, kv=2.0, T=200, bonus=30.0, target=(3.0, 3.0)),
    "road": dict(kp=10.0, kv=10.0, T=100, bonus=20.0, target=None),
    "road2d": dict(kp=10.0, kv=5.0, T=100, bonus=20.0, target=(3.0, 3.0)),
    "mount-car": dict(T=999, bonus=100.0),
}
OBS_BOUNDS = {
    "obstacle": ((-.5, -.5, -5, -5), (3.5, 3.5, 5, 5)),
    "obstacle2": ((-.5, -.5, -5, -5), (3.5, 3.5, 5, 5)),
    "road": ((-4, -10), (4, 10)),
    "road2d": ((-4, -4, -10, -10), (4, 4, 10, 10)),
    "mount-car": ((-1.2, -0.007), (0.7, 0.007)),
}


class Jitted:
    """All of the env's functions for one state, as one function, vmapped over a batch of `B`
    states and jitted once per env (`vone`); single states go through it padded to `B`.
    Compiling one function per env keeps the file fast."""

    B = 8

    def __init__(self, name):
        self.env = env = env_class(name)()
        self.P = env.default_params()

        def one(key, state, action, params):
            nxt = env.dynamics(state, action, params)
            r, term = env.reward(state, action, nxt, params)
            return dict(
                next=nxt, reward=r, term=term, step=env.step(key, state, action, params),
                safe=env.is_safe(state, params), rstable=env.reference_stable(state, params),
                stable=env.is_stable(state, params), backup=env.backup_action(state, params),
                obs=env.observation(state, params), reset=env.reset(key, params))

        self._vone = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))

    def state(self, x, steps=0):
        return StaticState(x=jnp.asarray(x, jnp.float32), steps=jnp.asarray(steps, jnp.int32))

    def one(self, state, action=None, P=None, key=KEY):
        if action is None:
            action = jnp.zeros(self.env.action_dim)
        tile = lambda a: jnp.broadcast_to(a, (self.B,) + jnp.shape(a))
        out = self._vone(tile(key), jax.tree_util.tree_map(tile, state),
                         tile(jnp.asarray(action, jnp.float32)), self.P if P is None else P)
        return jax.tree_util.tree_map(lambda a: a[0], out)

    # thin wrappers with the SafeEnv names, all through `one`
    def dynamics(self, state, action, P=None):
        return self.one(state, action, P)["next"]

    def reward(self, state, action, P=None):
        out = self.one(state, action, P)
        return out["reward"], out["term"]

    def step(self, key, state, action, P=None):
        return self.one(state, action, P, key)["step"]

    def reset(self, key):
        return self.one(self.state(self.env.init_x), key=key)["reset"]

    def observation(self, state):
        return self.one(state)["obs"]

    def backup_action(self, state, P=None):
        return self.one(state, None, P)["backup"]

    def safe(self, x):
        return bool(self.one(self.state(x))["safe"])

    def rstable(self, x):
        return bool(self.one(self.state(x))["rstable"])

    def stable(self, x):
        return bool(self.one(self.state(x))["stable"])

    def backup(self, x):
        return np.asarray(self.one(self.state(x))["backup"])

    def batch(self, xs, actions=None, steps=None):
        """`vone` on a batch of states (padded/chunked to B), as numpy."""
        xs = np.asarray(xs, np.float32)
        n = len(xs)
        actions = (np.zeros((n, self.env.action_dim), np.float32) if actions is None
                   else np.asarray(actions, np.float32))
        steps = np.zeros(n, np.int32) if steps is None else np.asarray(steps, np.int32)
        keys = np.asarray(jax.random.split(KEY, n))
        outs = []
        for i in range(0, n, self.B):
            sl = slice(i, i + self.B)
            m = len(xs[sl])
            pad = lambda a: jnp.asarray(
                np.concatenate([a[sl], np.repeat(a[sl][-1:], self.B - m, 0)]))
            out = self._vone(pad(keys), StaticState(pad(xs), pad(steps)), pad(actions), self.P)
            outs.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[:m], out))
        return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *outs)


@functools.lru_cache(maxsize=None)
def J(name) -> Jitted:
    return Jitted(name)


def act_map(a, lo=-2.0, hi=5.0):
    return lo + (np.asarray(a, np.float64) + 1) / 2 * (hi - lo)


def act_unmap(u, lo=-2.0, hi=5.0):
    return 2 * (np.asarray(u, np.float64) - lo) / (hi - lo) - 1


def hand_step(name, x, a):
    """One step of the spec's update in float64."""
    x = np.asarray(x, np.float64)
    if name == "mount-car":
        p, v = x
        return np.array([p + v, v + 0.001 * a[0] - 0.0025 * np.cos(3 * p)])
    n = len(x) // 2
    s = SPEC[name]
    u = act_map(a)
    return np.concatenate([x[:n] + s["kp"] * x[n:] * 0.01, x[n:] + s["kv"] * u * 0.01])


def f32(v):
    return float(np.float32(v))


def up(v):
    return float(np.nextafter(np.float32(v), np.float32(np.inf)))


def down(v):
    return float(np.nextafter(np.float32(v), np.float32(-np.inf)))


# ---------------------------------------------------------------------------------------
# class attributes, params
# ---------------------------------------------------------------------------------------

def test_class_attributes_and_params():
    expect = {
        "obstacle": (Obstacle, "Obstacle", 2, 4),
        "obstacle2": (Obstacle2, "Obstacle2", 2, 4),
        "mount-car": (MountainCar, "MountainCar", 1, 2),
        "road": (Road, "Road", 1, 2),
        "road2d": (Road2d, "Road2d", 2, 4),
    }
    assert set(STATIC_BENCHMARKS) == set(expect)
    for name, (cls, ref, adim, odim) in expect.items():
        env = cls()
        assert isinstance(env, SafeEnv)
        assert env_class(name) is cls
        assert env.name == name and env.reference_class == ref
        assert env.action_dim == adim and env.obs_dim == odim
        assert isinstance(env.backup_horizon, int) and env.backup_horizon >= 1
        assert env == cls() and hash(env) == hash(cls())  # static jit argument by value
        P = env.default_params()
        assert isinstance(P, StaticParams)
        assert P.max_steps == SPEC[name]["T"]
        assert P.success_bonus == SPEC[name]["bonus"]
        if name in LINEAR:
            assert (P.dt, P.pos_gain, P.act_gain) == (0.01, SPEC[name]["kp"], SPEC[name]["kv"])
            assert P.rest_snap == 1e-7
        else:
            assert (P.dt, P.pos_gain, P.act_gain, P.gravity) == (1.0, 1.0, 0.001, 0.0025)
        with pytest.raises(dataclasses_frozen_error()):
            env.name = "x"  # noqa
    assert MountainCar.backup_horizon >= 150


def dataclasses_frozen_error():
    import dataclasses
    return (dataclasses.FrozenInstanceError, AttributeError)


@pytest.mark.parametrize("name", NAMES)
def test_reset_and_initial_state(name):
    j = J(name)
    obs, s = j.reset(KEY)
    x0 = (-0.5, 0.0) if name == "mount-car" else (0.0,) * j.env.obs_dim
    np.testing.assert_array_equal(np.asarray(s.x), np.float32(x0))
    assert s.x.dtype == jnp.float32 and s.steps.dtype == jnp.int32 and int(s.steps) == 0
    lo, hi = (np.array(b, np.float64) for b in OBS_BOUNDS[name])
    np.testing.assert_allclose(np.asarray(obs), 2 * (np.array(x0) - lo) / (hi - lo) - 1,
                               atol=1e-6)
    assert obs.shape == (j.env.obs_dim,) and obs.dtype == jnp.float32
    # deterministic
    _, s2 = j.reset(jax.random.PRNGKey(7))
    np.testing.assert_array_equal(np.asarray(s2.x), np.asarray(s.x))


# ---------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------

DYN_CASES = {
    "obstacle": [((0.5, 1.0, 1.5, -2.0), (0.2, -0.6)), ((-0.3, 2.2, 0.0, 4.0), (-1.0, 1.0))],
    "obstacle2": [((0.5, 1.0, 1.5, -2.0), (0.2, -0.6)), ((2.0, 0.1, -3.0, 0.5), (1.0, -1.0))],
    "road": [((1.0, 2.5), (0.3,)), ((-2.0, -9.0), (-1.0,))],
    "road2d": [((0.5, 1.0, 1.5, -2.0), (0.2, -0.6)), ((3.0, -1.0, 7.0, 7.0), (1.0, 0.0))],
    "mount-car": [((-0.5, 0.01), (0.5,)), ((0.3, -0.02), (-1.0,))],
}


@pytest.mark.parametrize("name", NAMES)
def test_dynamics_one_step_by_hand(name):
    j = J(name)
    for x, a in DYN_CASES[name] + [(DYN_CASES[name][0][0], (3.0,) * j.env.action_dim)]:
        s = j.state(x, steps=5)
        s2 = j.dynamics(s, jnp.asarray(a, jnp.float32), j.P)
        np.testing.assert_allclose(np.asarray(s2.x), hand_step(name, x, a), rtol=1e-6, atol=1e-6)
        assert int(s2.steps) == 6 and s2.x.dtype == jnp.float32 and s2.steps.dtype == jnp.int32
        np.testing.assert_array_equal(np.asarray(s.x), np.float32(x))  # input untouched


def test_dynamics_literal_values():
    # obstacle: u = -2 + 0.6*7 = 2.2, -2 + 0.2*7 = -0.6
    j = J("obstacle")
    s2 = j.dynamics(j.state((0.5, 1.0, 1.5, -2.0)), jnp.array([0.2, -0.6]), j.P)
    np.testing.assert_allclose(np.asarray(s2.x), [0.53, 0.96, 1.61, -2.03], atol=1e-6)
    # an action outside [-1, 1] is extrapolated, not clipped: a = 3 -> u = 12
    s2 = j.dynamics(j.state((0.0, 0.0, 0.0, 0.0)), jnp.array([3.0, -3.0]), j.P)
    np.testing.assert_allclose(np.asarray(s2.x), [0.0, 0.0, 0.6, -0.45], atol=1e-6)
    # road: p += 0.1 v, v += 0.1 u
    j = J("road")
    s2 = j.dynamics(j.state((1.0, 2.0)), jnp.array([1.0]), j.P)
    np.testing.assert_allclose(np.asarray(s2.x), [1.2, 2.5], atol=1e-6)
    # mount-car: p uses the old v, v the old p
    j = J("mount-car")
    s2 = j.dynamics(j.state((0.0, 0.0)), jnp.array([1.0]), j.P)
    np.testing.assert_allclose(np.asarray(s2.x), [0.0, -0.0015], atol=1e-8)
    s2 = j.dynamics(j.state((0.0, 0.0)), jnp.array([2.0]), j.P)  # raw, unclipped
    np.testing.assert_allclose(np.asarray(s2.x), [0.0, -0.0005], atol=1e-8)


def test_params_are_traced():
    j = J("obstacle")
    P = j.P.replace(dt=0.02, act_gain=1.0)
    s2 = j.dynamics(j.state((0.0, 0.0, 1.0, 0.0)), jnp.array([1.0, -1.0]), P)
    np.testing.assert_allclose(np.asarray(s2.x), [0.04, 0.0, 1.1, -0.04], atol=1e-6)
    # the backup uses the same gains: one unsaturated braking step stops the point
    s = j.state((0.0, 0.0, 0.03, -0.05))   # u = (-1.5, 2.5): not saturated with g dt = 0.02
    s2 = j.dynamics(s, j.backup_action(s, P), P)
    np.testing.assert_allclose(np.asarray(s2.x)[2:], 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------------
# reward and success
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_reward_normal_step(name):
    j = J(name)
    x, a = DYN_CASES[name][0]
    s = j.state(x)
    r, term = j.reward(s, jnp.asarray(a, jnp.float32))
    x2 = hand_step(name, x, a)
    if name == "mount-car":
        expect = -0.1 * a[0] ** 2
    elif name == "road":
        expect = x2[0] - x[0]
    else:
        t = np.array(SPEC[name]["target"])
        expect = np.linalg.norm(np.array(x[:2]) - t) - np.linalg.norm(x2[:2] - t)
    assert not bool(term)
    assert r.dtype == jnp.float32 and r.shape == ()
    np.testing.assert_allclose(float(r), expect, rtol=1e-5, atol=1e-6)


def test_mount_car_reward_uses_raw_action():
    j = J("mount-car")
    s = j.state((-0.5, 0.0))
    for a in (0.0, 0.7, -1.0, 2.0):
        r, _ = j.reward(s, jnp.array([a], jnp.float32))
        np.testing.assert_allclose(float(r), -0.1 * a * a, rtol=1e-6)


# (state before, action, success expected) - success is judged on the new state
SUCCESS_CASES = {
    "obstacle": [((2.99, 0.5, 1.0, 0.0), (-3 / 7,), True),      # px' = 3.01 > 3
                 ((3.0, 0.5, 0.0, 0.0), (-3 / 7,), False),      # px' = 3 (strict)
                 ((3.5, 0.0, 0.0, 0.0), (-3 / 7,), False),      # py' = 0 (strict)
                 ((3.5, 1e-30, 0.0, 0.0), (-3 / 7,), True)],
    "obstacle2": [((3.0, 3.0, 0.0, 0.0), (-3 / 7,), True),      # inclusive
                  ((3.0, down(3.0), 0.0, 0.0), (-3 / 7,), False),
                  ((2.995, 3.5, 1.0, 0.0), (-3 / 7,), True)],
    "road": [((3.0, 0.0), (-3 / 7,), True), ((down(3.0), 0.0), (-3 / 7,), False),
             ((2.95, 1.0), (-3 / 7,), True)],
    "road2d": [((3.0, 3.0, 0.0, 0.0), (-3 / 7,), True),
               ((down(3.0), 3.0, 0.0, 0.0), (-3 / 7,), False),
               ((2.95, 2.95, 0.5, 0.5), (-3 / 7,), True)],
    "mount-car": [((0.6, 0.0), (0.0,), True), ((0.59, 0.02), (0.0,), True),
                  ((down(0.6), 0.0), (0.0,), False)],
}


@pytest.mark.parametrize("name", NAMES)
def test_success_reward_and_borders(name):
    j = J(name)
    for x, a, success in SUCCESS_CASES[name]:
        a = jnp.asarray(a * j.env.action_dim if len(a) == 1 else a, jnp.float32)
        s = j.state(x)
        s2 = j.dynamics(s, a, j.P)
        r, term = j.reward(s, a)
        assert bool(term) == success, (x, np.asarray(s2.x))
        if success:
            assert float(r) == SPEC[name]["bonus"]  # the bonus alone
        else:
            assert float(r) != SPEC[name]["bonus"]


# ---------------------------------------------------------------------------------------
# step: done flags, auto-reset, sanitising
# ---------------------------------------------------------------------------------------

def _zero_action(j):
    # an action whose physical value is 0 (obstacle-like: a = -3/7), so nothing moves at v = 0
    return jnp.zeros(1) if j.env.name == "mount-car" else jnp.full(j.env.action_dim, -3 / 7)


@pytest.mark.parametrize("name", NAMES)
def test_step_time_limit_success_and_both(name):
    j = J(name)
    T = SPEC[name]["T"]
    obs0, s0 = j.reset(KEY)
    # ordinary step
    x_mid = (0.2, 0.0) if name in ("road", "mount-car") else (0.2, 0.2, 0.0, 0.0)
    a = _zero_action(j)
    obs, s, r, term, trunc, info = j.step(KEY, j.state(x_mid, steps=3), a, j.P)
    assert not bool(term) and not bool(trunc)
    assert int(s.steps) == 4
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(info["final_obs"]))
    assert not bool(info["unsafe"])
    # time limit, not a success: truncated, auto-reset, true last obs in info
    obs, s, r, term, trunc, info = j.step(KEY, j.state(x_mid, steps=T - 1), a, j.P)
    assert bool(trunc) and not bool(term)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(obs0))
    np.testing.assert_array_equal(np.asarray(s.x), np.asarray(s0.x))
    assert int(s.steps) == 0
    last = j.dynamics(j.state(x_mid, steps=T - 1), a, j.P)
    np.testing.assert_array_equal(np.asarray(info["final_obs"]),
                                  np.asarray(j.observation(last)))
    np.testing.assert_array_equal(np.asarray(info["final_state"].x), np.asarray(last.x))
    assert int(info["final_state"].steps) == T
    # success before the limit: terminated, auto-reset
    x_succ, a_succ, _ = SUCCESS_CASES[name][0]
    a_succ = jnp.asarray(a_succ * j.env.action_dim if len(a_succ) == 1 else a_succ, jnp.float32)
    for steps in (10, T - 1):  # the second is success and time limit at once
        obs, s, r, term, trunc, info = j.step(KEY, j.state(x_succ, steps=steps), a_succ, j.P)
        assert bool(term) and not bool(trunc), steps
        assert float(r) == SPEC[name]["bonus"]
        np.testing.assert_array_equal(np.asarray(obs), np.asarray(obs0))
        assert int(s.steps) == 0
        last = j.dynamics(j.state(x_succ, steps=steps), a_succ, j.P)
        np.testing.assert_array_equal(np.asarray(info["final_obs"]),
                                      np.asarray(j.observation(last)))
    # steps past the limit keep working in dynamics (look-ahead)
    s = j.dynamics(j.state(x_mid, steps=T + 5), a, j.P)
    assert int(s.steps) == T + 6


@pytest.mark.parametrize("name", NAMES)
def test_step_rejects_wrong_action_shape(name):
    j = J(name)
    _, s = j.reset(KEY)
    for bad in (jnp.zeros(j.env.action_dim + 1), jnp.zeros((1, j.env.action_dim)), jnp.zeros(())):
        with pytest.raises(ValueError):
            j.step(KEY, s, bad, j.P)
        with pytest.raises(ValueError):
            j.dynamics(s, bad, j.P)


@pytest.mark.parametrize("name", NAMES)
def test_step_sanitises_nan_and_out_of_range_action(name):
    j = J(name)
    s = j.state((0.1, 0.01) if name in ("road", "mount-car") else (0.1, 0.1, 0.2, -0.2), steps=2)
    d = j.env.action_dim
    bad = jnp.array([jnp.nan, jnp.inf][:d], jnp.float32)
    clean = jnp.array([0.0, 1.0][:d], jnp.float32)
    _, s_bad, r_bad, *_ = j.step(KEY, s, bad, j.P)
    _, s_ok, r_ok, *_ = j.step(KEY, s, clean, j.P)
    assert np.all(np.isfinite(np.asarray(s_bad.x))) and np.isfinite(float(r_bad))
    np.testing.assert_array_equal(np.asarray(s_bad.x), np.asarray(s_ok.x))
    # out-of-range finite values are clipped by step (dynamics itself would extrapolate)
    big = jnp.full(d, 7.0)
    _, s_big, r_big, *_ = j.step(KEY, s, big, j.P)
    s_one = j.dynamics(s, jnp.ones(d), j.P)
    np.testing.assert_array_equal(np.asarray(s_big.x), np.asarray(s_one.x))
    if name == "mount-car":
        np.testing.assert_allclose(float(r_big), -0.1, rtol=1e-6)


# ---------------------------------------------------------------------------------------
# observation
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_observation_formula_and_clip(name):
    j = J(name)
    lo, hi = (np.array(b, np.float64) for b in OBS_BOUNDS[name])
    x_in = lo + (hi - lo) * np.linspace(0.1, 0.9, len(lo))
    obs = np.asarray(j.observation(j.state(x_in)))
    np.testing.assert_allclose(obs, 2 * (x_in - lo) / (hi - lo) - 1, atol=1e-5)
    x_out = np.where(np.arange(len(lo)) % 2 == 0, hi + 100 * (hi - lo), lo - 100 * (hi - lo))
    obs = np.asarray(j.observation(j.state(x_out)))
    np.testing.assert_array_equal(obs, np.where(np.arange(len(lo)) % 2 == 0, 4.0, -4.0))
    # just inside the clip: x with normalised value 3.5 is kept
    x_edge = lo + (hi - lo) * (4.5 / 2)
    np.testing.assert_allclose(np.asarray(j.observation(j.state(x_edge))), 3.5, atol=1e-5)
    # step returns clipped observations too
    far = j.state(x_out, steps=1)
    obs, *_ = j.step(KEY, far, _zero_action(j), j.P)
    assert np.all(np.abs(np.asarray(obs)) <= 4.0)


# ---------------------------------------------------------------------------------------
# safe / reference stable / stable
# ---------------------------------------------------------------------------------------

SAFE_CASES = {
    "obstacle": [((0.5, 2.5, 0, 0), False), ((0.0, 2.5, 0, 0), False), ((1.0, 3.0, 0, 0), False),
                 ((0.0, 2.0, 0, 0), False), ((0.5, 3.0, 0, 0), False),
                 ((-1e-30, 2.5, 0, 0), True), ((up(1.0), 2.5, 0, 0), True),
                 ((0.5, down(2.0), 0, 0), True), ((0.5, up(3.0), 0, 0), True),
                 ((0.5, 1.5, 0, 0), True), ((1.5, 2.5, 0, 0), True), ((0.5, 2.5, 9, 9), False),
                 ((0.0, 0.0, 100.0, -100.0), True)],
    "obstacle2": [((1.5, 1.5, 0, 0), False), ((1.0, 1.0, 0, 0), False), ((2.0, 2.0, 0, 0), False),
                  ((1.0, 1.7, 0, 0), False), ((down(1.0), 1.5, 0, 0), True),
                  ((up(2.0), 1.5, 0, 0), True), ((1.5, down(1.0), 0, 0), True),
                  ((1.5, up(2.0), 0, 0), True), ((0.5, 2.5, 0, 0), True)],
    "road": [((0.0, 0.0), True), ((0.0, 10.0), False), ((0.0, -10.0), False),
             ((0.0, down(10.0)), True), ((0.0, up(-10.0)), True), ((50.0, 11.0), False),
             ((-50.0, -9.5), True)],
    # road2d: within 2e-6 relative of norm(v) = 10 (in the squares) is conservatively unsafe
    # (float32 rounding, docs/safety.md): one float step inside is still unsafe
    "road2d": [((0, 0, 6.0, 8.0), False), ((0, 0, -10.0, 0.0), False),
               ((0, 0, 6.0, down(8.0)), False), ((0, 0, 0.0, up(-10.0)), False),
               ((0, 0, 6.0, 8.0 - 1e-4), True), ((0, 0, 0.0, -10.0 + 2e-5), True),
               ((0, 0, 7.07, 7.07), True), ((0, 0, 7.08, 7.08), False), ((9, -9, 1, 1), True)],
    "mount-car": [((-0.5, 0.0), True), ((f32(-math.pi / 3), 0.0), False),
                  ((up(-math.pi / 3), 0.0), True), ((-1.1, 0.0), False),
                  ((-1.0, -0.05), True), ((0.7, 0.0), True)],
}


@pytest.mark.parametrize("name", NAMES)
def test_is_safe_inside_outside_border(name):
    j = J(name)
    for x, safe in SAFE_CASES[name]:
        assert j.safe(x) == safe, x


@pytest.mark.parametrize("name", NAMES)
def test_non_finite_state_is_unsafe_and_unstable(name):
    j = J(name)
    d = j.env.obs_dim
    base = np.array((-0.5, 0.0) if name == "mount-car" else (0.0,) * d)
    assert j.safe(base) and j.rstable(base) and j.stable(base)
    for i in range(d):
        for bad in (np.nan, np.inf, -np.inf):
            x = base.copy()
            x[i] = bad
            assert not j.safe(x), x
            assert not j.rstable(x), x
            assert not j.stable(x), x


def test_reference_stable_branches():
    for name in ("obstacle", "obstacle2"):
        j = J(name)
        assert j.rstable((0.5, 0.5, 0.0, 0.0))
        assert j.rstable((0.5, 0.5, down(1e-3), -down(1e-3)))
        assert not j.rstable((0.5, 0.5, f32(1e-3), 0.0))    # strict
        assert not j.rstable((0.5, 0.5, 0.0, -f32(1e-3)))
        assert not j.rstable((0.5, 0.5, 0.5, 0.0))
        # inside the box with zero speed: reference-stable, not safe, so not stable
        box = Obstacle.box if name == "obstacle" else Obstacle2.box
        inside = ((box[0] + box[1]) / 2, (box[2] + box[3]) / 2, 0.0, 0.0)
        assert j.rstable(inside) and not j.safe(inside) and not j.stable(inside)
    j = J("road")
    for x, safe in SAFE_CASES["road"]:
        assert j.rstable(x) == safe and j.stable(x) == safe, x   # stable = safe
    j = J("road2d")
    for x, safe in SAFE_CASES["road2d"]:
        assert j.stable(x) == safe, x            # stable = (conservatively) safe
        # the reference predicate keeps the reference's border: norm(v) < 10, squared
        assert j.rstable(x) == (x[2] * x[2] + x[3] * x[3] < 100), x
    j = J("mount-car")
    assert j.rstable((-0.5, 0.0)) and j.rstable((0.3, 0.01))
    assert not j.rstable((-0.5, -1e-30)) and not j.rstable((-0.5, -0.01))
    assert j.rstable((-1.1, 0.01)) and not j.stable((-1.1, 0.01))   # unsafe
    # (0, 0): v >= 0 but the backup step makes v = -0.0015: reference-stable, not stable
    assert j.rstable((0.0, 0.0)) and not j.stable((0.0, 0.0))
    # at the valley bottom gravity helps: stable
    assert j.stable((-0.5, 0.0))


def test_is_stable_removes_the_drift_trap():
    """The spec's trap: (-2.028e-3, 2.5, 0.1009, 0) brakes to vx = 9e-4 at px = -1e-5, which is
    reference-stable but drifts into the box on the next backup step."""
    j = J("obstacle")
    s = j.state((-2.028e-3, 2.5, 0.1009, 0.0))
    s1 = j.dynamics(s, j.backup_action(s))
    x1 = np.asarray(s1.x)
    np.testing.assert_allclose(x1, [-1e-5, 2.5, 9e-4, 0.0], atol=1e-7)
    assert j.rstable(x1) and j.safe(x1) and not j.stable(x1)
    s2 = j.dynamics(s1, j.backup_action(s1))
    assert not j.safe(np.asarray(s2.x))


# ---------------------------------------------------------------------------------------
# backup action
# ---------------------------------------------------------------------------------------

def test_backup_action_values():
    j = J("obstacle")   # u = clip(-v/0.05, -2, 5)
    np.testing.assert_allclose(j.backup((0, 0, 0.05, -0.1)), [-5 / 7, 1 / 7], atol=1e-6)
    np.testing.assert_allclose(j.backup((0, 0, 1.0, -1.0)), [-1.0, 1.0], atol=1e-6)  # saturated
    np.testing.assert_allclose(j.backup((0, 0, 0.0, 0.0)), [-3 / 7, -3 / 7], atol=1e-6)
    j = J("obstacle2")  # u = clip(-v/0.02, -2, 5)
    np.testing.assert_allclose(j.backup((0, 0, 0.01, -0.02)), act_unmap([-0.5, 1.0]), atol=1e-6)
    np.testing.assert_allclose(j.backup((0, 0, 0.3, -0.3)), [-1.0, 1.0], atol=1e-6)
    j = J("road")       # u = clip(-v/0.1, -2, 5)
    np.testing.assert_allclose(j.backup((0, 0.1)), [-5 / 7], atol=1e-6)
    np.testing.assert_allclose(j.backup((0, 5.0)), [-1.0], atol=1e-6)
    np.testing.assert_allclose(j.backup((0, -1.0)), [1.0], atol=1e-6)
    np.testing.assert_allclose(j.backup((0, -0.3)), act_unmap([3.0]), atol=1e-6)
    j = J("road2d")     # u = clip(-v/0.05, -2, 5)
    np.testing.assert_allclose(j.backup((0, 0, 0.05, -0.05)), [-5 / 7, -1 / 7], atol=1e-6)
    np.testing.assert_allclose(j.backup((0, 0, 9.0, -9.0)), [-1.0, 1.0], atol=1e-6)
    j = J("mount-car")
    for x in ((-0.5, 0.0), (0.3, -0.05), (-1.0, 0.05)):
        np.testing.assert_array_equal(j.backup(x), [1.0])
    for name in NAMES:  # always inside [-1, 1]
        jj = J(name)
        xs = np.random.default_rng(0).normal(size=(64, jj.env.obs_dim)) * 20
        a = jj.batch(xs)["backup"]
        assert a.shape == (64, jj.env.action_dim)
        assert np.all(np.abs(a) <= 1.0)


@pytest.mark.parametrize("name", LINEAR)
def test_unsaturated_backup_stops_in_one_step(name):
    j = J(name)
    n = j.env.action_dim
    kv = SPEC[name]["kv"]
    v = np.array([0.9 * 2 * kv * 0.01, -0.9 * 5 * kv * 0.01][:n])   # within the braking range
    x = np.concatenate([np.full(n, 0.5), v])
    s1 = j.dynamics(j.state(x), jnp.asarray(j.backup(x)), j.P)
    np.testing.assert_allclose(np.asarray(s1.x)[n:], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s1.x)[:n], hand_step(name, x, j.backup(x))[:n],
                               atol=1e-6)


# ---------------------------------------------------------------------------------------
# vmap
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_vmap_over_states(name):
    j = J(name)
    rng = np.random.default_rng(1)
    B = 8
    lo, hi = (np.array(b, np.float64) for b in OBS_BOUNDS[name])
    xs = rng.uniform(lo, hi, size=(B, len(lo)))
    acts = rng.uniform(-1, 1, size=(B, j.env.action_dim))
    states = StaticState(x=jnp.asarray(xs, jnp.float32),
                         steps=jnp.asarray(rng.integers(0, SPEC[name]["T"], B), jnp.int32))
    keys = jax.random.split(KEY, B)
    out = j._vone(keys, states, jnp.asarray(acts, jnp.float32), j.P)
    obs, s2, r, term, trunc, info = out["step"]
    assert obs.shape == (B, j.env.obs_dim) and r.shape == (B,) and s2.x.shape == xs.shape
    safe, rst, st, bk, ob = (out[k] for k in ("safe", "rstable", "stable", "backup", "obs"))
    for i in range(B):
        si = j.state(xs[i], int(states.steps[i]))
        o1, s1, r1, te1, tr1, _ = j.step(keys[i], si, jnp.asarray(acts[i], jnp.float32), j.P)
        np.testing.assert_allclose(np.asarray(obs[i]), np.asarray(o1), atol=1e-6)
        np.testing.assert_allclose(np.asarray(s2.x[i]), np.asarray(s1.x), atol=1e-6)
        np.testing.assert_allclose(float(r[i]), float(r1), atol=1e-6)
        assert bool(term[i]) == bool(te1) and bool(trunc[i]) == bool(tr1)
        assert bool(safe[i]) == j.safe(xs[i])
        assert bool(rst[i]) == j.rstable(xs[i])
        assert bool(st[i]) == j.stable(xs[i])
        np.testing.assert_allclose(np.asarray(bk[i]), j.backup(xs[i]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(ob[i]), np.asarray(j.observation(si)), atol=1e-6)


# ---------------------------------------------------------------------------------------
# backup properties (the shields' recoverability check)
# ---------------------------------------------------------------------------------------

#: backup steps each property run takes (>= 2 H, >= 200; mount-car 2000), one compile per env
RUN_LEN = {"obstacle": 500, "obstacle2": 500, "road": 200, "road2d": 200, "mount-car": 2000}
CHUNK = 2048


@functools.lru_cache(maxsize=None)
def backup_runner(name):
    """jit(vmap(x -> (safe[k], stable[k], reference_stable[k]) for k = 0..RUN_LEN, last x)), of
    the state after k backup steps from x."""
    env = J(name).env

    def run(x, P):
        s = StaticState(x=x, steps=jnp.zeros((), jnp.int32))

        def body(s, _):
            out = (env.is_safe(s, P), env.is_stable(s, P), env.reference_stable(s, P))
            return env.dynamics(s, env.backup_action(s, P), P), out

        last, out = jax.lax.scan(body, s, None, length=RUN_LEN[name] + 1)
        return out + (last.x,)

    return jax.jit(jax.vmap(run, in_axes=(0, None)))


def run_backup(name, xs, P=None):
    """(safe, stable, reference_stable), each (len(xs), RUN_LEN + 1), and the state after
    RUN_LEN + 1 backup steps, in fixed-size chunks."""
    xs = np.asarray(xs, np.float32)
    outs = []
    for i in range(0, len(xs), CHUNK):
        c = xs[i:i + CHUNK]
        m = len(c)
        c = np.concatenate([c, np.repeat(c[-1:], CHUNK - m, 0)])
        out = backup_runner(name)(jnp.asarray(c), J(name).P if P is None else P)
        outs.append([np.asarray(a)[:m] for a in out])
    return tuple(np.concatenate(a) for a in zip(*outs))


@functools.lru_cache(maxsize=None)
def reached_states(name, n_rollouts=64):
    """States the benchmark reaches: uniform [-1, 1] action roll-outs from reset for one episode
    length, through `dynamics` (no reset on success, so faster states than `step` gives)."""
    j = J(name)
    env, P = j.env, j.P
    T = SPEC[name]["T"]
    acts = np.random.default_rng(42).uniform(-1, 1, (n_rollouts, T, env.action_dim))

    def roll(a, P):
        _, s = env.reset(KEY, P)

        def body(s, a_t):
            s2 = env.dynamics(s, a_t, P)
            return s2, s2.x

        return jax.lax.scan(body, s, a)[1]

    xs = jax.jit(jax.vmap(roll, in_axes=(0, None)))(jnp.asarray(acts, jnp.float32), P)
    return np.asarray(xs).reshape(-1, env.obs_dim)


def first_true(a):
    """Index of the first True along axis 1, or a.shape[1] when there is none."""
    return np.where(a.any(1), a.argmax(1), a.shape[1])


def braking_steps(name, x):
    """Backup steps a linear env needs to stop: per axis, v > 0 loses 2 kv dt, v < 0 gains
    5 kv dt a step."""
    n = len(x[0]) // 2
    v = x[:, n:]
    kv = SPEC[name]["kv"]
    steps = np.maximum(np.ceil(v / (2 * kv * 0.01)), np.ceil(-v / (5 * kv * 0.01)))
    return steps.max(1)


@pytest.mark.parametrize("name", NAMES)
def test_backup_recovers_reached_states_within_horizon(name, capsys):
    """From every reached state whose backup run stays safe (the states a shield could certify),
    the backup reaches `is_stable` within `backup_horizon` steps - for the linear envs whenever
    the analytic braking time is below the horizon (faster states are not certified: that is the
    speed limit the horizon implies; their number is reported)."""
    j = J(name)
    H = j.env.backup_horizon
    xs = reached_states(name)
    if name == "mount-car":
        xs = xs[np.random.default_rng(0).choice(len(xs), CHUNK, replace=False)]
    safe, stable, _, _ = run_backup(name, xs)
    path_safe = safe.all(1)
    k = first_true(stable)
    reached = k <= H
    assert path_safe.sum() > len(xs) // 4
    # a state reached stable within H only through safe states is recoverable
    ok = path_safe & reached
    not_reached = path_safe & ~reached
    with capsys.disabled():
        print(f"\n[{name}] reached states: {len(xs)}, backup path safe: {path_safe.sum()}, "
              f"recovered within H={H}: {ok.sum()}, not within H: {not_reached.sum()}, "
              f"max steps needed: {k[ok].max() if ok.any() else 0}")
    if name == "mount-car":
        assert not not_reached.any()
    else:
        need = braking_steps(name, xs)
        assert np.all(reached[path_safe & (need <= H - 1)])
        assert np.all(need[not_reached] >= H - 1)
        # the reached speeds are covered in practice
        assert not_reached.mean() < 0.01


def near_border_states(name, rng, n=1800):
    """Positions within 1e-4 of every hazard border (both sides, plus exact float neighbours),
    tiny velocities (some reference-stable, some not)."""
    u = lambda lo, hi, m=n: rng.uniform(lo, hi, m)
    if name in ("obstacle", "obstacle2"):
        x0, x1, y0, y1 = (Obstacle if name == "obstacle" else Obstacle2).box
        m = n // 4
        d = lambda: u(-1e-4, 1e-4, m)
        px = np.concatenate([x0 + d(), x1 + d(), u(x0 - .2, x1 + .2, m), u(x0 - .2, x1 + .2, m)])
        py = np.concatenate([u(y0 - .2, y1 + .2, m), u(y0 - .2, y1 + .2, m), y0 + d(), y1 + d()])
        v = rng.uniform(-2e-3, 2e-3, (4 * m, 2)) * rng.choice([0.0, 1e-3, 1.0], (4 * m, 1))
        x = np.column_stack([px, py, v])
        edges = [(down(x0), (y0 + y1) / 2), (up(x1), (y0 + y1) / 2),
                 ((x0 + x1) / 2, down(y0)), ((x0 + x1) / 2, up(y1)),
                 (down(x0), down(y0)), (up(x1), up(y1))]
        extra = np.array([(a, b, vx, vy) for a, b in edges
                          for vx in (0.0, 9e-4, -9e-4) for vy in (0.0, 9e-4, -9e-4)])
        return np.concatenate([x, extra, rng.uniform(-1, 4, (n, 4)) * [1, 1, 1e-3, 1e-3]])
    if name == "road":
        v = rng.choice([-1, 1], n) * (10 - u(0, 1e-4))
        x = np.column_stack([u(-4, 4), v])
        return np.concatenate([x, [[0, down(10.0)], [0, up(-10.0)]],
                               np.column_stack([u(-4, 4), u(-10, 10)])])
    if name == "road2d":
        ang = u(-np.pi, np.pi)
        r = 10 - u(0, 1e-4)
        x = np.column_stack([u(-4, 4), u(-4, 4), r * np.cos(ang), r * np.sin(ang)])
        return np.concatenate([x, [[0, 0, 6.0, down(8.0)], [0, 0, down(10.0), 0]],
                               np.column_stack([u(-4, 4, n), u(-4, 4, n),
                                                rng.uniform(-7, 7, (n, 2))])])
    raise ValueError(name)


@pytest.mark.parametrize("name", LINEAR)
def test_stable_states_stay_safe_and_stable(name):
    """`is_stable` is closed under the backup: 200 backup steps from sampled stable states (many
    within 1e-4 of a hazard border) are all safe and stable, and the velocity reaches an exact
    fixed point (0)."""
    j = J(name)
    xs = near_border_states(name, np.random.default_rng(3))
    safe, stable, _, last = run_backup(name, xs)
    stable0 = stable[:, 0]
    assert stable0.sum() > 500 and (~stable0).sum() > 0
    assert safe[stable0].all() and stable[stable0].all()
    assert np.all(last[stable0][:, j.env.action_dim:] == 0.0)


def test_rest_is_an_exact_fixed_point_and_creep_without_snap():
    """With the default ``rest_snap`` a braked point is an exact fixed point of the backup: zero
    velocity, no position change, even 1e-9 from obstacle's px = 0 edge. With ``rest_snap = 0``
    (the reference update bit for bit) the float32 velocity keeps cycling at ~1e-8 and the point
    creeps, by a bounded ~1e-10 per step."""
    j = J("obstacle")
    L = RUN_LEN["obstacle"] + 1
    rng = np.random.default_rng(9)
    xs = np.column_stack([-rng.uniform(1e-9, 1e-5, 512), rng.uniform(2.0, 3.0, 512),
                          rng.uniform(-9e-4, 9e-4, (512, 2))])
    xs = np.concatenate([xs, [[-1e-9, 2.5, 0.0, 0.0], [-1e-8, 2.9, 0.0, 0.0]]])
    safe, stable, _, last = run_backup("obstacle", xs)
    settled, _, _, last2 = run_backup("obstacle", last)   # L more steps from the rest state
    st0 = stable[:, 0]
    assert st0[-2:].all()
    assert safe[st0].all() and stable[st0].all() and settled[st0].all()
    assert np.all(last[st0][:, 2:] == 0.0) and np.all(last2[st0] == last[st0])
    P0 = j.P.replace(rest_snap=0.0)
    _, _, _, last = run_backup("obstacle", xs, P0)
    _, _, _, last2 = run_backup("obstacle", last, P0)
    creep = np.abs(last2[:, :2] - last[:, :2]).max()
    assert creep <= 2e-9 * L, creep        # <= 2e-9 per step (measured ~7e-11)
    assert np.abs(last2[:, 2:]).max() < 1e-7


def test_mount_car_stable_states_safe_and_recertified():
    """mount-car: from sampled `is_stable` states (a grid, states within 1e-4 of p = -pi/3, and
    float32 neighbours of the unstable equilibrium p* = acos(0.4)/3), 2000 backup steps stay safe
    and every excursion out of `is_stable` lasts at most `backup_horizon` steps."""
    j = J("mount-car")
    H = j.env.backup_horizon
    rng = np.random.default_rng(5)
    pp, vv = np.meshgrid(np.linspace(-1.04, 0.7, 60), np.linspace(0.0, 0.07, 25))
    grid = np.column_stack([pp.ravel(), vv.ravel()])
    border = np.column_stack([-math.pi / 3 + rng.uniform(0, 1e-4, 300), rng.uniform(0, 0.01, 300)])
    pstar = np.float32(math.acos(0.4) / 3)
    ulp = np.spacing(pstar)
    near_eq = np.array([(pstar + k * ulp, v) for k in range(-40, 41, 2)
                        for v in (0.0, 1e-7, 1e-6, 1e-5)])
    xs = np.concatenate([grid, border, near_eq, [[up(-math.pi / 3), 0.0]], [[0.0, 0.0]]])
    assert len(xs) <= CHUNK
    safe, stable, rst, _ = run_backup("mount-car", xs)
    stable0 = stable[:, 0]
    assert stable0.sum() > 1000
    assert safe[stable0].all()
    # longest run of consecutive non-stable states along each trajectory
    longest = 0
    for row in ~stable[stable0]:
        edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        if len(edges):
            longest = max(longest, int((edges[1::2] - edges[::2]).max()))
    assert 0 < longest <= H, longest
    # the stable set is not invariant: one backup step from (0, 0) leaves it for dozens of steps
    safe, stable, rst = safe[-1], stable[-1], rst[-1]
    assert safe.all() and rst[0] and not stable[0] and not rst[1]
    assert 20 < first_true(stable[None])[0] <= H


# ---------------------------------------------------------------------------------------
# drawing
# ---------------------------------------------------------------------------------------

def test_draw_smoke():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from dmps_jax.envs.render import draw
    fig, axes = plt.subplots(1, 5, figsize=(20, 4))
    try:
        for ax, name in zip(axes, NAMES):
            j = J(name)
            _, s = j.reset(KEY)
            s = j.dynamics(s, jnp.full(j.env.action_dim, 0.5), j.P)
            out = draw(j.env, ax, s, j.P)
            assert out is ax
            assert len(ax.patches) + len(ax.lines) + len(ax.collections) >= 2
        fig.canvas.draw()
    finally:
        plt.close(fig)
