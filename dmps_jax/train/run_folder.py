"""What a run folder is and who may write it: its file names, the runner's errors, the one-writer
lock, deferred signals and the write guard.

The layout of the files themselves is `dmps_jax.train.results`'s; the reasoning behind each
mechanism is ``docs/fault_tolerance.md``. `dmps_jax.train.runner` uses all of it (and its names
are importable from there too).
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import signal
import socket
import sys
import threading
from pathlib import Path
from typing import Sequence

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
def writing(what: str):
    """Turn an ``OSError`` while writing ``what`` into a one-line `SaveError`."""
    try:
        yield
    except OSError as e:
        raise SaveError(f"cannot write {what}: {e.strerror or e} (errno {e.errno})") from None
