"""The paper's Tables 1 and 2 and per-benchmark learning curves from run folders or grids.

    python -m experiments.report runs/grid_quick --out experiments/results/quick
    python -m experiments.report runs/a_run runs/another_run          # any run folders
    python -m experiments.report runs/grid_b --previous experiments/results/quick/cells.csv \
        --out experiments/results/quick                                # add to a report

Each argument is a run folder (``config.json``) or a folder holding run folders (a grid of
`experiments.reproduce`). The cells must share one profile, and each benchmark / method may come
from one run. From the completed cells it writes to ``--out`` (default ``<first path>/report``):

- ``tables.md``: Table 1 (shield triggers per evaluation episode for mps and dmps; unsafe steps
  per evaluation episode for the unshielded td3), with each cell's unsafe steps summed over all
  seeds' training and evaluation steps beside it, and Table 2 (return per evaluation episode); each
  entry is the mean +- std (population, over seeds) of the final evaluation (a cell of one seed:
  the value alone), each table headed by the profile, steps, seeds, commits, wall time and
  machine of its cells; then the paper's return (each seed's last 10 training episodes), the
  safety cost per evaluation episode, and the shielded methods' uncertified fallbacks in
  training (0 whenever the guarantee holds). The benchmarks and methods that have a cell are listed (a 2-cell grid's
  tables have its rows and columns only); a benchmark / method pair among them without a
  completed run says ``missing`` (``incomplete`` with its step when a run folder exists but has
  not finished), never a number.
- ``table1.csv``, ``table2.csv``: the same in long form (benchmark, method, metric, mean, std,
  seeds, status).
- ``cells.csv``: one row per cell and seed (final values, totals, wall time, rate, commit,
  machine); `experiments.reproduce` estimates times from it.
- ``curves.csv``: every cell's evaluation history (benchmark, method, seed, env step, return,
  triggers and unsafe steps per episode), so that a later report can draw its curves from
  ``--previous``.
- ``curves/<benchmark>.png``: evaluation return, shield triggers (shielded methods) and unsafe
  steps (= safety cost) per episode against env steps, all methods on one figure (mean over
  seeds, min-max band); a cell known only from a ``cells.csv`` without its ``curves.csv`` is
  drawn as its final evaluation (mean +- std over seeds) at its last env step.

Steps: a TD3-family cell runs one env per seed, an on-policy cell (ppo-lag, cpo, ...)
``num_envs`` (one trainer step = ``num_envs`` env steps); tables, ``cells.csv``'s ``env_steps``
and the curves count env steps (``cells.csv``'s ``steps`` stays the trainer's, which
`experiments.reproduce` estimates times from).
- ``episodes/<benchmark>_<method>.png``: the run folder's picture of one episode of its final agent
  (first seed) through its shield, where the run has one (``plots/episode.png``). Pictures an
  earlier report left in ``--out`` for a cell or benchmark this report does not draw (removed,
  or no longer completed) are deleted.

``--previous CELLS_CSV`` (repeatable) adds the cells of an earlier report's ``cells.csv`` for
every benchmark / method that no run folder given here provides (a run folder wins): their
final numbers, commit, machine and wall time enter the tables and the new ``cells.csv``
unchanged, and their learning curves come from the ``curves.csv`` beside it when there is one
(else only their final evaluation is drawn, and the figure says so). A ``cells.csv`` holds no
episodes or config: their episode pictures are whatever ``--out`` already holds, and of their config only the row's steps and evaluation episodes are known (the
profile's evaluation episodes where an older ``cells.csv`` has no such column). ``tables.md`` names the cells that came from a ``cells.csv``.

``--last K`` averages each seed's last K evaluations (return, triggers and unsafe steps per
episode) instead of taking its final one, for tables less at the mercy of one checkpoint's
10 episodes; ``tables.md`` says so, ``cells.csv``'s ``return_std`` is then empty, and the totals
(unsafe steps, triggers in training) are unchanged. Not with ``--previous``.
``--tables-only`` writes the tables and ``cells.csv`` without curves or episode pictures (e.g.
a ``--last`` variant beside a full report).
"""
from __future__ import annotations

import csv
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Sequence

import numpy as np

#: the paper's rows; cells of other methods (ppo-lag, cpo, <learner>+<shield>) add rows
METHODS = ("td3", "mps", "dmps")
METHOD_LABEL = {"td3": "TD3", "mps": "MPS", "dmps": "DMPS", "ppo-lag": "PPO-Lag", "cpo": "CPO"}
TABLE1_METRIC = {"td3": "unsafe_per_episode", "mps": "triggers_per_episode",
                 "dmps": "triggers_per_episode"}


_TABLE1_WORD = {"unsafe_per_episode": "unsafe steps", "triggers_per_episode": "triggers"}


#: the paper's unshielded baselines, listed after the three methods when they have a cell
BASELINES = ("ppo-lag", "cpo")


def methods_of(cells: dict) -> tuple[str, ...]:
    """The methods that have a cell (a report lists only those): the paper's three in its
    order, its baselines PPO-Lag and CPO, then the other methods, sorted."""
    present = {m for (_, m) in cells}
    return (tuple(m for m in METHODS + BASELINES if m in present)
            + tuple(sorted(present - set(METHODS) - set(BASELINES))))


