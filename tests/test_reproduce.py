"""experiments.reproduce and experiments.report on a tiny grid: one-line errors before anything
runs, completed cells skipped, missing cells marked, and a grid killed mid-cell (SIGKILL of the
whole process group) and restarted gives the same tables as an uninterrupted one."""
import csv
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import report, reproduce

#: one xdist worker for the whole module, so that its module fixtures are built once
pytestmark = pytest.mark.xdist_group("reproduce")

REPO = Path(__file__).resolve().parents[1]
TINY = ["--envs", "single-gate-point", "--methods", "mps", "--seeds", "2", "--steps", "4000",
        "--warmup-steps", "500", "--chunk-steps", "500", "--eval-every", "1000",
        "--hidden", "16,16", "--buffer-size", "5000", "--eval-episodes", "2",
        "--batch-size", "32", "--jobs", "1"]


def _grid(out, *extra):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "experiments.reproduce", "--out", str(out),
                             *TINY, *extra], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    proc = _grid(out)
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log
    return out, log


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _write_rows(path, rows):
    """A cells.csv of ``rows`` (dicts with the same keys, in that order)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def test_bad_input_one_line_error(tmp_path, capsys):
    for argv, text in ((["--envs", "nowhere"], "unknown benchmark"),
                       (["--methods", "td3,ppo"], "unknown method(s) ppo"),
                       (["--methods", "td3,ppo+dmpss"], "unknown method(s) ppo+dmpss"),
                       (["--hidden", "0"], "hidden")):
        with pytest.raises(SystemExit) as e:
            reproduce.main(["--out", str(tmp_path / "g"), "--dry-run", *argv])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert text in err and len(err.splitlines()) == 1
    assert not (tmp_path / "g").exists()


def test_grid_tables_and_missing_cells(grid):
    out, log = grid
    assert "grid 1/1 cells done" in log
    md = (out / "report" / "tables.md").read_text()
    # only what ran is listed: the one benchmark's row, the one method's columns (2 seeds: +-)
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and "benchmark" not in ln]
    assert len(rows) == 5 and all(ln.startswith("| single-gate-point |") for ln in rows)
    cols = [c.strip() for c in rows[0].strip("|").split("|")]
    assert len(cols) == 3 and "+-" in cols[1] and cols[2] == "0"
    assert "| benchmark | MPS triggers / ep | MPS unsafe steps (train + eval) |" in md
    assert "| missing" not in md and "TD3" not in md.split("## Table 1")[1]
    assert "profile quick; 1 completed cells; 4,000 env steps per seed; seeds 0,1" in md
    t1 = _rows(out / "report" / "table1.csv")
    ok = [r for r in t1 if r["status"] == "ok"]
    assert {(r["benchmark"], r["method"], r["metric"]) for r in ok} == {
        ("single-gate-point", "mps", "triggers_per_episode"),
        ("single-gate-point", "mps", "unsafe_steps_total"),
        ("single-gate-point", "mps", "fallback_uncertified_total")}
    # the shield's uncertified fallbacks: their own section, a total over seeds (0 here)
    assert next(r for r in ok if r["metric"] == "fallback_uncertified_total")["total"] == "0"
    assert rows[-1].split("|")[2].strip() == "0" and "## Uncertified fallbacks" in md
    assert all(r["mean"] == "" and r["total"] == "" for r in t1 if r["status"] == "missing")
    assert next(r for r in ok if r["metric"] == "unsafe_steps_total")["total"] == "0"
    assert (out / "report" / "curves" / "single-gate-point.png").stat().st_size > 10_000
    plots = out / "single-gate-point_mps" / "plots"
    for name in ("episode.png", "learning_curves.png"):   # every run folder gets its pictures
        assert (plots / name).read_bytes()[:4] == b"\x89PNG"
    cells = _rows(out / "report" / "cells.csv")
    assert [c["seed"] for c in cells] == ["0", "1"] and float(cells[0]["wall_time_s"]) > 0


def test_report_lists_only_what_ran_and_one_seed_has_no_spread(grid):
    """A 2-cell grid's tables: its 2 benchmarks x 2 methods (the pairs without a run say
    missing), not all 13 x 3; a cell of one seed prints its value without "+- 0.00"."""
    out, _ = grid
    _, cells = report.load_cells([out])
    c = cells[("single-gate-point", "mps")]
    one = {**c, "env": "road", "method": "td3", "per_seed": c["per_seed"][:1],
           "seeds": c["seeds"][:1]}
    two = {("single-gate-point", "mps"): c, ("road", "td3"): one}
    assert report.methods_of(two) == ("td3", "mps")
    assert report.benchmarks_of(two) == ("road", "single-gate-point")
    md = report.tables_markdown(two, "quick")
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and "benchmark" not in ln]
    assert [ln.split("|")[1].strip() for ln in rows] == ["road", "single-gate-point"] * 5
    road = [c.strip() for c in rows[0].strip("|").split("|")]
    assert road[2] == road[4] == "missing" and "+-" not in road[1]
    assert float(road[1]) == pytest.approx(c["per_seed"][0]["unsafe_per_episode"], abs=0.01)
    assert "+-" in rows[1] and not any("+-" in ln for ln in rows if ln.startswith("| road |"))
    t1, t2 = report.table_rows(two)
    assert {r["benchmark"] for r in t1 + t2} == {"road", "single-gate-point"}
    assert len(t2) == 2 * 2 * 3   # return, cost, the paper's return
    assert len(t1) == 2 * 2 * 2 + 2   # per cell: triggers or unsafe, the total; mps: fallbacks


def test_rerun_skips_completed_and_estimates(grid, tmp_path, capsys):
    out, _ = grid
    assert reproduce.main(["--out", str(out), *TINY, "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "1 cells (0 to run)" in text and "completed" in text
    # a cell of another config in the folder is refused before anything runs
    with pytest.raises(SystemExit):
        reproduce.main(["--out", str(out), *TINY, "--hidden", "8,8", "--dry-run"])
    assert "holds a run with another config (hidden" in capsys.readouterr().err
    # estimates come from measured cells: the grid's own mps cell; the dmps cell from the
    # committed results' dmps cells (this benchmark's, or the slowest benchmark's), never from
    # another method
    cells = reproduce.plan(["single-gate-point"], ["mps", "dmps"], 2, "quick", out,
                           {"total_steps": 4000, "warmup_steps": 500, "chunk_steps": 500,
                            "eval_every": 1000, "hidden": (16, 16), "buffer_size": 5000,
                            "eval_episodes": 2, "batch_size": 32})
    rates = reproduce.measured_rates(out, "quick")
    reproduce.estimate(cells, rates)
    assert cells[0].status == "completed" and cells[0].estimate_source.startswith("this grid")
    assert cells[1].status == "new"
    assert cells[1].estimate_source in ("unknown", "committed", "same method, slowest benchmark")
    # the grid's own cell splits its wall time into compilation and a steady rate: the
    # estimate of the whole cell adds up to its measured wall time
    rate, src, comp = rates[("single-gate-point", "mps")]
    s = json.loads((out / "single-gate-point_mps" / "summary.json").read_text())
    assert src == "this grid" and comp is not None and 0 <= comp <= s["first_chunk_s"]
    assert rate * s["total_steps"] * len(s["seeds"]) + comp == pytest.approx(s["wall_time_s"])
    # a session that has not finished a chunk still has its compilation ahead of it
    c = dataclasses.replace(cells[0], status="partial", step=1000, compile_s=comp,
                            estimate_s=rate * 4000 * 2 + comp)
    assert reproduce._remaining_s(c, 1000) == pytest.approx(rate * 3000 * 2 + comp)
    assert reproduce._remaining_s(c, 1500) == pytest.approx(rate * 2500 * 2)


def test_report_refuses_mixed_profiles(grid, tmp_path):
    out, _ = grid
    run = out / "single-gate-point_mps"
    other = tmp_path / "paper_run"
    other.mkdir()
    cfg = json.loads((run / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "profile": "paper",
                                                   "env": "road"}))
    with pytest.raises(report.ReportError, match="mix profiles"):
        report.load_cells([out, other])


def test_report_adds_cells_of_an_earlier_cells_csv(grid, tmp_path):
    """--previous: an earlier report's cells fill the benchmarks / methods without a run folder,
    with their numbers unchanged; a run folder wins over a row of the same cell."""
    out, _ = grid
    rows = _rows(out / "report" / "cells.csv")
    earlier = tmp_path / "earlier.csv"
    # the road rows as written before the uncertified fallbacks were recorded (empty)
    _write_rows(earlier, [{**r, "benchmark": "road", "return_mean": "7.5",
                           "train_fallback_uncertified_total": ""} for r in rows] + rows)
    res = report.write_report([out / "single-gate-point_mps"], tmp_path / "rep", [earlier])
    assert res["cells"][("single-gate-point", "mps")]["run_dir"] == out / "single-gate-point_mps"
    t2 = {(r["benchmark"], r["method"], r["metric"]): r for r in _rows(tmp_path / "rep" / "table2.csv")}
    assert t2[("road", "mps", "return_mean")]["status"] == "ok"
    assert float(t2[("road", "mps", "return_mean")]["mean"]) == 7.5
    t1 = {(r["benchmark"], r["method"], r["metric"]): r for r in _rows(tmp_path / "rep" / "table1.csv")}
    assert t1[("road", "mps", "fallback_uncertified_total")]["status"] == "not recorded"
    assert t1[("single-gate-point", "mps", "fallback_uncertified_total")]["total"] == "0"
    assert (t2[("single-gate-point", "mps", "return_mean")]["mean"]
            == _rows(out / "report" / "table2.csv")[
                [(r["benchmark"], r["method"], r["metric"]) for r in _rows(out / "report" / "table2.csv")]
                .index(("single-gate-point", "mps", "return_mean"))]["mean"])
    new_cells = _rows(tmp_path / "rep" / "cells.csv")
    assert sorted({c["benchmark"] for c in new_cells}) == ["road", "single-gate-point"]
    assert all(c["eval_episodes"] == "2" for c in new_cells)       # TINY's, not the profile's
    assert "earlier.csv: road / mps" in (tmp_path / "rep" / "tables.md").read_text()
    assert not (tmp_path / "rep" / "curves" / "road.png").exists()     # no curves in a csv
    with pytest.raises(report.ReportError, match="no such file"):
        report.load_cells([out], [tmp_path / "nowhere.csv"])
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(report.ReportError, match="not a report's cells.csv"):
        report.load_cells([out], [tmp_path / "bad.csv"])


def test_report_joins_a_cells_seeds_from_runs_with_disjoint_seeds(grid, tmp_path):
    """Seeds trained later (``experiments.run --seeds 5,6``) join the cell of the seeds trained
    first: one cell of all seeds, each seed row keeping its own commit and run; shared seeds
    are refused."""
    from experiments import run as run_cli

    out, _ = grid
    rows = _rows(out / "report" / "cells.csv")
    later = tmp_path / "later.csv"
    _write_rows(later, [{**r, "seed": str(int(r["seed"]) + 5), "commit": "feedfacecafe",
                         "run": "later_run", "return_mean": "100.0"} for r in rows])
    res = report.write_report([out / "single-gate-point_mps"], tmp_path / "rep", [later],
                              tables_only=True)
    cell = res["cells"][("single-gate-point", "mps")]
    assert cell["seeds"] == [0, 1, 5, 6]
    by_seed = {r["seed"]: r for r in _rows(tmp_path / "rep" / "cells.csv")}
    assert by_seed["5"]["commit"] == "feedfacecafe" and by_seed["5"]["run"] == "later_run"
    assert by_seed["0"]["run"] == "single-gate-point_mps" and by_seed["0"]["seeds"] == "4"
    mine = [float(r["return_mean"]) for r in rows]
    t2 = {(r["benchmark"], r["method"], r["metric"]): r
          for r in _rows(tmp_path / "rep" / "table2.csv")}
    assert float(t2[("single-gate-point", "mps", "return_mean")]["mean"]) == pytest.approx(
        (sum(mine) + 200.0) / 4)
    text = (tmp_path / "rep" / "tables.md").read_text()
    assert "joined from runs with disjoint seeds" in text and "seeds 5,6 from " in text
    with pytest.raises(report.ReportError, match="share seeds"):
        report.merge_cells(cell, cell)
    assert run_cli._seed_count("3,4") == [3, 4] and run_cli._seed_count("2") == 2
    import argparse
    with pytest.raises(argparse.ArgumentTypeError, match="distinct"):
        run_cli._seed_count("3,3")


def test_report_last_k_evaluations(grid, tmp_path):
    """--last K: each seed's entry is the mean of its last K evaluation rows (from eval.jsonl,
    computed here by hand), the header says so, the totals do not change; K beyond a seed's
    evaluations, K < 1 and K > 1 with --previous are one-line errors."""
    out, _ = grid
    run = out / "single-gate-point_mps"
    evals = [json.loads(line) for line in (run / "metrics" / "eval.jsonl").read_text().splitlines()]
    res = report.write_report([run], tmp_path / "rep", last=2, tables_only=True)
    assert not any((tmp_path / "rep" / d).exists() for d in ("curves", "episodes"))
    final = report.load_cells([run])[1][("single-gate-point", "mps")]["per_seed"]
    for row, fin in zip(res["cells"][("single-gate-point", "mps")]["per_seed"], final):
        mine = sorted((e for e in evals if e["seed"] == row["seed"]), key=lambda e: e["step"])[-2:]
        for k in ("return_mean", "triggers_per_episode", "unsafe_per_episode"):
            assert row[k] == pytest.approx(np.mean([e[k] for e in mine]), rel=1e-6)
        assert row["train_unsafe_total"] == fin["train_unsafe_total"]
        assert row["train_triggers_total"] == fin["train_triggers_total"]
        assert row["return_std"] is None
    assert (f"mean over its last 2 evaluations, from step {mine[0]['step']:,}"
            in (tmp_path / "rep" / "tables.md").read_text())
    n = len([e for e in evals if e["seed"] == 0])
    with pytest.raises(report.ReportError, match=f"fewer than --last {n + 1}"):
        report.load_cells([run], last=n + 1)
    with pytest.raises(report.ReportError, match="at least 1"):
        report.load_cells([run], last=0)
    with pytest.raises(report.ReportError, match="final evaluations only"):
        report.load_cells([run], [out / "report" / "cells.csv"], last=2)
    # compare_runs --last: the same window, mean over seeds
    from experiments import compare_runs
    rows = res["cells"][("single-gate-point", "mps")]["per_seed"]
    mean = compare_runs.load(run, 2)["summary"]["mean"]
    for k in ("return_mean", "triggers_per_episode"):
        assert mean[k] == pytest.approx(np.mean([r[k] for r in rows]), rel=1e-6)
    assert "triggers / ep (last 2 evals)" in compare_runs.markdown([compare_runs.load(run, 2)], 2)


#: a tiny on-policy cell: 16 envs per seed, so 512 trainer steps are 8,192 env steps
TINY_ON_POLICY = ["--envs", "single-gate-point", "--methods", "ppo-lag", "--seeds", "2",
                  "--steps", "512", "--chunk-steps", "128", "--eval-every", "256",
                  "--hidden", "16,16", "--ppo-update-epochs", "1", "--eval-episodes", "2",
                  "--jobs", "1"]


@pytest.fixture(scope="module")
def on_policy_grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid_on_policy")
    assert reproduce.main(["--out", str(out), *TINY_ON_POLICY]) == 0
    return out


def test_report_baseline_columns_env_steps_and_curves(grid, on_policy_grid, tmp_path):
    """PPO-Lag beside the paper's three methods: its Table 1 / Table 2 / cost columns, steps
    counted in env steps (16 per trainer step), its history in curves.csv; merged with the
    other grid's cells through --previous, from whose curves.csv that cell's curves come back,
    or, without it, as its final evaluation only."""
    out, _ = grid
    on = on_policy_grid
    rep = report.write_report([on], tmp_path / "on")
    md = (tmp_path / "on" / "tables.md").read_text()
    assert "8,192 env steps per seed (on-policy cells: 16 envs per seed)" in md
    assert re.search(r"## Table 1: .*unsafe steps \(unshielded: .*PPO-Lag\) per episode", md)
    assert "| PPO-Lag unsafe steps / ep |" in md and "REVEL" in md
    header = next(ln for ln in md.splitlines() if ln.startswith("| benchmark |"))
    names = [c.strip() for c in header.strip("|").split("|")]
    assert header.count("PPO-Lag") == 2                      # per episode, train + eval
    line = next(ln for ln in md.splitlines() if ln.startswith("| single-gate-point |"))
    cols = [c.strip() for c in line.strip("|").split("|")]
    assert "+-" in cols[names.index("PPO-Lag unsafe steps / ep")]
    assert cols[names.index("PPO-Lag unsafe steps (train + eval)")].isdigit()
    cells = _rows(tmp_path / "on" / "cells.csv")
    assert {(c["steps"], c["num_envs"], c["env_steps"]) for c in cells} == {("512", "16", "8192")}
    curves = _rows(tmp_path / "on" / "curves.csv")
    evals = rep["cells"][("single-gate-point", "ppo-lag")]["evals"]
    assert len(curves) == len(evals) > 2
    assert sorted({int(r["env_step"]) for r in curves}) == [4096, 8192]
    # the mps grid's report, then the on-policy grid with it as --previous
    report.write_report([out], tmp_path / "mps")
    merged = report.write_report([on], tmp_path / "both", [tmp_path / "mps" / "cells.csv"])
    mps = merged["cells"][("single-gate-point", "mps")]
    assert "previous" in mps and len(mps["evals"]) == len(
        _rows(tmp_path / "mps" / "curves.csv")) > 0
    listed = report.methods_of(merged["cells"])
    assert listed.index("mps") < listed.index("ppo-lag") == len(listed) - 1
    assert len(_rows(tmp_path / "both" / "curves.csv")) == len(curves) + len(mps["evals"])
    png = tmp_path / "both" / "curves" / "single-gate-point.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 10_000
    (tmp_path / "mps" / "curves.csv").unlink()           # an older report: no curves.csv
    merged = report.write_report([on], tmp_path / "final", [tmp_path / "mps" / "cells.csv"])
    assert merged["cells"][("single-gate-point", "mps")]["evals"] == []
    assert (tmp_path / "final" / "curves" / "single-gate-point.png").stat().st_size > 10_000
    assert [m for m in report.methods_of({("a", "cpo+dmps"): 0, ("a", "cpo"): 0,
                                          ("b", "ppo-lag"): 0}) if m not in report.METHODS] == [
        "ppo-lag", "cpo", "cpo+dmps"]


def test_redraw_run_picture_from_the_checkpoint(grid):
    """A finished run's episode picture drawn again from its checkpoint, in its place."""
    from PIL import Image

    from dmps_jax.train.plots import redraw_run_picture

    out, _ = grid
    path = out / "single-gate-point_mps" / "plots" / "episode.png"
    before = Image.open(path).size
    path.unlink()
    assert redraw_run_picture(out / "single-gate-point_mps") == path
    assert Image.open(path).size == before and path.read_bytes()[:4] == b"\x89PNG"


