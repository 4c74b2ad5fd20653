"""What a training run leaves on disk: metrics rows, the summary table, plots and provenance.

Layout of a results folder (written by `dmps_jax.train.runner.run`)::

    <run>/config.json          the TrainConfig (``TrainConfig.to_dict()``) plus the seeds
    <run>/provenance.json      package versions, backend, device, CPU count, git commit, command
    <run>/metrics/eval.jsonl   one row per evaluation per seed
    <run>/metrics/episodes.jsonl  one row per finished training episode per seed
    <run>/metrics/train.jsonl  one row per chunk per seed (shield triggers / unsafe steps / losses)
    <run>/summary.json, summary.md   final evaluation per seed, mean +- std over seeds
    <run>/plots/*.png          learning curves (mean over seeds, min-max band)
    <run>/checkpoints/<step>/  orbax checkpoints of the full TrainState (never committed)
    <run>/tb/                  TensorBoard logs (``tensorboard=True``)

Row fields (all per seed; ``step`` is the global env step at the end of the chunk that produced
the row, so rows can be cut back to a checkpoint on resume):

- eval: ``step, seed, return_mean, return_std, length, triggers_per_episode,
  unsafe_per_episode`` (means over the evaluation episodes)
- episodes: ``step, seed, return, length, triggers, unsafe``
- train: ``step, seed, triggers, unsafe, episodes, critic_loss, actor_loss`` (counts in the chunk)

Nothing here needs the trainer: the functions take host (numpy) arrays or row dicts.
"""
from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import math
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

EVAL_FILE = "metrics/eval.jsonl"
EPISODES_FILE = "metrics/episodes.jsonl"
TRAIN_FILE = "metrics/train.jsonl"
METRIC_FILES = (EVAL_FILE, EPISODES_FILE, TRAIN_FILE)

#: distributions whose versions go into provenance.json
PROVENANCE_PACKAGES = (
    "jax", "jaxlib", "flax", "optax", "chex", "orbax-checkpoint", "numpy",
    "matplotlib", "tensorboardX", "tqdm", "dmps-jax",
)


# ------------------------------------------------------------------------------------------
# JSON helpers
# ------------------------------------------------------------------------------------------
def to_jsonable(obj: Any) -> Any:
    """``obj`` with numpy / jax scalars and arrays, tuples and paths turned into JSON types.
    Non-finite floats become ``None`` (JSON has no NaN)."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        return to_jsonable(arr.item() if arr.ndim == 0 else arr.tolist())
    return obj


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def read_json(path: str | os.PathLike) -> Any:
    return json.loads(Path(path).read_text())


# ------------------------------------------------------------------------------------------
# JSONL metrics
# ------------------------------------------------------------------------------------------
class JsonlWriter:
    """Append rows to a ``.jsonl`` file, one JSON object a line, flushed after every batch so a
    killed run keeps every row written before it died."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a", encoding="utf-8")

    def write(self, rows: Iterable[Mapping[str, Any]]) -> int:
        n = 0
        for row in rows:
            self._fh.write(json.dumps(to_jsonable(row)) + "\n")
            n += 1
        self._fh.flush()
        return n

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """All rows of a ``.jsonl`` file; a missing file is empty, and a torn last line (a run
    killed mid-write) is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def truncate_jsonl(path: str | os.PathLike, max_step: int) -> int:
    """Keep only the rows with ``step <= max_step`` (what a resumed run must start from);
    returns the number of rows kept. Atomic."""
    path = Path(path)
    rows = [r for r in read_jsonl(path) if int(r.get("step", 0)) <= max_step]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")
    os.replace(tmp, path)
    return len(rows)


# ------------------------------------------------------------------------------------------
# ChunkMetrics (host numpy) -> rows
# ------------------------------------------------------------------------------------------
def _f(x) -> float:
    return float(np.asarray(x))


def eval_rows(metrics: Mapping[str, Any], seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/eval.jsonl`` from one chunk's `ChunkMetrics` (empty unless
    ``eval_ran``)."""
    if not bool(np.asarray(metrics["eval_ran"])):
        return []
    step = int(np.asarray(metrics["step"]))
    rows = []
    for i, seed in enumerate(seeds):
        rows.append({
            "step": step, "seed": int(seed),
            "return_mean": _f(metrics["eval_return_mean"][i]),
            "return_std": _f(metrics["eval_return_std"][i]),
            "length": _f(metrics["eval_length"][i]),
            "triggers_per_episode": _f(metrics["eval_triggers"][i]),
            "unsafe_per_episode": _f(metrics["eval_unsafe"][i]),
        })
    return rows


