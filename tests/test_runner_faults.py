"""Fault injection for the host runner (dmps_jax.train.runner): damaged checkpoints, torn and
deleted metrics rows, two writers, failed saves, SIGTERM / SIGINT (also during compilation) and
kill -9. Every fault must end either exactly like an uninterrupted run (bitwise state, identical
metrics) or with a one-line error; never silently different.

One tiny td3 run is compiled once (module fixture) and its trainer reused in process; the
subprocess tests pay their own compilation (one in the default suite, the kill -9 series slow).
"""
from __future__ import annotations

import json
import os
import random
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from dmps_jax.train import results as R
from dmps_jax.train import checkpoints, runner

#: one xdist worker for the whole module, so that its module fixtures are built once
pytestmark = pytest.mark.xdist_group("runner-faults")

ROOT = Path(__file__).resolve().parents[1]
ENV = "single-gate-point"
TINY = dict(total_steps=1000, warmup_steps=250, update_every=250, chunk_steps=250,
            eval_every=500, eval_episodes=2, hidden=(16, 16), batch_size=32, buffer_size=2000)
#: the same config on the command line
CLI_TINY = ["--env", ENV, "--method", "td3", "--steps", "1000", "--warmup-steps", "250",
            "--update-every", "250", "--chunk-steps", "250", "--eval-every", "500",
            "--eval-episodes", "2", "--hidden", "16,16", "--batch-size", "32",
            "--buffer-size", "2000", "--checkpoint-every", "250", "--no-progress"]


def tiny():
    from dmps_jax.train.config import make_config
    return make_config(ENV, "td3", "quick", **TINY)


CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                 "jax_persistent_cache_min_entry_size_bytes")


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    """A persistent compilation cache shared by this file's processes: the chunk is compiled
    once for the CLI processes and the in-process reference run."""
    cache = tmp_path_factory.mktemp("jax_cache")
    old = {k: getattr(jax.config, k) for k in CACHE_OPTIONS}
    for k, v in zip(CACHE_OPTIONS, (str(cache), 0, 0)):
        jax.config.update(k, v)
    yield cache
    for k, v in old.items():
        jax.config.update(k, v)


@pytest.fixture(scope="module")
def full(tmp_path_factory, compile_cache):
    """The uninterrupted reference run (checkpoints every chunk); its trainer is reused."""
    return runner.run(tiny(), 1, run_dir=tmp_path_factory.mktemp("full") / "run",
                      checkpoint_every=250, progress=False)


def _assert_same_as_full(full, result):
    """The run of ``result`` (a `RunResult`) finished exactly like ``full``: bitwise final state,
    identical metrics, a complete history and the same summary numbers."""
    run_dir = result.run_dir
    assert result.completed and result.status == "completed"
    la, ta = jax.tree_util.tree_flatten(full.state)
    lb, tb = jax.tree_util.tree_flatten(result.state)
    assert ta == tb
    for x, y in zip(la, lb):
        if checkpoints.is_key(x):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    for f in R.METRIC_FILES:
        assert R.read_jsonl(run_dir / f) == R.read_jsonl(full.run_dir / f), f
    s = R.read_json(run_dir / "summary.json")
    assert s["history_complete"] and s["status"] == "completed"
    assert s["per_seed"] == full.summary["per_seed"] and s["mean"] == full.summary["mean"]
    assert R.read_json(run_dir / "run.json")["status"] == "completed"


def _one_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def _partial(full, run_dir, stop_at_step=750):
    """A run of the same config stopped after ``stop_at_step`` (checkpoints every chunk)."""
    return runner.run(full.config, 1, run_dir=run_dir, checkpoint_every=250, progress=False,
                      stop_at_step=stop_at_step, trainer=full.trainer)


# ------------------------------------------------------------------------------ signals (CLI)
def _cli(args, cache: Path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_COMPILATION_CACHE_DIR": str(cache),
           **{k.upper(): "0" for k in CACHE_OPTIONS[1:]}}
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(cond, proc, timeout=300.0) -> bool:
    """Poll ``cond`` until it holds (True) or ``proc`` has ended (False)."""
    t0 = time.time()
    while not cond():
        if proc.poll() is not None:
            return False
        assert time.time() - t0 < timeout
        time.sleep(0.01)
    return True


