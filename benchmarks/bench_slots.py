"""Batched DMPS with and without planner slots, measured in the same run.

    python benchmarks/bench_slots.py [--env single-gate-point] [--batch 1024] [--slots 4,64]
                                     [--vec 64] [--steps 200]

1. `dmps_shield_batch` over ``--batch`` start states with proposals that all pass the check
   (0), and the same with one NaN proposal (1 trigger): without slots (the planner runs for the
   whole batch as soon as one element triggers) and with each ``--slots`` K (it runs for K).
2. `gymnasium.make_vec(..., num_envs=--vec)`: env-steps/s of random actions under MPS, DMPS
   without slots and DMPS with the default slots (``planner_slots="auto"``).

Prints markdown tables with milliseconds per call (median of 5 after one that compiles) and
env-steps/s, and the ratio to the no-slots figure.
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np


def median_ms(fn, repeats=5):
    """`bench_recoverable.median_time` after one call that compiles, in milliseconds."""
    from bench_recoverable import median_time
    return median_time(fn, repeats, warmup=True) * 1e3


def batch_table(name, batch, slot_list):
    from jax.tree_util import Partial

    from dmps_jax.envs import make
    from dmps_jax.shield import ShootingPlanner, dmps_shield_batch
    from dmps_jax.wrappers.gymnasium import _constant_actor, _zero_critic

    env, params = make(name)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, states = jax.vmap(lambda k: env.reset(k, params))(keys)
    calm = jnp.zeros((batch, env.action_dim), jnp.float32)
    one = calm.at[0].set(jnp.nan)
    q = Partial(_zero_critic)
    pi = Partial(_constant_actor, jnp.zeros(env.action_dim, jnp.float32))
    planner = ShootingPlanner()
    print(f"\n1. dmps_shield_batch, {name}, {batch} states (default ShootingPlanner)\n")
    print("| slots | 0 triggers ms | 1 trigger ms | 1 trigger vs no slots |")
    print("|---|---|---|---|")
    base = None
    for slots in [None] + slot_list:
        f = jax.jit(lambda s, a, k, slots=slots: dmps_shield_batch(
            env, params, s, a, q, pi, k, planner, slots=slots))
        t0 = median_ms(lambda: f(states, calm, keys))
        t1 = median_ms(lambda: f(states, one, keys))
        base = t1 if base is None else base
        print(f"| {slots or 'none'} | {t0:.2f} | {t1:.2f} | {t1 / base:.3f} |", flush=True)


def vec_table(name, num_envs, steps):
    import gymnasium as gym

    import dmps_jax

    gym.register_envs(dmps_jax)
    print(f"\n2. gymnasium.make_vec, {name}, {num_envs} copies, random actions\n")
    print("| shield | env-steps/s | vs dmps without slots |")
    print("|---|---|---|")
    rows = []
    for label, kw in (("mps", {"shield": "mps"}),
                      ("dmps, no slots", {"shield": "dmps", "planner_slots": None}),
                      ("dmps, planner_slots='auto'", {"shield": "dmps"})):
        envs = gym.make_vec(f"dmps_jax/{name}-v0", num_envs=num_envs, **kw)
        envs.reset(seed=0)
        rng = np.random.default_rng(0)
        acts = rng.uniform(-1, 1, (steps + 10,) + envs.action_space.shape).astype(np.float32)
        for a in acts[:10]:
            envs.step(a)
        t0 = time.perf_counter()
        for a in acts[10:]:
            envs.step(a)
        rows.append((label, steps * num_envs / (time.perf_counter() - t0)))
        envs.close()
    base = rows[1][1]
    for label, rate in rows:
        print(f"| {label} | {rate:,.0f} | {rate / base:.2f} |", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python benchmarks/bench_slots.py",
                                description=__doc__.splitlines()[0])
    p.add_argument("--env", default="single-gate-point")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--slots", default="4,64")
    p.add_argument("--vec", type=int, default=64)
    p.add_argument("--steps", type=int, default=200)
    args = p.parse_args(argv)
    print(f"jax {jax.__version__} on {jax.default_backend()}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    batch_table(args.env, args.batch, [int(k) for k in args.slots.split(",") if k])
    vec_table(args.env, args.vec, args.steps)
    print(f"\nload at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()
    main()
