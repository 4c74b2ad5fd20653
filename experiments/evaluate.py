"""Evaluate a trained run's agents under another shield or planner, and the horizon ablation.

    python -m experiments.evaluate RUN --planner-horizon 1            # the run's agents, H = 1
    python -m experiments.evaluate RUN --shield mps --episodes 20
    python -m experiments.evaluate --ablation --profile paper --seeds 3

``RUN``: every seed of the run (or ``--seeds 0,2``) is reloaded from its latest checkpoint with
`dmps_jax.train.runner.load_agent` and evaluated with `dmps_jax.train.evaluate.evaluate` for
``--episodes`` deterministic episodes (default: the run's ``eval_episodes``) through ``--shield``
(default: the run's own; td3 -> none) and, for dmps, the run's planner with any of ``--planner``,
``--planner-horizon``, ``--planner-candidates``, ``--planner-iters`` replaced. The shield keeps
every other option the run trained with (`dmps_jax.train.registry.make_shield`: continuous
time, the disturbance it certifies against, planner slots): ``--shield mps`` on a robust run is
the robust MPS shield. The table's head line names the shield used
(`dmps_jax.shield.protocol.describe`). It prints a table
(per seed, and mean +- std over seeds: return, episode length in env steps, triggers and unsafe
steps per episode) and with ``--out`` writes it as ``evaluation.md`` / ``evaluation.csv``, with
``provenance.json`` (command, commit, machine, package versions, wall time), which the
Markdown's last line sums up.

``--ablation``: the paper's horizon ablation. It trains DMPS on double-gates+ (point) with planner
horizon H = 1, 5 and 9 (run folders ``<out>/h1``, ``h5``, ``h9``, through
`experiments.reproduce`: completed runs are skipped, interrupted ones resumed; a link at ``h5``
to a finished run of the same config, such as a grid's double-gates+ (point) DMPS cell, is reused,
one to a run of another config refused), evaluates each at its own H and the H = 5 agents at
H = 1, 2 and 5 (test-time truncation), and writes ``ablation.md``, ``ablation.csv`` and
``ablation.png`` (learning curves of the three trainings, and return / triggers against the
evaluation horizon) to ``--report-out`` (default ``<out>/report``).
"""
from __future__ import annotations

import csv
import dataclasses
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

ABLATION_ENV = "double-gates+-point"
TRAIN_HORIZONS = (1, 5, 9)
TRUNCATED_HORIZONS = (1, 2, 5)
METRICS = (("return_mean", "return"), ("length", "length / ep"), ("triggers", "triggers / ep"),
           ("unsafe", "unsafe / ep"))


def _planner(config, **changes):
    """The planner of ``config`` with TrainConfig planner fields replaced (``None``: kept)."""
    from dmps_jax.train.loop import make_planner

    changes = {k: v for k, v in changes.items() if v is not None}
    return make_planner(dataclasses.replace(config, shield="dmps", **changes))


