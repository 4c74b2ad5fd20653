"""What decides a run's numbers besides its config: the code that computes them and the
numerical setup it runs under.

A resume continues a run exactly only when both are the same as in the session that saved the
checkpoint (`docs/fault_tolerance.md`, "Resume under another setup"). `setup()` is recorded in
``run.json`` by every session; `differences` names what changed.

- ``code``: SHA-256 (first 16 hex digits) over the relative paths and bytes of every ``.py``
  file of the installed ``dmps_jax`` package. It changes with any edit of the package, committed
  or not, and not with edits of docs, tests or notebooks; ``commit`` (the git commit, None
  outside a checkout) is recorded beside it for the reader and is not compared.
- ``jax`` / ``jaxlib``: versions (their compilers decide the arithmetic).
- ``backend`` / ``device_kind``: where it runs (``"cpu"`` / ``"cpu"``, ``"gpu"`` / ``"NVIDIA
  H100 80GB HBM3"``, ...).
- ``fma_contraction``: whether the backend fuses multiply-adds (`dmps_jax.rounding`), the
  rounding setting that ``configure_cpu_rounding`` or ``DMPS_JAX_ALLOW_FMA`` decide.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.metadata
from pathlib import Path
from typing import Any

#: the fields compared on resume (``commit`` is recorded, not compared)
COMPARED = ("code", "jax", "jaxlib", "backend", "device_kind", "fma_contraction")


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """16 hex digits of SHA-256 over the package's ``.py`` files (sorted relative path, NUL, the
    bytes, NUL each). Cached per process."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def setup() -> dict[str, Any]:
    """The current process's setup (`COMPARED` fields plus ``commit``); starts JAX's backend."""
    import jax

    from dmps_jax.rounding import fma_contraction
    from dmps_jax.train.provenance import git_info

    def version(name):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None
    dev = jax.devices()[0]
    return {"code": code_digest(), "commit": git_info().get("commit"),
            "jax": version("jax"), "jaxlib": version("jaxlib"),
            "backend": jax.default_backend(), "device_kind": getattr(dev, "device_kind", None),
            "fma_contraction": fma_contraction()}


def differences(stored: dict[str, Any], current: dict[str, Any]) -> list[dict[str, Any]]:
    """``[{"field", "from", "to"}]`` for the `COMPARED` fields that differ."""
    return [{"field": k, "from": stored.get(k), "to": current.get(k)}
            for k in COMPARED if stored.get(k) != current.get(k)]


def describe(changes: list[dict[str, Any]], stored: dict[str, Any],
             current: dict[str, Any]) -> str:
    """One phrase for `differences`' list, with the commits when the code differs."""
    parts = []
    for c in changes:
        if c["field"] == "code":
            commits = (f" (commit {str(stored.get('commit'))[:10]} -> "
                       f"{str(current.get('commit'))[:10]})")
            parts.append(f"code {c['from']} -> {c['to']}{commits}")
        else:
            parts.append(f"{c['field']} {c['from']!r} -> {c['to']!r}")
    return "; ".join(parts)
