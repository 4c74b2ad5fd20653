"""The four ways a run used to report a wrong number without a word (issue 30), each now an
error, a mark or a status: an edited ``config.json`` on resume, a changed metrics row, a report
of a cell whose history lacks rows, and a diverged run. Plus the weak spots that are cheap to
check in process (seed bound, memory estimate, options that do not apply, the grid lock,
``run.json`` after a handled error).

One tiny td3 run is compiled once (module fixture) and its trainer reused; the divergence and
the safe config change compile one trainer each.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dmps_jax.train import results as R
from dmps_jax.train import runner

pytestmark = pytest.mark.xdist_group("runner-integrity")

ENV = "single-gate-point"
TINY = dict(total_steps=1000, warmup_steps=250, update_every=250, chunk_steps=250,
            eval_every=500, eval_episodes=2, hidden=(16, 16), batch_size=32, buffer_size=2000)


def tiny(**kw):
    from dmps_jax.train.config import make_config
    return make_config(ENV, "td3", "quick", **{**TINY, **kw})


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    return runner.run(tiny(), 1, run_dir=tmp_path_factory.mktemp("full") / "run",
                      checkpoint_every=250, progress=False)


@pytest.fixture
def part(full, tmp_path):
    """The same run stopped at step 750 (checkpoints every chunk)."""
    return runner.run(full.config, 1, run_dir=tmp_path / "part", checkpoint_every=250,
                      progress=False, stop_at_step=750, trainer=full.trainer)


def _edit_json(path: Path, **changes):
    d = json.loads(path.read_text())
    d.update(changes)
    path.write_text(json.dumps(d))


# ------------------------------------------------------------------------------ 1. config
@pytest.mark.parametrize("field,value", [("critic_lr", 0.0002), ("buffer_size", 4000)])
def test_edited_config_json_stops_the_resume(part, field, value, capsys):
    """config.json edited between sessions: the resume stops with one line naming the field
    (a checkpoint holds the config it trained with), and run.json is not left ``running``."""
    _edit_json(part.run_dir / "config.json", **{field: value})
    with pytest.raises(runner.RunError, match=rf"differs from the config checkpoint 750 was "
                                              rf"trained with in {field} \(checkpoint") as e:
        runner.resume(part.run_dir, progress=False)
    assert "\n" not in str(e.value) and isinstance(e.value, runner.ConfigMismatchError)
    assert runner.checkpoint_steps(part.run_dir) == [250, 500, 750]     # nothing moved
    assert R.read_json(part.run_dir / "run.json")["status"] == "stopped"


def test_a_given_config_that_differs_names_the_fields(part):
    with pytest.raises(ValueError, match=r"in critic_lr \(stored 0\.0003, given 0\.0002\)$"):
        runner.check_resume(part.run_dir, tiny(critic_lr=0.0002))
    with pytest.raises(ValueError, match=r"only eval_episodes may change"):
        runner.check_resume(part.run_dir, tiny(eval_episodes=3))
    with pytest.raises(ValueError, match="critic_lr cannot change"):
        runner.resume(part.run_dir, config=tiny(critic_lr=0.0002), progress=False,
                      allow_config_change=["critic_lr"])


def test_a_safe_change_is_allowed_and_recorded(part, capsys):
    """``eval_episodes`` may change on resume when asked for: recorded in run.json and
    provenance; a later resume from an earlier checkpoint still agrees with config.json."""
    cfg = tiny(eval_episodes=3)
    res = runner.resume(part.run_dir, config=cfg, allow_config_change=["eval_episodes"],
                        progress=False)
    assert res.status == "completed"
    assert "eval_episodes changes from 2 to 3 at step 750" in capsys.readouterr().err
    info = R.read_json(part.run_dir / "run.json")
    assert info["config_changes"] == [{"field": "eval_episodes", "from": 2, "to": 3,
                                       "step": 750}]
    assert R.read_json(part.run_dir / "config.json")["eval_episodes"] == 3
    assert R.read_json(part.run_dir / "provenance.json")["config_changes"][0]["to"] == 3
    # the checkpoint of step 750 was saved with eval_episodes 2: with the change recorded at
    # 750 it agrees with config.json, so a resume from it is accepted (and the change kept)
    shutil.rmtree(part.run_dir / "checkpoints" / "1000")
    res = runner.resume(part.run_dir, progress=False, trainer=res.trainer)
    assert res.status == "completed"
    assert R.read_json(part.run_dir / "run.json")["config_changes"][0]["step"] == 750


# ------------------------------------------------------------------------------ 2. metrics
def _change_row(path: Path, line: int, old: bytes, new: bytes):
    lines = path.read_bytes().split(b"\n")
    assert old in lines[line - 1]
    lines[line - 1] = lines[line - 1].replace(old, new, 1)
    path.write_bytes(b"\n".join(lines))


@pytest.mark.parametrize("f,line,old,new", [
    (R.TRAIN_FILE, 2, b'"unsafe": 0', b'"unsafe": 1'),
    (R.EVAL_FILE, 1, b'"return_mean": -', b'"return_mean": -1'),
])
def test_a_changed_row_is_detected_on_every_read(full, tmp_path, capsys, f, line, old, new):
    """One changed number in a committed row: resume refuses naming the file and line, the
    summary marks the history incomplete, the report does not present the cell as final."""
    from experiments import report

    run_dir = tmp_path / "run"
    shutil.copytree(full.run_dir, run_dir)
    _change_row(run_dir / f, line, old, new)
    where = rf"{Path(f).name} line {line}: the row differs from its crc32 checksum"
    with pytest.raises(R.MetricsError, match=where):
        runner.resume(run_dir, progress=False, trainer=full.trainer)
    s = runner.write_results(run_dir, full.config, [0], {"final_step": 1000})
    assert not s["history_complete"]
    assert any(re_match(where, p) for p in s["history_problems"])
    cell = report.load_cell(run_dir)
    assert not cell["completed"] and cell["problem"].startswith("incomplete history")
    assert report._stat(cell, "return_mean") == {"status": "incomplete history"}


def re_match(pattern: str, text: str) -> bool:
    import re
    return re.search(pattern, text) is not None


def test_rows_without_checksums_still_read_with_a_notice(full, tmp_path, capsys):
    """An older run folder (rows without checksums) reads as before, with one notice line; a
    row without a checksum after checksummed ones is damage."""
    run_dir = tmp_path / "old"
    shutil.copytree(full.run_dir, run_dir)
    for f in R.METRIC_FILES:
        p = run_dir / f
        rows = R.read_jsonl(p)
        p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    capsys.readouterr()
    s = runner.write_results(run_dir, full.config, [0], {"final_step": 1000})
    assert s["history_complete"] and s["per_seed"] == full.summary["per_seed"]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "written before rows carried checksums" in err[0], err
    p = run_dir / R.TRAIN_FILE
    lines = p.read_text().splitlines(keepends=True)
    p.write_text("".join((full.run_dir / R.TRAIN_FILE).read_text().splitlines(True)[:1]
                         + lines[1:]))
    with pytest.raises(R.MetricsError, match="train.jsonl line 2: no crc32 checksum"):
        R.read_jsonl(p)


# ------------------------------------------------------------------------------ 3. report
def test_report_refuses_a_cell_missing_its_final_evaluation(full, tmp_path, capsys):
    """A completed cell whose last eval row is gone is not reported with its previous
    evaluation as final: its table entries say ``incomplete history``."""
    from experiments import report

    grid = tmp_path / "grid"
    run_dir = grid / "cell"
    shutil.copytree(full.run_dir, run_dir)
    p = run_dir / R.EVAL_FILE
    lines = p.read_text().splitlines(keepends=True)
    p.write_text("".join(lines[:-1]))
    res = report.write_report([grid], tmp_path / "out", tables_only=True)
    cell = res["cells"][(ENV, "td3")]
    assert not cell["completed"]
    assert "eval.jsonl: no row for seed 0 at step 1000" in cell["problem"]
    tables = (tmp_path / "out" / "tables.md").read_text()
    row = next(ln for ln in tables.splitlines() if ln.startswith(f"| {ENV} |"))
    assert "incomplete history" in row and "+-" not in row
    assert "not reported as complete" in capsys.readouterr().err


# ------------------------------------------------------------------------------ 4. divergence
@pytest.fixture(scope="module")
def diverged(tmp_path_factory):
    cfg = tiny(actor_lr=1e30, critic_lr=1e30)
    return runner.run(cfg, 1, run_dir=tmp_path_factory.mktemp("div") / "run",
                      checkpoint_every=250, progress=False, on_divergence="continue")


def test_a_diverged_run_says_so(diverged, capsys):
    """Learning rates of 1e30: non-finite losses and parameters are found per chunk, the run's
    status is ``diverged`` (run.json, summary, summary.md, report), and the invalid proposals
    count as triggers."""
    from experiments import report

    d = diverged.run_dir
    assert diverged.status == "diverged"
    info = R.read_json(d / "run.json")
    assert info["status"] == "diverged" and info["divergence"]["step"] == 500
    assert "learner parameters" in info["divergence"]["what"]
    s = R.read_json(d / "summary.json")
    assert s["status"] == "diverged" and s["divergence"] == info["divergence"]
    md = (d / "summary.md").read_text()
    assert "**diverged**: non-finite" in md and "**run diverged**" in md
    seed = s["per_seed"][0]
    assert seed["train_invalid_total"] > 0
    assert seed["train_triggers_total"] >= seed["train_invalid_total"]
    assert "invalid proposals" in md
    cell = report.load_cell(d)
    assert not cell["completed"] and report._stat(cell, "return_mean") == {"status": "diverged"}


def test_divergence_stops_by_default(diverged, tmp_path):
    res = runner.run(diverged.config, 1, run_dir=tmp_path / "run", checkpoint_every=250,
                     progress=False, trainer=diverged.trainer)
    assert res.status == "diverged" and not res.completed
    assert res.summary["final_step"] == 500
    assert R.read_json(tmp_path / "run" / "run.json")["status"] == "diverged"


def test_healthy_chunks_are_not_divergence(full):
    assert R.read_json(full.run_dir / "run.json")["status"] == "completed"
    assert full.summary.get("divergence") is None
    assert full.summary["per_seed"][0]["train_invalid_total"] == 0


# ------------------------------------------------------------------------------ weak spots
def test_seed_bound_and_memory_estimate(full, tmp_path):
    with pytest.raises(ValueError, match="seeds must be in 1..1024"):
        runner.seed_list(10**30)
    template = runner.abstract_state(full.trainer, [0])
    assert runner.state_bytes(template) > 2000 * 4
    with pytest.raises(runner.ConfigMismatchError, match=r"needs .* GiB, more than"):
        runner.check_memory(template, 1) if runner.state_bytes(template) > 2**62 else \
            _check_memory_with_limit(template, 1024)


def _check_memory_with_limit(template, limit):
    old = runner._memory_limit
    runner._memory_limit = lambda: (limit, "a small memory")
    try:
        runner.check_memory(template, 1)
    finally:
        runner._memory_limit = old


def test_options_that_do_not_apply_are_named():
    from experiments.run import not_applying
    from dmps_jax.train.config import make_config

    mps = make_config(ENV, "mps", "quick")
    assert any("--planner " in w for w in not_applying(mps, ["planner"]))
    td3 = make_config(ENV, "td3", "quick")
    assert any("--continuous" in w for w in not_applying(td3, ["continuous"]))
    assert any("--ppo-lam" in w for w in not_applying(td3, ["ppo_lam"]))
    dmps = make_config(ENV, "dmps", "quick")
    assert not_applying(dmps, ["planner", "continuous", "planner_horizon"]) == []


def test_grid_lock_is_exclusive(tmp_path):
    from experiments import reproduce

    lock = reproduce.GridLock(tmp_path)
    try:
        with pytest.raises(reproduce.GridError, match="another grid"):
            reproduce.GridLock(tmp_path)
    finally:
        lock.release()
    reproduce.GridLock(tmp_path).release()           # free again


def test_wall_times_are_not_negative(full):
    s = full.summary
    assert s["wall_time_s"] >= 0 and s["session_wall_time_s"] >= 0 and s["loop_time_s"] >= 0
    assert np.isfinite(s["wall_time_s"])


# ------------------------------------------------------------------------------ 5. weak spots
def test_on_policy_options_name_themselves():
    """A NaN in any on-policy option is reported under its own name (it used to say gamma)."""
    for field in ("ppo_lam", "ppo_clip", "lagrange_lr"):
        with pytest.raises(ValueError, match=rf"^{field}: must be finite"):
            from dmps_jax.train.config import make_config
            make_config(ENV, "ppo-lag", "quick", **{field: float("nan")})


def test_too_long_path_component_is_one_line(capsys):
    from experiments import run

    with pytest.raises(SystemExit) as e:
        run.resolve(["--env", ENV, "--run-dir", "/tmp/" + "a" * 300])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is 300 bytes long, more than the file system" in err


CLI_TINY = ["--env", ENV, "--method", "td3", "--steps", "1000", "--warmup-steps", "250",
            "--update-every", "250", "--chunk-steps", "250", "--eval-every", "500",
            "--no-progress"]


def _cli(args, env=None, **kw):
    import os
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *args],
                            cwd=Path(__file__).resolve().parents[1],
                            env={**os.environ, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_x64_is_refused_in_one_line(tmp_path):
    p = _cli([*CLI_TINY, "--run-dir", str(tmp_path / "r")], env={"JAX_ENABLE_X64": "1"})
    out, err = p.communicate(timeout=120)
    assert p.returncode == 2, err
    assert err.strip().splitlines() == [
        "error: the trainer computes in float32 and does not run with jax_enable_x64 on "
        "(JAX_ENABLE_X64=1 or jax.config.update): turn it off to train"]
    assert not (tmp_path / "r").exists()


def test_a_ctrl_c_while_jax_imports_is_one_line_and_not_lost(tmp_path):
    """SIGINT 0.3 s after start (Python and JAX still importing): exit 130, one line, no run
    folder; it used to be a traceback, or swallowed inside jax's gc callback."""
    import signal
    import time
    p = _cli([*CLI_TINY, "--run-dir", str(tmp_path / "r")])
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert err.strip().splitlines() == [
        "SIGINT: interrupted before training started (nothing was written)"]
    assert not (tmp_path / "r").exists()