def test_compare_runs_lists_differing_fields(grid, tmp_path, capsys):
    """compare_runs: one row per run with the config fields that differ; an unfinished run has
    no numbers."""
    import shutil

    from experiments import compare_runs

    out, _ = grid
    run = out / "single-gate-point_mps"
    other = tmp_path / "other"
    other.mkdir()
    cfg = json.loads((run / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "disturbance": 0.001}))
    shutil.copy(run / "run.json", other / "run.json")
    assert compare_runs.main([str(run), str(other), "--out", str(tmp_path / "t.md")]) == 0
    text = capsys.readouterr().out
    assert text == (tmp_path / "t.md").read_text()
    header, _, first, second = text.splitlines()
    assert "| disturbance |" in header and "return / ep" in header
    assert first.startswith("| single-gate-point_mps | 0.0 | ") and "+-" in first
    assert second.startswith("| other | 0.001 | not completed |")


_STUB_WORKER = """
import pathlib, signal, sys, time
out = pathlib.Path(sys.argv[1])
def on_term(*_):
    if sys.argv[2] == "saves":          # a worker finishing its chunk and saving a checkpoint
        time.sleep(2.0)
        (out / "saved").write_text("")
        sys.exit(143)
signal.signal(signal.SIGTERM, on_term)
(out / "up").write_text("")
time.sleep(120)
"""


