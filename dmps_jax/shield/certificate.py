"""Certify then commit: the shields hand back the successor they certified, with its certificate.

A shield's check computes a successor ``dynamics(s, a)`` and the backup's roll-out from it. If
the env then computed ``dynamics(s, a)`` again, in another compiled function, the two could
differ in the last bit (XLA folds constants and fuses multiply-adds differently per
compilation), and a certificate with less margin than one rounding would not hold for the
executed state. So nothing is computed twice: the shields return the successor their check
certified (`ShieldInfo.next_state`) and its `Certificate`, and the env commits exactly that
state (`SafeEnv.commit`: reward, time limit and auto-reset, no second ``dynamics``).

A `Certificate` is the backup's roll-out as the check computed it: ``states[pos]`` is the
certified state, ``states[pos + k]`` its k-th backup successor, ``states[end]`` the stable state
the roll-out reached, every one of them checked safe. When the shield falls back from a state
its certificate covers, it commits ``states[pos + 1]``, the next state of that roll-out, not a
backup step recomputed in this compilation, so the backup's later steps are the certified ones
too (`dmps_jax.shield.certification.SampleTime.fallback`). Only at the roll-out's end, a state
that passed `SafeEnv.is_stable`, is a backup step computed anew; the stable set's design (a
resting agent that the brake leaves where it is, clear of every hazard by more than the border
margins; ``docs/safety.md``) keeps it stable under any rounding, and the fresh step is certified
before it is committed.

The certificate says which state it covers by holding it: a call whose ``state`` is not
bit-for-bit ``states[pos]`` (a new episode, a state from elsewhere) ignores it and certifies
its fallback afresh (the check's successor is the one committed; it carries a certificate only
where it is stable itself, so a fallback chain without one is checked afresh at every step
until a certified proposal or plan gives it a roll-out again). So callers only thread
``info.certificate`` from one call to the next; nothing needs resetting. Robust
certification (``disturbance=W``) carries no roll-out (the executed state is disturbed, so no
single trajectory is the executed one): there the fallback is certified afresh on every step,
by box enclosures whose padding covers every rounding of one step (``docs/robust.md``).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.envs.base import EnvParams, SafeEnv
from dmps_jax.shield.recoverable import Recoverability, record_certify_state, recorded_length


@struct.dataclass
class Certificate:
    """A certified backup roll-out (see the module docstring). ``states``: the env's state
    pytree with a leading axis of ``horizon + 1`` rounded up to whole chunks of
    `record_certify_state`; ``pos`` / ``end`` (int32): the index of the
    state it certifies and of the stable state the roll-out reached; ``valid`` (bool): the
    roll-out is certified (False for a placeholder or a rejected check)."""

    states: Any
    pos: jax.Array
    end: jax.Array
    valid: jax.Array


def _horizon(env: SafeEnv, horizon: int | None) -> int:
    return env.backup_horizon if horizon is None else int(horizon)


def empty_certificate(env: SafeEnv, state: Any, horizon: int | None = None) -> Certificate:
    """An invalid certificate with the shapes of ``state``'s (a placeholder; covers nothing)."""
    h = _horizon(env, horizon)
    states = jax.tree_util.tree_map(
        lambda x: jnp.zeros((recorded_length(h),) + jnp.shape(x), jnp.asarray(x).dtype), state)
    return Certificate(states=states, pos=jnp.int32(0), end=jnp.int32(0),
                       valid=jnp.zeros((), bool))


def stable_certificate(env: SafeEnv, state: Any, stable: jax.Array,
                       horizon: int | None = None) -> Certificate:
    """The certificate of a ``state`` that is itself stable (``stable``: it passed the check
    with 0 backup steps): a roll-out of length 0, valid where ``stable``."""
    h = _horizon(env, horizon)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (recorded_length(h),) + jnp.shape(x)),
                                    state)
    return Certificate(states=states, pos=jnp.int32(0), end=jnp.int32(0),
                       valid=jnp.asarray(stable, bool))


def certificate_of(env: SafeEnv, params: EnvParams, state: Any, horizon: int | None = None,
                   continuous: bool = False) -> tuple[Recoverability, Certificate]:
    """Certify ``state`` itself (`certify_state`) and keep the roll-out: e.g. an episode's
    first state, so the shield's first fallback follows a certified roll-out too."""
    rec, states = record_certify_state(env, params, state, _horizon(env, horizon), continuous)
    return rec, Certificate(states=states, pos=jnp.int32(0), end=rec.backup_steps,
                            valid=rec.certified)


def covers(cert: Certificate, state: Any) -> jax.Array:
    """True iff ``cert`` is valid, certifies exactly ``state`` (bit for bit) and its roll-out
    has a next state (``pos < end``)."""
    held = jax.tree_util.tree_map(lambda xs: xs[cert.pos], cert.states)
    same = jax.tree_util.tree_map(
        lambda a, b: jnp.all(jax.lax.bitcast_convert_type(a, _bits(a)) ==
                             jax.lax.bitcast_convert_type(b, _bits(b)))
        if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else jnp.all(a == b),
        held, state)
    leaves = jax.tree_util.tree_leaves(same)
    equal = jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)
    return cert.valid & (cert.pos < cert.end) & equal


def _bits(x) -> Any:
    """The unsigned integer type of ``x``'s float width (NaN payloads and -0.0 compared too)."""
    return {2: jnp.uint16, 4: jnp.uint32, 8: jnp.uint64}[jnp.asarray(x).dtype.itemsize]


@struct.dataclass
class Fallback:
    """The shield's fallback from one state: the backup ``action``, the ``next_state`` to commit
    and its ``certificate``, and whether that successor is ``certified``; ``time_limited``
    (robust checks only, else None): certified only until the episode's time limit
    (`dmps_jax.shield.recoverable.Recoverability.time_limited`)."""

    action: jax.Array
    next_state: Any
    certificate: Certificate
    certified: jax.Array
    time_limited: Any = None
