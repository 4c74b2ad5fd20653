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
- train: ``step, seed, triggers, unsafe, fallback_uncertified, no_slot, plan_rejected, episodes,
  episode_cost, reasons, plan_first_certified, plan_score, learner`` (counts in the chunk;
  ``fallback_uncertified``: steps whose shield fallback was not certified, 0 whenever the
  guarantee holds; ``no_slot``: triggers that found no free planner slot and ran the backup;
  ``plan_rejected`` (absent in rows written before it existed, read as 0): planner first
  actions the shield's re-check rejected, the backup ran instead; ``fallback_time_limited``
  (absent in older rows): steps whose fallback is certified only until the episode's time
  limit (robust shields; ``docs/robust.md``); ``model_outside`` (only in runs on a mismatched
  true system, ``config.true_system``): steps whose true successor left the box the shield
  certified (``docs/model_error.md``);
  ``episode_cost``: mean safety cost of the episodes that ended in the chunk,
  a step costing 1 when the state it enters is unsafe; ``reasons``: ``{reason name: count}``
  of the shield's checks of the proposals; ``plan_*``: the DMPS planner's statistics, see
  `dmps_jax.train.loop.ChunkMetrics`; ``learner``: ``{metric: value}``, the learner's own
  update metrics, e.g. TD3's ``critic_loss`` and ``actor_loss``; ``shield`` (only for a shield
  with ``metric_names``): ``{metric: value}``, the shield's own, `Shield.step_metrics`)

Every row a current runner writes ends with ``crc32``, the CRC-32 of the row's bytes without it
(`with_checksum`); readers check it and drop it from the rows they return (`scan_jsonl`).

Nothing here needs the trainer: the functions take host (numpy) arrays or row dicts.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib.metadata
import json
import math
import os
import platform
import re
import shlex
import subprocess
import sys
import zlib
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from dmps_jax.shield.recoverable import REASONS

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
class MetricsError(ValueError):
    """A metrics file or history that cannot be trusted; the message is one line naming the file
    (and line) and what is wrong."""


#: the fields of each metrics file's rows, in order; ``int`` fields hold non-negative integers,
#: the others numbers or null (a NaN or inf written as JSON null)
ROW_FIELDS = {
    EVAL_FILE: {"step": int, "seed": int, "return_mean": float, "return_std": float,
                "length": float, "triggers_per_episode": float, "unsafe_per_episode": float},
    EPISODES_FILE: {"step": int, "seed": int, "return": float, "length": int, "triggers": int,
                    "unsafe": int},
    TRAIN_FILE: {"step": int, "seed": int, "triggers": int, "unsafe": int,
                 "fallback_uncertified": int, "no_slot": int, "episodes": int,
                 "episode_cost": float,
                 "reasons": dict, "plan_first_certified": float, "plan_score": float,
                 "learner": dict},
}


#: fields added to a file's rows after runs were already written: a row may lack them (an older
#: run's row, read as 0 by the summary), and has them when a current trainer wrote it
OPTIONAL_ROW_FIELDS = {TRAIN_FILE: {"plan_rejected": int, "fallback_time_limited": int,
                                    "model_outside": int,
                                    # a shield's own metrics (`Shield.metric_names`), when any
                                    "shield": dict}}


def _row_fields(path: Path) -> tuple[dict, dict] | None:
    """``(fields, optional_fields)`` of a metrics file's rows, None for another file."""
    for name, fields in ROW_FIELDS.items():
        if path.name == Path(name).name:
            return fields, OPTIONAL_ROW_FIELDS.get(name, {})
    return None


def _row_problem(row: Any, fields: tuple[dict, dict] | None) -> str | None:
    """Why ``row`` is not a valid row of a file with ``fields`` = ``(required, optional)``
    (`_row_fields`; None if it is)."""
    if not isinstance(row, dict):
        return f"not a JSON object ({type(row).__name__})"
    if fields is None:
        return None
    required, optional = fields
    fields = {**required, **optional}
    if not set(required) <= set(row) <= set(fields):
        missing, extra = sorted(set(required) - set(row)), sorted(set(row) - set(fields))
        return ("fields " + (f"missing {missing}" if missing else "")
                + (" and " if missing and extra else "") + (f"unexpected {extra}" if extra else ""))
    for k, tp in fields.items():
        if k not in row:
            continue
        v = row[k]
        if tp is int:
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                return f"{k}={v!r} is not a non-negative integer"
        elif tp is dict:
            if not isinstance(v, dict) or any(
                    x is not None and (not isinstance(x, (int, float)) or isinstance(x, bool))
                    for x in v.values()):
                return f"{k}={v!r} is not an object of numbers"
        elif v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
            return f"{k}={v!r} is not a number"
    return None


