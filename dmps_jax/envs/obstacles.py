"""dynamic-obstacles with point and car dynamics (2 benchmarks).

Six obstacles (discs of radius ``obstacle_radius`` = 0.2) orbit six centres ``c_i`` at radius 2
around the origin (angles 2 pi i/6) on circles of radius ``orbit_radius`` = 0.85:
``o_i = c_i + 0.85 (cos hazard_i, sin hazard_i)``. The agent starts at radius 4 and must reach
the origin (``norm(p) < 0.1``). Adjacent annuli overlap (centres 2 apart, annulus outer radius
1.05), so the six annuli form a closed band the agent has to cross.

State (see `dmps_jax.envs.dynamics`): ObstaclesPoint `PointState` (``pos``, ``vel``, ``hazard``
(6,), ``steps``); ObstaclesCar `CarState` (``pose`` = (x, y, theta, v, omega), ``hazard`` (6,),
``steps``); ``hazard[i]`` [rad] is obstacle i's angle on its orbit.

Hazard motion: ObstaclesPoint ``t += 2 pi dt`` then the strict wrap (0.2 pi per step);
ObstaclesCar, as its reference ``step``, ``t += 2 pi dt``, wrap, ``t += 2 pi dt`` again (0.4 pi per
step, effective rate 4 pi; an angle can sit up to 0.2 pi above pi). ``hazard_rate`` is the
parameter (2 pi for both); the double update is fixed by the class (``double_hazard_update``).

Predicates (as the reference, ``envs/obstacles_{point,car}.py``):

- ``is_safe``: ``min_i sum((p - o_i)**2) > obstacle_radius * obstacle_radius`` (so a squared
  distance ``<= 0.2*0.2`` is unsafe); False for any non-finite state. Evaluated conservatively
  (`dmps_jax.envs.borders`): the radius is widened by 1e-5, which covers the float32 rounding of
  the obstacle positions and of the distance; `stable_core` keeps 3e-5 clear of the annuli.
- ``reference_stable``: speed small (point ``max|v_i| <= 1e-3``, car ``|v| <= 1e-3``) and outside
  every annulus an obstacle can reach: ``all_i (d2_i < lo*lo or d2_i > hi*hi)`` with ``d2_i =
  sum((p - c_i)**2)``, ``lo = orbit_radius - obstacle_radius``, ``hi = orbit_radius +
  obstacle_radius`` (computed in that order, in float32).
- ``backup_action``: ObstaclesPoint: if ``lo <= norm(c_i - p) <= hi`` for some i (unsquared) move
  out ``clip(p/dt, -1, 1)`` (away from the *world* origin, per axis), else brake
  ``clip(-v/dt, -1, 1)``. ObstaclesCar: if
  the squared annulus test of ``reference_stable`` fails, turn-reverse ``(-1, -0.3)`` if
  ``omega > 0`` else ``(-0.3, -1)``, else brake (both wheels ``clip(-v/dt, -1, 1)``).

Known limit (as in the paper): safety is checked at the sample times only. ObstaclesPoint
obstacles move 0.525 per step (chord of 0.2 pi on radius 0.85), ObstaclesCar obstacles 1.0 (0.4
pi), against a 0.4 diameter, and a point agent moves up to 0.141: an obstacle can pass through
the agent between two samples without any sampled state being unsafe. `is_safe_between` (the
shields' ``continuous=True`` option) bounds the whole step instead: per piece of the step, a
Lipschitz bound of each agent-obstacle distance, or the piece's distance range to the orbit centre
against the annulus (`_ObstaclesEnv._pieces_clear`).

Backup horizons (``backup_horizon``, the recoverability check's step cap; it rejects a state whose
backup is not stable by then, which is conservative). From the dynamics: braking takes at most 10
steps (+1 for `SafeEnv.is_stable`); an annulus is 0.4 wide but the six overlap, and the point's
move-out pushes away from the *world* origin (diagonally, 1 per axis), so leaving the band from
its inner side means reversing an inward speed (10 steps) and crossing up to ~2 of overlapping
annuli (~15-20 steps at 0.1-0.14 per step), then braking: ~45 steps. The car's turn-reverse
accelerates at only 0.065 per step (15 steps to v = -1) along its (wobbling) heading, which can
cross several annuli, braking whenever it is between them: ~50 steps, occasionally more.
The steps to stable measured on roll-out and uniform states, beside each horizon:
``benchmarks/results/backup_horizons_cpu.md`` (``benchmarks/bench_backup_horizons.py``).

tests/test_envs_dynamic.py::test_backup_horizon_suffices checks on fresh roll-outs that every
state certifiable within twice the horizon is certified within it.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
from flax import struct

from dmps_jax.envs.borders import DIST_MARGIN, STABLE_DIST_FACTOR
from dmps_jax.envs.continuous.obstacles import ObstaclesContinuous
from dmps_jax.envs.dynamics import (
    CAR, POINT, Array, CarState, DynamicEnv, DynamicParams, Kinematics, PointState, f32,
)
from dmps_jax.envs.robust.dynamic import CarRobust, PointRobust
from dmps_jax.envs.robust.obstacles import ObstaclesRobust

__all__ = ["ObstaclesParams", "ObstaclesPoint", "ObstaclesCar", "PointState", "CarState",
           "ORBIT_CENTERS"]

N_OBSTACLES = 6
#: the reference orbit centres, computed in float64 as the reference, stored as float32
ORBIT_CENTERS = np.array([[2 * np.cos(2 * np.pi * i / N_OBSTACLES),
                           2 * np.sin(2 * np.pi * i / N_OBSTACLES)]
                          for i in range(N_OBSTACLES)]).astype(np.float32)


@struct.dataclass
class ObstaclesParams(DynamicParams):
    """`DynamicParams` plus ``orbit_centers`` (6, 2) [m], ``orbit_radius`` [m] (0.85) and
    ``obstacle_radius`` [m] (0.2). Defaults: ``hazard_rate`` 2 pi rad/s, ``step_cost`` 0.01,
    ``init_dist`` 4, ``high_pos`` 5 (ObstaclesPoint) or 4 (ObstaclesCar)."""

    orbit_centers: Array = struct.field(default_factory=lambda: jnp.asarray(ORBIT_CENTERS))
    orbit_radius: float = 0.85
    obstacle_radius: float = 0.2


@dataclasses.dataclass(frozen=True)
class _ObstaclesEnv(ObstaclesRobust, ObstaclesContinuous, DynamicEnv):
    """Shared implementation of the two dynamic-obstacles benchmarks."""

    n_hazards: ClassVar[int] = N_OBSTACLES
    default_high_pos: ClassVar[float]

    def default_params(self) -> ObstaclesParams:
        return ObstaclesParams(init_dist=4.0, hazard_rate=2 * jnp.pi, step_cost=0.01,
                               high_pos=self.default_high_pos)

    def param_ranges(self) -> dict[str, tuple[float, float]]:
        ranges = super().param_ranges()
        ranges.update(orbit_centers=(-20.0, 20.0), orbit_radius=(0.05, 5.0),
                      obstacle_radius=(0.01, 2.0))
        return ranges

    def param_relations(self, params) -> list[str]:
        """The start circle (radius ``init_dist`` about the origin) is clear of every annulus
        an obstacle can reach, by 1e-4 (so the reset state, at rest, is stable)."""
        out = super().param_relations(params)
        r0 = float(params.init_dist)
        lo = float(params.orbit_radius) - float(params.obstacle_radius) - 1e-4
        hi = float(params.orbit_radius) + float(params.obstacle_radius) + 1e-4
        for i, c in enumerate(np.asarray(params.orbit_centers, np.float64).reshape(-1, 2)):
            d = float(np.hypot(c[0], c[1]))
            if not (d + r0 < lo or abs(d - r0) > hi):
                out.append(f"the start circle init_dist={r0:g} meets obstacle {i}'s annulus")
        return out

    # ---- geometry
    def obstacles(self, state, params) -> Array:
        """(6, 2) obstacle centres ``c_i + orbit_radius (cos t_i, sin t_i)``."""
        direction = jnp.stack([jnp.cos(state.hazard), jnp.sin(state.hazard)], axis=-1)
        return params.orbit_centers + params.orbit_radius * direction

    def _annulus_bounds(self, params):
        lo = f32(params.orbit_radius) - f32(params.obstacle_radius)
        hi = f32(params.orbit_radius) + f32(params.obstacle_radius)
        return lo, hi

    def _outside_annuli(self, state, params, margin: float = 0.0) -> Array:
        """The squared annulus test of the reference ``stable``: all_i d2_i < lo*lo or > hi*hi,
        with each annulus widened by ``margin`` [m] on both sides (0: the reference test)."""
        d2 = jnp.sum(jnp.square(self._pos(state) - params.orbit_centers), axis=-1)
        lo, hi = self._annulus_bounds(params)
        if margin:
            lo = jnp.maximum(lo - f32(margin), 0.0)
            hi = hi + f32(margin)
        return jnp.all((d2 < lo * lo) | (d2 > hi * hi))

    # ---- contract
    def is_safe(self, state, params) -> Array:
        """Every obstacle farther than ``obstacle_radius + DIST_MARGIN`` (squared test)."""
        d2 = jnp.sum(jnp.square(self._pos(state) - self.obstacles(state, params)), axis=-1)
        r = f32(params.obstacle_radius) + f32(DIST_MARGIN)
        return (jnp.min(d2) > r * r) & self._finite(state)

    def reference_stable(self, state, params) -> Array:
        return (self._speed_small(state, params) & self._outside_annuli(state, params)
                & self._finite(state))

    def stable_core(self, state, params) -> Array:
        """`reference_stable` with every annulus widened by ``STABLE_DIST_FACTOR *
        DIST_MARGIN``: a resting state there stays safe under `is_safe` for every obstacle
        angle."""
        return (self._speed_small(state, params)
                & self._outside_annuli(state, params, STABLE_DIST_FACTOR * DIST_MARGIN)
                & self._finite(state))

    def _scale(self, pa, pb, params) -> Array:
        """A bound of the agent's and the obstacles' coordinates' magnitude."""
        orbit = jnp.max(jnp.abs(params.orbit_centers)) + f32(params.orbit_radius)
        return jnp.maximum(jnp.maximum(jnp.max(jnp.abs(pa)), jnp.max(jnp.abs(pb))), orbit)

    def _features(self, state, params) -> Array:
        """``(o_i - p) / high_pos``, row-major ``((o_0 - p)_x, (o_0 - p)_y, (o_1 - p)_x, ...)``."""
        rel = self.obstacles(state, params) - self._pos(state)
        return rel.reshape(-1) / params.high_pos


