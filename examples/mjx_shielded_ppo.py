"""brax's own PPO on a real physics system, shielded and not: the MJX reacher arm with a keep-out
disc for its fingertip and a joint-speed limit (`dmps_jax.envs.mjx_reacher`).

    python examples/mjx_shielded_ppo.py [--shields none,mps] [--timesteps 3200]

For each shield (``none``: plain PPO) it trains ``brax.training.agents.ppo`` through
`dmps_jax.wrappers.brax` (``BraxEnv`` + ``ShieldWrapper``) and prints
the unsafe steps counted on every environment step PPO took (training and evaluation), the
evaluation episodes' cost and return, and the shield's trigger rate. On CPU the MJX step
compiles slowly: expect minutes per shield (numbers: ``docs/physics_systems.md``).
"""
from __future__ import annotations

import argparse
import functools
import sys
import time

import jax
import numpy as np
from brax.envs.base import Wrapper
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo

import dmps_jax
from dmps_jax.envs.mjx_reacher import MjxReacher
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.wrappers.brax import BraxEnv, ShieldWrapper, brax_compat


class CostCounter(Wrapper):
    """Counts, on the host, every step the wrapped env takes and how many entered an unsafe
    state (``metrics["cost"]``), training and evaluation steps alike."""

    def __init__(self, env):
        super().__init__(env)
        self.steps = 0
        self.unsafe = 0

    def _record(self, cost):
        cost = np.asarray(cost)
        self.steps += cost.size
        self.unsafe += int((cost > 0).sum())

    def step(self, state, action):
        nstate = self.env.step(state, action)
        jax.debug.callback(self._record, nstate.metrics["cost"])
        return nstate


def build(shield: str) -> CostCounter:
    env = MjxReacher()
    inner = BraxEnv(env, env.default_params())
    if shield == "none":
        return CostCounter(inner)
    if shield == "mps":
        return CostCounter(ShieldWrapper(inner, "mps"))
    if shield == "dmps":
        return CostCounter(ShieldWrapper(inner, "dmps", planner=ShootingPlanner(
            horizon=2, num_candidates=8, num_iters=1)))
    raise ValueError(f"unknown shield {shield!r} (none, mps, dmps)")


def train(shield: str, timesteps: int, episode_length: int, seed: int) -> dict:
    env = build(shield)
    start = time.perf_counter()
    networks = functools.partial(ppo_networks.make_ppo_networks,
                                 policy_hidden_layer_sizes=(32, 32),
                                 value_hidden_layer_sizes=(32, 32))
    with brax_compat():     # brax 0.14 under jax 0.10 (dmps_jax.wrappers.brax)
        _, _, metrics = ppo.train(
            env, num_timesteps=timesteps, episode_length=episode_length, num_envs=8,
            batch_size=8, num_minibatches=4, unroll_length=10, num_updates_per_batch=4,
            num_evals=2, num_eval_envs=8, learning_rate=3e-4, entropy_cost=1e-3, seed=seed,
            network_factory=networks, progress_fn=lambda step, m: print(
                f"  {shield}: {step} steps, eval return "
                f"{float(m.get('eval/episode_reward', float('nan'))):.2f}, "
                f"{time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True))
    return {
        "shield": shield, "seconds": time.perf_counter() - start, "steps": env.steps,
        "unsafe": env.unsafe, "eval_cost": float(metrics["eval/episode_cost"]),
        "eval_return": float(metrics["eval/episode_reward"]),
        "eval_triggers": float(metrics.get("eval/episode_shield_triggered", 0.0)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shields", default="none,mps")
    parser.add_argument("--timesteps", type=int, default=3200)
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"mjx-reacher, brax PPO, {args.timesteps} timesteps, episodes of "
          f"{args.episode_length} steps, seed {args.seed}")
    print("| shield | env steps | unsafe steps | eval cost / episode | eval return / episode "
          "| eval triggers / episode | wall [s] |")
    print("|---|---|---|---|---|---|---|", flush=True)
    for shield in args.shields.split(","):
        r = train(shield, args.timesteps, args.episode_length, args.seed)
        print(f"| {r['shield']} | {r['steps']} | {r['unsafe']} | {r['eval_cost']:.1f} | "
              f"{r['eval_return']:.2f} | {r['eval_triggers']:.1f} | {r['seconds']:.0f} |",
              flush=True)


if __name__ == "__main__":
    dmps_jax.configure_cpu_rounding()   # before the first JAX computation
    main()
