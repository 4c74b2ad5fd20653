"""The MPS shield: execute the proposal if it is recoverable, else the backup action.

``mps_shield(env, params, state, proposed) -> (action, ShieldInfo)`` is pure and jittable, and
vmaps over states and proposals (``jax.vmap(mps_shield, in_axes=(None, None, 0, 0))``); ``env`` is
static. A proposal with a non-finite component is invalid (``reason = INVALID_ACTION``, a trigger;
`dmps_jax.envs.base.validate_action`); finite proposals are clipped to [-1, 1] and the clipped
action is the one checked and executed.
The shield returns the successor it certified (``info.next_state``) and its certified backup
roll-out (``info.certificate``): commit that state (`SafeEnv.commit`) rather than stepping the
model again, and pass the certificate to the next call, so that the executed trajectory is the
certified one bit for bit however each part was compiled (`dmps_jax.shield.certificate`). The
fallback, the backup action, then commits the next state of that roll-out: it is certified
whenever ``state`` was reached through the shield, which makes the shielded rollout safe
forever; ``ShieldInfo.fallback_certified`` reports it on every step, so a start state that is
not certified, or parameters outside the tested range, do not go unnoticed.
Concrete out-of-range params are refused at trace time (`SafeEnv.validate_params`).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import EnvParams, SafeEnv, tree_select, validate_action
from dmps_jax.shield.certificate import Certificate
from dmps_jax.shield.certification import Certification, certification_of
from dmps_jax.shield.recoverable import INVALID_ACTION, validate_concrete_params
from dmps_jax.shield.types import ShieldInfo


def mps_shield(env: SafeEnv, params: EnvParams, state: Any, proposed: jax.Array,
               horizon: int | None = None,
               continuous: bool = False, disturbance=None,
               certificate: Certificate | None = None) -> tuple[jax.Array, ShieldInfo]:
    """One MPS-shielded decision (see the module docstring); ``horizon`` overrides
    ``env.backup_horizon`` for the recoverability check. ``continuous`` (a static Python bool):
    certify in continuous time (`check_recoverable`): the proposal's step, every backup step
    and the fallback's are safe along the whole motion between samples, not only at them.
    ``disturbance``: None (the deterministic model) or the half widths ``W`` of an additive
    disturbance box (may be traced): the proposal and the fallback are certified for every
    disturbance sequence in ``W`` (`check_recoverable`, ``docs/robust.md``).
    ``certificate``: the previous call's ``info.certificate`` (None: none); the fallback then
    follows that certified roll-out (`dmps_jax.shield.certificate`). Commit
    ``info.next_state``, the successor certified for the returned action (`SafeEnv.commit`)."""
    return mps_decision(env, params, state, proposed, certification_of(continuous, disturbance),
                        horizon, certificate)


def mps_decision(env: SafeEnv, params: EnvParams, state: Any, proposed: jax.Array,
                 how: Certification, horizon: int | None = None,
                 certificate: Certificate | None = None) -> tuple[jax.Array, ShieldInfo]:
    """`mps_shield` with its certification given as the object ``how``
    (`dmps_jax.shield.certification`; a protocol shield passes its own)."""
    validate_concrete_params(env, params)
    action, valid = validate_action(env, proposed)
    check, nxt, cert = how.successor(env, params, state, action, horizon)
    back = how.fallback(env, params, state, certificate, horizon)
    accept = valid & check.certified
    info = ShieldInfo(
        triggered=~accept,
        reason=jnp.where(valid, check.reason, INVALID_ACTION).astype(jnp.int32),
        backup_steps=check.backup_steps,
        fallback_certified=back.certified,
        fallback_time_limited=back.time_limited,
        next_state=tree_select(accept, nxt, back.next_state),
        certificate=tree_select(accept, cert, back.certificate),
    )
    return jnp.where(accept, action, back.action), info
