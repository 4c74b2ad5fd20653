"""A third-party agent through the shield: stable-baselines3's PPO (torch, CPU) trains on
gymnasium-made, MPS-shielded benchmarks with zero unsafe steps (counted from ``info["cost"]``
on every training step by an SB3 callback)."""
import pathlib
import sys

import gymnasium as gym
import numpy as np
import pytest

import dmps_jax

sb3 = pytest.importorskip("stable_baselines3", reason="the [sb3] extra (torch, SB3) is not "
                          "installed")
from stable_baselines3.common.env_checker import check_env  # noqa: E402

gym.register_envs(dmps_jax)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "examples"))
from sb3_ppo_shielded import CostCounter  # noqa: E402  (the example's callback, tested here)


def _train(env_id: str, timesteps: int, **make_kwargs) -> CostCounter:
    env = gym.make(env_id, shield="mps", **make_kwargs)
    model = sb3.PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=2, seed=0,
                    device="cpu", policy_kwargs={"net_arch": [16, 16]})
    counter = CostCounter()
    model.learn(total_timesteps=timesteps, callback=counter)
    action, _ = model.predict(env.reset(seed=1)[0], deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
    return counter


def test_sb3_env_checker_accepts_the_wrapper():
    check_env(gym.make("dmps_jax/road-v0").unwrapped, warn=True)


def test_sb3_ppo_trains_through_the_shield_short():
    counter = _train("dmps_jax/road-v0", 512)
    assert counter.steps >= 512 and counter.cost == 0


@pytest.mark.slow
@pytest.mark.parametrize("env_id,triggers", [("dmps_jax/road-v0", False),
                                             ("dmps_jax/single-gate-point-v0", True)])
def test_sb3_ppo_trains_a_few_thousand_steps_with_zero_unsafe(env_id, triggers):
    counter = _train(env_id, 3000)
    assert counter.steps >= 3000 and counter.cost == 0
    if triggers:                                    # the gate walls force the shield to act
        assert counter.triggers > 0