#: the field a row's checksum is written in: the CRC-32 (8 hex digits) of the row's bytes without
#: it, appended as the row's last field (``{..., "crc32": "1a2b3c4d"}``)
CRC_FIELD = "crc32"
_CRC_TAIL = re.compile(rb'^(.*), "' + CRC_FIELD.encode() + rb'": "([0-9a-f]{8})"\}$', re.S)


def with_checksum(line: str) -> str:
    """A row's JSON text (one object, no newline) with its `CRC_FIELD` appended."""
    crc = zlib.crc32(line.encode("utf-8"))
    return f'{line[:-1]}, "{CRC_FIELD}": "{crc:08x}"}}'


@dataclasses.dataclass
class JsonlScan:
    """What `scan_jsonl` found: the valid ``rows`` (without their checksum field) with their
    1-based ``lines`` and raw bytes ``raw``, ``problems`` (one line each, ``"<file> line N:
    ..."``) for every damaged line, ``torn_tail``: the last line lacks its newline (a writer died
    in the middle of an append), and ``unchecked``: rows written before rows carried checksums
    (an older run: a change to them cannot be detected)."""

    rows: list[dict]
    lines: list[int]
    problems: list[str]
    torn_tail: bool
    unchecked: int = 0
    raw: list[bytes] = dataclasses.field(default_factory=list)


