"""Seeds sharded over devices (`dmps_jax.train.sharding`): the same numbers as on one device,
checkpoints that move between device counts, the mesh in provenance, one-line errors.

The device count is fixed when jax starts, so the runs happen in subprocesses
(``tests/sharding_worker.py``) with ``--xla_force_host_platform_device_count``: 4 host CPU
devices, 4 seeds of a tiny TD3 run (``seed_mode="map"``, the CPU default), against one device.
There every metrics row and every array of the final state must be equal bit for bit: each
device runs the same per-seed loop body as one device does. With ``seed_mode="vmap"`` (slow
test) the batch size of every operation changes with the device count, and XLA's CPU code for
a batch of 2 and a batch of 1 differs in the last bits of the parameters (measured: at most
6e-8 after one update phase of 250 updates; a one-device vmapped run of 1 seed differs from
one of 2 seeds the same way), so there the counts must be equal and floats agree within
``rtol=1e-5, atol=1e-6``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

WORKER = Path(__file__).parent / "sharding_worker.py"
METRICS = ("metrics/train.jsonl", "metrics/eval.jsonl", "metrics/episodes.jsonl")


def _worker(devices: int, out: Path, mode: str) -> str:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    # the rounding flag is the test session's (conftest); the worker adds the device count
    env["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, str(WORKER), str(devices), str(out), mode], env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``ref`` (one device), ``stop4`` (4 devices, then resumed on 1), ``stop1`` (1 device,
    then resumed on 4) and what the 4-device worker checked in-process."""
    out = tmp_path_factory.mktemp("sharding")
    lines = _worker(4, out, "runs").strip().splitlines()
    checked = json.loads(lines[-1])
    _worker(1, out, "resume")
    return out, checked


def _final_checksums(run: Path) -> dict:
    """The CRC-32 of every array of the run's last checkpoint (what the runner saved)."""
    steps = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    return json.loads((run / "checkpoints" / str(steps[-1]) / "checksum" / "metadata")
                      .read_text())


def test_sharded_metrics_and_state_equal_one_device(runs):
    out, checked = runs
    assert checked["exit_codes"] == [0, 0]
    ref = out / "ref"
    ref_sums = _final_checksums(ref)
    assert len(ref_sums) > 50          # the whole state: learner, buffers, env states, keys
    for name in ("stop4", "stop1"):    # each chunk ran once on 4 devices and once on 1
        run = out / name
        assert json.loads((run / "run.json").read_text())["status"] == "completed"
        for f in METRICS:
            assert (run / f).read_bytes() == (ref / f).read_bytes(), (name, f)
        assert _final_checksums(run) == ref_sums, name
    rows = [json.loads(line) for line in (ref / METRICS[0]).read_text().splitlines()]
    assert {r["seed"] for r in rows} == {0, 1, 2, 3} and len(rows) == 8
    assert any(r["learner"]["critic_loss"] is not None for r in rows)   # updates ran


def test_provenance_records_the_mesh(runs):
    out, _ = runs
    four = {"axis": "seed_shards", "devices": ["cpu:0", "cpu:1", "cpu:2", "cpu:3"],
            "local_devices": 4, "seeds_per_device": 1}
    p = json.loads((out / "stop4" / "provenance.json").read_text())
    assert p["previous_sessions"][0]["mesh"] == four
    assert p["mesh"] == {"axis": None, "devices": ["cpu:0"], "local_devices": 1,
                         "seeds_per_device": 4}
    p = json.loads((out / "stop1" / "provenance.json").read_text())
    assert p["mesh"] == four
    assert p["previous_sessions"][0]["mesh"]["axis"] is None


def test_seed_counts_the_devices_do_not_divide(runs):
    _, checked = runs
    assert checked["auto_mesh_3_seeds"] == 3 and checked["auto_mesh_6_seeds"] == 3
    assert checked["auto_mesh_1_seed"] is None
    for key, text in (("init_3_seeds_on_4", "3 seed(s) do not divide over 4 device(s)"),
                      ("explicit_mesh_3_on_2", "3 seed(s) do not divide over 2 device(s)"),
                      ("too_many_devices", "8 asked for, this process sees 4")):
        assert text in checked[key] and "\n" not in checked[key], key


def test_mesh_helpers_on_one_device():
    import jax

    from dmps_jax.train import sharding
    assert [sharding.largest_divisor(s, 4) for s in (1, 2, 3, 4, 5, 6, 8, 12)] == \
        [1, 2, 3, 4, 1, 3, 4, 4]
    assert sharding.largest_divisor(5, 8) == 5
    if len(jax.local_devices()) == 1:
        assert sharding.seed_mesh(5) is None and sharding.mesh_note(5, None) is None
        assert sharding.describe(None, 5)["seeds_per_device"] == 5
    with pytest.raises(ValueError, match="do not divide over 2"):
        sharding.check_divides(5, 2)
    with pytest.raises(ValueError, match="at least|>= 1"):
        sharding.largest_divisor(0, 4)


@pytest.mark.slow
def test_vmapped_seeds_sharded_within_tolerance(tmp_path):
    """``seed_mode="vmap"``, TD3 and DMPS (whose planner gate psums over the vmap axis: on 2
    devices over each device's seed), 2 seeds on 1 device against 1 seed on each of 2."""
    _worker(2, tmp_path, "vmap")
    for method in ("td3", "dmps"):
        one = np.load(tmp_path / f"{method}_one.npz")
        two = np.load(tmp_path / f"{method}_two.npz")
        assert sorted(one.files) == sorted(two.files)
        for k in one.files:
            a, b = one[k], two[k]
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=f"{method} {k}")
            else:
                np.testing.assert_array_equal(a, b, err_msg=f"{method} {k}")
    # the DMPS run triggered, so the psum-gated planner branch ran
    m = np.load(tmp_path / "dmps_two.npz")
    assert sum(int(m[k].sum()) for k in m.files if k.endswith(".train_triggers")) > 0