def episode_rows(metrics: Mapping[str, Any], seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/episodes.jsonl``: the training episodes that ended in the chunk."""
    step = int(np.asarray(metrics["step"]))
    mask = np.asarray(metrics["episode_mask"]).astype(bool)
    ret = np.asarray(metrics["episode_return"])
    length = np.asarray(metrics["episode_length"])
    trig = np.asarray(metrics["episode_triggers"])
    unsafe = np.asarray(metrics["episode_unsafe"])
    rows = []
    for i, seed in enumerate(seeds):
        for j in np.flatnonzero(mask[i]):
            rows.append({
                "step": step, "seed": int(seed), "return": float(ret[i, j]),
                "length": int(length[i, j]), "triggers": int(trig[i, j]),
                "unsafe": int(unsafe[i, j]),
            })
    return rows


def train_rows(metrics: Mapping[str, Any], seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/train.jsonl``: per-chunk counts and losses per seed."""
    step = int(np.asarray(metrics["step"]))
    mask = np.asarray(metrics["episode_mask"]).astype(bool)
    rows = []
    for i, seed in enumerate(seeds):
        rows.append({
            "step": step, "seed": int(seed),
            "triggers": int(np.asarray(metrics["train_triggers"][i])),
            "unsafe": int(np.asarray(metrics["train_unsafe"][i])),
            "episodes": int(mask[i].sum()),
            "critic_loss": _f(metrics["critic_loss"][i]),
            "actor_loss": _f(metrics["actor_loss"][i]),
        })
    return rows


# ------------------------------------------------------------------------------------------
# Summary
# ------------------------------------------------------------------------------------------
#: (key, header, format) of the summary table's columns
SUMMARY_COLUMNS = (
    ("return_mean", "return", "{:.2f}"),
    ("triggers_per_episode", "triggers / ep", "{:.2f}"),
    ("eval_unsafe_total", "unsafe (eval)", "{:.0f}"),
    ("train_unsafe_total", "unsafe (train)", "{:.0f}"),
    ("train_triggers_total", "triggers (train)", "{:.0f}"),
    ("length", "length", "{:.1f}"),
)


def summarize(evals: Sequence[Mapping], trains: Sequence[Mapping], seeds: Sequence[int],
              eval_episodes: int, info: Mapping[str, Any] | None = None) -> dict:
    """The run's summary: the final evaluation per seed and mean / std over seeds of
    return, shield triggers per episode, and unsafe steps in training and evaluation (totals).

    ``evals`` / ``trains`` are the rows of ``eval.jsonl`` / ``train.jsonl``."""
    per_seed = []
    for seed in seeds:
        ev = sorted((r for r in evals if r["seed"] == seed), key=lambda r: r["step"])
        tr = [r for r in trains if r["seed"] == seed]
        row: dict[str, Any] = {"seed": int(seed)}
        if ev:
            last = ev[-1]
            row.update({
                "step": last["step"], "return_mean": last["return_mean"],
                "return_std": last["return_std"], "length": last["length"],
                "triggers_per_episode": last["triggers_per_episode"],
                "unsafe_per_episode": last["unsafe_per_episode"],
            })
        else:
            row.update({k: None for k in ("step", "return_mean", "return_std", "length",
                                          "triggers_per_episode", "unsafe_per_episode")})
        row["eval_unsafe_total"] = int(round(sum(
            (r["unsafe_per_episode"] or 0.0) * eval_episodes for r in ev)))
        row["train_unsafe_total"] = int(sum(r["unsafe"] for r in tr))
        row["train_triggers_total"] = int(sum(r["triggers"] for r in tr))
        row["train_episodes"] = int(sum(r["episodes"] for r in tr))
        row["evaluations"] = len(ev)
        per_seed.append(row)
    keys = [k for k in per_seed[0] if k != "seed"] if per_seed else []
    mean, std = {}, {}
    for k in keys:
        vals = [r[k] for r in per_seed if r[k] is not None]
        if vals:
            mean[k] = float(np.mean(vals))
            std[k] = float(np.std(vals))
        else:
            mean[k] = std[k] = None
    out = dict(info or {})
    out.update({"seeds": [int(s) for s in seeds], "eval_episodes": int(eval_episodes),
                "per_seed": per_seed, "mean": mean, "std": std})
    return out


def _fmt(fmt: str, v) -> str:
    return "-" if v is None else fmt.format(v)


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """The summary as a Markdown table: one row per seed, then mean +- std over seeds."""
    title = " / ".join(str(summary[k]) for k in ("env", "method", "profile") if k in summary)
    lines = []
    if title:
        lines.append(f"### {title}")
        lines.append("")
    bits = []
    if summary.get("final_step") is not None:
        bits.append(f"{summary['final_step']:,} env steps")
    bits.append(f"{len(summary['seeds'])} seed(s)")
    bits.append(f"final evaluation over {summary['eval_episodes']} episodes")
    if summary.get("wall_time_s") is not None:
        bits.append(f"wall time {summary['wall_time_s']:.1f} s")
    if summary.get("env_steps_per_s") is not None:
        bits.append(f"{summary['env_steps_per_s']:.0f} env-steps/s")
    lines.append(", ".join(bits))
    lines.append("")
    header = ["seed"] + [h for _, h, _ in SUMMARY_COLUMNS]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for r in summary["per_seed"]:
        cells = [str(r["seed"])]
        for key, _, fmt in SUMMARY_COLUMNS:
            v = r.get(key)
            if key == "return_mean" and v is not None and r.get("return_std") is not None:
                cells.append(f"{fmt.format(v)} +- {fmt.format(r['return_std'])}")
            else:
                cells.append(_fmt(fmt, v))
        lines.append("| " + " | ".join(cells) + " |")
    cells = ["mean +- std"]
    for key, _, fmt in SUMMARY_COLUMNS:
        m, s = summary["mean"].get(key), summary["std"].get(key)
        cells.append("-" if m is None else f"{fmt.format(m)} +- {fmt.format(s)}")
    lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("return: final evaluation's mean return (per seed +- std over its episodes); "
                 "triggers / ep: shield triggers per evaluation episode; unsafe (eval): unsafe "
                 "steps summed over all evaluations; unsafe / triggers (train): totals over all "
                 "training steps.")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------
# Plots
# ------------------------------------------------------------------------------------------
def _curves(evals: Sequence[Mapping], key: str):
    """(steps, values[S, T], seeds) for the evaluation steps every seed has."""
    seeds = sorted({r["seed"] for r in evals})
    by = {(r["seed"], r["step"]): r.get(key) for r in evals}
    steps = sorted({r["step"] for r in evals})
    steps = [t for t in steps if all((s, t) in by for s in seeds)]
    vals = np.array([[np.nan if by[(s, t)] is None else by[(s, t)] for t in steps]
                     for s in seeds], dtype=float)
    return np.asarray(steps), vals, seeds


def plot_learning_curves(evals: Sequence[Mapping], out_dir: str | os.PathLike,
                         title: str = "") -> list[Path]:
    """Write ``eval_return.png``, ``eval_triggers.png`` and ``learning_curves.png`` (those two
    panels and the unsafe steps per episode beside them) under ``out_dir``: mean over seeds, a
    min-max band and the per-seed curves.
    Returns the paths written (none if there are no evaluation rows)."""
    if not evals:
        return []
    from matplotlib.figure import Figure   # no pyplot: never touches the global backend

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    panels = (("return_mean", "evaluation return", "eval_return.png"),
              ("triggers_per_episode", "shield triggers per episode", "eval_triggers.png"))
    unsafe_panel = ("unsafe_per_episode", "unsafe steps per episode", None)

    def draw(ax, key, label):
        steps, vals, seeds = _curves(evals, key)
        if len(steps) == 0:
            return
        with np.errstate(all="ignore"):
            mean = np.nanmean(vals, axis=0)
            lo, hi = np.nanmin(vals, axis=0), np.nanmax(vals, axis=0)
        if len(seeds) > 1:
            for v in vals:
                ax.plot(steps, v, color="C0", alpha=0.25, lw=0.8)
            ax.fill_between(steps, lo, hi, color="C0", alpha=0.2, label="min-max over seeds")
        ax.plot(steps, mean, color="C0", lw=2, marker="o" if len(steps) < 30 else None,
                ms=3, label=f"mean over {len(seeds)} seed(s)")
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)

    written = []
    for key, label, name in panels:
        fig = Figure(figsize=(6, 4), dpi=100)
        ax = fig.add_subplot()
        draw(ax, key, label)
        if title:
            ax.set_title(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(out_dir / name)
        written.append(out_dir / name)
    fig = Figure(figsize=(16, 4), dpi=100)
    axes = fig.subplots(1, 3)
    for ax, (key, label, _) in zip(axes, panels + (unsafe_panel,)):
        draw(ax, key, label)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "learning_curves.png")
    written.append(out_dir / "learning_curves.png")
    return written


