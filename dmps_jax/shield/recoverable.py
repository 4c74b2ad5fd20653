"""The recoverability (invariant-set) check: does the backup policy bring a state to rest safely?

`certify_state(env, params, s)` runs the env's backup policy from ``s`` for at most
``env.backup_horizon`` steps (a fixed bound, never an unbounded loop), using the env's own
deterministic ``dynamics`` as the model (hazards move exactly as in the real env; the step counter
and ``done`` are ignored). It returns a `Recoverability` record:

========================  ==========================================================
``reason``                meaning
========================  ==========================================================
``CERTIFIED`` (0)         ``s`` is safe and the backup reached ``env.is_stable`` safely
``UNSAFE_NEXT`` (1)       ``s`` itself is unsafe (or non-finite)
``UNSAFE_BACKUP`` (2)     a state visited by the backup is unsafe
``HORIZON_EXHAUSTED`` (3) the backup was still not stable after ``horizon`` steps
``INVALID_ACTION`` (4)    (shields only) the proposed action had a non-finite component
========================  ==========================================================

``backup_steps`` counts the backup steps taken (0 when ``s`` is already stable).

`check_recoverable(env, params, state, action)` certifies the successor ``dynamics(state,
action)``: this is the shields' test of a proposed action. Both are pure, jittable and vmap over
states and actions (``jax.vmap(check_recoverable, in_axes=(None, None, 0, 0))``); under ``vmap``
the loop runs until the slowest element is done, never more than ``horizon`` iterations.

``continuous=True`` (both functions; a static Python bool, default False) certifies in
continuous time: every transition, the proposal's and each backup step, must pass
`SafeEnv.is_safe_between` (the whole motion between its two samples provably safe), and the
stable set's one-step look-ahead is judged the same way, so the stable set stays closed under the
backup between samples too (``docs/continuous_time.md``).

Why this is sound: a state is certified only if the backup from it reaches a stable state with
every visited state safe; the stable set is closed under the backup (`SafeEnv.is_stable`), so the
backup successor of a certified state is certified again, and a certified fallback always exists.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import EnvParams, SafeEnv
from dmps_jax.envs.robust import disturbance_box
from dmps_jax.shield.robust import check_recoverable_robust
# the reason codes and the check's result live in `dmps_jax.shield.types` (the robust check
# returns them too); re-exported here, where the module docstring documents them
from dmps_jax.shield.types import (  # noqa: F401
    CERTIFIED, HORIZON_EXHAUSTED, INVALID_ACTION, REASONS, TRIGGER_REASONS, UNSAFE_BACKUP,
    UNSAFE_NEXT, Recoverability,
)

_RUNNING = -1


def certify_state(env: SafeEnv, params: EnvParams, state: Any,
                  horizon: int | None = None, continuous: bool = False) -> Recoverability:
    """Certify ``state``: safe now, and the backup policy reaches ``env.is_stable`` within
    ``horizon`` steps (default ``env.backup_horizon``) without visiting an unsafe state.

    ``continuous`` (a static Python bool): every backup step must also be safe between its two
    samples (`SafeEnv.is_safe_between`, reason ``UNSAFE_BACKUP`` otherwise) and the stable set's
    look-ahead is judged the same way (``is_stable(..., continuous=True)``). False (the default)
    is the paper's sample-time check, unchanged."""
    horizon, continuous, stable = _setup(env, params, horizon, continuous)
    status = jnp.where(
        ~env.is_safe(state, params), UNSAFE_NEXT,
        jnp.where(stable(state), CERTIFIED, _RUNNING)).astype(jnp.int32)

    def cond(carry):
        i, _, status = carry
        return (status == _RUNNING) & (i < horizon)

    def body(carry):
        i, s_old, _ = carry
        s = env.dynamics(s_old, env.backup_action(s_old, params), params)
        safe = env.is_safe_between(s_old, s, params) if continuous else env.is_safe(s, params)
        status = jnp.where(
            ~safe, UNSAFE_BACKUP,
            jnp.where(stable(s), CERTIFIED, _RUNNING)).astype(jnp.int32)
        return i + 1, s, status

    steps, _, status = jax.lax.while_loop(cond, body, (jnp.int32(0), state, status))
    status = jnp.where(status == _RUNNING, HORIZON_EXHAUSTED, status).astype(jnp.int32)
    return Recoverability(certified=status == CERTIFIED, reason=status, backup_steps=steps)


