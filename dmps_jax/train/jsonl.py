"""A run's metrics files: JSON helpers, the JSONL rows' schema and CRC-32 checksums, reading,
writing and cutting back the files, and the audit of a run's metrics history (the files and row
fields: `dmps_jax.train.results`)."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import zlib
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np


EVAL_FILE = "metrics/eval.jsonl"
EPISODES_FILE = "metrics/episodes.jsonl"
TRAIN_FILE = "metrics/train.jsonl"
METRIC_FILES = (EVAL_FILE, EPISODES_FILE, TRAIN_FILE)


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
#: ``bool`` fields true or false, the others numbers or null (a NaN or inf written as JSON null)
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
                                    # online re-calibration: the box after the chunk, and
                                    # the steps the monitor forced to the backup
                                    "model_W": list, "model_backup": int,
                                    # a shield's own metrics (`Shield.metric_names`), when any
                                    "shield": dict,
                                    # the critic health check (TD3 family, with a bound)
                                    "critic_over_bound": bool}}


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
        elif tp is bool:
            if not isinstance(v, bool):
                return f"{k}={v!r} is not true or false"
        elif tp is list:
            if not isinstance(v, list) or any(
                    not isinstance(x, (int, float)) or isinstance(x, bool) for x in v):
                return f"{k}={v!r} is not a list of numbers"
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
