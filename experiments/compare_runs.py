"""Final numbers of several finished runs side by side, one row per run folder, with the config
fields in which they differ (e.g. the same benchmark and method trained with and without a
disturbance, which `experiments.report` keeps apart: it holds one run per benchmark and method).

    python -m experiments.compare_runs RUN [RUN ...] [--out FILE.md]

Each row: the run folder's name, the differing config fields, and the mean +- std over seeds
of the final evaluation's return and triggers per episode, the unsafe steps of all training
and evaluation steps, the training steps whose fallback was not certified, and the wall time.
A run that has not completed is listed as such, never with numbers. ``--last K``: return and
triggers are each seed's mean over its last K evaluations instead (`experiments.report`'s
``--last``), for runs of one or few seeds whose final evaluation is one noisy draw.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Sequence


def load(run_dir: Path, last: int = 1) -> dict:
    """A run folder's config and summary (``last`` > 1: return and triggers per episode
    averaged over each seed's last ``last`` evaluations, `experiments.report.last_evaluations`)."""
    import numpy as np

    from dmps_jax.train import results as R
    from dmps_jax.train import runner
    from experiments.report import WINDOWED, last_evaluations

    config = runner.config_from_run(run_dir)
    path = run_dir / runner.SUMMARY_JSON
    summary = R.read_json(path) if path.exists() else {}
    if last > 1 and summary.get("completed"):
        per_seed = last_evaluations(summary["per_seed"], R.read_jsonl(run_dir / R.EVAL_FILE),
                                    last, run_dir)
        summary = {**summary, "per_seed": per_seed,
                   "mean": {**summary["mean"], **{k: float(np.mean([r[k] for r in per_seed]))
                                                  for k in WINDOWED}},
                   "std": {**summary["std"], **{k: float(np.std([r[k] for r in per_seed]))
                                                for k in WINDOWED}}}
    return {"run": run_dir.name, "config": dataclasses.asdict(config), "summary": summary}


def _pm(summary: dict, key: str, fmt: str = "{:.2f}") -> str:
    return f"{fmt.format(summary['mean'][key])} +- {fmt.format(summary['std'][key])}"


def markdown(rows: list[dict], last: int = 1) -> str:
    fields = sorted(k for k in rows[0]["config"]
                    if len({repr(r["config"][k]) for r in rows}) > 1 and k != "run_dir")
    window = f" (last {last} evals)" if last > 1 else ""
    head = (["run", *fields, f"return / ep{window}", f"triggers / ep{window}",
             "unsafe steps (train + eval)",
             "uncertified fallback (train)", "wall time s"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        s, cfg = r["summary"], r["config"]
        vals = [r["run"], *(str(cfg[f]) for f in fields)]
        if not s.get("completed"):
            vals += ["not completed"] + [""] * 4
        else:
            unsafe = sum(p["train_unsafe_total"] + p["eval_unsafe_total"] for p in s["per_seed"])
            vals += [_pm(s, "return_mean"), _pm(s, "triggers_per_episode"), str(int(unsafe)),
                     str(int(sum(p["train_fallback_uncertified_total"] for p in s["per_seed"]))),
                     f"{s['wall_time_s']:.0f}"]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from experiments.cli import ArgumentParser
    p = ArgumentParser(module="experiments.compare_runs", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="RUN")
    p.add_argument("--out", default=None, help="also write the table here")
    p.add_argument("--last", type=int, default=1, metavar="K",
                   help="return and triggers: each seed's mean over its last K evaluations "
                        "(default 1: the final evaluation)")
    a = p.parse_args(argv)
    if a.last < 1:
        p.exit(2, f"error: --last {a.last}: must be at least 1\n")
    try:
        rows = [load(Path(r), a.last) for r in a.runs]
    except (FileNotFoundError, ValueError) as e:
        p.exit(2, f"error: {e}\n")
    text = markdown(rows, a.last)
    print(text, end="")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
