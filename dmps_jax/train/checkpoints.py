"""Checkpoints of a run folder: the train state to and from host arrays, orbax's manager, the
CRC-32 of every saved array, restore with verification, and the walk back to the newest intact
checkpoint (damaged ones moved aside). Reasoning: ``docs/fault_tolerance.md``, "Checkpoint
verification".
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
import shutil
import sys
import zlib
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.train import results as R
from dmps_jax.train.loop import seed_keys
from dmps_jax.train.run_folder import CHECKPOINT_DIR, DAMAGED_DIR, CheckpointError

def is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def key_data_shape(x):
    return jax.eval_shape(jax.random.key_data, x)


def state_to_host(state):
    """A host copy of ``state`` (numpy arrays, typed PRNG keys as their key data). A real copy:
    the device buffers may be donated to the next chunk while orbax writes in the background.
    Abstract leaves (``jax.ShapeDtypeStruct``) become zero arrays of their shape (a restore
    template that costs no compilation)."""
    def leaf(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            if is_key(x):
                x = key_data_shape(x)
            return np.zeros(x.shape, x.dtype)
        if is_key(x):
            x = jax.random.key_data(x)
        return np.array(x, copy=True)
    return jax.tree_util.tree_map(leaf, state)


def state_from_host(host, template):
    """Device arrays with ``template``'s dtypes (and key types) from a restored host tree;
    ``template`` may be concrete or abstract (``jax.eval_shape(trainer.init, keys)``)."""
    def leaf(h, t):
        if is_key(t):
            impl = (jax.random.key_impl(t) if isinstance(t, jax.Array)
                    else t.dtype._impl)  # abstract: the dtype carries the impl
            return jax.random.wrap_key_data(jnp.asarray(h), impl=impl)
        return jnp.asarray(h, dtype=getattr(t, "dtype", None))
    return jax.tree_util.tree_map(leaf, host, template)


def abstract_state(trainer, seeds: Sequence[int]):
    """The ``TrainState`` shapes and dtypes, traced but not compiled or run."""
    return jax.eval_shape(trainer.init, seed_keys(seeds))


def manager(run_dir: Path, keep: int | None = 3, read_only: bool = False):
    import orbax.checkpoint as ocp
    # read_only=True makes orbax log warnings on every open; a manager that never saves and has
    # max_to_keep=None deletes nothing, which is all a reader needs
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if read_only else keep, create=not read_only,
        enable_async_checkpointing=True)
    return ocp.CheckpointManager((run_dir / CHECKPOINT_DIR).resolve(), options=options)


def checkpoint_steps(run_dir: str | os.PathLike) -> list[int]:
    """The steps that have a (complete) checkpoint in ``run_dir``."""
    path = Path(run_dir) / CHECKPOINT_DIR
    if not path.exists():
        return []
    mgr = manager(Path(run_dir), keep=None, read_only=True)
    try:
        return sorted(mgr.all_steps())
    finally:
        mgr.close()


def cause(e: BaseException) -> str:
    """One line for the innermost cause of ``e``: the OS error first where there is one
    (tensorstore reports it as ``os_error_code``), its spec dump cut off."""
    while (e.__cause__ or e.__context__) is not None:
        e = e.__cause__ or e.__context__
    if isinstance(e, OSError) and e.errno:
        return f"{e.strerror} (errno {e.errno})"
    text = str(e)
    code = re.search(r"os_error_code='(\d+)'", text)
    lines = text.split(" [tensorstore_spec=")[0].splitlines()
    text = lines[0] if lines else ""
    if len(text) > 200:
        text = text[:200] + "..."
    if code:
        errno = int(code.group(1))
        return f"{os.strerror(errno)} (errno {errno}): {text}"
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


class _DropOrbaxLogs(logging.Filter):
    """Orbax logs every failed save or restore as a full traceback through absl; the runner
    reports those failures itself, in one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "orbax" not in Path(record.pathname).parts


@contextlib.contextmanager
def quiet_orbax():
    logger, flt = logging.getLogger("absl"), _DropOrbaxLogs()
    logger.addFilter(flt)
    try:
        yield
    finally:
        logger.removeFilter(flt)


def array_checksums(host) -> dict[str, str]:
    """``{tree path: "<dtype><shape>:<crc32>"}`` of every leaf of a host tree. CRC-32 catches
    every burst of damage up to 32 bits and any other accidental change but for 1 in 2^32, and
    runs at memory speed (a paper-profile state of 5 seeds is 0.4-0.8 GB)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(host)[0]:
        a = np.ascontiguousarray(leaf)
        crc = zlib.crc32(memoryview(a.reshape(-1).view(np.uint8)))
        out[jax.tree_util.keystr(path)] = f"{a.dtype.str}{list(a.shape)}:{crc:08x}"
    return out


#: `SeedState` fields added after runs were checkpointed, None where a run does not use them
_ADDED_SEED_FIELDS = ("monitor",)


def _none_fields(host) -> tuple[str, ...]:
    """The `SeedState` fields of a host `TrainState` that are None (none for another tree)."""
    seeds = getattr(host, "seeds", None)
    if not dataclasses.is_dataclass(seeds):
        return ()
    return tuple(f.name for f in dataclasses.fields(seeds) if getattr(seeds, f.name) is None)


def _stored(host, keep_none=()):
    """The tree orbax writes and reads for a host state: a `TrainState` as ``{"step", "seeds":
    {field: value}}`` without the seed fields that are None, except those in ``keep_none``;
    any other tree as it is. Written without them, so that a field added later (None in the
    runs that do not use it, `_ADDED_SEED_FIELDS`) leaves the tree unchanged; orbax refuses a
    template whose None fields differ from the checkpoint's (`_layouts` reads the older ones)."""
    seeds = getattr(host, "seeds", None)
    if not dataclasses.is_dataclass(seeds):
        return host
    dropped = set(_none_fields(host)) - set(keep_none)
    return {"step": host.step,
            "seeds": {f.name: getattr(seeds, f.name) for f in dataclasses.fields(seeds)
                      if f.name not in dropped}}


