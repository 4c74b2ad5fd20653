"""The DMPS shield (`dmps_jax.shield.dmps`) with the shooting planner.

(a) safety on all 13 benchmarks: from reset states, shielded rollouts driven by hypothesis-drawn
    proposals (random, far outside [-1, 1], NaN/+-inf, the boundary-hugging adversary, steering
    into the nearest hazard at full force, the garbage actor's own proposal) and garbage critics
    (NaN, 1e30, constant, -inf, +inf) never enter an unsafe state, and every entered state is
    certified; each (env, planner) rollout is compiled once and reused.
(b) planning never changes the real env state (bitwise), and the real trajectory is exactly the
    executed actions applied with `env.dynamics` (the hazards move as without planning).
(c) the paper's Figure 2 situation (single-gate-point, agent heading for the wall just beside the
    opening): DMPS steers through the opening, MPS brakes in front of the wall.
(e) a batched (named-axis vmap / `dmps_shield_batch`) shield keeps a real `cond`.
(f) new critic / actor weights do not recompile.
"""
from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp
from jax.tree_util import Partial

from dmps_jax.envs import make
from dmps_jax.shield.certificate import certificate_of
from dmps_jax.shield.dmps import dmps_shield, dmps_shield_batch
from dmps_jax.shield.mps import mps_shield
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.recoverable import INVALID_ACTION, certify_state, check_recoverable
from selection import benchmarks
from shield_harness import (
    LyingPlanner, boundary_adversary, make_rollout, replay_through_oracle, steer_into_hazard,
)

STEPS, BATCH = 40, 4
PLANNER = ShootingPlanner(horizon=4, num_candidates=32, num_iters=2)
AXIS = "rollouts"
#: XLA compile time dominates these tests (one rollout per env); LLVM's optimisation level 0
#: halves it and changes nothing the tests check. Envs with long backup horizons (the static
#: obstacle envs: 250 steps) run their checks long enough that level 1 pays off.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def compile_options(env):
    return FAST_COMPILE if env.backup_horizon <= 100 else {"xla_backend_optimization_level": 1}

# ---------------------------------------------------------------- critics and actors, as pytrees
#: critic modes: 0 sensible, 1 NaN, 2 1e30, 3 constant, 4 -inf, 5 +inf
NUM_CRITIC_MODES = 6


def garbage_q(mode, w, obs, act):
    sensible = jnp.dot(w[: obs.shape[0]], obs) - jnp.sum(act ** 2)
    values = jnp.stack([sensible, jnp.float32(jnp.nan), jnp.float32(1e30), jnp.float32(3.0),
                        jnp.float32(-jnp.inf), jnp.float32(jnp.inf)])
    return values[mode]


def garbage_pi(mode, m, obs):
    """A tanh-linear actor; with critic mode 1 (NaN) the actor returns NaN too."""
    a = jnp.tanh(m[:, : obs.shape[0]] @ obs)
    return jnp.where(mode == 1, jnp.nan, a)


def nets(mode, seed, action_dim):
    kw, km = jax.random.split(jax.random.PRNGKey(seed))
    w = jax.random.normal(kw, (32,), jnp.float32)
    m = jax.random.normal(km, (action_dim, 32), jnp.float32)
    mode = jnp.asarray(mode, jnp.int32)
    return Partial(garbage_q, mode, w), Partial(garbage_pi, mode, m)


def tree_close(a, b):
    """Leaf-wise equal up to float rounding (XLA may fuse the same formula differently)."""
    leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda x, y: jnp.all(jnp.abs(x - y) <= 1e-6 * (1.0 + jnp.abs(y)))
        if jnp.issubdtype(x.dtype, jnp.floating) else jnp.all(x == y), a, b))
    return jnp.all(jnp.stack(leaves))


