"""Robust certification of the dynamic-obstacles benchmarks, `ObstaclesRobust`
(``docs/robust.md``)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dmps_jax.envs.borders import DIST_MARGIN
from dmps_jax.envs.continuous import POS_REL
from dmps_jax.envs.dynamics import f32
from dmps_jax.envs.robust import box_radius_range
from dmps_jax.envs.robust.dynamic import DynamicRobust

Array = jax.Array


class ObstaclesRobust(DynamicRobust):
    """Boxes against the orbiting obstacles of `dmps_jax.envs.obstacles`: which boxes keep
    clear of every obstacle and of the annuli their orbits sweep."""

    def box_is_safe(self, lo, hi, params) -> Array:
        """The position box's distance to every obstacle exceeds the radius widened as in
        `is_safe`, plus ``POS_REL * scale``."""
        plo, phi = self.agent_vector(lo)[:2], self.agent_vector(hi)[:2]
        dmin, _ = box_radius_range(plo, phi, self.obstacles(lo, params))
        need = (f32(params.obstacle_radius) + f32(DIST_MARGIN)
                + f32(POS_REL) * self._scale(plo, phi, params))
        return jnp.all(dmin > need) & self._finite(lo) & self._finite(hi)

    def _box_region_clear(self, plo, phi, scale, params, factor: float = 1.0) -> Array:
        dmin, dmax = box_radius_range(plo, phi, params.orbit_centers)
        lo, hi = self._annulus_bounds(params)
        tol = f32(factor) * (f32(DIST_MARGIN) + f32(POS_REL) * jnp.maximum(
            scale, self._scale(plo, phi, params)))
        return jnp.all((dmax < lo - tol) | (dmin > hi + tol))

    def _box_backup_modes(self, lo, hi, params):
        """Move out where the whole box lies in some annulus, brake where it misses all, with
        a tolerance of ``1e-6`` of the magnitudes (the float32 distances)."""
        plo, phi = self.agent_vector(lo)[:2], self.agent_vector(hi)[:2]
        dmin, dmax = box_radius_range(plo, phi, params.orbit_centers)
        a_lo, a_hi = self._annulus_bounds(params)
        t = f32(1e-6) * self._scale(plo, phi, params)
        surely_out = jnp.any((dmin > a_lo + t) & (dmax < a_hi - t))
        surely_brake = jnp.all((dmax < a_lo - t) | (dmin > a_hi + t))
        return surely_out, surely_brake