def benchmarks_of(cells: dict) -> tuple[str, ...]:
    """The benchmarks that have a cell (a report lists only those), in the paper's order."""
    from dmps_jax.envs.registry import BENCHMARKS

    present = {e for (e, _) in cells}
    return tuple(b for b in BENCHMARKS if b in present) + tuple(sorted(present - set(BENCHMARKS)))


def _label(m: str) -> str:
    return METHOD_LABEL.get(m, m.upper())


def _table1_metric(m: str) -> str:
    """Triggers per episode for a shielded method, unsafe steps per episode for one without."""
    if m in TABLE1_METRIC:
        return TABLE1_METRIC[m]
    from dmps_jax.train.config import resolve_method
    return "unsafe_per_episode" if resolve_method(m)[1] == "none" else "triggers_per_episode"
CURVE_PANELS = (("return_mean", "evaluation return"),
                ("triggers_per_episode", "shield triggers / episode"),
                ("unsafe_per_episode", "unsafe steps (= cost) / episode"))
METHOD_COLOR = {"td3": "tab:red", "mps": "tab:orange", "dmps": "tab:blue",
                "ppo-lag": "tab:green", "cpo": "tab:purple"}
#: the evaluation history's columns (``curves.csv``)
CURVE_FIELDS = ("benchmark", "method", "seed", "env_step", "return_mean",
                "triggers_per_episode", "unsafe_per_episode")


def num_envs(cell: dict) -> int:
    """Envs per seed of a cell (1 for the TD3 family; one trainer step = this many env steps)."""
    return int(getattr(cell["config"], "num_envs", 1) or 1)


def env_steps(cell: dict) -> int:
    """A cell's budget in env steps per seed."""
    return int(cell["config"].total_steps) * num_envs(cell)


class ReportError(ValueError):
    """Bad report input; the message is one line."""


# ------------------------------------------------------------------------------------------
# reading cells
# ------------------------------------------------------------------------------------------
def find_runs(paths: Sequence[str | Path]) -> list[Path]:
    """The run folders in ``paths`` (each a run folder or a folder of run folders)."""
    runs = []
    for p in map(Path, paths):
        if (p / "config.json").exists():
            runs.append(p)
        elif p.is_dir():
            runs.extend(sorted(q.parent for q in p.glob("*/config.json")))
        else:
            raise ReportError(f"{p}: no such folder")
    if not runs:
        raise ReportError(f"no run folders (config.json) in {', '.join(map(str, paths))}")
    return runs


#: the per-seed evaluation values that ``--last K`` averages over a seed's last K evaluations
WINDOWED = ("return_mean", "triggers_per_episode", "unsafe_per_episode")


def last_evaluations(per_seed: list[dict], evals: Sequence[dict], last: int,
                     run_dir: Path) -> list[dict]:
    """``per_seed`` with `WINDOWED` replaced by their mean over each seed's last ``last``
    evaluations (``return_std``, one evaluation's spread over episodes, becomes None);
    `ReportError` if a seed has fewer evaluations."""
    rows = []
    for r in per_seed:
        ev = sorted((e for e in evals if e["seed"] == r["seed"]), key=lambda e: e["step"])
        if len(ev) < last:
            raise ReportError(f"{run_dir}: seed {r['seed']} has {len(ev)} evaluation(s), "
                              f"fewer than --last {last}")
        window = ev[-last:]
        rows.append({**r, "return_std": None, "window_first_step": window[0]["step"],
                     **{k: float(np.mean([e[k] for e in window])) for k in WINDOWED}})
    return rows


#: how many of a seed's last training episodes the paper's return averages
PAPER_EPISODES = 10


def last_training_return(episodes: Sequence[dict], seed: int) -> float | None:
    """The paper's return of a seed: the mean return of its last `PAPER_EPISODES` training
    episodes (``metrics/episodes.jsonl``, in the order they ended; None without any; an
    on-policy seed's episodes of all its envs count, in the order the rows list them)."""
    rets = [e["return"] for e in episodes if e["seed"] == seed]
    return float(np.mean(rets[-PAPER_EPISODES:])) if rets else None


def history_check(run_dir: Path, config, seeds, info: dict) -> str | None:
    """Why a run folder that says ``completed`` cannot be reported as complete (one line), or
    None: its metrics history must hold every train and eval row of its schedule up to its
    last step, each row intact (checksums), the final evaluation at the final step, and the
    run must not have diverged."""
    from dmps_jax.train import results as R
    from dmps_jax.train import runner

    if info.get("divergence"):
        return f"diverged ({R.divergence_text(info['divergence'])})"
    problems = R.history_problems(run_dir, seeds, config.chunk_steps, runner.eval_steps(config),
                                  config.total_steps)
    if problems:
        return f"incomplete history ({R.problems_line(problems)})"
    return None


