"""The GPU check (`benchmarks/device_check.py`): its plan has the sizes the check is for, and
without a GPU it says so and writes no GPU figure. (The measurements themselves take minutes:
``bash benchmarks/device_check.sh --quick`` runs them at smoke sizes.)"""
from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("device_check",
                                                  ROOT / "benchmarks" / "device_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_plan_sizes():
    dc = _module()
    gpu = dict((fid, spec) for fid, _, spec in dc.plan(False, "cuda"))
    cpu = dict((fid, spec) for fid, _, spec in dc.plan(False, "cpu"))
    assert list(gpu) == list(cpu) == ["train:td3", "train:mps", "train:dmps", "planner", "ppo"]
    assert all(gpu[f"train:{m}"]["seeds"] == cpu[f"train:{m}"]["seeds"] == 5
               for m in ("td3", "mps", "dmps"))
    assert gpu["planner"]["candidates"] == cpu["planner"]["candidates"] == [1024, 4096, 16384]
    assert gpu["ppo"]["num_envs"] == cpu["ppo"]["num_envs"] == 4096


def test_no_gpu_means_no_gpu_figure(tmp_path):
    dc = _module()
    # the probe, as the check runs it, on this machine
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "device_check.py"),
                        "--_worker", '{"kind": "probe"}'], capture_output=True, text=True,
                       timeout=300)
    probe = __import__("json").loads(p.stdout.strip().splitlines()[-1])
    if "error" not in probe:                 # a machine with a GPU: nothing to check here
        return
    cpu = {"train:td3": {"env_steps_per_s": 67.0, "wall_s": 1.0},
           "planner": {"rows": [{"candidates": 1024, "ms_per_call": 49.5,
                                 "states_per_call": 10240, "states_per_ms": 207.0}]},
           "ppo": {"error": "timed out after 9 s"}}
    meta = {"command": "python benchmarks/device_check.py", "date": "d", "quick": False,
            "budget": 440, "cpu": "x", "cpu_count": 2, "jax": "0", "load_start": "1",
            "gpu_reason": probe["error"], "total_s": 1.0}
    text = dc.render({"cpu": cpu}, meta)
    assert "**none: GPU figures not measured**" in text
    rows = [r for r in text.splitlines() if r.startswith("| ") and "figure" not in r]
    assert len(rows) == 7                    # 3 methods, 3 planner sizes, PPO-Lag
    for r in rows:
        gpu_cell = r.split(" | ")[2]
        assert gpu_cell == "not measured" and not re.search(r"\d", gpu_cell), r
    assert "| 67 |" in text and "| 207 |" in text
    assert "not measured (timed out after 9 s)" in text      # a failed CPU part says why
