"""A benchmark through gymnasium: ``gymnasium.make`` with a shield, and ``gymnasium.make_vec``.

    python examples/gymnasium_shielded.py [--id dmps_jax/double-gates-plus-point-v0]
                                          [--shield mps|dmps|none] [--num-envs 16]

A random agent (uniform actions in [-1, 1]^d) runs one episode in the single env and 200
steps in the native vector env; the script prints the return, the safety cost (unsafe steps)
and how often the shield stepped in, by reason.
"""
from __future__ import annotations

import argparse
import collections

import gymnasium as gym
import numpy as np

import dmps_jax
from dmps_jax.shield import REASONS

gym.register_envs(dmps_jax)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--id", default="dmps_jax/double-gates-plus-point-v0")
    parser.add_argument("--shield", default="mps", choices=["mps", "dmps", "none"])
    parser.add_argument("--num-envs", type=int, default=16)
    args = parser.parse_args()
    shield = None if args.shield == "none" else args.shield

    env = gym.make(args.id, shield=shield)
    env.reset(seed=0)
    ret, reasons, done = 0.0, collections.Counter(), False
    while not done:
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        ret += reward
        done = terminated or truncated
        if info.get("triggered"):
            reasons[REASONS[info["reason"]]] += 1
    print(f"single env: return {ret:.2f}, episode cost {info['episode_cost']:.0f}, "
          f"shield triggers by reason {dict(reasons)}")

    envs = gym.make_vec(args.id, num_envs=args.num_envs, shield=shield)
    envs.reset(seed=0)
    cost = triggers = 0
    for _ in range(200):
        _, _, _, _, info = envs.step(envs.action_space.sample())
        cost += info["cost"].sum()
        triggers += info.get("triggered", np.zeros(1)).sum()
    print(f"vector env ({args.num_envs} copies, 200 steps): cost {cost:.0f}, "
          f"triggers {triggers:.0f}")


if __name__ == "__main__":
    dmps_jax.configure_cpu_rounding()   # before the first JAX computation
    main()
