"""Shields: the recoverability check, MPS and DMPS."""
from dmps_jax.shield.dmps import dmps_shield, dmps_shield_batch
from dmps_jax.shield.mps import mps_shield
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.recoverable import (
    CERTIFIED, HORIZON_EXHAUSTED, INVALID_ACTION, REASONS, UNSAFE_BACKUP, UNSAFE_NEXT,
    Recoverability, certify_state, check_recoverable,
)
from dmps_jax.shield.types import ShieldInfo

__all__ = [
    "CERTIFIED", "HORIZON_EXHAUSTED", "INVALID_ACTION", "REASONS", "UNSAFE_BACKUP",
    "UNSAFE_NEXT", "Recoverability", "ShieldInfo", "certify_state", "check_recoverable",
    "mps_shield",
    "ShootingPlanner", "dmps_shield", "dmps_shield_batch",
]
