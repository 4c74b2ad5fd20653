"""Safety properties of the MPS shield on all 13 benchmarks, driven by hypothesis.

From the reset state (certified) the MPS-shielded rollout must never enter an unsafe state and
every entered state must be certified again, whatever is proposed: random actions, values far
outside [-1, 1], NaN and +-inf, the boundary-hugging adversary and steering into the nearest
hazard (see `shield_harness`). The logged rollouts are replayed through the float64 NumPy oracle.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra import numpy as hnp

from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.shield import INVALID_ACTION, mps_shield
from shield_harness import make_rollout, replay_through_oracle

#: 80 steps: long enough for road / road2d, whose speed limits take 50 / 71 steps of full
#: acceleration away from the goal to reach
STEPS, BATCH = 80, 6

proposal_values = st.one_of(
    st.floats(-1.0, 1.0, width=32),
    st.floats(-1e6, 1e6, width=32),
    # float32 values (hypothesis 6.177 refuses an element float32 cannot represent)
    st.sampled_from([float(np.float32(v)) for v in (np.nan, np.inf, -np.inf, 1e30, -1e30,
                                                    1.0, -1.0, 0.0)]),
)


@functools.lru_cache(maxsize=None)
def mps_rollout(name):
    env, params = make(name)
    shield = lambda state, proposal, key, cert: mps_shield(env, params, state, proposal,
                                                          certificate=cert)
    return env, params, make_rollout(env, params, shield, STEPS, BATCH)


def by_env(names=BENCHMARKS):
    """One xdist group per benchmark, so that both tests below reuse one compiled rollout."""
    return [pytest.param(n, marks=pytest.mark.xdist_group(f"mps-{n}")) for n in names]


def proposals_for(action_dim):
    return hnp.arrays(np.float32, (BATCH, STEPS, action_dim), elements=proposal_values)


@pytest.mark.parametrize("name", by_env())
def test_mps_never_unsafe(name):
    env, params, rollout = mps_rollout(name)

    @given(proposals=proposals_for(env.action_dim),
           mode=hnp.arrays(np.int32, (BATCH,), elements=st.integers(0, 3)),
           seed=st.integers(0, 2**31 - 1))
    def check(proposals, mode, seed):
        out = rollout(jax.random.PRNGKey(seed), jnp.asarray(proposals), jnp.asarray(mode))
        assert not bool(jnp.any(out["unsafe"])), "MPS entered an unsafe state"
        assert bool(jnp.all(out["certified"])), "MPS entered a state that is not certified"
        assert bool(jnp.all(out["fallback"])), "MPS's fallback was not certified"
        assert bool(jnp.all(jnp.isfinite(out["action"])))
        assert bool(jnp.all(jnp.abs(out["action"]) <= 1.0))
        replay_through_oracle(name, out, rollout_index=int(np.argmax(mode)))

    check()


@pytest.mark.parametrize("name", by_env())
def test_adversaries_trigger_the_shield(name):
    """The adversaries (boundary hugger, steering into the nearest hazard, border lander) make
    the shield replace proposals on every benchmark (else the safety tests above check little),
    and their rollouts replay safely through the float64 oracle."""
    env, params, rollout = mps_rollout(name)
    steps = 400 if name == "mount-car" else STEPS      # mount-car's car moves slowly
    given = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (BATCH, steps, env.action_dim)),
                        jnp.float32)
    mode = jnp.asarray([1, 2, 3, 1, 2, 3][:BATCH], jnp.int32)
    out = jax.device_get(rollout(jax.random.PRNGKey(0), given, mode))
    assert not out["unsafe"].any() and out["certified"].all() and out["fallback"].all()
    per_mode = {m: int(out["triggered"][np.asarray(mode) == m].sum()) for m in (1, 2, 3)}
    assert sum(per_mode.values()) > 0, per_mode
    for i in range(3):
        replay_through_oracle(name, out, rollout_index=i)


@pytest.mark.parametrize("name", ["single-gate-point", "obstacle"])
def test_mps_flags_invalid_proposals(name):
    env, params = make(name)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    shield = jax.jit(lambda s, a: mps_shield(env, params, s, a))
    bad = jnp.full((env.action_dim,), jnp.nan)
    action, info = shield(state, bad)
    assert bool(info.triggered) and int(info.reason) == INVALID_ACTION
    np.testing.assert_allclose(action, env.backup_action(state, params), rtol=0, atol=0)
    huge = jnp.full((env.action_dim,), 1e9)
    action, _ = shield(state, huge)
    assert bool(jnp.all(jnp.abs(action) <= 1.0))


def test_mps_rejects_wrong_shape():
    env, params = make("single-gate-point")
    _, state = env.reset(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match="shape"):
        mps_shield(env, params, state, jnp.zeros((3,)))