@pytest.mark.parametrize("worker", ["saves", "hangs"])
def test_grid_signal_waits_for_the_workers_checkpoint(tmp_path, monkeypatch, worker):
    """SIGTERM to the grid: it waits for each worker to finish and save (however long its chunk
    takes), and a second SIGTERM stops a worker at once. The worker is a stand-in process so
    that its chunk can take a known time."""
    import threading

    from dmps_jax.train.config import make_config
    from experiments import reproduce

    config = make_config("single-gate-point", method="td3", profile="quick")
    cell = reproduce.Cell("single-gate-point", "td3", config, [0], tmp_path / "cell")
    monkeypatch.setattr(reproduce, "worker_command", lambda c, *_: [
        sys.executable, "-c", _STUB_WORKER, str(c.run_dir), worker])

    def signals():
        deadline = time.time() + 60
        while not (cell.run_dir / "up").exists() and time.time() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)
        if worker == "hangs":
            time.sleep(1.0)
            os.kill(os.getpid(), signal.SIGTERM)
    sender = threading.Thread(target=signals)
    sender.start()
    t0 = time.time()
    with pytest.raises(KeyboardInterrupt):
        reproduce.run_grid([cell], 1, tmp_path / "grid")
    sender.join()
    assert (cell.run_dir / "saved").exists() == (worker == "saves")
    assert time.time() - t0 < 20                  # "hangs": killed at the second signal
    assert not (cell.run_dir / reproduce.WORKER_PID_FILE).exists()
    assert not (tmp_path / "grid" / reproduce.LOCK_FILE).exists()


