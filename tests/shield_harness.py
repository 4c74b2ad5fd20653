"""Test harness shared by the shield property tests: jitted shielded rollouts driven by random,
garbage and adversarial proposals, compiled once per (env, shield) and reused.

`make_rollout(env, params, shield_fn, steps, batch)` returns ``rollout(key, proposals, mode)``:
``proposals`` (batch, steps, d) are raw proposals (any floats, NaN and inf included);
``mode`` (batch,) picks the proposal source per rollout:

- 0: the given proposals as they are;
- 1: the boundary-hugging adversary: among 16 random actions and the given one it proposes an
  action that fails the recoverability check when one exists (forcing the fallback), else the
  certified one whose backup takes longest (pushing the state to the edge of the certified set);
- 2: steer into the nearest hazard (dynamic envs: nearest obstacle or gate wall; static envs: the
  given proposal pushed to full magnitude).

It returns per step: ``unsafe`` (the state entered, before any auto-reset, is unsafe),
``certified`` (that state is certified recoverable), ``triggered``, the executed action, the
state before the step and the entered state (for replay through the NumPy oracle).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dmps_jax.shield.recoverable import certify_state, check_recoverable

NUM_RANDOM = 16


def hazard_target(env, params, state):
    """A point (2,) inside the nearest hazard of a dynamic env (position space), or None."""
    if hasattr(state, "pos"):
        pos = state.pos
    elif hasattr(state, "pose"):
        pos = state.pose[:2]
    else:
        return None
    hazard = state.hazard
    if hazard.shape[0] == 6:  # dynamic obstacles: centres at radius 2, orbit radius 0.85
        i = jnp.arange(6)
        centres = 2.0 * jnp.stack([jnp.cos(2 * jnp.pi * i / 6), jnp.sin(2 * jnp.pi * i / 6)], -1)
        obs = centres + 0.85 * jnp.stack([jnp.cos(hazard), jnp.sin(hazard)], -1)
        return obs[jnp.argmin(jnp.sum((obs - pos) ** 2, -1))]
    # gates: aim at the middle of the wall, opposite the opening, of the ring nearest to us
    mid = 0.5 * (params.inner_radii + params.outer_radii)
    k = jnp.argmin(jnp.abs(jnp.linalg.norm(pos) - mid))
    ang = hazard[k] + jnp.pi
    return mid[k] * jnp.stack([jnp.cos(ang), jnp.sin(ang)])


def steer_action(env, params, state, fallback):
    """Full-force action towards `hazard_target` (point: accelerate at it; car: drive forward
    turning towards it); static envs: ``fallback`` scaled to full magnitude."""
    target = hazard_target(env, params, state)
    if target is None:
        scale = jnp.max(jnp.abs(fallback)) + 1e-6
        return jnp.clip(jnp.nan_to_num(fallback / scale), -1.0, 1.0)
    if hasattr(state, "pos"):
        d = target - state.pos
        return jnp.clip(d / (jnp.max(jnp.abs(d)) + 1e-6), -1.0, 1.0)
    x, y, theta = state.pose[0], state.pose[1], state.pose[2]
    want = jnp.arctan2(target[1] - y, target[0] - x)
    err = jnp.arctan2(jnp.sin(want - theta), jnp.cos(want - theta))
    turn = jnp.clip(err, -1.0, 1.0)
    return jnp.clip(jnp.stack([1.0 + turn, 1.0 - turn]), -1.0, 1.0)


def make_rollout(env, params, shield_fn, steps: int, batch: int):
    """See the module docstring. ``shield_fn(state, proposal, key) -> (action, ShieldInfo)``."""
    d = env.action_dim

    def adversary(key, state, given):
        cands = jax.random.uniform(key, (NUM_RANDOM, d), minval=-1.0, maxval=1.0)
        cands = jnp.concatenate([cands, jnp.clip(jnp.nan_to_num(given), -1, 1)[None]], 0)
        checks = jax.vmap(lambda a: check_recoverable(env, params, state, a))(cands)
        any_bad = jnp.any(~checks.certified)
        bad_idx = jnp.argmax(~checks.certified)
        edge_idx = jnp.argmax(jnp.where(checks.certified, checks.backup_steps, -1))
        return cands[jnp.where(any_bad, bad_idx, edge_idx)]

    def one(key, proposals, mode):
        key, reset_key = jax.random.split(key)
        _, state = env.reset(reset_key, params)

        def step(carry, given):
            state, key = carry
            key, k_adv, k_shield, k_env = jax.random.split(key, 4)
            proposal = jnp.select(
                [mode == 0, mode == 1],
                [given, adversary(k_adv, state, given)],
                steer_action(env, params, state, given))
            action, info = shield_fn(state, proposal, k_shield)
            _, next_state, _, _, _, env_info = env.step(k_env, state, action, params)
            entered = env_info["final_state"]
            out = {
                "unsafe": env_info["unsafe"],
                "certified": certify_state(env, params, entered).certified,
                "triggered": info.triggered,
                "action": action,
                "state": state,
                "entered": entered,
            }
            return (next_state, key), out

        _, outs = jax.lax.scan(step, (state, key), proposals)
        return outs

    @jax.jit
    def rollout(key, proposals, mode):
        keys = jax.random.split(key, batch)
        return jax.vmap(one)(keys, proposals, mode)

    return rollout


def replay_through_oracle(name, out, rollout_index=0, atol=1e-4):
    """Replay one logged shielded rollout (``make_rollout``'s output) through the float64 NumPy
    oracle: every entered state must be safe under the oracle's own predicate, and the oracle's
    transition from each logged state under the executed action must reproduce the entered
    state. Returns the number of transitions checked."""
    import numpy as np
    from oracle import ORACLES, jax_state_to_dict

    oracle = ORACLES[name]
    steps = np.asarray(out["action"]).shape[1]
    for t in range(steps):
        before = jax_state_to_dict(out["state"], (rollout_index, t))
        entered = jax_state_to_dict(out["entered"], (rollout_index, t))
        action = np.asarray(out["action"][rollout_index, t], np.float64)
        assert oracle.safe(entered), f"{name}: oracle finds entered state {t} unsafe: {entered}"
        predicted = oracle.step(before, action)[0]
        for field, value in entered.items():
            if field == "steps":
                continue
            diff = np.asarray(predicted[field]) - value
            if field == "hazard":
                diff = (diff + np.pi) % (2 * np.pi) - np.pi
            assert np.all(np.abs(diff) <= atol), (
                f"{name}: step {t} field {field}: oracle {predicted[field]} vs logged {value}")
    return steps