def test_sigint_during_compilation_and_a_second_writer(compile_cache, tmp_path, request):
    """A real CLI process: while it compiles its first chunk a second writer is refused, then
    SIGINT: no crash, exit 130, one line, a checkpoint after the first chunk; the resumed run
    ends exactly like the uninterrupted one. (First in this file: its compilation fills the
    cache the in-process reference run then reads.)"""
    run_dir = tmp_path / "run"
    # the chunk must really be compiled: if this process has already filled the shared cache
    # (another order of tests, pytest-xdist), the CLI gets a cold cache of its own
    warm = any(compile_cache.glob("jit__run_chunk*"))
    proc = _cli([*CLI_TINY, "--run-dir", str(run_dir)],
                tmp_path / "cold_cache" if warm else compile_cache)
    try:
        assert _wait_for(lambda: (run_dir / "run.json").exists(), proc), proc.communicate()
        with pytest.raises(runner.RunLockedError, match=f"pid {proc.pid} "):
            runner.resume(run_dir, progress=False)       # refused before any compilation
        time.sleep(3.0)             # into the first chunk's compilation (it takes >10 s here)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    line = _one_line(err)
    assert line.startswith("SIGINT: run interrupted at step 250, checkpoint at step 250")
    assert line.endswith(f"--resume {run_dir}")
    assert R.read_json(run_dir / "run.json")["status"] == "interrupted"
    full = request.getfixturevalue("full")
    _assert_same_as_full(full, runner.resume(run_dir, progress=False, trainer=full.trainer))



# ------------------------------------------------------------------------------ checkpoints
def _largest_file(ck: Path) -> Path:
    """The largest array data file of checkpoint folder ``ck`` (the replay buffer's)."""
    return max(ck.glob("state/ocdbt.process_0/d/*"), key=lambda p: p.stat().st_size)


