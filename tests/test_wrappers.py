"""The gymnasium adapter: API shape, shielding, bad input."""
import numpy as np
import pytest

from dmps_jax.wrappers.gymnasium import ShieldedGymEnv
from shield_harness import steer_into_hazard


def test_shielded_gym_env_keeps_a_reckless_agent_safe():
    env = ShieldedGymEnv("single-gate-point", shield="mps")
    obs, _ = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape
    triggers = 0
    for _ in range(120):
        # full force into the nearest gate wall, and 5x out of range
        attack = steer_into_hazard(env.env, env.params, env._state)
        obs, reward, terminated, truncated, info = env.step(5.0 * np.asarray(attack))
        assert not info["unsafe"]
        assert np.all(np.abs(info["action"]) <= 1.0)
        triggers += info["triggered"]
        if terminated or truncated:
            obs, _ = env.reset()
    assert triggers > 0
    _, _, _, _, info = env.step(np.array([np.nan, 0.0]))
    assert info["triggered"] and info["reason"] == 4


def test_gym_env_errors():
    with pytest.raises(ValueError, match="shield"):
        ShieldedGymEnv("single-gate-point", shield="cbf")
    with pytest.raises(ValueError, match="unknown benchmark"):
        ShieldedGymEnv("no-such-env")
    env = ShieldedGymEnv("road", shield=None)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