@pytest.mark.slow
def test_killed_grid_restarts_to_the_same_tables(grid, tmp_path):
    out, _ = grid
    killed = tmp_path / "killed"
    proc = _grid(killed)
    run_json = killed / "single-gate-point_mps" / "run.json"
    deadline = time.time() + 300
    while time.time() < deadline:
        try:
            info = json.loads(run_json.read_text())
        except (OSError, ValueError):
            info = {}
        if info.get("status") == "running" and 1000 <= info.get("step", 0) < 4000:
            break
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    info = json.loads(run_json.read_text())
    assert info["status"] == "running" and info["step"] < 4000, info
    again = _grid(killed)
    log, _ = again.communicate(timeout=600)
    assert again.returncode == 0, log
    assert "resume from step" in log
    for name in ("table1.csv", "table2.csv"):
        assert (killed / "report" / name).read_text() == (out / "report" / name).read_text()
    keep = ("return_mean", "return_std", "triggers_per_episode", "unsafe_per_episode",
            "train_triggers_total", "train_unsafe_total", "eval_unsafe_total")
    a = [{k: r[k] for k in keep} for r in _rows(out / "report" / "cells.csv")]
    b = [{k: r[k] for k in keep} for r in _rows(killed / "report" / "cells.csv")]
    assert a == b


