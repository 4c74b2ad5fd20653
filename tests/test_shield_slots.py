"""DMPS with planner slots (`dmps_jax.shield.protocol.DMPSShield(planner, slots=K)`): a batch of
envs stepping together, where only the first K triggered envs plan and the other triggered envs
execute their certified backup. Property: zero unsafe states and only certified states entered,
whatever the proposals (random, huge, NaN / inf, steering into the nearest hazard); and the slot
accounting: a triggered env either planned or is reported ``no_slot``, at most K plan per step.
"""
from __future__ import annotations

import functools

import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from dmps_jax.envs.registry import BENCHMARKS, make
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.protocol import DMPSShield
from dmps_jax.shield.recoverable import certify_state
from tests.shield_harness import LyingPlanner, steer_into_hazard

N, K, STEPS = 4, 1, 6
FAST = ("single-gate-point",)


def _critic(obs, action):
    return -jnp.sum(jnp.square(obs))


def _actor(zero, obs):
    return zero


@functools.lru_cache(maxsize=None)
def slot_rollout(name, planner=ShootingPlanner(horizon=2, num_candidates=4, num_iters=1)):
    env, params = make(name)
    shield = DMPSShield(planner, slots=K)
    critic = jax.tree_util.Partial(_critic)
    actor = jax.tree_util.Partial(_actor, jnp.zeros((env.action_dim,), jnp.float32))

    @jax.jit
    def rollout(key, proposals, steer):
        k_reset, key = jax.random.split(key)
        _, states = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(k_reset, N))

        def step(carry, given):
            states, key = carry
            key, k_shield, k_env = jax.random.split(key, 3)
            hazard = jax.vmap(lambda s: steer_into_hazard(env, params, s))(states)
            proposal = jnp.where(steer[:, None], hazard, given)
            action, info = shield.batch(env, params, states, proposal, actor, critic,
                                        jax.random.split(k_shield, N))
            _, nxt, _, _, _, env_info = jax.vmap(
                lambda k, s, a: env.step(k, s, a, params))(jax.random.split(k_env, N), states,
                                                           action)
            entered = env_info["final_state"]
            out = {"unsafe": env_info["unsafe"],
                   "certified": jax.vmap(lambda s: certify_state(env, params, s).certified)(
                       entered),
                   "triggered": info.triggered, "no_slot": info.no_slot,
                   "rejected": info.plan_rejected,
                   "plan_ok": jnp.where(info.triggered & ~info.no_slot,
                                        info.plan.first_certified, True),
                   "action": action}
            return (nxt, key), out

        _, outs = jax.lax.scan(step, (states, key), jnp.swapaxes(proposals, 0, 1))
        return outs

    return env, rollout


values = st.one_of(st.floats(-1.0, 1.0, width=32), st.floats(-1e6, 1e6, width=32),
                   st.sampled_from([np.nan, np.inf, -np.inf, 1.0, -1.0, 0.0]))


def _check_safe(name, planner=None):
    env, rollout = slot_rollout(name) if planner is None else slot_rollout(name, planner)
    liar = isinstance(planner, LyingPlanner)

    @settings(deadline=None, max_examples=8)
    @given(proposals=hnp.arrays(np.float32, (N, STEPS, env.action_dim), elements=values),
           steer=hnp.arrays(bool, (N,)), seed=st.integers(0, 2**31 - 1))
    def check(proposals, steer, seed):
        out = jax.device_get(rollout(jax.random.PRNGKey(seed), jnp.asarray(proposals),
                                     jnp.asarray(steer)))
        assert not out["unsafe"].any(), "DMPS with planner slots entered an unsafe state"
        assert out["certified"].all(), "DMPS with planner slots entered an uncertified state"
        assert liar or out["plan_ok"].all()
        assert not (out["rejected"] & (~out["triggered"] | out["no_slot"])).any()
        assert np.isfinite(out["action"]).all() and (np.abs(out["action"]) <= 1.0).all()
        planned = out["triggered"] & ~out["no_slot"]
        assert (planned.sum(axis=1) <= K).all()                 # at most K plans per step
        assert not (out["no_slot"] & ~out["triggered"]).any()

    check()
    # NaN proposals: every env triggers at every step; K plan, N - K run their backup
    out = jax.device_get(rollout(jax.random.PRNGKey(0),
                                 jnp.full((N, STEPS, env.action_dim), jnp.nan),
                                 jnp.zeros((N,), bool)))
    assert out["triggered"].all()
    np.testing.assert_array_equal(out["no_slot"].sum(axis=1), N - K)
    assert not out["unsafe"].any() and out["certified"].all()
    if liar:      # the liar's random actions from the slot are caught, not executed
        assert out["rejected"].any()