def scan_jsonl(path: str | os.PathLike) -> JsonlScan:
    """Read a ``.jsonl`` metrics file and validate every line (a JSON object; for the three
    metrics files exactly the fields of `ROW_FIELDS` with their types, plus any of
    `OPTIONAL_ROW_FIELDS`; and its `CRC_FIELD` checksum, which must match the row's bytes). A
    row without a checksum is accepted (counted in ``unchecked``) only before the first row
    that has one (an older run, resumed by a current runner). A missing file is empty.
    An unterminated last line is reported as a problem *and* flagged ``torn_tail``."""
    path = Path(path)
    if not path.exists():
        return JsonlScan([], [], [], False)
    fields = _row_fields(path)
    data = path.read_bytes()
    torn = bool(data) and not data.endswith(b"\n")
    rows, lines, problems, raws = [], [], [], []
    unchecked, checked = 0, False
    chunks = data.split(b"\n")
    if not torn:
        chunks = chunks[:-1]                    # the empty string after the final newline
    for i, raw in enumerate(chunks, start=1):
        where = f"{path} line {i}"
        if torn and i == len(chunks):
            problems.append(f"{where}: torn row (no newline at the end of the file)")
            continue
        m = _CRC_TAIL.match(raw)
        body = m.group(1) + b"}" if m else raw
        try:
            row = json.loads(body.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            problems.append(f"{where}: not valid JSON ({e.__class__.__name__}: {e})"
                            if raw.strip() else f"{where}: empty line")
            continue
        why = _row_problem(row, fields)
        if why is None and m is None:
            if CRC_FIELD.encode() in raw:
                why = f"its {CRC_FIELD} checksum field is damaged"
            elif checked:
                why = (f"no {CRC_FIELD} checksum (every row after the first checksummed one "
                       "has one)")
            else:
                unchecked += 1
        elif why is None and zlib.crc32(body) != int(m.group(2), 16):
            why = (f"the row differs from its {CRC_FIELD} checksum (changed after it was "
                   "written)")
        if m is not None:
            checked = True
        if why is not None:
            problems.append(f"{where}: {why}")
            continue
        rows.append(row)
        lines.append(i)
        raws.append(raw)
    return JsonlScan(rows, lines, problems, torn, unchecked, raws)


def unchecked_notice(run_dir: str | os.PathLike) -> str | None:
    """One line when metrics rows of ``run_dir`` were written without checksums (a run folder
    from before they existed), else None."""
    run_dir = Path(run_dir)
    n = {f: scan_jsonl(run_dir / f).unchecked for f in METRIC_FILES}
    if not any(n.values()):
        return None
    return (f"note: {run_dir}: {sum(n.values())} metrics row(s) were written before rows carried "
            f"checksums; a change to them cannot be detected")


def problems_line(problems: Sequence[str]) -> str:
    """The first problem, and how many more there are, in one line."""
    more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
    return problems[0] + more


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """All rows of a ``.jsonl`` metrics file (a missing file is empty); any damaged line,
    including a torn last one, raises `MetricsError` naming the file and line."""
    scan = scan_jsonl(path)
    if scan.problems:
        raise MetricsError(problems_line(scan.problems))
    return scan.rows


class JsonlWriter:
    """Append rows to a ``.jsonl`` file, one JSON object a line. Each `write` appends its whole
    lines in one ``write(2)`` (repeated only for a partial write) followed by ``fsync``, so rows
    that `write` returned from survive a crash or a power cut. A crash inside the call can leave at most an unterminated last line, which
    `truncate_jsonl` (resume) removes and `scan_jsonl` reports; a failed write (disk full) is
    cut back to the previous end of the file before the ``OSError`` propagates, so no partial row
    remains. Opening a file whose last line is torn raises `MetricsError`."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        size = os.fstat(self._fd).st_size
        if size:
            with open(self.path, "rb") as fh:
                fh.seek(size - 1)
                if fh.read(1) != b"\n":
                    os.close(self._fd)
                    raise MetricsError(f"{self.path}: the last row is torn (no final newline); "
                                       "resume cuts it off")

    def write(self, rows: Iterable[Mapping[str, Any]]) -> int:
        data = "".join(with_checksum(json.dumps(to_jsonable(row))) + "\n"
                       for row in rows).encode("utf-8")
        if not data:
            return 0
        end = os.fstat(self._fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            os.fsync(self._fd)
        except OSError:
            os.ftruncate(self._fd, end)
            raise
        return data.count(b"\n")

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclasses.dataclass
class Truncation:
    """What `truncate_jsonl` did: ``kept`` rows, ``dropped`` rows after ``max_step``, and
    ``torn_tail`` (an unterminated last line was cut off)."""

    kept: int
    dropped: int
    torn_tail: bool


def truncate_jsonl(path: str | os.PathLike, max_step: int) -> Truncation:
    """Keep only the rows with ``step <= max_step`` (what a resumed run must start from) and cut
    off an unterminated last line (a writer killed mid-append). Any other damaged line raises
    `MetricsError` (file and line) and leaves the file as it was. Atomic (temp file, fsync,
    rename); a missing file becomes an empty one."""
    path = Path(path)
    scan = scan_jsonl(path)
    damage = scan.problems[:-1] if scan.torn_tail else scan.problems
    if damage:
        raise MetricsError(problems_line(damage))
    rows = [raw for r, raw in zip(scan.rows, scan.raw) if r["step"] <= max_step]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        for raw in rows:                        # the rows' bytes as written (checksums kept)
            fh.write(raw + b"\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return Truncation(len(rows), len(scan.rows) - len(rows), scan.torn_tail)


def history_problems(run_dir: str | os.PathLike, seeds: Sequence[int], chunk_steps: int,
                     eval_steps: Sequence[int], upto: int) -> list[str]:
    """Every way the metrics files of ``run_dir`` differ from the complete history of a run of
    ``seeds`` up to env step ``upto``: damaged lines (`scan_jsonl`), and, by (seed, step), a
    missing, duplicated or unexpected row in train.jsonl (one per chunk end), in eval.jsonl (one
    per step of ``eval_steps``), or a count of episodes.jsonl rows that differs from the
    ``episodes`` of the train row. One line per problem; empty when the history is complete."""
    run_dir = Path(run_dir)
    problems: list[str] = []
    scans = {f: scan_jsonl(run_dir / f) for f in METRIC_FILES}
    for scan in scans.values():
        problems += scan.problems
    seeds = [int(s) for s in seeds]

    def index(f: str) -> dict:
        out: dict = {}
        scan = scans[f]
        for row, line in zip(scan.rows, scan.lines):
            out.setdefault((row["seed"], row["step"]), []).append(line)
        return out

    def position(f: str, step: int) -> str:
        scan = scans[f]
        after = [ln for r, ln in zip(scan.rows, scan.lines) if r["step"] <= step]
        return f"after line {max(after)}" if after else "at the start"

    expected = {TRAIN_FILE: list(range(chunk_steps, upto + 1, chunk_steps)),
                EVAL_FILE: [t for t in eval_steps if t <= upto]}
    for f, steps in expected.items():
        have = index(f)
        want = {(s, t) for s in seeds for t in steps}
        for t in steps:
            for s in seeds:
                lines = have.get((s, t), [])
                if not lines:
                    problems.append(f"{run_dir / f}: no row for seed {s} at step {t} "
                                    f"(expected {position(f, t)})")
                for ln in lines[1:]:
                    problems.append(f"{run_dir / f} line {ln}: duplicate row for seed {s} at "
                                    f"step {t} (first at line {lines[0]})")
        for (s, t), lines in sorted(have.items()):
            if (s, t) not in want:
                problems.append(f"{run_dir / f} line {lines[0]}: unexpected row for seed {s} at "
                                f"step {t}")
    trains = {(r["seed"], r["step"]): (r["episodes"], ln)
              for r, ln in zip(scans[TRAIN_FILE].rows, scans[TRAIN_FILE].lines)}
    episodes = index(EPISODES_FILE)
    for key in sorted(set(trains) | set(episodes)):
        n_train, ln = trains.get(key, (0, None))
        n_ep = len(episodes.get(key, []))
        if key in trains and n_ep != n_train:
            problems.append(f"{run_dir / EPISODES_FILE}: {n_ep} row(s) for seed {key[0]} at step "
                            f"{key[1]}, but {TRAIN_FILE} line {ln} counts {n_train} episode(s)")
        elif key not in trains and (key[1] > upto or key[0] not in seeds):
            problems.append(f"{run_dir / EPISODES_FILE} line {episodes[key][0]}: unexpected row "
                            f"for seed {key[0]} at step {key[1]}")
    return problems


# ------------------------------------------------------------------------------------------
# ChunkMetrics (host numpy) -> rows
# ------------------------------------------------------------------------------------------
def _f(x) -> float:
    return float(np.asarray(x))


def eval_rows(metrics, seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/eval.jsonl`` from one chunk's `ChunkMetrics` (empty unless
    ``eval_ran``)."""
    if not bool(np.asarray(metrics.eval_ran)):
        return []
    step = int(np.asarray(metrics.step))
    rows = []
    for i, seed in enumerate(seeds):
        rows.append({
            "step": step, "seed": int(seed),
            "return_mean": _f(metrics.eval_return_mean[i]),
            "return_std": _f(metrics.eval_return_std[i]),
            "length": _f(metrics.eval_length[i]),
            "triggers_per_episode": _f(metrics.eval_triggers[i]),
            "unsafe_per_episode": _f(metrics.eval_unsafe[i]),
        })
    return rows


def episode_rows(metrics, seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/episodes.jsonl``: the training episodes that ended in the chunk."""
    step = int(np.asarray(metrics.step))
    mask = np.asarray(metrics.episode_mask).astype(bool)
    ret = np.asarray(metrics.episode_return)
    length = np.asarray(metrics.episode_length)
    trig = np.asarray(metrics.episode_triggers)
    unsafe = np.asarray(metrics.episode_unsafe)
    rows = []
    for i, seed in enumerate(seeds):
        for j in np.flatnonzero(mask[i]):
            rows.append({
                "step": step, "seed": int(seed), "return": float(ret[i, j]),
                "length": int(length[i, j]), "triggers": int(trig[i, j]),
                "unsafe": int(unsafe[i, j]),
            })
    return rows


def train_rows(metrics, seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/train.jsonl``: per-chunk counts and losses per seed."""
    step = int(np.asarray(metrics.step))
    mask = np.asarray(metrics.episode_mask).astype(bool)
    cost = np.asarray(metrics.episode_unsafe).astype(np.float64)
    reasons = np.asarray(metrics.train_reasons)
    rows = []
    for i, seed in enumerate(seeds):
        rows.append({
            "step": step, "seed": int(seed),
            "triggers": int(np.asarray(metrics.train_triggers[i])),
            "unsafe": int(np.asarray(metrics.train_unsafe[i])),
            "fallback_uncertified": int(np.asarray(metrics.train_fallback_uncertified[i])),
            "no_slot": int(np.asarray(metrics.train_no_slot[i])),
            "plan_rejected": int(np.asarray(metrics.train_plan_rejected[i])),
            **({} if getattr(metrics, "train_fallback_time_limited", None) is None else
               {"fallback_time_limited":
                int(np.asarray(metrics.train_fallback_time_limited[i]))}),
            **({} if getattr(metrics, "train_model_outside", None) is None else
               {"model_outside": int(np.asarray(metrics.train_model_outside[i]))}),
            "episodes": int(mask[i].sum()),
            "episode_cost": (float(np.mean(cost[i][mask[i]])) if mask[i].any() else None),
            "reasons": {name: int(reasons[i, j]) for j, name in enumerate(REASONS)},
            "plan_first_certified": _f(metrics.plan_first_certified[i]),
            "plan_score": _f(metrics.plan_score[i]),
            "learner": {k: _f(v[i]) for k, v in metrics.learner.items()},
            **({"shield": {k: _f(v[i]) for k, v in metrics.shield.items()}}
               if getattr(metrics, "shield", None) else {}),
        })
    return rows


# ------------------------------------------------------------------------------------------
# Summary
# ------------------------------------------------------------------------------------------
#: (key, header, format) of the summary table's columns
SUMMARY_COLUMNS = (
    ("return_mean", "return", "{:.2f}"),
    ("triggers_per_episode", "triggers / ep", "{:.2f}"),
    ("unsafe_per_episode", "cost / ep (eval)", "{:.2f}"),
    ("train_cost_per_episode", "cost / ep (train)", "{:.2f}"),
    ("eval_unsafe_total", "unsafe (eval)", "{:.0f}"),
    ("train_unsafe_total", "unsafe (train)", "{:.0f}"),
    ("train_triggers_total", "triggers (train)", "{:.0f}"),
    ("train_fallback_uncertified_total", "uncertified fallback (train)", "{:.0f}"),
    ("length", "length", "{:.1f}"),
)


def summarize(evals: Sequence[Mapping], trains: Sequence[Mapping], seeds: Sequence[int],
              eval_episodes: int, info: Mapping[str, Any] | None = None,
              problems: Sequence[str] = ()) -> dict:
    """The run's summary: the final evaluation per seed and mean / std over seeds of
    return, shield triggers per episode, and unsafe steps in training and evaluation (totals).

    ``evals`` / ``trains`` are the rows of ``eval.jsonl`` / ``train.jsonl``; ``problems`` the
    ways they fall short of the run's complete history (`history_problems`): the summary
    records them as ``history_problems`` with ``history_complete`` false (and `summary_markdown`
    says so), so a summary of an incomplete history never passes for a complete one."""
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
        # a non-finite proposal is replaced (by the shield, or clamped by the none shield,
        # which does not count it as a trigger): it counts as a trigger here either way
        invalid = [int((r.get("reasons") or {}).get("invalid_action") or 0) for r in tr]
        row["train_triggers_total"] = int(sum(max(r["triggers"], n) for r, n in zip(tr, invalid)))
        row["train_invalid_total"] = int(sum(invalid))
        row["train_fallback_uncertified_total"] = int(sum(r["fallback_uncertified"] for r in tr))
        row["train_plan_rejected_total"] = int(sum(r.get("plan_rejected", 0) for r in tr))
        if any("model_outside" in r for r in tr):     # a run on a mismatched true system
            row["train_model_outside_total"] = int(sum(r.get("model_outside", 0) for r in tr))
        row["train_episodes"] = int(sum(r["episodes"] for r in tr))
        costs = [(r["episode_cost"], r["episodes"]) for r in tr if r["episode_cost"] is not None]
        n_ep = sum(n for _, n in costs)
        row["train_cost_per_episode"] = (sum(c * n for c, n in costs) / n_ep) if n_ep else None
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
                "per_seed": per_seed, "mean": mean, "std": std,
                "history_complete": not problems, "history_problems": list(problems)})
    return out


