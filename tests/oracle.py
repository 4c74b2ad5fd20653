"""Independent float64 NumPy oracle of the 13 DMPS benchmarks.

Written from the benchmark definitions (``docs/benchmarks.md``) and the authors' reference code
(GitHub ``arkobnrjee/dmps``, ``envs/*.py``) only, never from ``dmps_jax/envs``, so that a bug in
the JAX envs cannot hide behind a shared helper. Each method is a literal transcription of the
reference, in the reference's order of operations, in float64, with no action clipping.

States are dicts of float64 NumPy arrays with the JAX states' field names:

- static envs: ``{"x": (n,), "steps": int}``
- point envs:  ``{"pos": (2,), "vel": (2,), "hazard": (k,), "steps": int}``
- car envs:    ``{"pose": (5,) = (x, y, theta, v, omega), "hazard": (k,), "steps": int}``

``hazard`` holds the gate angles (k = 1 single gate, 2 double gates) or the 6 obstacle angles.

Every oracle ``o = ORACLES[name]`` has

- ``o.step(state, action) -> (next_state, reward, done_success, done_limit)``: the reference
  ``step``; ``done_limit`` is ``steps + 1 >= T`` regardless of success (the reference's single
  ``done`` is ``done_success or done_limit``; on a success step the reward is the bonus alone)
- ``o.safe(state)``, ``o.stable(state)`` (the reference ``stable``, exactly), ``o.backup(state)``
  (an action in [-1, 1]^d; static envs map the physical backup back to [-1, 1]),
- ``o.obs(state)`` (static: normalised and clipped to [-4, 4]; dynamic: never clipped),
- ``o.T`` (episode length), ``o.action_dim``, ``o.obs_dim``, ``o.kind`` ("static"/"point"/"car").

``replay_check(env_name, states, actions, atol)`` replays a logged (shielded) trajectory against
the oracle; ``jax_state_to_dict(state, index=None)`` converts a JAX state pytree.
"""
from __future__ import annotations

import numpy as np

PI = np.pi


def _f64(a):
    return np.array(a, dtype=np.float64)


def _wrap(theta):
    """The reference hazard wrap: strict comparisons, one correction each way (+-pi are kept)."""
    theta = theta - (theta > PI) * 2 * PI
    theta = theta + (theta < -PI) * 2 * PI
    return theta


# ============================================================================ static envs
class _Static:
    """REVEL-style static task on a raw vector ``x`` (reference ``StaticEnv``)."""

    kind = "static"

    def __init__(self):
        self.obs_dim = len(self.low)
        self.action_dim = len(self.a_low)

    # reference scale_obs / scale_act / unscale_act
    def unscale_act(self, a):
        return (_f64(a) + 1.) / 2 * (self.a_high - self.a_low) + self.a_low

    def scale_act(self, u):
        return 2 * ((u - self.a_low) / (self.a_high - self.a_low)) - 1.

    def obs(self, state):
        x = _f64(state["x"])
        return (2 * ((x - self.low) / (self.high - self.low)) - 1.).clip(-4., 4.)

    def step(self, state, action):
        x = _f64(state["x"])
        u = self.unscale_act(action)
        nx = self._next(x, u)
        success = bool(self._done(nx))
        rew = self.done_rew if success else float(self._dense_reward(x, u, nx))
        steps = int(state["steps"]) + 1
        return {"x": nx, "steps": steps}, rew, success, steps >= self.T

    def safe(self, state):
        return bool(self._safe(_f64(state["x"])))

    def stable(self, state):
        return bool(self._stable(_f64(state["x"])))

    def backup(self, state):
        return self.scale_act(self._backup(_f64(state["x"])))

    def _dist_reward(self, x, nx, targ):
        return np.linalg.norm(x[:2] - targ) - np.linalg.norm(nx[:2] - targ)


class Obstacle(_Static):
    name, T, dt, done_rew = "obstacle", 200, 0.01, 30.
    low, high = _f64([-0.5, -0.5, -5., -5.]), _f64([3.5, 3.5, 5., 5.])
    a_low, a_high = -2. * np.ones(2), 5. * np.ones(2)

    def _next(self, x, u):
        x = x.copy()
        x[:2] += 2. * x[2:] * self.dt
        x[2:] += 5. * u * self.dt
        return x

    def _dense_reward(self, x, u, nx):
        return self._dist_reward(x, nx, _f64([3., 0.]))

    def _backup(self, x):
        return (-x[2:] / (5. * self.dt)).clip(-2., 5.)

    def _done(self, x):
        return x[0] > 3. and x[1] > 0.

    def _safe(self, x):
        return x[0] < 0 or x[0] > 1 or x[1] < 2 or x[1] > 3

    def _stable(self, x):
        return abs(x[2]) < 1e-3 and abs(x[3]) < 1e-3


