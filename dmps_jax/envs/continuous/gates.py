"""Continuous-time safety of the gate benchmarks' steps against the rotating rings,
`GateContinuous` (``docs/continuous_time.md``)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dmps_jax.envs.borders import ANGLE_MARGIN, REL_MARGIN
from dmps_jax.envs.continuous import POS_REL, interpolate, segment_radius_range
from dmps_jax.envs.continuous.dynamic import DynamicContinuous
from dmps_jax.envs.dynamics import f32

Array = jax.Array


class GateContinuous(DynamicContinuous):
    """The pieces of a step that provably miss every ring of `dmps_jax.envs.gates` or pass
    through its opening."""

    def _pieces_clear(self, state, next_state, params, t) -> Array:
        """Per piece ``[ta, tb]`` (consecutive instants of the grid ``t``) and ring: the agent's radius range on its segment
        piece (exact min/max distance of a segment to the origin) misses the ring widened as in
        `is_safe`, or the angle between agent and opening centre stays inside the opening. The
        angle range: the agent's polar angle sweeps monotonically from its value at ``ta`` by
        the signed angle between the piece's end points (a segment that does not pass through
        the origin turns by less than pi), the gate's angle by ``sweep (tb - ta)``; their
        difference lies in an interval of centre ``c`` and half width ``w``, inside the opening
        when ``|c| + w`` is below the narrowed half width. A piece that comes close to the origin
        gets an angle tolerance that grows as ``1/rmin`` (the position rounding seen as an angle)
        and only its radius range can prove it."""
        pa, pb = self._pos(state), self._pos(next_state)
        q = interpolate(pa, pb, t)
        qa, qb, ta, tb = q[:-1], q[1:], t[:-1], t[1:]
        scale = self._scale(pa, pb, params)
        pos_tol = f32(POS_REL) * scale
        rmin, _ = segment_radius_range(qa, qb)
        off_ring = self._region_clear(qa, qb, scale, params)
        phi_a = jnp.arctan2(qa[:, 1], qa[:, 0])
        turn = jnp.arctan2(qa[:, 0] * qb[:, 1] - qa[:, 1] * qb[:, 0],
                           qa[:, 0] * qb[:, 0] + qa[:, 1] * qb[:, 1])
        sweep = self._hazard_sweep(params)
        haz_a = state.hazard[None, :] + ta[:, None] * sweep
        dh = ((tb - ta) * sweep)[:, None]
        lo = jnp.minimum(turn, 0.0)[:, None] - jnp.maximum(dh, 0.0)
        hi = jnp.maximum(turn, 0.0)[:, None] - jnp.minimum(dh, 0.0)
        centre = phi_a[:, None] - haz_a + 0.5 * (lo + hi)
        two_pi = f32(2 * jnp.pi)
        centre = centre - two_pi * jnp.round(centre / two_pi)
        half = 0.5 * (hi - lo)
        ang_tol = (f32(2 * ANGLE_MARGIN)
                   + pos_tol / jnp.maximum(rmin, f32(1e-30)))[:, None]
        in_opening = jnp.abs(centre) + half < f32(params.opening) - ang_tol
        return jnp.all(off_ring | in_opening, axis=1)

    def _region_clear(self, qa, qb, scale, params, factor: float = 1.0) -> Array:
        """The piece's radius range (`segment_radius_range`) misses ring i widened by
        ``factor`` times (``REL_MARGIN`` relative + ``POS_REL * scale`` absolute)."""
        rmin, rmax = segment_radius_range(qa, qb)
        tol = f32(factor * POS_REL) * scale
        inner = params.inner_radii * f32(1.0 - factor * REL_MARGIN)
        outer = params.outer_radii * f32(1.0 + factor * REL_MARGIN)
        return ((rmax[:, None] < inner[None, :] - tol)
                | (rmin[:, None] > outer[None, :] + tol))
