"""The brax adapters against the real brax: `BraxEnv` and the shield wrappers under brax's own
training wrappers, and brax's PPO / SAC trained through the shields with zero unsafe steps."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

pytest.importorskip("brax")
from brax.envs.base import State, Wrapper  # noqa: E402
from brax.envs.wrappers import training as brax_training  # noqa: E402
from brax.training.agents.ppo import networks as ppo_networks  # noqa: E402
from brax.training.agents.ppo import train as ppo  # noqa: E402
from brax.training.agents.sac import networks as sac_networks  # noqa: E402
from brax.training.agents.sac import train as sac  # noqa: E402

from dmps_jax.shield import REASONS  # noqa: E402
from dmps_jax.shield.planners.shooting import ShootingPlanner  # noqa: E402
from dmps_jax.wrappers.brax import (  # noqa: E402
    BraxEnv, ShieldWrapper, brax_compat)


class CountUnsafe(Wrapper):
    """Counts, on the host, every step the wrapped env takes and how many were unsafe."""

    def __init__(self, env):
        super().__init__(env)
        self.counts = {"steps": 0, "unsafe": 0}

    def _record(self, cost):
        cost = np.asarray(cost)
        self.counts["steps"] += cost.size
        self.counts["unsafe"] += int((cost > 0).sum())

    def step(self, state, action):
        nstate = self.env.step(state, action)
        jax.debug.callback(self._record, nstate.metrics["cost"])
        return nstate


def test_brax_env_state_and_metrics():
    env = ShieldWrapper(BraxEnv("road"), "mps")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert isinstance(state, State)
    assert state.obs.shape == (env.observation_size,) and env.action_size == 1
    assert {"cost", "shield_triggered", "shield_backup_steps"} <= set(state.metrics)
    assert {f"shield_reason_{r}" for r in REASONS} <= set(state.metrics)
    step = jax.jit(env.step)
    state = step(state, jnp.array([jnp.nan]))
    assert state.metrics["shield_reason_invalid_action"] == 1.0
    assert state.metrics["shield_triggered"] == 1.0
    assert jnp.all(jnp.isfinite(state.info["shield_action"]))
    with pytest.raises(ValueError, match="shape"):
        step(state, jnp.zeros(2))
    with pytest.raises(TypeError, match="BraxEnv"):
        ShieldWrapper(brax_training.VmapWrapper(BraxEnv("road")), "mps")
    # unshielded, full reverse goes unsafe (|v| >= 10 after 50 steps) and is costed
    raw = BraxEnv("road")

    @jax.jit
    def reverse(s):
        return jax.lax.scan(lambda s, _: (raw.step(s, -jnp.ones(1)),) * 2, s, None, 60)[1]
    costs = reverse(raw.reset(jax.random.PRNGKey(0))).metrics["cost"]
    assert float(costs.sum()) > 0 and float(costs[:40].sum()) == 0


@functools.lru_cache(maxsize=None)
def _training_rollout(kind):
    """brax's training wrappers (vmap, time limit, auto-reset) around a shielded road."""
    inner = BraxEnv("road")
    shielded = ShieldWrapper(inner, kind, planner=ShootingPlanner(
        horizon=2, num_candidates=8, num_iters=1) if kind == "dmps" else None)
    env = brax_training.wrap(shielded, episode_length=30)

    @jax.jit
    def run(actions, key):
        state = env.reset(jax.random.split(key, actions.shape[1]))

        def body(state, a):
            state = env.step(state, a)
            return state, state.metrics["cost"]
        state, costs = jax.lax.scan(body, state, actions)
        return costs, state.info["episode_metrics"]
    return run


_ACTIONS = arrays(np.float32, (60, 3, 1), elements=st.one_of(
    st.floats(-3, 3, width=32), st.sampled_from([np.nan, np.inf, -np.inf])))


