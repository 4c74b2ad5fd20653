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
