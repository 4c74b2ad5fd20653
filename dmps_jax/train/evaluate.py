"""Deterministic evaluation through a shield, and the one shield dispatch the trainer uses.

``evaluate(env, params, pi_fn, q_fn, key, shield="dmps", episodes=10, planner=None) -> dict``
runs ``episodes`` episodes (vmapped) of the deterministic actor ``pi_fn`` through the shield
(``"dmps"``, ``"mps"`` or ``"none"``) and returns host floats:

- ``return_mean``, ``return_std`` (population std over episodes, as ``np.std``), ``length``,
  ``triggers`` (shield triggers per episode), ``unsafe`` (unsafe states entered per episode),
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

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs.base import sanitize_action
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.mps import mps_shield

SHIELDS = ("dmps", "mps", "none")
EPISODE_AXIS = "eval_episodes"
_METHOD_TO_SHIELD = {"td3": "none", "mps": "mps", "dmps": "dmps"}


def shield_for(method: str) -> str:
    """The shield a training method uses: td3 -> none, mps -> mps, dmps -> dmps."""
    return _METHOD_TO_SHIELD[method]


def shielded_action(shield: str, env, params, state, proposed, q_fn, pi_fn, key, planner,
                    axis_name=None, continuous=False, disturbance=None):
    """``(executed_action, triggered, fallback_certified)`` for one decision. ``"none"``: the
    proposal sanitised (NaN -> 0, clipped to [-1, 1]), never a trigger, and no fallback to
    certify (reported True). ``continuous`` / ``disturbance``: the shields' options."""
    if shield == "none":
        return sanitize_action(proposed), jnp.zeros((), bool), jnp.ones((), bool)
    if shield == "mps":
        action, info = mps_shield(env, params, state, proposed, continuous=continuous,
                                  disturbance=disturbance)
    elif shield == "dmps":
        action, info = dmps_shield(env, params, state, proposed, q_fn, pi_fn, key,
                                   planner=planner, axis_name=axis_name, continuous=continuous,
                                   disturbance=disturbance)
    else:
        raise ValueError(f"shield must be one of {SHIELDS}, got {shield!r}")
    return action, info.triggered, info.fallback_certified


def _axes(outer_axes, inner):
    outer = () if outer_axes is None else (
        (outer_axes,) if isinstance(outer_axes, str) else tuple(outer_axes))
    names = outer + (inner,)
    return names[0] if len(names) == 1 else names


def run_episode(env, params, pi_fn, q_fn, key, shield, planner, axis_name=None):
    """One deterministic episode; returns ``(return, length, triggers, unsafe)`` (scalars).
    ``axis_name``: the vmap axes the DMPS shield psums over (None when not vmapped)."""
    k_reset, key = jax.random.split(key)
    obs, state = env.reset(k_reset, params)

    def cond(c):
        return ~c["done"] & (c["t"] < params.max_steps)

    def body(c):
        key, k_shield, k_env = jax.random.split(c["key"], 3)
        proposed = jnp.clip(jnp.asarray(pi_fn(c["obs"]), jnp.float32), -1.0, 1.0)
        action, triggered, _ = shielded_action(shield, env, params, c["state"], proposed, q_fn,
                                               pi_fn, k_shield, planner, axis_name)
        obs, state, reward, terminated, truncated, info = env.step(k_env, c["state"], action,
                                                                   params)
        return dict(
            key=key, obs=obs, state=state, t=c["t"] + 1, done=terminated | truncated,
            ret=c["ret"] + reward, trig=c["trig"] + triggered.astype(jnp.int32),
            unsafe=c["unsafe"] + info["unsafe"].astype(jnp.int32),
        )

    c = dict(key=key, obs=obs, state=state, t=jnp.int32(0), done=jnp.zeros((), bool),
             ret=jnp.float32(0.0), trig=jnp.int32(0), unsafe=jnp.int32(0))
    c = jax.lax.while_loop(cond, body, c)
    return c["ret"], c["t"], c["trig"], c["unsafe"]


def episode_batch(env, params, pi_fn, q_fn, key, shield, episodes, planner, outer_axes=None):
    """``episodes`` episodes vmapped over a named axis; returns per-episode arrays
    ``(returns, lengths, triggers, unsafe)``. ``outer_axes``: names of enclosing vmap axes."""
    if planner is None:
        from dmps_jax.shield.planners.shooting import ShootingPlanner
        planner = ShootingPlanner()
    axis = _axes(outer_axes, EPISODE_AXIS)
    keys = jax.random.split(key, episodes)
    return jax.vmap(
        lambda k: run_episode(env, params, pi_fn, q_fn, k, shield, planner, axis),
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


def _evaluate_core(env, params, pi_fn, q_fn, key, shield, episodes, planner):
    out = episode_batch(env, params, pi_fn, q_fn, key, shield, episodes, planner)
    return out, summarize(*out)


_evaluate_jit = jax.jit(_evaluate_core, static_argnames=("env", "shield", "episodes", "planner"))


def evaluate(env, params, pi_fn, q_fn, key, shield: str = "dmps", episodes: int = 10,
             planner=None) -> dict:
    """Deterministic evaluation of ``pi_fn`` through ``shield`` (see the module docstring)."""
    if shield not in SHIELDS:
        raise ValueError(f"shield must be one of {SHIELDS}, got {shield!r}")
    episodes = int(episodes)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if shield == "dmps" and q_fn is None:
        raise ValueError("shield='dmps' needs q_fn (the critic the planner bootstraps with)")
    if planner is None:
        from dmps_jax.shield.planners.shooting import ShootingPlanner
        planner = ShootingPlanner()
    (rets, lens, trig, unsafe), summary = _evaluate_jit(env, params, pi_fn, q_fn, key, shield,
                                                        episodes, planner)
    result = {k: float(v) for k, v in summary.items()}
    result.update(episode_returns=np.asarray(rets), episode_lengths=np.asarray(lens),
                  episode_triggers=np.asarray(trig), episode_unsafe=np.asarray(unsafe))
    return result