def test_evaluate_under_another_shield(grid, tmp_path):
    """The CLI on a trained run: a td3-style evaluation (no shield) of the mps agents, one seed
    (another planner is the README snippet's and the ablation's)."""
    from experiments import evaluate

    out, _ = grid
    run = out / "single-gate-point_mps"
    assert evaluate.main([str(run), "--shield", "none", "--episodes", "2", "--seeds", "1",
                          "--out", str(tmp_path)]) == 0
    md = (tmp_path / "evaluation.md").read_text()
    assert ("shield none (unshielded), 2 deterministic episodes per seed, checkpoint step 4,000"
            in md)
    rows = _rows(tmp_path / "evaluation.csv")
    assert [r["seed"] for r in rows] == ["1"] and float(rows[0]["triggers"]) == 0.0
    assert 1 <= float(rows[0]["length"]) <= 500  # single-gate (point) episodes end by step 500
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["command"].startswith("python -m experiments.evaluate ") and prov["wall_time_s"] > 0
    assert f"commit {prov['git']['commit'][:10]}" in md.splitlines()[-1]
    for bad in (["--seeds", "7"], ["--steps", "10"]):
        with pytest.raises(SystemExit):
            evaluate.main([str(run), *bad])


def test_diagnose_trigger_variants():
    """The diagnosis' checks: four times the horizon, and the reference's stable set (safe and
    reference-stable, no successor condition), which admits states the package's does not."""
    import jax
    import jax.numpy as jnp

    from dmps_jax.envs import make
    from experiments import diagnose_triggers as dt

    env, params = make("single-gate-point")
    longer = dt.env_variant(env, "horizon x4")
    assert longer.backup_horizon == 4 * env.backup_horizon and longer.name == env.name
    reference = dt.env_variant(env, "reference")
    assert reference.backup_horizon == dt.REFERENCE_HORIZON
    _, state = env.reset(jax.random.PRNGKey(0), params)
    # slow enough for the reference's stable set (|v| <= stable_speed), 1e-4 outside the ring and
    # heading for it: one backup step (the position moves by v dt first) puts it on the ring's
    # border, so the package's stable set (closed under the backup) refuses it
    moving = state.replace(pos=jnp.array([0.0, 1.1001], jnp.float32),
                           vel=jnp.array([0.0, -0.001], jnp.float32))
    for s in (state, moving):
        assert bool(reference.is_stable(s, params)) == bool(
            env.reference_stable(s, params) & env.is_safe(s, params))
    assert bool(reference.is_stable(moving, params)) and not bool(env.is_stable(moving, params))
    with pytest.raises(ValueError, match="variant"):
        dt.env_variant(env, "nowhere")