def evaluate_run(run_dir, seeds: Sequence[int] | None = None, shield: str | None = None,
                 episodes: int | None = None, key: int = 0, progress: bool = False,
                 **planner_changes) -> dict:
    """Evaluate the run's seeds through the shield the run trained with, rebuilt from its
    config with every option (`dmps_jax.train.registry.make_shield`: planner, slots,
    continuous time, disturbance; a run that re-calibrated online certifies with each seed's
    own box, `Trainer.with_seed_box`, and its rows say which); ``shield`` (a name) and
    ``planner_changes`` replace only what they name. Returns ``{"rows": [per-seed dicts],
    "mean": .., "std": .., "config": TrainConfig, "shield": the shield's description (`dmps_jax.shield.protocol.describe`),
    "planner": planner or None}``. ``progress``: one line per seed on stderr as it finishes
    (the first includes compilation)."""
    import jax

    from dmps_jax.shield.protocol import describe
    from dmps_jax.train import results as R
    from dmps_jax.train import runner
    from dmps_jax.train.evaluate import evaluate
    from dmps_jax.train.registry import SHIELDS, make_shield

    run_dir = Path(run_dir)
    config = runner.config_from_run(run_dir)
    stored = R.read_json(run_dir / runner.RUN_FILE).get("seeds", [0])
    seeds = list(stored if seeds is None else seeds)
    bad = sorted(set(seeds) - set(stored))
    if bad:
        raise ValueError(f"seeds {bad} are not in {run_dir} (it has {stored})")
    shield = shield or config.shield
    if shield not in SHIELDS:
        raise ValueError(f"shield must be one of {', '.join(SHIELDS)}, got {shield!r}")
    planner = _planner(config, **planner_changes) if SHIELDS[shield].plans else None
    shield = make_shield(config, shield, planner)
    if planner is not None:
        try:
            shield.certification.planner(planner)
        except TypeError as e:
            raise ValueError(f"{e}, and this run certifies with {describe(shield)}") from None
    episodes = int(episodes or config.eval_episodes)
    trainer, state, _, stored, step = runner.load_state(run_dir)
    rows = []
    for i, seed in enumerate(seeds):
        t0 = time.monotonic()
        pi_fn, q_fn = trainer.agent_fns(state, stored.index(seed))
        own = trainer.with_seed_box(shield, state, stored.index(seed))  # online re-calibration
        res = evaluate(trainer.env, trainer.env_params, pi_fn, q_fn, jax.random.PRNGKey(key),
                       shield=own, episodes=episodes, planner=planner,
                       true_system=trainer.true_system)
        rows.append({"seed": seed, "step": step, **{k: res[k] for k, _ in METRICS},
                     **({} if own is shield else {"shield": res["shield"]})})
        if progress:
            print(f"seed {seed} ({i + 1}/{len(seeds)}): return {res['return_mean']:.2f}, "
                  f"{res['triggers']:.2f} triggers / episode, "
                  f"{time.monotonic() - t0:.1f} s{' (with compilation)' if i == 0 else ''}",
                  file=sys.stderr, flush=True)
    mean = {k: float(np.mean([r[k] for r in rows])) for k, _ in METRICS}
    std = {k: float(np.std([r[k] for r in rows])) for k, _ in METRICS}
    recal = any("shield" in r for r in rows)
    return {"rows": rows, "mean": mean, "std": std, "config": config,
            "shield": describe(shield) + (", each seed's re-calibrated box (rows)" if recal
                                          else ""),
            "planner": planner, "episodes": episodes,
            "system": None if trainer.true_system is None else trainer.true_system.name}


def evaluation_markdown(run_dir, res: dict, prov: dict | None = None) -> str:
    """The table of `evaluate_run`'s result; with ``prov`` (`dmps_jax.train.results.provenance`)
    a last line naming the command, commit, machine and wall time."""
    c = res["config"]
    lines = [f"### {c.env} / {c.method} / {c.profile}: {Path(run_dir).name}", "",
             f"shield {res['shield']}, "
             + (f"on the true system {res['system']}, " if res.get("system") else "")
             + f"{res['episodes']} deterministic episodes per seed, checkpoint step "
             f"{res['rows'][0]['step']:,}", "",
             "| seed | " + " | ".join(h for _, h in METRICS) + " |",
             "|---|" + "---|" * len(METRICS)]
    for r in res["rows"]:
        lines.append(f"| {r['seed']} | " + " | ".join(f"{r[k]:.2f}" for k, _ in METRICS) + " |")
    lines.append("| mean +- std | " + " | ".join(
        f"{res['mean'][k]:.2f} +- {res['std'][k]:.2f}" for k, _ in METRICS) + " |")
    if prov:
        from experiments.report import machine_text
        git = prov.get("git") or {}
        commit = (git.get("commit") or "?")[:10] + (" (modified checkout)" if git.get("dirty")
                                                    else "")
        lines += ["", f"Made by `{prov['command']}`; commit {commit}; machine: "
                      f"{machine_text(prov)}; wall time {prov['wall_time_s']:.0f} s."]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------
# the horizon ablation
# ------------------------------------------------------------------------------------------
def ablation_cells(profile: str, seeds: int, out: Path, overrides: dict):
    from dmps_jax.train import runner
    from dmps_jax.train.config import make_config
    from experiments import reproduce

    cells = []
    for h in TRAIN_HORIZONS:
        o = {**overrides, "planner_horizon": h}
        try:
            config = make_config(ABLATION_ENV, method="dmps", profile=profile, **o)
        except ValueError as e:
            raise reproduce.GridError(str(e)) from None
        cells.append(reproduce.load_state(reproduce.Cell(
            ABLATION_ENV, "dmps", config, runner.seed_list(seeds), out / f"h{h}", o)))
    return cells


