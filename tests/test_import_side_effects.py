"""Importing dmps_jax changes nothing outside the package (issue 23): neither ``os.environ``
(``XLA_FLAGS`` included) nor the ``jax`` module's attributes, for the package and every one of
its submodules (the brax adapters and the MJX reacher too, where their extra is installed), and
no JAX backend is started by an import. The one process-wide setting, one float32 rounding per
operation on the CPU, is the explicit `dmps_jax.configure_cpu_rounding()`: it appends the flag in
a fresh process, not under the opt-out nor over the user's own ``xla_cpu_max_isa``, and refuses
once a backend runs. Each case runs in a fresh interpreter started from a clean copy of the
environment (without the ``XLA_FLAGS`` this session's ``conftest.py`` configured)."""
from __future__ import annotations

import importlib.util
import json
import os
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

from dmps_jax.rounding import FLAG, OPT_OUT

ROOT = Path(__file__).resolve().parents[1]
X86 = platform.machine().lower() in ("x86_64", "amd64")

_IMPORT_ALL = """
import importlib, json, os, pkgutil, sys, types

import gymnasium   # sets PYGAME_HIDE_SUPPORT_PROMPT at its own import: gymnasium's, not ours
import jax

env_before = dict(os.environ)
jax_before = dict(vars(jax))

import dmps_jax

imported, skipped = ["dmps_jax"], []
for info in pkgutil.walk_packages(dmps_jax.__path__, "dmps_jax."):
    try:
        importlib.import_module(info.name)
    except ModuleNotFoundError as e:        # an optional extra (brax, mujoco) not installed
        if (e.name or "").split(".")[0] == "dmps_jax":
            raise
        skipped.append(info.name)
    else:
        imported.append(info.name)

env_after = dict(os.environ)
jax_after = dict(vars(jax))


def submodule(key):
    # a jax submodule imported on the way is bound on jax by Python's import system: no patch
    value = jax_after.get(key)
    return (key not in jax_before and isinstance(value, types.ModuleType)
            and sys.modules.get(f"jax.{key}") is value)


from jax._src import xla_bridge
print(json.dumps({
    "imported": imported, "skipped": skipped,
    "environ": {k: [env_before.get(k), env_after.get(k)]
                for k in env_before.keys() | env_after.keys()
                if env_before.get(k) != env_after.get(k)},
    "jax": sorted(k for k in jax_before.keys() | jax_after.keys()
                  if jax_before.get(k) is not jax_after.get(k) and not submodule(k)),
    "backend_started": xla_bridge.backends_are_initialized(),
}))
"""

_CONFIGURE = """
import json, os
import jax            # importing jax (and dmps_jax) first is fine: no backend runs yet
import dmps_jax
from dmps_jax.rounding import fma_contraction

out = {}
os.environ["DMPS_JAX_ALLOW_FMA"] = "1"
out["opt_out"] = [dmps_jax.configure_cpu_rounding(), os.environ.get("XLA_FLAGS")]
del os.environ["DMPS_JAX_ALLOW_FMA"]
os.environ["XLA_FLAGS"] = "--xla_cpu_max_isa=AVX2"
out["explicit"] = [dmps_jax.configure_cpu_rounding(), os.environ.get("XLA_FLAGS")]
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
out["default"] = [dmps_jax.configure_cpu_rounding(), os.environ.get("XLA_FLAGS")]
out["again"] = [dmps_jax.configure_cpu_rounding(), os.environ.get("XLA_FLAGS")]
out["fma_contraction"] = fma_contraction()       # starts the backend, with the flag
del os.environ["XLA_FLAGS"]
try:
    out["too_late"] = dmps_jax.configure_cpu_rounding()
except RuntimeError as e:
    out["too_late"] = str(e)
out["too_late_flags"] = os.environ.get("XLA_FLAGS")
print(json.dumps(out))
"""


def _clean_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", OPT_OUT)}
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _run(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=_clean_env(),
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    assert out.returncode == 0 and lines, out.stderr[-3000:]
    return json.loads(lines[-1])


def test_importing_every_module_changes_nothing_outside_the_package():
    got = _run(_IMPORT_ALL)
    assert got["environ"] == {}, got["environ"]          # XLA_FLAGS included
    assert got["jax"] == [], got["jax"]                  # e.g. no jax.device_put_replicated
    assert not got["backend_started"]
    assert len(got["imported"]) > 40
    for extra, modules in (("brax", ["dmps_jax.wrappers.brax"]),
                           ("mujoco", ["dmps_jax.envs.mjx_reacher"])):
        if importlib.util.find_spec(extra) is not None:
            assert set(modules) <= set(got["imported"]), got["skipped"]


def test_configure_cpu_rounding_in_a_fresh_process():
    got = _run(_CONFIGURE)
    assert got["opt_out"] == [False, None]
    assert got["explicit"] == [False, "--xla_cpu_max_isa=AVX2"]
    if not X86:
        assert got["default"] == [False, "--xla_force_host_platform_device_count=1"]
        return
    assert got["default"] == [True, f"--xla_force_host_platform_device_count=1 {FLAG}"]
    assert got["again"] == [False, got["default"][1]]                 # not twice
    assert got["fma_contraction"] is False                            # the flag acted
    assert "after JAX started a backend" in got["too_late"], got["too_late"]
    assert got["too_late_flags"] is None

