"""The paper's evaluation grid: benchmarks x methods x seeds at one profile, resumable.

    python -m experiments.reproduce --profile quick                        # 13 x 3 x 3 seeds
    python -m experiments.reproduce --profile paper --envs double-gates-point --methods td3,dmps
    python -m experiments.reproduce --profile quick --dry-run              # the plan and its ETA
    python -m experiments.reproduce --profile paper --ray HEAD:6379 --ray-gpus 0.5  # on Ray

Each cell (one benchmark and method, all seeds in one program) is an ordinary run folder
``<out>/<env>_<method>/`` trained by ``python -m experiments.run`` in its own worker process
(``--jobs N`` at a time, default one per core), with the cell's log in ``<out>/<env>_<method>/
worker.log``. The grid is resumable: a completed cell is skipped, a cell that was interrupted
resumes from its latest checkpoint, so a second call after a kill continues where the first
stopped and ends in the same tables (the runner resumes bit-exactly). SIGTERM or Ctrl-C: every
worker finishes its chunk in flight and saves a checkpoint before the grid exits; a second
signal stops the workers at once (as ``kill -9`` would: they resume from their previous
checkpoint). While it runs, one progress line covers the whole grid with an ETA; at the end
`experiments.report` writes the tables and learning curves from the cells (``--report-out``,
default ``<out>/report``). ``--ray [ADDRESS]``: each cell a Ray task instead, on a local Ray
cluster or the one at ADDRESS (`experiments.ray_grid`, ``docs/scaling.md``).

Every `TrainConfig` field can be overridden for all cells (``--hidden 16,16``, ``--steps 2000``);
the same overrides must be given to resume a grid. Bad input (an unknown benchmark or method, a
field value the config rejects, a cell folder holding a run with another config or other seeds,
a grid folder another live grid is working on) stops with a one-line error before anything runs.

Estimated times (``--dry-run`` and the ETA) come from measured wall times: completed cells of this
grid, then the committed ``experiments/results/<profile>/cells.csv``, per env-step and seed, for the
same benchmark and method if measured, else the same method on any benchmark.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "experiments" / "results"
LOG_FILE = "worker.log"
LOCK_FILE = "grid.lock"
WORKER_PID_FILE = "worker.pid"
#: the default rows: the paper's three methods (any preset or ``<learner>+<shield>`` is accepted)
METHODS = ("td3", "mps", "dmps")


class GridError(ValueError):
    """Bad grid input; the message is one line."""


@dataclasses.dataclass
class Cell:
    env: str
    method: str
    config: object           # TrainConfig
    seeds: list
    run_dir: Path
    overrides: dict = dataclasses.field(default_factory=dict)   # TrainConfig fields given
    status: str = "new"      # new | partial | completed
    step: int = 0
    estimate_s: float | None = None   # the whole cell's wall time, compilation included
    estimate_source: str = "unknown"
    compile_s: float | None = None    # of it, what a session pays before its first step counts

    @property
    def name(self) -> str:
        return self.run_dir.name

    @property
    def total(self) -> int:
        return int(self.config.total_steps)


# ------------------------------------------------------------------------------------------
# planning
# ------------------------------------------------------------------------------------------
def _split(text: str) -> list[str]:
    return [t for t in text.replace(" ", "").split(",") if t]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_pid(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def plan(envs: Sequence[str], methods: Sequence[str], seeds: int, profile: str,
         out: Path, overrides: dict, live_ok: bool = False) -> list[Cell]:
    """The grid's cells with their state on disk; `GridError` on bad input (``live_ok``: a
    cell a live worker is training is no error, for a dry run)."""
    from dmps_jax.envs.registry import BENCHMARKS, canonical_name
    from dmps_jax.train import runner
    from dmps_jax.train.config import make_config

    try:
        envs = [canonical_name(e) for e in envs] if envs else list(BENCHMARKS)
    except ValueError as e:
        raise GridError(f"--envs: {e}") from None
    from dmps_jax.train.config import resolve_method

    bad = []
    for m in methods:
        try:
            resolve_method(m)
        except ValueError:
            bad.append(m)
    if bad or not methods:
        raise GridError(f"--methods: unknown method(s) {', '.join(bad) or '(none)'}; "
                        f"choose from {', '.join(METHODS)}, ppo-lag, cpo or <learner>+<shield>")
    if len(set(envs)) != len(envs) or len(set(methods)) != len(methods):
        raise GridError("--envs / --methods: a name is given twice")
    seed_list = runner.seed_list(seeds)
    cells = []
    for env in envs:
        for method in methods:
            try:
                config = make_config(env, method=method, profile=profile, **overrides)
            except ValueError as e:
                raise GridError(f"{env} / {method}: {e}") from None
            run_dir = out / f"{env}_{method}"
            cells.append(load_state(Cell(env, method, config, seed_list, run_dir,
                                         dict(overrides)), live_ok))
    return cells


class GridLock:
    """An exclusive ``flock`` on ``<out>/grid.lock`` (atomic: of two drivers started at the same
    moment exactly one gets it; the OS drops it when its process dies), holding the driver's
    pid for the message of the refused one. `release` empties and removes the file. Raises
    `GridError` while another open file holds it."""

    def __init__(self, out: Path):
        import fcntl
        path = out / LOCK_FILE
        try:
            out.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:    # a read-only or unwritable folder: the grid cannot run there
            raise GridError(f"{out}: cannot take the grid lock ({e.strerror or e}); a grid "
                            "writes into its folder: copy it somewhere writable, or report it "
                            "with python -m experiments.report") from None
        os.close(fd)
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = os.read(fd, 64).decode("ascii", "replace").strip()
                os.close(fd)
                raise GridError(f"{out}: another grid (pid {pid or '?'}) is running in this "
                                "folder") from None
            try:                        # a holder that released removed the file: lock anew
                if os.stat(path).st_ino == os.fstat(fd).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode("ascii"))
        self.path, self._fd = path, fd

    def release(self) -> None:
        import fcntl
        if self._fd is not None:
            self.path.unlink(missing_ok=True)
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def check_lock(out: Path) -> None:
    """`GridError` when another live grid works in ``out`` (it holds `GridLock`)."""
    if (out / LOCK_FILE).exists():
        GridLock(out).release()


def load_state(cell: Cell, live_ok: bool = False) -> Cell:
    """Set ``cell.status`` / ``cell.step`` from its folder; `GridError` when the folder holds a
    run of another config or other seeds, or a live worker is training it."""
    from dmps_jax.train import results as R
    from dmps_jax.train import runner

    run_dir = cell.run_dir
    if not (run_dir / runner.CONFIG_FILE).exists():
        return cell
    try:
        stored = runner._config_dict(runner.config_from_run(run_dir))
        info = (R.read_json(run_dir / runner.RUN_FILE)
                if (run_dir / runner.RUN_FILE).exists() else {})
        if not isinstance(info, dict):
            raise ValueError(f"{runner.RUN_FILE} holds no JSON object")
    except (OSError, ValueError, TypeError) as e:      # torn or garbled, unreadable
        raise GridError(f"{run_dir}: cannot read its {runner.CONFIG_FILE} or {runner.RUN_FILE} "
                        f"({str(e).splitlines()[0] if str(e) else type(e).__name__}); repair "
                        "or remove the cell folder") from None
    diff = runner._config_diff(stored, runner._config_dict(cell.config))
    if diff:
        raise GridError(f"{run_dir} holds a run with another config ({diff[0]}); "
                        "use another --out or the same options")
    if info.get("seeds", cell.seeds) != cell.seeds:
        raise GridError(f"{run_dir} holds seeds {info['seeds']}, the grid asks for {cell.seeds}")
    worker = _read_pid(run_dir / WORKER_PID_FILE)
    if not live_ok and worker is not None and _pid_alive(worker) and (
            info.get("status") == "running"):
        raise GridError(f"{run_dir}: a worker (pid {worker}) is still training it")
    cell.status = "completed" if info.get("status") == "completed" else "partial"
    cell.step = int(info.get("step", 0))
    return cell


# ------------------------------------------------------------------------------------------
# time estimates from measured wall times
# ------------------------------------------------------------------------------------------
def measured_rates(out: Path, profile: str) -> dict:
    """``{(env, method): (seconds per env step per seed, source, compile seconds or None)}`` from
    completed cells of the grid in ``out`` and the committed
    ``experiments/results/<profile>/cells.csv`` (the grid's own win). A cell of this grid splits
    its wall time into the first chunk's excess over the steady rate (compilation: what every
    session of a cell pays again) and the steady rate of the other chunks; a committed cell's
    rate is its wall time over its steps (compilation spread over them: right for a cell of the
    same length, an underestimate for a much shorter one)."""
    from dmps_jax.train import results as R

    rates: dict = {}
    committed = RESULTS / profile / "cells.csv"
    if committed.exists():
        with open(committed, newline="") as fh:
            per_cell = {}
            for row in csv.DictReader(fh):
                if row.get("wall_time_s") and row.get("steps"):
                    per_cell[(row["benchmark"], row["method"])] = (
                        float(row["wall_time_s"]), int(row["steps"]), int(row["seeds"]))
        for key, (wall, steps, n) in per_cell.items():
            rates[key] = (wall / (steps * n), "committed", None)
    for summary in sorted(out.glob("*/summary.json")):
        s = R.read_json(summary)
        if not (s.get("completed") and s.get("profile") == profile and s.get("wall_time_s")):
            continue
        wall, total, n = s["wall_time_s"], s["total_steps"], len(s["seeds"])
        first, chunk = s.get("first_chunk_s"), _chunk_steps(summary.parent)
        if first is not None and chunk and total > chunk and wall > first:
            steady = (wall - first) / ((total - chunk) * n)
            rates[(s["env"], s["method"])] = (steady, "this grid",
                                              max(0.0, first - steady * chunk * n))
        else:
            rates[(s["env"], s["method"])] = (wall / (total * n), "this grid", None)
    return rates


def _chunk_steps(run_dir: Path) -> int | None:
    from dmps_jax.train import results as R
    try:
        return int(R.read_json(run_dir / "config.json")["chunk_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def estimate(cells: list[Cell], rates: dict) -> None:
    """Each cell's ``estimate_s`` (and ``compile_s`` where measured) from `measured_rates`: its
    own benchmark and method, else the slowest benchmark of its method; a method's compile time
    measured on any benchmark of this grid stands in for benchmarks without one."""
    by_method: dict = {}
    compile_by_method: dict = {}
    for (env, method), (r, _, comp) in rates.items():
        by_method.setdefault(method, []).append(r)
        if comp is not None:
            compile_by_method.setdefault(method, []).append(comp)
    for c in cells:
        if (c.env, c.method) in rates:
            r, src, comp = rates[(c.env, c.method)]
        elif by_method.get(c.method):
            r, src, comp = max(by_method[c.method]), "same method, slowest benchmark", None
        else:
            continue
        if comp is None and compile_by_method.get(c.method):
            comp = max(compile_by_method[c.method])
        c.compile_s = comp
        c.estimate_s = r * c.total * len(c.seeds) + (comp or 0.0)
        c.estimate_source = src + ("" if comp is None else f", compile {comp:.0f} s")


def _hms(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def _remaining_s(c: Cell, step: int) -> float | None:
    """The cell's remaining wall time at ``step``: the steps left at its rate, plus its
    compilation while this session of it has not finished a chunk (a resumed cell compiles
    again)."""
    if c.status == "completed":
        return 0.0
    if c.estimate_s is None:
        return None
    comp = c.compile_s or 0.0
    return (c.estimate_s - comp) * (1.0 - step / c.total) + (comp if step <= c.step else 0.0)


def print_plan(cells: list[Cell], jobs: int, profile: str) -> None:
    todo = [c for c in cells if c.status != "completed"]
    print(f"grid: {len(cells)} cells ({len(todo)} to run), profile {profile}, "
          f"seeds {cells[0].seeds if cells else []}, {jobs} worker(s)")
    print(f"{'cell':<34} {'status':<26} {'env steps x seeds':>17} {'estimate':>9}  source")
    total, unknown = 0.0, 0
    for c in cells:
        n = int(getattr(c.config, "num_envs", 1))   # on-policy: one trainer step = n env steps
        status = c.status if c.status != "partial" else f"resume from step {c.step * n:,}"
        rem = _remaining_s(c, c.step)
        if rem is None:
            unknown += 1
        else:
            total += rem
        print(f"{c.name:<34} {status:<26} {c.total * n:>11,} x {len(c.seeds)} {_hms(rem):>9}  "
              f"{'-' if c.status == 'completed' else c.estimate_source}")
    note = f" ({unknown} cell(s) without a measured rate not counted)" if unknown else ""
    print(f"estimated: {_hms(total)} of worker time, {_hms(total / max(jobs, 1))} wall with "
          f"{jobs} worker(s){note}")


# ------------------------------------------------------------------------------------------
# running
# ------------------------------------------------------------------------------------------
def _option_value(v) -> str:
    if isinstance(v, (tuple, list)):
        return ",".join(str(x) for x in v)
    return str(v)


def worker_command(cell: Cell, allow_setup_change: bool = False,
                   plugins: Sequence[str] = (), tensorboard: bool = False) -> list[str]:
    """The ``experiments.run`` command line of a cell: a new run, or ``--resume`` for a partial
    one (with ``--allow-setup-change`` when asked for); ``--plugin`` for each of ``plugins``;
    ``--tensorboard``: TensorBoard logs in the cell's ``tb/``."""
    cmd = [sys.executable, "-m", "experiments.run", "--no-progress"]
    if tensorboard:
        cmd.append("--tensorboard")
    for module in plugins:
        cmd += ["--plugin", module]
    if cell.status == "partial":
        return cmd + ["--resume", str(cell.run_dir)] + (
            ["--allow-setup-change"] if allow_setup_change else [])
    cmd += ["--env", cell.env, "--method", cell.method, "--profile", cell.config.profile,
            "--seeds", str(len(cell.seeds)), "--run-dir", str(cell.run_dir)]
    for k, v in cell.overrides.items():
        cmd += ["--steps" if k == "total_steps" else "--" + k.replace("_", "-"), _option_value(v)]
    return cmd


