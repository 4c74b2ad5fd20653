"""Continuous-time safety of the dynamic-obstacles benchmarks' steps, `ObstaclesContinuous`
(``docs/continuous_time.md``)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dmps_jax.envs.borders import DIST_MARGIN
from dmps_jax.envs.continuous import POS_REL, interpolate, segment_radius_range
from dmps_jax.envs.continuous.dynamic import DynamicContinuous
from dmps_jax.envs.dynamics import f32

Array = jax.Array


class ObstaclesContinuous(DynamicContinuous):
    """The pieces of a step that keep provably clear of every orbiting obstacle of
    `dmps_jax.envs.obstacles`."""

    def _pieces_clear(self, state, next_state, params, t) -> Array:
        """Per piece ``[ta, tb]`` (consecutive instants of the grid ``t``): a Lipschitz bound of the agent-obstacle
        distance. Over the step (t in [0, 1]) the agent moves by ``d = p' - p`` and obstacle i
        by ``orbit_radius * sweep`` along its arc, so ``f_i(t) = |p(t) - o_i(t)|`` changes at
        most at ``L = |d| + orbit_radius |sweep|`` and ``min f_i >= (f_i(ta) + f_i(tb) - L (tb -
        ta)) / 2`` on the piece. The piece is clear when that exceeds the radius widened by
        ``DIST_MARGIN`` and the position rounding, or when the piece lies outside obstacle i's
        annulus altogether (`_region_clear`)."""
        pa, pb = self._pos(state), self._pos(next_state)
        sweep = self._hazard_sweep(params)
        scale = self._scale(pa, pb, params)

        q = interpolate(pa, pb, t)                                       # (n + 1, 2)
        # cos/sin of h_i + t sweep by the addition formulas (a few float32 ulps, far below
        # DIST_MARGIN): 6 + (n + 1) evaluations instead of 6 (n + 1)
        ch, sh = jnp.cos(state.hazard)[None, :], jnp.sin(state.hazard)[None, :]
        ct, st = jnp.cos(t * sweep)[:, None], jnp.sin(t * sweep)[:, None]
        o = params.orbit_centers[None] + f32(params.orbit_radius) * jnp.stack(
            [ch * ct - sh * st, sh * ct + ch * st], axis=-1)            # (n + 1, 6, 2)
        dist = jnp.sqrt(jnp.sum(jnp.square(q[:, None, :] - o), axis=-1))
        lip = (jnp.sqrt(jnp.sum(jnp.square(pb - pa)))
               + f32(params.orbit_radius) * jnp.abs(sweep)) * f32(1.0 + 1e-5)
        bound = 0.5 * (dist[:-1] + dist[1:] - (lip * (t[1:] - t[:-1]))[:, None])
        need = f32(params.obstacle_radius) + f32(DIST_MARGIN) + f32(POS_REL) * scale
        region = self._region_clear(q[:-1], q[1:], scale, params)
        return jnp.all((bound > need) | region, axis=1)

    def _region_clear(self, qa, qb, scale, params, factor: float = 1.0) -> Array:
        """The piece's distance range to orbit centre i (`segment_radius_range` about
        ``c_i``) misses the annulus ``[orbit - radius, orbit + radius]`` widened by ``factor``
        times (``DIST_MARGIN + POS_REL * scale``)."""
        c = params.orbit_centers                                          # (6, 2)
        ra, rb = qa[:, None, :] - c[None], qb[:, None, :] - c[None]      # (n, 6, 2)
        dmin, dmax = segment_radius_range(ra.reshape(-1, 2), rb.reshape(-1, 2))
        dmin, dmax = dmin.reshape(ra.shape[:2]), dmax.reshape(ra.shape[:2])
        lo, hi = self._annulus_bounds(params)
        tol = f32(factor) * (f32(DIST_MARGIN) + f32(POS_REL) * scale)
        return (dmax < lo - tol) | (dmin > hi + tol)
