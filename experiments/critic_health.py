"""``python -m experiments.critic_health RUN [RUN ...]``: each run's critic values against the
task's largest return (`dmps_jax.train.health`): the bound, how many chunks exceed it, the first
and the largest. Reads ``config.json`` and ``metrics/train.jsonl``; writes nothing."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def check(run: Path) -> dict:
    from dmps_jax.envs.registry import make
    from dmps_jax.train.health import exceedances, return_bound
    config = json.loads((run / "config.json").read_text())
    env, params = make(config["env"])
    bound = return_bound(env, params)
    rows = [json.loads(line) for line in (run / "metrics" / "train.jsonl").read_text().splitlines()
            if line.strip()]
    over = exceedances(rows, bound)
    return dict(run=str(run), env=config["env"], bound=bound, chunks=len(rows),
                chunks_over=len(over), first=over[0] if over else None,
                largest=max(over, key=lambda r: r["value"]) if over else None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    args = p.parse_args(argv)
    for run in args.runs:
        r = check(run)
        if r["bound"] is None:
            print(f"{r['run']}: {r['env']}: no return bound derived for this task")
            continue
        line = (f"{r['run']}: {r['env']}: bound {r['bound']:.2f}; {r['chunks_over']} of "
                f"{r['chunks']} chunk rows above it")
        if r["first"]:
            f, m = r["first"], r["largest"]
            line += (f"; first at step {f['step']} (seed {f['seed']}, {f['name']} {f['value']:.4g}),"
                     f" largest {m['value']:.4g} at step {m['step']} (seed {m['seed']})")
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
