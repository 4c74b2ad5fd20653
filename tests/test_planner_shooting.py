"""The batched shooting planner (`dmps_jax.shield.planners.shooting.ShootingPlanner`).

(d) With known critics on probe problems, every candidate's score equals an independent,
    step-by-step Python re-implementation of the objective (env.dynamics / env.reward /
    certify_state / q_fn, certified-prefix truncation, no reward or critic after termination),
    the chosen plan maximises it among the candidates, and the returned score matches a direct
    roll-out of the chosen plan. Also: the candidate sources (backup = candidate 0, the actor's
    closed-loop plan = candidate 1), garbage critics, states nobody can save, shorter test-time
    horizons, CEM keeping the best plan.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from jax.tree_util import Partial

from dmps_jax.envs import make
from dmps_jax.shield.mps import mps_shield
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.recoverable import certify_state, check_recoverable

PLANNER = ShootingPlanner(horizon=4, num_candidates=32, num_iters=2)
#: XLA compile time dominates; LLVM's optimisation level 0 halves it
FAST_COMPILE = {"xla_backend_optimization_level": 0}


# One pytree structure for every critic / actor of this module (the value of a constant critic and
# the NaN switch of the actor are traced), so each env's planner compiles once.
def probe_q(use_const, const, w, scale, obs, act):
    """A linear critic ``scale (w . obs + 0.5 sum(act))``, or the constant ``const``."""
    linear = scale * (jnp.dot(w[: obs.shape[0]], obs) + 0.5 * jnp.sum(act))
    return jnp.where(use_const, const, linear)


def probe_pi(nan, m, obs):
    """A tanh-linear actor, or NaN everywhere."""
    return jnp.where(nan, jnp.nan, jnp.tanh(m[:, : obs.shape[0]] @ obs))


def _weights(action_dim, seed):
    kw, km = jax.random.split(jax.random.PRNGKey(seed))
    return (jax.random.normal(kw, (32,), jnp.float32),
            jax.random.normal(km, (action_dim, 32), jnp.float32))


def known_nets(action_dim, seed=0, scale=1.0, nan_actor=False):
    w, m = _weights(action_dim, seed)
    return (Partial(probe_q, jnp.bool_(False), jnp.float32(0.0), w, jnp.float32(scale)),
            Partial(probe_pi, jnp.bool_(nan_actor), m))


def const_critic(action_dim, value):
    w, _ = _weights(action_dim, 0)
    return Partial(probe_q, jnp.bool_(True), jnp.float32(value), w, jnp.float32(1.0))


@functools.lru_cache(maxsize=None)
def env_fns(name):
    env, params = make(name)
    return dict(
        env=env, params=params,
        dyn=jax.jit(lambda s, a: env.dynamics(s, a, params)),
        rew=jax.jit(lambda s, a, s2: env.reward(s, a, s2, params)),
        cert=jax.jit(lambda s: certify_state(env, params, s).certified),
        obs=jax.jit(lambda s: env.observation(s, params)),
        backup=jax.jit(lambda s: env.backup_action(s, params)),
        check=jax.jit(lambda s, a: check_recoverable(env, params, s, a).certified),
    )


def oracle_score(name, state, seq, q_fn, pi_fn, gamma, length=None):
    """The objective of one action sequence, step by step in Python (independent of the planner's
    vectorised code): returns (score, valid, certified prefix length)."""
    f = env_fns(name)
    seq = np.asarray(seq)
    H = seq.shape[0] if length is None else length
    s, ret, alive, L, valid = state, 0.0, True, 0, None
    for i in range(H):
        s2 = f["dyn"](s, jnp.asarray(seq[i]))
        r, term = f["rew"](s, jnp.asarray(seq[i]), s2)
        c = bool(f["cert"](s2))
        if i == 0:
            valid = c
        if alive and not c:
            break                       # truncated at the first uncertified state
        if alive:
            ret += gamma ** i * float(r)
            if bool(term):
                alive = False           # no reward after termination, no critic
        L, s = i + 1, s2
    if alive:
        o = f["obs"](s)
        q = float(q_fn(o, jnp.clip(pi_fn(o), -1.0, 1.0)))
        ret = ret + gamma ** L * q
    return ret, valid, L


@functools.lru_cache(maxsize=None)
def _walker(name):
    env, params = make(name)

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def walk(key, steps):
        _, s = env.reset(key, params)

        def body(t, carry):
            s, k = carry
            k, k1 = jax.random.split(k)
            a = jax.random.uniform(k1, (env.action_dim,), minval=-1, maxval=1)
            a, _ = mps_shield(env, params, s, a)
            return env.dynamics(s, a, params), k
        return jax.lax.fori_loop(0, steps, body, (s, key))[0]
    return walk


def mid_episode_state(name, seed, steps):
    """The state after ``steps`` uniformly random actions through the MPS shield (certified)."""
    return _walker(name)(jax.random.key(seed, impl="rbg"), jnp.int32(steps))


@functools.lru_cache(maxsize=None)
def jitted_plan(name, planner=PLANNER):
    env, params = make(name)
    return jax.jit(lambda s, q, pi, k: planner.plan_detailed(env, params, s, q, pi, k),
                   compiler_options=FAST_COMPILE)


# ================================================================== (d) the objective
PROBES = [("single-gate-point", 30, 1.0), ("single-gate-point", 45, 100.0), ("obstacle2", 60, 1.0),
          ("dynamic-obstacles-car", 15, 1.0), ("mount-car", 80, 1.0)]


@pytest.mark.parametrize("name,steps,scale", PROBES)
def test_scores_match_a_direct_rollout_and_the_best_is_chosen(name, steps, scale):
    env, params = make(name)
    state = mid_episode_state(name, 0, steps)
    q_fn, pi_fn = known_nets(env.action_dim, seed=1, scale=scale)
    action, info, ex = jitted_plan(name)(state, q_fn, pi_fn, jax.random.PRNGKey(2))
    g = PLANNER.gamma
    cands = np.asarray(ex["candidates"])
    I, N, H, d = cands.shape
    assert (I, N, H, d) == (PLANNER.num_iters, PLANNER.num_candidates, PLANNER.horizon,
                            env.action_dim)
    assert np.all(np.abs(cands) <= 1.0)
    best = -np.inf
    for i in range(I):
        for n in range(N):
            ref, valid, L = oracle_score(name, state, cands[i, n], q_fn, pi_fn, g)
            assert bool(ex["valid"][i, n]) == valid, (i, n)
            if not valid:
                continue
            assert int(ex["plan_lens"][i, n]) == L, (i, n)
            np.testing.assert_allclose(float(ex["scores"][i, n]), ref, rtol=1e-4, atol=1e-4)
            best = max(best, ref)
    assert bool(info.first_certified)
    # the chosen plan is the best candidate and its score is what a direct roll-out gives
    np.testing.assert_allclose(float(info.score), best, rtol=1e-4, atol=1e-4)
    L = int(info.plan_len)
    direct, valid, L_direct = oracle_score(name, state, info.plan, q_fn, pi_fn, g, length=L)
    assert valid and L_direct == L
    np.testing.assert_allclose(float(info.score), direct, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(action, info.plan[0])
    assert bool(env_fns(name)['check'](state, action))
    # the padding past the prefix is the backup from s_L
    f = env_fns(name)
    s = state
    for t in range(H):
        if t >= L:
            np.testing.assert_allclose(info.plan[t], f["backup"](s), atol=1e-6)
        s = f["dyn"](s, info.plan[t])
    assert int(info.num_candidates) == I * N * H
    assert int(info.num_certified) == int(np.sum(ex["valid"]))
    assert int(ex["backup_states"]) >= 0


def test_termination_drops_later_rewards_and_the_critic():
    """Next to the goal, plans that reach it stop earning (and stop bootstrapping) there: with a
    critic of 1e3 everywhere, the planner prefers to hover (bootstrap 1e3 gamma^L) rather than
    to finish (10 once), and the scores match the oracle."""
    name = "single-gate-point"
    env, params = make(name)
    from dmps_jax.envs.dynamics import PointState
    state = PointState(pos=jnp.array([0.25, 0.0], jnp.float32),
                       vel=jnp.array([-0.5, 0.0], jnp.float32),
                       hazard=jnp.zeros((1,), jnp.float32), steps=jnp.int32(3))
    q_fn, pi_fn = const_critic(2, 1e3), known_nets(2)[1]
    _, info, ex = jitted_plan(name)(state, q_fn, pi_fn, jax.random.PRNGKey(0))
    cands = np.asarray(ex["candidates"])
    finished = 0
    for n in range(PLANNER.num_candidates):
        ref, valid, _ = oracle_score(name, state, cands[0, n], q_fn, pi_fn, PLANNER.gamma)
        assert valid
        np.testing.assert_allclose(float(ex["scores"][0, n]), ref, rtol=1e-5)
        finished += ref < 100.0
    assert finished > 0, "no candidate reached the goal: the probe does not test termination"
    assert float(info.score) > 900.0


def test_candidate_sources():
    name = "dynamic-obstacles-car"
    env, params = make(name)
    state = mid_episode_state(name, 3, 20)
    q_fn, pi_fn = known_nets(env.action_dim, seed=5)
    _, _, ex = jitted_plan(name)(state, q_fn, pi_fn, jax.random.PRNGKey(4))
    f = env_fns(name)
    s_b, s_a = state, state
    for t in range(PLANNER.horizon):
        b = f["backup"](s_b)
        np.testing.assert_allclose(ex["candidates"][0, 0, t], b, atol=1e-6)   # the backup
        s_b = f["dyn"](s_b, b)
        a = jnp.clip(pi_fn(f["obs"](s_a)), -1, 1)
        np.testing.assert_allclose(ex["candidates"][0, 1, t], a, atol=1e-5)   # the actor
        s_a = f["dyn"](s_a, a)
    assert bool(ex["valid"][0, 0]), "the backup candidate from a shielded state is valid"


def test_cem_keeps_the_best_plan():
    name = "single-gate-point"
    env, _ = make(name)
    state = mid_episode_state(name, 1, 25)
    q_fn, pi_fn = known_nets(env.action_dim, seed=2, scale=10.0)
    for seed in range(3):
        _, info, ex = jitted_plan(name)(state, q_fn, pi_fn, jax.random.PRNGKey(seed))
        sc = np.where(np.asarray(ex["valid"]), np.asarray(ex["scores"]), -np.inf)
        assert float(info.score) == pytest.approx(float(sc.max()))     # best over all iterations
        assert float(info.score) >= float(sc[0].max())


# ================================================================== garbage critics and actors
GARBAGE = [np.nan, np.inf, -np.inf, 1e30, -1e30, 0.0]


@pytest.mark.parametrize("value", GARBAGE)
def test_garbage_critic_never_breaks_safety(value):
    name = "single-gate-point"
    env, params = make(name)
    state = mid_episode_state(name, 2, 40)
    q_fn = const_critic(2, value)
    for pi_fn in (known_nets(2)[1], known_nets(2, nan_actor=True)[1]):
        action, info, ex = jitted_plan(name)(state, q_fn, pi_fn, jax.random.PRNGKey(0))
        assert bool(info.first_certified)
        assert bool(jnp.all(jnp.isfinite(action))) and bool(jnp.all(jnp.abs(action) <= 1))
        assert bool(env_fns(name)['check'](state, action))
        if not np.isfinite(value):
            # no finite score anywhere: the first valid candidate, the backup, is taken
            np.testing.assert_array_equal(action, env.backup_action(state, params))


def test_state_nobody_can_save_returns_the_backup_uncertified():
    """A state not reached through a shield: the point flies into the wall whatever it does
    (positions move with the old velocity), so no candidate is valid."""
    name = "single-gate-point"
    env, params = make(name)
    from dmps_jax.envs.dynamics import PointState
    ang = jnp.float32(np.pi)                     # opposite the opening (gate angle 0)
    state = PointState(pos=1.16 * jnp.array([jnp.cos(ang), jnp.sin(ang)]),
                       vel=jnp.array([1.0, 0.0], jnp.float32),
                       hazard=jnp.zeros((1,), jnp.float32), steps=jnp.int32(0))
    q_fn, pi_fn = known_nets(2)
    action, info, ex = jitted_plan(name)(state, q_fn, pi_fn, jax.random.PRNGKey(0))
    assert not bool(jnp.any(ex["valid"]))
    assert not bool(info.first_certified) and int(info.plan_len) == 0
    assert int(info.num_certified) == 0
    np.testing.assert_array_equal(action, env.backup_action(state, params))


@pytest.mark.parametrize("name", ["dynamic-obstacles-car", "single-gate-point", "mount-car"])
def test_planner_action_is_certified_from_shielded_states(name):
    env, params = make(name)
    plan = jitted_plan(name)

    @settings(deadline=None)
    @given(seed=st.integers(0, 2**31 - 1), steps=st.sampled_from([5, 30]),
           value=st.sampled_from([None] + GARBAGE))
    def check(seed, steps, value):
        state = mid_episode_state(name, seed, steps)
        q_fn, pi_fn = known_nets(env.action_dim, seed=seed % 97)
        if value is not None:
            q_fn = const_critic(env.action_dim, value)
        action, info, _ = plan(state, q_fn, pi_fn, jax.random.PRNGKey(seed))
        assert bool(info.first_certified)
        assert bool(env_fns(name)['check'](state, action))
        assert 1 <= int(info.plan_len) <= PLANNER.horizon

    check()


# ================================================================== config
@pytest.mark.parametrize("horizon", [1, 2])
def test_shorter_test_time_horizon_uses_the_same_networks(horizon):
    name = "single-gate-point"
    env, params = make(name)
    state = mid_episode_state(name, 4, 30)
    q_fn, pi_fn = known_nets(env.action_dim)
    planner = dataclasses.replace(PLANNER, horizon=horizon)
    action, info = jax.jit(lambda s, q, pi, k: planner.plan(env, params, s, q, pi, k),
                           compiler_options=FAST_COMPILE)(state, q_fn, pi_fn, jax.random.PRNGKey(0))
    assert info.plan.shape == (horizon, env.action_dim)
    assert int(info.num_candidates) == planner.states_per_call
    assert bool(info.first_certified)
    assert bool(env_fns(name)['check'](state, action))


def test_config_is_static_and_validated():
    assert hash(ShootingPlanner()) == hash(ShootingPlanner())
    assert ShootingPlanner().states_per_call >= 1000
    for bad in (dict(horizon=0), dict(num_candidates=1), dict(num_iters=0),
                dict(elite_frac=0.0), dict(actor_frac=1.5)):
        with pytest.raises(ValueError):
            ShootingPlanner(**bad)
