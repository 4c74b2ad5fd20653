"""The host loop around ``Trainer.run_chunk``: progress, metrics, checkpoints, resume, results.

``run(config, seeds=5)`` trains every seed at once (the trainer vmaps or maps over them) and
writes a results folder (layout in `dmps_jax.train.results`) under ``runs/`` by default:
``runs/<env>_<method>_<profile>_<timestamp>``. The loop calls the jitted, state-donating
``run_chunk`` once per ``config.chunk_steps`` env steps, writes the chunk's metrics rows as they
arrive, and saves an orbax checkpoint of the full ``TrainState`` (agents, optimisers, replay
buffers, env states, noise states, rngs, step) every ``checkpoint_every`` steps and at the end,
keeping the last ``keep_checkpoints``.

Resume: ``run(..., run_dir=RUN, resume=True)`` (or ``resume(RUN)``) restores the newest intact
checkpoint, cuts the metrics files back to its step (rows a killed run wrote after it are
dropped) and continues. The config and seeds must equal the stored ones (``ValueError``
otherwise). The restored state is the bit-exact state at that step and the same compiled chunk
body runs on it, so a resumed run ends in exactly the state (and writes exactly the metrics) of an
uninterrupted run with the same seeds - bitwise on CPU. A killed run loses at most the work since
its last checkpoint.

Faults (details and reasoning in ``docs/fault_tolerance.md``). Every error below is raised with
a one-line message; none leaves the folder in a state that a resume would continue silently
from a different history.

- One writer per folder: `run` holds an exclusive OS lock (``flock``) on ``<run>/run.lock`` for
  its whole life; a second `run` or `resume` into the folder raises `RunLockedError` naming the
  holder (pid, host, start time, command). The OS drops the lock of a dead process, so the lock
  file of a killed run is taken over (with a note).
- Verified checkpoints: each checkpoint carries a CRC-32 checksum of every saved array; a
  restore that cannot be read or whose arrays differ from their checksums is damaged. Resume reports each
  damaged checkpoint in one line, moves it (and any newer unlisted step folder) to
  ``<run>/checkpoints_damaged/`` and continues from the newest intact one, saying so; with
  none intact it raises `CheckpointError`.
- Metrics: rows are appended with one ``write`` + ``fsync`` per batch; every row is validated on
  read. On resume an unterminated last line (a crash mid-append) is cut off with a note; any
  other damaged line (a row whose ``crc32`` checksum differs from its bytes included), and a
  history up to the checkpoint with a missing, duplicated or
  unexpected row, raises `dmps_jax.train.results.MetricsError` (file and line). A summary built
  from an incomplete history records it (``history_complete``, ``history_problems``).
- A checkpoint, metrics or ``run.json`` write that fails (disk full, permission) raises
  `SaveError` at once (an asynchronous checkpoint is confirmed, at the latest, after the next
  chunk); ``run.json`` only ever names a confirmed checkpoint (``"checkpoint"``), and the last
  good checkpoint with the metrics up to it stays intact for a resume.
- Wall time: ``run.json`` records, with each confirmed checkpoint, the session's wall time up to
  it, so a session killed without a word (``kill -9``, a machine taken away) still counts, in the
  summary's ``wall_time_s``, the time that produced the steps a resume keeps
  (``provenance.json``'s ``previous_sessions`` marks it ``wall_time_to_checkpoint``).
- Config integrity: each checkpoint stores the config it trained with; a resume whose
  ``config.json`` (or given config) differs stops with a one-line `ConfigMismatchError` /
  ``ValueError`` naming the fields, unless the fields are in `SAFE_TO_CHANGE` and named in
  ``allow_config_change`` (then recorded in ``run.json``'s ``config_changes``).
- Divergence: after each chunk, non-finite losses or learner state (`nonfinite_seeds`) end the
  run with status ``"diverged"`` (``on_divergence="continue"`` trains on); ``run.json``, the
  summary and the report say so.
- Memory and seeds: at most `MAX_SEEDS` seeds; a state larger than the memory it must fit in
  is refused before allocation (`check_memory`). A handled error marks ``run.json`` failed.
- SIGTERM / SIGINT (when `run` runs in the main thread): the chunk in flight, compilation
  included, is finished, its rows written, a checkpoint saved and confirmed, ``run.json`` and the
  summary say ``"interrupted"``, and `RunInterrupted` is raised (``exit_code`` 128 + signal
  number, ``checkpoint`` the step a resume continues from). A second signal ends the process at
  once with the default action, which is as safe as ``kill -9``.

For a driver that runs many runs (a grid) in worker processes: call ``run`` (new cell) or
``resume`` (a cell with a ``config.json``) in each worker (spawned, never forked, because of
JAX); catch `RunLockedError` (another worker owns the cell: skip it), `RunInterrupted` (stop the
grid; every cell resumes later from its own checkpoint), `CheckpointError`, `SaveError` and
`MetricsError` (the cell needs attention; the message says why). `RunError` is the common base
of the runner's own errors. A worker killed outright needs nothing: resuming the cell continues
it exactly.

``load_agent(run_dir, seed)`` gives back ``(env, params, pi_fn, q_fn, config)`` for evaluation
with `dmps_jax.train.evaluate.evaluate` through ``registry.make_shield(config)``, the shield the
run trained with (see `evaluate_agent`); ``run.json``'s ``shield`` records its description
(`dmps_jax.shield.protocol.describe`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import fcntl
import json
import logging
import os
import re
import shutil
import signal
import socket
import sys
import threading
import time
import zlib
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.shield.protocol import describe as describe_shield
from dmps_jax.train import fingerprint as FP
from dmps_jax.train import registry
from dmps_jax.train import results as R
from dmps_jax.train.loop import seed_keys

DEFAULT_OUT = "runs"
CHECKPOINT_DIR = "checkpoints"
CONFIG_FILE = "config.json"
RUN_FILE = "run.json"
SUMMARY_JSON = "summary.json"
SUMMARY_MD = "summary.md"
PROVENANCE_FILE = "provenance.json"
PLOTS_DIR = "plots"
TB_DIR = "tb"
LOCK_FILE = "run.lock"
DAMAGED_DIR = "checkpoints_damaged"


# ------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------
class RunError(RuntimeError):
    """The run cannot go on; ``str(error)`` is one line saying why."""


class RunLockedError(RunError):
    """Another live process writes into ``run_dir``; ``holder`` is what it recorded in the lock
    file (pid, host, started, command; empty if it had not written it yet)."""

    def __init__(self, run_dir: Path, holder: dict):
        self.run_dir, self.holder = Path(run_dir), holder
        who = (f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('started')}"
               f" ({holder.get('command')})" if holder else "another process")
        super().__init__(f"{run_dir} is in use by {who}; one writer per run folder")


class CheckpointError(RunError):
    """A checkpoint cannot be restored (unreadable, checksum mismatch, inconsistent), or a run
    folder has no intact checkpoint to resume from."""


class SaveError(RunError):
    """Writing a checkpoint, a metrics row or a run file failed (disk full, permission, ...).
    The run stopped at once; its last confirmed checkpoint (``run.json``'s ``"checkpoint"``) and
    the metrics up to it are intact, so it can be resumed once the cause is fixed."""


class ConfigMismatchError(RunError):
    """Bad input found once the run folder is open: the checkpoint's stored config differs from
    ``config.json`` (or a change was asked for a field that is not safe to change), or the
    training state would not fit in memory. A command line exits 2 on it."""


class SetupMismatchError(ConfigMismatchError):
    """A resume under other code or another numerical setup than the session that saved the
    run (`dmps_jax.train.fingerprint`), not asked for with ``allow_setup_change``."""


class RunInterrupted(RunError):
    """SIGTERM or SIGINT stopped the run cleanly. ``run_dir``; ``step`` reached; ``checkpoint``:
    the step a resume continues from (None: from the start); ``signal``: its name;
    ``exit_code``: 128 + the signal number (what a command-line tool should exit with)."""

    def __init__(self, run_dir: Path, step: int, checkpoint: int | None,
                 signum: signal.Signals):
        self.run_dir, self.step, self.checkpoint = Path(run_dir), step, checkpoint
        self.signal, self.exit_code = signum.name, 128 + int(signum)
        ck = (f"checkpoint at step {checkpoint}" if checkpoint is not None
              else "no checkpoint yet (a resume starts from step 0)")
        super().__init__(f"{signum.name}: run interrupted at step {step}, {ck}; resume with: "
                         f"python -m experiments.run --resume {run_dir}")


# ------------------------------------------------------------------------------------------
# small helpers
# ------------------------------------------------------------------------------------------
#: the most seeds one run trains (all of them in one program; more would sit in initialisation
#: for many minutes before any memory check could speak)
MAX_SEEDS = 1024

#: config fields a resume may change with ``allow_config_change`` (they change what is
#: measured, not the state a checkpoint holds or the training trajectory's meaning); the change
#: is recorded in ``run.json``'s ``config_changes`` and in provenance
SAFE_TO_CHANGE = ("eval_episodes",)


def seed_list(seeds: int | Sequence[int]) -> list[int]:
    """``5 -> [0, 1, 2, 3, 4]``; a sequence of ints is taken as is (distinct, >= 0); at most
    `MAX_SEEDS`."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1 or seeds > MAX_SEEDS:
            raise ValueError(f"seeds must be in 1..{MAX_SEEDS}, got {seeds}")
        return list(range(int(seeds)))
    out = [int(s) for s in seeds]
    if len(out) > MAX_SEEDS:
        raise ValueError(f"seeds: at most {MAX_SEEDS} in one run, got {len(out)}")
    if not out or len(set(out)) != len(out) or min(out) < 0:
        raise ValueError(f"seeds must be distinct non-negative ints, got {list(seeds)}")
    return out


def _config_dict(config) -> dict:
    return json.loads(json.dumps(R.to_jsonable(config.to_dict())))


def _config_class():
    from dmps_jax.train.config import TrainConfig
    return TrainConfig


def config_from_run(run_dir: str | os.PathLike):
    """The `TrainConfig` stored in ``run_dir/config.json``, after importing the plugin modules
    its ``run.json`` records (`dmps_jax.train.registry.plugin_modules`), so that a run of a
    registered learner or shield reads in any process."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    run_file = Path(run_dir) / RUN_FILE
    if run_file.exists():
        info = R.read_json(run_file)
        registry.load_plugins(info.get("plugins", []) if isinstance(info, dict) else [])
    return _config_class().from_dict(R.read_json(path))


def default_run_dir(config, out: str | os.PathLike = DEFAULT_OUT) -> Path:
    """``<out>/<env>_<method>_<profile>_<YYYYmmdd-HHMMSS>`` (a ``-N`` suffix if taken)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(out) / f"{config.env}_{config.method}_{config.profile}_{stamp}"
    path, n = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{n}")
        n += 1
    return path


def validate_checkpoint_every(config, checkpoint_every: int | None) -> int:
    """``checkpoint_every`` (default: ``config.eval_every``), checked to be a positive multiple
    of ``config.chunk_steps``."""
    if checkpoint_every is None:
        checkpoint_every = config.eval_every
    if (not isinstance(checkpoint_every, (int, np.integer)) or isinstance(checkpoint_every, bool)
            or checkpoint_every <= 0 or checkpoint_every % config.chunk_steps):
        raise ValueError(
            f"checkpoint_every must be a positive multiple of chunk_steps={config.chunk_steps}, "
            f"got {checkpoint_every!r}")
    return int(checkpoint_every)


def _config_diff(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    return [f"{k}: stored {a.get(k)!r}, given {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


# ------------------------------------------------------------------------------------------
# TrainState <-> host trees (what orbax writes)
# ------------------------------------------------------------------------------------------
def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_data_shape(x):
    return jax.eval_shape(jax.random.key_data, x)


def state_to_host(state):
    """A host copy of ``state`` (numpy arrays, typed PRNG keys as their key data). A real copy:
    the device buffers may be donated to the next chunk while orbax writes in the background.
    Abstract leaves (``jax.ShapeDtypeStruct``) become zero arrays of their shape (a restore
    template that costs no compilation)."""
    def leaf(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            if _is_key(x):
                x = _key_data_shape(x)
            return np.zeros(x.shape, x.dtype)
        if _is_key(x):
            x = jax.random.key_data(x)
        return np.array(x, copy=True)
    return jax.tree_util.tree_map(leaf, state)


def state_from_host(host, template):
    """Device arrays with ``template``'s dtypes (and key types) from a restored host tree;
    ``template`` may be concrete or abstract (``jax.eval_shape(trainer.init, keys)``)."""
    def leaf(h, t):
        if _is_key(t):
            impl = (jax.random.key_impl(t) if isinstance(t, jax.Array)
                    else t.dtype._impl)  # abstract: the dtype carries the impl
            return jax.random.wrap_key_data(jnp.asarray(h), impl=impl)
        return jnp.asarray(h, dtype=getattr(t, "dtype", None))
    return jax.tree_util.tree_map(leaf, host, template)


def abstract_state(trainer, seeds: Sequence[int]):
    """The ``TrainState`` shapes and dtypes, traced but not compiled or run."""
    return jax.eval_shape(trainer.init, seed_keys(seeds))


def _manager(run_dir: Path, keep: int | None = 3, read_only: bool = False):
    import orbax.checkpoint as ocp
    # read_only=True makes orbax log warnings on every open; a manager that never saves and has
    # max_to_keep=None deletes nothing, which is all a reader needs
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if read_only else keep, create=not read_only,
        enable_async_checkpointing=True)
    return ocp.CheckpointManager((run_dir / CHECKPOINT_DIR).resolve(), options=options)


def checkpoint_steps(run_dir: str | os.PathLike) -> list[int]:
    """The steps that have a (complete) checkpoint in ``run_dir``."""
    path = Path(run_dir) / CHECKPOINT_DIR
    if not path.exists():
        return []
    mgr = _manager(Path(run_dir), keep=None, read_only=True)
    try:
        return sorted(mgr.all_steps())
    finally:
        mgr.close()


def _cause(e: BaseException) -> str:
    """One line for the innermost cause of ``e``: the OS error first where there is one
    (tensorstore reports it as ``os_error_code``), its spec dump cut off."""
    while (e.__cause__ or e.__context__) is not None:
        e = e.__cause__ or e.__context__
    if isinstance(e, OSError) and e.errno:
        return f"{e.strerror} (errno {e.errno})"
    text = str(e)
    code = re.search(r"os_error_code='(\d+)'", text)
    lines = text.split(" [tensorstore_spec=")[0].splitlines()
    text = lines[0] if lines else ""
    if len(text) > 200:
        text = text[:200] + "..."
    if code:
        errno = int(code.group(1))
        return f"{os.strerror(errno)} (errno {errno}): {text}"
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


class _DropOrbaxLogs(logging.Filter):
    """Orbax logs every failed save or restore as a full traceback through absl; the runner
    reports those failures itself, in one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "orbax" not in Path(record.pathname).parts


@contextlib.contextmanager
def _quiet_orbax():
    logger, flt = logging.getLogger("absl"), _DropOrbaxLogs()
    logger.addFilter(flt)
    try:
        yield
    finally:
        logger.removeFilter(flt)


def array_checksums(host) -> dict[str, str]:
    """``{tree path: "<dtype><shape>:<crc32>"}`` of every leaf of a host tree. CRC-32 catches
    every burst of damage up to 32 bits and any other accidental change but for 1 in 2^32, and
    runs at memory speed (a paper-profile state of 5 seeds is 0.4-0.8 GB)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(host)[0]:
        a = np.ascontiguousarray(leaf)
        crc = zlib.crc32(memoryview(a.reshape(-1).view(np.uint8)))
        out[jax.tree_util.keystr(path)] = f"{a.dtype.str}{list(a.shape)}:{crc:08x}"
    return out


def _save(mgr, state, meta: dict) -> None:
    """Start an asynchronous save of ``state`` with ``meta`` and the checksums of its arrays."""
    import orbax.checkpoint as ocp
    step = int(meta["step"])
    host = state_to_host(state)
    mgr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(host),
        meta=ocp.args.JsonSave(R.to_jsonable(meta)),
        checksum=ocp.args.JsonSave(array_checksums(host))), force=True)


def _restore(mgr, step: int, template):
    """``(state, meta)`` of checkpoint ``step``, verified against its checksums;
    `CheckpointError` (one line) if it cannot be read or an array differs."""
    import orbax.checkpoint as ocp
    try:
        restored = mgr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(state_to_host(template)),
            meta=ocp.args.JsonRestore(), checksum=ocp.args.JsonRestore()))
    except Exception as e:      # orbax and tensorstore raise many types for a damaged file
        if "tree structures do not match" in str(e):
            raise CheckpointError(
                f"checkpoint {step} holds another state layout than this config's trainer "
                f"(written by another learner, or by the trainer before learners and shields "
                f"were separate parts; such runs load with that version)") from None
        raise CheckpointError(f"checkpoint {step} cannot be read ({_cause(e)})") from None
    want, got = dict(restored["checksum"] or {}), array_checksums(restored["state"])
    bad = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
    if bad:
        raise CheckpointError(f"checkpoint {step} is damaged: {len(bad)} array(s) differ from "
                              f"their saved checksum, the first {bad[0]}")
    return state_from_host(restored["state"], template), dict(restored["meta"])


