"""Where a result came from: package versions, backend, device, CPUs, git commit, command
(``provenance.json``)."""
from __future__ import annotations

import datetime as _dt
import importlib.metadata
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any, Sequence



#: distributions whose versions go into provenance.json
PROVENANCE_PACKAGES = (
    "jax", "jaxlib", "flax", "optax", "chex", "orbax-checkpoint", "numpy",
    "matplotlib", "tensorboardX", "tqdm", "dmps-jax",
)


def package_versions(names: Sequence[str] = PROVENANCE_PACKAGES) -> dict[str, str | None]:
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_info(path: str | os.PathLike | None = None) -> dict[str, Any]:
    """``{"commit", "dirty", "branch", "modified_files", "untracked_files"}`` of the git checkout
    holding ``path`` (this package by default). ``dirty``: tracked changes or untracked
    (non-ignored) files, either of which may change results. ``None`` values when it is not a git
    checkout or git is missing."""
    path = Path(path) if path is not None else Path(__file__).resolve().parent
    def git(*args):
        return subprocess.run(["git", "-C", str(path), *args], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        status = [ln for ln in git("status", "--porcelain").splitlines() if ln.strip()]
        untracked = sum(ln.startswith("??") for ln in status)
        branch = git("rev-parse", "--abbrev-ref", "HEAD")
        return {"commit": commit, "dirty": bool(status), "branch": branch,
                "modified_files": len(status) - untracked, "untracked_files": untracked}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "branch": None, "modified_files": None,
                "untracked_files": None}


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _usable_cpus() -> int | None:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count()


def _load_average() -> list[float] | None:
    """1/5/15-minute load averages (other work on the machine skews timings)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def device_info() -> dict[str, Any]:
    """JAX backend and devices, and whether the backend contracts multiply-adds
    (`dmps_jax.rounding.fma_contraction`; imports jax)."""
    import jax

    from dmps_jax.rounding import fma_contraction
    devs = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_count": len(devs),
        "devices": sorted({f"{d.platform}:{getattr(d, 'device_kind', '?')}" for d in devs}),
        "x64": bool(jax.config.read("jax_enable_x64")),
        "fma_contraction": fma_contraction(),
    }


def provenance(command: Sequence[str] | str | None = None, **extra: Any) -> dict[str, Any]:
    """Where and with what a result was produced: package versions, Python, platform, JAX
    backend and device, CPU model and count, git commit (dirty flag), command line, time, and
    any ``extra`` fields (e.g. ``wall_time_s``)."""
    if command is None:
        command = list(getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv])
    if not isinstance(command, str):
        command = shlex.join(str(c) for c in command)
    out: dict[str, Any] = {
        "created": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": command,
        "cwd": os.getcwd(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
        **device_info(),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_usable": _usable_cpus(),
        "load_average": _load_average(),
        "git": git_info(),
        "env_vars": {k: os.environ[k] for k in ("XLA_FLAGS", "JAX_PLATFORMS",
                                                  "JAX_ENABLE_X64", "CUDA_VISIBLE_DEVICES")
                     if k in os.environ},
    }
    out.update(extra)
    return out


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process in MiB (Linux/macOS)."""
    try:
        import resource
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return rss / 1024.0 if sys.platform != "darwin" else rss / (1024.0 * 1024.0)
    except (ImportError, OSError):
        return None