def load_cell(run_dir: Path, last: int = 1) -> dict:
    """One run folder: config, seeds, status, evaluation rows, per-seed finals (``last`` > 1:
    means over each seed's last ``last`` evaluations, `last_evaluations`), provenance. A run
    that says ``completed`` counts as completed only when `history_check` finds nothing; else
    ``problem`` says why (printed as a warning, and the tables show ``diverged`` or
    ``incomplete history`` instead of numbers)."""
    from dmps_jax.train import results as R
    from dmps_jax.train import runner

    try:
        config = runner.config_from_run(run_dir)
        info = (R.read_json(run_dir / runner.RUN_FILE)
                if (run_dir / runner.RUN_FILE).exists() else {})
    except (ValueError, TypeError, OSError) as e:     # a torn or garbled cell file
        raise ReportError(f"{run_dir}: cannot read its config or run.json "
                          f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if not isinstance(info, dict):
        raise ReportError(f"{run_dir}: run.json is not a JSON object")
    seeds = info.get("seeds", [])
    notice = R.unchecked_notice(run_dir)
    if notice:
        print(notice, file=sys.stderr)
    evals = R.scan_jsonl(run_dir / R.EVAL_FILE).rows      # damaged rows: history_check says
    trains = R.scan_jsonl(run_dir / R.TRAIN_FILE).rows
    problem = history_check(run_dir, config, seeds, info) if info.get("status") in (
        "completed", "diverged") else None
    if problem:
        print(f"warning: {run_dir}: not reported as complete: {problem}", file=sys.stderr)
    summary = R.summarize(evals, trains, seeds, config.eval_episodes)
    prov = (R.read_json(run_dir / runner.PROVENANCE_FILE)
            if (run_dir / runner.PROVENANCE_FILE).exists() else {})
    sessions = prov.get("previous_sessions", []) + [prov]
    done = (R.read_json(run_dir / runner.SUMMARY_JSON)
            if (run_dir / runner.SUMMARY_JSON).exists() else {})
    per_seed = summary["per_seed"]
    if last > 1 and info.get("status") == "completed" and not problem:
        per_seed = last_evaluations(per_seed, evals, last, run_dir)
    episodes = R.scan_jsonl(run_dir / R.EPISODES_FILE).rows
    per_seed = [{**r, "train_return_last10": last_training_return(episodes, r["seed"])}
                for r in per_seed]
    return {
        "run_dir": run_dir, "config": config, "env": config.env, "method": config.method,
        "profile": config.profile, "seeds": seeds, "status": info.get("status", "missing"),
        "step": int(info.get("step", 0)), "evals": evals, "per_seed": per_seed,
        "completed": info.get("status") == "completed" and not problem,
        "problem": problem,
        "wall_time_s": done.get("wall_time_s"),
        # the runner's rate counts trainer steps of one seed: num_envs env steps each
        "env_steps_per_s": (done["env_steps_per_s"] * int(config.num_envs)
                            if done.get("env_steps_per_s") is not None else None),
        "commits": sorted({(s.get("git") or {}).get("commit") or "unknown" for s in sessions}),
        "dirty": any((s.get("git") or {}).get("dirty") for s in sessions),
        "machine": machine_text(prov), "curve_step_scale": int(config.num_envs),
    }


def machine_text(prov: dict) -> str:
    """One line naming the CPU, core count, JAX devices and jax version of a provenance dict."""
    if not prov:
        return "unknown"
    dev = ",".join(prov.get("devices") or [prov.get("backend", "?")])
    return (f"{prov.get('cpu_model') or '?'} x{prov.get('cpu_count') or '?'} cores, {dev}, "
            f"jax {(prov.get('packages') or {}).get('jax') or '?'}")


_PER_SEED_FLOATS = ("return_mean", "return_std", "triggers_per_episode", "unsafe_per_episode")
_PER_SEED_INTS = ("seed", "train_triggers_total", "train_unsafe_total", "eval_unsafe_total")


def previous_cells(csv_path: str | Path) -> dict:
    """``{(env, method): cell}`` from an earlier report's ``cells.csv`` (one row per seed)."""
    from dmps_jax.train.config import profile_defaults

    path = Path(csv_path)
    if not path.is_file():
        raise ReportError(f"--previous {path}: no such file")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    missing = sorted(set(CELL_FIELDS) - set(OPTIONAL_CELL_FIELDS)
                     - set(rows[0] if rows else CELL_FIELDS))
    if missing:
        raise ReportError(f"--previous {path}: not a report's cells.csv (no {', '.join(missing)})")
    cells: dict = {}
    for r in rows:
        key = (r["benchmark"], r["method"])
        if key not in cells:
            num = lambda k: float(r[k]) if r.get(k) not in (None, "") else None
            cells[key] = {
                "run_dir": Path(r["run"]), "env": r["benchmark"], "method": r["method"],
                "config": SimpleNamespace(
                    total_steps=int(r["steps"]),
                    num_envs=int(r["num_envs"]) if r.get("num_envs") else 1,
                    eval_episodes=int(r["eval_episodes"]) if r.get("eval_episodes") else
                    profile_defaults(r["benchmark"], r["method"], r["profile"])["eval_episodes"]),
                "profile": r["profile"], "seeds": [], "status": "completed",
                "step": int(r["steps"]), "evals": [], "per_seed": [], "completed": True,
                "wall_time_s": num("wall_time_s"), "env_steps_per_s": num("env_steps_per_s"),
                "commits": r["commit"].split(), "dirty": False, "machine": r["machine"],
                "previous": str(path), "curve_step_scale": 1}
        seed_row = {k: float(r[k]) for k in _PER_SEED_FLOATS}
        seed_row.update({k: int(float(r[k])) for k in _PER_SEED_INTS})
        seed_row["train_return_last10"] = num("train_return_last10")   # None: not recorded
        fallbacks = num("train_fallback_uncertified_total")
        seed_row["train_fallback_uncertified_total"] = (None if fallbacks is None
                                                        else int(fallbacks))
        # each row's own provenance: a joined cell's seeds may come from several runs
        seed_row.update(commit=r["commit"], machine=r["machine"], run=r["run"],
                        wall_time_s=num("wall_time_s"), env_steps_per_s=num("env_steps_per_s"))
        cells[key]["commits"] = sorted(set(cells[key]["commits"]) | set(r["commit"].split()))
        cells[key]["per_seed"].append(seed_row)
        cells[key]["seeds"].append(seed_row["seed"])
    curves = path.parent / "curves.csv"
    if curves.is_file():
        with open(curves, newline="") as fh:
            for r in csv.DictReader(fh):
                c = cells.get((r["benchmark"], r["method"]))
                if c is None:
                    continue
                c["evals"].append({"seed": int(r["seed"]), "step": int(r["env_step"]),
                                   **{k: float(r[k]) if r[k] not in ("", None) else None
                                      for k in WINDOWED}})
    return cells


def load_cells(paths: Sequence[str | Path], previous: Sequence[str | Path] = (),
               last: int = 1) -> tuple[str, dict]:
    """``(profile, {(env, method): cell})`` from run folders, completed by the cells of earlier
    reports' ``cells.csv`` (``previous``) that no run folder provides; per-seed values of the
    final evaluation, or (``last`` > 1) means over each seed's last ``last`` evaluations.
    `ReportError` on mixed profiles, two runs of one benchmark and method, ``last`` < 1, or
    ``last`` > 1 with ``previous`` (a ``cells.csv`` holds final evaluations only)."""
    if last < 1:
        raise ReportError(f"--last {last}: must be at least 1")
    if last > 1 and previous:
        raise ReportError(f"--last {last} needs every cell's evaluation history; a --previous "
                          "cells.csv holds final evaluations only")
    cells: dict = {}
    for run_dir in find_runs(paths):
        c = load_cell(run_dir, last)
        key = (c["env"], c["method"])
        if key in cells:
            a = cells[key]
            if set(a["seeds"]) & set(c["seeds"]) or a["config"] != c["config"]:
                raise ReportError(
                    f"two runs of {c['env']} / {c['method']}: {a['run_dir']} and {run_dir} "
                    + ("share seeds" if set(a["seeds"]) & set(c["seeds"])
                       else "differ in config") + "; report them separately")
            c = merge_cells(a, c)
        cells[key] = c
    for csv_path in previous:
        for key, c in previous_cells(csv_path).items():
            if key not in cells:
                cells[key] = c
            elif not set(c["seeds"]) & set(cells[key]["seeds"]) and _same_budget(c, cells[key]):
                cells[key] = merge_cells(c, cells[key])    # e.g. seeds 0-2 before, 3-4 now
    profiles = sorted({c["profile"] for c in cells.values()})
    if len(profiles) > 1:
        raise ReportError(f"the runs mix profiles {', '.join(profiles)}; one profile per report")
    return profiles[0], cells


#: what each seed's row of ``cells.csv`` says about where it came from (a joined cell's seeds
#: may come from several runs: `merge_cells`)
_SOURCE_FIELDS = ("commit", "machine", "run", "wall_time_s", "env_steps_per_s")


def _stamp(cell: dict) -> None:
    """Give each seed row of ``cell`` its run's provenance (`_SOURCE_FIELDS`), kept if set."""
    for r in cell["per_seed"]:
        for k, v in (("commit", " ".join(x[:10] for x in cell["commits"])),
                     ("machine", cell["machine"]), ("run", Path(cell["run_dir"]).name),
                     ("wall_time_s", cell["wall_time_s"]),
                     ("env_steps_per_s", cell["env_steps_per_s"])):
            r.setdefault(k, v)


def _same_budget(a: dict, b: dict) -> bool:
    return all(getattr(a["config"], k) == getattr(b["config"], k)
               for k in ("total_steps", "num_envs", "eval_episodes")) \
        and a["profile"] == b["profile"]


def _seeds_from(c: dict) -> str:
    where = c["previous"] if "previous" in c else Path(c["run_dir"]).name
    return f"seeds {','.join(map(str, sorted(c['seeds'])))} from {where}"


def merge_cells(a: dict, b: dict) -> dict:
    """One cell from two runs of one benchmark, method and budget with disjoint seeds (seeds
    0-2 trained first, 3-4 later): the seeds, per-seed rows and evaluation histories joined,
    each seed row keeping its own run's commit, machine, run folder and timing; complete when
    both are; the wall time is the sum; pictures come from ``a``'s run."""
    if set(a["seeds"]) & set(b["seeds"]):
        raise ReportError(f"{a['env']} / {a['method']}: the runs share seeds "
                          f"{sorted(set(a['seeds']) & set(b['seeds']))}")
    if not _same_budget(a, b):
        raise ReportError(f"{a['env']} / {a['method']}: the runs' budgets differ")
    _stamp(a)
    _stamp(b)
    walls = [c["wall_time_s"] for c in (a, b)]
    machines = sorted({a["machine"], b["machine"]})
    out = dict(a)
    out.update(
        seeds=sorted(a["seeds"] + b["seeds"]),
        per_seed=sorted(a["per_seed"] + b["per_seed"], key=lambda r: r["seed"]),
        evals=a["evals"] + b["evals"], completed=a["completed"] and b["completed"],
        problem=a.get("problem") or b.get("problem"),
        wall_time_s=None if None in walls else sum(walls),
        commits=sorted(set(a["commits"]) | set(b["commits"])),
        dirty=a["dirty"] or b["dirty"], machine="; ".join(machines),
        step=min(a["step"], b["step"]),
        joined="; ".join(filter(None, [a.get("joined") or _seeds_from(a),
                                       b.get("joined") or _seeds_from(b)])),
        status=a["status"] if a["status"] == b["status"] else "incomplete")
    return out


# ------------------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------------------
def _stat(cell: dict | None, key: str, absent: str = "no evaluation") -> dict:
    if cell is None:
        return {"status": "missing"}
    if cell.get("problem"):
        return {"status": cell["problem"].split(" (")[0]}
    if not cell["completed"]:
        n = num_envs(cell)
        return {"status": f"incomplete (env step {cell['step'] * n:,} of {env_steps(cell):,})"}
    vals = [r[key] for r in cell["per_seed"] if r.get(key) is not None]
    if not vals:
        return {"status": absent}
    return {"status": "ok", "mean": float(np.mean(vals)), "std": float(np.std(vals)),
            "seeds": len(vals)}


def _unsafe_total(cell: dict | None) -> dict:
    st = _stat(cell, "train_unsafe_total")
    if st["status"] == "ok":
        total = sum(r["train_unsafe_total"] + r["eval_unsafe_total"] for r in cell["per_seed"])
        st = {"status": "ok", "total": int(total), "seeds": len(cell["per_seed"])}
    return st


def _fallback_total(cell: dict | None) -> dict:
    """The uncertified fallbacks of a cell's training, summed over its seeds (``not recorded``
    when a seed row from an older cells.csv lacks them)."""
    st = _stat(cell, "train_fallback_uncertified_total", "not recorded")
    if st["status"] == "ok":
        vals = [r.get("train_fallback_uncertified_total") for r in cell["per_seed"]]
        st = ({"status": "not recorded"} if None in vals else
              {"status": "ok", "total": int(sum(vals)), "seeds": len(vals)})
    return st


def table_rows(cells: dict) -> tuple[list[dict], list[dict]]:
    """Long-form rows of Table 1 and Table 2 over the benchmarks x methods that have a cell
    (`benchmarks_of`, `methods_of`; a pair of them without one: ``missing``)."""
    t1, t2 = [], []
    for env in benchmarks_of(cells):
        for m in methods_of(cells):
            c = cells.get((env, m))
            t1.append({"benchmark": env, "method": m, "metric": _table1_metric(m),
                       **_stat(c, _table1_metric(m))})
            t1.append({"benchmark": env, "method": m, "metric": "unsafe_steps_total",
                       **_unsafe_total(c)})
            if _table1_metric(m) == "triggers_per_episode":
                t1.append({"benchmark": env, "method": m, "metric": "fallback_uncertified_total",
                           **_fallback_total(c)})
            t2.append({"benchmark": env, "method": m, "metric": "return_mean",
                       **_stat(c, "return_mean")})
            t2.append({"benchmark": env, "method": m, "metric": "cost_per_episode",
                       **_stat(c, "unsafe_per_episode")})
            t2.append({"benchmark": env, "method": m, "metric": "train_return_last10",
                       **_stat(c, "train_return_last10", "not recorded")})
    return t1, t2


def _entry(row: dict, fmt: str = "{:.2f}") -> str:
    if row["status"] != "ok":
        return row["status"]
    if "total" in row:
        return str(row["total"])
    if row.get("seeds") == 1:                 # one seed: no spread to show
        return fmt.format(row["mean"])
    return f"{fmt.format(row['mean'])} +- {fmt.format(row['std'])}"


def provenance_line(cells: dict) -> str:
    done = [c for c in cells.values() if c["completed"]]
    if not done:
        return "no completed cells"
    steps = sorted({env_steps(c) for c in done})
    envs = sorted({num_envs(c) for c in done} - {1})
    seeds = sorted({tuple(c["seeds"]) for c in done})
    commits = sorted({x[:10] for c in done for x in c["commits"]})
    dirty = " (some from a modified checkout)" if any(c["dirty"] for c in done) else ""
    walls = [c["wall_time_s"] for c in done if c["wall_time_s"] is not None]
    machines = sorted({c["machine"] for c in done})
    episodes = sorted({c["config"].eval_episodes for c in done})
    return (f"profile {done[0]['profile']}; {len(done)} completed cells; "
            f"{'/'.join(f'{s:,}' for s in steps)} env steps per seed"
            f"{''.join(f' (on-policy cells: {n} envs per seed)' for n in envs)}; "
            f"seeds {' / '.join(','.join(map(str, s)) for s in seeds)}; "
            f"{'/'.join(map(str, episodes))} evaluation episodes per seed; "
            f"commit {', '.join(commits)}{dirty}; wall time {sum(walls) / 3600:.2f} h in all "
            f"({min(walls):.0f}-{max(walls):.0f} s per cell, all seeds of a cell in one process); "
            f"machine: {'; '.join(machines)}")


def _what(cells: dict, last: int) -> str:
    """What each table entry averages over seeds."""
    if last == 1:
        return "each seed's final evaluation"
    firsts = sorted({r["window_first_step"] for c in cells.values() if c["completed"]
                     for r in c["per_seed"] if "window_first_step" in r})
    since = (f", from step {firsts[0]:,}" if len(firsts) == 1 else
             f", from steps {firsts[0]:,}-{firsts[-1]:,}" if firsts else "")
    return f"each seed's mean over its last {last} evaluations{since}"


def _table1_title(methods) -> str:
    """Table 1's title, naming the unshielded methods (whose unsafe steps it counts) if any."""
    bare = [_label(m) for m in methods if _table1_metric(m) == "unsafe_per_episode"]
    shielded = len(bare) < len(methods)
    parts = (["shield triggers (shielded methods)"] if shielded else []) + (
        [f"unsafe steps (unshielded: {', '.join(bare)})"] if bare else [])
    return " and ".join(parts) + " per episode"


def tables_markdown(cells: dict, profile: str, last: int = 1) -> str:
    t1, t2 = table_rows(cells)
    idx1 = {(r["benchmark"], r["method"], r["metric"]): r for r in t1}
    idx2 = {(r["benchmark"], r["method"], r["metric"]): r for r in t2}
    methods = methods_of(cells)
    prov = provenance_line(cells)
    earlier = sorted((c["previous"], f"{e} / {m}") for (e, m), c in cells.items()
                     if "previous" in c and not c.get("joined"))
    from_csv = (["Cells from an earlier report's cells.csv (no run folder here): "
                 + "; ".join(f"{src}: " + ", ".join(n for s2, n in earlier if s2 == src)
                             for src in sorted({s2 for s2, _ in earlier})) + ".", ""]
                if earlier else [])
    joined = [f"{e} / {m} ({c['joined']})" for (e, m), c in sorted(cells.items())
              if c.get("joined")]
    if joined:
        from_csv += ["Cells joined from runs with disjoint seeds (each seed's commit and "
                     "machine in cells.csv): " + "; ".join(joined) + ".", ""]
    lines = [f"# Tables 1 and 2, {profile} profile", "",
             "Made by `python -m experiments.report` from the run folders; mean +- std over "
             f"seeds (population std) of {_what(cells, last)} (deterministic episodes; "
             "a cell of one seed: its value alone). "
             "`missing`: no run; `incomplete`: the run has not finished; `incomplete history`: "
             "its metrics lack a row or hold a changed one; `diverged`: non-finite losses or "
             "parameters. REVEL, the paper's "
             "other shielded baseline, is not run here: its verifier needs Z3, Julia and a "
             "commercial solver.", "", *from_csv,
             "## Table 1: " + _table1_title(methods), "",
             prov, "",
             "| benchmark | " + " | ".join(
                 [f"{_label(m)} {_TABLE1_WORD[_table1_metric(m)]} / ep" for m in methods] + [f"{_label(m)} unsafe steps (train + eval)"
                                       for m in methods]) + " |",
             "|" + "---|" * (1 + 2 * len(methods))]
    for env in benchmarks_of(cells):
        lines.append("| " + " | ".join(
            [env] + [_entry(idx1[(env, m, _table1_metric(m))]) for m in methods]
            + [_entry(idx1[(env, m, "unsafe_steps_total")]) for m in methods]) + " |")
    lines += ["", "## Table 2: return per episode", "", prov, "",
              "| benchmark | " + " | ".join(_label(m) for m in methods) + " |",
              "|" + "---|" * (1 + len(methods))]
    for env in benchmarks_of(cells):
        lines.append("| " + " | ".join(
            [env] + [_entry(idx2[(env, m, "return_mean")]) for m in methods]) + " |")
    lines += ["", f"## Return, the paper's way: each seed's mean over its last {PAPER_EPISODES} "
              "training episodes (exploration and the shield's training behaviour included; "
              "`not recorded`: a cell from a cells.csv written before this column)", "", prov,
              "", "| benchmark | " + " | ".join(_label(m) for m in methods) + " |",
              "|" + "---|" * (1 + len(methods))]
    for env in benchmarks_of(cells):
        lines.append("| " + " | ".join(
            [env] + [_entry(idx2[(env, m, "train_return_last10")]) for m in methods]) + " |")
    lines += ["", "## Safety cost per episode (evaluation; a step costs 1 when the state it "
              "enters is unsafe)", "", prov, "",
              "| benchmark | " + " | ".join(_label(m) for m in methods) + " |",
              "|" + "---|" * (1 + len(methods))]
    for env in benchmarks_of(cells):
        lines.append("| " + " | ".join(
            [env] + [_entry(idx2[(env, m, "cost_per_episode")]) for m in methods]) + " |")
    shielded = [m for m in methods if _table1_metric(m) == "triggers_per_episode"]
    if shielded:
        lines += ["", "## Uncertified fallbacks in training (shielded methods: steps whose "
                  "fallback the shield could not certify, 0 whenever the guarantee holds; total "
                  "over seeds; `not recorded`: a cell from a cells.csv written before this "
                  "column)", "", prov, "",
                  "| benchmark | " + " | ".join(_label(m) for m in shielded) + " |",
                  "|" + "---|" * (1 + len(shielded))]
        for env in benchmarks_of(cells):
            lines.append("| " + " | ".join(
                [env] + [_entry(idx1[(env, m, "fallback_uncertified_total")])
                         for m in shielded]) + " |")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: list[dict], fields: Sequence[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(fields), extrasaction="ignore",
                           lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r.get(k, ""))
                        for k in fields})