def _current_step(c: Cell) -> int:
    """The last step the cell's metrics reached (its train rows are written every chunk)."""
    path = c.run_dir / "metrics" / "train.jsonl"
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - 4096))
            lines = fh.read().decode(errors="ignore").splitlines()
        import json
        for line in reversed(lines):
            try:
                return int(json.loads(line)["step"])
            except (ValueError, KeyError):
                continue
    except OSError:
        pass
    return c.step


def progress_line(cells: list[Cell], shown: list[Cell], steps: dict, parallel: int,
                  done_before: int, failed: list, t0: float, where: str = "") -> str:
    """The grid's progress line: cells done (this call, failed), elapsed time, the ETA (the
    cells' remaining times, `_remaining_s`, spread over ``parallel`` workers; ``?`` while a cell
    has no estimate) and the step of each cell of ``shown`` (``steps``: ``{id(cell): step}``);
    ``where`` follows the ETA (e.g. " on Ray (4 cell slots)")."""
    rem = [_remaining_s(c, steps.get(id(c), c.step)) for c in cells]
    known = [r for r in rem if r is not None]
    eta = _hms(sum(known) / max(1, parallel)) if len(known) == len(rem) else "?"
    now = ", ".join(f"{c.name} {steps[id(c)]:,}/{c.total:,}" for c in shown)
    done = sum(c.status == "completed" for c in cells)
    return (f"grid {done}/{len(cells)} cells done ({done - done_before} this call"
            f"{f', {len(failed)} failed' if failed else ''}), elapsed "
            f"{_hms(time.monotonic() - t0)}, ETA {eta}{where} | {now}")