def _read_meta(run_dir: Path, step: int) -> dict | None:
    """The metadata item of checkpoint ``step`` alone (None if it cannot be read)."""
    import orbax.checkpoint as ocp
    mgr = _manager(run_dir, keep=None, read_only=True)
    try:
        with _quiet_orbax():
            meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        return dict(meta) if meta else None
    except Exception:
        return None
    finally:
        with contextlib.suppress(Exception):
            mgr.close()


def _restore_newest_intact(run_dir: Path, template, seeds: Sequence[int], quarantine: bool):
    """``(state, step, meta)`` from the newest checkpoint of ``run_dir`` that restores, verifies and
    matches ``seeds``; None if there is no checkpoint. Each damaged one is reported on stderr in
    one line; with ``quarantine`` the damaged ones and every newer step folder are moved to
    ``<run>/checkpoints_damaged/`` (so the resumed run can save those steps again). Raises
    `CheckpointError` when checkpoints exist but none is intact (nothing is moved then)."""
    steps = checkpoint_steps(run_dir)
    if not steps:
        return None
    mgr = _manager(run_dir, keep=None, read_only=True)
    found, damaged = None, []
    try:
        for step in reversed(steps):
            try:
                state, meta = _restore(mgr, step, template)
                if int(np.asarray(state.step)) != step or meta.get("seeds") != list(seeds):
                    raise CheckpointError(
                        f"checkpoint {step} is inconsistent (state step "
                        f"{int(np.asarray(state.step))}, seeds {meta.get('seeds')})")
            except CheckpointError as e:
                damaged.append(step)
                print(f"warning: {run_dir}: {e}", file=sys.stderr)
                continue
            found = (state, step, meta)
            break
    finally:
        mgr.close()
    if found is None:
        raise CheckpointError(f"{run_dir} has no checkpoint this trainer can restore (steps "
                              f"{', '.join(map(str, damaged))}; see the warnings above)")
    if quarantine:
        ck_dir = run_dir / CHECKPOINT_DIR
        for d in sorted(ck_dir.iterdir()):
            if d.name.isdigit() and int(d.name) > found[1]:
                dest = run_dir / DAMAGED_DIR / d.name
                n = 1
                while dest.exists():
                    dest, n = run_dir / DAMAGED_DIR / f"{d.name}-{n}", n + 1
                dest.parent.mkdir(exist_ok=True)
                shutil.move(str(d), str(dest))
                print(f"warning: {run_dir}: moved {d.relative_to(run_dir)} to "
                      f"{dest.relative_to(run_dir)}", file=sys.stderr)
    return found


