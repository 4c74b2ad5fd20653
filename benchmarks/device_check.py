"""The GPU check: training, planner and on-policy throughput on the GPU beside the CPU, one run.

    bash benchmarks/device_check.sh            # on a machine with a GPU: under 8 minutes
    bash benchmarks/device_check.sh --quick    # smoke sizes (what CI / a CPU machine runs)
    python benchmarks/device_check.py [--quick] [--budget 440] [--out benchmarks/results/gpu.md]

Figures (each in its own subprocess with ``JAX_PLATFORMS=cuda`` for the GPU, ``cpu`` for the
CPU, so both come from the same run of this script; the GPU parts go first):

- ``train``: TD3, MPS and DMPS env-steps/s at the paper profile (256-256 nets, batch 256, 250
  updates every 250 env steps, buffer 1e6, the paper's planner) with 5 seeds batched on one
  device (``seed_mode``: the config's default, vmap on a GPU, map on the CPU), double-gates
  (point), a short warm-up so the timed steps update (`bench_train.worker_train`: compiled
  ahead of time, median chunk time, evaluation outside the timed chunks). The rate counts the
  env steps of all 5 seeds.
- ``planner``: the default `ShootingPlanner` (horizon 5, 2 CEM iterations) with 1,024, 4,096
  and 16,384 candidates per iteration, 256-256 actor and critic with random weights, from a
  mid-episode state of double-gates (point) (`bench_planners`): median ms per call and checked
  candidate look-ahead states per ms.
- ``ppo``: PPO-Lag (no shield) with 4,096 envs on one seed, 64-64 nets, rollouts of the paper's
  on-policy length, 10 epochs of 4 minibatches per update (the per-update sample count grows
  with the envs; the learner's default 40 epochs of 64 samples would be 32,000 minibatch steps
  per update): env-steps/s, updates included.

Without a GPU (``jax.devices("gpu")`` fails in a subprocess) the GPU column says
``not measured`` with the reason and only the CPU figures are written. ``--quick`` shrinks every
size (2 seeds, one 250-step timed chunk, 1,024 candidates, 256 envs) and labels the table as a
smoke run. ``--budget`` (seconds): parts that would start after it are skipped and marked so;
each worker's timeout is the time left. Writes ``--out`` (markdown) after every part, so a run
cut short still leaves what it measured.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

ENV = "double-gates-point"
METHODS = ("td3", "mps", "dmps")


# ------------------------------------------------------------------------------------------
# workers (one subprocess each; print one JSON line)
# ------------------------------------------------------------------------------------------
def _device() -> dict:
    import jax
    d = jax.devices()[0]
    return {"backend": jax.default_backend(), "device_kind": d.device_kind,
            "devices": len(jax.devices())}


def worker_probe() -> dict:
    """The GPUs jax sees (run without ``JAX_PLATFORMS``, so jax picks what it has); a
    one-line ``error`` when there is none."""
    import jax
    try:
        gpus = jax.devices("gpu")
    except RuntimeError as e:
        return {"error": str(e).splitlines()[0][:300]}
    return {"gpus": len(gpus), "device_kind": gpus[0].device_kind}


def worker_train(method: str, seeds: int, steps: int, warmup: int, chunk: int) -> dict:
    import bench_train
    r = bench_train.worker_train(ENV, method, seeds, steps, warmup, chunk, None)
    return {**_device(), "method": method, "seeds": seeds, "seed_mode": r["seed_mode"],
            "timed_steps": r["timed_steps"], "compile_s": r["compile_s"],
            "chunk_s_median": r["chunk_s_median"], "env_steps_per_s": r["env_steps_per_s"],
            "env_steps_per_s_per_seed": r["env_steps_per_s_per_seed"],
            "peak_rss_mb": r["peak_rss_mb"]}


def worker_planner(candidates: list[int], calls: int) -> dict:
    import dataclasses

    import jax

    import bench_planners as BP
    from dmps_jax.envs import make
    from dmps_jax.shield.planners.shooting import ShootingPlanner

    env, params = make(ENV)
    key = jax.random.PRNGKey(0)
    state = BP.mid_episode_state(env, params, key)
    q_fn, pi_fn = BP.make_nets(env, jax.random.PRNGKey(1))
    rows = []
    for n in candidates:
        planner = dataclasses.replace(ShootingPlanner(), num_candidates=int(n))
        fn = jax.jit(lambda p, s, q, pi, k, planner=planner: planner.plan(env, p, s, q, pi, k))
        ms = BP.time_calls(fn, (params, state, q_fn, pi_fn, key), calls)
        _, info = fn(params, state, q_fn, pi_fn, key)
        states = int(info.num_candidates)
        rows.append({"candidates": int(n), "ms_per_call": ms, "states_per_call": states,
                     "states_per_ms": states / ms})
    return {**_device(), "calls": calls, "rows": rows}


def worker_ppo(num_envs: int, chunks: int) -> dict:
    import bench_train
    from dmps_jax.train.config import profile_defaults
    rollout = profile_defaults(ENV, "ppo-lag", "paper")["update_every"]
    samples = num_envs * rollout
    extra = {"num_envs": num_envs, "ppo_update_epochs": 10,
             "ppo_minibatch_size": samples // 4}
    r = bench_train.worker_train(ENV, "ppo-lag", 1, chunks * rollout, 0, rollout, None,
                                 extra=extra)
    return {**_device(), "num_envs": num_envs, "rollout": rollout, "samples_per_update": samples,
            "minibatch_size": samples // 4, "epochs": 10, "compile_s": r["compile_s"],
            "chunk_s_median": r["chunk_s_median"], "env_steps_per_s": r["env_steps_per_s"]}


WORKERS = {"probe": worker_probe, "train": worker_train, "planner": worker_planner,
           "ppo": worker_ppo}


def _run_worker(kind: str, spec: dict, platform_: str, timeout: float) -> dict:
    env = dict(os.environ, JAX_PLATFORMS=platform_)
    if not platform_:
        env.pop("JAX_PLATFORMS")
    cmd = [sys.executable, os.path.abspath(__file__), "--_worker",
           json.dumps({"kind": kind, **spec})]
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, env=env, capture_output=True, text=True,
                           timeout=max(1.0, timeout))
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    wall = time.monotonic() - t0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        err = (p.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"exit {p.returncode}: {err[:300]}", "wall_s": wall}
    out = json.loads(lines[-1])
    out["wall_s"] = wall
    return out


# ------------------------------------------------------------------------------------------
# the plan, the table
# ------------------------------------------------------------------------------------------
def plan(quick: bool, platform_: str) -> list[tuple[str, str, dict]]:
    """``[(figure id, worker kind, spec)]`` for one platform, in run order."""
    gpu = platform_ == "cuda"
    if quick:
        train = dict(seeds=2, steps=250, warmup=250, chunk=250)
        planner = dict(candidates=[1024], calls=3)
        ppo = dict(num_envs=256, chunks=1)
    else:
        train = (dict(seeds=5, steps=2000, warmup=1000, chunk=1000) if gpu
                 else dict(seeds=5, steps=250, warmup=250, chunk=250))
        planner = dict(candidates=[1024, 4096, 16384], calls=20 if gpu else 3)
        ppo = dict(num_envs=4096, chunks=2 if gpu else 1)
    out = [(f"train:{m}", "train", dict(method=m, **train)) for m in METHODS]
    out.append(("planner", "planner", planner))
    out.append(("ppo", "ppo", ppo))
    return out


def _f(v, fmt="{:,.0f}"):
    return "-" if v is None else fmt.format(v)


def _cell(r: dict | None, key: str, fmt="{:,.0f}") -> str:
    if r is None:
        return "not measured"
    if "error" in r:
        return f"not measured ({r['error']})"
    return _f(r.get(key), fmt)


def _ratio(g, c, key):
    try:
        return f"{g[key] / c[key]:.1f}x"
    except (TypeError, KeyError, ZeroDivisionError):
        return "-"


def render(results: dict, meta: dict) -> str:
    g, c = results.get("cuda", {}), results.get("cpu", {})
    gpu_name = meta.get("gpu") or "GPU"
    lines = [
        "# GPU check (`benchmarks/device_check.sh`)",
        "",
        f"Command: `{meta['command']}`, {meta['date']}. Mode: "
        + ("**smoke run (`--quick`): reduced sizes, not the figures the check is for**"
           if meta["quick"] else "full sizes") + ".",
        "",
        f"- CPU: {meta['cpu']}, {meta['cpu_count']} cores, load average at start "
        f"{meta['load_start']}, jax {meta['jax']}.",
        "- GPU: " + (f"{gpu_name} ({meta['gpu_count']} visible)." if meta.get("gpu") else
                     f"**none: GPU figures not measured** ({meta['gpu_reason']})."),
        "",
        "Every figure is one measurement in this run (GPU and CPU in separate subprocesses of",
        "the same script); the sizes are in each row. `-`: the part did not run.",
        "",
        "| figure | sizes | GPU | CPU | GPU / CPU |",
        "|---|---|---|---|---|",
    ]
    cpu_plan = {fid: spec for fid, _, spec in plan(meta["quick"], "cpu")}
    gpu_plan = {fid: spec for fid, _, spec in plan(meta["quick"], "cuda")}
    for m in METHODS:
        fid = f"train:{m}"
        gr, cr = g.get(fid), c.get(fid)
        gs, cs = gpu_plan[fid], cpu_plan[fid]
        sizes = (f"paper profile, {cs['seeds']} seeds, timed steps GPU {gs['steps']:,} / CPU "
                 f"{cs['steps']:,}, warm-up {gs['warmup']:,} / {cs['warmup']:,}")
        lines.append(f"| {m} env-steps/s (all seeds) | {sizes} | {_cell(gr, 'env_steps_per_s')}"
                     f" | {_cell(cr, 'env_steps_per_s')} | {_ratio(gr, cr, 'env_steps_per_s')} |")
    gp, cp = g.get("planner"), c.get("planner")
    def row(r, n):
        if r is None or "error" in r:
            return r
        return next((x for x in r["rows"] if x["candidates"] == n), None)

    for n in cpu_plan["planner"]["candidates"]:
        grow, crow = row(gp, n), row(cp, n)
        gcell, ccell = _cell(grow, "states_per_ms"), _cell(crow, "states_per_ms")
        grow = None if grow is None or "error" in grow else grow
        crow = None if crow is None or "error" in crow else crow
        ms = (f" ({_f(grow and grow['ms_per_call'], '{:.2f}')} / "
              f"{_f(crow and crow['ms_per_call'], '{:.2f}')} ms per call)")
        lines.append(f"| planner states/ms, {n:,} candidates{ms} | horizon 5, 2 iterations, "
                     f"256-256 nets | {gcell} | {ccell} | {_ratio(grow, crow, 'states_per_ms')} |")
    gr, cr = g.get("ppo"), c.get("ppo")
    n = cpu_plan["ppo"]["num_envs"]
    lines.append(f"| PPO-Lag env-steps/s, {n:,} envs | 1 seed, 64-64, 10 epochs x 4 minibatches"
                 f" | {_cell(gr, 'env_steps_per_s')} | {_cell(cr, 'env_steps_per_s')} | "
                 f"{_ratio(gr, cr, 'env_steps_per_s')} |")
    lines += ["", "Compile times and wall times per part (s):", ""]
    for plat, res in (("GPU", g), ("CPU", c)):
        for fid, r in res.items():
            lines.append(f"- {plat} {fid}: compile {_f(r.get('compile_s'), '{:.1f}')}, "
                         f"part wall {_f(r.get('wall_s'), '{:.1f}')}"
                         + (f", error: {r['error']}" if "error" in r else ""))
    lines += ["", f"Total wall time {meta.get('total_s', 0):.0f} s (budget {meta['budget']} s).",
              ""]
    return "\n".join(lines)


def _cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke sizes")
    ap.add_argument("--budget", type=float, default=440.0,
                    help="seconds; parts that would start later are skipped")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "gpu.md"))
    ap.add_argument("--_worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._worker:
        from dmps_jax import configure_cpu_rounding
        configure_cpu_rounding()
        spec = json.loads(args._worker)
        print(json.dumps(WORKERS[spec.pop("kind")](**spec)))
        return 0

    t0 = time.monotonic()
    import importlib.metadata as md
    meta = {"command": " ".join(["python", "benchmarks/device_check.py", *(argv or sys.argv[1:])]),
            "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "quick": args.quick, "budget": args.budget, "cpu": _cpu_model(),
            "cpu_count": os.cpu_count(), "jax": md.version("jax"),
            "load_start": (f"{os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else "?")}
    probe = _run_worker("probe", {}, "", 120)
    if "error" in probe:
        meta["gpu_reason"] = f"jax.devices('gpu') in a subprocess: {probe['error']}"
        print(f"no GPU: {meta['gpu_reason']}; GPU figures are not measured, CPU only",
              file=sys.stderr)
        platforms = ["cpu"]
    else:
        meta.update(gpu=probe["device_kind"], gpu_count=probe["gpus"])
        platforms = ["cuda", "cpu"]
    results: dict[str, dict] = {}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    # figure by figure, the GPU's then the CPU's, so a run cut short keeps whole pairs
    steps = [(plat, fid, kind, spec) for i in range(len(plan(args.quick, "cpu")))
             for plat in platforms for fid, kind, spec in [plan(args.quick, plat)[i]]]
    for plat, fid, kind, spec in steps:
        left = args.budget - (time.monotonic() - t0)
        if left < 20:
            results.setdefault(plat, {})[fid] = {"error": "skipped: time budget spent"}
            continue
        r = _run_worker(kind, spec, plat, left)
        results.setdefault(plat, {})[fid] = r
        print(f"# {plat} {fid}: " + (r["error"] if "error" in r else json.dumps(
            {k: v for k, v in r.items() if k != "rows"}) + (
                " " + json.dumps(r["rows"]) if "rows" in r else "")), file=sys.stderr)
        meta["total_s"] = time.monotonic() - t0
        with open(args.out, "w") as f:
            f.write(render(results, meta))
    meta["total_s"] = time.monotonic() - t0
    text = render(results, meta)
    with open(args.out, "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