def test_resume_under_another_setup_is_refused_unless_asked(part, capsys):
    """The code digest (another commit or an edited package) or the rounding setting differ
    from the run's: refused in one line naming them; allowed with allow_setup_change, and then
    recorded in run.json with the step."""
    from dmps_jax.train import fingerprint
    info = json.loads((part.run_dir / "run.json").read_text())
    assert info["setup"]["code"] == fingerprint.code_digest()
    _edit_json(part.run_dir / "run.json",
               setup={**info["setup"], "code": "0" * 16, "fma_contraction": True})
    with pytest.raises(runner.SetupMismatchError,
                       match=r"another setup \(code 0{16} -> [0-9a-f]{16} \(commit .*\); "
                             r"fma_contraction True -> False\)"):
        runner.resume(part.run_dir, progress=False, trainer=part.trainer)
    assert isinstance(runner.SetupMismatchError("x"), runner.ConfigMismatchError)  # exit 2
    res = runner.resume(part.run_dir, progress=False, trainer=part.trainer,
                        allow_setup_change=True)
    assert res.completed
    changes = json.loads((part.run_dir / "run.json").read_text())["setup_changes"]
    assert [(c["field"], c["step"]) for c in changes] == [("code", 750),
                                                         ("fma_contraction", 750)]
    assert "resuming under another setup" in capsys.readouterr().err