#: worker exit codes of a clean stop on a signal (SIGINT, SIGTERM: a checkpoint was saved)
INTERRUPTED_CODES = (128 + signal.SIGINT, 128 + signal.SIGTERM)


def record_exit(c: Cell, rc: int | None, failed: list, why: str = "") -> None:
    """A worker of cell ``c`` ended with exit code ``rc`` (None: it was lost; ``why`` says
    how): the cell is completed; or it was interrupted cleanly (`INTERRUPTED_CODES`:
    ``KeyboardInterrupt``, the grid stops as after its own Ctrl-C); or it failed (appended to
    ``failed``, one line with the last line of its log)."""
    if rc == 0:
        c.status, c.step = "completed", c.total
    elif rc in INTERRUPTED_CODES:
        c.status = "partial"
        print(f"\ncell {c.name} was interrupted (exit {rc}; its checkpoint resumes it)",
              file=sys.stderr)
        raise KeyboardInterrupt
    else:
        failed.append(c)
        if rc is not None:
            tail = (c.run_dir / LOG_FILE).read_text(errors="ignore").strip()
            why = f"exit {rc}: {tail.splitlines()[-1] if tail else ''}"
        print(f"\ncell {c.name} failed ({why})  [log: {c.run_dir / LOG_FILE}]",
              file=sys.stderr)