# ------------------------------------------------------------------------------------------
# one writer per folder, signals, failed writes
# ------------------------------------------------------------------------------------------
def _lock_holder(fd: int) -> dict:
    os.lseek(fd, 0, os.SEEK_SET)
    raw = os.read(fd, 65536)
    try:
        holder = json.loads(raw.decode("utf-8")) if raw.strip() else {}
    except (UnicodeDecodeError, json.JSONDecodeError):
        holder = {"unreadable": raw[:80].decode("utf-8", "replace")}
    return holder if isinstance(holder, dict) else {}


class RunLock:
    """An exclusive ``flock`` on ``<run_dir>/run.lock``, held until `release` or the end of the
    process (the OS then drops it, so the lock file of a killed process is simply taken over).
    The holder writes its pid, host, start time and command into the file and empties it on
    release. Raises `RunLockedError` while another open file holds the lock (a lock is per open
    file, so this includes a second `run` in the same process). ``stale``: what a previous
    holder that ended without releasing left in the file (empty dict if nothing)."""

    def __init__(self, run_dir: str | os.PathLike, command: Sequence[str] | str | None = None):
        run_dir = Path(run_dir)
        self.path = run_dir / LOCK_FILE
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _lock_holder(fd)
            os.close(fd)
            raise RunLockedError(run_dir, holder) from None
        self.stale = _lock_holder(fd)
        if isinstance(command, (list, tuple)):
            command = " ".join(map(str, command))
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": _dt.datetime.now().isoformat(timespec="seconds"),
                "command": command or " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(info) + "\n").encode("utf-8"))
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


