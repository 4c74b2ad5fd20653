"""Deterministic evaluation through a shield.

``evaluate(env, params, pi_fn, q_fn, key, shield="dmps", episodes=10, planner=None) -> dict``
runs ``episodes`` episodes (vmapped) of the deterministic actor ``pi_fn`` through the shield
and returns host floats. ``shield``: a `dmps_jax.shield.protocol` shield object, used with all
its options (to evaluate a trained agent behind the shield it trained with, pass
`dmps_jax.train.registry.make_shield(config)`: a robust or continuous-time run keeps its
certification), or a name, ``"dmps"``, ``"mps"`` or ``"none"``, for the plain sample-time shield
of that name (`resolve_shield`). The result:

- ``shield``: the description of the shield used (`dmps_jax.shield.protocol.describe`, e.g.
  ``"mps (robust, disturbance 0.001)"``),

- ``return_mean``, ``return_std`` (population std over episodes, as ``np.std``), ``length``,
  ``triggers`` (shield triggers per episode), ``unsafe`` (unsafe states entered per episode, which
  is the episode's safety cost: a step costs 1 when the state it enters is unsafe),
- ``episode_returns``, ``episode_lengths``, ``episode_triggers``, ``episode_unsafe``: numpy arrays.

Usable on a loaded agent: ``pi_fn``/``q_fn`` are any pytrees callable as ``pi_fn(obs) -> action``
and ``q_fn(obs, action) -> scalar`` (e.g. ``Trainer.agent_fns(state, seed)``); for ``shield="mps"``
or ``"none"`` ``q_fn`` may be ``None``. ``planner`` defaults to ``ShootingPlanner()``. One compile
per (env, shield, episodes, planner); new weights or keys do not recompile.

An episode runs until it terminates (success) or hits ``params.max_steps``; every state entered is
tested with ``env.is_safe``. For DMPS the episodes are vmapped with a named axis that the shield
psums over, so the planner sits behind a real ``cond`` (``episode_batch`` takes the names of any
enclosing vmap axes too, which the trainer uses when its seeds are vmapped).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs.base import sanitize_action
from dmps_jax.envs.mismatch import executed
from dmps_jax.shield.protocol import SHIELDS, describe, make_shield
from dmps_jax.shield.recoverable import TRIGGER_REASONS

EPISODE_AXIS = "eval_episodes"


def _axes(outer_axes, inner):
    outer = () if outer_axes is None else (
        (outer_axes,) if isinstance(outer_axes, str) else tuple(outer_axes))
    names = outer + (inner,)
    return names[0] if len(names) == 1 else names


def run_episode(env, params, pi_fn, q_fn, key, shield, axis_name=None, reasons=False,
                true_system=None):
    """One deterministic episode through ``shield`` (a `dmps_jax.shield.protocol` shield);
    returns ``(return, length, triggers, unsafe)`` (scalars). ``axis_name``: the vmap axes the
    DMPS shield psums over (None when not vmapped). ``reasons`` (static): also return the
    triggers per code of `dmps_jax.shield.recoverable.TRIGGER_REASONS` (``(4,)`` int32, in that
    order) as a fifth element. ``true_system`` (`dmps_jax.envs.mismatch.TrueSystem`, without
    delay): it executes the shield's action instead of the model (the shield keeps ``env``)."""
    k_reset, key = jax.random.split(key)
    obs, state = env.reset(k_reset, params)

    def cond(c):
        return ~c["done"] & (c["t"] < params.max_steps)

    def body(c):
        key, k_shield, k_env = jax.random.split(c["key"], 3)
        proposed = sanitize_action(pi_fn(c["obs"]))
        action, info = shield(env, params, c["state"], proposed, pi_fn, q_fn, k_shield,
                              axis_name, c["cert"])
        triggered, cert = info.triggered, info.certificate
        by_reason = (triggered & (info.reason == jnp.asarray(TRIGGER_REASONS))
                     if reasons else None)
        entered = executed(true_system, c["state"], action, params, info.next_state)
        obs, state, reward, terminated, truncated, info = env.commit(
            k_env, c["state"], action, entered, params)
        out = dict(
            key=key, obs=obs, state=state, cert=cert, t=c["t"] + 1, done=terminated | truncated,
            ret=c["ret"] + reward, trig=c["trig"] + triggered.astype(jnp.int32),
            unsafe=c["unsafe"] + info["unsafe"].astype(jnp.int32),
        )
        if reasons:
            out["reasons"] = c["reasons"] + by_reason.astype(jnp.int32)
        return out

    c = dict(key=key, obs=obs, state=state, cert=shield.initial_certificate(env, params, state),
             t=jnp.int32(0), done=jnp.zeros((), bool),
             ret=jnp.float32(0.0), trig=jnp.int32(0), unsafe=jnp.int32(0))
    if reasons:
        c["reasons"] = jnp.zeros(len(TRIGGER_REASONS), jnp.int32)
    c = jax.lax.while_loop(cond, body, c)
    head = (c["ret"], c["t"], c["trig"], c["unsafe"])
    return head + (c["reasons"],) if reasons else head