TABLE_FIELDS = ("benchmark", "method", "metric", "mean", "std", "total", "seeds", "status")
CELL_FIELDS = ("benchmark", "method", "seed", "profile", "steps", "seeds", "eval_episodes",
               "return_mean",
               "return_std", "triggers_per_episode", "unsafe_per_episode", "train_triggers_total",
               "train_unsafe_total", "eval_unsafe_total", "wall_time_s", "env_steps_per_s",
               "commit", "machine", "run", "num_envs", "env_steps", "train_return_last10",
               "train_fallback_uncertified_total")
#: columns an older ``cells.csv`` may lack
OPTIONAL_CELL_FIELDS = ("eval_episodes", "num_envs", "env_steps", "train_return_last10",
                        "train_fallback_uncertified_total")


def completed_cells(cells: dict):
    """``(benchmark, method, cell)`` of every completed cell, benchmarks in the registry's
    order and methods in `methods_of`'s."""
    from dmps_jax.envs.registry import BENCHMARKS

    for env in BENCHMARKS:
        for m in methods_of(cells):
            c = cells.get((env, m))
            if c is not None and c["completed"]:
                yield env, m, c


def cell_rows(cells: dict) -> list[dict]:
    rows = []
    for env, m, c in completed_cells(cells):
        for r in c["per_seed"]:
            # the cell's provenance, unless the seed row carries its own (a joined cell's)
            source = {"wall_time_s": c["wall_time_s"], "env_steps_per_s": c["env_steps_per_s"],
                      "commit": " ".join(x[:10] for x in c["commits"]),
                      "machine": c["machine"], "run": c["run_dir"].name}
            rows.append({**source, **r, "benchmark": env, "method": m, "profile": c["profile"],
                         "steps": c["config"].total_steps, "seeds": len(c["seeds"]),
                         "eval_episodes": c["config"].eval_episodes,
                         "num_envs": num_envs(c), "env_steps": env_steps(c)})
    return rows