def test_interrupted_workers_are_not_failed_cells(tmp_path, monkeypatch, capsys):
    """A worker that stopped cleanly on a signal (exit 130: Ctrl-C reaches the process group
    also when the driver ignores it) is counted as interrupted: no further cell starts."""
    import sys

    from dmps_jax.train.config import make_config
    from experiments import reproduce

    cells = [reproduce.Cell(ENV, "td3", make_config(ENV, "td3", "quick"), [0], tmp_path / n)
             for n in ("a", "b")]
    started = []

    def worker(cell, *_):
        started.append(cell.name)
        return [sys.executable, "-c", "import sys; sys.exit(130)"]
    monkeypatch.setattr(reproduce, "worker_command", worker)
    with pytest.raises(KeyboardInterrupt):
        reproduce.run_grid(cells, 1, tmp_path)
    assert started == ["a"]
    err = capsys.readouterr().err
    assert "cell a was interrupted (exit 130" in err and "failed" not in err


def test_report_removes_pictures_of_cells_it_no_longer_draws(full, tmp_path):
    from experiments import report

    grid = tmp_path / "grid"
    shutil.copytree(full.run_dir, grid / "cell")
    out = tmp_path / "out"
    for stale in ("episodes/road_dmps.png", "curves/road.png"):
        (out / stale).parent.mkdir(parents=True, exist_ok=True)
        (out / stale).write_bytes(b"old")
    report.write_report([grid], out)
    assert sorted(p.name for p in (out / "curves").glob("*.png")) == [f"{ENV}.png"]
    assert not (out / "episodes" / "road_dmps.png").exists()
    assert (out / "episodes" / f"{ENV}_td3.png").exists() == \
        (full.run_dir / "plots" / "episode.png").exists()


