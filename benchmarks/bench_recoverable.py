"""Time the recoverability check on every benchmark: one jitted check, and a vmapped batch of
1,024 checks, against a reference-style baseline measured in the same run (a Python loop over one
candidate at a time, through the float64 NumPy port of the envs in ``tests/oracle.py``, the way the
reference code runs its check).

    python benchmarks/bench_recoverable.py [--batch 1024] [--repeats 30] [--envs a,b,...]

Prints a markdown table: microseconds per call, checks per second, the speed-up of the batched
check over the Python loop (per check), and the cost of one batched MPS decision (the proposal's
check plus the fallback's, which `ShieldInfo.fallback_certified` reports) against the check alone. Candidates are uniform random actions from states reached
by a short random MPS-shielded rollout, so the checks do real backup roll-outs.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from dmps_jax.envs import BENCHMARKS, make  # noqa: E402
from dmps_jax.shield import check_recoverable, mps_shield  # noqa: E402
from oracle import ORACLES, jax_state_to_dict  # noqa: E402


def reachable_states(env, params, key, n, steps=30):
    """``n`` states after ``steps`` random MPS-shielded steps from reset (a batch pytree)."""
    def one(k):
        k0, k1 = jax.random.split(k)
        _, s = env.reset(k0, params)

        def body(s, k):
            a = jax.random.uniform(k, (env.action_dim,), minval=-1, maxval=1)
            a, _ = mps_shield(env, params, s, a)
            _, s, *_ = env.step(k, s, a, params)
            return s, None
        s, _ = jax.lax.scan(body, s, jax.random.split(k1, steps))
        return s
    return jax.jit(jax.vmap(one))(jax.random.split(key, n))


def median_time(fn, repeats, warmup=False):
    """Median wall time of ``fn()`` (blocked until ready) over ``repeats`` calls, after one
    untimed call when ``warmup`` (compilation)."""
    if warmup:
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def python_loop_check(oracle, state, action, horizon):
    """The reference's check as a Python loop, with the same cap as the JAX check."""
    s = oracle.step(state, action)[0]
    if not oracle.safe(s):
        return False
    for _ in range(horizon):
        if oracle.stable(s):
            return True
        s = oracle.step(s, oracle.backup(s))[0]
        if not oracle.safe(s):
            return False
    return bool(oracle.stable(s))


def bench_env(name, batch, repeats, key):
    env, params = make(name)
    k_states, k_act = jax.random.split(key)
    states = reachable_states(env, params, k_states, batch)
    actions = jax.random.uniform(k_act, (batch, env.action_dim), minval=-1, maxval=1)
    single = jax.jit(lambda s, a: check_recoverable(env, params, s, a))
    batched = jax.jit(jax.vmap(lambda s, a: check_recoverable(env, params, s, a)))
    s0 = jax.tree_util.tree_map(lambda x: x[0], states)
    jax.block_until_ready(single(s0, actions[0]))
    res = batched(states, actions)
    jax.block_until_ready(res)
    t_single = median_time(lambda: single(s0, actions[0]), repeats)
    t_batch = median_time(lambda: batched(states, actions), repeats)
    # one MPS decision = the proposal's check + the fallback's check (ShieldInfo.fallback_certified)
    shield = jax.jit(jax.vmap(lambda s, a: mps_shield(env, params, s, a)))
    jax.block_until_ready(shield(states, actions))
    t_shield = median_time(lambda: shield(states, actions), repeats)

    oracle = ORACLES[name]
    n_loop = min(batch, 64)
    host_states = [jax_state_to_dict(states, i) for i in range(n_loop)]
    host_actions = np.asarray(actions, np.float64)
    t0 = time.perf_counter()
    for i in range(n_loop):
        python_loop_check(oracle, host_states[i], host_actions[i], env.backup_horizon)
    t_loop = (time.perf_counter() - t0) / n_loop
    return {
        "env": name,
        "horizon": env.backup_horizon,
        "certified": float(np.mean(np.asarray(res.certified))),
        "mean_backup_steps": float(np.mean(np.asarray(res.backup_steps))),
        "single_us": t_single * 1e6,
        "batch_us": t_batch * 1e6,
        "batch_per_check_us": t_batch * 1e6 / batch,
        "shield_per_decision_us": t_shield * 1e6 / batch,
        "shield_vs_check": t_shield / t_batch,
        "loop_per_check_us": t_loop * 1e6,
        "speedup_batch_vs_loop": t_loop / (t_batch / batch),
        "speedup_single_vs_loop": t_loop / t_single,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--envs", default=",".join(BENCHMARKS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"# recoverability check: jax {jax.__version__}, backend {jax.default_backend()}, "
          f"device {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, batch {args.batch}")
    print("| env | horizon | certified | mean backup steps | 1 check (us) | "
          f"{args.batch} checks (us) | per check, batched (us) | per check, Python loop (us) | "
          "batched vs loop | single vs loop | MPS decision, batched (us) | decision / check |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    key = jax.random.PRNGKey(args.seed)
    for name in args.envs.split(","):
        r = bench_env(name.strip(), args.batch, args.repeats, key)
        print(f"| {r['env']} | {r['horizon']} | {r['certified']:.2f} | "
              f"{r['mean_backup_steps']:.1f} | {r['single_us']:.0f} | {r['batch_us']:.0f} | "
              f"{r['batch_per_check_us']:.2f} | {r['loop_per_check_us']:.0f} | "
              f"{r['speedup_batch_vs_loop']:.0f}x | {r['speedup_single_vs_loop']:.1f}x | "
              f"{r['shield_per_decision_us']:.2f} | {r['shield_vs_check']:.2f}x |",
              flush=True)


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    main()
