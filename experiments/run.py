"""Train one benchmark / method over a few seeds and write a results folder.

    python -m experiments.run                                   # DMPS, obstacle2, quick
    python -m experiments.run --env double-gates+-point --method mps --seeds 5 --profile paper
    python -m experiments.run --learner ppo --shield dmps --env obstacle
    python -m experiments.run --steps 20000 --hidden 64,64 --batch-size 128
    python -m experiments.run --resume runs/single-gate-point_dmps_quick_20250101-120000
    python -m experiments.run --list-envs

Every `TrainConfig` field is an option ``--field-name VALUE`` (tuples as ``256,256``, booleans as
``true``/``false``); unset fields take the profile's value. Bad values stop with a message and exit
code 2 before anything is compiled. A method is a learner and a shield: ``--learner
{td3,ppo,ppo-lag,cpo} --shield {none,mps,dmps}``; ``--method`` names the paper's pairs (td3 =
td3 + none, mps = td3 + mps, dmps = td3 + dmps, ppo-lag = ppo-lag + none, cpo = cpo + none), and
``--learner`` / ``--shield`` given with it replace its half. The results folder (default ``runs/<env>_<method>_<profile>_
<timestamp>``, git-ignored) holds config.json, provenance.json, metrics/*.jsonl, summary.json,
summary.md, plots/*.png and orbax checkpoints; see `dmps_jax.train.results`. SIGTERM or Ctrl-C
saves a checkpoint and exits 143 / 130 with the resume command; faults the run cannot go on
from (a folder in use, no intact checkpoint, a failed save, a damaged metrics history, a changed
metrics row) exit 1 with one line; a ``config.json`` that differs from the checkpoint's config
exits 2 (``--allow-config-change eval_episodes`` lets that one field change, recorded in
run.json); a run whose losses or parameters turn non-finite ends ``diverged`` and exits 3
(``--on-divergence continue`` trains on). See `main` and ``docs/fault_tolerance.md``.
"""
from __future__ import annotations

if __name__ == "__main__":      # first of all: a Ctrl-C while JAX imports is recorded, not lost
    from experiments.cli import defer_signals
    defer_signals()

import argparse
import dataclasses
import sys
import types
import typing
from pathlib import Path
from typing import Any, Sequence

from dmps_jax.train.config import METHODS, PROFILES

#: the default job's benchmark: where DMPS visibly beats MPS and TD3 at the quick profile
#: (experiments/results/quick; README, "Quick start")
DEFAULT_ENV = "obstacle2"
DEFAULT_METHOD = "dmps"
DEFAULT_PROFILE = "quick"
#: TrainConfig fields that have their own option (or are not settable here)
OWN_OPTIONS = {"env": "--env", "method": "--method", "profile": "--profile",
               "total_steps": "--steps"}

_TRUE = {"1", "true", "yes", "y", "on", "t"}
_FALSE = {"0", "false", "no", "n", "off", "f"}


# ------------------------------------------------------------------------------------------
# dataclass fields -> argparse options
# ------------------------------------------------------------------------------------------
def _parse_bool(text: str) -> bool:
    t = text.strip().lower()
    if t in _TRUE:
        return True
    if t in _FALSE:
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _parse_int(text: str) -> int:
    t = text.strip().replace("_", "")
    try:
        return int(t)
    except ValueError:
        pass
    try:
        f = float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if f.is_integer():
        return int(f)
    raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")