@dataclasses.dataclass(frozen=True)
class ObstaclesPoint(PointRobust, _ObstaclesEnv):
    """dynamic-obstacles, point (`PointState`): obstacles at 2 pi rad/s, ``high_pos`` 5.

    backup_horizon 90: brake <= 10 steps, leave the overlapping annuli ~45 (see the module
    docstring)."""

    name: ClassVar[str] = "dynamic-obstacles-point"
    reference_class: ClassVar[str] = "ObstaclesPoint"
    obs_dim: ClassVar[int] = 16
    backup_horizon: ClassVar[int] = 90
    kinematics: ClassVar[Kinematics] = POINT
    default_high_pos: ClassVar[float] = 5.0

    def backup_action(self, state, params) -> Array:
        """Move out if ``lo <= norm(c_i - p) <= hi`` for some i (the reference's unsquared
        test), else brake. (Where the unsquared and the squared test of ``reference_stable``
        disagree, on a one-ulp sliver at ``lo``, no state is stable: `stable_core` keeps
        3e-5 clear of every annulus, so every stable state brakes.)"""
        lo, hi = self._annulus_bounds(params)
        dist = jnp.sqrt(jnp.sum(jnp.square(params.orbit_centers - state.pos), axis=-1))
        inside = jnp.any((dist >= lo) & (dist <= hi))
        out = self.kinematics.move_out(state, params, self.car_out_actions)
        return jnp.where(inside, out, self._brake(state, params)).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class ObstaclesCar(CarRobust, _ObstaclesEnv):
    """dynamic-obstacles, car (`CarState`): obstacles move 2 x 2 pi dt per step (the reference's
    double update), ``high_pos`` 4.

    backup_horizon 200: turn-reverse out of the band and brake, ~50 steps typically, more for a
    heading that wobbles across several annuli (see the module docstring)."""

    name: ClassVar[str] = "dynamic-obstacles-car"
    reference_class: ClassVar[str] = "ObstaclesCar"
    obs_dim: ClassVar[int] = 18
    backup_horizon: ClassVar[int] = 200
    kinematics: ClassVar[Kinematics] = CAR
    double_hazard_update: ClassVar[bool] = True
    default_high_pos: ClassVar[float] = 4.0

    #: turn against the turn rate while reversing: ``omega > 0`` / ``omega <= 0``
    car_out_actions: ClassVar[tuple] = ((-1.0, -0.3), (-0.3, -1.0))

    def backup_action(self, state, params) -> Array:
        """Inside an annulus (the squared test of ``reference_stable``) reverse while turning
        against the turn rate (`car_out_actions`), else brake."""
        inside = ~self._outside_annuli(state, params)
        turn = self.kinematics.move_out(state, params, self.car_out_actions)
        return jnp.where(inside, turn, self._brake(state, params)).astype(jnp.float32)
