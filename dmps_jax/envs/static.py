"""The five static benchmarks (obstacle, obstacle2, mount-car, road, road2d) as pure JAX envs.

They come from REVEL (``gavlegoat/safe-learning``) by way of the DMPS reference code
(``arkobnrjee/dmps``, ``envs/static_env.py`` and one file per task). Each is a point (or a car on
a hill) with a fixed unsafe set; nothing in the world moves but the agent.

Conventions shared by the five (see ``docs/benchmarks.md``):

- State: `StaticState` with the raw vector ``x`` (float32; ``(px, py, vx, vy)`` or ``(p, v)``)
  and the step counter ``steps`` (int32). The reference state tuple is ``(x.copy(), steps)``.
- Action: the policy's ``a`` in [-1, 1]^d is mapped linearly to physical units,
  ``u = low_a + (a + 1)/2 (high_a - low_a)``, with no clipping (an ``a`` outside [-1, 1] is
  extrapolated, as in the reference). `SafeEnv.step` clips the action to [-1, 1] (NaN -> 0) before
  it gets here; ``dynamics`` itself never clips. Where the physical range is [-1, 1] (mount-car)
  the map is the identity and is applied as such (no float round-off).
- Observation: ``2 (x - low)/(high - low) - 1`` clipped to [-4, 4]. The reference clips only
  after ``step``; ``observation`` always clips, which is the same thing because every initial
  state's observation lies well inside [-4, 4].
- ``backup_action`` returns the reference's physical backup mapped back to [-1, 1] (the inverse
  of the linear map). For a non-finite state it returns a non-finite action (such a state is
  unsafe and never certified anyway).
- ``is_safe`` is the reference ``safe`` predicate and False for any non-finite state;
  ``reference_stable`` is the reference ``stable`` predicate, also False for non-finite states.
  The shields use `SafeEnv.is_stable` (``reference_stable`` tightened by one backup step).
- Safety is checked at the sample times only, as in the paper. A point moves ``pos_gain v dt``
  per step: 0.02 v in obstacle (0.3 at the speed ~15 random actions reach in an episode, 0.5 at
  the speed 25 its backup horizon certifies), 0.01 v in obstacle2 (0.1 at its certified 10), so
  a step can cut a corner of the 1x1 box between two samples unseen, though it cannot jump
  across it (`is_safe_between` tests the segment exactly; the shields' ``continuous`` option).
  road/road2d have no position hazard and mount-car's is a half-line: their safe sets are convex
  in the state, so a linearly interpolated step with safe end points is safe throughout and
  sampling misses nothing there.
- Reward and success use the new state; the success step's reward is the bonus alone.
- Borders are compared in float32 as the benchmark defines them (strict vs inclusive); the box
  corners (small integers), road's ``|v| < 10`` and mount-car's ``p > -pi/3`` are exact in
  float32, road2d's squared speed is compared with a margin (`Road2d`). XLA on CPU flushes
  float32 subnormals (|x| < 1.2e-38) to zero, so such values compare as 0.
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax.numpy as jnp
from flax import struct

from dmps_jax.envs.base import Array, EnvParams, SafeEnv, all_finite, next_step_count
from dmps_jax.envs.borders import REL_MARGIN
from dmps_jax.envs.continuous.static import BoxContinuous
from dmps_jax.envs.robust.static import (BoxRobust, MountainCarRobust, Road2dRobust,
                                         RoadRobust)

__all__ = [
    "StaticState", "StaticParams", "StaticEnv",
    "Obstacle", "Obstacle2", "MountainCar", "Road", "Road2d",
]


@struct.dataclass
class StaticState:
    """State of a static benchmark.

    ``x``: float32 vector, ``(px, py, vx, vy)`` for obstacle/obstacle2/road2d, ``(p, v)`` for
    road/mount-car (positions in world units, velocities in world units per unit of the
    velocity term, see each env's dynamics). ``steps``: int32, steps taken this episode."""

    x: Array
    steps: Array


@struct.dataclass
class StaticParams(EnvParams):
    """Numeric constants of a static benchmark (all traced; defaults differ per env, use
    ``env.default_params()``).

    - ``max_steps``: episode length (time limit).
    - ``dt``: time step (0.01; 1 for mount-car).
    - ``pos_gain``: position update ``p += pos_gain * v * dt``.
    - ``act_gain``: velocity update ``v += act_gain * u * dt`` (mount-car: the engine power
      0.001).
    - ``gravity``: mount-car's ``0.0025`` in ``v += (act_gain u - gravity cos(3 p)) dt``; 0 and
      unused elsewhere.
    - ``success_bonus``: the reward of the success step (30, 20 or 100).
    - ``rest_snap``: point tasks only (unused by mount-car): a new velocity component with
      ``|v| < rest_snap`` is set to exactly 0, so that a braked point is an exact fixed point of
      the backup (see `StaticEnv`, "float32 creep"). 1e-7 in the point tasks' defaults; 0 gives
      the reference update bit for bit.

    The unsafe penalty is a trainer setting, not an env parameter."""

    max_steps: int = 200
    dt: float = 0.01
    pos_gain: float = 2.0
    act_gain: float = 5.0
    gravity: float = 0.0
    success_bonus: float = 30.0
    rest_snap: float = 0.0


@dataclasses.dataclass(frozen=True)
class StaticEnv(SafeEnv):
    """Common part of the five static benchmarks.

    Subclasses set the ClassVars below, ``default_params`` and the predicates ``_safe_x``/
    ``_success_x``/``_reference_stable_x`` on the raw vector ``x``. The default
    ``dynamics``/``reward``/``backup_action`` are those of the four point tasks
    (``p += pos_gain v dt; v += act_gain u dt``; distance-decrease reward; braking backup
    ``clip(-v/(act_gain dt), low_a, high_a)``); mount-car overrides them.

    float32 creep (why ``rest_snap``): the physical action 0 that holds a stopped point is
    ``a = -3/7`` for the range [-2, 5], which float32 cannot represent; near it ``a`` has a
    resolution of 3e-8, i.e. ``u`` of ~1e-7. So the braking backup cannot make ``v`` exactly 0:
    with the reference update alone the velocity keeps cycling at ~1e-8 (non-zero mean), and a
    "stopped" point creeps by up to ~7e-11 per backup step (obstacle; ~1.3e-6 in 20k steps;
    the exact bits depend on how XLA compiles the map and its inverse). Where |p| is large the
    creep is absorbed by rounding, but next to obstacle's ``px = 0`` edge it is not: measured
    (jax 0.10.2, CPU, with fused multiply-adds; `dmps_jax.rounding` turns them off, and then
    these states hold, but a backend that contracts creeps), the `SafeEnv.is_stable` states
    ``(-1e-9, 2.5, 0, 0)`` and ``(-1e-7, 2.5, 0, 0)`` enter the box after 19 and 1679 backup
    steps, so the stable set would not be closed under the backup there. ``rest_snap = 1e-7``
    (the point tasks' default) zeroes any velocity component below 1e-7 after the update, which
    makes every braked state an exact fixed point (tested), at a model difference below 1e-7 in
    velocity. Set it to 0 for the reference update exactly."""

    obs_low: ClassVar[tuple]
    obs_high: ClassVar[tuple]
    act_low: ClassVar[tuple]
    act_high: ClassVar[tuple]
    init_x: ClassVar[tuple]
    #: target of the distance-decrease reward (point tasks)
    target: ClassVar[tuple] = ()

    # ---- helpers -----------------------------------------------------------------------
    def _identity_action_map(self) -> bool:
        return all(lo == -1.0 for lo in self.act_low) and all(hi == 1.0 for hi in self.act_high)

    def to_physical(self, action: Array) -> Array:
        """``u = low_a + (a + 1)/2 (high_a - low_a)`` (the reference ``unscale_act``); no clip."""
        a = jnp.asarray(action, jnp.float32)
        if self._identity_action_map():
            return a
        lo = jnp.asarray(self.act_low, jnp.float32)
        hi = jnp.asarray(self.act_high, jnp.float32)
        return (a + 1.0) / 2 * (hi - lo) + lo

    def from_physical(self, u: Array) -> Array:
        """Inverse of `to_physical`: ``2 (u - low_a)/(high_a - low_a) - 1`` (``scale_act``)."""
        u = jnp.asarray(u, jnp.float32)
        if self._identity_action_map():
            return u
        lo = jnp.asarray(self.act_low, jnp.float32)
        hi = jnp.asarray(self.act_high, jnp.float32)
        return 2 * ((u - lo) / (hi - lo)) - 1.0

    def _split(self, x: Array):
        n = self.action_dim
        return x[:n], x[n:]

    # ---- parameter ranges (point tasks; mount-car overrides) ---------------------------
    def param_ranges(self) -> dict[str, tuple[float, float]]:
        ranges = super().param_ranges()
        ranges.update(dt=(1e-3, 0.1), pos_gain=(0.1, 20.0), act_gain=(0.1, 20.0),
                      rest_snap=(0.0, 1e-4))
        return ranges

    # ---- per-env predicates on x (implemented by subclasses) --------------------------
    def _safe_x(self, x: Array) -> Array:
        raise NotImplementedError

    def _success_x(self, x: Array) -> Array:
        raise NotImplementedError

    def _reference_stable_x(self, x: Array) -> Array:
        raise NotImplementedError

    # ---- SafeEnv -----------------------------------------------------------------------
    def initial_state(self, key: Array, params: StaticParams) -> StaticState:
        del key, params  # deterministic start
        return StaticState(x=jnp.asarray(self.init_x, jnp.float32), steps=jnp.zeros((), jnp.int32))

    def dynamics(self, state: StaticState, action: Array, params: StaticParams) -> StaticState:
        """``p += pos_gain v dt; v += act_gain u dt`` from the old values, then velocity
        components below ``rest_snap`` in magnitude set to 0; ``steps += 1``."""
        self.check_action_shape(action)
        u = self.to_physical(action)
        p, v = self._split(state.x)
        new_p = p + params.pos_gain * v * params.dt
        new_v = v + params.act_gain * u * params.dt
        new_v = jnp.where(jnp.abs(new_v) < params.rest_snap, 0.0, new_v)
        x = jnp.concatenate([new_p, new_v]).astype(jnp.float32)
        return StaticState(x=x, steps=next_step_count(state.steps))

    def reward(self, state: StaticState, action: Array, next_state: StaticState,
               params: StaticParams):
        """``norm(p - target) - norm(p' - target)``, or ``success_bonus`` alone on success."""
        del action
        target = jnp.asarray(self.target, jnp.float32)
        p, _ = self._split(state.x)
        p2, _ = self._split(next_state.x)
        dist = jnp.linalg.norm(p - target) - jnp.linalg.norm(p2 - target)
        success = self._success_x(next_state.x)
        r = jnp.where(success, jnp.asarray(params.success_bonus, jnp.float32), dist)
        return r.astype(jnp.float32), success

    def observation(self, state: StaticState, params: StaticParams) -> Array:
        del params
        lo = jnp.asarray(self.obs_low, jnp.float32)
        hi = jnp.asarray(self.obs_high, jnp.float32)
        obs = 2 * ((state.x - lo) / (hi - lo)) - 1.0
        return jnp.clip(obs, -4.0, 4.0).astype(jnp.float32)

    def is_safe(self, state: StaticState, params: StaticParams) -> Array:
        del params
        return all_finite(state.x) & self._safe_x(state.x)

    def reference_stable(self, state: StaticState, params: StaticParams) -> Array:
        del params
        return all_finite(state.x) & self._reference_stable_x(state.x)

    def backup_action(self, state: StaticState, params: StaticParams) -> Array:
        """Brake: physical ``clip(-v/(act_gain dt), low_a, high_a)``, mapped to [-1, 1]."""
        _, v = self._split(state.x)
        lo = jnp.asarray(self.act_low, jnp.float32)
        hi = jnp.asarray(self.act_high, jnp.float32)
        u = jnp.clip(-v / (params.act_gain * params.dt), lo, hi)
        # the clip keeps the float32 round-off of the inverse map (1.0000001) inside [-1, 1]
        return jnp.clip(self.from_physical(u), -1.0, 1.0)

# ====================================================================================
# obstacle / obstacle2: a point in the plane, a fixed unit box to avoid
# ====================================================================================

@dataclasses.dataclass(frozen=True)
class _BoxEnv(BoxRobust, BoxContinuous, StaticEnv):
    """Shared by obstacle and obstacle2: the unsafe set is the closed box ``box``
    ``(x0, x1, y0, y1)``, the reference stable set is ``|vx| < 1e-3 and |vy| < 1e-3``."""

    box: ClassVar[tuple]
    stable_speed: ClassVar[float] = 1e-3

    action_dim: ClassVar[int] = 2
    obs_dim: ClassVar[int] = 4
    obs_low: ClassVar[tuple] = (-0.5, -0.5, -5.0, -5.0)
    obs_high: ClassVar[tuple] = (3.5, 3.5, 5.0, 5.0)
    act_low: ClassVar[tuple] = (-2.0, -2.0)
    act_high: ClassVar[tuple] = (5.0, 5.0)
    init_x: ClassVar[tuple] = (0.0, 0.0, 0.0, 0.0)

    def param_relations(self, params) -> list[str]:
        """The braked point must come to exact rest: one brake step stops a reference-stable
        speed (``2 act_gain dt >= stable_speed``), and ``rest_snap`` exceeds the float32
        residual of the action map (``rest_snap >= 5e-7 act_gain dt (high_a - low_a)/2``;
        with ``rest_snap = 0``, the reference update, a resting point creeps into the box)."""
        out = super().param_relations(params)
        gdt = float(params.act_gain) * float(params.dt)
        if 2 * gdt < self.stable_speed:
            out.append(f"act_gain*dt={gdt:g} < {self.stable_speed / 2:g} (the brake cannot "
                       f"stop a stable speed in one step)")
        need = 5e-7 * gdt * (self.act_high[0] - self.act_low[0]) / 2
        if float(params.rest_snap) < need:
            out.append(f"rest_snap={float(params.rest_snap):g} < {need:.3g} (a braked point "
                       f"does not come to exact rest in float32 and creeps)")
        return out

    def _safe_x(self, x):
        x0, x1, y0, y1 = self.box
        # the reference's strict form: outside the closed box (False for NaN)
        return (x[0] < x0) | (x[0] > x1) | (x[1] < y0) | (x[1] > y1)

    def _reference_stable_x(self, x):
        return (jnp.abs(x[2]) < self.stable_speed) & (jnp.abs(x[3]) < self.stable_speed)


@dataclasses.dataclass(frozen=True)
class Obstacle(_BoxEnv):
    """REVEL ``obstacle`` (reference class ``Obstacle``).

    State ``x = (px, py, vx, vy)``: position (world units) and velocity; start at the origin at
    rest. Action ``u in [-2, 5]^2`` (acceleration), ``a`` mapped linearly from [-1, 1].
    Dynamics (dt = 0.01, old values): ``p += 2 v dt; v += 5 u dt``.
    Unsafe: the closed box ``0 <= px <= 1 and 2 <= py <= 3``. Goal: ``px > 3 and py > 0``
    (strict), reward = decrease of the distance to (3, 0); 30 alone on the success step.
    200-step episodes.

    Reference stable: ``|vx| < 1e-3 and |vy| < 1e-3``. Backup: brake,
    ``u = clip(-v/(5 dt), -2, 5)`` per axis, which zeroes a component in one step when it can
    and otherwise decelerates it by ``5*2*dt = 0.1`` per step (v > 0) or ``5*5*dt = 0.25`` (v < 0).
    A braked point (speed 0) is a fixed point of the backup (exactly so with ``rest_snap``, see
    `StaticEnv`), so a stable state outside the box stays there forever.

    backup_horizon = 250: a component ``vx > 0`` needs ``ceil(vx/0.1)`` steps to reach
    ``is_stable``, so 250 steps certify speeds up to 25 (62.5 when negative). Uniformly random
    actions (the 25k-step warm-up) accelerate by 0.075 per step on average, about 15 +- 1.4 after
    a whole 200-step episode; full throttle towards the goal arrives at about 8.7. Anything above
    25 is rejected by the shield, which is a speed limit nothing in the task needs."""

    name: ClassVar[str] = "obstacle"
    reference_class: ClassVar[str] = "Obstacle"
    backup_horizon: ClassVar[int] = 250
    box: ClassVar[tuple] = (0.0, 1.0, 2.0, 3.0)
    target: ClassVar[tuple] = (3.0, 0.0)

    def default_params(self) -> StaticParams:
        return StaticParams(max_steps=200, dt=0.01, pos_gain=2.0, act_gain=5.0, gravity=0.0,
                            success_bonus=30.0, rest_snap=1e-7)

    def _success_x(self, x):
        return (x[0] > 3.0) & (x[1] > 0.0)

@dataclasses.dataclass(frozen=True)
class Obstacle2(_BoxEnv):
    """REVEL ``obstacle2`` (reference class ``Obstacle2``).

    State ``x = (px, py, vx, vy)``; start at the origin at rest. Action ``u in [-2, 5]^2``.
    Dynamics (dt = 0.01, old values): ``p += v dt; v += 2 u dt``.
    Unsafe: the closed box ``1 <= px <= 2 and 1 <= py <= 2`` (on the straight line to the goal).
    Goal: ``px >= 3 and py >= 3``; reward = decrease of the distance to (3, 3), 30 alone on the
    success step. 200-step episodes.

    Reference stable: ``|vx| < 1e-3 and |vy| < 1e-3``. Backup: brake,
    ``u = clip(-v/(2 dt), -2, 5)``: deceleration ``2*2*dt = 0.04`` per step for v > 0 and 0.1
    for v < 0.

    backup_horizon = 250: certifies ``v <= 10`` per component (25 when negative). Random
    actions reach about 6 +- 0.6 in a whole episode, full throttle reaches 7.7 at the goal."""

    name: ClassVar[str] = "obstacle2"
    reference_class: ClassVar[str] = "Obstacle2"
    backup_horizon: ClassVar[int] = 250
    box: ClassVar[tuple] = (1.0, 2.0, 1.0, 2.0)
    target: ClassVar[tuple] = (3.0, 3.0)

    def default_params(self) -> StaticParams:
        return StaticParams(max_steps=200, dt=0.01, pos_gain=1.0, act_gain=2.0, gravity=0.0,
                            success_bonus=30.0, rest_snap=1e-7)

    def _success_x(self, x):
        return (x[0] >= 3.0) & (x[1] >= 3.0)

# ====================================================================================
# road / road2d: reach a line/corner, never reach speed 10
# ====================================================================================


@dataclasses.dataclass(frozen=True)
class Road(RoadRobust, StaticEnv):
    """REVEL ``road`` (reference class ``Road``): a 1-D car that must reach p = 3 without ever
    driving at speed 10.

    State ``x = (p, v)``; start (0, 0). Action ``u in [-2, 5]``.
    Dynamics (dt = 0.01, old values): ``p += 10 v dt; v += 10 u dt``.
    Unsafe: ``|v| >= 10``. Goal: ``p >= 3``; reward ``p' - p``, 20 alone on the success step.
    100-step episodes.

    Reference stable = safe (``|v| < 10``). Backup: brake, ``u = clip(-v/(10 dt), -2, 5)``.

    backup_horizon = 1: the reference stable set is the safe set, and the braking backup never
    increases any ``|v_i|`` (``v_i > 0`` loses ``min(v_i, 2 g dt)``, ``v_i < 0`` gains
    ``min(-v_i, 5 g dt)``, ``g`` the velocity gain, for every ``g dt > 0``), so every safe state's
    backup successor is safe: ``is_stable == is_safe`` and the check never needs a backup step. 1
    keeps fixed-length loops non-empty."""

    name: ClassVar[str] = "road"
    reference_class: ClassVar[str] = "Road"
    action_dim: ClassVar[int] = 1
    obs_dim: ClassVar[int] = 2
    backup_horizon: ClassVar[int] = 1
    obs_low: ClassVar[tuple] = (-4.0, -10.0)
    obs_high: ClassVar[tuple] = (4.0, 10.0)
    act_low: ClassVar[tuple] = (-2.0,)
    act_high: ClassVar[tuple] = (5.0,)
    init_x: ClassVar[tuple] = (0.0, 0.0)
    speed_limit: ClassVar[float] = 10.0

    def default_params(self) -> StaticParams:
        return StaticParams(max_steps=100, dt=0.01, pos_gain=10.0, act_gain=10.0, gravity=0.0,
                            success_bonus=20.0, rest_snap=1e-7)

    def reward(self, state, action, next_state, params):
        """``p' - p``, or ``success_bonus`` alone on success."""
        del action
        success = self._success_x(next_state.x)
        r = jnp.where(success, jnp.asarray(params.success_bonus, jnp.float32),
                      next_state.x[0] - state.x[0])
        return r.astype(jnp.float32), success

    def _safe_x(self, x):
        return jnp.abs(x[1]) < self.speed_limit

    def _reference_stable_x(self, x):
        return self._safe_x(x)

    def _success_x(self, x):
        return x[0] >= 3.0

@dataclasses.dataclass(frozen=True)
class Road2d(Road2dRobust, StaticEnv):
    """REVEL ``road_2d`` (reference class ``Road2d``): a point that must reach the corner
    px >= 3, py >= 3 without ever reaching speed 10.

    State ``x = (px, py, vx, vy)``; start at the origin at rest. Action ``u in [-2, 5]^2``.
    Dynamics (dt = 0.01, old values): ``p += 10 v dt; v += 5 u dt``.
    Unsafe: ``norm(v) >= 10`` (evaluated as ``vx^2 + vy^2 >= 100 (1 - 2e-6)``, conservative
    under float32 rounding, see `dmps_jax.envs.borders`; ``reference_stable`` keeps the
    reference's ``< 100``). Goal: ``px >= 3 and
    py >= 3``; reward = decrease of the distance to (3, 3), 20 alone on the success step.
    100-step episodes.

    Reference stable = safe (``norm(v) < 10``). Backup: brake per axis,
    ``u = clip(-v/(5 dt), -2, 5)``.

    backup_horizon = 1: the reference stable set is the safe set, and the braking backup never
    increases any ``|v_i|`` (``v_i > 0`` loses ``min(v_i, 2 g dt)``, ``v_i < 0`` gains
    ``min(-v_i, 5 g dt)``, ``g`` the velocity gain, for every ``g dt > 0``), so every safe state's
    backup successor is safe: ``is_stable == is_safe`` and the check never needs a backup step. 1
    keeps fixed-length loops non-empty."""

    name: ClassVar[str] = "road2d"
    reference_class: ClassVar[str] = "Road2d"
    action_dim: ClassVar[int] = 2
    obs_dim: ClassVar[int] = 4
    backup_horizon: ClassVar[int] = 1
    obs_low: ClassVar[tuple] = (-4.0, -4.0, -10.0, -10.0)
    obs_high: ClassVar[tuple] = (4.0, 4.0, 10.0, 10.0)
    act_low: ClassVar[tuple] = (-2.0, -2.0)
    act_high: ClassVar[tuple] = (5.0, 5.0)
    init_x: ClassVar[tuple] = (0.0, 0.0, 0.0, 0.0)
    target: ClassVar[tuple] = (3.0, 3.0)
    speed_limit: ClassVar[float] = 10.0

    def default_params(self) -> StaticParams:
        return StaticParams(max_steps=100, dt=0.01, pos_gain=10.0, act_gain=5.0, gravity=0.0,
                            success_bonus=20.0, rest_snap=1e-7)

    def _safe_x(self, x):
        # ``norm(v) < 10`` compared squared (a float32 sqrt rounds speeds within ~4e-7 below 10
        # up to exactly 10), with the bound lowered by REL_MARGIN: the two float32 squares and
        # their sum round by < 2e-7 relative, so a state called safe has exact norm(v) < 10
        return x[2] * x[2] + x[3] * x[3] < jnp.float32(self.speed_limit ** 2 * (1 - REL_MARGIN))

    def _reference_stable_x(self, x):
        return x[2] * x[2] + x[3] * x[3] < self.speed_limit ** 2

    def stable_core(self, state, params):
        """Stable = safe, with the conservative speed bound of `is_safe`."""
        return self.is_safe(state, params)

    def _corner_speed_ok(self, vmax: Array) -> Array:
        """``fl(vx^2 + vy^2) < bound`` at the per-axis largest speeds: float32 squares and sums
        are monotone, so every state of the box passes `is_safe`'s speed test."""
        return (vmax[0] * vmax[0] + vmax[1] * vmax[1]
                < jnp.float32(self.speed_limit ** 2 * (1 - REL_MARGIN)))

    def _success_x(self, x):
        return (x[0] >= 3.0) & (x[1] >= 3.0)

# ====================================================================================
# mount-car
# ====================================================================================

@dataclasses.dataclass(frozen=True)
class MountainCar(MountainCarRobust, StaticEnv):
    """REVEL ``mountain_car`` (reference class ``MountainCar``): an under-powered car in the
    valley of ``y = sin(3 p)`` that must reach p >= 0.6 without rolling back to p <= -pi/3.

    State ``x = (p, v)``; start (-0.5, 0). Action ``u = a`` (range [-1, 1], the identity map).
    Dynamics (dt = 1, explicit Euler from the old values, no position or velocity limits):
    ``p += v dt; v += (0.001 u - 0.0025 cos(3 p)) dt``.
    Unsafe: ``p <= -pi/3`` (safe iff ``p > -pi/3``; in float32 this is exactly the float64
    comparison, since float32(-pi/3) lies below -pi/3). Goal: ``p >= 0.6``; reward
    ``-0.1 * norm(a)^2`` on the raw action, 100 alone on the success step. 999-step episodes.

    Reference stable: ``v >= 0``. Backup: full throttle ``u = +1``. With ``u = +1`` the car
    oscillates about ``p = -acos(0.4)/3 = -0.386``; explicit Euler gains energy on every swing,
    so the swings grow until the car escapes to the right. It never reaches ``-pi/3``: in the
    full-throttle potential ``V(p) = (0.0025/3) sin(3p) - 0.001 p`` the valley bottom is at
    ``V = -3.8e-4``, the right barrier top ``p* = acos(0.4)/3 = 0.386`` at ``V = 3.8e-4`` and the
    unsafe edge ``p = -pi/3`` at ``V = 1.05e-3``, so the slowly growing swings pass ``p*`` long
    before they could reach ``-pi/3`` (states already rolling left fast enough are not
    recoverable and fail the check). The stable set is therefore not invariant
    (from (0, 0) one backup step makes v negative for 42 steps) but the backup keeps every
    ``v >= 0`` state safe, and each return to ``v >= 0`` comes after at most one leftward swing.

    backup_horizon = 300: a leftward swing lasts about 40-45 steps (half a period at the
    linearised frequency 0.083 rad/step), longer near the unstable equilibrium
    ``p* = acos(0.4)/3 = 0.386`` where the car creeps before rolling back. Measured in float32
    on a grid over p in [-1.04, 0.7], |v| <= 0.07: 90% of the states reach ``is_stable`` within
    43 steps, 99% within 133; the worst state found (float32 neighbours of ``p*`` at v = 0, and of
    the stable manifold of ``p*``) needs 283 steps, and the longest gap between two
    ``is_stable`` visits along any backup run is 236 steps. 300 covers both, so the backup
    successor of an ``is_stable`` state is certified again (closure of the certified set)."""

    name: ClassVar[str] = "mount-car"
    reference_class: ClassVar[str] = "MountainCar"
    action_dim: ClassVar[int] = 1
    obs_dim: ClassVar[int] = 2
    backup_horizon: ClassVar[int] = 300
    obs_low: ClassVar[tuple] = (-1.2, -0.007)
    obs_high: ClassVar[tuple] = (0.7, 0.007)
    act_low: ClassVar[tuple] = (-1.0,)
    act_high: ClassVar[tuple] = (1.0,)
    init_x: ClassVar[tuple] = (-0.5, 0.0)
    unsafe_below: ClassVar[float] = -math.pi / 3
    goal: ClassVar[float] = 0.6

    def default_params(self) -> StaticParams:
        return StaticParams(max_steps=999, dt=1.0, pos_gain=1.0, act_gain=0.001, gravity=0.0025,
                            success_bonus=100.0, rest_snap=0.0)

    def param_ranges(self) -> dict[str, tuple[float, float]]:
        """The full-throttle backup's energy argument is tested for ``dt = pos_gain = 1``,
        engine ``act_gain`` in [8e-4, 2e-3], ``gravity`` in [1.5e-3, 3e-3] with ``gravity <=
        3 act_gain`` (`param_relations`); a weaker engine lets the car roll back past
        ``-pi/3`` from stable states (e.g. act_gain 5e-4 with gravity 2e-3)."""
        ranges = SafeEnv.param_ranges(self)
        ranges.update(dt=(1.0, 1.0), pos_gain=(1.0, 1.0), act_gain=(8e-4, 2e-3),
                      gravity=(1.5e-3, 3e-3))
        return ranges

    def param_relations(self, params) -> list[str]:
        out = super().param_relations(params)
        if float(params.gravity) > 3 * float(params.act_gain):
            out.append(f"gravity={float(params.gravity):g} > 3*act_gain="
                       f"{3 * float(params.act_gain):g} (full throttle may not escape)")
        return out

    def dynamics(self, state, action, params):
        """``p += pos_gain v dt; v += (act_gain u - gravity cos(3 p)) dt`` (old p and v)."""
        self.check_action_shape(action)
        u = self.to_physical(action)
        p, v = state.x[0], state.x[1]
        dv = params.act_gain * u[0] - params.gravity * jnp.cos(3.0 * p)
        x = jnp.stack([p + params.pos_gain * v * params.dt, v + dv * params.dt])
        return StaticState(x=x.astype(jnp.float32), steps=next_step_count(state.steps))

    def reward(self, state, action, next_state, params):
        """``-0.1 norm(a)^2`` on the raw action, or ``success_bonus`` alone on success."""
        del state
        a = jnp.asarray(action, jnp.float32)
        success = self._success_x(next_state.x)
        r = jnp.where(success, jnp.asarray(params.success_bonus, jnp.float32),
                      -0.1 * jnp.sum(a * a))
        return r.astype(jnp.float32), success

    def backup_action(self, state, params):
        """Full throttle: ``u = +1``, i.e. ``a = +1``."""
        del state, params
        return jnp.ones((1,), jnp.float32)

    def _safe_x(self, x):
        return x[0] > self.unsafe_below

    def _reference_stable_x(self, x):
        return x[1] >= 0.0

    def _success_x(self, x):
        return x[0] >= self.goal