class DeferredSignals:
    """While active (main thread only: Python sets signal handlers there alone), SIGTERM and
    SIGINT only record themselves in ``received``, so no exception is ever raised in the middle
    of tracing, compiling, running a chunk or writing (nor inside a callback that would swallow
    it, such as jax's garbage-collection hook); the first one also restores the default action,
    so a second signal ends the process at once. The previous handlers come back on exit.

    Nested use shares the outermost instance: a command line that enters it first thing keeps a
    signal that arrives while it imports and builds, and `run` (which enters it too) sees that
    signal and starts no chunk."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)
    _active: "DeferredSignals | None" = None

    def __enter__(self):
        outer = DeferredSignals._active
        if outer is not None:
            self._outer = outer
            return outer
        self._outer = None
        self.received: signal.Signals | None = None
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
            DeferredSignals._active = self
        return self

    def _handle(self, signum, frame):
        self.received = signal.Signals(signum)
        for sig in self._old:
            signal.signal(sig, signal.SIG_DFL)

    def __exit__(self, *exc):
        if self._outer is not None:
            return
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        if DeferredSignals._active is self:
            DeferredSignals._active = None


@contextlib.contextmanager
def _writing(what: str):
    """Turn an ``OSError`` while writing ``what`` into a one-line `SaveError`."""
    try:
        yield
    except OSError as e:
        raise SaveError(f"cannot write {what}: {e.strerror or e} (errno {e.errno})") from None


def eval_steps(config) -> list[int]:
    """The env steps at which the trainer evaluates (the ends of the chunks where
    ``t % eval_every == 0`` after warm-up, and the last step): one eval row per seed each."""
    c = config
    return [t for t in range(c.chunk_steps, c.total_steps + 1, c.chunk_steps)
            if (t % c.eval_every == 0 and t >= c.warmup_steps) or t == c.total_steps]


# ------------------------------------------------------------------------------------------
# config integrity, memory, divergence
# ------------------------------------------------------------------------------------------
def check_checkpoint_config(run_dir: Path, meta: dict, stored_cfg: dict, stored_run: dict,
                            step: int) -> None:
    """The config checkpoint ``step`` was saved with (its ``meta``) must equal ``config.json``
    (``stored_cfg``), up to the changes ``run.json`` records at or after ``step``
    (``config_changes``, made by ``allow_config_change``); `ConfigMismatchError` naming the
    differing fields otherwise. A checkpoint without a stored config is accepted."""
    saved = meta.get("config")
    if not isinstance(saved, dict):
        return
    try:
        saved = _config_dict(_config_class().from_dict(saved))
    except (ValueError, TypeError) as e:
        raise ConfigMismatchError(f"{run_dir}: checkpoint {step}'s stored config cannot be "
                                  f"read ({e})") from None
    for c in stored_run.get("config_changes", []):
        if c.get("step", 0) >= step and c.get("field") in saved:
            saved[c["field"]] = c.get("to")
    diff = [k for k in sorted(set(saved) | set(stored_cfg)) if saved.get(k) != stored_cfg.get(k)]
    if diff:
        raise ConfigMismatchError(
            f"{run_dir}: {CONFIG_FILE} differs from the config checkpoint {step} was trained "
            "with in " + "; ".join(f"{k} (checkpoint {saved.get(k)!r}, {CONFIG_FILE} "
                                   f"{stored_cfg.get(k)!r})" for k in diff)
            + f"; restore {CONFIG_FILE} (safe changes: --allow-config-change "
              f"{','.join(SAFE_TO_CHANGE)})")


def state_bytes(template) -> int:
    """Bytes of a (possibly abstract) ``TrainState``: what training holds per copy."""
    total = 0
    for x in jax.tree_util.tree_leaves(template):
        if _is_key(x):
            x = _key_data_shape(x)
        total += int(np.prod(x.shape, dtype=np.int64)) * np.dtype(x.dtype).itemsize
    return total


def _memory_limit() -> tuple[int | None, str]:
    """``(bytes, what)``: the default device's memory where JAX reports it, else the host's."""
    with contextlib.suppress(Exception):
        stats = jax.devices()[0].memory_stats() or {}
        if stats.get("bytes_limit"):
            return int(stats["bytes_limit"]), f"{jax.devices()[0].device_kind}'s memory"
    with contextlib.suppress(Exception):
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "this machine's memory"
    return None, ""


def check_memory(template, n_seeds: int) -> None:
    """`ConfigMismatchError` before anything is allocated when the training state (replay
    buffers, planner slots, ... of every seed) is larger than the memory it must fit in; the
    run holds it at least twice (the state and its host copy for a checkpoint)."""
    need = state_bytes(template)
    limit, what = _memory_limit()
    if limit and need > limit:
        raise ConfigMismatchError(
            f"the training state of {n_seeds} seed(s) needs {need / 2**30:.1f} GiB, more than "
            f"{what} ({limit / 2**30:.1f} GiB); use fewer seeds or a smaller buffer_size or "
            "planner")


@jax.jit
def _nonfinite_learner(learner_state):
    """(S,) bool: a floating array of the seed's learner state (parameters, optimiser state,
    target networks, multipliers) has a NaN or an infinity."""
    flags = [~jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1)
             for x in jax.tree_util.tree_leaves(learner_state)
             if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.inexact) and x.ndim >= 1]
    if not flags:
        return jnp.zeros((0,), bool)
    return jnp.any(jnp.stack(flags), axis=0)


def nonfinite_seeds(trainer, state, metrics, seeds: Sequence[int], finite: set):
    """``[(seed, what)]`` of the divergence signs after a chunk: a learner metric (loss, Q
    value, ...) that is NaN or infinite after it was finite in an earlier chunk (``finite``:
    the ``(seed, metric)`` pairs seen finite so far, updated here; a metric that does not apply
    to a learner, or a chunk without updates, reports NaN by design), and ``"learner
    parameters"`` when the seed's learner state holds a non-finite value. Empty for a healthy
    chunk."""
    out = []
    for name, v in (metrics.learner or {}).items():
        v = np.asarray(v, dtype=np.float64).reshape(len(seeds), -1)
        for i, seed in enumerate(seeds):
            if np.isfinite(v[i]).all():
                finite.add((int(seed), name))
            elif (int(seed), name) in finite:
                out.append((int(seed), name))
    flags = np.asarray(jax.device_get(_nonfinite_learner(state.seeds.learner)))
    for i in np.flatnonzero(flags[:len(seeds)]):
        out.append((int(seeds[i]), "learner parameters"))
    return out


# ------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------
@dataclasses.dataclass
class RunResult:
    """What `run` returns: the folder, the final ``TrainState`` (device arrays), the summary
    dict (also in ``summary.json``), the config, the seeds, the trainer, whether all steps ran
    and the ``status`` written to ``run.json`` ("completed" or "stopped" at ``stop_at_step``)."""

    run_dir: Path
    state: Any
    summary: dict
    config: Any
    seeds: list[int]
    trainer: Any
    completed: bool
    status: str

    @property
    def summary_markdown(self) -> str:
        return R.summary_markdown(self.summary)


def _progress(total: int, initial: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm
    return tqdm(total=total, initial=initial, unit="step", unit_scale=True, desc=desc,
                dynamic_ncols=True, disable=not enabled, smoothing=0.3, mininterval=0.5)


def run(config, seeds: int | Sequence[int] | None = None, *, out: str | os.PathLike = DEFAULT_OUT,
        run_dir: str | os.PathLike | None = None, resume: bool = False,
        checkpoint_every: int | None = None, keep_checkpoints: int = 3,
        tensorboard: bool = False, progress: bool = True, stop_at_step: int | None = None,
        command: Sequence[str] | str | None = None, trainer=None,
        allow_config_change: Sequence[str] = (), on_divergence: str = "stop",
        allow_setup_change: bool = False) -> RunResult:
    """Train ``config`` for ``seeds`` (a count, meaning 0..N-1, or a list; default 1, or the
    stored seeds on resume) and write the results folder; returns a `RunResult`.

    ``run_dir``: the folder (default `default_run_dir` under ``out``). ``resume=True``: continue
    the run in ``run_dir`` from its newest intact checkpoint (``config`` may be ``None`` to take
    the stored one; otherwise it must equal it). ``checkpoint_every``: env steps between
    checkpoints (a multiple of ``config.chunk_steps``; default ``config.eval_every``); a
    checkpoint is also written after the last step and on SIGTERM / SIGINT. ``stop_at_step``:
    stop after the chunk that reaches this step (as if killed there; rows after the last
    checkpoint are dropped on resume). ``tensorboard``: also log scalars to ``<run>/tb``.
    ``trainer``: reuse a `Trainer` made for this same config (its compiled chunk function is
    reused; e.g. several runs in one process). ``allow_config_change``: fields of
    `SAFE_TO_CHANGE` a resume may give another value (recorded in ``run.json``'s
    ``config_changes``); any other difference from the stored config is refused.
    ``on_divergence``: "stop" (default) or "continue" when non-finite losses or learner
    parameters appear (`nonfinite_seeds`); either way the run's status is ``"diverged"``.
    ``allow_setup_change``: resume although the code or the numerical setup differs from the
    session that saved the run (`dmps_jax.train.fingerprint`; recorded in ``run.json``'s
    ``setup_changes``); refused by default with `SetupMismatchError`.

    Raises (see the module docstring): `RunLockedError`, `CheckpointError`, `SaveError`,
    `RunInterrupted`, `dmps_jax.train.results.MetricsError`; ``ValueError`` for bad arguments
    or a config / seeds that differ from the stored ones; ``FileExistsError`` for a new run in a
    folder that holds one.
    """
    t_start = time.monotonic()
    if on_divergence not in ("stop", "continue"):
        raise ValueError(f"on_divergence must be 'stop' or 'continue', got {on_divergence!r}")
    allow_config_change = tuple(allow_config_change or ())
    bad = sorted(set(allow_config_change) - set(SAFE_TO_CHANGE))
    if bad:
        raise ValueError(f"allow_config_change: {', '.join(bad)} cannot change during a run "
                         f"(only {', '.join(SAFE_TO_CHANGE)})")
    if resume:
        if run_dir is None:
            raise ValueError("resume=True needs run_dir")
        run_dir = Path(run_dir)
        config_from_run(run_dir)            # FileNotFoundError before any lock file is made
    else:
        if config is None:
            raise ValueError("config is required unless resume=True")
        run_dir = Path(run_dir) if run_dir is not None else default_run_dir(config, out)
        if (run_dir / CONFIG_FILE).exists():
            raise FileExistsError(f"{run_dir} already holds a run; pass resume=True to continue "
                                  "it or choose another folder")
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = RunLock(run_dir, command)
    try:
        if lock.stale:
            print(f"note: {run_dir}: taking over {LOCK_FILE} from pid {lock.stale.get('pid')} "
                  f"on {lock.stale.get('host')}, which ended without releasing it",
                  file=sys.stderr)
        with DeferredSignals() as signals, _quiet_orbax():
            try:
                return _run_locked(config, seeds, run_dir, resume, checkpoint_every,
                                   keep_checkpoints, tensorboard, progress, stop_at_step,
                                   command, trainer, signals, t_start, allow_config_change,
                                   on_divergence, allow_setup_change)
            except RunInterrupted:
                raise
            except Exception as e:
                _mark_failed(run_dir, e)
                raise
    finally:
        lock.release()


def _check_setup(run_dir: Path, stored_run: dict, setup: dict, allow: bool) -> list[dict]:
    """The setup changes since the session that wrote ``stored_run`` (`fingerprint`);
    `SetupMismatchError` when there are any and ``allow`` is false."""
    stored = stored_run.get("setup")
    if stored is None:
        print(f"note: {run_dir}: {RUN_FILE} records no setup (a run from before setups were "
              "recorded): its code and rounding cannot be compared with this process's",
              file=sys.stderr)
        return []
    changes = FP.differences(stored, setup)
    if changes and not allow:
        raise SetupMismatchError(
            f"cannot resume {run_dir} exactly: it ran under another setup "
            f"({FP.describe(changes, stored, setup)}), so the resumed steps would differ from "
            "an uninterrupted run's; run it with the code and setting it started with, or "
            "resume anyway with --allow-setup-change (recorded in run.json)")
    for c in changes:
        print(f"note: {run_dir}: resuming under another setup: "
              f"{FP.describe([c], stored, setup)} (recorded in {RUN_FILE})", file=sys.stderr)
    return changes


def _mark_failed(run_dir: Path, e: BaseException) -> None:
    """A handled error ends the session: ``run.json`` no longer says ``running``."""
    path = run_dir / RUN_FILE
    with contextlib.suppress(Exception):
        info = R.read_json(path)
        if isinstance(info, dict) and info.get("status") == "running":
            info.update(status="failed", error=str(e).splitlines()[0] if str(e) else
                        type(e).__name__)
            R.write_json(path, info)


def check_resume(run_dir: str | os.PathLike, config=None, seeds=None,
                 allow_config_change: Sequence[str] = ()):
    """``(config, seeds)`` to resume ``run_dir`` with: the stored ones where None is given;
    ``ValueError`` (one line naming the differing fields) when a given config or seed list
    differs from the stored one, except in the fields of ``allow_config_change`` (a subset of
    `SAFE_TO_CHANGE`). The CLI calls it before compiling anything, `run` again under the
    folder's lock."""
    run_dir = Path(run_dir)
    stored_cfg = config_from_run(run_dir)
    stored_run = R.read_json(run_dir / RUN_FILE) if (run_dir / RUN_FILE).exists() else {}
    if config is None:
        config = stored_cfg
    else:
        a, b = _config_dict(stored_cfg), _config_dict(config)
        diff = [k for k in sorted(set(a) | set(b))
                if a.get(k) != b.get(k) and k not in allow_config_change]
        if diff:
            raise ValueError(
                f"cannot resume {run_dir}: the config differs from {CONFIG_FILE} in "
                + "; ".join(f"{k} (stored {a.get(k)!r}, given {b.get(k)!r})" for k in diff)
                + (f"; only {', '.join(SAFE_TO_CHANGE)} may change (--allow-config-change)"
                   if set(diff) & set(SAFE_TO_CHANGE) else ""))
    stored_seeds = stored_run.get("seeds")
    if seeds is None:
        seeds = stored_seeds if stored_seeds is not None else 1
    elif stored_seeds is not None and seed_list(seeds) != list(stored_seeds):
        raise ValueError(f"cannot resume {run_dir}: seeds {seed_list(seeds)} differ from "
                         f"the stored seeds {stored_seeds}")
    return config, seeds