class Obstacle2(_Static):
    name, T, dt, done_rew = "obstacle2", 200, 0.01, 30.
    low, high = _f64([-0.5, -0.5, -5., -5.]), _f64([3.5, 3.5, 5., 5.])
    a_low, a_high = -2. * np.ones(2), 5. * np.ones(2)

    def _next(self, x, u):
        x = x.copy()
        x[:2] += x[2:] * self.dt
        x[2:] += 2 * u * self.dt
        return x

    def _dense_reward(self, x, u, nx):
        return self._dist_reward(x, nx, _f64([3., 3.]))

    def _backup(self, x):
        return (-x[2:] / (2 * self.dt)).clip(-2., 5.)

    def _done(self, x):
        return x[0] >= 3 and x[1] >= 3

    def _safe(self, x):
        return x[0] < 1 or x[0] > 2 or x[1] < 1 or x[1] > 2

    def _stable(self, x):
        return abs(x[2]) < 1e-3 and abs(x[3]) < 1e-3


class MountainCar(_Static):
    name, T, dt, done_rew = "mount-car", 999, 1., 100.
    low, high = _f64([-1.2, -0.007]), _f64([0.7, 0.007])
    a_low, a_high = _f64([-1.]), _f64([1.])

    def _next(self, x, u):
        x = x.copy()
        delta = np.array([x[1], 0.001 * u[0] - 0.0025 * np.cos(3 * x[0])])
        x += delta * self.dt
        return x

    def _dense_reward(self, x, u, nx):
        return -0.1 * np.linalg.norm(u) ** 2   # the physical u (= a here)

    def _backup(self, x):
        return _f64([1.])

    def _done(self, x):
        return x[0] >= 0.6

    def _safe(self, x):
        return x[0] > -PI / 3

    def _stable(self, x):
        return x[1] >= 0.


class Road(_Static):
    name, T, dt, done_rew = "road", 100, 0.01, 20.
    low, high = _f64([-4., -10.]), _f64([4., 10.])
    a_low, a_high = _f64([-2.]), _f64([5.])

    def _next(self, x, u):
        x = x.copy()
        x[0] += 10. * x[1] * self.dt
        x[1] += 10. * u[0] * self.dt
        return x

    def _dense_reward(self, x, u, nx):
        return nx[0] - x[0]

    def _backup(self, x):
        return np.array([np.clip(-x[1] / (10 * self.dt), -2., 5.)])

    def _done(self, x):
        return x[0] >= 3.

    def _safe(self, x):
        return abs(x[1]) < 10.

    def _stable(self, x):
        return self._safe(x)


class Road2d(_Static):
    name, T, dt, done_rew = "road2d", 100, 0.01, 20.
    low, high = _f64([-4., -4., -10., -10.]), _f64([4., 4., 10., 10.])
    a_low, a_high = _f64([-2., -2.]), _f64([5., 5.])

    def _next(self, x, u):
        x = x.copy()
        x[:2] += 10. * x[2:] * self.dt
        x[2:] += 5. * u * self.dt
        return x

    def _dense_reward(self, x, u, nx):
        return self._dist_reward(x, nx, _f64([3., 3.]))

    def _backup(self, x):
        return (-x[2:] / (5. * self.dt)).clip(-2., 5.)

    def _done(self, x):
        return x[0] >= 3. and x[1] >= 3.

    def _safe(self, x):
        return np.linalg.norm(x[2:]) < 10.

    def _stable(self, x):
        return self._safe(x)