def curve_rows(cells: dict) -> list[dict]:
    """Every completed cell's evaluation history (`CURVE_FIELDS`), steps in env steps."""
    rows = []
    for env, m, c in completed_cells(cells):
        for e in sorted(c["evals"], key=lambda e: (e["seed"], e["step"])):
            rows.append({"benchmark": env, "method": m, "seed": e["seed"],
                         "env_step": int(e["step"]) * c.get("curve_step_scale", 1),
                         **{k: e.get(k) for k in WINDOWED}})
    return rows


# ------------------------------------------------------------------------------------------
# learning curves
# ------------------------------------------------------------------------------------------
def plot_benchmark(env: str, cells: dict, path: Path, profile: str) -> Path | None:
    """One figure for ``env``: return, triggers and unsafe steps (= safety cost) per episode
    against env steps, each method's mean over seeds with a min-max band; a cell with no
    evaluation history (from a ``cells.csv`` without its ``curves.csv``) as its final
    evaluation, mean +- std over seeds, at its last env step. None if no completed cell has a
    history."""
    from matplotlib.figure import Figure

    from dmps_jax.train.curves import steps_axis
    from dmps_jax.train.curves import seed_curves

    done = [m for m in methods_of(cells) if (env, m) in cells and cells[(env, m)]["completed"]]
    have = [m for m in done if cells[(env, m)]["evals"]]
    finals = [m for m in done if m not in have]
    if not have:
        return None
    fig = Figure(figsize=(15, 4.4), dpi=90)
    axes = fig.subplots(1, 3)
    for ax, (key, label) in zip(axes, CURVE_PANELS):
        for m in done:
            if key == "triggers_per_episode" and _table1_metric(m) == "unsafe_per_episode":
                continue                      # no shield, nothing to trigger
            c, color = cells[(env, m)], METHOD_COLOR.get(m)
            if m in finals:
                vals = [r[key] for r in c["per_seed"] if r.get(key) is not None]
                if vals:
                    # side by side around the last env step, so equal values stay visible
                    x = env_steps(c) * (1 + 0.012 * (finals.index(m) - (len(finals) - 1) / 2))
                    ax.errorbar([x], [np.mean(vals)], yerr=[np.std(vals)],
                                color=color, marker="D", ms=6, capsize=4, ls="none",
                                label=f"{_label(m)} ({len(vals)} seeds, final evaluation only)")
                continue
            steps, vals, seeds = seed_curves(c["evals"], key)
            if len(steps) == 0:
                continue
            steps = steps * c.get("curve_step_scale", 1)
            ax.fill_between(steps, np.nanmin(vals, 0), np.nanmax(vals, 0), color=color,
                            alpha=0.18, lw=0)
            ax.plot(steps, np.nanmean(vals, 0), color=color, lw=2, marker="o", ms=3,
                    label=f"{_label(m)} ({len(seeds)} seed{'s' * (len(seeds) != 1)})")
        steps_axis(ax)
        ax.set_xlim(0, 1.03 * max(env_steps(cells[(env, m)]) for m in done))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    handles = {}
    for ax in axes:                           # every method once, from whichever panel has it
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    axes[0].legend(list(handles.values()), list(handles), loc="best", fontsize=8)
    missing = [_label(m) for m in methods_of(cells) if m not in done]
    fig.suptitle(f"{env}, {profile} profile: mean over seeds, band = min-max"
                 + (f"  (missing: {', '.join(missing)})" if missing else "")
                 + (f"\n(diamonds: {', '.join(_label(m) for m in finals)} from an earlier "
                    "report's cells.csv, final evaluation mean +- std, no curve)"
                    if finals else ""), fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------
def write_report(paths: Sequence[str | Path], out: str | Path,
                 previous: Sequence[str | Path] = (), last: int = 1,
                 tables_only: bool = False) -> dict:
    """Write tables.md, table1.csv, table2.csv, cells.csv and (unless ``tables_only``)
    curves/*.png and episodes/*.png to ``out`` (``previous``: earlier reports' cells.csv;
    ``last``: the evaluations averaged per seed; see the module docstring)."""
    from dmps_jax.envs.registry import BENCHMARKS

    profile, cells = load_cells(paths, previous, last)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text(tables_markdown(cells, profile, last))
    t1, t2 = table_rows(cells)
    write_csv(out / "table1.csv", t1, TABLE_FIELDS)
    write_csv(out / "table2.csv", t2, TABLE_FIELDS)
    write_csv(out / "cells.csv", cell_rows(cells), CELL_FIELDS)
    write_csv(out / "curves.csv", curve_rows(cells), CURVE_FIELDS)
    if tables_only:
        return {"profile": profile, "cells": cells, "figures": [], "out": out}
    figures = [p for env in BENCHMARKS
               if (p := plot_benchmark(env, cells, out / "curves" / f"{env}.png", profile))]
    keep = set()
    for (env, method), c in sorted(cells.items()):
        episode = c["run_dir"] / "plots" / "episode.png"
        name = f"{env}_{method}.png"
        if "previous" in c:
            keep.add(name)              # a cells.csv cell: whatever --out already holds
        elif c["completed"] and episode.exists():
            (out / "episodes").mkdir(exist_ok=True)
            shutil.copyfile(episode, out / "episodes" / name)
            keep.add(name)
    # a picture of an earlier report whose cell is gone (or no longer complete) must not stay
    for folder, kept in (("episodes", keep), ("curves", {p.name for p in figures})):
        for stale in sorted((out / folder).glob("*.png")):
            if stale.name not in kept:
                stale.unlink()
    return {"profile": profile, "cells": cells, "figures": figures, "out": out}


def main(argv: Sequence[str] | None = None) -> int:
    from experiments.cli import ArgumentParser, folder
    p = ArgumentParser(prog="python -m experiments.report",
                                description="Tables 1 and 2 and learning curves from run "
                                            "folders or grid folders.")
    p.add_argument("paths", nargs="+", metavar="RUN_OR_GRID")
    p.add_argument("--out", default=None, type=folder,
                   help="output folder (default <first path>/report)")
    p.add_argument("--previous", action="append", default=[], metavar="CELLS_CSV",
                   help="an earlier report's cells.csv: its cells fill the benchmarks / methods "
                        "that no run folder here provides (repeatable)")
    p.add_argument("--last", type=int, default=1, metavar="K",
                   help="average each seed's last K evaluations instead of taking its final "
                        "one (default 1: the final evaluation)")
    p.add_argument("--tables-only", action="store_true",
                   help="write the tables and cells.csv only (no curves, no episode pictures)")
    args = p.parse_args(argv)
    try:
        res = write_report(args.paths, args.out or Path(args.paths[0]) / "report",
                           args.previous, args.last, args.tables_only)
    except (ReportError, FileNotFoundError) as e:
        p.exit(2, f"error: {e}\n")
    except OSError as e:                # a read-only report folder, a too long name
        p.exit(1, f"error: {e.strerror or e}: {e.filename or ''}\n")
    done = sum(c["completed"] for c in res["cells"].values())
    print(f"report ({res['profile']}): {done} completed cell(s) of {len(res['cells'])} found; "
          f"{len(res['figures'])} figure(s); written to {res['out']}")
    return 0


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
