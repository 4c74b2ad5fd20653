"""Train brax's own PPO through a dmps_jax shield and report safety (cost) and return.

    python examples/brax_ppo_shielded.py [--env single-gate-point] [--shield mps|dmps]
                                         [--timesteps 20000]

The benchmark becomes a brax ``Env`` (`dmps_jax.wrappers.brax.BraxEnv`), the shield a brax
``Wrapper``; brax's ``ppo.train`` adds its usual vmap / time-limit / auto-reset wrappers around
them. ``eval/episode_cost`` is the number of unsafe steps per evaluation episode (0 under a
shield); ``eval/episode_shield_triggered`` how often the shield replaced the agent's action.
"""
from __future__ import annotations

import argparse
import time

from brax.training.agents.ppo import train as ppo

import dmps_jax
from dmps_jax.wrappers.brax import BraxEnv, ShieldWrapper, brax_compat


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="single-gate-point")
    parser.add_argument("--shield", default="mps", choices=["mps", "dmps"])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--episode-length", type=int, default=500)
    args = parser.parse_args()
    inner = BraxEnv(args.env)
    env = ShieldWrapper(inner, args.shield)
    start = time.perf_counter()

    def progress(step, metrics):
        print(f"{step:>8d} steps  {time.perf_counter() - start:6.1f} s  "
              f"return {metrics['eval/episode_reward']:8.2f}  "
              f"cost {metrics['eval/episode_cost']:.0f}  "
              f"triggers {metrics['eval/episode_shield_triggered']:.1f}", flush=True)

    with brax_compat():     # brax 0.14 under jax 0.10 (dmps_jax.wrappers.brax)
        ppo.train(env, num_timesteps=args.timesteps, episode_length=args.episode_length,
                  num_envs=16, batch_size=16, num_minibatches=4, unroll_length=20,
                  num_updates_per_batch=2, num_evals=5, num_eval_envs=16, seed=0,
                  progress_fn=progress)


if __name__ == "__main__":
    dmps_jax.configure_cpu_rounding()   # before the first JAX computation
    main()
