"""The gymnasium adapters against the real gymnasium: ids, make / make_vec, the env checker,
shielding through the wrapper (MPS, DMPS), autoreset semantics, bad input.

Compile budget: the tests reuse few (benchmark, shield, batch size) combinations; a single env
is a batch of one, so it shares its compiled step with a one-copy vector env.
"""
import warnings

import gymnasium as gym
import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import dmps_jax
from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.wrappers.gymnasium import ShieldedGymEnv
from dmps_jax.wrappers.registration import GYM_IDS, MAX_EPISODE_STEPS, gym_id
from dmps_jax.wrappers.vector import ShieldedVectorEnv
from shield_harness import steer_into_hazard

gym.register_envs(dmps_jax)


def test_every_benchmark_is_registered_with_its_time_limit():
    assert len(GYM_IDS) == len(BENCHMARKS) == 13
    for name, env_id in zip(BENCHMARKS, GYM_IDS):
        spec = gym.spec(env_id)
        assert gym_id(name) == env_id
        _, params = make(name)
        assert spec.max_episode_steps == MAX_EPISODE_STEPS[name] == int(params.max_steps)
        assert spec.kwargs == {"name": name}
    assert gym_id("ThickDoubleGatePoint") == "dmps_jax/double-gates-plus-point-v0"


def test_checker_make_and_time_limit():
    from gymnasium.utils.env_checker import check_env
    env = gym.make("dmps_jax/single-gate-point-v0", max_episode_steps=7)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # positions are unbounded (the only infinite bounds, `spaces.observation_bounds`)
    messages = {str(w.message) for w in caught}
    assert all("infinity" in m for m in messages), messages
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    steps = 0
    truncated = False
    while not truncated:
        obs, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        steps += 1
        assert not terminated and info["cost"] == 0.0
    assert steps == 7


def test_bounded_observation_space_passes_the_checker_silently():
    from gymnasium.utils.env_checker import check_env
    env = gym.make("dmps_jax/road-v0", render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not caught, [str(w.message) for w in caught]
    assert env.metadata["render_fps"] == 100
    env.reset(seed=0)
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3


def test_shielded_gym_env_keeps_a_reckless_agent_safe():
    env = ShieldedGymEnv("single-gate-point", shield="mps")
    env.reset(seed=3)
    triggers = 0
    for _ in range(120):
        # full force into the nearest gate wall, and 5x out of range
        attack = steer_into_hazard(env.env, env.params, env.state)
        obs, reward, terminated, truncated, info = env.step(5.0 * np.asarray(attack))
        assert not info["unsafe"] and info["cost"] == 0.0
        assert np.all(np.abs(info["action"]) <= 1.0)
        assert env.observation_space.contains(obs)
        triggers += info["triggered"]
        if terminated or truncated:
            env.reset()
    assert triggers > 0
    _, _, _, _, info = env.step(np.array([np.nan, 0.0]))
    assert info["triggered"] and info["reason"] == 4
    assert np.all(np.isfinite(info["action"]))


def test_unshielded_env_reports_cost_and_the_executed_action():
    env = ShieldedGymEnv("road", shield=None)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([np.nan], np.float32))
    assert info["action"].tolist() == [0.0]            # the documented clamp, reported
    assert "triggered" not in info
    _, _, _, _, info = env.step(np.array([7.0], np.float32))
    assert info["action"].tolist() == [1.0]
    # full reverse reaches |v| >= 10: unsafe steps cost 1 each
    costs = []
    for _ in range(80):
        _, _, terminated, _, info = env.step(-np.ones(1, np.float32))
        assert not terminated
        costs.append(info["cost"])
    assert sum(costs) > 0 and info["episode_cost"] == sum(costs)


def test_step_after_termination_raises_and_bad_input():
    env = ShieldedGymEnv("road", shield="mps")
    env.reset(seed=0)
    rewards = []
    for _ in range(100):
        _, r, terminated, _, _ = env.step(np.ones(1, np.float32))
        rewards.append(r)
        if terminated:
            break
    assert terminated and rewards[-1] == 20.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.ones(1, np.float32))
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.ones(2, np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.float32(1.0))
    with pytest.raises(ValueError, match="render_mode"):
        ShieldedGymEnv("road", render_mode="human")
    with pytest.raises(ValueError, match="shield"):
        ShieldedGymEnv("road", shield="cbf")
    with pytest.raises(ValueError, match="planning shield"):
        ShieldedGymEnv("road", shield="mps", critic=lambda o, a: 0.0)
    with pytest.raises(ValueError, match="unknown benchmark"):
        ShieldedGymEnv("no-such-env")
    with pytest.raises(gym.error.Error):
        gym.make("dmps_jax/double-gates+-point-v0")
    with pytest.raises(RuntimeError, match="reset"):
        ShieldedGymEnv("road", shield=None).step(np.zeros(1))


# ---- the vector env ---------------------------------------------------------------------
def _run_vector(envs, actions):
    out = []
    for a in actions:
        out.append(envs.step(a))
    return out