def run_grid(cells: list[Cell], jobs: int, out: Path, progress_every: float = 1.0,
             allow_setup_change: bool = False, plugins: Sequence[str] = (),
             tensorboard: bool = False) -> int:
    """Train the cells that are not completed, ``jobs`` worker processes at a time; returns
    the number of failed cells. A worker that stopped cleanly on a signal (`INTERRUPTED_CODES`:
    a Ctrl-C reaches the whole process group, also when this driver ignores it) counts as
    interrupted, not failed: no further cell starts, the others finish their chunk, and
    ``KeyboardInterrupt`` is raised as for a signal to the driver."""
    out.mkdir(parents=True, exist_ok=True)
    grid_lock = GridLock(out)
    pending = [c for c in cells if c.status != "completed"]
    running: dict = {}
    failed: list[Cell] = []
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + (
        [env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    tty = sys.stderr.isatty()
    t0, last_print = time.monotonic(), 0.0
    done_before = sum(c.status == "completed" for c in cells)

    def line() -> str:
        live = list(running.values())
        return progress_line(cells, live, {id(c): _current_step(c) for c in live},
                             min(jobs, len(pending) + len(running)), done_before, failed, t0)

    def stop(*_):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, stop)
    try:
        while pending or running:
            while pending and len(running) < jobs:
                c = pending.pop(0)
                c.run_dir.mkdir(parents=True, exist_ok=True)
                log = open(c.run_dir / LOG_FILE, "a")
                proc = subprocess.Popen(worker_command(c, allow_setup_change, plugins,
                                                       tensorboard),
                                        stdout=log,
                                        stderr=subprocess.STDOUT, env=env, cwd=REPO)
                log.close()
                (c.run_dir / WORKER_PID_FILE).write_text(str(proc.pid))
                running[proc] = c
            for proc in list(running):
                rc = proc.poll()
                if rc is None:
                    continue
                c = running.pop(proc)
                (c.run_dir / WORKER_PID_FILE).unlink(missing_ok=True)
                record_exit(c, rc, failed)
            if time.monotonic() - last_print >= (progress_every if tty else 30.0):
                last_print = time.monotonic()
                text = line()
                print(("\r" + text[:200].ljust(200)) if tty else text, file=sys.stderr,
                      end="" if tty else "\n", flush=True)
            time.sleep(0.2)
    except KeyboardInterrupt:
        # each worker finishes its chunk in flight (minutes at the paper profile), saves a
        # checkpoint and exits; a second signal stops them at once, like kill -9
        for proc in running:
            proc.terminate()
        if running:
            print("\ninterrupted: the workers finish their chunk in flight and save a "
                  "checkpoint; signal again to stop them at once", file=sys.stderr, flush=True)
        try:
            for proc in running:
                proc.wait()
        except KeyboardInterrupt:
            for proc in running:
                proc.kill()
                proc.wait()
        for c in running.values():
            (c.run_dir / WORKER_PID_FILE).unlink(missing_ok=True)
        print(f"\ninterrupted; run the same command again to continue the grid in {out}",
              file=sys.stderr)
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
        grid_lock.release()
    print(("\r" if tty else "") + line(), file=sys.stderr)
    return len(failed)


# ------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------
def build_parser() -> tuple[argparse.ArgumentParser, list[str]]:
    from dmps_jax.train.config import PROFILES, TrainConfig
    from experiments.run import OWN_OPTIONS, _field_choices, _positive_int, add_dataclass_options

    from experiments.cli import PLUGIN_HELP, ArgumentParser, folder
    p = ArgumentParser(
        prog="python -m experiments.reproduce",
        description="Run the paper's grid (benchmarks x methods x seeds) at a profile, "
                    "resumably, then write its tables and learning curves.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="", help="comma-separated benchmarks (default: all 13)")
    p.add_argument("--methods", default=",".join(METHODS),
                   help="comma-separated methods: presets (td3, mps, dmps, ppo-lag, cpo) or "
                        "<learner>+<shield>, e.g. ppo+dmps (default td3,mps,dmps)")
    p.add_argument("--seeds", type=_positive_int, default=3,
                   help="seeds per cell, 0..N-1 (default 3)")
    p.add_argument("--profile", default="quick", choices=PROFILES, help="default quick")
    p.add_argument("--steps", type=_positive_int, default=None,
                   help="env steps per seed (default: the profile's)")
    p.add_argument("--jobs", type=_positive_int, default=os.cpu_count() or 1,
                   help="worker processes (default: one per core)")
    p.add_argument("--out", default=None, type=folder,
                   help="grid folder (default runs/grid_<profile>)")
    p.add_argument("--report-out", default=None, type=folder,
                   help="where the report goes at the end (default <out>/report)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and its estimate")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run each cell as a Ray task (experiments.ray_grid) on the cluster at "
                        "ADDRESS (host:port, ray://host:port or auto), without ADDRESS on a "
                        "local Ray cluster started here; --jobs does not apply")
    p.add_argument("--ray-cpus", type=float, default=1.0, metavar="N",
                   help="CPUs one cell's Ray task asks for (default 1)")
    p.add_argument("--ray-gpus", type=float, default=0.0, metavar="F",
                   help="GPUs one cell's Ray task asks for, fractions allowed (default 0)")
    p.add_argument("--ray-retries", type=_positive_int, default=3, metavar="N",
                   help="times Ray retries a cell whose worker died (default 3)")
    p.add_argument("--tensorboard", action="store_true",
                   help="TensorBoard logs in every cell's tb/ (the tensorboard extra; view the "
                        "grid with tensorboard --logdir OUT)")
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                   help=PLUGIN_HELP + " (passed on to every cell)")
    p.add_argument("--allow-setup-change", action="store_true",
                   help="resume partial cells although the package code, jax, the backend or "
                        "the rounding setting changed (experiments.run --allow-setup-change)")
    names = add_dataclass_options(
        p, TrainConfig, skip=tuple(OWN_OPTIONS) + ("seed_mode", "learner", "shield"),
        help_map=TrainConfig.field_help(), choices=_field_choices(),
        title="TrainConfig overrides for every cell (default: the profile's)")
    return p, names


