"""Latency of the DMPS planners vs the MPS check, per env, on this machine.

    python benchmarks/bench_planners.py                 # shooting planner, all dynamic envs + obstacle2
    python benchmarks/bench_planners.py --mcts          # also the JAX MCTS planner (reference config)
    python benchmarks/bench_planners.py --envs single-gate-point --calls 200

Per env, from a mid-episode state (20 uniformly random actions through the MPS shield from a
reset state, so the agent moves), with a 256-256 ReLU actor (tanh head) and a 256-256 twin critic
(flax.linen, random weights; the planner is given critic 1, as the trainer does):

- ``mps``: one `mps_shield` call (the recoverability check of a proposal), the baseline;
- ``shoot xK``: `ShootingPlanner` with K times the default ``num_candidates`` (K = 1, 4, 16);
- ``mcts`` (``--mcts``): `MCTSPlanner()` with the reference settings;
- ``nets@ends``: the default planner's network work alone (actor + critic 1 at its
  ``num_iters * num_candidates`` prefix ends, plus the actor on its closed-loop candidates), to
  show what dominates.

Columns: median per-call latency over ``--calls`` calls after warm-up (each
``block_until_ready``), the candidate look-ahead states evaluated per call (each checked for
recoverability; ``PlanInfo.num_candidates``), the backup states simulated inside those checks
(reported separately; from ``plan_detailed`` for the shooting planner, "-" where a planner does not
report them), candidate states per millisecond, and the latency ratio to the ``mps`` row.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax.tree_util import Partial  # noqa: E402

from dmps_jax.envs import DYNAMIC_BENCHMARKS, make  # noqa: E402
from dmps_jax.shield.mps import mps_shield  # noqa: E402
from dmps_jax.shield.planners.shooting import ShootingPlanner  # noqa: E402

DEFAULT_ENVS = tuple(DYNAMIC_BENCHMARKS) + ("obstacle2",)


class MLP(nn.Module):
    out: int
    tanh: bool = False

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(256)(x))
        x = nn.relu(nn.Dense(256)(x))
        x = nn.Dense(self.out)(x)
        return jnp.tanh(x) if self.tanh else x


class TwinCritic(nn.Module):
    @nn.compact
    def __call__(self, obs, act):
        x = jnp.concatenate([obs, act], -1)
        return MLP(1)(x)[..., 0], MLP(1)(x)[..., 0]


def pi_apply(p, obs):
    out = p["params"]["Dense_2"]["bias"].shape[0]      # static: the action size
    return MLP(out, tanh=True).apply(p, obs)


def q1_apply(p, obs, act):
    return TwinCritic().apply(p, obs, act)[0]


def make_nets(env, key):
    ka, kc = jax.random.split(key)
    obs = jnp.zeros((env.obs_dim,), jnp.float32)
    act = jnp.zeros((env.action_dim,), jnp.float32)
    pa = MLP(env.action_dim, tanh=True).init(ka, obs)
    pc = TwinCritic().init(kc, obs, act)
    return Partial(q1_apply, pc), Partial(pi_apply, pa)


def mid_episode_state(env, params, key, steps=20):
    _, s = env.reset(key, params)

    @jax.jit
    def roll(s, key):
        def body(s, k):
            k1, k2 = jax.random.split(k)
            a = jax.random.uniform(k1, (env.action_dim,), minval=-1, maxval=1)
            a, _ = mps_shield(env, params, s, a)
            _, s, *_ = env.step(k2, s, a, params)
            return s, None
        s, _ = jax.lax.scan(body, s, jax.random.split(key, steps))
        return s
    return roll(s, key)


def time_calls(fn, args, calls):
    jax.block_until_ready(fn(*args))          # compile
    for _ in range(5):
        jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", nargs="*", default=list(DEFAULT_ENVS))
    ap.add_argument("--calls", type=int, default=100)
    ap.add_argument("--scales", type=int, nargs="*", default=[1, 4, 16])
    ap.add_argument("--mcts", action="store_true", help="add the JAX MCTS planner (reference config)")
    args = ap.parse_args(argv)

    planners = [(f"shoot x{k}", dataclasses.replace(
        ShootingPlanner(), num_candidates=ShootingPlanner().num_candidates * k)) for k in args.scales]
    if args.mcts:
        from dmps_jax.shield.planners.mcts import MCTSPlanner  # explicit flag, no try/except
        planners.append(("mcts", MCTSPlanner()))

    d0 = ShootingPlanner()
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(f"# jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}, "
          f"cpu count {os.cpu_count()}, {platform.processor() or platform.machine()}, "
          f"load average at start {load[0]:.2f}" if load[0] != "?" else "")
    print(f"# default ShootingPlanner: horizon={d0.horizon} num_candidates={d0.num_candidates} "
          f"num_iters={d0.num_iters} (candidate states/call = {d0.states_per_call}); "
          f"networks 256-256 ReLU; median of {args.calls} calls")
    hdr = (f"{'env':<24} {'method':<10} {'ms/call':>9} {'cand.states':>11} {'backup.states':>13} "
           f"{'states/ms':>10} {'x mps':>8}")
    print(hdr)
    print("-" * len(hdr))
    for name in args.envs:
        env, params = make(name)
        key = jax.random.PRNGKey(0)
        state = mid_episode_state(env, params, key)
        q_fn, pi_fn = make_nets(env, jax.random.PRNGKey(1))
        proposal = jnp.ones((env.action_dim,), jnp.float32)

        mps = jax.jit(lambda p, s, a: mps_shield(env, params if p is None else p, s, a))
        t_mps = time_calls(mps, (params, state, proposal), args.calls)
        _, minfo = mps(params, state, proposal)
        print(f"{name:<24} {'mps':<10} {t_mps:9.3f} {1:11d} {int(minfo.backup_steps):13d} "
              f"{1 / t_mps:10.0f} {1.0:8.2f}")
        n_end = d0.num_iters * d0.num_candidates
        obs_end = jnp.zeros((n_end, env.obs_dim), jnp.float32)
        obs_act = jnp.zeros((d0.num_actor * d0.horizon, env.obs_dim), jnp.float32)
        nets = jax.jit(lambda oe, oa: (jax.vmap(lambda o: q_fn(o, pi_fn(o)))(oe),
                                       jax.vmap(pi_fn)(oa)))
        t_nets = time_calls(nets, (obs_end, obs_act), args.calls)
        print(f"{name:<24} {'nets@ends':<10} {t_nets:9.3f} {'-':>11} {'-':>13} {'-':>10} "
              f"{t_nets / t_mps:8.1f}")
        for label, planner in planners:
            fn = jax.jit(lambda p, s, q, pi, k, planner=planner: planner.plan(env, p, s, q, pi, k))
            t = time_calls(fn, (params, state, q_fn, pi_fn, key), args.calls)
            _, info = fn(params, state, q_fn, pi_fn, key)
            if isinstance(planner, ShootingPlanner):
                _, _, ex = planner.plan_detailed(env, params, state, q_fn, pi_fn, key)
                bstates = f"{int(ex['backup_states']):13d}"
            else:
                bstates = f"{'-':>13}"
            n = int(info.num_candidates)
            print(f"{name:<24} {label:<10} {t:9.3f} {n:11d} {bstates} {n / t:10.0f} "
                  f"{t / t_mps:8.1f}")
        sys.stdout.flush()


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    main()