def _run_locked(config, seeds, run_dir: Path, resume: bool, checkpoint_every, keep_checkpoints,
                tensorboard, progress, stop_at_step, command, trainer, signals: DeferredSignals,
                t_start: float, allow_config_change=(), on_divergence="stop",
                allow_setup_change=False) -> RunResult:
    """`run` once the folder's lock is held."""
    from dmps_jax.train.loop import make_train

    stored_run: dict = {}
    setup = FP.setup()
    setup_changes: list[dict] = []
    if resume:
        stored_cfg = _config_dict(config_from_run(run_dir))
        config, seeds = check_resume(run_dir, config, seeds, allow_config_change)
        stored_run = R.read_json(run_dir / RUN_FILE) if (run_dir / RUN_FILE).exists() else {}
        setup_changes = _check_setup(run_dir, stored_run, setup, allow_setup_change)
        given_cfg = _config_dict(config)
        new_changes = [{"field": k, "from": stored_cfg.get(k), "to": given_cfg.get(k)}
                       for k in sorted(set(stored_cfg) | set(given_cfg))
                       if stored_cfg.get(k) != given_cfg.get(k)]
        if checkpoint_every is None:
            checkpoint_every = stored_run.get("checkpoint_every")
    elif (run_dir / CONFIG_FILE).exists():          # written since the check before the lock
        raise FileExistsError(f"{run_dir} already holds a run; pass resume=True to continue "
                              "it or choose another folder")
    else:
        seeds = 1 if seeds is None else seeds
    seeds = seed_list(seeds)
    checkpoint_every = validate_checkpoint_every(config, checkpoint_every)
    if stop_at_step is not None and stop_at_step % config.chunk_steps:
        raise ValueError(f"stop_at_step must be a multiple of chunk_steps={config.chunk_steps}")
    if trainer is None:     # seeds sharded over the local devices (`dmps_jax.train.sharding`)
        from dmps_jax.train.sharding import runner_mesh
        trainer = make_train(config, mesh=runner_mesh(len(seeds)))
    elif _config_dict(trainer.config) != _config_dict(config):
        raise ValueError("trainer.config differs from config")
    total, chunk = int(config.total_steps), int(config.chunk_steps)

    start_step, checkpoint, prev_sessions = 0, None, []
    if resume:          # before any restore: a shape change would read as a damaged checkpoint
        for step_ in reversed(checkpoint_steps(run_dir)):
            meta_ = _read_meta(run_dir, step_)
            if meta_ is not None:
                check_checkpoint_config(run_dir, meta_, stored_cfg, stored_run, step_)
                break
    template = abstract_state(trainer, seeds)
    check_memory(template, len(seeds))
    restored = (_restore_newest_intact(run_dir, template, seeds, quarantine=True)
                if resume else None)
    recorded = stored_run.get("checkpoint")
    if restored is None:
        if recorded is not None:
            raise CheckpointError(f"{run_dir}: {RUN_FILE} records checkpoint {recorded} but "
                                  f"{CHECKPOINT_DIR}/ holds none")
        state = trainer.init(seed_keys(seeds))
    else:
        state, start_step, meta = restored
        checkpoint = start_step
        check_checkpoint_config(run_dir, meta, stored_cfg, stored_run, start_step)
        if recorded is not None and start_step < recorded:
            print(f"warning: {run_dir}: resuming from checkpoint {start_step}, the newest intact "
                  f"one ({RUN_FILE} records checkpoint {recorded})", file=sys.stderr)
    # recorded changes after this checkpoint's step hold from it now (the check above applied
    # them to the checkpoint's config)
    config_changes = [c if c.get("step", 0) < start_step else {**c, "step": start_step}
                      for c in stored_run.get("config_changes", [])] if resume else []
    if resume:
        for c in new_changes:
            c["step"] = start_step
            print(f"note: {run_dir}: {c['field']} changes from {c['from']!r} to {c['to']!r} at "
                  f"step {start_step} (recorded in {RUN_FILE})", file=sys.stderr)
        config_changes += new_changes
        notice = R.unchecked_notice(run_dir)
        if notice:
            print(notice, file=sys.stderr)
        with _writing(f"the metrics files of {run_dir}"):
            for f in R.METRIC_FILES:
                cut = R.truncate_jsonl(run_dir / f, start_step)
                if cut.torn_tail:
                    print(f"note: {run_dir / f}: cut off a torn last row (a writer killed "
                          "mid-append)", file=sys.stderr)
        problems = R.history_problems(run_dir, seeds, chunk, eval_steps(config), start_step)
        if problems:
            raise R.MetricsError(f"cannot resume exactly: the metrics history up to step "
                                 f"{start_step} is incomplete: {R.problems_line(problems)}")
        if (run_dir / PROVENANCE_FILE).exists():
            old = R.read_json(run_dir / PROVENANCE_FILE)
            if "wall_time_s" not in old and "session_wall_time_s" in stored_run:
                # that session was killed: its time up to the last checkpoint, the work kept
                old["wall_time_s"] = stored_run["session_wall_time_s"]
                old["wall_time_to_checkpoint"] = True
            prev_sessions = old.pop("previous_sessions", []) + [old]
    run_info = {"seeds": seeds, "checkpoint_every": checkpoint_every,
                "keep_checkpoints": keep_checkpoints, "status": "running", "step": start_step,
                "checkpoint": checkpoint, "total_steps": total, "pid": os.getpid(),
                "shield": describe_shield(trainer.shield), "on_divergence": on_divergence}
    run_info["setup"] = setup
    if registry.plugin_modules(config):
        run_info["plugins"] = registry.plugin_modules(config)
    if config_changes:
        run_info["config_changes"] = config_changes
    setup_changes = stored_run.get("setup_changes", []) + [
        {**c, "step": start_step} for c in setup_changes]
    if setup_changes:
        run_info["setup_changes"] = setup_changes
    divergence = stored_run.get("divergence") if resume else None
    if divergence and divergence.get("step", 0) > start_step:
        divergence = None                   # it happened after the checkpoint: found again
    if divergence:
        run_info["divergence"] = divergence
    from dmps_jax.train.sharding import describe as describe_mesh
    mesh_info = describe_mesh(getattr(trainer, "mesh", None), len(seeds))
    prov = R.provenance(command=command, run_dir=str(run_dir), resumed_from_step=(
        start_step if resume else None), mesh=mesh_info, **({"config_changes": new_changes}
                                                            if resume and new_changes else {}))
    with _writing(f"the run files of {run_dir}"):
        if not resume:
            for f in R.METRIC_FILES:
                (run_dir / f).parent.mkdir(parents=True, exist_ok=True)
                (run_dir / f).write_text("")
        R.write_json(run_dir / CONFIG_FILE, _config_dict(config))
        R.write_json(run_dir / RUN_FILE, run_info)
        R.write_json(run_dir / PROVENANCE_FILE, {**prov, "previous_sessions": prev_sessions})

    writers = {f: R.JsonlWriter(run_dir / f) for f in R.METRIC_FILES}
    tb = R.TensorBoardLogger(run_dir / TB_DIR) if tensorboard else None
    mgr = _manager(run_dir, keep=keep_checkpoints)
    step, pending = start_step, None
    seen_finite: set = set()            # (seed, learner metric) pairs seen finite
    last_eval: list[dict] = []
    t_loop = time.monotonic()
    first_chunk_s = t_after_first = None
    steps_after_first = 0
    bar = _progress(total, start_step, progress, f"{config.env} {config.method} x{len(seeds)}")

    def confirm(saving: int) -> None:
        """Wait for the save of ``saving``; record it in run.json once it is on disk."""
        nonlocal checkpoint
        try:
            mgr.wait_until_finished()
        except Exception as e:
            raise SaveError(f"checkpoint save at step {saving} in {run_dir} failed "
                            f"({_cause(e)}); the last good checkpoint is "
                            f"{'none' if checkpoint is None else f'step {checkpoint}'}") from None
        checkpoint = saving
        run_info.update(step=step, checkpoint=saving,
                        session_wall_time_s=time.monotonic() - t_start)
        with _writing(run_dir / RUN_FILE):
            R.write_json(run_dir / RUN_FILE, run_info)

    try:
        while step < total and signals.received is None:
            t0 = time.monotonic()
            state, metrics = trainer.run_chunk(state)
            metrics = jax.device_get(metrics)
            new_step = int(np.asarray(metrics.step))
            if new_step != step + chunk:
                raise RuntimeError(f"run_chunk advanced {step} -> {new_step}, expected +{chunk}")
            step = new_step
            bad = nonfinite_seeds(trainer, state, metrics, seeds, seen_finite)
            if bad and divergence is None:
                divergence = {"step": step, "seeds": sorted({s for s, _ in bad}),
                              "what": sorted({w for _, w in bad})}
                run_info["divergence"] = divergence
                print(f"warning: {run_dir}: diverged: {R.divergence_text(divergence)}"
                      + ("; stopping (resume would diverge again; on_divergence='continue' "
                         "trains on)" if on_divergence == "stop" else "; training on"),
                      file=sys.stderr)
            if first_chunk_s is None:
                first_chunk_s = time.monotonic() - t0
                t_after_first = time.monotonic()
            else:
                steps_after_first += chunk
            evs = R.eval_rows(metrics, seeds)
            eps = R.episode_rows(metrics, seeds)
            trs = R.train_rows(metrics, seeds)
            for f, rows in ((R.EVAL_FILE, evs), (R.EPISODES_FILE, eps), (R.TRAIN_FILE, trs)):
                with _writing(run_dir / f):
                    writers[f].write(rows)
            if tb is not None:
                tb.log(evs, eps, trs)
            if evs:
                last_eval = evs
            post = {}
            if last_eval:
                post["eval_ret"] = f"{np.mean([r['return_mean'] for r in last_eval]):.2f}"
                post["eval_trig"] = f"{np.mean([r['triggers_per_episode'] for r in last_eval]):.2f}"
            if eps:
                post["ep_ret"] = f"{np.mean([r['return'] for r in eps]):.2f}"
            post["unsafe"] = sum(r["unsafe"] for r in trs)
            bar.set_postfix(post, refresh=False)
            bar.update(chunk)
            if pending is not None:
                confirm(pending)
                pending = None
            if step % checkpoint_every == 0 or step == total or signals.received is not None:
                try:
                    _save(mgr, state, {"step": step, "seeds": seeds,
                                       "config": _config_dict(config)})
                except Exception as e:
                    raise SaveError(f"checkpoint save at step {step} in {run_dir} failed "
                                    f"({_cause(e)})") from None
                pending = step
            if stop_at_step is not None and step >= stop_at_step:
                break
            if divergence is not None and on_divergence == "stop":
                break
        if pending is not None:
            confirm(pending)
            pending = None
    except SaveError as e:
        with contextlib.suppress(Exception):    # the save in flight, if any, is abandoned
            mgr.wait_until_finished()
        for tmp in (run_dir / CHECKPOINT_DIR).glob("*.orbax-checkpoint-tmp*"):
            shutil.rmtree(tmp, ignore_errors=True)  # a failed save's partial files: space back
        run_info.update(status="failed", error=str(e))
        with contextlib.suppress(OSError):      # the disk may be full: the error is what counts
            R.write_json(run_dir / RUN_FILE, run_info)
        raise
    finally:
        bar.close()
        for w in writers.values():
            w.close()
        if tb is not None:
            tb.close()
        with contextlib.suppress(Exception):    # every save was confirmed or has failed above
            mgr.close()

    completed = step >= total
    status = ("diverged" if divergence is not None
              else "completed" if completed else "interrupted" if signals.received is not None
              else "stopped")
    wall = time.monotonic() - t_start
    loop_s = time.monotonic() - t_loop
    rate = (steps_after_first / (time.monotonic() - t_after_first)
            if steps_after_first and t_after_first else None)
    sessions_wall = sum(s.get("wall_time_s") or 0.0 for s in prev_sessions) + wall
    info = {
        "env": config.env, "method": config.method, "profile": config.profile,
        "total_steps": total, "final_step": step, "completed": completed, "status": status,
        "checkpoint": checkpoint, "divergence": divergence,
        "resumed_from_step": start_step if resume else None,
        "wall_time_s": sessions_wall, "session_wall_time_s": wall, "loop_time_s": loop_s,
        "first_chunk_s": first_chunk_s, "env_steps_per_s": rate,
        "env_steps_per_s_note": "all seeds' steps count once (steps of one seed); updates and "
                                "evaluations included; the first (compiling) chunk excluded",
        "run_dir": str(run_dir),
    }
    with _writing(f"the results of {run_dir}"):
        summary = write_results(run_dir, config, seeds, info)
        from dmps_jax.train.plots import write_run_pictures
        write_run_pictures(run_dir, trainer, state, seeds)   # plots/episode.png
        run_info.update(status=status, step=step)
        R.write_json(run_dir / RUN_FILE, run_info)
        R.write_json(run_dir / PROVENANCE_FILE, {
            **prov, "wall_time_s": wall, "final_step": step, "completed": completed,
            "status": status, "env_steps_per_s": rate, "first_chunk_s": first_chunk_s,
            "peak_rss_mb": R.peak_rss_mb(), "previous_sessions": prev_sessions})
    if signals.received is not None and status == "interrupted":
        raise RunInterrupted(run_dir, step, checkpoint, signals.received)
    return RunResult(run_dir=run_dir, state=state, summary=summary, config=config, seeds=seeds,
                     trainer=trainer, completed=completed, status=status)


