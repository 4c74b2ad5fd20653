"""single-gate, double-gates and double-gates+ with point and car dynamics (6 benchmarks).

The agent starts at radius ``init_dist`` (2 for single-gate, 4 for the double gates) and must
reach the origin (``norm(p) < 0.1``). Between start and goal lie one or two concentric rings
(walls) ``inner_i <= norm(p) <= outer_i``; each ring has a 120-degree opening centred on its own
angle ``hazard[i]``, which rotates at ``hazard_rate`` = 2 pi/3 rad/s (one turn in 3 s = 30 steps).

State (see `dmps_jax.envs.dynamics`): `PointState` (``pos``, ``vel``, ``hazard`` (k,), ``steps``)
for the point envs, `CarState` (``pose`` = (x, y, theta, v, omega), ``hazard`` (k,), ``steps``)
for the car envs; ``hazard[i]`` [rad] is the centre angle of ring i's opening, kept in
[-pi, pi] by the strict wrap (+-pi themselves are kept).

Predicates (all as the reference, GitHub ``arkobnrjee/dmps`` ``envs/*gate*.py``):

- ``is_safe``: for every ring with ``inner <= r <= outer`` (inclusive; ``r = norm(p)``), the agent
  must be in the opening: ``diff < opening or diff > 2 pi - opening`` with ``diff =
  abs(atan2(py, px) - hazard)``, *not* wrapped (``opening`` = pi/3, the half width). False for
  any non-finite state. Evaluated conservatively (`dmps_jax.envs.borders`): the radii are
  widened by a relative 2e-6 and the opening narrowed by 1e-5 rad on each side, so that a state
  called safe is safe under the exact real-number definition; `stable_core` keeps twice that
  margin clear of the rings. (The reference returns at the first ring that contains the agent; the
  default rings are disjoint, where "every ring" is the same. With user radii that overlap,
  every containing ring must be open here, the conservative reading.)
- ``reference_stable``: speed small (point ``max|v_i| <= 1e-3``, car ``|v| <= 1e-3``, omega
  ignored) and outside every ring (inclusive membership).
- ``backup_action``: inside a ring move out (point ``clip(p/dt, -1, 1)``, radially away from the
  origin per axis; car ``(-1, -1)``, full reverse), else brake (point ``clip(-v/dt, -1, 1)``, car
  both wheels ``clip(-v/dt, -1, 1)``). Ring membership here is strict ``inner < r < outer`` in
  GatePoint/GateCar and inclusive in the four double-gate envs (as the reference).

Known limit (as in the paper): safety is checked at the sample times only. A point moves up to
0.141 per step (a car 0.1) and a wall is 0.1 thick (double-gates+: 0.2), so a trajectory can jump
over a closed wall between two samples without any sampled state being unsafe. `is_safe_between`
(the shields' ``continuous=True`` option) bounds the whole step instead: per piece of the step,
the exact radius range of the agent's segment piece against each ring, or the range of the angle
between agent and opening centre against the opening (`_GateEnv._pieces_clear`).

Backup horizons (``backup_horizon``, the recoverability check's step cap; it rejects a state whose
backup is not stable by then, which is conservative). From the dynamics: braking from the top
speed takes 10 steps (0.1 per step per component), plus one step for `SafeEnv.is_stable` (the
successor must be at rest too); leaving a ring from anywhere inside first reverses an inward
speed of up to 1 (10 steps at the point's move-out acceleration, 1 per axis; 20 for the car's
full reverse from v = +1 to -1) and then brakes again, so about 20-35 steps. A car keeps its turn
rate while it reverses or brakes (equal wheel inputs leave omega unchanged), so a fast-turning car
can circle across a ring, alternating reverse and brake for much longer (up to 330 steps seen);
such states are mostly unsafe anyway (the wall sweeps every angle within 30 steps) and otherwise
rejected by the cap. The steps to stable measured on roll-out and uniform states, beside each
horizon: ``benchmarks/results/backup_horizons_cpu.md`` (``benchmarks/bench_backup_horizons.py``).

tests/test_envs_dynamic.py::test_backup_horizon_suffices checks on fresh roll-outs that every
state certifiable within twice the horizon is certified within it.
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
from flax import struct

from dmps_jax.envs.borders import ANGLE_MARGIN, REL_MARGIN
from dmps_jax.envs.compose import benchmark_class
from dmps_jax.envs.continuous.gates import GateContinuous
from dmps_jax.envs.dynamics import (
    CAR, POINT, Array, CarState, DynamicEnv, DynamicParams, Kinematics, PointState, f32,
)
from dmps_jax.envs.robust.gates import GateRobust

__all__ = [
    "GATE_BENCHMARKS", "GateBenchmark", "GateParams", "GatePoint", "GateCar", "DoubleGatePoint", "DoubleGateCar",
    "ThickDoubleGatePoint", "ThickDoubleGateCar", "PointState", "CarState",
]


@struct.dataclass
class GateParams(DynamicParams):
    """`DynamicParams` plus the rings: ``inner_radii``/``outer_radii`` (k,) [m] (float32 arrays;
    k is fixed by the env class) and ``opening`` [rad], the half width of each opening (pi/3).
    Defaults: gates ``hazard_rate`` 2 pi/3 rad/s, ``step_cost`` 0.005, ``high_pos`` 4."""

    inner_radii: Array = struct.field(
        default_factory=lambda: jnp.asarray([1.0], jnp.float32))
    outer_radii: Array = struct.field(
        default_factory=lambda: jnp.asarray([1.1], jnp.float32))
    opening: float = jnp.pi / 3


@dataclasses.dataclass(frozen=True)
class _GateEnv(GateRobust, GateContinuous, DynamicEnv):
    """The gate task of the six gate benchmarks (see the module docstring); each benchmark is
    this with its agent and a row of `GATE_BENCHMARKS` (`dmps_jax.envs.compose`)."""

    #: ring membership in ``backup_action``: strict (single gate) or inclusive (double gates)
    strict_backup: ClassVar[bool]
    default_inner: ClassVar[tuple[float, ...]]
    default_outer: ClassVar[tuple[float, ...]]
    default_init_dist: ClassVar[float]

    def default_params(self) -> GateParams:
        return GateParams(
            init_dist=self.default_init_dist,
            inner_radii=jnp.asarray(self.default_inner, jnp.float32),
            outer_radii=jnp.asarray(self.default_outer, jnp.float32),
            hazard_rate=2 * jnp.pi / 3, step_cost=0.005, high_pos=4.0)

    def param_ranges(self) -> dict[str, tuple[float, float]]:
        ranges = super().param_ranges()
        ranges.update(inner_radii=(0.05, 20.0), outer_radii=(0.05, 20.0), opening=(0.0, math.pi))
        return ranges

    def param_relations(self, params) -> list[str]:
        """Each ring has ``inner < outer``, and the start radius ``init_dist`` is clear of every
        ring by 1e-4 relative (so the reset state, at rest, is stable)."""
        out = super().param_relations(params)
        inner = np.asarray(params.inner_radii, np.float64)
        outer = np.asarray(params.outer_radii, np.float64)
        r0 = float(params.init_dist)
        for i, (lo, hi) in enumerate(zip(inner, outer)):
            if not lo < hi:
                out.append(f"ring {i}: inner_radii={lo:g} must be < outer_radii={hi:g}")
            elif lo * (1 - 1e-4) <= r0 <= hi * (1 + 1e-4):
                out.append(f"init_dist={r0:g} lies in (or within 1e-4 of) ring {i} "
                           f"[{lo:g}, {hi:g}]")
        return out

    # ---- geometry
    def _radius(self, state) -> Array:
        p = self._pos(state)
        return jnp.sqrt(p[0] * p[0] + p[1] * p[1])

    def _in_rings(self, state, params, strict: bool = False) -> Array:
        """(k,) bool: the agent is in ring i (``inner < r < outer`` if ``strict``, else
        ``inner <= r <= outer``)."""
        r = self._radius(state)
        if strict:
            return (params.inner_radii < r) & (r < params.outer_radii)
        return (params.inner_radii <= r) & (r <= params.outer_radii)

    def _near_rings(self, state, params, margin: float = REL_MARGIN) -> Array:
        """(k,) bool: ``r`` is in ring i widened outward by the relative ``margin`` on both
        radii, so that every state whose exact radius lies in the (real-number) ring is
        included."""
        r = self._radius(state)
        return ((params.inner_radii * f32(1.0 - margin) <= r)
                & (r <= params.outer_radii * f32(1.0 + margin)))

    def _in_openings(self, state, params) -> Array:
        """(k,) bool: the agent's polar angle is within the opening of ring i (no wrapping),
        with `ANGLE_MARGIN` to spare on each side (float32 ``atan2`` and ``pi/3`` round)."""
        p = self._pos(state)
        diff = jnp.abs(jnp.arctan2(p[1], p[0]) - state.hazard)
        opening = f32(params.opening)
        return ((diff < opening - f32(ANGLE_MARGIN))
                | (diff > f32(2 * jnp.pi) - opening + f32(ANGLE_MARGIN)))

    # ---- contract
    def is_safe(self, state, params) -> Array:
        ok = ~self._near_rings(state, params) | self._in_openings(state, params)
        return jnp.all(ok) & self._finite(state)

    def stable_core(self, state, params) -> Array:
        """`reference_stable` with the rings widened twice as much as in `is_safe`, so that no
        rounding can put a stable (resting) state inside `is_safe`'s widened ring."""
        return (self._speed_small(state, params)
                & ~jnp.any(self._near_rings(state, params, 2 * REL_MARGIN))
                & self._finite(state))

    def reference_stable(self, state, params) -> Array:
        return (self._speed_small(state, params) & ~jnp.any(self._in_rings(state, params))
                & self._finite(state))

    def backup_action(self, state, params) -> Array:
        inside = jnp.any(self._in_rings(state, params, strict=self.strict_backup))
        out = self.kinematics.move_out(state, params, self.car_out_actions)
        return jnp.where(inside, out, self._brake(state, params)).astype(jnp.float32)

    def _features(self, state, params) -> Array:
        """``(cos t1, sin t1, cos t2, sin t2, ...)`` of the gate angles."""
        h = state.hazard
        return jnp.stack([jnp.cos(h), jnp.sin(h)], axis=-1).reshape(-1)