@functools.lru_cache(maxsize=None)
def dmps_rollout(name, planner=PLANNER):
    """Jitted ``rollout(key, proposals (B, T, d), mode (B,), critic_mode (B,), net_seed)``.

    Proposal modes: 0 the given proposals, 1 the boundary-hugging adversary, 2 steer into the
    nearest hazard, 3 the (garbage) actor's own proposal. The B rollouts are vmapped with a named
    axis and the shield gates its planner on ``psum(triggered) > 0``."""
    env, params = make(name)

    def one(key, proposals, mode, critic_mode, net_seed):
        q_fn, pi_fn = nets(critic_mode, net_seed, env.action_dim)
        key, reset_key = jax.random.split(key)
        _, state = env.reset(reset_key, params)
        cert = certificate_of(env, params, state, getattr(planner, "check_horizon", None))[1]

        def step(carry, given_action):
            state, cert, key = carry
            key, k_adv, k_shield, k_env = jax.random.split(key, 4)
            proposal = jnp.select(
                [mode == 0, mode == 1, mode == 2],
                [given_action, boundary_adversary(env, params, state, k_adv, given_action),
                 steer_into_hazard(env, params, state)],
                pi_fn(env.observation(state, params)))
            action, info = dmps_shield(env, params, state, proposal, q_fn, pi_fn, k_shield,
                                       planner, axis_name=AXIS, certificate=cert)
            _, next_state, _, _, _, env_info = env.commit(k_env, state, action,
                                                          info.next_state, params)
            entered = env_info["final_state"]
            out = {
                "unsafe": env_info["unsafe"] | ~env.is_safe(entered, params),
                "certified": certify_state(env, params, entered).certified,
                "triggered": info.triggered,
                "plan_ok": ~info.triggered | info.plan.first_certified,
                "fallback": info.fallback_certified,
                "action": action,
                # the real state moves only by the executed action (planning changes nothing)
                "consistent": tree_close(entered, env.dynamics(state, action, params)),
            }
            return (next_state, info.certificate, key), out

        _, outs = jax.lax.scan(step, (state, cert, key), proposals)
        return outs

    @functools.partial(jax.jit, compiler_options=compile_options(env))
    def rollout(key, proposals, mode, critic_mode, net_seed):
        keys = jax.random.split(key, proposals.shape[0])
        return jax.vmap(one, in_axes=(0, 0, 0, 0, None), axis_name=AXIS)(
            keys, proposals, mode, critic_mode, net_seed)

    return env, params, rollout


def rkey(seed):
    """A typed "rbg" key: jax.random's default threefry costs seconds of XLA compile time per
    rollout on CPU; the rollouts' random numbers need no more than RngBitGenerator."""
    return jax.random.key(seed, impl="rbg")


proposal_values = st.one_of(
    st.floats(-1.0, 1.0, width=32),
    st.floats(-1e6, 1e6, width=32),
    # float32 values (hypothesis 6.177 refuses an element float32 cannot represent)
    st.sampled_from([float(np.float32(v)) for v in (np.nan, np.inf, -np.inf, 1e30, -1e30,
                                                    1.0, -1.0, 0.0)]),
)


# ================================================================== (a) safety on all 13 envs
@pytest.mark.parametrize("name", benchmarks())
def test_dmps_never_unsafe(name):
    env, params, rollout = dmps_rollout(name)

    @settings(deadline=None)
    @given(proposals=hnp.arrays(np.float32, (BATCH, STEPS, env.action_dim),
                                elements=proposal_values),
           mode=hnp.arrays(np.int32, (BATCH,), elements=st.integers(0, 3)),
           critic_mode=hnp.arrays(np.int32, (BATCH,), elements=st.integers(0, NUM_CRITIC_MODES - 1)),
           seed=st.integers(0, 2**31 - 1), net_seed=st.integers(0, 1000))
    def check(proposals, mode, critic_mode, seed, net_seed):
        out = jax.device_get(rollout(rkey(seed), jnp.asarray(proposals),
                                     jnp.asarray(mode), jnp.asarray(critic_mode),
                                     jnp.int32(net_seed)))
        assert not out["unsafe"].any(), "DMPS entered an unsafe state"
        assert out["certified"].all(), "DMPS entered a state that is not certified"
        assert out["plan_ok"].all(), "the planner returned an uncertified first action"
        assert out["fallback"].all(), "the shield's fallback was not certified"
        assert np.isfinite(out["action"]).all() and (np.abs(out["action"]) <= 1.0).all()
        assert out["consistent"].all()

    check()
    # the garbage proposals do make the shield work (that the adversaries do on every benchmark
    # is asserted in test_shield_mps.py, with longer rollouts)
    B = BATCH
    props = np.full((B, STEPS, env.action_dim), np.nan, np.float32)
    out = rollout(rkey(0), jnp.asarray(props), jnp.array([0, 1, 2, 3], jnp.int32)[:B],
                  jnp.array([0, 1, 2, 4], jnp.int32)[:B], jnp.int32(0))
    assert bool(jnp.all(out["triggered"][0])), "NaN proposals must always trigger"
    assert not bool(jnp.any(out["unsafe"])) and bool(jnp.all(out["certified"]))


