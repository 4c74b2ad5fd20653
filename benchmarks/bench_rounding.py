"""What one float32 rounding per operation costs: training throughput with XLA's CPU code capped
below FMA (`dmps_jax.rounding`, the default) against FMA contraction allowed
(``DMPS_JAX_ALLOW_FMA=1``), measured in the same run.

    python benchmarks/bench_rounding.py [--env double-gates+-point] [--methods td3,dmps]
                                        [--steps 3000] [--warmup 1000] [--chunk 1000]
                                        [--rounds 2]

Each (method, rounding) runs `bench_train`'s training worker in its own subprocess (the paper
profile: 256-256 nets, batch 256, 250 updates every 250 env steps; warm-up shortened to
``--warmup`` steps so that the timed steps do the real updates), the two roundings interleaved,
``--rounds`` times; the best env-steps/s of each is kept. Prints a markdown table with the ratio
of the default to FMA allowed, the worker's own ``fma_contraction`` probe (so a row whose flag
did not take effect shows), and the provenance.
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

MODES = {"one rounding (default)": "0", "FMA allowed": "1"}


def _worker(spec: dict, allow_fma: str, timeout: float) -> dict:
    code = ("import json, sys; import dmps_jax; dmps_jax.configure_cpu_rounding(); "
            "from dmps_jax.rounding import fma_contraction; "
            "sys.path.insert(0, 'benchmarks'); import bench_train; "
            "spec = json.loads(sys.argv[1]); spec.pop('kind'); "
            "out = bench_train.worker_train(**spec); out['fma_contraction'] = fma_contraction(); "
            "print(json.dumps(out))")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["DMPS_JAX_ALLOW_FMA"] = allow_fma
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"error": (proc.stderr or proc.stdout)[-2000:]}
    out = json.loads(lines[-1])
    out["process_wall_s"] = time.perf_counter() - t0
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="double-gates+-point")
    parser.add_argument("--methods", default="td3,dmps")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--chunk", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=1800)
    args = parser.parse_args(argv)

    from dmps_jax.train import results as R

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    best: dict[tuple, dict] = {}
    load_start = os.getloadavg()
    for rnd in range(max(1, args.rounds)):
        for m in methods:
            for mode, allow in MODES.items():
                spec = {"kind": "train", "env": args.env, "method": m, "seeds": 1,
                        "steps": args.steps, "warmup": args.warmup, "chunk": args.chunk,
                        "seed_mode": None, "planner_slots": 0, "extra": {}}
                r = _worker(spec, allow, args.timeout)
                if "error" in r:
                    print(f"# round {rnd} {m} {mode}: ERROR {r['error'][-500:]}", file=sys.stderr)
                    best.setdefault((m, mode), r)
                    continue
                print(f"# round {rnd} {m} {mode}: {r['env_steps_per_s']:.0f} env-steps/s",
                      file=sys.stderr)
                old = best.get((m, mode))
                if old is None or "error" in old or r["env_steps_per_s"] > old["env_steps_per_s"]:
                    best[(m, mode)] = r
    load_end = os.getloadavg()
    prov = R.provenance()
    print(f"\n### bench_rounding: {args.env}, paper profile, {args.steps} timed steps after a "
          f"{args.warmup}-step warm-up, best of {args.rounds} interleaved round(s)\n")
    print(f"machine: {prov['cpu_model']} ({prov['cpu_usable']} usable CPUs), backend "
          f"{prov['backend']}, jax {prov['packages']['jax']}, git "
          f"{(prov['git']['commit'] or '?')[:10]}{' (dirty)' if prov['git']['dirty'] else ''}; "
          f"load average {'/'.join(f'{x:.1f}' for x in load_start)} at start, "
          f"{'/'.join(f'{x:.1f}' for x in load_end)} at end\n")
    print("| method | rounding | fma_contraction (probe) | env-steps/s | vs FMA allowed | "
          "compile s |")
    print("|---|---|---|---|---|---|")
    for m in methods:
        base = best.get((m, "FMA allowed"), {})
        for mode in MODES:
            r = best[(m, mode)]
            if "error" in r:
                print(f"| {m} | {mode} | - | error | - | - |")
                continue
            ratio = (r["env_steps_per_s"] / base["env_steps_per_s"]
                     if "env_steps_per_s" in base else None)
            print(f"| {m} | {mode} | {r['fma_contraction']} | {r['env_steps_per_s']:.0f} | "
                  f"{'-' if ratio is None else f'{ratio:.2f}'} | {r['compile_s']:.1f} |")
    return 0


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
