"""The package's one action clamp (`dmps_jax.envs.base.sanitize_action`: NaN -> 0, +-inf -> +-1,
clip to [-1, 1]) and the validity flag the shields act on (`validate_action`), on proposals with
NaN / +-inf / huge components: the env step executes the clamp, and every shield (none, mps,
dmps) reports a non-finite proposal as ``INVALID_ACTION``; mps and dmps never execute it (a
trigger, and the executed action is certified)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra import numpy as hnp
from jax.tree_util import Partial

from dmps_jax.envs import make, sanitize_action, validate_action
from dmps_jax.shield import INVALID_ACTION
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.protocol import make_shield
from dmps_jax.shield.recoverable import check_recoverable

NAME, BATCH = "road2d", 6  # backup horizon 1: cheap to compile
PLANNER = ShootingPlanner(horizon=3, num_candidates=8, num_iters=1)
#: the slots path (its own ``validate_action`` call) is covered by test_shield_slots' garbage
SHIELDS = {"none": make_shield("none"), "mps": make_shield("mps"),
           "dmps": make_shield("dmps", PLANNER)}

values = st.one_of(st.floats(-3.0, 3.0, width=32, allow_subnormal=False),  # XLA: FTZ
                   # float32 values: hypothesis 6.177 refuses an element float32 cannot represent
                   st.sampled_from([float(np.float32(v)) for v in (np.nan, np.inf, -np.inf, 1e30,
                                                                   -3e38, 1.0, -1.0, 0.0)]))


def reference_clamp(a):
    a = np.asarray(a, np.float32)
    a = np.where(np.isnan(a), 0.0, np.where(np.isposinf(a), 1.0, np.where(np.isneginf(a), -1.0, a)))
    return np.clip(a, -1.0, 1.0).astype(np.float32)


def _actor(obs):
    return jnp.zeros(2, jnp.float32)


def _critic(obs, act):
    return -jnp.sum(act ** 2)


@pytest.fixture(scope="module")
def run():
    env, params = make(NAME)
    actor, critic = Partial(_actor), Partial(_critic)

    def f(key, proposals):
        keys = jax.random.split(key, BATCH)
        _, states = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
        step = jax.vmap(lambda k, s, a: env.step(k, s, a, params)[1])
        out = {"clamped": jax.vmap(lambda a: validate_action(env, a))(proposals),
               "stepped": step(keys, states, proposals),
               "stepped_clamped": step(keys, states, sanitize_action(proposals)),
               "backup": jax.vmap(lambda s: env.backup_action(s, params))(states)}
        for name, shield in SHIELDS.items():
            action, info = shield.batch(env, params, states, proposals, actor, critic, keys)
            certified = jax.vmap(
                lambda s, a: check_recoverable(env, params, s, a).certified)(states, action)
            out[name] = (action, info.triggered, info.reason, certified)
        return out

    # compile time dominates; LLVM's level 0 changes nothing checked here (as test_shield_dmps)
    args = (jax.random.PRNGKey(0), jnp.zeros((BATCH, 2), jnp.float32))
    return jax.jit(f).lower(*args).compile({"xla_backend_optimization_level": 0})


def test_inf_proposal_clamps_in_the_env_and_is_invalid_for_every_shield(run):
    """The unified rule on the inf cases it decides (+inf -> +1, -inf -> -1), checked by hand."""
    p = jnp.asarray([[np.inf, -np.inf], [np.inf, 0.25], [-np.inf, np.nan], [0.25, -0.5],
                     [1e30, -1e30], [np.nan, 2.0]], jnp.float32)
    out = jax.device_get(run(jax.random.PRNGKey(0), p))
    action, valid = out["clamped"]
    np.testing.assert_array_equal(action, [[1, -1], [1, 0.25], [-1, 0], [0.25, -0.5], [1, -1],
                                           [0, 1]])
    np.testing.assert_array_equal(valid, [False, False, False, True, True, False])
    jax.tree_util.tree_map(np.testing.assert_array_equal, out["stepped"], out["stepped_clamped"])
    for name in SHIELDS:
        executed, triggered, reason, certified = out[name]
        assert np.all((reason == INVALID_ACTION) == ~valid), name
        if name == "none":
            np.testing.assert_array_equal(executed, action)
        else:
            assert np.all(triggered[~valid]) and np.all(certified), name
    np.testing.assert_array_equal(out["mps"][0][~valid], out["backup"][~valid])


@given(proposals=hnp.arrays(np.float32, (BATCH, 2), elements=values),
       seed=st.integers(0, 2**31 - 1))
def test_clamp_and_shields_on_random_garbage(run, proposals, seed):
    out = jax.device_get(run(jax.random.PRNGKey(seed), jnp.asarray(proposals)))
    action, valid = out["clamped"]
    np.testing.assert_array_equal(action, reference_clamp(proposals))
    np.testing.assert_array_equal(valid, np.all(np.isfinite(proposals), axis=1))
    jax.tree_util.tree_map(np.testing.assert_array_equal, out["stepped"], out["stepped_clamped"])
    for name in SHIELDS:
        executed, triggered, reason, certified = out[name]
        assert np.all(np.isfinite(executed)) and np.all(np.abs(executed) <= 1.0), name
        assert np.all((reason == INVALID_ACTION) == ~valid), name
        if name != "none":
            assert np.all(triggered[~valid]) and np.all(certified), name
