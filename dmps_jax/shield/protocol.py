"""The shield protocol the trainer and evaluation call: one signature for none / mps / dmps.

``shield(env, params, state, proposed, actor_fn, critic_fn, key, axis_name=None)
-> (action, ShieldInfo)`` for one decision (``state`` of one env; vmap it for a batch):

- `NoShield` ("none"): the proposal sanitised (non-finite components -> 0, clipped to [-1, 1]);
  never a trigger; ``reason`` is ``UNCHECKED`` (-1: nothing was checked), or ``INVALID_ACTION``
  for a non-finite proposal; ``fallback_certified`` True (there is no fallback to certify);
- `MPSShield` ("mps"): `dmps_jax.shield.mps.mps_shield` (``actor_fn`` / ``critic_fn`` / ``key``
  unused);
- `DMPSShield` ("dmps", with its ``planner``): `dmps_jax.shield.dmps.dmps_shield`, the planner
  scoring look-aheads with ``critic_fn`` and rolling out ``actor_fn``; ``axis_name`` names the
  enclosing vmap axes its planner gate psums over.

Every shield returns the full `ShieldInfo`; ``ShieldInfo.plan`` is a `PlanInfo` for DMPS and
None otherwise (``plans`` tells which, statically). ``actor_fn(obs) -> action`` and
``critic_fn(obs, action) -> scalar`` are ``jax.tree_util.Partial`` pytrees (`Learner.actor_fn`,
`Learner.critic_fn`).

Adding a shield: a class here with ``name`` and ``__call__``, and one line in ``SHIELDS``.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax.numpy as jnp

from dmps_jax.envs.base import sanitize_action
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.mps import mps_shield
from dmps_jax.shield.recoverable import INVALID_ACTION, REASONS
from dmps_jax.shield.types import ShieldInfo

#: ``ShieldInfo.reason`` of a proposal no shield checked (the ``none`` shield)
UNCHECKED = -1
#: number of reason codes a shield can report besides ``UNCHECKED`` (0 .. NUM_REASONS - 1)
NUM_REASONS = len(REASONS)


@dataclasses.dataclass(frozen=True)
class NoShield:
    name: ClassVar[str] = "none"
    plans: ClassVar[bool] = False

    def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None, key=None,
                 axis_name=None):
        finite = jnp.all(jnp.isfinite(jnp.asarray(proposed, jnp.float32)))
        info = ShieldInfo(triggered=jnp.zeros((), bool),
                          reason=jnp.where(finite, UNCHECKED, INVALID_ACTION).astype(jnp.int32),
                          backup_steps=jnp.int32(0), fallback_certified=jnp.ones((), bool))
        return sanitize_action(proposed), info


@dataclasses.dataclass(frozen=True)
class MPSShield:
    name: ClassVar[str] = "mps"
    plans: ClassVar[bool] = False

    def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None, key=None,
                 axis_name=None):
        return mps_shield(env, params, state, proposed)


@dataclasses.dataclass(frozen=True)
class DMPSShield:
    planner: Any
    name: ClassVar[str] = "dmps"
    plans: ClassVar[bool] = True

    def __call__(self, env, params, state, proposed, actor_fn, critic_fn, key, axis_name=None):
        if critic_fn is None or actor_fn is None:
            raise ValueError("the dmps shield needs actor_fn and critic_fn (the planner's "
                             "rollout policy and the critic it bootstraps with)")
        return dmps_shield(env, params, state, proposed, critic_fn, actor_fn, key,
                           planner=self.planner, axis_name=axis_name)


SHIELDS = {"none": NoShield, "mps": MPSShield, "dmps": DMPSShield}


def make_shield(name: str, planner=None):
    """The shield called ``name``; ``planner`` is required for (and only used by) ``dmps``
    (default: a `ShootingPlanner` with its defaults)."""
    if name not in SHIELDS:
        raise ValueError(f"shield must be one of {', '.join(SHIELDS)}, got {name!r}")
    if name == "dmps":
        if planner is None:
            from dmps_jax.shield.planners.shooting import ShootingPlanner
            planner = ShootingPlanner()
        return DMPSShield(planner)
    return SHIELDS[name]()