# ================================================================== (a') a planner that lies
@pytest.mark.parametrize("name", ["double-gates+-point", "dynamic-obstacles-car", "obstacle2"])
def test_dmps_never_executes_a_lying_planners_action(name):
    env, params = make(name)

    def shield_fn(state, proposal, key, cert):
        return dmps_shield(env, params, state, proposal, None, None, key, LyingPlanner(),
                           certificate=cert)

    rollout = make_rollout(env, params, shield_fn, STEPS, BATCH)

    @settings(deadline=None, max_examples=10)
    @given(proposals=hnp.arrays(np.float32, (BATCH, STEPS, env.action_dim),
                                elements=proposal_values),
           mode=hnp.arrays(np.int32, (BATCH,), elements=st.integers(0, 3)),
           seed=st.integers(0, 2**31 - 1))
    def check(proposals, mode, seed):
        out = jax.device_get(rollout(jax.random.PRNGKey(seed), jnp.asarray(proposals),
                                     jnp.asarray(mode)))
        assert not out["unsafe"].any(), "DMPS executed a lying planner's unsafe action"
        assert out["certified"].all() and out["fallback"].all()
        assert out["rejected"].sum() <= out["triggered"].sum()

    check()
    # steered into the hazard, the liar's random actions are rejected, and the episode stays
    # safe under the float64 oracle too
    props = np.zeros((BATCH, STEPS, env.action_dim), np.float32)
    out = jax.device_get(rollout(jax.random.PRNGKey(3), jnp.asarray(props),
                                 jnp.full((BATCH,), 2, jnp.int32)))
    assert out["rejected"].sum() > 0, "the hazard-steering walk never caught the liar"
    assert not out["unsafe"].any()
    replay_through_oracle(name, out)


# ================================================================== single-call behaviour
@functools.lru_cache(maxsize=None)
def certified_successor(name):
    """Jitted ``(params, state, action) -> bool``: the successor is certified recoverable."""
    env, _ = make(name)
    return jax.jit(lambda p, s, a: check_recoverable(env, p, s, a).certified)


#: traces of `jitted_shield`'s function per env (test (f): new weights must not retrace)
TRACES: dict[str, int] = {}


@functools.lru_cache(maxsize=None)
def jitted_shield(name, planner=PLANNER):
    """``shield(params, state, proposal, q_fn, pi_fn, key)``, compiled once per env."""
    env, params = make(name)

    def shield(p, s, a, q, pi, k):
        TRACES[name] = TRACES.get(name, 0) + 1
        return dmps_shield(env, p, s, a, q, pi, k, planner)

    return env, params, jax.jit(shield, compiler_options=FAST_COMPILE)


@pytest.mark.parametrize("name", ["single-gate-point", "dynamic-obstacles-car"])
def test_accepted_proposal_and_placeholder_info(name):
    env, params, jshield = jitted_shield(name)
    shield = functools.partial(jshield, params)
    _, state = env.reset(jax.random.PRNGKey(1), params)
    q_fn, pi_fn = nets(0, 0, env.action_dim)
    backup = env.backup_action(state, params)           # certified from a reset state
    action, info = shield(state, backup, q_fn, pi_fn, jax.random.PRNGKey(0))
    assert not bool(info.triggered) and int(info.reason) == 0
    np.testing.assert_array_equal(action, backup)
    p = info.plan
    assert p.plan.shape == (PLANNER.horizon, env.action_dim)
    np.testing.assert_array_equal(p.plan[0], action)
    assert int(p.plan_len) == 0 and int(p.num_candidates) == 0 and int(p.num_certified) == 0
    assert bool(p.first_certified) and float(p.score) == 0.0
    # an invalid proposal triggers, and the planner's certified action is executed
    action, info = shield(state, jnp.full((env.action_dim,), jnp.nan, jnp.float32), q_fn, pi_fn,
                          jax.random.PRNGKey(0))
    assert bool(info.triggered) and int(info.reason) == INVALID_ACTION
    assert bool(info.plan.first_certified) and int(info.plan.plan_len) >= 1
    assert int(info.plan.num_candidates) == PLANNER.states_per_call
    assert bool(certified_successor(name)(params, state, action))
    np.testing.assert_array_equal(action, info.plan.plan[0])
    # clipping: the clipped proposal is what is checked and executed
    action, info = shield(state, jnp.full((env.action_dim,), 1e9, jnp.float32), q_fn, pi_fn,
                          jax.random.PRNGKey(0))
    assert bool(jnp.all(jnp.abs(action) <= 1.0))


