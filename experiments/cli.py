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


def folder(text: str) -> str:
    """An argparse ``type`` for a folder path: refused in one line when a component is longer
    than the file system allows (``NAME_MAX``, 255 bytes on Linux) or the path longer than
    ``PATH_MAX``, before anything is created (the OS error would come later, mid-run)."""
    import os
    name_max, path_max = 255, 4096
    try:
        name_max = os.pathconf("/", "PC_NAME_MAX")
        path_max = os.pathconf("/", "PC_PATH_MAX")
    except (OSError, ValueError, AttributeError):
        pass
    raw = os.fsencode(text)
    if not raw:
        raise argparse.ArgumentTypeError("an empty path")
    if len(raw) >= path_max:
        raise argparse.ArgumentTypeError(f"the path is {len(raw)} bytes long, more than the "
                                         f"file system allows ({path_max - 1})")
    for part in raw.split(b"/"):
        if len(part) > name_max:
            raise argparse.ArgumentTypeError(
                f"the path component {os.fsdecode(part[:24])}... is {len(part)} bytes long, more "
                f"than the file system allows ({name_max})")
    return text


_early_signals: list[int] = []


def _record_signal(signum, frame):
    import signal
    _early_signals.append(signum)
    for sig in (signal.SIGINT, signal.SIGTERM):   # a second signal ends the process at once
        signal.signal(sig, signal.SIG_DFL)


def defer_signals() -> None:
    """From now on SIGINT and SIGTERM are recorded (`early_signal`), not raised: a command
    calls it on its first line, so a Ctrl-C while JAX imports is neither a traceback nor lost
    (an exception raised inside jax's garbage-collection callback is printed and swallowed).
    The first signal restores the default action, so a second one ends the process at once.
    Main thread only."""
    import signal
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _record_signal)


def early_signal() -> int | None:
    """The first signal `defer_signals` recorded, or None."""
    return _early_signals[0] if _early_signals else None


PLUGIN_HELP = ("import MODULE first (repeatable): a module that registers a learner, shield "
               "or planner (dmps_jax.register_learner / register_shield / register_planner), "
               "whose names are then valid --method / --shield / --planner values")


def load_plugin_options(argv, prog: str) -> list[str]:
    """Import the ``--plugin MODULE`` modules of ``argv`` (None: ``sys.argv[1:]``) before the
    command's parser is built, so that the names they register are valid choices; a module that
    cannot be imported exits 2 with one line. Returns the module names."""
    import sys

    from dmps_jax.train.registry import load_plugins
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--plugin", action="append", default=[])
    known, _ = pre.parse_known_args(argv)
    try:
        load_plugins(known.plugin)
    except ValueError as e:
        print(f"{prog}: error: --plugin: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return known.plugin
