"""Subprocess worker of ``tests/test_sharding.py`` (the device count is fixed when jax starts).

``python tests/sharding_worker.py DEVICES OUT MODE``: ``DEVICES`` host CPU devices
(``--xla_force_host_platform_device_count``, set here before jax is imported), runs in ``OUT``:

- ``MODE=runs`` (4 devices): ``ref`` on one device (a trainer without mesh), ``stop4`` by the
  command line (``experiments.run``: 4 seeds over the 4 devices) and ``stop1`` on one device,
  both stopped after the first chunk, then ``stop1`` resumed by the command line on 4 devices;
  and the one-line errors of a mesh that does not divide the seeds. Prints one JSON line.
- ``MODE=resume`` (1 device): resume ``OUT/stop4``.
- ``MODE=vmap`` (2 devices): TD3 and DMPS (``seed_mode="vmap"``) one device against 2 devices,
  the chunk metrics and final states as ``.npz`` files for the test to compare.
"""
from __future__ import annotations

import json
import os
import sys

N_DEV, OUT, MODE = int(sys.argv[1]), sys.argv[2], sys.argv[3]
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + f" --xla_force_host_platform_device_count={N_DEV}")

import dmps_jax  # noqa: E402

dmps_jax.configure_cpu_rounding()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from dmps_jax.train import runner  # noqa: E402
from dmps_jax.train.config import make_config  # noqa: E402
from dmps_jax.train.loop import make_train, seed_keys  # noqa: E402
from dmps_jax.train.sharding import seed_mesh  # noqa: E402

TINY = dict(total_steps=500, warmup_steps=250, update_every=250, chunk_steps=250,
            eval_every=250, eval_episodes=2, hidden=(8, 8), batch_size=16, buffer_size=1000,
            planner_candidates=8, planner_iters=1, planner_horizon=2)
SEEDS = [0, 1, 2, 3]
KW = dict(checkpoint_every=250, progress=False, command="test_sharding")


def cfg(method="td3", mode="map"):
    return make_config("obstacle", method, "quick", seed_mode=mode, **TINY)


def one_line(fn) -> str:
    try:
        fn()
    except ValueError as e:
        return str(e)
    return "no error"


def cli(*args) -> int:
    """``python -m experiments.run`` in this process (its trainer: the command line's mesh)."""
    from experiments import run as run_cli
    opts = [f"--{k.replace('_', '-')}={','.join(map(str, v)) if isinstance(v, tuple) else v}"
            for k, v in TINY.items() if k != "total_steps"]
    return run_cli.main([*args, "--no-progress", "--checkpoint-every", "250", *(
        [] if "--resume" in args else ["--env", "obstacle", "--method", "td3", "--profile",
                                       "quick", "--seed-mode", "map", "--steps",
                                       str(TINY["total_steps"]), *opts])])


def runs():
    assert len(jax.local_devices()) == 4
    c = cfg()
    one = make_train(c)                                         # no mesh: one device
    runner.run(c, SEEDS, run_dir=f"{OUT}/ref", trainer=one, **KW)
    rc4 = cli("--seeds", "4", "--run-dir", f"{OUT}/stop4", "--stop-at-step", "250")
    runner.run(c, SEEDS, run_dir=f"{OUT}/stop1", trainer=one, stop_at_step=250, **KW)
    rc1 = cli("--resume", f"{OUT}/stop1")                       # saved on 1, resumed on 4
    four = make_train(c, mesh=seed_mesh(4))
    print(json.dumps({
        "exit_codes": [rc4, rc1],
        "init_3_seeds_on_4": one_line(lambda: four.init(seed_keys([0, 1, 2]))),
        "explicit_mesh_3_on_2": one_line(lambda: seed_mesh(3, devices=2)),
        "auto_mesh_3_seeds": len(seed_mesh(3).devices.flat),
        "auto_mesh_6_seeds": len(seed_mesh(6).devices.flat),
        "auto_mesh_1_seed": seed_mesh(1),
        "too_many_devices": one_line(lambda: seed_mesh(8, devices=8)),
    }))


def resume():
    assert len(jax.local_devices()) == 1
    assert cli("--resume", f"{OUT}/stop4") == 0                 # saved on 4, resumed on 1


def host(tree):
    return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(
        x.dtype, jax.dtypes.prng_key) else x) for x in jax.tree_util.tree_leaves(
            jax.device_get(tree))]


def vmap_runs():
    assert len(jax.local_devices()) == 2
    for method in ("td3", "dmps"):
        c = cfg(method, "vmap")
        for name, mesh in (("one", None), ("two", seed_mesh(2))):
            t = make_train(c, mesh=mesh)
            state, arrays = t.init(seed_keys([0, 1])), {}
            for j in range(t.num_chunks):
                state, m = t.run_chunk(state)
                for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(m))[0]:
                    arrays[f"chunk{j}{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
            arrays.update({f"state{i}": a for i, a in enumerate(host(state))})
            np.savez(f"{OUT}/{method}_{name}.npz", **arrays)


{"runs": runs, "resume": resume, "vmap": vmap_runs}[MODE]()