def _flip_until_caught(run_dir: Path, step: int):
    """Flip one byte of the checkpoint's largest file, from its middle on, until restoring
    that checkpoint fails: a flip can land where it changes nothing (the arrays restore bit
    for bit, `test_every_flipped_byte_is_caught_or_harmless`), and then another is flipped."""
    f = _largest_file(run_dir / "checkpoints" / str(step))
    data = bytearray(f.read_bytes())
    for k in range(32):
        data[(len(data) // 2 + 997 * k) % len(data)] ^= 0xFF
        f.write_bytes(bytes(data))
        try:
            runner.load_state(run_dir, step=step)
        except runner.CheckpointError:
            return
    raise AssertionError(f"32 flipped bytes of {f} all restored intact")


def _truncate(ck: Path):
    """Truncate checkpoint folder ``ck``'s array data files to half, largest first, until
    restoring it fails: a file's second half can hold nothing the restore reads (seen once in
    a full run: the checkpoint restored intact, every array's checksum equal)."""
    run_dir, step = ck.parent.parent, int(ck.name)
    for f in sorted(ck.glob("state/ocdbt.process_0/d/*"), key=lambda p: -p.stat().st_size):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
        try:
            runner.load_state(run_dir, step=step)
        except runner.CheckpointError:
            return
    raise AssertionError(f"every data file of {ck} truncated, and it restored intact")


def _remove(ck: Path):
    _largest_file(ck).unlink()


def test_damaged_checkpoints_fall_back(full, tmp_path, capsys):
    """A byte flipped in the newest checkpoint, a file truncated in the one before: both are
    reported, moved aside, and the run resumes from the third and ends exactly like `full`."""
    part = _partial(full, tmp_path / "run")
    assert runner.checkpoint_steps(part.run_dir) == [250, 500, 750]
    _flip_until_caught(part.run_dir, 750)
    _truncate(part.run_dir / "checkpoints" / "500")
    capsys.readouterr()
    result = runner.resume(part.run_dir, progress=False, trainer=full.trainer)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 5, lines       # 2 damaged, 2 moved, 1 resuming from
    # which of the equal-sized buffer files is largest varies; zstd notices some flips itself
    assert re.search(r"checkpoint 750 (is damaged: 1 array\(s\) differ from their saved "
                     r"checksum|cannot be read)", lines[0]), lines[0]
    assert "checkpoint 500 cannot be read" in lines[1]
    assert "resuming from checkpoint 250, the newest intact one" in lines[-1]
    assert sorted(p.name for p in (part.run_dir / "checkpoints_damaged").iterdir()) == [
        "500", "750"]
    _assert_same_as_full(full, result)


def test_every_flipped_byte_is_caught_or_harmless(tmp_path):
    """One byte flipped at 24 places across a checkpoint's data files (random arrays, which
    zstd stores nearly raw): each restore either raises `CheckpointError` or gives back the
    saved arrays bit for bit; the checksum catches what the decoder does not."""
    rng = np.random.default_rng(0)
    host = {"buffer": rng.normal(size=(4000, 4)).astype(np.float32),
            "count": np.arange(7, dtype=np.int32), "step": np.int32(250)}
    mgr = checkpoints.manager(tmp_path, keep=1)
    checkpoints.save(mgr, host, {"step": 250})
    mgr.wait_until_finished()
    files = sorted((tmp_path / "checkpoints" / "250").glob("state/ocdbt.process_0/d/*"))
    places = [(f, i) for f in files for i in np.linspace(0, f.stat().st_size - 1, 24 // len(
        files) + 1, dtype=int)]
    outcomes = []
    for f, i in places:
        data = bytearray(f.read_bytes())
        data[i] ^= 0x5A
        f.write_bytes(bytes(data))
        try:
            restored, _ = checkpoints.restore(mgr, 250, host)
            for k in host:
                assert np.asarray(restored[k]).tobytes() == host[k].tobytes(), (f, i, k)
            outcomes.append("harmless")
        except runner.CheckpointError as e:
            outcomes.append("checksum" if "checksum" in str(e) else "unreadable")
        data[i] ^= 0x5A
        f.write_bytes(bytes(data))
    mgr.close()
    assert "checksum" in outcomes, outcomes


def test_no_intact_checkpoint_stops_with_one_line(full, tmp_path, capsys):
    part = _partial(full, tmp_path / "run", stop_at_step=500)
    _remove(part.run_dir / "checkpoints" / "500")
    # truncated, not a flipped byte: a flip can land where it changes nothing
    # (test_every_flipped_byte_is_caught_or_harmless), which left 250 intact in one CI run
    _truncate(part.run_dir / "checkpoints" / "250")
    capsys.readouterr()
    with pytest.raises(runner.CheckpointError, match="no checkpoint this trainer can restore") as e:
        runner.resume(part.run_dir, progress=False, trainer=full.trainer)
    assert "\n" not in str(e.value)
    assert "checkpoint 500 cannot be read" in capsys.readouterr().err
    assert runner.checkpoint_steps(part.run_dir) == [250, 500]      # nothing moved
    with pytest.raises(runner.CheckpointError, match="checkpoint 250 (is damaged|cannot be)"):
        runner.load_state(part.run_dir, step=250)
    # a run.json that names a checkpoint which is gone is not restarted from scratch
    shutil.rmtree(part.run_dir / "checkpoints")
    with pytest.raises(runner.CheckpointError, match="records checkpoint 500"):
        runner.resume(part.run_dir, progress=False, trainer=full.trainer)


# ------------------------------------------------------------------------------ metrics
def test_torn_and_deleted_metrics_rows(full, tmp_path, capsys):
    # a finished run whose last eval row was cut in half: never summarised as complete
    run_dir = tmp_path / "torn"
    shutil.copytree(full.run_dir, run_dir)
    path = run_dir / R.EVAL_FILE
    text = path.read_text()
    path.write_text(text[: len(text) - 40])
    with pytest.raises(R.MetricsError, match=r"eval\.jsonl: no row for seed 0 at step 1000") as e:
        runner.resume(run_dir, progress=False, trainer=full.trainer)
    assert "\n" not in str(e.value)
    assert "cut off a torn last row" in capsys.readouterr().err
    # a deleted row in the middle: named with its file and place
    run_dir = tmp_path / "deleted"
    shutil.copytree(full.run_dir, run_dir)
    path = run_dir / R.TRAIN_FILE
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:1] + lines[2:]))
    with pytest.raises(R.MetricsError, match=r"train\.jsonl: no row for seed 0 at step 500 "
                                             r"\(expected after line 1\)"):
        runner.resume(run_dir, progress=False, trainer=full.trainer)
    s = runner.write_results(run_dir, full.config, [0], {"final_step": 1000})
    assert not s["history_complete"] and "step 500" in s["history_problems"][0]
    assert "incomplete metrics history" in (run_dir / "summary.md").read_text()
    assert "summary of an incomplete metrics history" in capsys.readouterr().err
    # a garbled row in the middle and a duplicated row
    path.write_text("".join(lines[:1] + ['{"step": 5x0}\n'] + lines[1:]))
    with pytest.raises(R.MetricsError, match=r"train\.jsonl line 2: not valid JSON"):
        runner.resume(run_dir, progress=False, trainer=full.trainer)
    path.write_text("".join(lines[:2] + lines[1:]))
    with pytest.raises(R.MetricsError, match=r"train\.jsonl line 3: duplicate row for seed 0 "
                                             r"at step 500 \(first at line 2\)"):
        runner.resume(run_dir, progress=False, trainer=full.trainer)