def _parse_float(text: str) -> float:
    try:
        return float(text.strip().replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def value_parser(tp: Any):
    """A ``str -> value`` function for the annotation ``tp`` (bool, int, float, str,
    ``Literal[...]``, ``tuple[X, ...]`` / ``tuple[X, Y]`` as comma-separated, ``X | None`` with
    ``none``); it raises ``argparse.ArgumentTypeError`` with a readable message."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        sub = value_parser(inner[0]) if len(inner) == 1 else str
        def parse_optional(text: str):
            if text.strip().lower() in ("none", "null"):
                return None
            return sub(text)
        parse_optional.__name__ = getattr(sub, "__name__", "value")
        return parse_optional
    if origin is typing.Literal:
        choices = args
        def parse_literal(text: str):
            for c in choices:
                if str(c) == text or (isinstance(c, str) and c.lower() == text.strip().lower()):
                    return c
            raise argparse.ArgumentTypeError(
                f"expected one of {', '.join(map(str, choices))}, got {text!r}")
        parse_literal.__name__ = "choice"
        return parse_literal
    if origin in (tuple, Sequence, list) or tp in (tuple, list):
        if args and (len(args) == 2 and args[1] is Ellipsis or len(args) == 1):
            elems = [value_parser(args[0])]
            variadic = True
        elif args:
            elems = [value_parser(a) for a in args]
            variadic = False
        else:
            elems, variadic = [str], True
        def parse_tuple(text: str):
            parts = [p for p in text.replace(" ", "").strip("()[]").split(",") if p != ""]
            if not variadic and len(parts) != len(elems):
                raise argparse.ArgumentTypeError(
                    f"expected {len(elems)} comma-separated values, got {text!r}")
            if variadic and not parts:
                raise argparse.ArgumentTypeError(f"expected comma-separated values, got {text!r}")
            out = []
            for i, p in enumerate(parts):
                out.append(elems[0 if variadic else i](p))
            return tuple(out) if origin is not list else out
        parse_tuple.__name__ = "tuple"
        return parse_tuple
    if tp is bool:
        return _parse_bool
    if tp is int:
        return _parse_int
    if tp is float:
        return _parse_float
    return str


def _metavar(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return "{" + ",".join(map(str, args)) + "}"
    if origin in (tuple, list) or tp in (tuple, list):
        inner = args[0].__name__.upper() if args and isinstance(args[0], type) else "V"
        return f"{inner},{inner},..."
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return (_metavar(inner[0]) if len(inner) == 1 else "VALUE") + "|none"
    if tp is bool:
        return "true|false"
    return getattr(tp, "__name__", "VALUE").upper()


def option_name(field_name: str) -> str:
    return "--" + field_name.replace("_", "-")


def add_dataclass_options(parser: argparse.ArgumentParser, cls: type,
                          skip: Sequence[str] = (), help_map: dict[str, str] | None = None,
                          title: str | None = None,
                          choices: dict[str, tuple] | None = None) -> list[str]:
    """One ``--field-name VALUE`` option per field of the dataclass ``cls`` (default ``None`` =
    not given), its value parsed by the field's annotation (``choices[name]`` turns a field into
    a ``Literal`` of those values). Returns the field names added."""
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(title or f"{cls.__name__} fields (default: the profile's)")
    help_map = help_map or {}
    names = []
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        tp = hints.get(f.name, str)
        if tp in (tuple, list) and isinstance(f.default, (tuple, list)) and f.default:
            # an unparameterised tuple field: parse its elements like the default's
            tp = tuple[type(f.default[0]), ...]
        if choices and f.name in choices:
            tp = typing.Literal[tuple(choices[f.name])]
        help_text = help_map.get(f.name, "")
        group.add_argument(option_name(f.name), dest=f.name, type=value_parser(tp),
                           default=None, metavar=_metavar(tp),
                           help=help_text.replace("%", "%%") or None)
        names.append(f.name)
    return names


def overrides_from(args: argparse.Namespace, names: Sequence[str]) -> dict[str, Any]:
    """The field options that were given on the command line."""
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


# ------------------------------------------------------------------------------------------
# help texts
# ------------------------------------------------------------------------------------------
def benchmark_table() -> list[tuple[str, str, str]]:
    """(canonical id, reference class alias, kind) per benchmark, in the paper's order."""
    from dmps_jax.envs.registry import BENCHMARKS, STATIC_BENCHMARKS
    rows = []
    for name in BENCHMARKS:
        try:
            from dmps_jax.envs.registry import env_class
            alias = env_class(name).reference_class
        except Exception:  # env modules not importable: list the names alone
            alias = "?"
        rows.append((name, alias, "static" if name in STATIC_BENCHMARKS else "dynamic"))
    return rows