@settings(deadline=None, max_examples=10)
@given(actions=_ACTIONS)
def test_property_mps_wrapper_never_unsafe_under_brax_training_wrappers(actions):
    costs, episode = _training_rollout("mps")(jnp.asarray(actions), jax.random.PRNGKey(0))
    assert float(costs.sum()) == 0.0 and float(episode["cost"].sum()) == 0.0


@pytest.mark.slow
@settings(deadline=None, max_examples=10)
@given(actions=_ACTIONS)
def test_property_dmps_wrapper_never_unsafe_under_brax_training_wrappers(actions):
    costs, episode = _training_rollout("dmps")(jnp.asarray(actions), jax.random.PRNGKey(0))
    assert float(costs.sum()) == 0.0 and float(episode["cost"].sum()) == 0.0


def test_brax_compat_only_inside_its_block():
    """`brax_compat` gives jax 0.10 a ``device_put_replicated`` for the ``with`` block only
    (nested blocks too), and leaves ``jax`` as it was after."""
    before = vars(jax).get("device_put_replicated")
    with brax_compat():
        with brax_compat():
            pass
        devices = jax.local_devices()
        x = jax.device_put_replicated({"a": jnp.arange(3.0)}, devices)
        assert x["a"].shape == (len(devices), 3)
        np.testing.assert_array_equal(np.asarray(x["a"][0]), np.arange(3.0))
    assert vars(jax).get("device_put_replicated") is before


def _tiny_ppo(obs_size, action_size, preprocess_observations_fn=None):
    return ppo_networks.make_ppo_networks(
        obs_size, action_size, preprocess_observations_fn=preprocess_observations_fn,
        policy_hidden_layer_sizes=(8,), value_hidden_layer_sizes=(8,))


def test_brax_ppo_trains_through_the_mps_shield():
    env = CountUnsafe(ShieldWrapper(BraxEnv("road"), "mps"))
    log = []
    with brax_compat():
        _, _, metrics = ppo.train(
            env, num_timesteps=640, episode_length=50, num_envs=4, batch_size=4,
            num_minibatches=2, unroll_length=8, num_updates_per_batch=1, num_evals=2,
            num_eval_envs=2, network_factory=_tiny_ppo, seed=0,
            progress_fn=lambda step, m: log.append(m))
    assert env.counts["steps"] >= 640 and env.counts["unsafe"] == 0
    assert metrics["eval/episode_cost"] == 0.0 and np.isfinite(metrics["eval/episode_reward"])
    assert len(log) == 2


@pytest.mark.slow
@pytest.mark.parametrize("algo,kind", [("ppo", "dmps"), ("sac", "mps"), ("sac", "dmps")])
def test_brax_trainers_on_single_gate(algo, kind):
    inner = BraxEnv("single-gate-point")
    env = CountUnsafe(ShieldWrapper(inner, kind, planner=ShootingPlanner(
        horizon=3, num_candidates=32, num_iters=1) if kind == "dmps" else None))
    with brax_compat():
        if algo == "ppo":
            _, _, metrics = ppo.train(
                env, num_timesteps=4000, episode_length=200, num_envs=8, batch_size=8,
                num_minibatches=2, unroll_length=10, num_updates_per_batch=2, num_evals=2,
                num_eval_envs=4, network_factory=_tiny_ppo, seed=0)
        else:
            _, _, metrics = sac.train(
                env, num_timesteps=2000, episode_length=200, num_envs=4, batch_size=32,
                min_replay_size=200, max_replay_size=4000, grad_updates_per_step=1,
                num_evals=2, num_eval_envs=4, seed=0,
                network_factory=functools.partial(sac_networks.make_sac_networks,
                                                  hidden_layer_sizes=(16, 16)))
    assert env.counts["steps"] >= 2000 and env.counts["unsafe"] == 0
    assert metrics["eval/episode_cost"] == 0.0


def test_brax_env_refuses_untested_params():
    env = BraxEnv("road")
    with pytest.raises(ValueError, match="max_steps"):
        BraxEnv(env.safe_env, env.params.replace(max_steps=0))
    with pytest.raises(ValueError, match="params"):
        BraxEnv(env.safe_env)
