"""Training throughput of every learner x shield at the paper's network and update sizes, the
bound TD3's updates set (256-256 TD3 updates per second at batch 256 alone), and the FLOP rate
those updates achieve against this CPU's matmul rate.

    python benchmarks/bench_train.py [--env double-gates-point] [--steps 3000] [--seeds 1]
                                     [--methods td3,mps,dmps] [--warmup 1000] [--chunk 1000]
                                     [--seed-mode vmap|map|both] [--planner-slots K]
                                     [--json out.json]

Setup: ``make_config(env, method, "paper", ...)`` (256-256 MLPs, batch 256, 250 updates every
250 env steps, buffer 1e6, the paper's planner), but with a SHORT WARM-UP (``--warmup``, default
1,000 steps instead of 25,000) so that the measured steps do the real updates. Each
(method, seeds) runs in its own subprocess (clean peak RSS, no shared compile cache). The chunk
function is compiled ahead of time (``run_chunk.lower(state).compile()``, timed as "compile");
then the warm-up chunk runs, then ``--steps`` steps per seed are timed chunk by chunk after
warm-up (``block_until_ready`` per chunk). Evaluation is excluded from the rate: the schedule
evaluates only after the last step, in one extra chunk timed separately ("final chunk with eval").

Any method name of the CLI is accepted (``--methods td3,mps,dmps,ppo-lag,ppo+mps,ppo+dmps,cpo``):
on-policy learners run the paper profile (64-64 nets, 64 envs per seed, 128-step rollouts) with
no warm-up and ``--chunk`` rounded down to whole rollouts (`bench_config`); a step is then one
step of all 64 envs. ``--planner-slots K`` gives dmps around an on-policy learner K planner
slots (only the first K triggered envs plan). env-steps/s counts one env step of every env of
every seed (S seeds x envs x steps / s); updates are included. ``--seeds 5`` runs each method
with 1 and with 5 seeds and reports both, so the cost of batched seeds shows.

The bound is measured in the same run (`worker_bound`): a jitted ``lax.scan`` of 250
`dmps_jax.agents.td3.TD3.update` calls (policy delay 2) on batches of 256 drawn from a filled
100k buffer; its updates/s is the most env-steps/s TD3 can reach. The same worker reports the
scan's achieved FLOP rate (FLOPs from XLA's cost analysis, which counts a loop body once, so
they are multiplied by the trip count; see `worker_bound`) against float32 matmuls timed in the
same process (`matmul_rate`), in a second table. Prints markdown tables and the provenance
(machine, versions, git commit, load average).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


# ------------------------------------------------------------------------------------------
# workers (run in a subprocess; print one JSON line)
# ------------------------------------------------------------------------------------------
def _block(tree):
    import jax
    return jax.block_until_ready(tree)


def bench_config(env: str, method: str, steps: int, warmup: int, chunk: int,
                 seed_mode: str | None = None, planner_slots: int = 0,
                 extra: dict | None = None):
    """``(config, timed_chunks)``: the paper profile of ``method`` with the benchmark's schedule.
    On-policy learners (64 envs per seed) get no warm-up, and ``chunk`` rounded down to a whole
    number of their 128-step rollouts (at least one); ``planner_slots`` applies to dmps with
    several envs per seed only; ``extra``: more config overrides (``--set``), applied to the
    learners that have the field. ``ValueError`` (from `make_config`) for a bad combination."""
    from dmps_jax.train.config import make_config, profile_defaults, resolve_method
    from dmps_jax.train.registry import is_on_policy

    learner, shield = resolve_method(method)
    if is_on_policy(learner):
        warmup = 0
        rollout = profile_defaults(env, method, "paper")["update_every"]
        chunk = max(1, chunk // rollout) * rollout
    timed_chunks = max(1, steps // chunk)
    total = warmup + timed_chunks * chunk + chunk       # + one final chunk that evaluates
    overrides = dict(total_steps=total, warmup_steps=warmup, chunk_steps=chunk,
                     eval_every=total)
    if seed_mode:
        overrides["seed_mode"] = seed_mode
    if planner_slots and shield == "dmps" and is_on_policy(learner):
        overrides["planner_slots"] = planner_slots
    for k, v in (extra or {}).items():
        if not (k.startswith(("ppo_", "cpo_")) and not is_on_policy(learner)):
            overrides[k] = v
    return make_config(env, method=method, profile="paper", **overrides), timed_chunks


def worker_train(env: str, method: str, seeds: int, steps: int, warmup: int, chunk: int,
                 seed_mode: str | None, planner_slots: int = 0, extra: dict | None = None
                 ) -> dict:
    import jax
    import numpy as np

    from dmps_jax.train import results as R
    from dmps_jax.train.loop import make_train, seed_keys

    config, timed_chunks = bench_config(env, method, steps, warmup, chunk, seed_mode,
                                        planner_slots, extra)
    warmup, chunk = config.warmup_steps, config.chunk_steps
    trainer = make_train(config)
    state = _block(trainer.init(seed_keys(list(range(seeds)))))

    fn = trainer.run_chunk
    t0 = time.perf_counter()
    aot = hasattr(fn, "lower")
    if aot:
        try:
            fn = fn.lower(state).compile()
        except Exception:   # not a plain jit object: fall back to the first call
            aot, fn = False, trainer.run_chunk
    compile_s = time.perf_counter() - t0 if aot else None

    def chunk_call(s):
        t = time.perf_counter()
        s, m = fn(s)
        m = _block(m)
        return s, m, time.perf_counter() - t

    # warm-up chunks (no updates), then the timed chunks, then the final (evaluating) chunk
    n_warm = -(-warmup // chunk)
    warm_times = []
    for _ in range(n_warm):
        state, m, dt = chunk_call(state)
        warm_times.append(dt)
    if not aot:
        compile_s = warm_times[0]          # compile + one warm-up chunk
    times, triggers, unsafe = [], 0, 0
    for _ in range(timed_chunks):
        state, m, dt = chunk_call(state)
        times.append(dt)
        triggers += int(np.sum(m.train_triggers))
        unsafe += int(np.sum(m.train_unsafe))
        assert not bool(m.eval_ran), "an evaluation ran inside the timed window"
    state, m, eval_chunk_s = chunk_call(state)
    times = np.asarray(times)
    return {
        "env": config.env, "method": method, "seeds": seeds,
        "seed_mode": getattr(config, "seed_mode", None), "chunk": chunk,
        "timed_steps": int(timed_chunks * chunk), "warmup": warmup,
        "compile_s": compile_s, "compile_is_aot": aot,
        "warmup_chunk_s": float(np.median(warm_times[1:] if len(warm_times) > 1 else warm_times)),
        "chunk_s_median": float(np.median(times)), "chunk_s_min": float(times.min()),
        "env_steps_per_s": float(seeds * config.num_envs * chunk / np.median(times)),
        "env_steps_per_s_per_seed": float(config.num_envs * chunk / np.median(times)),
        "num_envs": config.num_envs,
        "final_eval_chunk_s": eval_chunk_s,
        "train_triggers_per_1k_steps": 1000.0 * triggers / (
            seeds * config.num_envs * timed_chunks * chunk),
        "train_unsafe": unsafe,
        "peak_rss_mb": R.peak_rss_mb(),
        "hidden": list(config.hidden), "batch_size": config.batch_size,
        "update_every": config.update_every, "buffer_size": config.buffer_size,
        "planner": getattr(config, "planner", None), "planner_slots": config.planner_slots,
        "backend": jax.default_backend(),
    }


def xla_flops(compiled) -> float:
    """``flops`` of XLA's cost analysis of a compiled function (jax returns a dict, older
    versions a list with one dict per device program; the programs' counts are summed)."""
    cost = compiled.cost_analysis()
    parts = cost if isinstance(cost, (list, tuple)) else [cost]
    return float(sum(p.get("flops", 0.0) for p in parts if p))


