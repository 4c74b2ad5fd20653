"""Test harness of shielding under model error: shielded rollouts on a mismatched true system.

The shield certifies with the nominal model (``true.env``); the true system
(`dmps_jax.envs.mismatch`) executes. `make_true_rollout(true, params, kind, steps, batch,
monitor)` returns a jitted ``rollout(key, mode, W, policy)``:

- ``kind`` (static): ``"nominal"``: MPS on the model, committing the true successor;
  ``"robust"``: MPS certifying against ``W`` (the monitor's current box), the monitor watching
  every step and, in its conservative mode, replacing the action (`Monitor.act`).
- ``mode`` (batch,) int: 0 random proposals; 1 full force into the nearest hazard
  (`robust_harness.hazard_proposal`); 2 the border lander: among 31 random actions, the hazard
  action and the random one, the one the shield's own check (nominal or robust) certifies whose
  model successor is nearest a hazard border; 3 ``policy(obs)`` (a `jax.tree_util.Partial`,
  e.g. a trained actor; traced, so new weights do not recompile).
- ``W``: (d,) float32, the box the robust shield starts with (ignored by ``"nominal"``).

Per step (batch, steps, ...): ``unsafe`` (float32 ``is_safe`` of the true state entered, before
any reset), ``triggered``, ``fallback``, ``outside`` (the monitor flagged the step; nominal:
always False), ``conservative``, ``state``, ``entered``, ``action``, ``w`` (the residual
``agent(entered) - agent(dynamics(state, action))``, so that `robust_harness.oracle_unsafe`
replays every entered state as the oracle's step plus ``w``), ``reward``, ``done``.
Episodes reset at the time limit and on success, as `SafeEnv.commit` does (the actuator memory
with them); the monitor is not reset: the model error persists across episodes.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dmps_jax.shield import mps_shield
from dmps_jax.shield.certificate import certificate_of
from dmps_jax.shield.monitor import Monitor
from dmps_jax.shield.recoverable import check_recoverable
from robust_harness import hazard_proposal
from shield_harness import hazard_gap


def zero_policy(env):
    """A policy Partial proposing 0 (for rollouts whose mode is not 3)."""
    d = env.action_dim
    return jax.tree_util.Partial(lambda obs: jnp.zeros((d,), jnp.float32))


def lander(env, params, state, key, given, W):
    """The border lander against the check the shield uses (``W`` None: nominal)."""
    cands = jax.random.uniform(key, (31, env.action_dim), minval=-1.0, maxval=1.0)
    cands = jnp.concatenate([cands, hazard_proposal(env, params, state)[None], given[None]], 0)
    checks = jax.vmap(lambda a: check_recoverable(env, params, state, a, disturbance=W))(cands)
    gaps = jax.vmap(lambda a: hazard_gap(env, params, env.dynamics(state, a, params)))(cands)
    idx = jnp.argmin(jnp.where(checks.certified, gaps, jnp.inf))
    return jnp.where(jnp.any(checks.certified), cands[idx], given)


@functools.lru_cache(maxsize=None)
def make_true_rollout(true, params, kind: str, steps: int, batch: int,
                      monitor: Monitor | None = None):
    """See the module docstring (cached: one compile per argument set; ``params`` must be
    hashable, i.e. pass `HashableParams`)."""
    params = params.value if isinstance(params, HashableParams) else params
    env = true.env
    monitor = monitor or Monitor(env)

    def one(key, mode, W, policy):
        key, k0 = jax.random.split(key)
        _, state = env.reset(k0, params)
        mon = monitor.init(W)
        cert = certificate_of(env, params, state)[1]

        def step(carry, _):
            state, mem, mon, cert, key = carry
            key, k_prop, k_adv, k_env = jax.random.split(key, 4)
            rand = jax.random.uniform(k_prop, (env.action_dim,), minval=-1.0, maxval=1.0)
            Wc = None if kind == "nominal" else mon.W
            proposal = jnp.select(
                [mode == 0, mode == 1, mode == 2],
                [rand, hazard_proposal(env, params, state),
                 lander(env, params, state, k_adv, rand, Wc)],
                jnp.asarray(policy(env.observation(state, params)), jnp.float32))
            if kind == "nominal":
                action, info = mps_shield(env, params, state, proposal, certificate=cert)
            else:
                action, info = mps_shield(env, params, state, proposal, disturbance=mon.W)
                action = monitor.act(params, state, action, mon)
            entered, mem2 = true.dynamics(state, action, params, mem)
            if kind == "nominal":
                new_mon, outside, conservative = mon, jnp.array(False), jnp.array(False)
            else:
                new_mon, minfo = monitor.observe(params, state, action, entered, mon)
                outside, conservative = minfo.outside, minfo.conservative
            _, nxt, reward, term, trunc, einfo = env.commit(k_env, state, action, entered,
                                                           params)
            done = term | trunc
            mem2 = jnp.where(done, true.init_memory(), mem2)
            w = env.agent_vector(entered) - env.agent_vector(env.dynamics(state, action, params))
            out = {"unsafe": einfo["unsafe"], "triggered": info.triggered,
                   "fallback": info.fallback_certified, "outside": outside,
                   "conservative": conservative, "state": state, "entered": entered,
                   "action": action, "w": w, "reward": reward, "done": done}
            return (nxt, mem2, new_mon, info.certificate, key), out

        carry = (state, true.init_memory(), mon, cert, key)
        (_, _, mon, _, _), outs = jax.lax.scan(step, carry, None, length=steps)
        return outs, mon

    @jax.jit
    def rollout(key, mode, W, policy):
        W = jnp.broadcast_to(jnp.asarray(W, jnp.float32), (env.disturbance_dim,))
        return jax.vmap(one, in_axes=(0, 0, None, None))(jax.random.split(key, batch), mode,
                                                        W, policy)

    return rollout


class HashableParams:
    """``params`` wrapped so that `make_true_rollout`'s cache can key on it (by identity of
    the wrapped object: wrap once per module)."""

    def __init__(self, value):
        self.value = value


def transitions(out):
    """``(states, actions, next_states)`` of a rollout's logged steps, flattened to one leading
    axis (calibration data: `dmps_jax.shield.calibrate.residuals`)."""
    flat = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda x: x.reshape((-1,) + x.shape[2:]), t)
    return flat(out["state"]), flat(out["action"]), flat(out["entered"])