def benchmarks_help() -> str:
    lines = ["benchmarks (--env; canonical id, then the reference code's class name, also "
             "accepted; case-insensitive, '_' = '-', 'plus' = '+'):"]
    for name, alias, kind in benchmark_table():
        lines.append(f"  {name:<26} {alias:<22} {kind}")
    lines.append("")
    lines.append("methods (--method; each a --learner and a --shield):")
    lines.append("  td3      unshielded TD3 (unsafe steps get the benchmark's TD3 unsafe penalty)")
    lines.append("  mps      TD3 + Model Predictive Shielding (execute the backup on a trigger)")
    lines.append("  dmps     TD3 + Dynamic MPS (plan the best recoverable action on a trigger)")
    lines.append("  ppo-lag  unshielded PPO-Lagrangian (safety cost 1 per unsafe step, a limit "
                 "per episode)")
    lines.append("  cpo      unshielded Constrained Policy Optimization")
    lines.append("learners (--learner): td3, ppo, ppo-lag, cpo; shields (--shield): none, mps, "
                 "dmps")
    lines.append("")
    lines.append("profiles (--profile): paper (the paper's sizes and step counts), quick "
                 "(minutes on a laptop CPU)")
    return "\n".join(lines)


def build_parser() -> tuple[argparse.ArgumentParser, list[str]]:
    from dmps_jax.train.config import TrainConfig

    from experiments.cli import PLUGIN_HELP, ArgumentParser, folder
    parser = ArgumentParser(
        prog="python -m experiments.run",
        description="Train a learner (TD3, PPO, PPO-Lag, CPO) behind a shield (none, MPS, "
                    "DMPS) on a DMPS benchmark over several seeds and write a "
                    "results folder (metrics, summary table, learning curves, checkpoints, "
                    "provenance).",
        epilog=benchmarks_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default=None,
                        help=f"benchmark (canonical id or alias; default {DEFAULT_ENV})")
    parser.add_argument("--method", default=None, type=_method,
                        help=f"{', '.join(METHODS)} or <learner>+<shield> "
                             f"(default {DEFAULT_METHOD})")
    parser.add_argument("--profile", default=None, choices=PROFILES,
                        help=f"default {DEFAULT_PROFILE}")
    parser.add_argument("--seeds", type=_seed_count, default=None,
                        help="N: seeds 0..N-1, or a list 3,4: those seeds, in one program "
                             "(default 1 seed, 0; at most 1024; the report joins runs of one "
                             "cell with disjoint seeds)")
    parser.add_argument("--steps", type=_positive_int, default=None,
                        help="total env steps per seed (TrainConfig.total_steps)")
    parser.add_argument("--out", default="runs", type=folder,
                        help="parent folder of the run folder (default runs/, git-ignored)")
    parser.add_argument("--run-dir", default=None, type=folder,
                        help="the run folder itself (default <out>/<env>_<method>_<profile>_"
                             "<timestamp>)")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None, type=folder,
                        help="continue a run from its newest intact checkpoint (its stored "
                             "config; any field given must match it)")
    parser.add_argument("--allow-config-change", metavar="FIELD,...", default=None,
                        help="with --resume: fields that may take a new value (only "
                             "eval_episodes); the change is recorded in run.json")
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                        help=PLUGIN_HELP)
    parser.add_argument("--allow-setup-change", action="store_true",
                        help="with --resume: continue although the package code, jax, the "
                             "backend or the rounding setting differ from the run's (its "
                             "numbers then differ from an uninterrupted run's; recorded in "
                             "run.json)")
    parser.add_argument("--on-divergence", choices=("stop", "continue"), default="stop",
                        help="when losses or learner parameters turn non-finite: stop (default) "
                             "or train on; either way the run ends 'diverged', exit 3")
    parser.add_argument("--checkpoint-every", type=_positive_int, default=None,
                        help="env steps between checkpoints, a multiple of chunk_steps "
                             "(default eval_every)")
    parser.add_argument("--keep-checkpoints", type=_positive_int, default=3,
                        help="how many recent checkpoints to keep (default 3)")
    parser.add_argument("--tensorboard", action="store_true",
                        help="also write TensorBoard logs to <run>/tb (needs tensorboardX)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--stop-at-step", type=_positive_int, default=None,
                        help="stop after this many steps as if killed (resume later)")
    parser.add_argument("--list-envs", action="store_true",
                        help="print the benchmarks and their aliases, then exit")
    from dmps_jax.train.config import SECTIONS

    every = [f.name for f in dataclasses.fields(TrainConfig)]
    names = []
    for section, fields in SECTIONS.items():
        skip = tuple(OWN_OPTIONS) + tuple(f for f in every if f not in fields)
        names += add_dataclass_options(parser, TrainConfig, skip=skip,
                                       help_map=TrainConfig.field_help(),
                                       choices=_field_choices(),
                                       title=f"{section} (default: the profile's)")
    return parser, names