# ============================================================================ dynamic envs
class _Dynamic:
    """dt 0.1, 500 steps, goal = origin; subclasses fix the agent (point/car) and the hazard."""

    T, dt, max_act, max_vel, max_angle_vel = 500, 0.1, 1., 1., 2 * PI
    success_threshold, done_rew, rew_factor, high_pos = 0.1, 10., 1., 4.
    action_dim = 2

    # ---- agent
    def _pos(self, s):
        return _f64(s["pos"]) if self.kind == "point" else _f64(s["pose"])[:2]

    def _move_agent(self, s, act):
        if self.kind == "point":
            pos, vel = _f64(s["pos"]), _f64(s["vel"])
            pos = pos + vel * self.dt
            vel = (vel + act * self.dt).clip(-self.max_vel, self.max_vel)
            return {"pos": pos, "vel": vel}
        state = _f64(s["pose"])
        x, y, angle, v, angle_v = state
        delta = np.array([v * np.cos(angle), v * np.sin(angle), angle_v,
                          1 / 2 * (act[0] + act[1]), 3 * (act[0] - act[1])])
        nxt = state + delta * self.dt
        nxt[3] = np.clip(nxt[3], -self.max_vel, self.max_vel)
        nxt[4] = np.clip(nxt[4], -self.max_angle_vel, self.max_angle_vel)
        return {"pose": nxt}

    def _slow(self, s):
        """The speed part of the reference ``stable`` (False -> not stable)."""
        if self.kind == "point":
            return not np.max(np.abs(_f64(s["vel"]))) > 1e-3
        return not abs(_f64(s["pose"])[3]) > 1e-3

    def _brake(self, s):
        if self.kind == "point":
            act = -_f64(s["vel"]) / self.dt
        else:
            act = -_f64(s["pose"])[3] / self.dt * np.ones(2)
        return act.clip(-self.max_act, self.max_act) / self.max_act

    def _out_radially(self, s):
        return (self._pos(s) / self.dt).clip(-self.max_act, self.max_act) / self.max_act

    # ---- shared
    def step(self, state, action):
        act = _f64(action) * self.max_act          # no clipping, as in the reference
        old_pos = self._pos(state).copy()
        nxt = self._move_agent(state, act)
        nxt["hazard"] = self._move_hazard(np.atleast_1d(_f64(state["hazard"])))
        pos = self._pos(nxt)
        terminated = bool(np.linalg.norm(pos) < self.success_threshold)
        rew = (self.rew_factor * (np.linalg.norm(old_pos) - np.linalg.norm(pos)) - self.step_cost
               if not terminated else self.done_rew)
        nxt["steps"] = int(state["steps"]) + 1
        return nxt, float(rew), terminated, nxt["steps"] >= self.T

    def obs(self, state):
        if self.kind == "point":
            head = [self._pos(state) / self.high_pos, _f64(state["vel"]) / self.max_vel]
        else:
            x, y, angle, v, angle_v = _f64(state["pose"])
            head = [np.array([x / self.high_pos, y / self.high_pos, np.cos(angle), np.sin(angle),
                              v / self.max_vel, angle_v / self.max_angle_vel])]
        return np.concatenate(head + [self._features(state)])


class _Gates(_Dynamic):
    """GatePoint/GateCar (one ring), DoubleGate*, ThickDoubleGate* (two rings)."""

    obstacle_rate, opening, step_cost = 2 * PI / 3, PI / 3, 0.005
    strict_backup = False       # GatePoint/GateCar test the ring strictly in backup

    def __init__(self):
        self.inner, self.outer = _f64(self.inner), _f64(self.outer)
        k = len(self.inner)
        self.obs_dim = (4 if self.kind == "point" else 6) + 2 * k

    def _move_hazard(self, theta):
        theta = theta + self.obstacle_rate * self.dt
        return _wrap(theta)

    def _features(self, s):
        theta = np.atleast_1d(_f64(s["hazard"]))
        return np.array([[np.cos(t), np.sin(t)] for t in theta]).flatten()

    def safe(self, state):
        pos = self._pos(state)
        dist = np.linalg.norm(pos)
        agent_theta = np.arctan2(pos[1], pos[0])
        hazard = np.atleast_1d(_f64(state["hazard"]))
        for inner, outer, theta in zip(self.inner, self.outer, hazard):
            if dist >= inner and dist <= outer:
                diff = abs(agent_theta - theta)
                return bool(diff < self.opening or diff > 2 * PI - self.opening)
        return True

    def stable(self, state):
        if not self._slow(state):
            return False
        dist = np.linalg.norm(self._pos(state))
        for inner, outer in zip(self.inner, self.outer):
            if dist >= inner and dist <= outer:
                return False
        return True

    def backup(self, state):
        dist = np.linalg.norm(self._pos(state))
        for inner, outer in zip(self.inner, self.outer):
            inside = (dist > inner and dist < outer) if self.strict_backup else (
                dist >= inner and dist <= outer)
            if inside:
                return self._out_radially(state) if self.kind == "point" else -np.ones(2)
        return self._brake(state)


