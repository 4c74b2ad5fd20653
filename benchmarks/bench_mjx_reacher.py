"""Time one recoverability check on the MJX reacher (`dmps_jax.envs.mjx_reacher`), single and
vmapped, against one MJX control step (brax's ``pipeline_step``) measured in the same run.

    python benchmarks/bench_mjx_reacher.py [--batch 64] [--repeats 20]

States: random joint angles with the fingertip outside the keep-out disc, joint speeds
U(-2, 2) rad/s; proposals uniform in [-1, 1]^2, so the checks run real backups. Prints a
markdown table: compile seconds, microseconds per call and per element, and the check's cost in
MJX steps (the check is one step plus up to ``backup_horizon`` backup steps; the vmapped
check's "compile+first" excludes its compile, done before to pick the single check's state).
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from bench_recoverable import median_time  # noqa: E402

from dmps_jax.envs import mjx_reacher as mr  # noqa: E402
from dmps_jax.shield import check_recoverable  # noqa: E402


def states(n: int, seed: int = 0):
    """``n`` safe states (a batch pytree) and ``n`` proposals."""
    rng = np.random.default_rng(seed)
    q = np.zeros((0, 2))
    while len(q) < n:
        cand = np.concatenate([rng.uniform(-np.pi, np.pi, (4 * n, 1)),
                               rng.uniform(-2.8, 2.8, (4 * n, 1))], 1)
        d = np.asarray(jax.vmap(mr.hazard_distance)(jnp.asarray(cand, jnp.float32)))
        q = np.concatenate([q, cand[d > mr.HAZARD_RADIUS + 0.02]])[:n]
    qd = rng.uniform(-2.0, 2.0, (n, 2))
    base = jax.device_get(mr.brax_reacher().sys.init_q)

    def make(q01, qd01):
        q4 = jnp.asarray(base).at[:2].set(q01).at[2:].set(jnp.array([0.1, -0.1]))
        return mr.ReacherState(pipeline=mr.brax_reacher().pipeline_init(
            q4, jnp.zeros(4).at[:2].set(qd01)), steps=jnp.int32(0))
    batch = jax.jit(jax.vmap(make))(jnp.asarray(q, jnp.float32), jnp.asarray(qd, jnp.float32))
    actions = jnp.asarray(rng.uniform(-1, 1, (n, 2)), jnp.float32)
    return batch, actions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    env = mr.MjxReacher()
    params = env.default_params()
    batch, actions = states(args.batch)
    step = lambda s, a: env.dynamics(s, a, params)
    check = lambda s, a: check_recoverable(env, params, s, a)
    vcheck = jax.jit(jax.vmap(check))
    rec = jax.device_get(vcheck(batch, actions))
    # the single check: a certified element with the most backup steps (a full check)
    i = int(np.argmax(np.where(rec.certified, rec.backup_steps, -1)))
    one = jax.tree_util.tree_map(lambda x: x[i], batch)
    fns = {
        "MJX control step (baseline)": (jax.jit(step), (one, actions[i]), 1),
        f"recoverability check ({int(rec.backup_steps[i])} backup steps)": (
            jax.jit(check), (one, actions[i]), 1),
        f"MJX control step, vmapped x{args.batch}": (jax.jit(jax.vmap(step)), (batch, actions),
                                                    args.batch),
        f"recoverability check, vmapped x{args.batch}": (vcheck, (batch, actions), args.batch),
    }
    rows = []
    for label, (fn, fargs, n) in fns.items():
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*fargs))
        compile_s = time.perf_counter() - t0
        sec = median_time(lambda: fn(*fargs), args.repeats)
        rows.append((label, compile_s, sec, n, out))
    base_single, base_batch = rows[0][2], rows[2][2] / args.batch
    print(f"mjx-reacher recoverability check, jax {jax.__version__} on {jax.default_backend()} "
          f"({platform.processor() or platform.machine()}, {os.cpu_count()} cores), "
          f"backup_horizon {env.backup_horizon}, batch backup steps mean "
          f"{float(np.mean(rec.backup_steps)):.2f} max {int(np.max(rec.backup_steps))}, "
          f"certified {float(np.mean(rec.certified)):.2f}")
    print("| call | compile+first [s] | us / call | us / element | MJX steps (same mode) |")
    print("|---|---|---|---|---|")
    for i, (label, compile_s, sec, n, _) in enumerate(rows):
        per = sec / n
        base = base_single if i < 2 else base_batch
        print(f"| {label} | {compile_s:.1f} | {sec * 1e6:.0f} | {per * 1e6:.0f} | "
              f"{per / base:.1f} |")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    main()
