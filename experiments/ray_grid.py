"""The grid on a Ray cluster: ``python -m experiments.reproduce ... --ray [ADDRESS]``.

Each cell that is not completed becomes one Ray task with its resources (``--ray-cpus``, default
1, and ``--ray-gpus``, default 0, fractions allowed: 0.25 puts four cells on one GPU), which
runs the cell's ``experiments.run`` command line in the task's worker process (a fresh process
per task, ``max_calls=1``, so JAX starts clean and its memory is given back). Without
``ADDRESS`` Ray starts a local cluster of this machine's cores (``ray.init()``); with one it
joins that cluster (``host:port`` of its head, ``ray://host:port`` for Ray Client, or ``auto``).
Every node must see the repository and the grid folder at the same paths (a shared file
system): the tasks write the cells' run folders there, and the driver reads their progress
from them.

Faults: a task whose worker or node dies is retried by Ray (``--ray-retries``, default 3); a
retried task finds the cell's ``config.json`` and resumes the cell from its newest intact
checkpoint (`dmps_jax.train.runner`'s resume, bit-exact), so the cell ends byte-identical to an
uninterrupted run and loses only the steps since that checkpoint. A driver that dies takes the
tasks it owns with it (Ray's ownership); running the same command again plans the grid from the
folders and resumes every partial cell. Each cell's folder keeps its ``worker.log`` (the task's
output, appended per attempt) and ``ray_task.json`` (host, pid and start time of the latest
attempt). A cell's exit code counts as for the local pool: 0 completed, `INTERRUPTED_CODES`
interrupted (the grid stops), anything else failed.

An address that cannot be reached is a one-line `GridError` before anything is submitted (a
TCP connection to it is tried first, since ``ray.init`` itself retries for minutes).
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Sequence

from experiments.reproduce import (LOG_FILE, REPO, Cell, GridError, GridLock, _current_step,
                                   progress_line, record_exit, worker_command)

TASK_FILE = "ray_task.json"
CONNECT_TIMEOUT_S = 5.0
#: how long a task waits for the cell's run lock held by a previous attempt that is still
#: dying (a worker outlives its killed driver by a few seconds), before it runs anyway and
#: the runner refuses the held folder in one line
LOCK_WAIT_S = 120.0


def _wait_for_lock(folder: Path, timeout: float = LOCK_WAIT_S) -> None:
    """Return once ``<folder>/run.lock`` is free (or after ``timeout`` seconds)."""
    import fcntl
    path = folder / "run.lock"
    deadline = time.monotonic() + timeout
    while path.exists() and time.monotonic() < deadline:
        fd = os.open(path, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
            return
        except BlockingIOError:
            time.sleep(0.5)
        finally:
            os.close(fd)


def check_reachable(address: str) -> None:
    """`GridError` (one line) unless a TCP connection to ``address`` (``[ray://]host:port``)
    opens within `CONNECT_TIMEOUT_S`; ``auto`` is left to Ray."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise GridError(f"--ray {address}: expected host:port (or ray://host:port, or auto)")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise GridError(f"--ray {address}: no Ray cluster reachable there "
                        f"({e.strerror or type(e).__name__})") from None


def task_env(gpus: float) -> dict:
    """The environment the tasks get on top of their node's: the repository on
    ``PYTHONPATH``, this driver's ``XLA_FLAGS`` (the rounding setting) and, for a fraction of
    a GPU, no preallocation of the GPU's memory (several cells share it)."""
    env = {"PYTHONPATH": os.pathsep.join([str(REPO)] + (
        [os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}
    if os.environ.get("XLA_FLAGS"):
        env["XLA_FLAGS"] = os.environ["XLA_FLAGS"]
    if 0 < gpus < 1:
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


def connect(address: str | None, gpus: float):
    """``ray.init`` of a local cluster (``address`` None) or of ``address``; `GridError` (one
    line) when it cannot be reached or joined."""
    try:
        import ray
    except ImportError:
        raise GridError("--ray needs Ray: pip install -e \".[ray]\" -c constraints.txt") from None
    if address is not None:
        check_reachable(address)
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": task_env(gpus)}, logging_level="ERROR")
    except Exception as e:          # ConnectionError, RuntimeError, ValueError, ...
        text = str(e).strip().splitlines()
        raise GridError(f"--ray {address or '(local)'}: cannot join the cluster "
                        f"({text[0] if text else type(e).__name__})") from None
    return ray


def _cell_task(new_argv: list[str], resume_argv: list[str], run_dir: str) -> dict:
    """The task: one cell's ``experiments.run`` in this (fresh) worker process, a resume when
    the folder already holds the cell's run (a retry, or a partial cell). Returns
    ``{"rc", "host", "pid"}``."""
    from contextlib import redirect_stderr, redirect_stdout
    folder = Path(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    info = {"host": socket.gethostname(), "pid": os.getpid(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    (folder / TASK_FILE).write_text(json.dumps(info))
    _wait_for_lock(folder)
    argv = resume_argv if (folder / "config.json").exists() else new_argv
    with open(folder / LOG_FILE, "a") as log, redirect_stdout(log), redirect_stderr(log):
        print(f"# ray task on {info['host']} pid {info['pid']}: experiments.run "
              + " ".join(argv), flush=True)
        from dmps_jax import configure_cpu_rounding
        configure_cpu_rounding()        # a fresh worker: no JAX backend runs yet
        from experiments import run as run_cli
        try:
            rc = run_cli.main(argv)
        except SystemExit as e:         # argparse's exit on bad input
            rc = e.code if isinstance(e.code, int) else 1
        log.flush()
    return {**info, "rc": int(rc or 0)}


def _argv(cell: Cell, allow_setup_change: bool, plugins: Sequence[str],
          tensorboard: bool) -> tuple[list, list]:
    """The cell's ``experiments.run`` arguments for a new run and for a resume (the local
    pool's `worker_command` without its ``python -m experiments.run``)."""
    status = cell.status
    try:
        cell.status = "new"
        new = worker_command(cell, allow_setup_change, plugins, tensorboard)[3:]
        cell.status = "partial"
        resume = worker_command(cell, allow_setup_change, plugins, tensorboard)[3:]
    finally:
        cell.status = status
    return new, resume


def run_grid_ray(cells: list[Cell], out: Path, address: str | None = None, cpus: float = 1.0,
                 gpus: float = 0.0, retries: int = 3, progress_every: float = 1.0,
                 allow_setup_change: bool = False, plugins: Sequence[str] = (),
                 tensorboard: bool = False) -> int:
    """Train the cells that are not completed as Ray tasks (see the module docstring);
    returns the number of failed cells. Raises `GridError` (one line) for a cluster that
    cannot be reached, ``KeyboardInterrupt`` when a cell was interrupted or on Ctrl-C /
    SIGTERM (the running cells are asked to stop: each finishes its chunk and saves a
    checkpoint)."""
    import signal
    if cpus < 0 or gpus < 0 or (cpus == 0 and gpus == 0):
        raise GridError(f"--ray-cpus {cpus} / --ray-gpus {gpus}: a cell needs some resource")
    out.mkdir(parents=True, exist_ok=True)
    grid_lock = GridLock(out)
    try:
        ray = connect(address, gpus)
    except GridError:
        grid_lock.release()
        raise
    task = ray.remote(max_calls=1)(_cell_task)
    pending = [c for c in cells if c.status != "completed"]
    refs: dict = {}
    failed: list[Cell] = []
    tty = sys.stderr.isatty()
    t0, last_print = time.monotonic(), 0.0
    done_before = sum(c.status == "completed" for c in cells)
    res = ray.cluster_resources()
    slots = min(res.get("CPU", 0) / cpus if cpus else float("inf"),
                res.get("GPU", 0) / gpus if gpus else float("inf"))
    if slots < 1:
        grid_lock.release()
        ray.shutdown()
        raise GridError(f"the Ray cluster has {res.get('CPU', 0):g} CPU(s) and "
                        f"{res.get('GPU', 0):g} GPU(s): no room for one cell of {cpus:g} CPU(s)"
                        f" and {gpus:g} GPU(s)")
    workers = max(1, int(slots))

    def line() -> str:
        live = list(refs.values())
        steps = {id(c): _current_step(c) for c in live}
        shown = [c for c in live if steps[id(c)] > 0 or (c.run_dir / TASK_FILE).exists()]
        return progress_line(cells, shown, steps, min(workers, len(live)), done_before, failed,
                             t0, f" on Ray ({workers} cell slot(s))")

    def stop(*_):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, stop)
    try:
        for c in pending:
            c.run_dir.mkdir(parents=True, exist_ok=True)
            new, resume = _argv(c, allow_setup_change, plugins, tensorboard)
            ref = task.options(num_cpus=cpus, num_gpus=gpus, max_retries=retries,
                               retry_exceptions=False, name=c.name).remote(
                new, resume, str(c.run_dir))
            refs[ref] = c
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1, timeout=0.2)
            for ref in done:
                c = refs.pop(ref)
                why = ""
                try:
                    rc = ray.get(ref)["rc"]
                except ray.exceptions.RayError as e:   # retries used up, node lost, ...
                    rc, why = None, str(e).strip().splitlines()[0][:200]
                record_exit(c, rc, failed, why)
            if time.monotonic() - last_print >= (progress_every if tty else 30.0):
                last_print = time.monotonic()
                text = line()
                print(("\r" + text[:200].ljust(200)) if tty else text, file=sys.stderr,
                      end="" if tty else "\n", flush=True)
    except KeyboardInterrupt:
        # SIGINT to each running task: it finishes its chunk and saves a checkpoint
        for ref in refs:
            ray.cancel(ref, force=False)
        if refs:
            print("\ninterrupted: the running cells finish their chunk in flight and save a "
                  "checkpoint; signal again to stop them at once", file=sys.stderr, flush=True)
        try:
            ray.wait(list(refs), num_returns=len(refs), timeout=None)
        except KeyboardInterrupt:
            for ref in refs:
                ray.cancel(ref, force=True)
        print(f"\ninterrupted; run the same command again to continue the grid in {out}",
              file=sys.stderr)
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
        grid_lock.release()
        ray.shutdown()
    print(("\r" if tty else "") + line(), file=sys.stderr)
    return len(failed)