def matmul_rate(m: int, n: int, k: int, batch: int = 1, repeats: int = 10) -> dict:
    """This CPU's float32 matmul rate: a jitted ``(batch, m, k) @ (batch, k, n)`` timed
    best-of-``repeats`` (after one warm call), counted as ``2 m n k batch`` FLOPs."""
    import jax
    import jax.numpy as jnp

    ka, kb = jax.random.split(jax.random.PRNGKey(1))
    a = jax.random.normal(ka, (batch, m, k), jnp.float32)
    b = jax.random.normal(kb, (batch, k, n), jnp.float32)
    f = jax.jit(jnp.matmul).lower(a, b).compile()
    _block(f(a, b))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        _block(f(a, b))
        best = min(best, time.perf_counter() - t)
    flops = 2.0 * m * n * k * batch
    return {"shape": f"{batch}x{m}x{k} @ {batch}x{k}x{n}", "flops": flops, "best_s": best,
            "flops_per_s": flops / best}


def worker_bound(obs_dim: int, action_dim: int, seeds: int, mode: str | None = None,
                 repeats: int = 8) -> dict:
    """256-256 TD3 updates/s at batch 256: a scan of 250 updates on a filled 100k buffer, seeds
    batched as the trainer batches them (``mode``: "vmap" or "map"; default the config's).

    Its achieved FLOP rate: the FLOPs of one call divided by the best of the ``repeats`` timed
    calls. XLA's cost analysis (jax 0.10, CPU) counts a ``while`` loop's body ONCE, whatever
    its trip count: the 250-update scan, a 1-update scan and a 4-update scan all report the
    FLOPs of one update, and ``lax.map`` over seeds counts one seed (``vmap`` counts all); a
    ``cond`` counts its costlier branch. So the FLOPs of one call are computed as
    ``seeds x 250 x`` the mean FLOPs of one update, from the cost analysis of one update
    compiled without a loop, with the actor step (every 2nd update: policy delay 2) and
    without it. The scan's own count is reported too (``flops_scan_xla``), and
    ``loop_body_counted_once`` says whether it is below half of the 250 updates' FLOPs; if a
    later XLA counts trip counts (it is not), the scan's own count is used instead.
    The reference is this CPU's float32 matmul rate measured in the same process right after:
    a batch of 16 independent 256x256 @ 256x256 products (the update's hidden-layer shape at
    batch 256) and one 1024x1024 @ 1024x1024 (`matmul_rate`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dmps_jax.agents.buffer import ReplayBuffer, sample
    from dmps_jax.agents.td3 import TD3
    from dmps_jax.train import results as R

    td3 = TD3(obs_dim=obs_dim, action_dim=action_dim, hidden=(256, 256))
    n, B, U = 100_000, 256, 250

    def make(key):
        ks = jax.random.split(key, 6)
        buf = ReplayBuffer(
            obs=jax.random.normal(ks[0], (n, obs_dim)),
            action=jax.random.uniform(ks[1], (n, action_dim), minval=-1, maxval=1),
            reward=jax.random.normal(ks[2], (n,)),
            next_obs=jax.random.normal(ks[3], (n, obs_dim)),
            done=(jax.random.uniform(ks[4], (n,)) < 0.01).astype(jnp.float32),
            ptr=jnp.int32(0), size=jnp.int32(n))
        return td3.init(ks[5]), buf, key

    def one_update(agent, buf, key, do_actor):
        key, kb, kn = jax.random.split(key, 3)
        agent, closs, aloss = td3.update(agent, sample(buf, kb, B), kn, do_actor)
        return agent, key, closs

    def updates(carry):
        agent, buf, key = carry

        def body(c, i):
            agent, key, closs = one_update(c[0], buf, c[1], i % 2 == 0)
            return (agent, key), closs
        (agent, key), losses = jax.lax.scan(body, (agent, key), jnp.arange(U))
        return (agent, buf, key), losses

    if mode is None:
        from dmps_jax.train.config import default_seed_mode
        mode = default_seed_mode()
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    # jitted so that every leaf is its own buffer (targets start equal to the nets; donated)
    carry = jax.jit(jax.vmap(make))(keys)
    batched = jax.vmap(updates) if mode == "vmap" else (lambda c: jax.lax.map(updates, c))
    f = jax.jit(batched, donate_argnums=0)
    t0 = time.perf_counter()
    f = f.lower(carry).compile()
    compile_s = time.perf_counter() - t0
    one = jax.tree_util.tree_map(lambda x: x[0], carry)
    per_update = {flag: xla_flops(jax.jit(lambda c, flag=flag: one_update(*c, flag))
                                  .lower(one).compile()) for flag in (True, False)}
    flops_update = 0.5 * (per_update[True] + per_update[False])      # policy delay 2, U even
    flops_scan_xla = xla_flops(f)
    counted_seeds = seeds if mode == "vmap" else 1
    counted_once = flops_scan_xla < 0.5 * U * counted_seeds * flops_update
    flops_call = seeds * U * flops_update if counted_once else flops_scan_xla
    carry, _ = f(carry)
    _block(carry)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        carry, loss = f(carry)
        _block(loss)
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    del carry, loss
    matmuls = [matmul_rate(256, 256, 256, batch=16), matmul_rate(1024, 1024, 1024)]
    return {"method": "td3 updates alone (bound)", "seeds": seeds, "seed_mode": mode,
            "compile_s": compile_s,
            "updates_per_s": seeds * U / med, "updates_per_s_per_seed": U / med,
            "flops_update_actor_step": per_update[True],
            "flops_update_critic_only": per_update[False],
            "flops_scan_xla": flops_scan_xla, "loop_body_counted_once": bool(counted_once),
            "flops_per_call": flops_call, "call_s_best": float(min(times)),
            "achieved_flops_per_s": flops_call / min(times), "matmul": matmuls,
            "peak_rss_mb": R.peak_rss_mb(), "backend": jax.default_backend()}


def worker_onpolicy_bound(env: str, method: str, extra: dict | None = None,
                          repeats: int = 8) -> dict:
    """One on-policy update alone (the paper profile of ``method``: 64-64 nets, a rollout of
    128 steps x 64 envs, the learner's epochs and minibatches) on a rollout of random data, one
    seed: its env-steps/s ceiling is the rollout's 8,192 env steps / the update's median time
    (an on-policy trainer does one such update per rollout, whatever its env's speed)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dmps_jax.agents.rollout import init_rollout
    from dmps_jax.envs.registry import make
    from dmps_jax.train import results as R
    from dmps_jax.train.registry import make_learner

    config, _ = bench_config(env, method, 1, 0, 1, extra=extra)
    e, _ = make(env)
    learner, _ = make_learner(config, e)
    T, N = learner.num_steps, learner.num_envs
    ks = jax.random.split(jax.random.PRNGKey(0), 8)
    r = init_rollout(T, N, e.obs_dim, e.action_dim)
    r = r.replace(obs=jax.random.normal(ks[0], r.obs.shape),
                  action=jax.random.normal(ks[1], r.action.shape),
                  logp=-jax.random.uniform(ks[2], r.logp.shape, minval=0.5, maxval=3.0),
                  reward=jax.random.normal(ks[3], r.reward.shape),
                  cost=(jax.random.uniform(ks[4], r.cost.shape) < 0.01).astype(jnp.float32),
                  terminated=jax.random.uniform(ks[5], r.terminated.shape) < 0.002,
                  truncated=jax.random.uniform(ks[6], r.truncated.shape) < 0.002,
                  next_obs=jax.random.normal(ks[7], r.next_obs.shape), t=jnp.int32(T),
                  done_cost=jnp.float32(3.0), done_count=jnp.int32(4))
    state = learner.init(jax.random.PRNGKey(1))
    f = jax.jit(learner.algo.update)
    t0 = time.perf_counter()
    f = f.lower(state, r, ks[0]).compile()
    compile_s = time.perf_counter() - t0
    _block(f(state, r, ks[0]))
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        _block(f(state, r, jax.random.PRNGKey(i)))
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    return {"method": f"{method} update alone (bound)", "seeds": 1, "seed_mode": None,
            "num_envs": N, "rollout_steps": T, "compile_s": compile_s, "update_s_median": med,
            "env_steps_per_s_bound": T * N / med, "hidden": list(config.hidden),
            "ppo_update_epochs": config.ppo_update_epochs,
            "ppo_minibatch_size": config.ppo_minibatch_size,
            "peak_rss_mb": R.peak_rss_mb(), "backend": jax.default_backend()}


def _run_worker(spec: dict, timeout: float) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--_worker", json.dumps(spec)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout)[-3000:]
        return {**spec, "error": f"worker failed (rc {proc.returncode}):\n{tail}"}
    out = json.loads(lines[-1])
    out["process_wall_s"] = wall
    return out


# ------------------------------------------------------------------------------------------
# driver
# ------------------------------------------------------------------------------------------
def _load(v):
    return "?" if v is None else "/".join(f"{x:.1f}" for x in v)


def _label(r: dict) -> str:
    """The method column: the method, with its envs per seed and planner slots when not 1/0."""
    extra = [f"{r['num_envs']} envs"] if r.get("num_envs", 1) > 1 else []
    extra += [f"{r['planner_slots']} slots"] if r.get("planner_slots") else []
    return r["method"] + (f" ({', '.join(extra)})" if extra else "")


def _fmt(v, f="{:.0f}"):
    return "-" if v is None else f.format(v)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="double-gates-point")
    parser.add_argument("--methods", default="td3,mps,dmps")
    parser.add_argument("--steps", type=int, default=3000,
                        help="timed env steps per seed after warm-up (rounded to chunks)")
    parser.add_argument("--warmup", type=int, default=1000,
                        help="warm-up steps (short for the benchmark; the paper uses 25,000)")
    parser.add_argument("--chunk", type=int, default=1000, help="chunk_steps (multiple of 250)")
    parser.add_argument("--seeds", type=int, default=1,
                        help="also run every method with this many seeds (batched)")
    parser.add_argument("--seed-mode", default=None, choices=("vmap", "map", "both"),
                        help="TrainConfig.seed_mode for the multi-seed runs (default: the "
                             "config's choice)")
    parser.add_argument("--planner-slots", type=int, default=0,
                        help="planner slots for dmps around an on-policy learner (64 envs per "
                             "seed): plan only for the first K triggered envs (0: no slots)")
    parser.add_argument("--no-bound", action="store_true",
                        help="skip the TD3-updates bound and its FLOP rate")
    parser.add_argument("--rounds", type=int, default=1,
                        help="repeat the whole set of measurements, interleaved, and keep the "
                             "best of each (damps the noise of a shared machine)")
    parser.add_argument("--timeout", type=float, default=1800, help="per worker, seconds")
    parser.add_argument("--json", default=None, help="also write all numbers here")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TrainConfig override for every method (ppo_*/cpo_* fields only "
                             "for the on-policy learners), e.g. --set ppo_minibatch_size=2048")
    parser.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args._worker:
        spec = json.loads(args._worker)
        kind = spec.pop("kind")
        out = {"train": worker_train, "bound": worker_bound,
               "onpolicy_bound": worker_onpolicy_bound}[kind](**spec)
        print(json.dumps(out))
        return 0

    from dmps_jax.envs.registry import canonical_name, make
    from dmps_jax.train import results as R
    from dmps_jax.train.config import resolve_method

    env_name = canonical_name(args.env)
    extra = {}
    for item in args.set:
        k, sep, v = item.partition("=")
        if not sep:
            parser.error(f"--set {item!r}: expected FIELD=VALUE")
        extra[k.strip()] = json.loads(v) if v.strip()[:1] in "-0123456789[{tn" else v
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:          # validate before spawning anything
        bench_config(env_name, m, args.steps, args.warmup, args.chunk, None, args.planner_slots,
                     extra)
    env, _ = make(env_name)
    from dmps_jax.train.registry import is_on_policy
    #: the on-policy learners in --methods, each timed alone once (their update-bound row)
    onpolicy_plain = sorted({resolve_method(m)[0] for m in methods
                             if is_on_policy(resolve_method(m)[0])})
    seed_counts = [1] if args.seeds <= 1 else [1, args.seeds]
    modes = [None] if args.seed_mode in (None,) else (
        ["vmap", "map"] if args.seed_mode == "both" else [args.seed_mode])

    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    runs: dict[tuple, list] = {}
    order: list[tuple] = []
    for rnd in range(max(1, args.rounds)):
        for S in seed_counts:
            for mode in (modes if S > 1 else [None]):
                if not args.no_bound:
                    key = ("bound", S, mode)
                    b = _run_worker({"kind": "bound", "obs_dim": env.obs_dim,
                                     "action_dim": env.action_dim, "seeds": S, "mode": mode},
                                    args.timeout)
                    runs.setdefault(key, []).append(b)
                    order.append(key) if key not in order else None
                    print(f"# round {rnd} bound S={S} mode={b.get('seed_mode', mode)}: "
                          f"{_fmt(b.get('updates_per_s'))} updates/s", file=sys.stderr)
                    for lm in (onpolicy_plain if S == 1 else []):
                        key = ("onpolicy_bound", lm)
                        b = _run_worker({"kind": "onpolicy_bound", "env": env_name,
                                         "method": f"{lm}+none", "extra": extra}, args.timeout)
                        runs.setdefault(key, []).append(b)
                        order.append(key) if key not in order else None
                        print(f"# round {rnd} {lm} update alone: "
                              f"{_fmt(b.get('env_steps_per_s_bound'))} env-steps/s bound",
                              file=sys.stderr)
                for m in methods:
                    key = (m, S, mode)
                    r = _run_worker({"kind": "train", "env": env_name, "method": m, "seeds": S,
                                     "steps": args.steps, "warmup": args.warmup,
                                     "chunk": args.chunk, "seed_mode": mode,
                                     "planner_slots": args.planner_slots, "extra": extra},
                                    args.timeout)
                    runs.setdefault(key, []).append(r)
                    order.append(key) if key not in order else None
                    print(f"# round {rnd} {m} S={S} mode={r.get('seed_mode', mode)}: "
                          f"{_fmt(r.get('env_steps_per_s'))} env-steps/s"
                          + (f"  ERROR {r['error'][:200]}" if "error" in r else ""),
                          file=sys.stderr)
    load_end = os.getloadavg() if hasattr(os, "getloadavg") else None

    def best(results, rate_key):
        ok = [r for r in results if "error" not in r]
        if not ok:
            return results[-1]
        out = dict(max(ok, key=lambda r: r[rate_key]))
        out["all_rates"] = [r[rate_key] for r in ok]
        return out

    rows = [best(runs[k], "env_steps_per_s") for k in order
            if k[0] not in ("bound", "onpolicy_bound")]
    op_bounds = [best(runs[k], "env_steps_per_s_bound") for k in order
                 if k[0] == "onpolicy_bound"]
    bounds = [best(runs[k], "updates_per_s") for k in order if k[0] == "bound"]

    prov = R.provenance()
    print(f"\n### bench_train: {env_name}, paper profile (td3 family: 256-256, batch 256, 250 "
          f"updates every 250 steps, warm-up shortened to {args.warmup} steps; on-policy: 64-64, "
          f"64 envs per seed, 128-step rollouts)\n")
    print(f"machine: {prov['cpu_model']} ({prov['cpu_usable']} usable CPUs), backend "
          f"{prov['backend']} {prov['devices']}, jax {prov['packages']['jax']}, git "
          f"{(prov['git']['commit'] or '?')[:10]}{' (dirty)' if prov['git']['dirty'] else ''}; "
          f"load average {_load(load_start)} at start, {_load(load_end)} at end; best of "
          f"{max(1, args.rounds)} interleaved round(s)\n")
    print("| method | seeds | seed mode | env-steps/s (all seeds) | per seed | vs td3 | "
          "compile s | final chunk w/ eval s | triggers/1k steps | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['method']} | {r['seeds']} | {r.get('seed_mode') or '-'} | error | | | | "
                  "| | |")
            continue
        base = next((x for x in rows if x["method"] == "td3" and x["seeds"] == r["seeds"]
                     and x.get("seed_mode") == r.get("seed_mode") and "error" not in x), None)
        ratio = r["env_steps_per_s"] / base["env_steps_per_s"] if base else None
        print(f"| {_label(r)} | {r['seeds']} | {r.get('seed_mode') or '-'} | "
              f"{_fmt(r['env_steps_per_s'])} | {_fmt(r['env_steps_per_s_per_seed'])} | "
              f"{_fmt(ratio, '{:.2f}')} | {_fmt(r['compile_s'], '{:.1f}')}"
              f"{'' if r['compile_is_aot'] else '*'} | {_fmt(r['final_eval_chunk_s'], '{:.2f}')} | "
              f"{_fmt(r['train_triggers_per_1k_steps'], '{:.1f}')} | "
              f"{_fmt(r['peak_rss_mb'])} |")
    for b in bounds:
        if "error" in b:
            print(f"| td3 updates alone (bound) | {b['seeds']} | | error | | | | | | |")
            continue
        print(f"| td3 updates alone (bound) | {b['seeds']} | {b.get('seed_mode') or '-'} | "
              f"{_fmt(b['updates_per_s'])} "
              f"updates/s | {_fmt(b['updates_per_s_per_seed'])} | | "
              f"{_fmt(b['compile_s'], '{:.1f}')} | | | {_fmt(b['peak_rss_mb'])} |")
    print("\nvs td3: env-steps/s ratio to td3 at the same seed count, measured in this run. "
          "compile: ahead-of-time compile of run_chunk (* = first warm-up chunk incl. compile). "
          "The bound is the updates/s of the 256-256 TD3 update alone; one update per env step "
          "per seed makes it the ceiling of td3's env-steps/s. On-policy rows: the paper "
          "profile's 64-64 nets and 64 envs per seed, one 128-step rollout per update, chunks of "
          "whole rollouts; env-steps count every env.")
    for b in op_bounds:
        if "error" in b:
            print(f"\n{b['method']}: error")
            continue
        print(f"\n{b['method']}: one update on a {b['rollout_steps']}-step x {b['num_envs']}-env "
              f"rollout ({'-'.join(map(str, b['hidden']))} nets, update_epochs "
              f"{b['ppo_update_epochs'] or 'default'}, minibatch "
              f"{b['ppo_minibatch_size'] or 'default'}) takes "
              f"{b['update_s_median'] * 1e3:.0f} ms (median of 8, compile "
              f"{b['compile_s']:.1f} s), so at most {_fmt(b['env_steps_per_s_bound'])} env-steps/s "
              f"per seed for this learner whatever the env costs (one update per rollout).")
    shielded = []
    for r in rows:
        if "error" in r or resolve_method(r["method"])[1] == "none":
            continue
        learner = resolve_method(r["method"])[0]
        base = next((x for x in rows if "error" not in x and x["seeds"] == r["seeds"]
                     and x.get("seed_mode") == r.get("seed_mode")
                     and resolve_method(x["method"]) == (learner, "none")), None)
        if base is not None:
            shielded.append(f"{_label(r)} / {base['method']}: "
                            f"{r['env_steps_per_s'] / base['env_steps_per_s']:.2f}"
                            + (f" ({r['seeds']} seeds)" if r["seeds"] > 1 else ""))
    if shielded:
        print("\nshielded / unshielded env-steps/s, same learner, this run: "
              + "; ".join(shielded) + ".")
    flop_rows = [b for b in bounds if "error" not in b]
    if flop_rows:
        print("\n| TD3 update scan (250 updates) | seeds | seed mode | XLA FLOPs per update "
              "(mean) | achieved GFLOP/s | matmul GFLOP/s: " + " / ".join(
                  m["shape"] for m in flop_rows[0]["matmul"]) + " | achieved / best matmul |")
        print("|---|---|---|---|---|---|---|")
        for b in flop_rows:
            peak = max(m["flops_per_s"] for m in b["matmul"])
            fa, fc = b["flops_update_actor_step"] / 1e6, b["flops_update_critic_only"] / 1e6
            print(f"| td3 updates alone (bound) | {b['seeds']} | {b.get('seed_mode') or '-'} | "
                  f"{fa:.0f}M / {fc:.0f}M ({0.5 * (fa + fc):.0f}M) | "
                  f"{b['achieved_flops_per_s'] / 1e9:.1f} | "
                  + " / ".join(f"{m['flops_per_s'] / 1e9:.1f}" for m in b["matmul"])
                  + f" | {b['achieved_flops_per_s'] / peak:.0%} |")
        once = all(b["loop_body_counted_once"] for b in flop_rows)
        print("\nFLOPs per update: XLA's cost analysis of one update compiled without a loop, "
              "with / without the actor step (policy delay 2: the mean is the per-update cost). "
              "Achieved = seeds x 250 x mean FLOPs / best time of one 250-update call. "
              + ("XLA counted the scan's body once (its own count: "
                 + ", ".join(f"{b['flops_scan_xla'] / 1e6:.0f}M" for b in flop_rows)
                 + "), hence the multiplication by the trip count. " if once else
                 "XLA's count of the scan was used as is (it counted the trip count). ")
              + "matmul: jitted float32, best of 10, 2mnk FLOPs per product, measured in the "
              "same process right after the updates. Goal: achieved >= 50% of the best matmul "
              "rate.")
    for r in rows + bounds + op_bounds:
        if "error" in r:
            print(f"\nERROR {r.get('method') or r.get('kind')} S={r.get('seeds')}:\n{r['error']}")
    if args.json:
        R.write_json(args.json, {"rows": rows, "bounds": bounds, "onpolicy_bounds": op_bounds,
                                 "provenance": prov,
                                 "args": vars(args), "load_average_start": load_start,
                                 "load_average_end": load_end})
        print(f"\nwrote {args.json}")
    return 0 if all("error" not in r for r in rows + bounds + op_bounds) else 1


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