def test_make_vec_reaches_the_native_vector_env_next_step_autoreset():
    envs = gym.make_vec("dmps_jax/road-v0", num_envs=3, max_episode_steps=40)
    assert isinstance(envs.unwrapped, ShieldedVectorEnv)
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    obs0, _ = envs.reset(seed=0)
    # copy 0 drives to the goal, copy 1 brakes (times out at 40), copy 2 floors it
    actions = np.array([[1.0], [-1.0], [1.0]], np.float32)
    single = ShieldedGymEnv("road", shield="mps")
    single.reset(seed=0)
    ended = None
    for t in range(45):
        obs, reward, term, trunc, info = envs.step(actions)
        assert envs.observation_space.contains(obs)
        assert not info["unsafe"].any() and info["_cost"].dtype == bool
        if ended is None:
            s_obs, s_r, s_term, _, _ = single.step(actions[0])
            np.testing.assert_allclose(obs[0], s_obs)
            assert reward[0] == s_r and term[0] == s_term
        if ended is not None and t == ended + 1:
            # the step after an episode ended resets that copy: reward 0, first observation
            np.testing.assert_allclose(obs[0], obs0[0])
            assert reward[0] == 0.0 and not term[0] and not info["_cost"][0]
        if term[0] and ended is None:
            ended = t
        if t == 39:
            assert trunc[1] and not term[1]
    assert ended is not None


def test_same_step_autoreset_reports_final_obs():
    envs = ShieldedVectorEnv("road", num_envs=3, max_episode_steps=40,
                             autoreset_mode="same_step")
    assert envs.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs0, _ = envs.reset(seed=0)
    for _ in range(40):
        obs, reward, term, trunc, info = envs.step(np.ones((3, 1), np.float32))
        if term.any():
            break
    assert term.all() and "final_obs" in info and info["_final_obs"].all()
    np.testing.assert_allclose(obs, obs0)                    # new episodes
    assert np.all(info["final_obs"][:, 0] >= 0.75)           # p >= 3 (obs = p / 4)
    assert info["final_info"]["episode_cost"].tolist() == [0.0] * 3


def test_vector_env_bad_input():
    envs = ShieldedVectorEnv("road", num_envs=3)
    with pytest.raises(RuntimeError, match="reset"):
        envs.step(np.zeros((3, 1)))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        envs.step(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="options"):
        envs.reset(options={"reset_mask": np.ones(3, bool)})
    for kwargs in ({"num_envs": 0}, {"max_episode_steps": 0}, {"autoreset_mode": "disabled"},
                   {"render_mode": "rgb_array"}):
        with pytest.raises(ValueError):
            ShieldedVectorEnv("road", **{"num_envs": 2, **kwargs})


# ---- property tests: zero unsafe states through every shield path of the adapters -------
_ROAD_ACTIONS = arrays(np.float32, (30, 1), elements=st.one_of(
    st.floats(-3, 3, width=32), st.sampled_from([np.nan, np.inf, -np.inf])))


@settings(deadline=None, max_examples=15)
@given(actions=_ROAD_ACTIONS)
def test_property_mps_gym_env_never_unsafe(actions):
    env = ShieldedGymEnv("road", shield="mps")
    env.reset(seed=0)
    for a in actions:
        _, _, terminated, _, info = env.step(a)
        assert not info["unsafe"] and np.all(np.abs(info["action"]) <= 1.0)
        if terminated:
            env.reset()


@settings(deadline=None, max_examples=10)
@given(actions=arrays(np.float32, (20, 3, 1), elements=st.one_of(
    st.floats(-3, 3, width=32), st.sampled_from([np.nan, np.inf]))))
def test_property_mps_vector_env_never_unsafe(actions):
    envs = ShieldedVectorEnv("road", num_envs=3, max_episode_steps=40)
    envs.reset(seed=0)
    for a in actions:
        _, _, _, _, info = envs.step(a)
        assert not info["unsafe"].any() and info["cost"].sum() == 0.0


_SMALL_PLANNER = ShootingPlanner(horizon=2, num_candidates=8, num_iters=1)


@settings(deadline=None, max_examples=10)
@given(actions=_ROAD_ACTIONS)
def test_property_dmps_default_critic_never_unsafe(actions):
    # the single env and a one-copy vector env share one compiled DMPS step
    env = ShieldedGymEnv("road", shield="dmps", planner=_SMALL_PLANNER)
    envs = ShieldedVectorEnv("road", num_envs=1, shield="dmps", planner=_SMALL_PLANNER)
    env.reset(seed=0)
    envs.reset(seed=0)
    for a in actions:
        _, _, terminated, _, info = env.step(a)
        _, _, _, _, vinfo = envs.step(a[None])
        assert not info["unsafe"] and not vinfo["unsafe"].any()
        if info["triggered"]:
            assert info["plan"]["first_certified"]
        if terminated:
            env.reset()


def test_dmps_with_a_user_critic_and_actor():
    weights = jax.numpy.array([1.0, -1.0])

    def critic(w, obs, action):          # prefers slow driving: -v
        return w[1] * obs[1]

    def actor(w, obs):
        return w[:1]

    env = ShieldedGymEnv("road", shield="dmps", planner=_SMALL_PLANNER,
                         critic=jax.tree_util.Partial(critic, weights),
                         actor=jax.tree_util.Partial(actor, weights))
    env.reset(seed=0)
    triggered = 0
    for _ in range(60):
        # full reverse: the speed limit forces plans
        _, _, _, _, info = env.step(-np.ones(1, np.float32))
        assert not info["unsafe"]
        triggered += info["triggered"]
        if info["triggered"]:
            assert info["plan"]["first_certified"] and np.isfinite(info["plan"]["score"])
    assert triggered > 0