@pytest.mark.parametrize("name", FAST)
def test_slots_never_unsafe(name):
    _check_safe(name)


@pytest.mark.parametrize("name", ["double-gates+-point"])
def test_slots_never_execute_a_lying_planners_action(name):
    _check_safe(name, LyingPlanner())


@pytest.mark.slow
@pytest.mark.parametrize("name", [b for b in BENCHMARKS if b not in FAST])
def test_slots_never_unsafe_on_every_benchmark(name):
    _check_safe(name)


def test_library_slots_plan_only_k_and_the_rest_fall_back():
    """`dmps_shield_batch(..., slots=K)` (the library's front door, issue 27): 3 triggered
    envs of 8 with 2 slots: 2 plan, 1 reports ``no_slot`` and executes its certified fallback;
    every committed successor is certified."""
    from jax.tree_util import Partial

    from dmps_jax.shield.certificate import certificate_of
    from dmps_jax.shield.dmps import dmps_shield_batch
    env, params = make("single-gate-point")
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    _, states = jax.vmap(lambda k: env.reset(k, params))(keys)
    certs = jax.vmap(lambda s: certificate_of(env, params, s)[1])(states)
    proposals = jnp.zeros((8, 2)).at[jnp.array([1, 4, 6])].set(jnp.nan)
    planner = ShootingPlanner(horizon=2, num_candidates=4, num_iters=1)
    q, pi = Partial(_critic), Partial(_actor, jnp.zeros(2))
    act, info = jax.jit(lambda s, a, k, c: dmps_shield_batch(
        env, params, s, a, q, pi, k, planner, certificates=c, slots=2))(
        states, proposals, keys, certs)
    assert np.asarray(info.triggered).tolist() == [i in (1, 4, 6) for i in range(8)]
    assert np.asarray(info.no_slot).tolist() == [i == 6 for i in range(8)]
    assert bool(jnp.all(info.fallback_certified))
    checks = jax.vmap(lambda s: certify_state(env, params, s).certified)(info.next_state)
    assert bool(jnp.all(checks))
    with pytest.raises(ValueError, match="slots must be >= 1"):
        dmps_shield_batch(env, params, states, proposals, q, pi, keys, planner, slots=0)


def test_vector_env_planner_slots_and_autoreset_enum():
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode

    from dmps_jax.wrappers.vector import planner_slot_count
    assert planner_slot_count("auto", 64) == 4 and planner_slot_count("auto", 1024) == 64
    assert planner_slot_count("auto", 2) == 2 and planner_slot_count(None, 64) is None
    assert planner_slot_count(100, 8) == 8
    with pytest.raises(ValueError, match="planner_slots"):
        planner_slot_count(0, 8)
    envs = gym.make_vec("dmps_jax/single-gate-point-v0", num_envs=4, shield="dmps",
                        planner_slots=1, autoreset_mode=AutoresetMode.SAME_STEP)
    assert envs.unwrapped.planner_slots == 1
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    envs.reset(seed=0)
    _, _, _, _, info = envs.step(np.full((4, 2), np.nan, np.float32))
    assert info["triggered"].all() and info["no_slot"].sum() == 3
    assert not info["unsafe"].any()
    envs.close()
