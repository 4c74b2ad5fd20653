"""The MPS shield: execute the proposal if it is recoverable, else the backup action.

``mps_shield(env, params, state, proposed) -> (action, ShieldInfo)`` is pure and jittable, and
vmaps over states and proposals (``jax.vmap(mps_shield, in_axes=(None, None, 0, 0))``); ``env`` is
static. A proposal with a non-finite component is invalid (``reason = INVALID_ACTION``, a trigger;
`dmps_jax.envs.base.validate_action`); finite proposals are clipped to [-1, 1] and the clipped
action is the one checked and executed.
The fallback, ``env.backup_action(state)``, is certified whenever ``state`` was reached through the
shield (the stable set is closed under the backup), which makes the shielded rollout safe forever;
``ShieldInfo.fallback_certified`` reports it on every step (one more recoverability check), so a
start state that is not certified, or parameters outside the tested range, do not go unnoticed.
Concrete out-of-range params are refused at trace time (`SafeEnv.validate_params`).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import EnvParams, SafeEnv, validate_action
from dmps_jax.rounding import warn_if_contracting
from dmps_jax.shield.recoverable import (
    INVALID_ACTION, check_fallback, check_recoverable, validate_concrete_params,
)
from dmps_jax.shield.types import ShieldInfo


def mps_shield(env: SafeEnv, params: EnvParams, state: Any, proposed: jax.Array,
               horizon: int | None = None,
               continuous: bool = False, disturbance=None) -> tuple[jax.Array, ShieldInfo]:
    """One MPS-shielded decision (see the module docstring); ``horizon`` overrides
    ``env.backup_horizon`` for the recoverability check. ``continuous`` (a static Python bool):
    certify in continuous time (`check_recoverable`): the proposal's step, every backup step
    and the fallback's are safe along the whole motion between samples, not only at them.
    ``disturbance``: None (the deterministic model) or the half widths ``W`` of an additive
    disturbance box (may be traced): the proposal and the fallback are certified for every
    disturbance sequence in ``W`` (`check_recoverable`, ``docs/robust.md``)."""
    validate_concrete_params(env, params)
    warn_if_contracting(stacklevel=3)
    action, valid = validate_action(env, proposed)
    check = check_recoverable(env, params, state, action, horizon, continuous, disturbance)
    accept = valid & check.certified
    executed = jnp.where(accept, action, env.backup_action(state, params))
    info = ShieldInfo(
        triggered=~accept,
        reason=jnp.where(valid, check.reason, INVALID_ACTION).astype(jnp.int32),
        backup_steps=check.backup_steps,
        fallback_certified=check_fallback(env, params, state, horizon, continuous,
                                          disturbance).certified,
    )
    return executed, info