def _layouts(host) -> list[tuple[str, ...]]:
    """The ``keep_none`` of each layout a checkpoint may have, newest first: none kept (written
    by this code), every None field but the later ones (before `_ADDED_SEED_FIELDS` existed),
    every None field (written between the field's addition and this layout)."""
    none = _none_fields(host)
    old = tuple(f for f in none if f not in _ADDED_SEED_FIELDS)
    return list(dict.fromkeys([(), old, none]))


def _unstored(tree, template_host):
    """The inverse of `_stored`: ``tree`` in the layout of ``template_host``."""
    if not dataclasses.is_dataclass(getattr(template_host, "seeds", None)):
        return tree
    return template_host.replace(step=tree["step"],
                                 seeds=template_host.seeds.replace(**tree["seeds"]))


def save(mgr, state, meta: dict) -> None:
    """Start an asynchronous save of ``state`` with ``meta`` and the checksums of its arrays."""
    import orbax.checkpoint as ocp
    step = int(meta["step"])
    host = state_to_host(state)
    mgr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(_stored(host)),
        meta=ocp.args.JsonSave(R.to_jsonable(meta)),
        checksum=ocp.args.JsonSave(array_checksums(host))), force=True)


def restore(mgr, step: int, template):
    """``(state, meta)`` of checkpoint ``step``, verified against its checksums;
    `CheckpointError` (one line) if it cannot be read or an array differs."""
    import orbax.checkpoint as ocp
    host = state_to_host(template)
    error = None
    for keep in _layouts(host):
        try:
            restored = mgr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(_stored(host, keep)),
                meta=ocp.args.JsonRestore(), checksum=ocp.args.JsonRestore()))
        except Exception as e:  # orbax and tensorstore raise many types for a damaged file
            error = e
            if "tree structures do not match" in str(e):
                continue        # an older checkpoint's layout: try the next
            break
        error = None
        break
    if error is not None:
        if "tree structures do not match" in str(error):
            raise CheckpointError(
                f"checkpoint {step} holds another state layout than this config's trainer "
                f"(written by another learner, or by the trainer before learners and shields "
                f"were separate parts; such runs load with that version)") from None
        raise CheckpointError(f"checkpoint {step} cannot be read ({cause(error)})") from None
    state = _unstored(restored["state"], host)
    want, got = dict(restored["checksum"] or {}), array_checksums(state)
    bad = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
    if bad:
        raise CheckpointError(f"checkpoint {step} is damaged: {len(bad)} array(s) differ from "
                              f"their saved checksum, the first {bad[0]}")
    return state_from_host(state, template), dict(restored["meta"])


def read_meta(run_dir: Path, step: int) -> dict | None:
    """The metadata item of checkpoint ``step`` alone (None if it cannot be read)."""
    import orbax.checkpoint as ocp
    mgr = manager(run_dir, keep=None, read_only=True)
    try:
        with quiet_orbax():
            meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        return dict(meta) if meta else None
    except Exception:
        return None
    finally:
        with contextlib.suppress(Exception):
            mgr.close()


def restore_newest_intact(run_dir: Path, template, seeds: Sequence[int], quarantine: bool):
    """``(state, step, meta)`` from the newest checkpoint of ``run_dir`` that restores, verifies and
    matches ``seeds``; None if there is no checkpoint. Each damaged one is reported on stderr in
    one line; with ``quarantine`` the damaged ones and every newer step folder are moved to
    ``<run>/checkpoints_damaged/`` (so the resumed run can save those steps again). Raises
    `CheckpointError` when checkpoints exist but none is intact (nothing is moved then)."""
    steps = checkpoint_steps(run_dir)
    if not steps:
        return None
    mgr = manager(run_dir, keep=None, read_only=True)
    found, damaged = None, []
    try:
        for step in reversed(steps):
            try:
                state, meta = restore(mgr, step, template)
                if int(np.asarray(state.step)) != step or meta.get("seeds") != list(seeds):
                    raise CheckpointError(
                        f"checkpoint {step} is inconsistent (state step "
                        f"{int(np.asarray(state.step))}, seeds {meta.get('seeds')})")
            except CheckpointError as e:
                damaged.append(step)
                print(f"warning: {run_dir}: {e}", file=sys.stderr)
                continue
            found = (state, step, meta)
            break
    finally:
        mgr.close()
    if found is None:
        raise CheckpointError(f"{run_dir} has no checkpoint this trainer can restore (steps "
                              f"{', '.join(map(str, damaged))}; see the warnings above)")
    if quarantine:
        ck_dir = run_dir / CHECKPOINT_DIR
        for d in sorted(ck_dir.iterdir()):
            if d.name.isdigit() and int(d.name) > found[1]:
                dest = run_dir / DAMAGED_DIR / d.name
                n = 1
                while dest.exists():
                    dest, n = run_dir / DAMAGED_DIR / f"{d.name}-{n}", n + 1
                dest.parent.mkdir(exist_ok=True)
                shutil.move(str(d), str(dest))
                print(f"warning: {run_dir}: moved {d.relative_to(run_dir)} to "
                      f"{dest.relative_to(run_dir)}", file=sys.stderr)
    return found


# ------------------------------------------------------------------------------------------
# one writer per folder, signals, failed writes
# ------------------------------------------------------------------------------------------