def test_jsonl_writer_never_leaves_half_a_row(tmp_path):
    p = tmp_path / "metrics" / "train.jsonl"
    row = {"step": 250, "seed": 0, "triggers": 0, "unsafe": 0, "fallback_uncertified": 0,
           "no_slot": 0, "episodes": 0, "episode_cost": None, "reasons": {"certified": 3},
           "plan_first_certified": None, "plan_score": None,
           "learner": {"critic_loss": 0.5, "actor_loss": None}}
    with R.JsonlWriter(p) as w:
        assert w.write([row, {**row, "step": 500}]) == 2
    before = p.read_bytes()
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (len(before) + 20, hard))
    try:
        with R.JsonlWriter(p) as w, pytest.raises(OSError):
            w.write([{**row, "step": 750}])        # only 20 of its bytes fit
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)
    assert p.read_bytes() == before
    p.write_bytes(before + b'{"step": 7')
    with pytest.raises(R.MetricsError, match="torn"):
        R.JsonlWriter(p)
    with pytest.raises(R.MetricsError, match="line 3: torn row"):
        R.read_jsonl(p)
    p.write_bytes(before.replace(b'"unsafe": 0', b'"unsafe": -1', 1))
    with pytest.raises(R.MetricsError, match="line 1: unsafe=-1"):
        R.read_jsonl(p)


