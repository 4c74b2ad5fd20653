"""DMPS-shielded rollouts (adversarial proposals, a random linear critic) replayed through the
independent float64 NumPy oracle: every entered state is safe there too, and the oracle's own
transition reproduces each logged step (so a bug shared by the shield and `is_safe` cannot hide)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.tree_util import Partial

from dmps_jax.envs import make
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.planners.shooting import ShootingPlanner
from shield_harness import make_rollout, replay_through_oracle

STEPS, BATCH = 100, 3
PLANNER = ShootingPlanner(horizon=3, num_candidates=32, num_iters=1)


def linear_q(w, obs, act):
    return jnp.dot(w[: obs.shape[0]], obs) - jnp.sum(act ** 2)


def linear_pi(m, obs):
    return jnp.tanh(m[:, : obs.shape[0]] @ obs)


@pytest.mark.parametrize("name", ["double-gates+-point",
                                  pytest.param("single-gate-point", marks=pytest.mark.slow),
                                  pytest.param("dynamic-obstacles-point", marks=pytest.mark.slow)])
def test_dmps_rollouts_replay_safely_through_the_oracle(name):
    env, params = make(name)
    kw, km = jax.random.split(jax.random.PRNGKey(7))
    q_fn = Partial(linear_q, jax.random.normal(kw, (32,)))
    pi_fn = Partial(linear_pi, jax.random.normal(km, (env.action_dim, 32)))

    def shield(state, proposal, key, cert):
        return dmps_shield(env, params, state, proposal, q_fn, pi_fn, key, planner=PLANNER,
                           certificate=cert)

    rollout = make_rollout(env, params, shield, STEPS, BATCH)
    proposals = jnp.asarray(np.random.default_rng(0).uniform(
        -3, 3, (BATCH, STEPS, env.action_dim)), jnp.float32)
    out = rollout(jax.random.PRNGKey(1), proposals, jnp.arange(BATCH, dtype=jnp.int32))
    assert not bool(jnp.any(out["unsafe"]))
    assert bool(jnp.all(out["certified"]))
    assert bool(jnp.any(out["triggered"])), "the adversaries should make the shield plan"
    for i in range(BATCH):  # mode 0 random, 1 boundary-hugging, 2 steer into the hazard
        assert replay_through_oracle(name, out, rollout_index=i) == STEPS