#: backup steps per chunk of `record_certify_state`'s roll-out
RECORD_CHUNK = 16


def _chunking(horizon: int) -> tuple[int, int]:
    """``(steps per chunk, chunks)`` of a recorded roll-out of ``horizon`` backup steps."""
    k = max(1, min(RECORD_CHUNK, horizon))
    return k, -(-horizon // k)


def recorded_length(horizon: int) -> int:
    """The length of `record_certify_state`'s stacked roll-out: whole chunks, plus the start."""
    k, chunks = _chunking(horizon)
    return chunks * k + 1


def record_certify_state(env: SafeEnv, params: EnvParams, state: Any,
                         horizon: int | None = None, continuous: bool = False):
    """`certify_state`, and the roll-out it judged: ``(Recoverability, states)`` with
    ``states`` the state pytree stacked over ``horizon + 1`` rounded up to a whole chunk
    (``states[0]`` is ``state``, ``states[k]`` its k-th backup successor; those after
    ``backup_steps`` mean nothing). The verdict is computed from exactly these states, so a
    shield that keeps them (`dmps_jax.shield.certificate.Certificate`) can commit them later
    without recomputing them.

    The roll-out runs in chunks of `RECORD_CHUNK` steps (a ``scan`` each, writing its states in
    place) inside a ``while_loop`` that stops after the chunk with the first unsafe or stable
    state: under ``vmap`` a ``while_loop`` selects its whole carry on every iteration, so one
    iteration per backup step would copy the stacked roll-out once per step."""
    horizon, continuous, stable = _setup(env, params, horizon, continuous)
    k, chunks = _chunking(horizon)

    def chunk(s_old, _):
        s = env.dynamics(s_old, env.backup_action(s_old, params), params)
        safe = env.is_safe_between(s_old, s, params) if continuous else env.is_safe(s, params)
        return s, (s, safe, stable(s))

    def cond(carry):
        c, _, found, _, _, _ = carry
        return ~found & (c < chunks)

    def body(carry):
        c, s, _, first, safe_first, states = carry
        s, (traj, safe, stab) = jax.lax.scan(chunk, s, None, length=k)
        index = c * k + jnp.arange(k)                  # backup step index + 1 ... - 1
        event = (~safe | stab) & (index < horizon)
        found = jnp.any(event)
        at = jnp.argmax(event)
        states = jax.tree_util.tree_map(
            lambda xs, t: jax.lax.dynamic_update_slice_in_dim(xs, t, c * k + 1, 0),
            states, traj)
        return c + 1, s, found, c * k + at, safe[at], states

    states = jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(x, (recorded_length(horizon),) + jnp.shape(x)), state)
    init = (jnp.int32(0), state, jnp.zeros((), bool), jnp.int32(0), jnp.ones((), bool),
            states)
    _, _, found, first, safe_first, states = jax.lax.while_loop(cond, body, init)
    safe0, stable0 = env.is_safe(state, params), stable(state)
    status = jnp.where(
        ~safe0, UNSAFE_NEXT, jnp.where(
            stable0, CERTIFIED, jnp.where(
                found, jnp.where(safe_first, CERTIFIED, UNSAFE_BACKUP),
                HORIZON_EXHAUSTED))).astype(jnp.int32)
    steps = jnp.where(~safe0 | stable0, 0,
                      jnp.where(found, first + 1, horizon)).astype(jnp.int32)
    return Recoverability(certified=status == CERTIFIED, reason=status,
                          backup_steps=steps), states


