"""Sample-time against continuous-time certification, side by side, on the dynamic benchmarks
and obstacle / obstacle2.

    python benchmarks/bench_continuous.py [--steps 300] [--batch 8] [--envs a,b,...]

Per env, in one run:

- inter-sample violations per 1,000 steps of MPS-shielded rollouts with adversarial proposals
  (even rollouts steer into the nearest hazard, odd ones use the boundary-hugging adversary of
  ``tests/shield_harness.py``), judged by the float64 judge of ``tests/continuous_judge.py``
  (1,000 sub-steps per step), for the sample-time shield (``continuous=False``) and the
  continuous-time one (``continuous=True``); also unsafe sampled states (must be 0 for both);
- shield triggers per episode in those rollouts (episodes end on success, time limit or the end
  of the rollout);
- time per recoverability check (a vmapped batch of ``--check-batch`` checks of random actions
  from states of the rollouts, median of ``--repeats``) and per shooting-planner call (default
  `ShootingPlanner`, zero critic and actor, so the env-side cost only; median of ``--calls``),
  both modes, with the ratio continuous / sample-time.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench_recoverable import median_time  # noqa: E402
from continuous_judge import unsafe_between  # noqa: E402
from dmps_jax.envs import DYNAMIC_BENCHMARKS, make  # noqa: E402
from dmps_jax.shield import check_recoverable, mps_shield  # noqa: E402
from dmps_jax.shield.planners.shooting import ShootingPlanner  # noqa: E402
from shield_harness import boundary_adversary, steer_into_hazard  # noqa: E402

ENVS = ("obstacle", "obstacle2") + DYNAMIC_BENCHMARKS


def rollouts(env, params, continuous, steps, batch, seed=0):
    """Adversarial MPS rollouts; per step the state before, the state entered, unsafe,
    triggered and done."""
    def one(key, mode):
        key, k0 = jax.random.split(key)
        _, state = env.reset(k0, params)

        def step(carry, _):
            s, key = carry
            key, k_adv, k_env = jax.random.split(key, 3)
            prop = jnp.where(mode == 0, steer_into_hazard(env, params, s),
                             boundary_adversary(env, params, s, k_adv, jnp.zeros(env.action_dim)))
            a, info = mps_shield(env, params, s, prop, continuous=continuous)
            _, s_next, _, term, trunc, env_info = env.step(k_env, s, a, params)
            out = dict(before=s, after=env_info["final_state"], unsafe=env_info["unsafe"],
                       triggered=info.triggered, done=term | trunc)
            return (s_next, key), out

        return jax.lax.scan(step, (state, key), None, length=steps)[1]

    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    return jax.block_until_ready(jax.jit(jax.vmap(one))(keys, jnp.arange(batch) % 2))


def bench_env(name, args):
    env, params = make(name)
    row = {"env": name}
    outs = {}
    for mode, cont in (("sample", False), ("cont", True)):
        out = rollouts(env, params, cont, args.steps, args.batch)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)
        n = args.steps * args.batch
        row[f"viol_{mode}"] = 1000.0 * unsafe_between(name, flat["before"], flat["after"]).sum() / n
        row[f"unsafe_{mode}"] = int(np.asarray(out["unsafe"]).sum())
        episodes = args.batch + int(np.asarray(out["done"])[:, :-1].sum())
        row[f"trig_{mode}"] = float(np.asarray(out["triggered"]).sum()) / episodes
        outs[mode] = flat
    # checks: random actions from the sample-time rollouts' states
    pool = outs["sample"]["before"]
    idx = np.random.default_rng(0).integers(0, args.steps * args.batch, args.check_batch)
    states = jax.tree_util.tree_map(lambda x: x[idx], pool)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (args.check_batch, env.action_dim),
                              minval=-1, maxval=1)
    for mode, cont in (("sample", False), ("cont", True)):
        fn = jax.jit(jax.vmap(lambda s, a, c=cont: check_recoverable(env, params, s, a,
                                                                      continuous=c).certified))
        row[f"check_{mode}"] = 1e6 * median_time(lambda: fn(states, acts), args.repeats,
                                                  warmup=True) / args.check_batch
        planner = ShootingPlanner(continuous=cont)
        zq = jax.tree_util.Partial(lambda o, a: jnp.zeros(()))
        zpi = jax.tree_util.Partial(lambda o: jnp.zeros(env.action_dim))
        s0 = jax.tree_util.tree_map(lambda x: x[0], states)
        keys = iter(jax.random.split(jax.random.PRNGKey(2), args.calls + 1))
        row[f"plan_{mode}"] = 1e3 * median_time(
            lambda: planner.plan(env, params, s0, zq, zpi, next(keys))[0], args.calls,
            warmup=True)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--check-batch", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--calls", type=int, default=10)
    ap.add_argument("--envs", default=",".join(ENVS))
    args = ap.parse_args()
    print("# continuous-time vs sample-time certification\n")
    print(f"- command: `python benchmarks/bench_continuous.py --steps {args.steps} --batch "
          f"{args.batch} --check-batch {args.check_batch} --repeats {args.repeats} --calls "
          f"{args.calls}`")
    print(f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"jax {jax.__version__} on {jax.default_backend()}, load average at start "
          f"{os.getloadavg()[0]:.1f}")
    print(f"- rollouts: {args.batch} x {args.steps} steps per env and shield (MPS, half steer "
          f"into the nearest hazard, half boundary-hugging); judge: float64, 1,000 sub-steps\n")
    print("| env | inter-sample viol. / 1k steps: sample | continuous | unsafe samples "
          "(s / c) | triggers / episode: sample | continuous | check us: sample | continuous "
          "| ratio | planner ms: sample | continuous | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.envs.split(","):
        r = bench_env(name, args)
        print(f"| {name} | {r['viol_sample']:.1f} | {r['viol_cont']:.1f} | "
              f"{r['unsafe_sample']} / {r['unsafe_cont']} | {r['trig_sample']:.1f} | "
              f"{r['trig_cont']:.1f} | {r['check_sample']:.2f} | {r['check_cont']:.2f} | "
              f"{r['check_cont'] / r['check_sample']:.1f}x | {r['plan_sample']:.2f} | "
              f"{r['plan_cont']:.2f} | {r['plan_cont'] / r['plan_sample']:.1f}x |", flush=True)
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    main()