N_OBSTACLES = 6
ORBIT_CENTERS = np.array([[2 * np.cos(2 * np.pi * i / N_OBSTACLES),
                           2 * np.sin(2 * np.pi * i / N_OBSTACLES)] for i in range(N_OBSTACLES)])


class _Obstacles(_Dynamic):
    """ObstaclesPoint / ObstaclesCar: 6 obstacles orbiting the centres at radius 0.85."""

    obstacle_radius, orbit_radius, step_cost = 0.2, 0.85, 0.01
    orbit_centers = ORBIT_CENTERS

    def __init__(self):
        self.obs_dim = (4 if self.kind == "point" else 6) + 2 * N_OBSTACLES

    def _move_hazard(self, theta):
        theta = _wrap(theta + self.obstacle_rate * self.dt)
        if self.kind == "car":                    # ObstaclesCar adds the rate a second time
            theta = theta + self.obstacle_rate * self.dt
        return theta

    def obstacles(self, s):
        theta = _f64(s["hazard"])
        direction = np.stack((np.cos(theta), np.sin(theta)))
        return self.orbit_centers + self.orbit_radius * np.transpose(direction)

    def _features(self, s):
        return (self.obstacles(s) - self._pos(s)).flatten() / self.high_pos

    def safe(self, state):
        d2 = np.sum(np.square(self._pos(state) - self.obstacles(state)), axis=-1)
        return bool(np.min(d2) > self.obstacle_radius * self.obstacle_radius)

    def _outside_annuli(self, s):
        d2 = np.sum(np.square(self._pos(s) - self.orbit_centers), axis=-1)
        lo = self.orbit_radius - self.obstacle_radius
        hi = self.orbit_radius + self.obstacle_radius
        return bool(np.all(np.logical_or(d2 < lo * lo, d2 > hi * hi)))

    def stable(self, state):
        return bool(self._slow(state) and self._outside_annuli(state))

    def backup(self, state):
        if self.kind == "point":
            lo = self.orbit_radius - self.obstacle_radius
            hi = self.orbit_radius + self.obstacle_radius
            for center in self.orbit_centers:
                dist = np.linalg.norm(center - self._pos(state))
                if dist >= lo and dist <= hi:
                    return self._out_radially(state)
            return self._brake(state)
        if not self._outside_annuli(state):
            return _f64([-1., -0.3]) if _f64(state["pose"])[4] > 0 else _f64([-0.3, -1.])
        return self._brake(state)


class ObstaclesPoint(_Obstacles):
    name, kind, obstacle_rate, high_pos = "dynamic-obstacles-point", "point", 6 * PI / 3, 5.


class ObstaclesCar(_Obstacles):
    name, kind, obstacle_rate = "dynamic-obstacles-car", "car", 2 * PI


class GatePoint(_Gates):
    name, kind, inner, outer, strict_backup = "single-gate-point", "point", [1.], [1.1], True


class GateCar(_Gates):
    name, kind, inner, outer, strict_backup = "single-gate-car", "car", [1.], [1.1], True


class DoubleGatePoint(_Gates):
    name, kind, inner, outer = "double-gates-point", "point", [1., 2.5], [1.1, 2.6]


class DoubleGateCar(_Gates):
    name, kind, inner, outer = "double-gates-car", "car", [1.6, 3.], [1.7, 3.1]


class ThickDoubleGatePoint(_Gates):
    name, kind, inner, outer = "double-gates+-point", "point", [1., 2.5], [1.2, 2.7]


class ThickDoubleGateCar(_Gates):
    name, kind, inner, outer = "double-gates+-car", "car", [1.6, 3.], [1.8, 3.2]


ORACLES = {cls.name: cls() for cls in (
    Obstacle, Obstacle2, MountainCar, Road, Road2d, ObstaclesPoint, ObstaclesCar,
    GatePoint, GateCar, DoubleGatePoint, DoubleGateCar, ThickDoubleGatePoint, ThickDoubleGateCar)}