def _field_choices() -> dict[str, tuple]:
    """Choices of the string fields: those the sections declare (`dmps_jax.hyperparams`), and
    the registry's names (built-in and registered learners, shields and planners) at the time
    of the call."""
    from dmps_jax.train import registry
    from dmps_jax.train.config import TrainConfig
    declared = {f.name: f.metadata["choices"] for f in dataclasses.fields(TrainConfig)
                if f.metadata.get("choices")}
    return {**declared, "planner": tuple(registry.PLANNERS), "learner": tuple(registry.LEARNERS),
            "shield": tuple(registry.SHIELDS)}


def _method(text: str) -> str:
    """A preset name or ``<learner>+<shield>``, lower-cased."""
    from dmps_jax.train.config import resolve_method
    try:
        resolve_method(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text.strip().lower()


def _seed_count(text: str) -> int | list[int]:
    """``N`` (a count: seeds 0..N-1) or ``a,b,...`` (those seeds, distinct, >= 0)."""
    from dmps_jax.train.runner import MAX_SEEDS, seed_list
    if "," in text:
        try:
            return seed_list([_parse_int(t) for t in text.split(",") if t.strip()])
        except (ValueError, argparse.ArgumentTypeError) as e:
            raise argparse.ArgumentTypeError(f"seeds {text!r}: {e}") from None
    v = _positive_int(text)
    if v > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"at most {MAX_SEEDS} seeds in one run, got {text!r}")
    return v


#: fields that only a shield of these kinds reads (given for another, they do nothing)
_SHIELD_ONLY = {"dmps": ("planner", "planner_slots"), "mps dmps": ("continuous", "disturbance")}


def not_applying(config, given: Sequence[str]) -> list[str]:
    """The given fields that the config's method does not use (one phrase each)."""
    out = []
    for shields, fields in _SHIELD_ONLY.items():
        for f in given:
            if (f in fields or (shields == "dmps" and f.startswith("planner_"))) \
                    and config.shield not in shields.split():
                out.append(f"--{f.replace('_', '-')} (only a {' or '.join(shields.split())} "
                           f"shield uses it; this run's shield is {config.shield})")
    if config.learner == "td3":
        out += [f"--{f.replace('_', '-')} (an on-policy option; the learner is td3)"
                for f in given if f.startswith(("ppo_", "lagrange_", "cpo_")) or f == "cost_limit"]
    return out


def _positive_int(text: str) -> int:
    v = _parse_int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------