def write_results(run_dir: str | os.PathLike, config, seeds: Sequence[int],
                  info: dict | None = None) -> dict:
    """(Re)write summary.json, summary.md and the plots from the metrics files. The history is
    checked up to ``info["final_step"]`` (default ``config.total_steps``): damaged lines are left
    out, and any problem is recorded in the summary and printed as one warning line."""
    run_dir = Path(run_dir)
    notice = R.unchecked_notice(run_dir)
    if notice and (info or {}).get("resumed_from_step") is None:   # a resume said it already
        print(notice, file=sys.stderr)
    upto = (info or {}).get("final_step", config.total_steps)
    problems = R.history_problems(run_dir, seeds, config.chunk_steps, eval_steps(config), upto)
    if problems:
        print(f"warning: {run_dir}: summary of an incomplete metrics history: "
              f"{R.problems_line(problems)}", file=sys.stderr)
    evals = R.scan_jsonl(run_dir / R.EVAL_FILE).rows
    trains = R.scan_jsonl(run_dir / R.TRAIN_FILE).rows
    summary = R.summarize(evals, trains, seeds, config.eval_episodes, info, problems)
    R.write_json(run_dir / SUMMARY_JSON, summary)
    (run_dir / SUMMARY_MD).write_text(R.summary_markdown(summary))
    R.plot_learning_curves(evals, run_dir / PLOTS_DIR,
                           title=f"{config.env} / {config.method} / {config.profile}")
    return summary


