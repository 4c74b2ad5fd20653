"""Small types every shield shares."""
from __future__ import annotations

from typing import Any

import jax
from flax import struct

#: the recoverability check's reason codes (`dmps_jax.shield.recoverable`)
CERTIFIED = 0
UNSAFE_NEXT = 1
UNSAFE_BACKUP = 2
HORIZON_EXHAUSTED = 3
INVALID_ACTION = 4
REASONS = ("certified", "unsafe_next", "unsafe_backup", "horizon_exhausted", "invalid_action")
#: the codes of a proposal the shield replaced (every code but `CERTIFIED`), in code order
TRIGGER_REASONS = (UNSAFE_NEXT, UNSAFE_BACKUP, HORIZON_EXHAUSTED, INVALID_ACTION)


@struct.dataclass
class Recoverability:
    """Result of a recoverability check (scalars, or arrays of a vmapped batch)."""

    certified: jax.Array      # bool
    reason: jax.Array         # int32, one of the codes above
    backup_steps: jax.Array   # int32, backup steps taken
    #: robust checks only (`dmps_jax.shield.robust.certify_box`; None otherwise): certified,
    #: and only until the episode's time limit (the stable box reached is robustly invariant
    #: only because the episode ends; ``docs/robust.md``)
    time_limited: Any = None


@struct.dataclass
class ShieldInfo:
    """What a shield did on one step (scalars, or arrays for a batch).

    ``triggered``: the proposal was rejected (non-finite, or not certified) and a fallback ran.
    ``reason``: the proposal's check result, a code of `dmps_jax.shield.recoverable` (0 certified,
    1 unsafe next state, 2 unsafe during backup, 3 horizon exhausted, 4 invalid action).
    ``backup_steps``: backup steps the proposal's check took.
    ``fallback_certified``: the backup action from the current state is certified (its
    successor passes the recoverability check). Always True on a state reached through a shield
    with parameters in the tested range (`SafeEnv.validate_params`); False means the shield's
    own fallback carries no guarantee here (a start state that is not certified, or parameters
    outside the tested range), and the trainer and wrappers count it.
    ``plan``: the planner's diagnostics (a `PlanInfo`) for DMPS; ``None`` for MPS.
    ``plan_rejected``: DMPS only: the planner returned a first action it had certified, the
    shield's own check of that action (`dmps_jax.shield.dmps.recheck_plan`) rejected it, and
    the backup action ran instead; ``None`` for the other shields.
    ``next_state``: the successor the shield certified for the executed action, the state to
    commit (`SafeEnv.commit`); ``certificate``: its certified backup roll-out
    (`dmps_jax.shield.certificate.Certificate`), to pass to the shield's next call. ``None``
    only where a shield computes no successor.
    ``no_slot``: DMPS with planner slots only (`dmps_jax.shield.protocol.DMPSShield`): the
    proposal was rejected but no planner slot was free, so the certified backup action ran
    (as MPS would); ``None`` otherwise.
    ``fallback_time_limited``: robust shields only (``disturbance=W``; ``None`` otherwise): the
    fallback is certified only until the episode's time limit (its robust stable set is
    invariant because the episode ends, not for ever), reported on every such step, before the
    limit (``docs/robust.md``).
    """

    triggered: jax.Array
    reason: jax.Array
    backup_steps: jax.Array
    fallback_certified: jax.Array
    plan: object = None
    no_slot: object = None
    plan_rejected: object = None
    next_state: object = None
    certificate: object = None
    fallback_time_limited: object = None