@pytest.mark.slow
def test_diagnose_triggers(grid, tmp_path):
    """The trigger diagnosis on a trained run: three checks per seed, the reasons add up to the
    triggers, and the package's own check never lets the agent into an unsafe state."""
    from experiments import diagnose_triggers

    out, _ = grid
    run = out / "single-gate-point_mps"
    assert diagnose_triggers.main([str(run), "--seeds", "1", "--episodes", "2",
                                   "--out", str(tmp_path)]) == 0
    rows = _rows(tmp_path / "triggers.csv")
    assert [r["variant"] for r in rows] == list(diagnose_triggers.VARIANTS)
    for r in rows:
        reasons = sum(float(r[k]) for k in diagnose_triggers.REASON_NAMES)
        assert reasons == pytest.approx(float(r["triggers"]))
    assert float(rows[0]["unsafe"]) == 0.0
    assert "| 1 | reference |" in (tmp_path / "triggers.md").read_text()
    # the critic's view walks the same episodes: its trigger count is the package check's
    (critic,) = _rows(tmp_path / "critic.csv")
    assert int(critic["triggers"]) == pytest.approx(2 * float(rows[0]["triggers"]))
    assert int(critic["steps"]) == pytest.approx(2 * float(rows[0]["length"]))
    assert "The critic's view" in (tmp_path / "triggers.md").read_text()


