"""Test harness of robust certification: disturbed shielded rollouts and the disturbances.

The disturbed system: ``entered = env.disturb(env.dynamics(state, action), w)`` with ``|w| <= W``
(the model robust certification assumes). Two disturbances, chosen each step:

- random: uniform in the box ``[-W, W]``;
- adversarial: every component at its bound, pushing towards the nearest hazard (positions and
  velocities towards the nearest obstacle, gate wall or box, a car's heading turned towards it;
  on road / road2d the speed up; on mount-car to the left).

`make_disturbed_rollout(env, params, shield_fn, steps, batch)` returns a jitted
``rollout(key, prop_mode, dist_mode, W)`` (``W`` the disturbance's half widths, a scalar or
``(env.disturbance_dim,)``, traced; ``prop_mode`` (batch,): 0 random proposals, 1 steer into
the nearest hazard (`hazard_proposal`); ``dist_mode`` (batch,): 0 random, 1 adversarial disturbance) with per-step
``unsafe`` (float32 ``is_safe`` of the entered state), ``fallback``, ``triggered``, ``state``,
``entered``, ``action`` and ``w``; an episode that reaches ``params.max_steps`` or succeeds
(``env.reward``'s ``terminated``) is reset, as `SafeEnv.step` resets it.
`oracle_unsafe(name, out)` judges every entered state with the float64 oracle and checks the
replayed transition (oracle step plus ``w``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs.base import tree_select
from shield_harness import steer_into_hazard


def nearest_hazard_point(env, params, state, pos):
    """The hazard point an adversary aims at from ``pos``: the nearest obstacle's centre
    (dynamic-obstacles), else the mid-radius of the nearest ring opposite its gate."""
    if hasattr(params, "orbit_centers"):
        obst = env.obstacles(state, params)
        return obst[jnp.argmin(jnp.sum((obst - pos) ** 2, -1))]
    mid = 0.5 * (params.inner_radii + params.outer_radii)
    k = jnp.argmin(jnp.abs(jnp.linalg.norm(pos) - mid))
    ang = state.hazard[k] + jnp.pi
    return mid[k] * jnp.stack([jnp.cos(ang), jnp.sin(ang)])


def hazard_direction(env, params, state):
    """Per component sign (+-1) of the agent vector pointing towards the nearest hazard. Car:
    the position towards it, the heading and turn rate turning towards it, the speed along the
    heading if that approaches it (else backwards)."""
    if hasattr(state, "pos") or hasattr(state, "pose"):
        pos = state.pos if hasattr(state, "pos") else state.pose[:2]
        d = nearest_hazard_point(env, params, state, pos) - pos
        s = jnp.where(d >= 0, 1.0, -1.0)
        if hasattr(state, "pos"):
            return jnp.concatenate([s, s])
        th = state.pose[2]
        turn = jnp.where(jnp.cos(th) * d[1] - jnp.sin(th) * d[0] >= 0, 1.0, -1.0)
        ahead = jnp.where(jnp.cos(th) * d[0] + jnp.sin(th) * d[1] >= 0, 1.0, -1.0)
        return jnp.stack([s[0], s[1], turn, ahead, turn])
    x = state.x
    if env.name == "mount-car":              # unsafe: p <= -pi/3, push left
        return -jnp.ones(2, jnp.float32)
    if hasattr(env, "box"):
        x0, x1, y0, y1 = env.box
        s = jnp.where(jnp.array([(x0 + x1) / 2, (y0 + y1) / 2]) - x[:2] >= 0, 1.0, -1.0)
        return jnp.concatenate([s, s])
    n = env.action_dim                       # road / road2d: the speed up
    s = jnp.where(x[n:] >= 0, 1.0, -1.0)
    return jnp.concatenate([s, s])


def hazard_proposal(env, params, state):
    """Full force towards the nearest hazard: `shield_harness.steer_into_hazard`, except for the
    car, whose turn rate that proposal only ever accelerates (the car spins where it starts):
    here the wheel difference steers the turn rate to ``2 x`` the heading error (clipped to the
    turn-rate limit) at full forward power."""
    if not hasattr(state, "pose"):
        return steer_into_hazard(env, params, state)
    pos, theta, omega = state.pose[:2], state.pose[2], state.pose[4]
    d = nearest_hazard_point(env, params, state, pos) - pos
    err = jnp.arctan2(jnp.sin(jnp.arctan2(d[1], d[0]) - theta),
                      jnp.cos(jnp.arctan2(d[1], d[0]) - theta))
    want = jnp.clip(2.0 * err, -params.max_omega, params.max_omega)
    diff = jnp.clip((want - omega) / (params.turn_gain * params.max_act * params.dt), -2.0, 2.0)
    return jnp.clip(jnp.stack([1.0 + diff / 2, 1.0 - diff / 2]), -1.0, 1.0).astype(jnp.float32)


def make_disturbed_rollout(env, params, shield_fn, steps: int, batch: int):
    """See the module docstring. ``shield_fn(state, proposal, key, W) -> (action,
    ShieldInfo)``."""
    def one(key, prop_mode, dist_mode, W):
        key, reset_key = jax.random.split(key)
        _, state = env.reset(reset_key, params)

        def step(carry, _):
            state, key = carry
            key, k_prop, k_shield, k_w, k_reset = jax.random.split(key, 5)
            rand = jax.random.uniform(k_prop, (env.action_dim,), minval=-1.0, maxval=1.0)
            proposal = jnp.where(prop_mode == 0, rand, hazard_proposal(env, params, state))
            action, info = shield_fn(state, proposal, k_shield, W)
            nominal = env.dynamics(state, action, params)
            w_rand = jax.random.uniform(k_w, W.shape, minval=-1.0, maxval=1.0) * W
            w_adv = hazard_direction(env, params, nominal) * W
            w = jnp.where(dist_mode == 0, w_rand, w_adv)
            entered = env.disturb(nominal, w)
            _, success = env.reward(state, action, entered, params)
            _, fresh = env.reset(k_reset, params)
            nxt = tree_select((entered.steps >= params.max_steps) | success, fresh, entered)
            out = {"unsafe": ~env.is_safe(entered, params), "fallback": info.fallback_certified,
                   "triggered": info.triggered, "state": state, "entered": entered,
                   "action": action, "w": w}
            return (nxt, key), out

        _, outs = jax.lax.scan(step, (state, key), None, length=steps)
        return outs

    @jax.jit
    def rollout(key, prop_mode, dist_mode, W):
        W = jnp.broadcast_to(jnp.asarray(W, jnp.float32), (env.disturbance_dim,))
        return jax.vmap(one, in_axes=(0, 0, 0, None))(jax.random.split(key, batch), prop_mode,
                                                      dist_mode, W)

    return rollout


def oracle_unsafe(name, out, atol=1e-4) -> int:
    """Entered states the float64 oracle finds unsafe; asserts that the oracle's own step from
    each logged state under the executed action, plus the logged ``w``, reproduces the entered
    state (so the states judged are the disturbed system's)."""
    from oracle import ORACLES, jax_state_to_dict

    oracle = ORACLES[name]
    batch, steps = np.asarray(out["action"]).shape[:2]
    w = np.asarray(out["w"], np.float64)
    bad = 0
    for b in range(batch):
        for t in range(steps):
            before = jax_state_to_dict(out["state"], (b, t))
            entered = jax_state_to_dict(out["entered"], (b, t))
            bad += not oracle.safe(entered)
            pred = oracle.step(before, np.asarray(out["action"][b, t], np.float64))[0]
            if "x" in pred:
                agent, logged = pred["x"] + w[b, t], entered["x"]
            elif "pose" in pred:
                agent, logged = pred["pose"] + w[b, t], entered["pose"]
            else:
                agent = np.concatenate([pred["pos"], pred["vel"]]) + w[b, t]
                logged = np.concatenate([entered["pos"], entered["vel"]])
            assert np.all(np.abs(agent - logged) <= atol), (
                f"{name}: replay of step {t} (rollout {b}): oracle {agent} vs logged {logged}")
    return bad


def disturbed_shield(env, params, kind):
    """``fn(state, proposal, key, W)`` of a rollout: ``"robust"`` MPS certifying against ``W``,
    ``"nominal"`` MPS ignoring it, ``"dmps"`` robust DMPS with a small shooting planner (zero
    actor, critic ``-|a|^2``)."""
    from dmps_jax.shield import dmps_shield, mps_shield
    from dmps_jax.shield.planners.shooting import ShootingPlanner

    if kind == "robust":
        return lambda s, a, k, w: mps_shield(env, params, s, a, disturbance=w)
    if kind == "nominal":
        return lambda s, a, k, w: mps_shield(env, params, s, a)
    planner = ShootingPlanner(horizon=2, num_candidates=8, num_iters=1)
    d = env.action_dim
    pi = jax.tree_util.Partial(lambda obs: jnp.zeros(d))
    q = jax.tree_util.Partial(lambda obs, act: -jnp.sum(act * act))
    return lambda s, a, k, w: dmps_shield(env, params, s, a, q, pi, k, planner, disturbance=w)
