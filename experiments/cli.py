"""The argument parser of every ``experiments.*`` command line.

`ArgumentParser` is argparse's with two changes: a usage error is one line with a hint to
``--help`` (``python -m experiments.run: error: argument --seeds: invalid ... (python -m
experiments.run --help lists the options)``), not the whole usage (49 lines for ``run``), and
``module=`` names the program ``python -m <module>`` (argparse would say ``diagnose_triggers.py``
under ``python -m``)."""
from __future__ import annotations

import argparse


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with one-line errors (see the module docstring); ``module``: the
    program's module (``prog = "python -m " + module``), unless ``prog`` is given."""

    def __init__(self, *args, module: str | None = None, **kwargs):
        if module is not None and "prog" not in kwargs and not args:
            kwargs["prog"] = f"python -m {module}"
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        one_line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {one_line} ({self.prog} --help lists the "
                     f"options)\n")
