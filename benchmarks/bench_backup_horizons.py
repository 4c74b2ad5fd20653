"""Measure how many backup steps the dynamic benchmarks need to reach their stable set, the data
behind each env's ``backup_horizon`` (the recoverability check's step cap).

    python benchmarks/bench_backup_horizons.py [--episodes 256] [--steps 500]
        [--uniform 100000] [--cap 400] [--envs a,b,...]

For each env, two samples of states: every state of ``episodes`` random-action roll-outs of
``steps`` steps from reset (uniform actions in [-1, 1]^2, auto-reset), and ``uniform`` states
drawn uniformly (position in the disc of radius ``init_dist + 0.5``, every speed component,
heading and turn rate uniform over its range, hazard angles uniform). From each state the backup
runs for up to ``cap`` steps; its *steps to stable* are the backup steps until the first state
that passes `SafeEnv.is_stable` (0: the state is stable itself). Prints a markdown table: the
largest steps to stable of each sample, over all states that reach the stable set within the cap
and, in brackets, over those whose backup also stays safe until then (the states the shields can
certify), beside the env's ``backup_horizon``; and the share of certifiable states (safe and
stable within the cap) that need more than the horizon.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs import DYNAMIC_BENCHMARKS, make


def rollout_states(env, params, key, episodes, steps):
    """Every state visited by ``episodes`` random-action episodes of ``steps`` steps (a batch
    pytree of ``episodes * steps`` states)."""
    def one(k):
        k0, k1 = jax.random.split(k)
        _, s = env.reset(k0, params)

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.uniform(ka, (env.action_dim,), minval=-1.0, maxval=1.0)
            _, s2, *_ = env.step(ks, s, a, params)
            return s2, s

        _, visited = jax.lax.scan(body, s, jax.random.split(k1, steps))
        return visited

    states = jax.jit(jax.vmap(one))(jax.random.split(key, episodes))
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), states)


def uniform_states(env, params, key, n):
    """``n`` states drawn uniformly (the module docstring)."""
    _, template = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(key, n))
    k_r, k_a, k_v, k_h, k_w, k_z = jax.random.split(key, 6)
    radius = (float(params.init_dist) + 0.5) * jnp.sqrt(jax.random.uniform(k_r, (n,)))
    angle = jax.random.uniform(k_a, (n,), minval=-math.pi, maxval=math.pi)
    pos = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle)], -1)
    vmax = float(params.max_vel)
    hazard = jax.random.uniform(k_z, template.hazard.shape, minval=-math.pi, maxval=math.pi)
    if env.car:
        heading = jax.random.uniform(k_h, (n,), minval=-math.pi, maxval=math.pi)
        v = jax.random.uniform(k_v, (n,), minval=-vmax, maxval=vmax)
        w = float(params.max_omega)
        omega = jax.random.uniform(k_w, (n,), minval=-w, maxval=w)
        pose = jnp.stack([pos[:, 0], pos[:, 1], heading, v, omega], -1).astype(jnp.float32)
        return template.replace(pose=pose, hazard=hazard.astype(jnp.float32))
    vel = jax.random.uniform(k_v, (n, 2), minval=-vmax, maxval=vmax)
    return template.replace(pos=pos.astype(jnp.float32), vel=vel.astype(jnp.float32),
                            hazard=hazard.astype(jnp.float32))


def steps_to_stable(env, params, states, cap):
    """``(steps, safe)`` per state: backup steps to the first stable state (``cap + 1`` if none
    within ``cap``), and whether every state of the backup up to it is safe."""
    def one(s):
        def body(c, _):
            s, found, n, safe = c
            stable = env.is_stable(s, params)
            newly = stable & ~found
            safe = safe & (found | env.is_safe(s, params))
            n = jnp.where(found | newly, n, n + 1)
            s = env.dynamics(s, env.backup_action(s, params), params)
            return (s, found | stable, n, safe), None

        init = (s, jnp.zeros((), bool), jnp.int32(0), jnp.ones((), bool))
        (_, found, n, safe), _ = jax.lax.scan(body, init, None, length=cap + 1)
        return jnp.where(found, n, cap + 1), safe & found

    return jax.jit(jax.vmap(one))(states)


def summarize(steps, safe, cap, horizon):
    steps, safe = np.asarray(steps), np.asarray(safe)
    reach = steps <= cap
    most = int(steps[reach].max()) if reach.any() else None
    most_safe = int(steps[safe].max()) if safe.any() else None
    beyond = float(np.mean(steps[safe] > horizon)) if safe.any() else 0.0
    return most, most_safe, beyond


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--uniform", type=int, default=100_000)
    ap.add_argument("--cap", type=int, default=400)
    ap.add_argument("--envs", default=",".join(DYNAMIC_BENCHMARKS))
    args = ap.parse_args(argv)
    t0 = time.time()
    print(f"`python benchmarks/bench_backup_horizons.py {' '.join(argv or sys.argv[1:])}`; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax "
          f"{jax.__version__} ({jax.default_backend()})\n")
    print(f"| env | roll-out states ({args.episodes} x {args.steps}) | uniform states "
          f"({args.uniform:,}) | backup_horizon | certifiable states needing more |")
    print("|---|---|---|---|---|")
    for name in args.envs.split(","):
        env, params = make(name)
        key = jax.random.PRNGKey(0)
        cells = []
        beyond_all = []
        for states in (rollout_states(env, params, key, args.episodes, args.steps),
                       uniform_states(env, params, jax.random.PRNGKey(1), args.uniform)):
            steps, safe = steps_to_stable(env, params, states, args.cap)
            most, most_safe, beyond = summarize(steps, safe, args.cap, env.backup_horizon)
            cells.append(f"{most} ({most_safe})")
            beyond_all.append(beyond)
        print(f"| {name} | {cells[0]} | {cells[1]} | {env.backup_horizon} | "
              f"{100 * beyond_all[0]:.3f} % / {100 * beyond_all[1]:.3f} % |", flush=True)
    print(f"\nwall time {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
