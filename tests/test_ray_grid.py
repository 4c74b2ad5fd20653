"""The grid on Ray (`experiments.ray_grid`, ``python -m experiments.reproduce --ray``).

Default run: an address nobody listens on is one line, before Ray is even imported. Slow (a
local Ray cluster started by the driver, ``ray.init()``, cells of a tiny TD3 config of 12
chunks): a 2-cell grid completes and writes its report; a cell whose Ray worker is killed
(``kill -9``) after its first checkpoint is retried by Ray, resumes, and ends with metrics and a
final state byte-identical to the uninterrupted cell; a driver killed the same way and started
again resumes the cell to the same bytes.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = ["--steps", "3000", "--warmup-steps", "250", "--update-every", "250", "--chunk-steps",
        "250", "--eval-every", "500", "--eval-episodes", "2", "--hidden", "8,8",
        "--batch-size", "16", "--buffer-size", "1000"]
METRICS = ("metrics/train.jsonl", "metrics/eval.jsonl", "metrics/episodes.jsonl")


def _grid(out: Path, methods: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "experiments.reproduce", "--profile", "quick", "--envs",
            "obstacle", "--methods", methods, "--seeds", "1", "--out", str(out), *TINY, *extra]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + (
        [env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def test_unreachable_ray_address_is_one_line(tmp_path):
    from experiments import ray_grid
    from experiments.reproduce import GridError
    with pytest.raises(GridError, match=r"127\.0\.0\.1:1: no Ray cluster reachable there"):
        ray_grid.check_reachable("127.0.0.1:1")
    with pytest.raises(GridError, match="expected host:port"):
        ray_grid.check_reachable("nohost")
    p = subprocess.run(_grid(tmp_path / "g", "td3", "--ray", "127.0.0.1:1"), env=_env(),
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr[-2000:]
    err = p.stderr.strip().splitlines()
    assert err[-1].startswith("error: --ray 127.0.0.1:1: no Ray cluster reachable"), err
    assert "Traceback" not in p.stderr


def _checksums(run: Path) -> dict:
    steps = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    return json.loads((run / "checkpoints" / str(steps[-1]) / "checksum" / "metadata")
                      .read_text())


def _same_cell(a: Path, b: Path) -> None:
    for f in METRICS:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert _checksums(a) == _checksums(b)


def _wait_checkpoint(run: Path, proc, timeout=600.0) -> dict:
    """run.json once it names a checkpoint while the cell is still running."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, "the grid ended before the cell reached a checkpoint"
        try:
            info = json.loads((run / "run.json").read_text())
        except (OSError, ValueError):
            info = {}
        if info.get("checkpoint") and info.get("status") == "running":
            return info
        time.sleep(0.05)
    raise AssertionError("no checkpoint in time")


def _descendants(pid: int) -> list[int]:
    kids: dict = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for k in kids.get(todo.pop(), []):
            out.append(k)
            todo.append(k)
    return out


def _gone(pid: int, timeout=60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    pytest.importorskip("ray")
    out = tmp_path_factory.mktemp("ray") / "ref"
    p = subprocess.run(_grid(out, "td3,mps", "--ray"), env=_env(), cwd=REPO,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, p


@pytest.mark.slow
def test_two_cell_grid_on_local_ray(reference):
    out, p = reference
    for cell in ("obstacle_td3", "obstacle_mps"):
        info = json.loads((out / cell / "run.json").read_text())
        assert info["status"] == "completed" and info["step"] == 3000
        assert (out / cell / "ray_task.json").exists()
    assert "grid 2/2 cells done" in p.stderr and "on Ray" in p.stderr
    assert (out / "report").is_dir()


@pytest.mark.slow
def test_killed_worker_is_retried_and_resumes_byte_identical(reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "g"
    run = out / "obstacle_td3"
    proc = subprocess.Popen(_grid(out, "td3", "--ray"), env=_env(), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        info = _wait_checkpoint(run, proc)
        first = json.loads((run / "ray_task.json").read_text())
        assert first["pid"] == info["pid"]          # the task's worker trains the cell
        os.kill(first["pid"], signal.SIGKILL)
        _, err = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    second = json.loads((run / "ray_task.json").read_text())
    assert second["pid"] != first["pid"]            # Ray retried the task
    prov = json.loads((run / "provenance.json").read_text())
    assert prov["resumed_from_step"] >= 500
    _same_cell(run, ref / "obstacle_td3")


@pytest.mark.slow
def test_killed_driver_restarted_resumes_byte_identical(reference, tmp_path):
    ref, _ = reference
    out = tmp_path / "g"
    run = out / "obstacle_td3"
    proc = subprocess.Popen(_grid(out, "td3", "--ray"), env=_env(), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_checkpoint(run, proc)
        left = _descendants(proc.pid)               # its local Ray cluster and the worker
        worker = json.loads((run / "ray_task.json").read_text())["pid"]
        proc.kill()
        proc.wait()
        _gone(worker)
    finally:
        if proc.poll() is None:
            proc.kill()
    for pid in left:                                # what the dead driver's cluster left
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert json.loads((run / "run.json").read_text())["status"] != "completed"
    p = subprocess.run(_grid(out, "td3", "--ray"), env=_env(), cwd=REPO,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads((run / "provenance.json").read_text())["resumed_from_step"] >= 500
    _same_cell(run, ref / "obstacle_td3")