def test_rejects_wrong_shape():
    env, params = make("single-gate-point")
    _, state = env.reset(jax.random.PRNGKey(0), params)
    q_fn, pi_fn = nets(0, 0, env.action_dim)
    with pytest.raises(ValueError, match="shape"):
        dmps_shield(env, params, state, jnp.zeros((3,)), q_fn, pi_fn, jax.random.PRNGKey(0),
                    PLANNER)


# ================================================================== (b) planning is pure
@pytest.mark.parametrize("name", ["single-gate-point", "dynamic-obstacles-car"])
def test_planning_never_changes_the_real_state(name):
    """The reference's MCTS moved the real obstacles (benchmarks.md, "Known defects"): here, a
    shield call that plans leaves the state it was given bitwise unchanged, along a shielded walk."""
    env, params, jshield = jitted_shield(name)
    shield = functools.partial(jshield, params)
    q_fn, pi_fn = nets(0, 3, env.action_dim)
    _, state = env.reset(jax.random.PRNGKey(7), params)
    dynamics = jax.jit(lambda s, a: env.dynamics(s, a, params))
    key = jax.random.PRNGKey(0)
    planned = 0
    for t in range(12):
        key, k1, k2, k3 = jax.random.split(key, 4)
        before = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state)
        # a triggering proposal: the planner runs
        action, info = shield(state, jnp.full((env.action_dim,), jnp.inf, jnp.float32), q_fn, pi_fn, k1)
        assert bool(info.triggered) and int(info.plan.num_candidates) > 0
        planned += 1
        after = jax.tree_util.tree_map(np.asarray, state)
        for b, a in zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after)):
            np.testing.assert_array_equal(b, a)      # obstacles / gates / agent did not move
        # the hazards then move exactly as they would after any other action
        moved = dynamics(state, action)
        braked = dynamics(state, env.backup_action(state, params))
        if hasattr(state, "hazard"):
            np.testing.assert_array_equal(moved.hazard, braked.hazard)
        # walk on with a random proposal through the same shield
        a, _ = shield(state, jax.random.uniform(k3, (env.action_dim,), minval=-1, maxval=1),
                      q_fn, pi_fn, k2)
        state = dynamics(state, a)
    assert planned == 12


# ================================================================== (c) Figure 2
def test_dmps_steers_through_the_opening_where_mps_brakes():
    """Single gate, held still (hazard_rate 0, the Figure 2 geometry): the agent is 3 degrees
    beside the opening's edge at radius 1.35, moving at 0.4 straight at the wall, and the actor
    keeps proposing "straight to the goal". MPS rejects the proposals and brakes in front of the
    wall for good; DMPS, with a critic that values being closer to the goal (through the opening),
    plans a certified detour through the opening and reaches the goal."""
    from dmps_jax.envs.dynamics import PointState

    env, params = make("single-gate-point")
    params = params.replace(hazard_rate=0.0)
    ang, r0 = np.deg2rad(63.0), 1.35
    s0 = PointState(pos=jnp.array([r0 * np.cos(ang), r0 * np.sin(ang)], jnp.float32),
                    vel=jnp.array([-0.4 * np.cos(ang), -0.4 * np.sin(ang)], jnp.float32),
                    hazard=jnp.zeros((1,), jnp.float32), steps=jnp.int32(0))
    # a critic that values being closer to the goal along the way through the opening (what a
    # trained critic learns): inside the ring -|p|, outside -(|p - w| + |w|), w the opening's
    # middle at radius 1.05
    def goal_critic(k, obs, a):
        p = obs[:2] * params.high_pos
        w = jnp.array([1.05, 0.0])
        outside = jnp.linalg.norm(p) > 1.1
        return -k * jnp.where(outside, jnp.linalg.norm(p - w) + 1.05, jnp.linalg.norm(p))
    q_fn = Partial(goal_critic, jnp.float32(10.0))
    # a PD controller to the goal: straight at the wall from here
    to_goal = lambda obs: jnp.clip(-2.0 * params.high_pos * obs[:2] - 2.0 * obs[2:4], -1.0, 1.0)
    pi_fn = Partial(to_goal)
    planner = ShootingPlanner(horizon=5, num_candidates=32, num_iters=2)
    T = 40

    @functools.partial(jax.jit, static_argnums=0, compiler_options=FAST_COMPILE)
    def roll(use_dmps, key):
        def body(carry, k):
            s, alive = carry
            prop = to_goal(env.observation(s, params))
            if use_dmps:
                a, _ = dmps_shield(env, params, s, prop, q_fn, pi_fn, k, planner)
            else:
                a, _ = mps_shield(env, params, s, prop)
            s2 = env.dynamics(s, a, params)
            rew, term = env.reward(s, a, s2, params)
            return (s2, alive & ~term), (jnp.where(alive, rew, 0.0), jnp.linalg.norm(s2.pos),
                                         env.is_safe(s2, params))
        return jax.lax.scan(body, (s0, jnp.bool_(True)), jax.random.split(key, T))[1]

    ret_m, rad_m, safe_m = roll(False, jax.random.PRNGKey(0))
    assert bool(jnp.all(safe_m))
    assert float(jnp.min(rad_m)) > 1.1, "MPS should stall in front of the wall"
    for seed in range(6):
        ret_d, rad_d, safe_d = roll(True, jax.random.PRNGKey(seed))
        assert bool(jnp.all(safe_d))
        assert float(jnp.min(rad_d)) < 1.0, "DMPS should get through the opening"
        assert float(jnp.sum(ret_d)) > float(jnp.sum(ret_m)) + 5.0, "DMPS should reach the goal"


