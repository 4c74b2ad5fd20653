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

The runner's two helper modules: `dmps_jax.train.run_folder` (file names, the errors above,
the folder lock, deferred signals, the write guard) and `dmps_jax.train.checkpoints` (the state
on disk: host arrays, orbax, checksums, the walk to the newest intact checkpoint); their public
names are importable from here too (`__all__`).

``load_agent(run_dir, seed)`` gives back ``(env, params, pi_fn, q_fn, config)`` for evaluation
with `dmps_jax.train.evaluate.evaluate` through ``registry.make_shield(config)``, the shield the
run trained with (see `evaluate_agent`); ``run.json``'s ``shield`` records its description
(`dmps_jax.shield.protocol.describe`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.shield.protocol import describe as describe_shield
from dmps_jax.train import checkpoints as CK
from dmps_jax.train import fingerprint as FP
from dmps_jax.train import registry
from dmps_jax.train import results as R
from dmps_jax.train.checkpoints import (abstract_state, checkpoint_steps, state_from_host,
                                        state_to_host)
from dmps_jax.train.health import critic_bound, critic_health, critic_value, over_bound
from dmps_jax.train.loop import seed_keys
from dmps_jax.train.run_folder import (
    CHECKPOINT_DIR, CONFIG_FILE, DEFAULT_OUT, LOCK_FILE, PLOTS_DIR, PROVENANCE_FILE, RUN_FILE,
    SUMMARY_JSON, SUMMARY_MD, TB_DIR, CheckpointError, ConfigMismatchError, DeferredSignals,
    RunError, RunInterrupted, RunLock, RunLockedError, SaveError, SetupMismatchError, writing)

#: the runner's public names, those of its two helpers modules (`run_folder`: file names,
#: errors, the lock and signals; `checkpoints`: the state on disk) included
__all__ = [
    "CHECKPOINT_DIR", "CONFIG_FILE", "DEFAULT_OUT", "LOCK_FILE", "PLOTS_DIR", "PROVENANCE_FILE",
    "RUN_FILE", "SUMMARY_JSON", "SUMMARY_MD", "TB_DIR", "CheckpointError", "ConfigMismatchError",
    "DeferredSignals", "RunError", "RunInterrupted", "RunLock", "RunLockedError", "SaveError",
    "SetupMismatchError", "MAX_SEEDS", "SAFE_TO_CHANGE", "RunResult", "abstract_state",
    "check_memory", "check_resume", "checkpoint_steps", "config_from_run", "default_run_dir",
    "eval_steps", "evaluate_agent", "load_agent", "load_state", "nonfinite_seeds", "resume",
    "run", "seed_list", "state_bytes", "state_from_host", "state_to_host",
    "validate_checkpoint_every", "write_results",
]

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
        if CK.is_key(x):
            x = CK.key_data_shape(x)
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
        with DeferredSignals() as signals, CK.quiet_orbax():
            try:
                opts = _Options(resume, checkpoint_every, keep_checkpoints, tensorboard,
                                progress, stop_at_step, command, allow_config_change,
                                on_divergence, allow_setup_change)
                return _run_locked(config, seeds, run_dir, opts, trainer, signals, t_start)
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


@dataclasses.dataclass(frozen=True)
class _Options:
    """`run`'s options for one session of a run folder (see `run`)."""

    resume: bool
    checkpoint_every: int | None
    keep_checkpoints: int
    tensorboard: bool
    progress: bool
    stop_at_step: int | None
    command: Sequence[str] | str | None
    allow_config_change: Sequence[str] = ()
    on_divergence: str = "stop"
    allow_setup_change: bool = False


@dataclasses.dataclass
class _Session:
    """One session of a run folder, from the checks under the lock to the results: what
    `_begin` and `_restore` establish, and what the chunk loop (`_train`) advances."""

    run_dir: Path
    opts: _Options
    config: Any
    seeds: list
    trainer: Any
    checkpoint_every: int
    setup: dict
    stored_run: dict
    stored_cfg: dict | None = None
    setup_changes: list = dataclasses.field(default_factory=list)
    new_changes: list = dataclasses.field(default_factory=list)
    state: Any = None
    start_step: int = 0
    step: int = 0
    checkpoint: int | None = None
    config_changes: list = dataclasses.field(default_factory=list)
    prev_sessions: list = dataclasses.field(default_factory=list)
    divergence: dict | None = None
    run_info: dict = dataclasses.field(default_factory=dict)
    prov: dict = dataclasses.field(default_factory=dict)
    first_chunk_s: float | None = None
    t_after_first: float | None = None
    steps_after_first: int = 0
    t_loop: float = 0.0


def _run_locked(config, seeds, run_dir: Path, opts: _Options, trainer,
                signals: DeferredSignals, t_start: float) -> RunResult:
    """`run` once the folder's lock is held: the checks, the restore, the run files, the chunk
    loop, the results."""
    ses = _begin(config, seeds, run_dir, opts, trainer)
    _restore(ses)
    _write_run_files(ses)
    _train(ses, signals, t_start)
    return _finish(ses, signals, t_start)


def _begin(config, seeds, run_dir: Path, opts: _Options, trainer) -> _Session:
    """The checks before anything is restored: a resume's config, seeds and setup against the
    folder's (`check_resume`, `_check_setup`), the checkpoint period, the trainer."""
    from dmps_jax.train.loop import make_train

    stored_run: dict = {}
    stored_cfg = None
    setup = FP.setup()
    setup_changes: list[dict] = []
    new_changes: list[dict] = []
    checkpoint_every = opts.checkpoint_every
    if opts.resume:
        stored_cfg = _config_dict(config_from_run(run_dir))
        config, seeds = check_resume(run_dir, config, seeds, opts.allow_config_change)
        stored_run = R.read_json(run_dir / RUN_FILE) if (run_dir / RUN_FILE).exists() else {}
        setup_changes = _check_setup(run_dir, stored_run, setup, opts.allow_setup_change)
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
    if opts.stop_at_step is not None and opts.stop_at_step % config.chunk_steps:
        raise ValueError(f"stop_at_step must be a multiple of chunk_steps={config.chunk_steps}")
    if trainer is None:     # seeds sharded over the local devices (`dmps_jax.train.sharding`)
        from dmps_jax.train.sharding import runner_mesh
        trainer = make_train(config, mesh=runner_mesh(len(seeds)))
    elif _config_dict(trainer.config) != _config_dict(config):
        raise ValueError("trainer.config differs from config")
    return _Session(run_dir=run_dir, opts=opts, config=config, seeds=seeds, trainer=trainer,
                    checkpoint_every=checkpoint_every, setup=setup, stored_run=stored_run,
                    stored_cfg=stored_cfg, setup_changes=setup_changes,
                    new_changes=new_changes)


def _restore(ses: _Session) -> None:
    """The state to start from: fresh, or a resume's newest intact checkpoint (its config
    checked), the metrics files cut back to it and their history checked, the earlier
    sessions' provenance kept."""
    run_dir, trainer, seeds, stored_run = ses.run_dir, ses.trainer, ses.seeds, ses.stored_run
    resume = ses.opts.resume
    if resume:          # before any restore: a shape change would read as a damaged checkpoint
        for step_ in reversed(checkpoint_steps(run_dir)):
            meta_ = CK.read_meta(run_dir, step_)
            if meta_ is not None:
                check_checkpoint_config(run_dir, meta_, ses.stored_cfg, stored_run, step_)
                break
    template = abstract_state(trainer, seeds)
    check_memory(template, len(seeds))
    restored = (CK.restore_newest_intact(run_dir, template, seeds, quarantine=True)
                if resume else None)
    recorded = stored_run.get("checkpoint")
    if restored is None:
        if recorded is not None:
            raise CheckpointError(f"{run_dir}: {RUN_FILE} records checkpoint {recorded} but "
                                  f"{CHECKPOINT_DIR}/ holds none")
        ses.state = trainer.init(seed_keys(seeds))
    else:
        ses.state, ses.start_step, meta = restored
        ses.checkpoint = ses.start_step
        check_checkpoint_config(run_dir, meta, ses.stored_cfg, stored_run, ses.start_step)
        if recorded is not None and ses.start_step < recorded:
            print(f"warning: {run_dir}: resuming from checkpoint {ses.start_step}, the newest "
                  f"intact one ({RUN_FILE} records checkpoint {recorded})", file=sys.stderr)
    ses.step = start_step = ses.start_step
    if not resume:
        return
    # recorded changes after this checkpoint's step hold from it now (the check above applied
    # them to the checkpoint's config)
    ses.config_changes = [c if c.get("step", 0) < start_step else {**c, "step": start_step}
                          for c in stored_run.get("config_changes", [])]
    for c in ses.new_changes:
        c["step"] = start_step
        print(f"note: {run_dir}: {c['field']} changes from {c['from']!r} to {c['to']!r} at "
              f"step {start_step} (recorded in {RUN_FILE})", file=sys.stderr)
    ses.config_changes += ses.new_changes
    notice = R.unchecked_notice(run_dir)
    if notice:
        print(notice, file=sys.stderr)
    with writing(f"the metrics files of {run_dir}"):
        for f in R.METRIC_FILES:
            cut = R.truncate_jsonl(run_dir / f, start_step)
            if cut.torn_tail:
                print(f"note: {run_dir / f}: cut off a torn last row (a writer killed "
                      "mid-append)", file=sys.stderr)
    problems = R.history_problems(run_dir, seeds, int(ses.config.chunk_steps),
                                  eval_steps(ses.config), start_step)
    if problems:
        raise R.MetricsError(f"cannot resume exactly: the metrics history up to step "
                             f"{start_step} is incomplete: {R.problems_line(problems)}")
    if (run_dir / PROVENANCE_FILE).exists():
        old = R.read_json(run_dir / PROVENANCE_FILE)
        if "wall_time_s" not in old and "session_wall_time_s" in stored_run:
            # that session was killed: its time up to the last checkpoint, the work kept
            old["wall_time_s"] = stored_run["session_wall_time_s"]
            old["wall_time_to_checkpoint"] = True
        ses.prev_sessions = old.pop("previous_sessions", []) + [old]


def _write_run_files(ses: _Session) -> None:
    """``run.json`` (the session's record), ``config.json``, ``provenance.json`` and, for a
    new run, the empty metrics files."""
    config, trainer, run_dir, opts = ses.config, ses.trainer, ses.run_dir, ses.opts
    stored_run, start_step = ses.stored_run, ses.start_step
    run_info = {"seeds": ses.seeds, "checkpoint_every": ses.checkpoint_every,
                "keep_checkpoints": opts.keep_checkpoints, "status": "running",
                "step": start_step, "checkpoint": ses.checkpoint,
                "total_steps": int(config.total_steps), "pid": os.getpid(),
                "shield": describe_shield(trainer.shield), "on_divergence": opts.on_divergence}
    run_info["setup"] = ses.setup
    if trainer.true_system is not None:
        run_info["true_system"] = trainer.true_system.name
        cal = registry.calibration(config)
        if cal is not None:
            run_info["calibration"] = {"W": [float(w) for w in cal.W],
                                       "worst": [float(w) for w in cal.worst],
                                       "transitions": cal.n, "method": cal.method,
                                       "factor": cal.factor, "meaning": cal.meaning()}
    if registry.plugin_modules(config):
        run_info["plugins"] = registry.plugin_modules(config)
    if ses.config_changes:
        run_info["config_changes"] = ses.config_changes
    setup_changes = stored_run.get("setup_changes", []) + [
        {**c, "step": start_step} for c in ses.setup_changes]
    if setup_changes:
        run_info["setup_changes"] = setup_changes
    divergence = stored_run.get("divergence") if opts.resume else None
    if divergence and divergence.get("step", 0) > start_step:
        divergence = None                   # it happened after the checkpoint: found again
    if divergence:
        run_info["divergence"] = divergence
    ses.divergence, ses.run_info = divergence, run_info
    from dmps_jax.train.sharding import describe as describe_mesh
    mesh_info = describe_mesh(getattr(trainer, "mesh", None), len(ses.seeds))
    ses.prov = R.provenance(
        command=opts.command, run_dir=str(run_dir),
        resumed_from_step=start_step if opts.resume else None, mesh=mesh_info,
        **({"config_changes": ses.new_changes} if opts.resume and ses.new_changes else {}))
    with writing(f"the run files of {run_dir}"):
        if not opts.resume:
            for f in R.METRIC_FILES:
                (run_dir / f).parent.mkdir(parents=True, exist_ok=True)
                (run_dir / f).write_text("")
        R.write_json(run_dir / CONFIG_FILE, _config_dict(config))
        R.write_json(run_dir / RUN_FILE, run_info)
        R.write_json(run_dir / PROVENANCE_FILE, {**ses.prov,
                                                 "previous_sessions": ses.prev_sessions})


def _train(ses: _Session, signals: DeferredSignals, t_start: float) -> None:
    """The chunk loop: run a chunk, check it for divergence, append its rows, checkpoint at
    the period, the end and a deferred signal (each save confirmed in ``run.json`` once on
    disk, while the next chunk runs), until the end, ``stop_at_step``, a signal or a
    divergence under ``on_divergence="stop"``."""
    config, trainer, run_dir, opts, seeds = (ses.config, ses.trainer, ses.run_dir, ses.opts,
                                             ses.seeds)
    total, chunk = int(config.total_steps), int(config.chunk_steps)
    run_info = ses.run_info
    writers = {f: R.JsonlWriter(run_dir / f) for f in R.METRIC_FILES}
    tb = R.TensorBoardLogger(run_dir / TB_DIR) if opts.tensorboard else None
    mgr = CK.manager(run_dir, keep=opts.keep_checkpoints)
    pending = None
    seen_finite: set = set()            # (seed, learner metric) pairs seen finite
    last_eval: list[dict] = []
    ses.t_loop = time.monotonic()
    bar = _progress(total, ses.start_step, opts.progress,
                    f"{config.env} {config.method} x{len(seeds)}")
    critic = critic_bound(config, trainer.env, trainer.env_params)
    critic_warned = False

    def confirm(saving: int) -> None:
        """Wait for the save of ``saving``; record it in run.json once it is on disk."""
        try:
            mgr.wait_until_finished()
        except Exception as e:
            last = "none" if ses.checkpoint is None else f"step {ses.checkpoint}"
            raise SaveError(f"checkpoint save at step {saving} in {run_dir} failed "
                            f"({CK.cause(e)}); the last good checkpoint is {last}") from None
        ses.checkpoint = saving
        run_info.update(step=ses.step, checkpoint=saving,
                        session_wall_time_s=time.monotonic() - t_start)
        with writing(run_dir / RUN_FILE):
            R.write_json(run_dir / RUN_FILE, run_info)

    try:
        while ses.step < total and signals.received is None:
            t0 = time.monotonic()
            ses.state, metrics = trainer.run_chunk(ses.state)
            metrics = jax.device_get(metrics)
            new_step = int(np.asarray(metrics.step))
            if new_step != ses.step + chunk:
                raise RuntimeError(f"run_chunk advanced {ses.step} -> {new_step}, expected "
                                   f"+{chunk}")
            ses.step = step = new_step
            bad = nonfinite_seeds(trainer, ses.state, metrics, seeds, seen_finite)
            if bad and ses.divergence is None:
                ses.divergence = {"step": step, "seeds": sorted({s for s, _ in bad}),
                                  "what": sorted({w for _, w in bad})}
                run_info["divergence"] = ses.divergence
                print(f"warning: {run_dir}: diverged: {R.divergence_text(ses.divergence)}"
                      + ("; stopping (resume would diverge again; on_divergence='continue' "
                         "trains on)" if opts.on_divergence == "stop" else "; training on"),
                      file=sys.stderr)
            if ses.first_chunk_s is None:
                ses.first_chunk_s = time.monotonic() - t0
                ses.t_after_first = time.monotonic()
            else:
                ses.steps_after_first += chunk
            evs = R.eval_rows(metrics, seeds)
            eps = R.episode_rows(metrics, seeds)
            trs = R.train_rows(metrics, seeds)
            if critic is not None:
                for row in trs:
                    row["critic_over_bound"] = over_bound(row, critic["bound"])
                over = [row for row in trs if row["critic_over_bound"]]
                if over and not critic_warned:
                    critic_warned = True
                    value, name = critic_value(over[0])
                    print(f"warning: {run_dir}: step {step}: the critic's {name} {value:.4g} "
                          f"(seed {over[0]['seed']}) is above the {critic['source']} bound "
                          f"{critic['bound']:.4g}, which no true return exceeds; training on "
                          "(later chunks above it are counted in train.jsonl, "
                          "critic_over_bound, and the summary; docs/fidelity.md)",
                          file=sys.stderr)
            for f, rows in ((R.EVAL_FILE, evs), (R.EPISODES_FILE, eps), (R.TRAIN_FILE, trs)):
                with writing(run_dir / f):
                    writers[f].write(rows)
            if tb is not None:
                tb.log(evs, eps, trs)
            if evs:
                last_eval = evs
            bar.set_postfix(_progress_postfix(last_eval, eps, trs), refresh=False)
            bar.update(chunk)
            if pending is not None:
                confirm(pending)
                pending = None
            if step % ses.checkpoint_every == 0 or step == total or signals.received is not None:
                try:
                    CK.save(mgr, ses.state, {"step": step, "seeds": seeds,
                                           "config": _config_dict(config)})
                except Exception as e:
                    raise SaveError(f"checkpoint save at step {step} in {run_dir} failed "
                                    f"({CK.cause(e)})") from None
                pending = step
            if opts.stop_at_step is not None and step >= opts.stop_at_step:
                break
            if ses.divergence is not None and opts.on_divergence == "stop":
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


def _progress_postfix(last_eval: list, eps: list, trs: list) -> dict:
    """The progress bar's figures: the last evaluation's return and triggers, the chunk's
    episode return and unsafe steps."""
    post = {}
    if last_eval:
        post["eval_ret"] = f"{np.mean([r['return_mean'] for r in last_eval]):.2f}"
        post["eval_trig"] = f"{np.mean([r['triggers_per_episode'] for r in last_eval]):.2f}"
    if eps:
        post["ep_ret"] = f"{np.mean([r['return'] for r in eps]):.2f}"
    post["unsafe"] = sum(r["unsafe"] for r in trs)
    return post


def _finish(ses: _Session, signals: DeferredSignals, t_start: float) -> RunResult:
    """The session's results: the summary, the pictures, the final ``run.json`` and
    ``provenance.json``; `RunInterrupted` after a deferred signal."""
    config, trainer, run_dir, seeds = ses.config, ses.trainer, ses.run_dir, ses.seeds
    total, step, run_info = int(config.total_steps), ses.step, ses.run_info
    completed = step >= total
    status = ("diverged" if ses.divergence is not None
              else "completed" if completed else "interrupted" if signals.received is not None
              else "stopped")
    wall = time.monotonic() - t_start
    loop_s = time.monotonic() - ses.t_loop
    rate = (ses.steps_after_first / (time.monotonic() - ses.t_after_first)
            if ses.steps_after_first and ses.t_after_first else None)
    sessions_wall = sum(s.get("wall_time_s") or 0.0 for s in ses.prev_sessions) + wall
    info = {
        "env": config.env, "method": config.method, "profile": config.profile,
        "total_steps": total, "final_step": step, "completed": completed, "status": status,
        "checkpoint": ses.checkpoint, "divergence": ses.divergence,
        "resumed_from_step": ses.start_step if ses.opts.resume else None,
        "wall_time_s": sessions_wall, "session_wall_time_s": wall, "loop_time_s": loop_s,
        "first_chunk_s": ses.first_chunk_s, "env_steps_per_s": rate,
        "env_steps_per_s_note": "all seeds' steps count once (steps of one seed); updates and "
                                "evaluations included; the first (compiling) chunk excluded",
        "run_dir": str(run_dir),
    }
    if trainer.true_system is not None:
        info["true_system"] = trainer.true_system.name
        info["shield"] = run_info["shield"]
    if trainer.monitor is not None:
        info["recalibration"] = recalibration_record(trainer, ses.state, seeds)
    with writing(f"the results of {run_dir}"):
        summary = write_results(run_dir, config, seeds, info, trainer.env, trainer.env_params)
        from dmps_jax.train.plots import write_run_pictures
        write_run_pictures(run_dir, trainer, ses.state, seeds)   # plots/episode.png
        run_info.update(status=status, step=step)
        R.write_json(run_dir / RUN_FILE, run_info)
        R.write_json(run_dir / PROVENANCE_FILE, {
            **ses.prov, "wall_time_s": wall, "final_step": step, "completed": completed,
            "status": status, "env_steps_per_s": rate, "first_chunk_s": ses.first_chunk_s,
            "peak_rss_mb": R.peak_rss_mb(), "previous_sessions": ses.prev_sessions})
    if signals.received is not None and status == "interrupted":
        raise RunInterrupted(run_dir, step, ses.checkpoint, signals.received)
    return RunResult(run_dir=run_dir, state=ses.state, summary=summary, config=config,
                     seeds=seeds, trainer=trainer, completed=completed, status=status)


def write_results(run_dir: str | os.PathLike, config, seeds: Sequence[int],
                  info: dict | None = None, env=None, env_params=None) -> dict:
    """(Re)write summary.json, summary.md and the plots from the metrics files. The history is
    checked up to ``info["final_step"]`` (default ``config.total_steps``): damaged lines are left
    out, and any problem is recorded in the summary and printed as one warning line. A TD3-family
    run's critic values are checked against the task's return bound
    (`dmps_jax.train.health.critic_health`, ``env`` / ``env_params``: the run's, default the
    registry's): ``summary["critic_health"]``, ``plots/critic_health.png``, and a line in
    summary.md when a chunk exceeds it (the chunk loop warns of the first one)."""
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
    health = critic_health(config, trains, env, env_params)
    if health is not None:      # the training loop has warned already: no second line
        summary["critic_health"] = health
    R.write_json(run_dir / SUMMARY_JSON, summary)
    (run_dir / SUMMARY_MD).write_text(R.summary_markdown(summary))
    title = f"{config.env} / {config.method} / {config.profile}"
    R.plot_learning_curves(evals, run_dir / PLOTS_DIR, title=title)
    if health is not None:
        R.plot_critic_health(trains, health, run_dir / PLOTS_DIR, title=title)
    return summary


def resume(run_dir: str | os.PathLike, **kwargs) -> RunResult:
    """Continue the run in ``run_dir`` from its latest checkpoint with its stored config."""
    return run(kwargs.pop("config", None), run_dir=run_dir, resume=True, **kwargs)


# ------------------------------------------------------------------------------------------
# loading a trained agent back
# ------------------------------------------------------------------------------------------
def recalibration_record(trainer, state, seeds) -> dict:
    """Where online re-calibration left each seed (`dmps_jax.shield.monitor.MonitorState`):
    ``{"factor", "w_max", "seeds": {seed: {"W", "worst", "outside_steps",
    "first_outside_step", "backup_only"}}}`` (the summary's ``recalibration``; a ``w_max``
    entry None is unbounded: positions and headings)."""
    mon = trainer.monitor
    m = jax.tree_util.tree_map(np.asarray, state.seeds.monitor)
    return {"factor": mon.factor,
            "w_max": [float(w) if np.isfinite(w) else None for w in mon.w_max],
            "seeds": {str(s): {"W": [float(w) for w in m.W[i]],
                               "worst": [float(w) for w in m.worst[i]],
                               "outside_steps": int(m.violations[i]),
                               "first_outside_step": int(m.first[i]),
                               "backup_only": bool(m.backup_only[i])}
                      for i, s in enumerate(seeds)}}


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
    with CK.quiet_orbax():
        if step is None:
            state, step, _ = CK.restore_newest_intact(run_dir, template, seeds,
                                                    quarantine=False)
        else:
            mgr = CK.manager(run_dir, keep=None, read_only=True)
            try:
                state, _ = CK.restore(mgr, step, template)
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
    sample-time shield. A run that re-calibrated online (``config.recalibrate``) certifies
    with each seed's own box: take the shield from `load_state`'s trainer,
    ``trainer.shield_of(state, index)`` (as `evaluate_agent` does)."""
    trainer, state, config, seeds, _ = load_state(run_dir, step)
    if seed not in seeds:
        raise ValueError(f"seed {seed} is not in this run (seeds {seeds})")
    pi_fn, q_fn = trainer.agent_fns(state, seeds.index(seed))
    env, params = registry.make_env(config)
    return env, params, pi_fn, q_fn, config


def evaluate_agent(run_dir: str | os.PathLike, seed: int = 0, shield=None,
                   episodes: int = 10, key: int | jax.Array = 0, planner=None,
                   step: int | None = None) -> dict:
    """Evaluate a trained seed with `dmps_jax.train.evaluate.evaluate` through the shield the
    run trained with, rebuilt with every option (`Trainer.shield_of`: planner, planner slots,
    continuous time, disturbance, calibrated or re-calibrated box), on the run's true
    system when it trained on one (``config.true_system``; the result's ``"system"``).
    Overrides change only what they name: ``shield`` a name ("dmps", "mps", "none") swaps the
    shield and keeps the run's certification options (a dmps shield gets the run's planner
    fields), a shield object is used as it is; ``planner`` replaces the dmps planner. The
    result's ``"shield"`` describes the shield used."""
    from dmps_jax.train.evaluate import evaluate

    trainer, state, _, seeds, _ = load_state(run_dir, step)
    if seed not in seeds:
        raise ValueError(f"seed {seed} is not in this run (seeds {seeds})")
    index = seeds.index(seed)
    pi_fn, q_fn = trainer.agent_fns(state, index)
    if isinstance(key, (int, np.integer)):
        key = jax.random.PRNGKey(int(key))
    return evaluate(trainer.env, trainer.env_params, pi_fn, q_fn, key,
                    shield=trainer.shield_of(state, index, shield), episodes=episodes,
                    planner=planner, true_system=trainer.true_system)