def episode_batch(env, params, pi_fn, q_fn, key, shield, episodes, outer_axes=None,
                  true_system=None):
    """``episodes`` episodes vmapped over a named axis; returns per-episode arrays
    ``(returns, lengths, triggers, unsafe)``. ``outer_axes``: names of enclosing vmap axes;
    ``true_system``: see `run_episode`."""
    axis = _axes(outer_axes, EPISODE_AXIS)
    keys = jax.random.split(key, episodes)
    return jax.vmap(
        lambda k: run_episode(env, params, pi_fn, q_fn, k, shield, axis,
                              true_system=true_system),
        axis_name=EPISODE_AXIS)(keys)


def summarize(returns, lengths, triggers, unsafe) -> dict:
    """Means over episodes (jnp, traceable): the trainer's evaluation metrics."""
    return {
        "return_mean": jnp.mean(returns),
        "return_std": jnp.std(returns),
        "length": jnp.mean(lengths.astype(jnp.float32)),
        "triggers": jnp.mean(triggers.astype(jnp.float32)),
        "unsafe": jnp.mean(unsafe.astype(jnp.float32)),
    }


def _evaluate_core(env, params, pi_fn, q_fn, key, shield, episodes, true_system):
    out = episode_batch(env, params, pi_fn, q_fn, key, shield, episodes,
                        true_system=true_system)
    return out, summarize(*out)


_evaluate_jit = jax.jit(_evaluate_core,
                        static_argnames=("env", "shield", "episodes", "true_system"))


def resolve_shield(shield, planner=None):
    """The `dmps_jax.shield.protocol` shield an evaluation runs through. ``shield``: a shield
    object (e.g. `dmps_jax.train.registry.make_shield(config)`, the one a run trained with),
    kept with all its options (continuous time, disturbance, planner slots); or a name,
    ``"dmps"``, ``"mps"`` or ``"none"``: the plain sample-time shield of that name (no
    disturbance; dmps with ``planner``, default ``ShootingPlanner()``). ``planner``, if given,
    replaces a planning shield's planner and nothing else; a shield that does not plan ignores
    it."""
    if isinstance(shield, str):
        if shield not in SHIELDS:
            raise ValueError(f"shield must be one of {tuple(SHIELDS)} or a shield object, got "
                             f"{shield!r}")
        return make_shield(shield, planner)
    if not callable(shield) or not isinstance(getattr(shield, "name", None), str):
        raise TypeError(f"shield must be one of {tuple(SHIELDS)} or a "
                        f"dmps_jax.shield.protocol shield, got {type(shield).__name__}")
    if planner is not None and getattr(shield, "plans", False):
        shield = dataclasses.replace(shield, planner=planner)
    return shield


def evaluate(env, params, pi_fn, q_fn, key, shield="dmps", episodes: int = 10,
             planner=None, true_system=None) -> dict:
    """Deterministic evaluation of ``pi_fn`` through ``shield`` (see the module docstring; a
    name or a shield object, `resolve_shield`). The result's ``"shield"`` is the shield's
    description (`dmps_jax.shield.protocol.describe`), so it says which shield was used.
    ``true_system`` (`dmps_jax.envs.mismatch.TrueSystem`, static): the episodes run on it, the
    shield certifies with ``env``'s model; the result's ``"system"`` names it."""
    shield = resolve_shield(shield, planner)
    episodes = int(episodes)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if shield.plans and q_fn is None:
        raise ValueError(f"shield {shield.name!r} needs q_fn (the critic the planner "
                         "bootstraps with)")
    (rets, lens, trig, unsafe), summary = _evaluate_jit(env, params, pi_fn, q_fn, key,
                                                        shield, episodes, true_system)
    result = {k: float(v) for k, v in summary.items()}
    result["shield"] = describe(shield)
    if true_system is not None:
        result["system"] = true_system.name
    result.update(episode_returns=np.asarray(rets), episode_lengths=np.asarray(lens),
                  episode_triggers=np.asarray(trig), episode_unsafe=np.asarray(unsafe))
    return result
