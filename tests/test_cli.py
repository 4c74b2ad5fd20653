"""Every ``experiments.*`` command line: a usage error is one line on stderr, exit status 2, with
the module's name and a hint to ``--help`` (not the whole usage); ``--help`` names the program
``python -m experiments.<module>``. Nothing here trains or compiles."""
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODULES = ("run", "reproduce", "report", "evaluate", "diagnose_triggers", "compare_runs")


@pytest.mark.parametrize("module", MODULES)
def test_usage_error_is_one_line_with_a_hint(module, capsys):
    main = importlib.import_module(f"experiments.{module}").main
    with pytest.raises(SystemExit) as e:
        main(["--no-such-option"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"python -m experiments.{module}: error: ")
    assert f"python -m experiments.{module} --help" in err


@pytest.mark.parametrize("module", MODULES)
def test_help_names_the_module(module, capsys):
    main = importlib.import_module(f"experiments.{module}").main
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: python -m experiments.{module} ")


def test_bad_value_in_a_subprocess_and_python_dash_m_experiments():
    for argv, module in ((["-m", "experiments.diagnose_triggers", "run", "--episodes", "x"],
                          "diagnose_triggers"),
                         (["-m", "experiments", "--seeds", "many"], "run")):
        p = subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert f"python -m experiments.{module}: error: " in p.stderr and "--help" in p.stderr


def test_a_message_with_newlines_stays_one_line(capsys):
    from experiments.cli import ArgumentParser
    p = ArgumentParser(module="experiments.x")
    with pytest.raises(SystemExit):
        p.error("two\nlines")
    assert capsys.readouterr().err == ("python -m experiments.x: error: two lines "
                                       "(python -m experiments.x --help lists the options)\n")


def test_a_finished_run_is_compared_with_the_committed_grid(tmp_path):
    """`experiments.run.comparison_line`: the committed grid's cells of the same benchmark,
    profile and budget, best method first, with the commit; nothing for another budget; the
    default job's benchmark has its cells in the committed quick grid."""
    from experiments.run import DEFAULT_ENV, RESULTS, comparison_line

    from dmps_jax.train.config import make_config
    (tmp_path / "quick").mkdir()
    head = "benchmark,method,seed,profile,steps,return_mean,commit\n"
    rows = ["obstacle2,td3,0,quick,30000,-9.0,abc", "obstacle2,td3,1,quick,30000,-7.0,abc",
            "obstacle2,dmps,0,quick,30000,20.0,abc", "obstacle2,mps,0,quick,20000,5.0,old"]
    (tmp_path / "quick" / "cells.csv").write_text(head + "\n".join(rows) + "\n")
    summary = {"seeds": [0, 1], "mean": {"return_mean": 12.5}, "std": {"return_mean": 0.5}}
    line = comparison_line(summary, make_config("obstacle2", "dmps", "quick"), tmp_path)
    assert line.startswith("compare: this run (dmps) 12.50 +- 0.50 over 2 seeds;")
    assert "(1/2 seeds, commit abc): dmps 20.00, td3 -8.00 +- 1.00 (" in line
    assert comparison_line(summary, make_config("obstacle2", "dmps", "quick", total_steps=20000,
                                                 chunk_steps=2500, eval_every=5000),
                           tmp_path).count("mps 5.00") == 1
    assert comparison_line(summary, make_config("obstacle", "dmps", "quick"), tmp_path) is None
    line = comparison_line(summary, make_config(DEFAULT_ENV, "dmps", "quick"), RESULTS)
    assert all(f" {m} " in line for m in ("dmps", "mps", "td3"))