def main(argv: Sequence[str] | None = None) -> int:
    from experiments.run import overrides_from

    from experiments.cli import load_plugin_options
    plugins = load_plugin_options(argv, "python -m experiments.reproduce")
    parser, names = build_parser()
    args = parser.parse_args(argv)
    overrides = overrides_from(args, names)
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    out = Path(args.out or f"runs/grid_{args.profile}").resolve()
    try:
        if not args.dry_run:
            check_lock(out)
        cells = plan(_split(args.envs), _split(args.methods), args.seeds, args.profile, out,
                     overrides, live_ok=args.dry_run)
    except GridError as e:
        parser.exit(2, f"error: {e}\n")
    estimate(cells, measured_rates(out, args.profile))
    print_plan(cells, args.jobs, args.profile)
    if args.dry_run:
        return 0
    try:
        if args.ray is not None:        # the cells as Ray tasks (experiments.ray_grid)
            from experiments import ray_grid
            try:
                failed = ray_grid.run_grid_ray(
                    cells, out, args.ray or None, args.ray_cpus, args.ray_gpus,
                    args.ray_retries, allow_setup_change=args.allow_setup_change,
                    plugins=plugins, tensorboard=args.tensorboard)
            except ray_grid.GridError as e:     # experiments.reproduce's, also under -m
                parser.exit(2, f"error: {e}\n")
        else:
            failed = run_grid(cells, args.jobs, out, allow_setup_change=args.allow_setup_change,
                              plugins=plugins, tensorboard=args.tensorboard)
    except KeyboardInterrupt:
        return 130
    except GridError as e:              # another driver took the lock since the check
        parser.exit(2, f"error: {e}\n")
    from experiments import report
    report_out = Path(args.report_out) if args.report_out else out / "report"
    report.main([str(out), "--out", str(report_out)])
    return 1 if failed else 0


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