def run_ablation(profile: str, seeds: int, out: Path, report_out: Path, jobs: int,
                 overrides: dict, episodes: int | None = None) -> int:
    from matplotlib.figure import Figure

    from dmps_jax.train import results as R
    from experiments import reproduce

    cells = ablation_cells(profile, seeds, out, overrides)
    reproduce.estimate(cells, reproduce.measured_rates(out, profile))
    reproduce.print_plan(cells, jobs, profile)
    try:
        failed = reproduce.run_grid(cells, jobs, out)
    except KeyboardInterrupt:  # run_grid has saved the workers' checkpoints and said so
        return 130
    if failed:
        return 1
    rows = []
    for h, cell in zip(TRAIN_HORIZONS, cells):
        evals = [h] if h != 5 else list(TRUNCATED_HORIZONS)
        for eh in evals:
            res = evaluate_run(cell.run_dir, episodes=episodes, planner_horizon=eh)
            rows.append({"train_horizon": h, "eval_horizon": eh, "seeds": len(res["rows"]),
                         "episodes": res["episodes"],
                         **{f"{k}_mean": res["mean"][k] for k, _ in METRICS},
                         **{f"{k}_std": res["std"][k] for k, _ in METRICS}})
            print(f"trained H={h}, evaluated H={eh}: return {res['mean']['return_mean']:.2f} "
                  f"+- {res['std']['return_mean']:.2f}, triggers {res['mean']['triggers']:.2f}, "
                  f"unsafe {res['mean']['unsafe']:.2f}")
    report_out.mkdir(parents=True, exist_ok=True)
    with open(report_out / "ablation.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows([{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()}
                     for r in rows])
    from experiments.report import load_cell, provenance_line
    loaded = {(c.env, f"h{h}"): load_cell(c.run_dir) for h, c in zip(TRAIN_HORIZONS, cells)}
    md = [f"# Planner-horizon ablation: DMPS on {ABLATION_ENV}, {profile} profile", "",
          "Made by `python -m experiments.evaluate --ablation`; " + provenance_line(loaded)
          + ".", "",
          "Each agent is evaluated from its final checkpoint with the planner it was trained "
          "with, the horizon replaced by the evaluation H; mean +- std over seeds "
          "(population std).", "",
          "| trained H | evaluated H | " + " | ".join(h for _, h in METRICS) + " |",
          "|---|---|" + "---|" * len(METRICS)]
    for r in rows:
        md.append(f"| {r['train_horizon']} | {r['eval_horizon']} | " + " | ".join(
            f"{r[f'{k}_mean']:.2f} +- {r[f'{k}_std']:.2f}" for k, _ in METRICS) + " |")
    (report_out / "ablation.md").write_text("\n".join(md) + "\n")
    fig = Figure(figsize=(15, 4), dpi=90)
    ax_curve, ax_ret, ax_trig = fig.subplots(1, 3)
    for i, (h, cell) in enumerate(zip(TRAIN_HORIZONS, cells)):
        steps, vals, _ = R.seed_curves(R.read_jsonl(cell.run_dir / R.EVAL_FILE), "return_mean")
        ax_curve.fill_between(steps, vals.min(0), vals.max(0), color=f"C{i}", alpha=0.18, lw=0)
        ax_curve.plot(steps, vals.mean(0), color=f"C{i}", marker="o", ms=3, label=f"H = {h}")
    ax_curve.set(xlabel="env steps", ylabel="evaluation return", title="training with H")
    ax_curve.legend(fontsize=8)
    trained = [r for r in rows if r["train_horizon"] == r["eval_horizon"]]
    trunc = [r for r in rows if r["train_horizon"] == 5]
    for ax, key, label in ((ax_ret, "return_mean", "return"),
                           (ax_trig, "triggers", "triggers / episode")):
        ax.errorbar([r["eval_horizon"] for r in trained], [r[f"{key}_mean"] for r in trained],
                    [r[f"{key}_std"] for r in trained], marker="o", capsize=3,
                    label="trained and evaluated with H")
        ax.errorbar([r["eval_horizon"] for r in trunc], [r[f"{key}_mean"] for r in trunc],
                    [r[f"{key}_std"] for r in trunc], marker="s", capsize=3, ls="--",
                    label="trained with H = 5, evaluated with H")
        ax.set(xlabel="planner horizon H", ylabel=label, xticks=sorted(
            set(TRAIN_HORIZONS) | set(TRUNCATED_HORIZONS)))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"DMPS horizon ablation, {ABLATION_ENV}, {profile} profile (mean +- std over "
                 f"{seeds} seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(report_out / "ablation.png")
    print(f"ablation written to {report_out}")
    return 0