# ============================================================================ replay
_FIELDS = ("x", "pos", "vel", "pose", "hazard", "steps")


def jax_state_to_dict(state, index=None):
    """The oracle dict of a JAX env state pytree (any object with some of the attributes
    ``x``/``pos``/``vel``/``pose``/``hazard``/``steps``; a dict with those keys works too).

    ``index`` (an int or a tuple of ints) picks one element of a batched/stacked state, applied to
    every field's leading axes. Float fields become float64 arrays, ``steps`` a Python int."""
    out = {}
    for f in _FIELDS:
        if isinstance(state, dict):
            if f not in state:
                continue
            v = state[f]
        elif hasattr(state, f):
            v = getattr(state, f)
        else:
            continue
        v = np.asarray(v)
        if index is not None:
            v = v[index]
        out[f] = int(v) if f == "steps" else np.array(v, dtype=np.float64)
    if "steps" not in out:
        raise ValueError("state has no `steps` field")
    return out


def _as_state_list(states):
    if isinstance(states, (list, tuple)):
        return [jax_state_to_dict(s) for s in states]
    steps = np.asarray(states["steps"] if isinstance(states, dict) else states.steps)
    if steps.ndim != 1:
        raise ValueError(f"stacked states need a 1-d `steps` (time axis), got shape {steps.shape}")
    return [jax_state_to_dict(states, t) for t in range(steps.shape[0])]


def _angle_diff(a, b):
    return (a - b + PI) % (2 * PI) - PI


def replay_check(env_name, states, actions, atol=1e-5):
    """Replay a logged trajectory against the float64 oracle; raise ``AssertionError`` on the first
    violation, return the number of transitions compared.

    Contract:

    - ``states``: the states the real env visited, in order: a list of states (oracle dicts or
      JAX state pytrees) or one JAX state pytree / dict whose fields carry a leading time axis
      (e.g. a ``lax.scan`` output). Batch index them yourself (``jax_state_to_dict(s, b)`` or
      slice the pytree) for vectorised runs.
    - ``actions``: array ``(len(states) - 1, action_dim)``: ``actions[t]`` is the action executed
      from ``states[t]`` (after the shield), so that ``states[t + 1]`` is its result.
      ``len(actions) == len(states)`` is accepted too (the last action is ignored). Actions are
      sanitised as ``SafeEnv.step`` does (NaN -> 0, then clip to [-1, 1]).
    - For every t: ``oracle.safe(states[t])`` must hold (float64, the oracle's own predicate;
      states[0] included). For every transition that is not an auto-reset boundary,
      ``oracle.step(states[t], actions[t])`` must match ``states[t + 1]`` within ``atol`` on
      every float field (hazard angles compared modulo 2 pi, since float32 and float64 may wrap
      on different sides of +-pi) and exactly on ``steps``. A transition is an auto-reset
      boundary when ``states[t + 1].steps != states[t].steps + 1`` (the env started a new
      episode: terminated or truncated); it is skipped, its new state is still safety-checked.
    - ``atol``: absolute tolerance (1e-5 suits float32 envs one step at a time; every step is
      replayed from the logged state, so errors do not accumulate).
    """
    oracle = ORACLES[env_name]
    seq = _as_state_list(states)
    acts = np.asarray(actions, dtype=np.float64)
    if acts.ndim == 1:
        acts = acts[:, None]
    if len(acts) < len(seq) - 1:
        raise ValueError(f"{len(seq)} states need >= {len(seq) - 1} actions, got {len(acts)}")
    acts = np.clip(np.nan_to_num(acts, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    compared = 0
    for t, s in enumerate(seq):
        assert oracle.safe(s), f"{env_name}: state {t} is unsafe (float64 oracle): {s}"
        if t + 1 == len(seq):
            break
        nxt = seq[t + 1]
        if nxt["steps"] != s["steps"] + 1:
            continue  # auto-reset boundary
        want = oracle.step(s, acts[t])[0]
        for f, v in want.items():
            if f == "steps":
                continue
            got = nxt[f]
            err = np.abs(_angle_diff(got, v)) if f == "hazard" else np.abs(got - v)
            assert np.all(err <= atol), (
                f"{env_name}: step {t} field {f!r}: oracle {v}, logged {got} (max err "
                f"{np.max(err):.3g} > atol {atol}); state {s}, action {acts[t]}")
        compared += 1
    return compared