def resume(run_dir: str | os.PathLike, **kwargs) -> RunResult:
    """Continue the run in ``run_dir`` from its latest checkpoint with its stored config."""
    return run(kwargs.pop("config", None), run_dir=run_dir, resume=True, **kwargs)


# ------------------------------------------------------------------------------------------
# loading a trained agent back
# ------------------------------------------------------------------------------------------
def load_state(run_dir: str | os.PathLike, step: int | None = None):
    """``(trainer, state, config, seeds, step)`` from a run's checkpoint: ``step``, or by default
    the newest intact one (damaged ones are reported on stderr and skipped, not moved).
    `CheckpointError` if that checkpoint is damaged or none is intact."""
    from dmps_jax.train.loop import make_train

    run_dir = Path(run_dir)
    config = config_from_run(run_dir)
    run_info = R.read_json(run_dir / RUN_FILE) if (run_dir / RUN_FILE).exists() else {}
    seeds = run_info.get("seeds", [0])
    steps = checkpoint_steps(run_dir)
    if not steps:
        raise FileNotFoundError(f"{run_dir} has no checkpoint")
    if step is not None and step not in steps:
        raise ValueError(f"no checkpoint at step {step} in {run_dir}; have {steps}")
    trainer = make_train(config)
    template = abstract_state(trainer, seeds)
    with _quiet_orbax():
        if step is None:
            state, step, _ = _restore_newest_intact(run_dir, template, seeds,
                                                    quarantine=False)
        else:
            mgr = _manager(run_dir, keep=None, read_only=True)
            try:
                state, _ = _restore(mgr, step, template)
            finally:
                mgr.close()
    return trainer, state, config, seeds, step


