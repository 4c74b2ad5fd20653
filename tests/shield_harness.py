"""Test harness shared by the shield property tests: jitted shielded rollouts driven by random,
garbage and adversarial proposals, compiled once per (env, shield) and reused.

`make_rollout(env, params, shield_fn, steps, batch)` returns ``rollout(key, proposals, mode)``:
``proposals`` (batch, steps, d) are raw proposals (any floats, NaN and inf included);
``mode`` (batch,) picks the proposal source per rollout:

- 0: the given proposals as they are;
- 1: the boundary-hugging adversary: among 16 random actions and the given one it proposes an
  action that fails the recoverability check when one exists (forcing the fallback), else the
  certified one whose backup takes longest (pushing the state to the edge of the certified set);
- 2: steer into the nearest hazard (nearest obstacle or gate wall; static envs: full
  acceleration into the box, left on mount-car, backwards on road / road2d);
- 3: the border lander: the certified action whose successor is nearest a hazard border.

It returns per step: ``unsafe`` (the state entered, before any auto-reset, is unsafe),
``certified`` (that state is certified recoverable), ``triggered``, ``fallback`` (the shield's
fallback was certified), ``rejected`` (DMPS: the shield's re-check rejected the planner's
action, `ShieldInfo.plan_rejected`; else False), the executed action, the
state before the step and the entered state (for replay through the NumPy oracle).

`LyingPlanner` returns a random action and claims it certified (the DMPS shields must re-certify
what a planner returns).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dmps_jax.shield.certificate import certificate_of
from dmps_jax.shield.planners.types import PlanInfo
from dmps_jax.shield.recoverable import certify_state, check_recoverable


def steer_into_hazard(env, params, state):
    """Full-force action towards the nearest hazard."""
    if hasattr(state, "pos") or hasattr(state, "pose"):
        pos = state.pos if hasattr(state, "pos") else state.pose[:2]
        if hasattr(params, "orbit_centers"):
            obst = env.obstacles(state, params)
            target = obst[jnp.argmin(jnp.sum((obst - pos) ** 2, -1))]
        else:  # gates: the middle of the nearest ring's wall, opposite its opening
            mid = 0.5 * (params.inner_radii + params.outer_radii)
            k = jnp.argmin(jnp.abs(jnp.linalg.norm(pos) - mid))
            ang = state.hazard[k] + jnp.pi
            target = mid[k] * jnp.stack([jnp.cos(ang), jnp.sin(ang)])
        d = target - pos
        if hasattr(state, "pos"):
            return jnp.clip(d / (jnp.max(jnp.abs(d)) + 1e-6), -1.0, 1.0)
        theta = state.pose[2]
        want = jnp.arctan2(d[1], d[0])
        err = jnp.arctan2(jnp.sin(want - theta), jnp.cos(want - theta))
        turn = jnp.clip(err, -1.0, 1.0)
        return jnp.clip(jnp.stack([1.0 + turn, 1.0 - turn]), -1.0, 1.0)
    x = state.x
    if hasattr(env, "box"):          # obstacle, obstacle2: full acceleration at the box centre
        x0, x1, y0, y1 = env.box
        d = jnp.array([(x0 + x1) / 2, (y0 + y1) / 2]) - x[:2]
        lo, hi = jnp.asarray(env.act_low), jnp.asarray(env.act_high)
        u = d / (jnp.max(jnp.abs(d)) + 1e-6) * jnp.where(d > 0, hi, -lo)   # physical, along d
        return jnp.clip(env.from_physical(u), -1.0, 1.0).astype(jnp.float32)
    if env.name == "mount-car":      # unsafe: p <= -pi/3, push left
        return -jnp.ones((1,), jnp.float32)
    # road / road2d: unsafe at speed >= 10; full acceleration backwards (forwards, the goal
    # p >= 3 ends the episode at speed ~5.5, before the limit can be reached)
    return -jnp.ones((env.action_dim,), jnp.float32)


def hazard_gap(env, params, state):
    """A distance-like gap to the nearest hazard border (positive outside the hazard): radial
    or along-the-arc distance to a gate wall, distance to an obstacle disc or the box, speed
    margin on road / road2d, ``p + pi/3`` on mount-car."""
    if hasattr(state, "pos") or hasattr(state, "pose"):
        pos = state.pos if hasattr(state, "pos") else state.pose[:2]
        if hasattr(params, "orbit_centers"):
            d = jnp.linalg.norm(env.obstacles(state, params) - pos, axis=-1)
            return jnp.min(d) - params.obstacle_radius
        r = jnp.linalg.norm(pos)
        radial = jnp.maximum(params.inner_radii - r, r - params.outer_radii)
        diff = jnp.arctan2(pos[1], pos[0]) - state.hazard
        diff = jnp.abs(jnp.arctan2(jnp.sin(diff), jnp.cos(diff)))
        along = r * (params.opening - diff)
        return jnp.min(jnp.where(radial > 0, radial, along))
    x = state.x
    if hasattr(env, "box"):
        x0, x1, y0, y1 = env.box
        return jnp.max(jnp.stack([x0 - x[0], x[0] - x1, y0 - x[1], x[1] - y1]))
    if env.name == "mount-car":
        return x[0] + jnp.pi / 3
    return 10.0 - jnp.linalg.norm(x[env.action_dim:])


def border_lander(env, params, state, key, given_action):
    """Among 31 random actions, the steer-into-hazard action and the given one, the certified
    action whose successor lies nearest a hazard border (lands on the certified set's edge,
    where the float32 border margins matter); the given one when none is certified."""
    cands = jax.random.uniform(key, (31, env.action_dim), minval=-1.0, maxval=1.0)
    given = jnp.clip(jnp.nan_to_num(given_action), -1, 1)
    cands = jnp.concatenate([cands, steer_into_hazard(env, params, state)[None], given[None]], 0)
    checks = jax.vmap(lambda a: check_recoverable(env, params, state, a))(cands)
    gaps = jax.vmap(lambda a: hazard_gap(env, params, env.dynamics(state, a, params)))(cands)
    idx = jnp.argmin(jnp.where(checks.certified, gaps, jnp.inf))
    return jnp.where(jnp.any(checks.certified), cands[idx], given)


def boundary_adversary(env, params, state, key, given_action):
    """A proposal that fails the check when one exists among 16 random ones and the given one,
    else the certified one whose backup takes longest."""
    cands = jax.random.uniform(key, (16, env.action_dim), minval=-1.0, maxval=1.0)
    cands = jnp.concatenate([cands, jnp.clip(jnp.nan_to_num(given_action), -1, 1)[None]], 0)
    checks = jax.vmap(lambda a: check_recoverable(env, params, state, a))(cands)
    bad = jnp.any(~checks.certified)
    idx = jnp.where(bad, jnp.argmax(~checks.certified),
                    jnp.argmax(jnp.where(checks.certified, checks.backup_steps, -1)))
    return cands[idx]



def make_rollout(env, params, shield_fn, steps: int, batch: int):
    """See the module docstring. ``shield_fn(state, proposal, key, certificate) -> (action,
    ShieldInfo)``; the rollout commits ``info.next_state`` (`SafeEnv.commit`) and threads
    ``info.certificate``, as the trainer does."""
    def one(key, proposals, mode):
        key, reset_key = jax.random.split(key)
        _, state = env.reset(reset_key, params)
        cert = certificate_of(env, params, state)[1]

        def step(carry, given):
            state, cert, key = carry
            key, k_adv, k_shield, k_env = jax.random.split(key, 4)
            proposal = jnp.select(
                [mode == 0, mode == 1, mode == 2],
                [given, boundary_adversary(env, params, state, k_adv, given),
                 steer_into_hazard(env, params, state)],
                border_lander(env, params, state, k_adv, given))
            action, info = shield_fn(state, proposal, k_shield, cert)
            _, next_state, _, _, _, env_info = env.commit(k_env, state, action, info.next_state,
                                                          params)
            entered = env_info["final_state"]
            out = {
                "unsafe": env_info["unsafe"],
                "certified": certify_state(env, params, entered).certified,
                "triggered": info.triggered,
                "fallback": info.fallback_certified,
                "rejected": (jnp.zeros_like(info.triggered) if info.plan_rejected is None
                             else info.plan_rejected),
                "action": action,
                "state": state,
                "entered": entered,
            }
            return (next_state, info.certificate, key), out

        _, outs = jax.lax.scan(step, (state, cert, key), proposals)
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


@dataclasses.dataclass(frozen=True)
class LyingPlanner:
    """Returns a random action (from ``key``: uniform in [-3, 3], NaN in half the calls)
    and claims it is certified: the shield must validate and re-certify what a planner returns
    and execute only what it certified itself."""

    horizon: int = 2

    def plan(self, env, params, state, q_fn, pi_fn, key):
        k_a, k_nan = jax.random.split(key)
        a = jax.random.uniform(k_a, (env.action_dim,), jnp.float32, -3.0, 3.0)
        a = jnp.where(jax.random.uniform(k_nan) < 0.5, jnp.nan, a)
        plan = jnp.broadcast_to(a, (self.horizon, env.action_dim))
        return a, PlanInfo(plan=plan, plan_len=jnp.int32(self.horizon), score=jnp.float32(1e9),
                           num_certified=jnp.int32(1), num_candidates=jnp.int32(1),
                           first_certified=jnp.array(True))