def test_ablation_interrupted_exits_like_the_grid(tmp_path, monkeypatch):
    """SIGTERM / Ctrl-C during the ablation's trainings: exit status 130, no traceback (the
    grid has let the workers save their checkpoints)."""
    from experiments import evaluate, reproduce

    def interrupted(*_):
        raise KeyboardInterrupt

    monkeypatch.setattr(reproduce, "run_grid", interrupted)
    assert evaluate.main(["--ablation", "--profile", "quick", "--seeds", "1",
                          "--out", str(tmp_path / "abl")]) == 130


@pytest.mark.slow
def test_horizon_ablation_tiny(tmp_path):
    from experiments import evaluate, reproduce

    tiny = ["--steps", "1000", "--warmup-steps", "500", "--chunk-steps", "500",
            "--eval-every", "500", "--hidden", "16,16", "--buffer-size", "2000",
            "--eval-episodes", "2", "--batch-size", "32", "--seeds", "2", "--profile", "quick"]
    assert evaluate.main(["--ablation", "--out", str(tmp_path / "abl"), *tiny]) == 0
    rows = _rows(tmp_path / "abl" / "report" / "ablation.csv")
    assert [(r["train_horizon"], r["eval_horizon"]) for r in rows] == [
        ("1", "1"), ("5", "1"), ("5", "2"), ("5", "5"), ("9", "9")]
    assert all(float(r["unsafe_mean"]) == 0.0 for r in rows)
    assert (tmp_path / "abl" / "report" / "ablation.png").stat().st_size > 10_000
    assert "| 5 | 2 |" in (tmp_path / "abl" / "report" / "ablation.md").read_text()
    # a finished H = 5 run of the same config (a grid's cell) is reused through a link to it;
    # a link to a run of another config is refused before anything trains
    reuse = tmp_path / "reuse"
    reuse.mkdir()
    (reuse / "h5").symlink_to(tmp_path / "abl" / "h5")
    overrides = {"total_steps": 1000, "warmup_steps": 500, "chunk_steps": 500, "eval_every": 500,
                 "hidden": (16, 16), "buffer_size": 2000, "eval_episodes": 2, "batch_size": 32}
    cells = evaluate.ablation_cells("quick", 2, reuse, overrides)
    assert [(c.run_dir.name, c.status) for c in cells] == [
        ("h1", "new"), ("h5", "completed"), ("h9", "new")]
    (reuse / "h9").symlink_to(tmp_path / "abl" / "h5")
    with pytest.raises(reproduce.GridError, match="another config"):
        evaluate.ablation_cells("quick", 2, reuse, overrides)


@pytest.mark.slow
def test_readme_shield_snippet_runs(grid):
    """The README's shield snippet, as written, with the grid's run folder."""
    out, _ = grid
    text = (REPO / "README.md").read_text()
    section = text[text.index("### Using a shield from your own code"):]
    code = section[section.index("```python") + len("```python"):section.index("```\n\n")]
    code = code.replace("runs/<run-folder>", str(out / "single-gate-point_mps"))
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["result"]["unsafe"] == 0.0 and bool(namespace["info"].triggered) in (0, 1)
