"""Steps per second of the native vector env (`dmps_jax.wrappers.vector.ShieldedVectorEnv`, all
copies in one jitted call) against gymnasium's ``SyncVectorEnv`` over the same number of
`ShieldedGymEnv` copies (one call per copy), measured in the same run.

    python benchmarks/bench_vector_env.py [--env single-gate-point] [--shield mps]
                                          [--num-envs 1,8,64] [--steps 200]

Prints a markdown table: reset + first step seconds (the compile: per batch size for the native
env, once for all sync copies, which share one compiled step), env-steps/s (copies x
steps / time, after one warm-up step) and the ratio native / sync. Random actions in
[-1, 1]^d, the same for both.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import gymnasium as gym
import jax
import numpy as np

import dmps_jax  # noqa: F401  (registers the ids)
from dmps_jax.wrappers.registration import gym_id


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    load = "/".join(f"{x:.1f}" for x in os.getloadavg())
    return (f"{cpu} ({os.cpu_count()} CPUs), backend {jax.default_backend()}, jax "
            f"{jax.__version__}, gymnasium {gym.__version__}; load average {load}")


def time_env(envs, n: int, d: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """``(first_step_seconds, steps_per_second)`` of a vector env with ``n`` copies."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps + 1, n, d)).astype(np.float32)
    t0 = time.perf_counter()
    envs.reset(seed=seed)
    envs.step(actions[0])
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for a in actions[1:]:
        envs.step(a)
    return first, n * steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="single-gate-point")
    parser.add_argument("--shield", default="mps", choices=["mps", "dmps", "none"])
    parser.add_argument("--num-envs", default="1,8,64")
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    shield = None if args.shield == "none" else args.shield
    env_id = gym_id(args.env)
    print(f"### bench_vector_env: {env_id}, shield={shield}, {args.steps} timed steps\n")
    print(f"machine: {machine()}\n")
    print("| num_envs | native first step s | native env-steps/s | sync first step s "
          "| sync env-steps/s | native / sync |")
    print("|---|---|---|---|---|---|")
    for n in (int(x) for x in args.num_envs.split(",")):
        native = gym.make_vec(env_id, num_envs=n, shield=shield)
        d = native.single_action_space.shape[0]
        first_n, rate_n = time_env(native, n, d, args.steps)
        sync = gym.make_vec(env_id, num_envs=n, vectorization_mode="sync", shield=shield)
        first_s, rate_s = time_env(sync, n, d, args.steps)
        print(f"| {n} | {first_n:.2f} | {rate_n:,.0f} | {first_s:.2f} | {rate_s:,.0f} "
              f"| {rate_n / rate_s:.1f}x |", flush=True)
        native.close()
        sync.close()
    print(f"\nload average at end: {'/'.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    main()
