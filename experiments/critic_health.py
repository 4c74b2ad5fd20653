"""``python -m experiments.critic_health RUN [RUN ...]``: each run's critic values against its
bound (`dmps_jax.train.health.critic_bound`: the run's configured ``critic_bound``, else the
task's largest return): the bound, how many chunks exceed it, the first and the largest. Reads ``config.json`` and ``metrics/train.jsonl`` (rows checked against their
checksums: a damaged row stops it with one line naming the file and line, exit 1); writes
nothing."""
from __future__ import annotations

import sys
from pathlib import Path


def check(run: Path) -> dict:
    """``{"run", "env"}`` and `dmps_jax.train.health.critic_health`'s record of the run (its
    ``bound`` None where there is none)."""
    from dmps_jax.train.health import critic_health
    from dmps_jax.train.results import read_jsonl
    from dmps_jax.train.runner import config_from_run
    config = config_from_run(run)
    health = critic_health(config, read_jsonl(run / "metrics" / "train.jsonl"))
    return dict(run=str(run), env=config.env, **(health or {"bound": None}))


def main(argv=None) -> int:
    from dmps_jax.train.results import MetricsError
    from experiments.cli import ArgumentParser
    p = ArgumentParser(module="experiments.critic_health", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    args = p.parse_args(argv)
    for run in args.runs:
        try:
            r = check(run)
        except (OSError, ValueError, MetricsError) as e:
            print(f"error: {run}: {e}", file=sys.stderr)
            return 1
        if r["bound"] is None:
            print(f"{r['run']}: {r['env']}: no critic bound (not a TD3-family run, or no return "
                  "bound derived for this task and none configured)")
            continue
        line = (f"{r['run']}: {r['env']}: bound {r['bound']:.2f} ({r['source']}); "
                f"{r['chunks_over']} of "
                f"{r['chunks']} chunk rows above it")
        if r["first"]:
            f, m = r["first"], r["largest"]
            line += (f"; first at step {f['step']} (seed {f['seed']}, {f['name']} {f['value']:.4g}),"
                     f" largest {m['value']:.4g} at step {m['step']} (seed {m['seed']})")
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
