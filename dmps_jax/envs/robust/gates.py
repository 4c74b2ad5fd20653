"""Robust certification of the gate benchmarks' rings, `GateRobust` (``docs/robust.md``)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dmps_jax.envs.borders import ANGLE_MARGIN, REL_MARGIN
from dmps_jax.envs.continuous import POS_REL
from dmps_jax.envs.dynamics import f32
from dmps_jax.envs.robust import box_polar_range, box_radius_range
from dmps_jax.envs.robust.dynamic import DynamicRobust

Array = jax.Array


class GateRobust(DynamicRobust):
    """Boxes against the rotating rings of `dmps_jax.envs.gates`: which boxes miss a ring or
    lie in its opening, which the backup moves out of or brakes in."""

    def _box_radii(self, plo, phi):
        """``(rmin, rmax, scale)`` of the position box: exact radius range and a bound of the
        coordinates' magnitude."""
        rmin, rmax = box_radius_range(plo, phi, jnp.zeros((1, 2), jnp.float32))
        scale = jnp.maximum(jnp.max(jnp.abs(plo)), jnp.max(jnp.abs(phi)))
        return rmin[0], rmax[0], scale

    def box_is_safe(self, lo, hi, params) -> Array:
        """Per ring: the box's radius range misses the ring widened as in `is_safe` (plus
        ``POS_REL * scale``), or its polar-angle range lies inside the opening (narrowed as in
        `is_safe`, plus the position rounding seen as an angle, which grows as ``1/rmin``)."""
        plo, phi = self.agent_vector(lo)[:2], self.agent_vector(hi)[:2]
        rmin, rmax, scale = self._box_radii(plo, phi)
        pos_tol = f32(POS_REL) * scale
        off_ring = ((rmax < params.inner_radii * f32(1.0 - REL_MARGIN) - pos_tol)
                    | (rmin > params.outer_radii * f32(1.0 + REL_MARGIN) + pos_tol))
        centre, half = box_polar_range(plo, phi)
        diff = centre - lo.hazard
        two_pi = f32(2 * jnp.pi)
        diff = diff - two_pi * jnp.round(diff / two_pi)
        ang_tol = f32(2 * ANGLE_MARGIN) + pos_tol / jnp.maximum(rmin, f32(1e-30))
        in_opening = jnp.abs(diff) + half < f32(params.opening) - ang_tol
        return jnp.all(off_ring | in_opening) & self._finite(lo) & self._finite(hi)

    def _box_region_clear(self, plo, phi, scale, params, factor: float = 1.0) -> Array:
        rmin, rmax, _ = self._box_radii(plo, phi)
        tol = f32(factor * POS_REL) * scale
        inner = params.inner_radii * f32(1.0 - factor * REL_MARGIN)
        outer = params.outer_radii * f32(1.0 + factor * REL_MARGIN)
        return jnp.all((rmax < inner - tol) | (rmin > outer + tol))

    def _box_backup_modes(self, lo, hi, params):
        """Move out where the whole box lies inside a ring, brake where it lies outside every
        ring, with a tolerance of ``1e-6`` of the radii (float32 ``norm`` is within 2.5 units
        in the last place)."""
        plo, phi = self.agent_vector(lo)[:2], self.agent_vector(hi)[:2]
        rmin, rmax, scale = self._box_radii(plo, phi)
        t = f32(1e-6) * (scale + params.outer_radii)
        surely_out = jnp.any((rmin > params.inner_radii + t) & (rmax < params.outer_radii - t))
        surely_brake = jnp.all((rmax < params.inner_radii - t) | (rmin > params.outer_radii + t))
        return surely_out, surely_brake