# ---------------------------------------------------------------------------- the benchmarks

@dataclasses.dataclass(frozen=True)
class GateBenchmark:
    """One gate benchmark's constants (a row of `GATE_BENCHMARKS`): ``name`` and
    ``reference_class`` (the reference code's class, also the class's name here), the agent
    (`POINT` or `CAR`), the rings ``((inner, outer), ...)`` [m], the start radius
    ``init_dist`` [m], ``strict_backup`` (ring membership in ``backup_action``: strict for the
    single gate, inclusive for the double gates, as the reference), ``backup_horizon`` and a
    line on how it was chosen (the measurements: the module docstring's link)."""

    name: str
    reference_class: str
    kinematics: Kinematics
    rings: tuple[tuple[float, float], ...]
    init_dist: float
    strict_backup: bool
    backup_horizon: int
    horizon_note: str


GATE_BENCHMARKS = (
    GateBenchmark("single-gate-point", "GatePoint", POINT, ((1.0, 1.1),), 2.0, True, 50,
                  "point: brake <= 10 steps, leave the ring <= ~20"),
    GateBenchmark("single-gate-car", "GateCar", CAR, ((1.0, 1.1),), 2.0, True, 80,
                  "car: brake <= 10 steps, leave the ring by full reverse <= ~30"),
    GateBenchmark("double-gates-point", "DoubleGatePoint", POINT, ((1.0, 1.1), (2.5, 2.6)), 4.0,
                  False, 50, "point: as single-gate"),
    GateBenchmark("double-gates-car", "DoubleGateCar", CAR, ((1.6, 1.7), (3.0, 3.1)), 4.0, False,
                  80, "car: as single-gate"),
    GateBenchmark("double-gates+-point", "ThickDoubleGatePoint", POINT,
                  ((1.0, 1.2), (2.5, 2.7)), 4.0, False, 50,
                  "point: the 0.2 wide rings take a few steps longer"),
    GateBenchmark("double-gates+-car", "ThickDoubleGateCar", CAR, ((1.6, 1.8), (3.0, 3.2)), 4.0,
                  False, 80, "car: as single-gate, the 0.2 wide rings a few steps longer"),
)


def _gate_class(row: GateBenchmark) -> type:
    k = len(row.rings)
    rings = " and ".join(f"[{a:g}, {b:g}]" for a, b in row.rings)
    title = row.name.rsplit("-", 1)[0]
    state = "PointState" if row.kinematics is POINT else "CarState"
    doc = (f"{title}, {row.kinematics.name}: ring{'s' if k > 1 else ''} {rings}, start radius "
           f"{row.init_dist:g} (`{state}`).\n\n    backup_horizon {row.backup_horizon}: "
           f"{row.horizon_note} (see the module docstring).")
    return benchmark_class(
        _GateEnv, __name__, row.reference_class, doc, name=row.name, kinematics=row.kinematics,
        obs_dim=row.kinematics.head_dim + 2 * k, backup_horizon=row.backup_horizon,
        n_hazards=k, strict_backup=row.strict_backup,
        default_inner=tuple(a for a, _ in row.rings), default_outer=tuple(b for _, b in row.rings),
        default_init_dist=row.init_dist)


(GatePoint, GateCar, DoubleGatePoint, DoubleGateCar, ThickDoubleGatePoint,
 ThickDoubleGateCar) = (_gate_class(row) for row in GATE_BENCHMARKS)