def load_agent(run_dir: str | os.PathLike, seed: int = 0, step: int | None = None):
    """``(env, params, pi_fn, q_fn, config)`` of one seed of a trained run (latest checkpoint by
    default): the benchmark env and its default params, the deterministic actor and the first
    critic as ``jax.tree_util.Partial`` pytrees (``pi_fn(obs) -> action``, ``q_fn(obs, action)``),
    ready for `dmps_jax.train.evaluate.evaluate`. Pass it the run's own shield,
    ``dmps_jax.train.registry.make_shield(config)`` (with all its options: a robust or
    continuous-time run keeps its certification); a shield *name* there means the plain
    sample-time shield."""
    from dmps_jax.envs.registry import make

    trainer, state, config, seeds, _ = load_state(run_dir, step)
    if seed not in seeds:
        raise ValueError(f"seed {seed} is not in this run (seeds {seeds})")
    pi_fn, q_fn = trainer.agent_fns(state, seeds.index(seed))
    env, params = make(config.env)
    return env, params, pi_fn, q_fn, config


def evaluate_agent(run_dir: str | os.PathLike, seed: int = 0, shield=None,
                   episodes: int = 10, key: int | jax.Array = 0, planner=None,
                   step: int | None = None) -> dict:
    """Evaluate a trained seed with `dmps_jax.train.evaluate.evaluate` through the shield the
    run trained with, rebuilt from its config with every option (`registry.make_shield`:
    planner, planner slots, continuous time, disturbance). Overrides change only what they
    name: ``shield`` a name ("dmps", "mps", "none") swaps the shield and keeps the run's
    certification options (a dmps shield gets the run's planner fields), a shield object is
    used as it is; ``planner`` replaces the dmps planner. The result's ``"shield"`` describes
    the shield used."""
    from dmps_jax.train.evaluate import evaluate
    from dmps_jax.train.registry import make_shield

    env, params, pi_fn, q_fn, config = load_agent(run_dir, seed, step)
    if shield is None or isinstance(shield, str):
        shield = make_shield(config, shield)
    if isinstance(key, (int, np.integer)):
        key = jax.random.PRNGKey(int(key))
    return evaluate(env, params, pi_fn, q_fn, key, shield=shield, episodes=episodes,
                    planner=planner)
