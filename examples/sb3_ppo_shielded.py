"""Train stable-baselines3's PPO (torch, CPU) through the MPS shield on gymnasium-made benchmarks
and count unsafe steps (``info["cost"]``) and shield triggers over all of training.

    python examples/sb3_ppo_shielded.py [--ids dmps_jax/road-v0,dmps_jax/single-gate-point-v0]
                                        [--timesteps 5000]
"""
from __future__ import annotations

import argparse
import sys
import time

import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

import dmps_jax

gym.register_envs(dmps_jax)


class CostCounter(BaseCallback):
    """Sums ``info["cost"]`` and ``info["triggered"]`` over every training step, and prints a
    progress line after each rollout."""

    def __init__(self):
        super().__init__()
        self.steps = self.cost = self.triggers = 0
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.steps += 1
            self.cost += info["cost"]
            self.triggers += info["triggered"]
        return True

    def _on_rollout_end(self) -> None:
        print(f"  {self.steps} steps, unsafe {self.cost:.0f}, triggers {self.triggers}, "
              f"{time.perf_counter() - self.start:.0f} s", file=sys.stderr, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ids", default="dmps_jax/road-v0,dmps_jax/single-gate-point-v0")
    parser.add_argument("--timesteps", type=int, default=5000)
    args = parser.parse_args()
    for env_id in args.ids.split(","):
        env = gym.make(env_id, shield="mps")
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=4, seed=0,
                    device="cpu", policy_kwargs={"net_arch": [64, 64]})
        counter = CostCounter()
        start = time.perf_counter()
        model.learn(total_timesteps=args.timesteps, callback=counter)
        print(f"{env_id}: {counter.steps} training steps in {time.perf_counter() - start:.0f} s, "
              f"unsafe steps {counter.cost:.0f}, shield triggers {counter.triggers}")


if __name__ == "__main__":
    dmps_jax.configure_cpu_rounding()   # before the first JAX computation
    main()