def test_critic_health_checks_row_checksums(full, tmp_path, capsys):
    from experiments import critic_health

    run_dir = tmp_path / "run"
    shutil.copytree(full.run_dir, run_dir)
    assert critic_health.main([str(run_dir)]) == 0
    _change_row(run_dir / R.TRAIN_FILE, 1, b'"unsafe": 0', b'"unsafe": 1')
    assert critic_health.main([str(run_dir)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train.jsonl line 1: the row differs from its crc32" in err[0]


@pytest.mark.parametrize("name,text", [("run.json", '{"seeds": [0'), ("config.json", "garbage"),
                                       ("run.json", "[1, 2]")])
def test_grid_refuses_a_torn_cell_file_in_one_line(full, tmp_path, name, text):
    from experiments import reproduce

    cell = reproduce.Cell(ENV, "td3", full.config, [0], tmp_path / "cell")
    shutil.copytree(full.run_dir, cell.run_dir)
    (cell.run_dir / name).write_text(text)
    with pytest.raises(reproduce.GridError, match=r"cannot read its config.json or run.json "
                                                  r"\(.*\); repair or remove the cell folder"):
        reproduce.load_state(cell)


def test_a_read_only_grid_folder_is_one_line(tmpfs):
    import subprocess

    from experiments import reproduce

    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    with pytest.raises(reproduce.GridError,
                       match=r"cannot take the grid lock \(Read-only file system\)"):
        reproduce.GridLock(tmpfs)


def test_report_gives_the_papers_return_beside_the_evaluation(full, tmp_path):
    """The paper's per-seed return (the mean of the last 10 training episodes) is a cells.csv
    column and a table; a cells.csv from before it says 'not recorded'."""
    import csv

    from experiments import report

    grid = tmp_path / "grid"
    shutil.copytree(full.run_dir, grid / "cell")
    out = tmp_path / "out"
    report.write_report([grid], out, tables_only=True)
    rets = [e["return"] for e in R.read_jsonl(full.run_dir / R.EPISODES_FILE) if e["seed"] == 0]
    assert len(rets) >= 1
    row = next(csv.DictReader(open(out / "cells.csv")))
    assert float(row["train_return_last10"]) == pytest.approx(np.mean(rets[-10:]), rel=1e-5)
    tables = (out / "tables.md").read_text()
    assert "## Return, the paper's way: each seed's mean over its last 10 training" in tables
    # an older cells.csv without the column
    old = tmp_path / "old" / "cells.csv"
    old.parent.mkdir()
    rows = list(csv.DictReader(open(out / "cells.csv")))
    fields = [f for f in rows[0] if f != "train_return_last10"]
    with open(old, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows([{**r, "benchmark": "road"} for r in rows])
    res = report.write_report([grid], tmp_path / "out2", previous=[old], tables_only=True)
    t2 = {(r["benchmark"], r["method"], r["metric"]): r for r in report.table_rows(res["cells"])[1]}
    assert t2[("road", "td3", "train_return_last10")]["status"] == "not recorded"