def resolve(argv: Sequence[str] | None = None):
    """Parse and validate the command line without compiling anything. Returns
    ``(args, config, seeds, run_kwargs)``, or exits 2 with a message on bad input (0 for
    ``--list-envs``)."""
    from dmps_jax.envs.registry import canonical_name
    from dmps_jax.train import runner
    from dmps_jax.train.config import TrainConfig, make_config
    from experiments.cli import load_plugin_options

    load_plugin_options(argv, "python -m experiments.run")
    parser, names = build_parser()
    args = parser.parse_args(argv)
    if args.list_envs:
        print(benchmarks_help())
        parser.exit(0)
    overrides = overrides_from(args, names)
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    try:
        if args.resume is not None:
            run_dir = Path(args.resume)
            if args.run_dir is not None:
                parser.error("--resume and --run-dir are exclusive (--resume names the folder)")
            try:
                stored = runner.config_from_run(run_dir)
            except FileNotFoundError as e:
                parser.error(f"--resume: {e}")
            d = stored.to_dict()
            for key, opt in (("env", args.env), ("method", args.method),
                             ("profile", args.profile)):
                if opt is not None:
                    d[key] = canonical_name(opt) if key == "env" else opt
            if args.method is not None:      # the preset replaces the stored pair
                d.pop("learner"), d.pop("shield")
            d.update(overrides)
            allow = tuple(f.strip().replace("-", "_") for f in
                          (args.allow_config_change or "").split(",") if f.strip())
            bad = sorted(set(allow) - set(runner.SAFE_TO_CHANGE))
            if bad:
                parser.error(f"--allow-config-change: {', '.join(bad)} cannot change during a "
                             f"run (only {', '.join(runner.SAFE_TO_CHANGE)})")
            config, _ = runner.check_resume(run_dir, TrainConfig.from_dict(d), args.seeds,
                                            allow)
            seeds = args.seeds
            kwargs = dict(run_dir=run_dir, resume=True, allow_config_change=allow,
                          allow_setup_change=args.allow_setup_change)
        else:
            env = canonical_name(args.env or DEFAULT_ENV)
            config = make_config(env, method=args.method or DEFAULT_METHOD,
                                 profile=args.profile or DEFAULT_PROFILE, **overrides)
            seeds = args.seeds or 1
            kwargs = dict(out=args.out, run_dir=args.run_dir, resume=False)
            if args.allow_config_change or args.allow_setup_change:
                parser.error(f"--allow-{'config' if args.allow_config_change else 'setup'}"
                             "-change applies to --resume only")
            if args.run_dir is not None and (Path(args.run_dir) / runner.CONFIG_FILE).exists():
                parser.error(f"--run-dir {args.run_dir} already holds a run (use --resume)")
        ck = args.checkpoint_every
        if ck is not None or args.resume is None:
            runner.validate_checkpoint_every(config, ck)
        if args.stop_at_step is not None and args.stop_at_step % config.chunk_steps:
            parser.error(f"--stop-at-step must be a multiple of chunk_steps={config.chunk_steps}")
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    if args.tensorboard:
        try:
            import tensorboardX  # noqa: F401
        except ImportError:
            parser.error("--tensorboard needs tensorboardX (pip install tensorboardX)")
    for why in not_applying(config, overrides):
        print(f"warning: {why}: it has no effect", file=sys.stderr)
    kwargs.update(on_divergence=args.on_divergence)
    kwargs.update(checkpoint_every=args.checkpoint_every, keep_checkpoints=args.keep_checkpoints,
                  tensorboard=args.tensorboard, progress=not args.no_progress,
                  stop_at_step=args.stop_at_step)
    return args, config, seeds, kwargs


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code: 0 done (completed or ``--stop-at-step``),
    1 the run cannot go on (its folder is locked by another writer, no intact checkpoint, a
    failed save, a damaged metrics history: one line on stderr), 2 bad input (options, before
    anything is compiled; a learner option the learner refuses; a config.json that differs from
    the checkpoint's config; a state too large for memory), 3 the run diverged (non-finite
    losses or parameters; the summary says so), 128 + N after signal N (SIGTERM 143, SIGINT
    130: the run saved a checkpoint and says how to resume)."""
    from dmps_jax.train import runner
    from dmps_jax.train.loop import make_train

    with runner.DeferredSignals() as signals:   # `run` shares it: a signal from now on counts
        from experiments.cli import early_signal
        if early_signal() is not None or signals.received is not None:
            return _interrupted_before(early_signal() or signals.received)
        _, config, seeds, kwargs = resolve(argv)
        try:
            from dmps_jax.train.sharding import cli_mesh    # the seeds over the local devices
            kwargs["trainer"] = make_train(             # builds, compiles nothing
                config, mesh=cli_mesh(seeds, kwargs.get("run_dir") if kwargs.get("resume")
                                      else None))
        except (ValueError, TypeError) as e:
            print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}",
                  file=sys.stderr)
            return 2
        if signals.received is not None:
            return _interrupted_before(signals.received)
        return _run(runner, config, seeds, kwargs)


def _interrupted_before(signum) -> int:
    import signal
    name = signal.Signals(signum).name
    print(f"{name}: interrupted before training started (nothing was written)",
          file=sys.stderr)
    return 128 + int(signum)


def _run(runner, config, seeds, kwargs) -> int:
    try:
        result = runner.run(config, seeds, **kwargs)
    except runner.RunInterrupted as e:
        print(f"\n{e}", file=sys.stderr)
        return e.exit_code
    except runner.ConfigMismatchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (runner.RunError, runner.R.MetricsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except OSError as e:                # a read-only or vanished folder, a too long name
        print(f"error: {e.strerror or e}: {e.filename or ''}".rstrip(": "), file=sys.stderr)
        return 1
    if result.status == "diverged":
        print()
        print(result.summary_markdown)
        print(f"error: the run diverged: {runner.R.divergence_text(result.summary['divergence'])}"
              f"; results: {result.run_dir}", file=sys.stderr)
        return 3
    print()
    print(result.summary_markdown)
    line = comparison_line(result.summary, result.config)
    if line:
        print(line)
    state = "completed" if result.completed else f"stopped at step {result.summary['final_step']}"
    print(f"results ({state}): {result.run_dir}")
    return 0


#: the committed grids a finished run is compared with (`comparison_line`)
RESULTS = Path(__file__).resolve().parent / "results"


def comparison_line(summary: dict, config, results=RESULTS) -> str | None:
    """One line: this run's mean final return beside the committed grid's cells of the same
    benchmark, profile and step budget (``results/<profile>/cells.csv``: every method there,
    best first, mean +- std over its seeds, and the commit each came from), so a user sees at
    once where their run stands; None when the grid has no such cell."""
    import csv
    import statistics

    path = Path(results) / config.profile / "cells.csv"
    if not path.exists() or (summary.get("mean") or {}).get("return_mean") is None:
        return None
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if r["benchmark"] == config.env
                and r["profile"] == config.profile and int(r["steps"]) == config.total_steps]
    if not rows:
        return None
    by_method: dict[str, list] = {}
    for r in rows:
        by_method.setdefault(r["method"], []).append(r)
    parts, commits, seeds = [], set(), set()
    for method, cells in sorted(by_method.items(), key=lambda kv: -statistics.fmean(
            float(r["return_mean"]) for r in kv[1])):
        returns = [float(r["return_mean"]) for r in cells]
        spread = f" +- {statistics.pstdev(returns):.2f}" if len(returns) > 1 else ""
        parts.append(f"{method} {statistics.fmean(returns):.2f}{spread}")
        commits |= {r["commit"] for r in cells}
        seeds.add(len(cells))
    n = len(summary["seeds"])
    mine = f"{summary['mean']['return_mean']:.2f}"
    if n > 1:
        mine += f" +- {summary['std']['return_mean']:.2f} over {n} seeds"
    return (f"compare: this run ({config.method}) {mine}; the committed {config.profile} grid "
            f"on {config.env} at {config.total_steps:,} steps "
            f"({'/'.join(map(str, sorted(seeds)))} seeds, commit {', '.join(sorted(commits))}): "
            + ", ".join(parts) + f" (experiments/results/{config.profile}/tables.md)")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