# ------------------------------------------------------------------------------------------
# Provenance
# ------------------------------------------------------------------------------------------
def package_versions(names: Sequence[str] = PROVENANCE_PACKAGES) -> dict[str, str | None]:
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_info(path: str | os.PathLike | None = None) -> dict[str, Any]:
    """``{"commit", "dirty", "branch", "modified_files", "untracked_files"}`` of the git checkout
    holding ``path`` (this package by default). ``dirty``: tracked changes or untracked
    (non-ignored) files, either of which may change results. ``None`` values when it is not a git
    checkout or git is missing."""
    path = Path(path) if path is not None else Path(__file__).resolve().parent
    def git(*args):
        return subprocess.run(["git", "-C", str(path), *args], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        status = [ln for ln in git("status", "--porcelain").splitlines() if ln.strip()]
        untracked = sum(ln.startswith("??") for ln in status)
        branch = git("rev-parse", "--abbrev-ref", "HEAD")
        return {"commit": commit, "dirty": bool(status), "branch": branch,
                "modified_files": len(status) - untracked, "untracked_files": untracked}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "branch": None, "modified_files": None,
                "untracked_files": None}


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _usable_cpus() -> int | None:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count()


def _load_average() -> list[float] | None:
    """1/5/15-minute load averages (other work on the machine skews timings)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def device_info() -> dict[str, Any]:
    """JAX backend and devices (imports jax)."""
    import jax
    devs = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_count": len(devs),
        "devices": sorted({f"{d.platform}:{getattr(d, 'device_kind', '?')}" for d in devs}),
        "x64": bool(jax.config.read("jax_enable_x64")),
    }


def provenance(command: Sequence[str] | str | None = None, **extra: Any) -> dict[str, Any]:
    """Where and with what a result was produced: package versions, Python, platform, JAX
    backend and device, CPU model and count, git commit (dirty flag), command line, time, and
    any ``extra`` fields (e.g. ``wall_time_s``)."""
    if command is None:
        command = list(getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv])
    if not isinstance(command, str):
        command = shlex.join(str(c) for c in command)
    out: dict[str, Any] = {
        "created": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": command,
        "cwd": os.getcwd(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
        **device_info(),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_usable": _usable_cpus(),
        "load_average": _load_average(),
        "git": git_info(),
        "env_vars": {k: os.environ[k] for k in ("XLA_FLAGS", "JAX_PLATFORMS",
                                                  "JAX_ENABLE_X64", "CUDA_VISIBLE_DEVICES")
                     if k in os.environ},
    }
    out.update(extra)
    return out


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process in MiB (Linux/macOS)."""
    try:
        import resource
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return rss / 1024.0 if sys.platform != "darwin" else rss / (1024.0 * 1024.0)
    except (ImportError, OSError):
        return None


