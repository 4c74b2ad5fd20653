"""Robust recoverability under a bounded additive disturbance: interval reachability of the backup.

`certify_box(env, params, lo, hi, W)` certifies every state of the box ``[lo, hi]`` (two states
of the env's pytree type, equal but for the agent's vector, `RobustEnv.agent_vector`) against every
disturbance sequence in the box ``W`` (half widths, a traced float32 array): the box is safe
(`RobustEnv.box_is_safe`) and its closed-loop backup enclosure (`RobustEnv.box_backup_step`, the
disturbance added every step) reaches the robust stable set (`RobustEnv.box_is_stable`) within
``horizon`` steps, every enclosure safe on the way. `check_recoverable_robust` certifies the
successor box of a state under an action: ``disturb(dynamics(state, action), w)`` for every
``|w| <= W``. The reasons are those of `dmps_jax.shield.recoverable`. Pure, jittable, vmappable;
the loop has a fixed cap.

Why it is sound: each enclosure contains every state the disturbed model can reach from the box
under the backup (`dmps_jax.envs.robust`), so a certified box's states all stay safe under every
disturbance until they enter the robust stable set, which is robustly invariant under the backup
until the episode's time limit. The shields use it through ``check_recoverable(...,
disturbance=W)`` (``docs/robust.md``).

The time limit is reported before it expires: a certified result's ``time_limited`` is True
when the stable box the backup reached is robustly stable only because the episode ends (it is
not stable with the time limit lifted, `_stable_without_time_limit`), i.e. the certificate
covers the steps up to ``params.max_steps`` and none after; the shields surface it for their
fallback as ``ShieldInfo.fallback_time_limited`` on every such step, from the first, not only on
a step where the certificate has already run out.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import MAX_STEPS_COUNT, EnvParams, SafeEnv
from dmps_jax.shield.types import (
    CERTIFIED, HORIZON_EXHAUSTED, UNSAFE_BACKUP, UNSAFE_NEXT, Recoverability,
)

_RUNNING = -1


def certify_box(env: SafeEnv, params: EnvParams, lo: Any, hi: Any, W: jax.Array,
                horizon: int | None = None) -> Recoverability:
    """Certify every state of the box ``[lo, hi]`` under every disturbance in ``W`` (see the
    module docstring); ``horizon`` defaults to ``env.backup_horizon``."""
    horizon = env.backup_horizon if horizon is None else int(horizon)
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    status = jnp.where(
        ~env.box_is_safe(lo, hi, params), UNSAFE_NEXT,
        jnp.where(env.box_is_stable(lo, hi, W, params), CERTIFIED, _RUNNING)).astype(jnp.int32)

    def cond(carry):
        i, _, _, status = carry
        return (status == _RUNNING) & (i < horizon)

    def body(carry):
        i, lo, hi, _ = carry
        lo, hi = env.box_backup_step(lo, hi, W, params)
        status = jnp.where(
            ~env.box_is_safe(lo, hi, params), UNSAFE_BACKUP,
            jnp.where(env.box_is_stable(lo, hi, W, params), CERTIFIED, _RUNNING)
        ).astype(jnp.int32)
        return i + 1, lo, hi, status

    steps, lo, hi, status = jax.lax.while_loop(cond, body, (jnp.int32(0), lo, hi, status))
    status = jnp.where(status == _RUNNING, HORIZON_EXHAUSTED, status).astype(jnp.int32)
    certified = status == CERTIFIED
    return Recoverability(certified=certified, reason=status, backup_steps=steps,
                          time_limited=certified & ~_stable_without_time_limit(
                              env, params, lo, hi, W))


def _stable_without_time_limit(env: SafeEnv, params: EnvParams, lo: Any, hi: Any,
                               W: jax.Array) -> jax.Array:
    """`RobustEnv.box_is_stable` of the box with the episode's time limit lifted
    (``params.max_steps`` set to `MAX_STEPS_COUNT`, the step counter's saturation: the
    remaining horizon as long as the counter can count). True when the stable set's invariance
    does not rest on the episode ending: road / road2d's speed set, mount-car's goal, a user's
    all-time stable set; False for the point, car and static tasks' drift-grown set, which is
    invariant only until the time limit. Params without a ``max_steps`` field (a user's
    `System` with its own params) have no time limit to lift: True."""
    if not (isinstance(params, EnvParams) and hasattr(params, "replace")):
        return jnp.ones((), bool)
    unlimited = params.replace(max_steps=jnp.asarray(MAX_STEPS_COUNT, jnp.int32))
    return jnp.asarray(env.box_is_stable(lo, hi, W, unlimited), bool)


def check_recoverable_robust(env: SafeEnv, params: EnvParams, state: Any, action: jax.Array,
                             W: jax.Array, horizon: int | None = None) -> Recoverability:
    """Certify the successor box of ``state`` under ``action``: every ``disturb(dynamics(state,
    action), w)`` with ``|w| <= W`` (`certify_box`)."""
    lo, hi = env.box_step(state, state, action, W, params)
    return certify_box(env, params, lo, hi, W, horizon)
