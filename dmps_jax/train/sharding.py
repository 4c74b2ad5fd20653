"""One run's seeds laid out over every local device: a 1-D `jax.sharding.Mesh` over the seed axis.

``seed_mesh(n_seeds)`` is the mesh the runner trains on: the first ``d`` of
``jax.local_devices()``, ``d`` the largest device count that divides the number of seeds
(``d = 1`` gives None: one device, the unsharded trainer, unchanged). ``make_train(config,
mesh=mesh)`` (`dmps_jax.train.loop`) then runs each chunk under `jax.shard_map` over the mesh's
axis `MESH_AXIS`: every device trains ``S / d`` seeds of the ``TrainState`` (leading axis S of
``TrainState.seeds``; the unbatched ``step`` is replicated), batched there by ``vmap`` or
``lax.map`` exactly as on one device. Nothing crosses devices inside a chunk: the DMPS shield's
planner gate (a ``psum`` over the named vmap axis `dmps_jax.train.loop.SEED_AXIS`) sums over the
seeds of one device only, so each device runs its planner branch when one of *its* seeds
triggers. That changes no decision: a seed that did not trigger discards the planner's output
(`dmps_jax.shield.dmps`), so what a seed executes does not depend on which seeds share its
device (up to the rounding below).

Seed counts that the devices do not divide: not padded (a dummy seed would cost a real seed's
memory and compute and need stripping from every metric, checkpoint and picture) and not
refused by the runner: it uses the largest divisor ``d`` of S not above the device count (5
seeds on 4 devices: 1 device; on 8: 5 devices) and says so in one line (`mesh_note`). A mesh
given explicitly (``make_train(config, mesh=...)``, ``seed_mesh(S, devices=...)``) that does
not divide S is refused with a one-line ``ValueError``.

Checkpoints hold host copies of whole arrays (`dmps_jax.train.runner.state_to_host` gathers
every shard), so they do not depend on the mesh: a run saved on 4 devices resumes on 1 and vice
versa, the restored host arrays being laid out again by the chunk's ``in_shardings``: there is
no device count a checkpoint cannot follow (the mesh is chosen anew for S on every start).
`describe` is what ``provenance.json`` records as ``"mesh"``.

Arithmetic: each device compiles the chunk for ``S / d`` seeds instead of S. With
``seed_mode="map"`` (the CPU default) the per-seed program is the same loop body, and the
metrics and the final state equal the one-device run's bit for bit (tested on 4 host CPU
devices, ``tests/test_sharding.py``). With ``"vmap"`` (the accelerator default) the batch
dimension of every operation changes with ``S / d``, and XLA's code for another batch size
rounds differently in the last bits: on the CPU the parameters after one update phase differed
by at most 6e-8 between 2 seeds on one device and 1 seed on each of 2 (the same happens on one
device between a run of 1 seed and one of 2), so there the test compares within
``rtol=1e-5, atol=1e-6`` and the counts exactly. Such differences can grow over a long run, as
between any two runs whose arithmetic differs; on a GPU this is not measured.
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

#: the mesh axis the seeds are sharded over (distinct from the vmap axis name
#: `dmps_jax.train.loop.SEED_AXIS`, so a collective over the vmap axis stays on one device)
MESH_AXIS = "seed_shards"

__all__ = ["MESH_AXIS", "check_divides", "describe", "largest_divisor", "mesh_note", "placed",
           "cli_mesh", "runner_mesh", "seed_mesh", "shard_seeds", "state_shardings"]


def largest_divisor(n_seeds: int, n_devices: int) -> int:
    """The largest ``d <= n_devices`` with ``n_seeds % d == 0`` (>= 1)."""
    if n_seeds < 1 or n_devices < 1:
        raise ValueError(f"need >= 1 seed and >= 1 device, got {n_seeds} and {n_devices}")
    return max(d for d in range(1, min(n_seeds, n_devices) + 1) if n_seeds % d == 0)


def seed_mesh(n_seeds: int, devices: int | Sequence[Any] | None = None) -> Mesh | None:
    """The mesh for ``n_seeds`` seeds, or None for one device (the unsharded trainer).

    ``devices`` None: ``jax.local_devices()``, of which the first `largest_divisor` are used.
    An int ``k``: the first ``k`` local devices; a sequence: those devices. Given explicitly,
    a device count that does not divide ``n_seeds`` (or more devices than there are) is a
    one-line ``ValueError``."""
    local = jax.local_devices()
    if devices is None:
        devs = local[:largest_divisor(n_seeds, len(local))]
    else:
        if isinstance(devices, (int, np.integer)):
            if not 1 <= int(devices) <= len(local):
                raise ValueError(f"devices: {int(devices)} asked for, this process sees "
                                 f"{len(local)} local device(s)")
            devs = local[:int(devices)]
        else:
            devs = list(devices)
        check_divides(n_seeds, len(devs))
    if len(devs) == 1:
        return None
    return Mesh(np.array(devs), (MESH_AXIS,))


def check_divides(n_seeds: int, n_devices: int) -> None:
    """One-line ``ValueError`` unless ``n_devices`` divides ``n_seeds``."""
    if n_devices < 1 or n_seeds % n_devices:
        raise ValueError(f"{n_seeds} seed(s) do not divide over {n_devices} device(s) of the "
                         f"seed mesh (seeds are not padded): use a multiple of {n_devices} "
                         f"seeds or a mesh of a divisor of {n_seeds} devices")


def mesh_note(n_seeds: int, mesh: Mesh | None) -> str | None:
    """One line when the mesh leaves local devices idle (the seed count has no divisor
    matching every device), else None."""
    n_local = len(jax.local_devices())
    used = 1 if mesh is None else mesh.devices.size
    if used == n_local:
        return None
    return (f"note: {n_seeds} seed(s) over {used} of {n_local} local devices (seeds are sharded "
            f"evenly and not padded; {n_local} devices need a multiple of {n_local} seeds)")


def cli_mesh(seeds, run_dir=None) -> Mesh | None:
    """`runner_mesh` for a command line's ``seeds`` (a count, a list, or None on a resume: the
    seeds stored in ``run_dir``)."""
    from dmps_jax.train import runner
    if seeds is None:
        seeds = runner.check_resume(run_dir)[1] if run_dir is not None else 1
    return runner_mesh(len(runner.seed_list(seeds)))


def describe(mesh: Mesh | None, n_seeds: int | None = None) -> dict:
    """What ``provenance.json`` records as ``"mesh"``: ``axis`` (`MESH_AXIS`, None for one
    device), ``devices`` (``"platform:id"`` each), ``local_devices`` (how many the process
    sees) and, given ``n_seeds``, ``seeds_per_device``."""
    devs = [jax.local_devices()[0]] if mesh is None else list(mesh.devices.flat)
    out = {"axis": None if mesh is None else MESH_AXIS,
           "devices": [f"{d.platform}:{d.id}" for d in devs],
           "local_devices": len(jax.local_devices())}
    if n_seeds is not None:
        out["seeds_per_device"] = n_seeds // len(devs)
    return out


def runner_mesh(n_seeds: int) -> Mesh | None:
    """`seed_mesh` over every local device, with `mesh_note` printed to stderr when devices
    stay idle (what `dmps_jax.train.runner.run` trains on)."""
    import sys
    mesh = seed_mesh(n_seeds)
    note = mesh_note(n_seeds, mesh)
    if note:
        print(note, file=sys.stderr)
    return mesh


def state_shardings(mesh: Mesh, state_cls, seeds_field: str = "seeds"):
    """The sharding prefix tree of a state ``state_cls(step=..., seeds=...)``: ``step``
    replicated, every leaf of ``seeds`` split along its leading (seed) axis."""
    return state_cls(**{"step": NamedSharding(mesh, P()),
                        seeds_field: NamedSharding(mesh, P(MESH_AXIS))})


class placed:
    """``jitted(state)`` with ``state`` first laid out as ``shardings`` (a no-op for arrays
    already laid out so): a state restored from a checkpoint (host arrays on the default
    device) then runs the chunk compiled for the sharded state instead of compiling it again
    for its own layout. ``lower`` is ``jitted.lower``."""

    def __init__(self, jitted, shardings):
        self.jitted, self.shardings, self.lower = jitted, shardings, jitted.lower

    def __call__(self, state):
        return self.jitted(jax.device_put(state, self.shardings))


def shard_seeds(fn, mesh: Mesh):
    """``fn(step, seeds) -> (seeds, per_seed_metrics)`` run under `jax.shard_map`: ``step``
    replicated, ``seeds`` and both outputs split along their leading axis over `MESH_AXIS`.
    ``fn`` sees the seeds of one device (leading axis S / d); S must be a multiple of d
    (`check_divides`, called by the trainer when it traces)."""
    # check_vma=False: the library's loops start from constants that the seed data then makes
    # device-varying (while_loop carries), which the varying-type check rejects; every output
    # is per seed (split), so there is no replication to check
    return jax.shard_map(fn, mesh=mesh, in_specs=(P(), P(MESH_AXIS)),
                         out_specs=(P(MESH_AXIS), P(MESH_AXIS)), check_vma=False)