# ------------------------------------------------------------------------------------------
# TensorBoard
# ------------------------------------------------------------------------------------------
class TensorBoardLogger:
    """Scalars per seed into ``<run>/tb`` with tensorboardX (``pip install tensorboardX``)."""

    def __init__(self, log_dir: str | os.PathLike):
        try:
            from tensorboardX import SummaryWriter
        except ImportError as e:  # pragma: no cover - optional dependency
            raise ImportError("tensorboard=True needs tensorboardX: pip install tensorboardX") from e
        self.writer = SummaryWriter(str(log_dir))

    def log(self, evals: Sequence[Mapping], episodes: Sequence[Mapping],
            trains: Sequence[Mapping]) -> None:
        w = self.writer
        for r in evals:
            for k in ("return_mean", "return_std", "length", "triggers_per_episode",
                      "unsafe_per_episode"):
                if r.get(k) is not None:
                    w.add_scalar(f"eval/{k}/seed{r['seed']}", r[k], r["step"])
        for r in trains:
            for k in ("triggers", "unsafe", "critic_loss", "actor_loss"):
                if r.get(k) is not None:
                    w.add_scalar(f"train/{k}/seed{r['seed']}", r[k], r["step"])
        by_seed: dict[int, list] = {}
        for r in episodes:
            by_seed.setdefault(r["seed"], []).append(r)
        for seed, rows in by_seed.items():
            step = rows[-1]["step"]
            w.add_scalar(f"episode/return/seed{seed}", float(np.mean([r["return"] for r in rows])),
                         step)
            w.add_scalar(f"episode/length/seed{seed}", float(np.mean([r["length"] for r in rows])),
                         step)

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()