def _setup(env, params, horizon, continuous):
    horizon = env.backup_horizon if horizon is None else int(horizon)
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    continuous = bool(continuous)

    def stable(s):
        return env.is_stable(s, params, continuous=True) if continuous else env.is_stable(s, params)

    return horizon, continuous, stable


def check_successor(env: SafeEnv, params: EnvParams, state: Any, action: jax.Array,
                    horizon: int | None = None, continuous: bool = False,
                    record: bool = False):
    """The deterministic model's check of ``action`` from ``state``: ``(Recoverability,
    next_state, states)``, with ``next_state = dynamics(state, action)`` the successor judged
    and ``states`` its roll-out (`record_certify_state`; None unless ``record``)."""
    nxt = env.dynamics(state, action, params)
    rec, states = (record_certify_state(env, params, nxt, horizon, continuous) if record
                   else (certify_state(env, params, nxt, horizon, continuous), None))
    if not continuous:
        return rec, nxt, states
    step_ok = env.is_safe_between(state, nxt, params)
    reason = jnp.where(step_ok, rec.reason, UNSAFE_NEXT).astype(jnp.int32)
    return Recoverability(
        certified=step_ok & rec.certified, reason=reason,
        backup_steps=jnp.where(step_ok, rec.backup_steps, 0).astype(jnp.int32)), nxt, states


def check_recoverable(env: SafeEnv, params: EnvParams, state: Any, action: jax.Array,
                      horizon: int | None = None, continuous: bool = False,
                      disturbance=None) -> Recoverability:
    """Certify the successor of ``state`` under ``action`` (an in-range, finite action; the
    shields validate and clip proposals before calling this). ``continuous`` (static): the
    step from ``state`` to the successor must be safe between the samples too (reason
    ``UNSAFE_NEXT`` otherwise, ``backup_steps`` 0), and the successor is certified in
    continuous time (`certify_state`).

    ``disturbance``: None (the default, the paper's deterministic model, unchanged) or the half
    widths ``W`` of an additive disturbance box (a scalar or ``(env.disturbance_dim,)``, may be
    traced): certify the successor for every disturbance sequence in ``W``
    (`dmps_jax.shield.robust`, ``docs/robust.md``). Not combined with ``continuous``
    (``ValueError``); ``NotImplementedError`` for an env without robust certification."""
    if disturbance is not None:
        if continuous:
            raise ValueError("robust (disturbance) certification is sample-time only: "
                             "continuous=True cannot be combined with a disturbance")
        W = disturbance_box(env, disturbance, params)
        return check_recoverable_robust(env, params, state, action, W, horizon)
    return check_successor(env, params, state, action, horizon, continuous)[0]


def check_fallback(env: SafeEnv, params: EnvParams, state: Any,
                   horizon: int | None = None, continuous: bool = False,
                   disturbance=None) -> Recoverability:
    """Certify the successor of ``state`` under the backup action afresh (``continuous`` and
    ``disturbance`` as in `check_recoverable`). The shields' fallback follows a carried
    certificate where one covers ``state`` and runs this check otherwise
    (`dmps_jax.shield.certificate.fallback`)."""
    return check_recoverable(env, params, state, env.backup_action(state, params), horizon,
                             continuous, disturbance)


def validate_concrete_params(env: SafeEnv, params: Any) -> None:
    """`SafeEnv.validate_params` when ``params`` is a concrete `EnvParams` (a Python or
    closed-over value, checked once at trace time); traced params are left to the caller, who
    validates them before ``jit`` (the trainer and the wrappers do) and to the shields'
    ``fallback_certified`` report."""
    if not isinstance(params, EnvParams):
        return
    leaves = jax.tree_util.tree_leaves(params)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    env.validate_params(params)