# ================================================================== (e) batched shield keeps a cond
def _has_cond(jaxpr_text):
    return re.search(r"\bcond\[", jaxpr_text) is not None


def test_batched_shield_keeps_a_real_cond():
    env, params = make("single-gate-point")
    q_fn, pi_fn = nets(0, 0, env.action_dim)
    B = 4
    _, states = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(jax.random.PRNGKey(0), B))
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    props = jnp.zeros((B, env.action_dim)).at[1].set(jnp.nan)       # element 1 triggers
    named = jax.jit(jax.vmap(
        lambda s, a, k: dmps_shield(env, params, s, a, q_fn, pi_fn, k, PLANNER, axis_name="batch"),
        axis_name="batch"))
    batch = jax.jit(lambda s, a, k: dmps_shield_batch(env, params, s, a, q_fn, pi_fn, k, PLANNER),
                    compiler_options=FAST_COMPILE)
    plain = jax.vmap(lambda s, a, k: dmps_shield(env, params, s, a, q_fn, pi_fn, k, PLANNER))
    assert _has_cond(str(jax.make_jaxpr(named)(states, props, keys)))
    batch_fn = lambda s, a, k: dmps_shield_batch(env, params, s, a, q_fn, pi_fn, k, PLANNER)
    assert _has_cond(str(jax.make_jaxpr(batch_fn)(states, props, keys)))
    # without the axis name the batched predicate turns the cond into a select (documented)
    assert not _has_cond(str(jax.make_jaxpr(plain)(states, props, keys)))
    _, _, single = jitted_shield("single-gate-point")
    acts, infos = batch(states, props, keys)
    assert infos.triggered.tolist() == [False, True, False, False]
    assert int(infos.plan.num_candidates[0]) == 0 and int(infos.plan.num_candidates[1]) > 0
    for i in range(B):
        s_i = jax.tree_util.tree_map(lambda x: x[i], states)
        a_i, info_i = single(params, s_i, props[i], q_fn, pi_fn, keys[i])
        np.testing.assert_allclose(acts[i], a_i, atol=1e-5)
        assert bool(info_i.triggered) == bool(infos.triggered[i])
        assert bool(certified_successor("single-gate-point")(params, s_i, acts[i]))
    # nobody triggers: the planner branch is skipped and every plan is the placeholder
    acts, infos = batch(states, jnp.zeros((B, env.action_dim)), keys)
    assert not bool(jnp.any(infos.triggered)) and int(jnp.sum(infos.plan.num_candidates)) == 0


# ================================================================== (f) one compilation
def test_single_compilation_across_new_weights():
    name = "single-gate-point"
    env, params, shield = jitted_shield(name)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    bad = jnp.full((env.action_dim,), jnp.nan, jnp.float32)
    scores = []
    for seed in range(4):
        q_fn, pi_fn = nets(seed % 3, seed, env.action_dim)   # new weights and critic modes
        _, info = shield(params, state, bad, q_fn, pi_fn, jax.random.PRNGKey(seed))
        scores.append(float(info.plan.score))
        assert bool(info.plan.first_certified)
    # new params values (traced) do not recompile either
    shield(params.replace(hazard_rate=0.5), state, bad, q_fn, pi_fn, jax.random.PRNGKey(0))
    assert TRACES[name] == 1, f"retraced {TRACES[name]} times"
    assert len(set(scores)) > 1, "new weights were not used"
