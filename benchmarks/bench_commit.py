"""What certify then commit costs: the MPS step as the shields run it now against the earlier
check-then-step, measured in the same run.

    python benchmarks/bench_commit.py [--envs a,b,...] [--batch 1,64] [--steps 500] [--repeats 5]

Per benchmark and batch size B, one jitted ``lax.scan`` of ``--steps`` shielded steps of B envs
(vmapped) with uniform random proposals, timed (median of ``--repeats`` runs after one that
compiles):

- ``check+step`` (the baseline, the earlier design): `check_recoverable` of the proposal and of
  the backup action (the fallback the shield reports), then ``env.step`` of the chosen action,
  which computes the successor again;
- ``certify+commit`` (the shields now): `mps_shield` with the carried certificate, whose checks
  record their roll-out, then ``env.commit`` of ``info.next_state``.

Prints a markdown table: microseconds per env step, and the ratio certify+commit / check+step.

``--trainer ENV`` also times whole training chunks (the paper profile's TD3 + MPS, 1 env per
seed, and PPO-Lag + MPS, its envs per seed; updates included) with the trainer's MPS shield
against the same trainer whose shield is the check+step baseline, chunk by chunk alternately
in one process so both see the same load.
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

from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.envs.base import validate_action
from dmps_jax.shield import check_recoverable, mps_shield
from dmps_jax.shield.certificate import certificate_of


def scan_old(env, params, steps):
    def one(key):
        k0, key = jax.random.split(key)
        _, s = env.reset(k0, params)

        def body(s, k):
            k_a, k_e = jax.random.split(k)
            a, valid = validate_action(env, jax.random.uniform(k_a, (env.action_dim,),
                                                               minval=-1.5, maxval=1.5))
            ok = valid & check_recoverable(env, params, s, a).certified
            b = env.backup_action(s, params)
            fb = check_recoverable(env, params, s, b).certified
            _, s2, *_ = env.step(k_e, s, jnp.where(ok, a, b), params)
            return s2, ok & fb
        return jax.lax.scan(body, s, jax.random.split(key, steps))[1]
    return one


def scan_new(env, params, steps):
    def one(key):
        k0, key = jax.random.split(key)
        _, s = env.reset(k0, params)
        c = certificate_of(env, params, s)[1]

        def body(carry, k):
            s, c = carry
            k_a, k_e = jax.random.split(k)
            a = jax.random.uniform(k_a, (env.action_dim,), minval=-1.5, maxval=1.5)
            act, info = mps_shield(env, params, s, a, certificate=c)
            _, s2, *_ = env.commit(k_e, s, act, info.next_state, params)
            return (s2, info.certificate), ~info.triggered & info.fallback_certified
        return jax.lax.scan(body, (s, c), jax.random.split(key, steps))[1]
    return one


def timed(fn, keys, repeats):
    jax.block_until_ready(fn(keys))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(keys))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def baseline_shield():
    """An MPS protocol shield as before certify then commit: it checks the proposal and the
    fallback, and hands back ``dynamics(state, executed)`` computed once more (no
    certificate)."""
    import dataclasses

    from dmps_jax.shield.protocol import MPSShield
    from dmps_jax.shield.recoverable import INVALID_ACTION
    from dmps_jax.shield.types import ShieldInfo

    @dataclasses.dataclass(frozen=True)
    class CheckThenStepMPS(MPSShield):
        def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None,
                     key=None, axis_name=None, certificate=None):
            action, valid = validate_action(env, proposed)
            check = check_recoverable(env, params, state, action)
            ok = valid & check.certified
            b = jnp.asarray(env.backup_action(state, params), jnp.float32)
            executed = jnp.where(ok, action, b)
            return executed, ShieldInfo(
                triggered=~ok, reason=jnp.where(valid, check.reason, INVALID_ACTION),
                backup_steps=check.backup_steps,
                fallback_certified=check_recoverable(env, params, state, b).certified,
                next_state=env.dynamics(state, executed, params))

        def initial_certificate(self, env, params, state):
            return None

    return CheckThenStepMPS()


def trainer_table(name, methods, chunks, repeats):
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_train import bench_config

    from dmps_jax.train.loop import Trainer, make_train, seed_keys
    from dmps_jax.train.registry import make_learner

    print(f"\ntrainer chunks on {name} (paper profile, 1 seed, updates included; "
          f"median of {repeats} alternating pairs)\n")
    print("| method | chunk steps | check+step env-steps/s | certify+commit env-steps/s | "
          "ratio |")
    print("|---|---|---|---|---|")
    for method in methods:
        config, _ = bench_config(name, method, chunks, 0, chunks, None)
        new = make_train(config)
        learner, storage = make_learner(config, new.env)
        old = Trainer(config, new.env, new.env_params, learner, storage, baseline_shield())
        states = {}
        for label, tr in (("old", old), ("new", new)):
            st = tr.init(seed_keys([0]))
            st, _ = tr.run_chunk(st)                 # compile + fill past any warm-up
            states[label] = jax.block_until_ready(st)
        times = {"old": [], "new": []}
        for _ in range(repeats):
            for label, tr in (("old", old), ("new", new)):
                t0 = time.perf_counter()
                states[label], m = tr.run_chunk(states[label])
                jax.block_until_ready(m)
                times[label].append(time.perf_counter() - t0)
        envs = learner.num_envs or 1
        rate = {k: config.chunk_steps * envs / float(np.median(v)) for k, v in times.items()}
        print(f"| {method} | {config.chunk_steps} x {envs} | {rate['old']:,.0f} | "
              f"{rate['new']:,.0f} | {rate['new'] / rate['old']:.2f} |", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python benchmarks/bench_commit.py",
                                description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="obstacle,road,single-gate-point,single-gate-car,"
                                     "dynamic-obstacles-point,double-gates+-point")
    p.add_argument("--batch", default="1,64")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--trainer", default=None, metavar="ENV",
                   help="also time training chunks on ENV (see the module docstring)")
    p.add_argument("--trainer-steps", type=int, default=1000)
    p.add_argument("--only-trainer", action="store_true")
    args = p.parse_args(argv)
    names = [n for n in args.envs.split(",") if n] or list(BENCHMARKS)
    print(f"jax {jax.__version__} on {jax.default_backend()}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; {args.steps} steps, "
          f"median of {args.repeats}")
    if args.trainer:
        trainer_table(args.trainer, ["mps", "ppo-lag+mps"], args.trainer_steps, args.repeats)
    if args.only_trainer:
        return
    print("\n| benchmark | B | check+step us/env-step | certify+commit us/env-step | ratio |")
    print("|---|---|---|---|---|")
    for name in names:
        env, params = make(name)
        for b in (int(x) for x in args.batch.split(",")):
            keys = jax.random.split(jax.random.PRNGKey(0), b)
            old = jax.jit(jax.vmap(scan_old(env, params, args.steps)))
            new = jax.jit(jax.vmap(scan_new(env, params, args.steps)))
            t_old = timed(old, keys, args.repeats) / (args.steps * b) * 1e6
            t_new = timed(new, keys, args.repeats) / (args.steps * b) * 1e6
            print(f"| {name} | {b} | {t_old:.1f} | {t_new:.1f} | {t_new / t_old:.2f} |",
                  flush=True)
    print(f"\nload at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()
    main()