# ------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    from dmps_jax.train.config import PLANNERS, PROFILES, SHIELDS, TrainConfig
    from experiments import reproduce
    from experiments.run import _field_choices, _positive_int, add_dataclass_options
    from experiments.run import overrides_from

    from experiments.cli import PLUGIN_HELP, ArgumentParser, load_plugin_options
    load_plugin_options(argv, "python -m experiments.evaluate")
    p = ArgumentParser(prog="python -m experiments.evaluate",
                       description="Evaluate a trained run under another shield or planner, "
                                   "or run the horizon ablation.")
    p.add_argument("run", nargs="?", metavar="RUN", help="a run folder")
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                   help=PLUGIN_HELP + " (a run folder's own plugins are imported anyway)")
    p.add_argument("--shield", choices=tuple(SHIELDS), default=None,
                   help="default: the run's own")
    p.add_argument("--planner", choices=tuple(PLANNERS), default=None)
    p.add_argument("--planner-horizon", type=_positive_int, default=None)
    p.add_argument("--planner-candidates", type=_positive_int, default=None)
    p.add_argument("--planner-iters", type=_positive_int, default=None)
    p.add_argument("--episodes", type=_positive_int, default=None,
                   help="evaluation episodes per seed (default: the run's eval_episodes)")
    p.add_argument("--seeds", default=None,
                   help="RUN: comma-separated seeds (default all); --ablation: a count "
                        "(default 3)")
    p.add_argument("--out", default=None, help="RUN: folder for evaluation.md/.csv; "
                                               "--ablation: the run folders (default "
                                               "runs/ablation_<profile>)")
    p.add_argument("--ablation", action="store_true", help="the horizon ablation (see above)")
    p.add_argument("--profile", choices=PROFILES, default="paper",
                   help="--ablation: profile of the trainings (default paper)")
    p.add_argument("--steps", type=_positive_int, default=None,
                   help="--ablation: env steps per seed (default: the profile's)")
    p.add_argument("--jobs", type=_positive_int, default=1,
                   help="--ablation: worker processes (default 1)")
    p.add_argument("--report-out", default=None,
                   help="--ablation: where the table and figure go (default <out>/report)")
    fields = ("planner", "planner_horizon", "planner_candidates", "planner_iters")
    names = add_dataclass_options(
        p, TrainConfig,
        skip=("env", "learner", "shield", "profile", "total_steps", "seed_mode") + fields,
        help_map=TrainConfig.field_help(), choices=_field_choices(),
        title="--ablation: TrainConfig overrides of the trainings")
    args = p.parse_args(argv)
    if args.ablation:
        if args.run:
            p.error("--ablation takes no RUN")
        overrides = overrides_from(args, names)
        if args.steps is not None:
            overrides["total_steps"] = args.steps
        given = [f for f in fields if getattr(args, f) is not None]
        if given:
            p.error(f"--ablation sets the planner horizon itself; drop --{given[0]}")
        out = Path(args.out or f"runs/ablation_{args.profile}").resolve()
        try:
            seeds = int(args.seeds or 3)
            reproduce.check_lock(out)
            ablation_cells(args.profile, seeds, out, overrides)
        except (ValueError, reproduce.GridError) as e:
            p.exit(2, f"error: {e}\n")
        return run_ablation(args.profile, seeds, out,
                            Path(args.report_out) if args.report_out else out / "report",
                            args.jobs, overrides, args.episodes)
    if not args.run:
        p.error("give a RUN folder or --ablation")
    if overrides_from(args, names) or args.steps or args.report_out:
        p.error("training options belong to --ablation")
    import time

    from dmps_jax.train import results as R
    from dmps_jax.train.runner import RunError
    started = time.perf_counter()
    try:
        seeds = None if args.seeds is None else [int(s) for s in args.seeds.split(",") if s]
        res = evaluate_run(args.run, seeds, args.shield, args.episodes, progress=True,
                           **{f: getattr(args, f) for f in fields})
    except (ValueError, FileNotFoundError) as e:
        p.exit(2, f"error: {e}\n")
    except RunError as e:               # no intact checkpoint, ...: one line
        p.exit(1, f"error: {e}\n")
    prov = R.provenance(["python", "-m", "experiments.evaluate",
                         *(sys.argv[1:] if argv is None else argv)],
                        wall_time_s=time.perf_counter() - started)
    md = evaluation_markdown(args.run, res, prov)
    print(md)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "evaluation.md").write_text(md)
        R.write_json(out / "provenance.json", prov)
        with open(out / "evaluation.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(res["rows"][0]), lineterminator="\n")
            w.writeheader()
            w.writerows(res["rows"])
    return 0


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