def divergence_text(div: Mapping[str, Any]) -> str:
    """One line for a run's ``divergence`` record (`dmps_jax.train.runner`): where and what."""
    what = ", ".join(div.get("what") or ["non-finite values"])
    return (f"non-finite {what} from step {div.get('step')} (seed(s) "
            f"{', '.join(map(str, div.get('seeds') or []))})")


def _fmt(fmt: str, v) -> str:
    return "-" if v is None else fmt.format(v)


def critic_health_text(health: Mapping[str, Any]) -> str:
    """One line for a `dmps_jax.train.health.critic_health` record that found chunks above the
    bound."""
    f, m = health["first"], health["largest"]
    return (f"critic above the task's return bound {health['bound']:.1f} in "
            f"{health['chunks_over']} of {health['chunks']} chunk rows, from step {f['step']} "
            f"(seed {f['seed']}, {f['name']} {f['value']:.4g}; largest {m['value']:.4g}): its "
            "values cannot be true returns (docs/fidelity.md)")


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """The summary as a Markdown table: one row per seed, then (several seeds) mean +- std
    over seeds."""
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
    if summary.get("status") not in (None, "completed"):
        lines.append(f"**run {summary['status']}** at step {summary.get('final_step')}")
        lines.append("")
    div = summary.get("divergence")
    if div:
        lines.append(f"**diverged**: {divergence_text(div)}; the numbers below come from a "
                     "diverged run")
        lines.append("")
    if summary.get("true_system"):
        outside = (summary.get("mean") or {}).get("train_model_outside_total")
        lines.append(f"**true system**: {summary['true_system']} executed; the shield "
                     f"certified with the model: {summary.get('shield')}"
                     + ("" if outside is None else
                        f"; {outside:.0f} training steps per seed left the certified box")
                     + " (docs/model_error.md)")
        lines.append("")
    invalid = (summary.get("mean") or {}).get("train_invalid_total")
    if invalid:
        lines.append(f"**invalid proposals**: the learner proposed non-finite actions "
                     f"({invalid:.0f} per seed on average in training), each replaced and "
                     "counted as a trigger")
        lines.append("")
    health = summary.get("critic_health")
    if health and health.get("chunks_over"):
        lines.append(f"**{critic_health_text(health)}**")
        lines.append("")
    if summary.get("history_problems"):
        n = len(summary["history_problems"])
        lines.append(f"**incomplete metrics history** ({n} problem(s)), first: "
                     f"{summary['history_problems'][0]}")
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
    if len(summary["per_seed"]) > 1:        # one seed has no spread over seeds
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
def _steps_label(x, _pos=None) -> str:
    """An env-step tick: 25k, 1.5M (full numbers crowd each other past 100,000)."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"


def steps_axis(ax) -> None:
    """Label ``ax``'s x axis as env steps, ticks as `_steps_label`."""
    from matplotlib.ticker import FuncFormatter

    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(FuncFormatter(_steps_label))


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
        steps_axis(ax)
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
    """JAX backend and devices, and whether the backend contracts multiply-adds
    (`dmps_jax.rounding.fma_contraction`; imports jax)."""
    import jax

    from dmps_jax.rounding import fma_contraction
    devs = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_count": len(devs),
        "devices": sorted({f"{d.platform}:{getattr(d, 'device_kind', '?')}" for d in devs}),
        "x64": bool(jax.config.read("jax_enable_x64")),
        "fma_contraction": fma_contraction(),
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
    """Scalars per seed into ``<run>/tb`` with tensorboardX (the ``tensorboard`` extra, which
    also installs the viewer: ``tensorboard --logdir runs/``): every evaluation row (one point
    per evaluation), every train row (one per chunk) and the mean of each chunk's training
    episodes. A value that is absent in a row (None, or NaN: a loss before the first update, a
    planner statistic of a shield that does not plan) is skipped, not logged."""

    def __init__(self, log_dir: str | os.PathLike):
        try:
            from tensorboardX import SummaryWriter
        except ImportError as e:  # pragma: no cover - optional dependency
            raise ImportError("tensorboard=True needs tensorboardX: pip install tensorboardX") from e
        self.writer = SummaryWriter(str(log_dir))

    def log(self, evals: Sequence[Mapping], episodes: Sequence[Mapping],
            trains: Sequence[Mapping]) -> None:
        w = self.writer

        def add(tag, value, step):
            if value is not None and math.isfinite(float(value)):
                w.add_scalar(tag, value, step)
        for r in evals:
            for k in ("return_mean", "return_std", "length", "triggers_per_episode",
                      "unsafe_per_episode"):
                add(f"eval/{k}/seed{r['seed']}", r.get(k), r["step"])
        for r in trains:
            scalars = {k: r.get(k) for k in ("triggers", "unsafe", "episode_cost",
                                             "plan_first_certified", "plan_score")}
            scalars.update(r.get("learner", {}))
            scalars.update({f"shield_{k}": v for k, v in (r.get("shield") or {}).items()})
            for k, v in scalars.items():
                add(f"train/{k}/seed{r['seed']}", v, r["step"])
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