# ------------------------------------------------------------------------------ writers
def test_one_writer_per_run_folder(full, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    holder = runner.RunLock(run_dir, command="the other writer")
    try:
        with pytest.raises(runner.RunLockedError,
                           match=f"pid {os.getpid()} .* \\(the other writer\\)") as e:
            runner.run(full.config, 1, run_dir=run_dir, trainer=full.trainer, progress=False)
        assert "\n" not in str(e.value) and e.value.holder["pid"] == os.getpid()
        assert not (run_dir / "config.json").exists()
    finally:
        holder.release()
    # a lock file left by a dead writer (its content, no lock held) is taken over
    (run_dir / runner.LOCK_FILE).write_text(json.dumps({"pid": 999999, "host": "gone"}))
    _partial(full, run_dir, stop_at_step=250)
    assert "taking over run.lock from pid 999999" in capsys.readouterr().err
    assert (run_dir / runner.LOCK_FILE).read_text() == ""           # released
    _assert_same_as_full(full, runner.resume(run_dir, progress=False, trainer=full.trainer))


# ------------------------------------------------------------------------------ failed saves
class _Hooked:
    """``trainer`` whose ``run_chunk`` calls ``hook(chunk number)`` first (1-based)."""

    def __init__(self, trainer, hook):
        self._trainer, self._hook, self._n = trainer, hook, 0

    def __getattr__(self, name):
        return getattr(self._trainer, name)

    def run_chunk(self, state):
        self._n += 1
        self._hook(self._n)
        return self._trainer.run_chunk(state)


def _fail_saves_from_chunk(n, run_dir, limit):
    """A hook that, from chunk ``n`` on, caps the size of any file this process writes at
    ``limit`` bytes (the checkpoint's buffer file is larger, the metrics files smaller)."""
    def hook(i):
        if i == n:
            assert R.read_json(run_dir / "run.json")["checkpoint"] == 500
            resource.setrlimit(resource.RLIMIT_FSIZE,
                               (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    return hook


def _check_failed_save(full, run_dir, err_match, capsys, status="failed"):
    info = R.read_json(run_dir / "run.json")
    assert info["status"] == status and info["checkpoint"] == 500
    assert runner.checkpoint_steps(run_dir) == [500]
    if status == "failed":
        assert err_match in info["error"]
    capsys.readouterr()
    _assert_same_as_full(full, runner.resume(run_dir, progress=False, trainer=full.trainer))


def test_failed_checkpoint_save_stops_at_once(full, tmp_path, capsys):
    run_dir = tmp_path / "run"
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        with pytest.raises(runner.SaveError, match="checkpoint save at step 1000") as e:
            runner.run(full.config, 1, run_dir=run_dir, checkpoint_every=500, progress=False,
                       trainer=_Hooked(full.trainer, _fail_saves_from_chunk(4, run_dir, 20000)))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)
    assert "\n" not in str(e.value) and "File too large" in str(e.value)
    assert "last good checkpoint is step 500" in str(e.value)
    _check_failed_save(full, run_dir, "File too large", capsys)


@pytest.mark.parametrize("free_kb", [24, pytest.param(0, marks=pytest.mark.slow)])
def test_full_disk_stops_at_once(full, tmpfs, capsys, free_kb):
    """A disk that fills up before the last chunk (24 KiB left: the checkpoint cannot be
    written; nothing left: neither can rows nor run.json) stops the run with one line."""
    run_dir = tmpfs / "run"
    filler = tmpfs / "filler"

    def fill(i):
        if i == 4:
            assert R.read_json(run_dir / "run.json")["checkpoint"] == 500
            st = os.statvfs(tmpfs)
            fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
            try:
                os.write(fd, b"\0" * max(st.f_bavail * st.f_frsize - free_kb * 1024, 0))
                if free_kb == 0:
                    with pytest.raises(OSError):
                        while True:
                            os.write(fd, b"\0" * 4096)
            finally:
                os.close(fd)
    with pytest.raises(runner.SaveError,
                       match="(checkpoint save at step 1000|cannot write) .*No space left") as e:
        runner.run(full.config, 1, run_dir=run_dir, checkpoint_every=500, progress=False,
                   trainer=_Hooked(full.trainer, fill))
    assert "\n" not in str(e.value)
    if free_kb:
        assert "checkpoint save at step 1000" in str(e.value)
    filler.unlink()
    _check_failed_save(full, run_dir, "No space left on device", capsys,
                       status="failed" if free_kb else "running")


# ------------------------------------------------------------------------------ signals
@pytest.mark.parametrize("sig", [signal.SIGTERM,
                                 pytest.param(signal.SIGINT, marks=pytest.mark.slow)])
def test_signal_checkpoints_and_marks_interrupted(full, tmp_path, sig):
    """The signal arrives in the middle of chunk 2: the chunk is finished, saved at step 500,
    the run marked interrupted, and `RunInterrupted` says how to resume."""
    run_dir = tmp_path / "run"

    def hook(i):
        if i == 2:
            os.kill(os.getpid(), sig)
    before = signal.getsignal(sig)
    with pytest.raises(runner.RunInterrupted) as e:
        runner.run(full.config, 1, run_dir=run_dir, checkpoint_every=1000, progress=False,
                   trainer=_Hooked(full.trainer, hook))
    assert signal.getsignal(sig) == before                  # handlers restored
    err = e.value
    assert (err.step, err.checkpoint, err.signal, err.exit_code) == (500, 500, sig.name,
                                                                     128 + sig)
    assert f"--resume {run_dir}" in str(err) and "\n" not in str(err)
    assert runner.checkpoint_steps(run_dir) == [500]
    info = R.read_json(run_dir / "run.json")
    assert info["status"] == "interrupted" and info["checkpoint"] == 500
    s = R.read_json(run_dir / "summary.json")
    assert s["status"] == "interrupted" and s["history_complete"] and s["final_step"] == 500
    _assert_same_as_full(full, runner.resume(run_dir, progress=False, trainer=full.trainer))


def test_signal_during_the_last_chunk_completes(full, tmp_path):
    def hook(i):
        if i == 4:
            os.kill(os.getpid(), signal.SIGTERM)
    result = runner.run(full.config, 1, run_dir=tmp_path / "run", checkpoint_every=250,
                        progress=False, trainer=_Hooked(full.trainer, hook))
    _assert_same_as_full(full, result)


class _Died(BaseException):
    """Stands for kill -9 inside the loop: the runner writes nothing after it."""


def test_a_killed_session_keeps_its_wall_time(full, tmp_path):
    """A session that dies without a word counts, once resumed, its wall time up to its last
    confirmed checkpoint (run.json's record), and the resumed run ends like the full one."""
    run_dir = tmp_path / "run"

    def hook(i):
        if i == 3:
            raise _Died
    with pytest.raises(_Died):
        runner.run(full.config, 1, run_dir=run_dir, checkpoint_every=250, progress=False,
                   trainer=_Hooked(full.trainer, hook))
    killed = R.read_json(run_dir / "run.json")
    assert killed["checkpoint"] == 250 and killed["session_wall_time_s"] > 0
    assert "wall_time_s" not in R.read_json(run_dir / "provenance.json")
    _assert_same_as_full(full, runner.resume(run_dir, progress=False, trainer=full.trainer))
    (prev,) = R.read_json(run_dir / "provenance.json")["previous_sessions"]
    assert prev["wall_time_s"] == killed["session_wall_time_s"] and prev["wall_time_to_checkpoint"]
    s = R.read_json(run_dir / "summary.json")
    assert s["wall_time_s"] == pytest.approx(prev["wall_time_s"] + s["session_wall_time_s"])


def _saving(run_dir: Path) -> bool:
    ck = run_dir / "checkpoints"
    return ck.exists() and any(".orbax-checkpoint-tmp" in p.name for p in ck.iterdir())


@pytest.mark.slow
def test_kill_9_at_random_moments(full, compile_cache, tmp_path):
    """kill -9 of the CLI at random moments (every other one while a checkpoint is being
    written), a CLI resume after each, then a last resume to the end: the run ends exactly like
    the uninterrupted one."""
    run_dir = tmp_path / "run"
    rng = random.Random(12)
    args = [*CLI_TINY, "--run-dir", str(run_dir)]
    kills = []
    for attempt in range(6):
        proc = _cli(args, compile_cache)
        try:
            if attempt % 2:
                alive = _wait_for(lambda: _saving(run_dir), proc)
            else:
                alive = _wait_for(lambda: (run_dir / "run.json").exists(), proc)
                time.sleep(rng.uniform(0.0, 4.0))
        finally:
            if proc.poll() is None:
                proc.kill()
                kills.append("mid-save" if attempt % 2 and alive else "random")
            proc.communicate()
        args = ["--resume", str(run_dir), "--no-progress"]
    assert len(kills) >= 3, kills
    _assert_same_as_full(full, runner.resume(run_dir, progress=False, trainer=full.trainer))
