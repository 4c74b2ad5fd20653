"""Continuous-time safety of one model step: sound bounds over the motion between two samples.

The envs' `is_safe` judges the sampled states only. `SafeEnv.is_safe_between(state, next_state,
params)` judges the whole motion of one model step instead, as the Euler model defines it: the
agent's position moves on the straight segment from its old to its new position (the point at its
old velocity, the car along its old heading at its old speed, the static point tasks at
``pos_gain`` times the old velocity), while the hazards move continuously at their known rates
(gate angles and obstacle orbit angles grow linearly in time, unwrapped). The methods here are the
building blocks of those predicates; each returns True only when it *proves* the property, and
an inconclusive bound counts as not safe. Derivation and limits: ``docs/continuous_time.md``.

Each env family's predicates live in their own module and the env classes compose them as
mixins: `dmps_jax.envs.continuous.dynamic` (the dynamic benchmarks' `is_safe_between` and
`rests_clear`), ``.gates`` and ``.obstacles`` (the pieces against rings and orbiting obstacles),
``.static`` (obstacle and obstacle2's box); the other envs keep `SafeEnv`'s default (both end
points safe: exact where the safe set is convex and the motion linear).

Pieces with static shapes: the step ``t in [0, 1]`` (in units of ``dt``) is cut into `PIECES`
equal pieces on a grid of ``PIECES + 1`` instants; the per-instant quantities (positions,
distances, angles) are computed once on the grid and each piece's bound uses its two end
instants. Both bounds used here are monotone under splitting (a piece's Lipschitz bound is never
above its halves', and an interval bound of a piece contains its halves'), so a coarse pass
followed by splitting the inconclusive pieces would reach the same verdict as the fine grid at
the same static cost under ``vmap``; the grid is that refinement, evaluated directly.

Float32 rounding: the piece end points, distances and angles are computed in float32 from
float32 states. The bounds are widened by `POS_REL` times the size of the positions involved
(covers the rounding of the interpolated positions, ~2 units in the last place, and of the
distance formulas) on top of the env's own border margins (`dmps_jax.envs.borders`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

#: relative margin on positions and distances along the interpolated motion: 1e-6 of the
#: largest coordinate magnitude is ~8 float32 units in the last place, against ~2-4 for the
#: interpolation ``p + t (p' - p)`` and the distance formulas
POS_REL = 1e-6
#: pieces per step (a power of two, so the grid instants are exact in float32)
PIECES = 32


def grid(n: int = PIECES) -> Array:
    """(n + 1,) float32 instants ``k / n`` of the step, the ends of ``n`` equal pieces."""
    return jnp.arange(n + 1, dtype=jnp.float32) / jnp.float32(n)


def interpolate(pa: Array, pb: Array, t: Array) -> Array:
    """(n, 2) points ``pa + t (pb - pa)`` of the segment from ``pa`` to ``pb``."""
    return pa[None, :] + t[:, None] * (pb - pa)[None, :]


def segment_radius_range(qa: Array, qb: Array) -> tuple[Array, Array]:
    """Exact (up to rounding) ``(min, max)`` of ``norm(q)`` over each segment ``qa_j -> qb_j``
    (arrays (n, 2)): the maximum is at an end point (the norm is convex), the minimum at the
    projection of the origin clipped to the segment."""
    e = qb - qa
    ee = jnp.sum(e * e, axis=-1)
    s = jnp.where(ee > 0, -jnp.sum(qa * e, axis=-1) / jnp.where(ee > 0, ee, 1.0), 0.0)
    closest = qa + jnp.clip(s, 0.0, 1.0)[:, None] * e
    rmin = jnp.sqrt(jnp.sum(closest * closest, axis=-1))
    rmax = jnp.maximum(jnp.sqrt(jnp.sum(qa * qa, axis=-1)), jnp.sqrt(jnp.sum(qb * qb, axis=-1)))
    return rmin, rmax


def segment_clear_of_box(pa: Array, pb: Array, box: tuple[float, float, float, float],
                         scale: Array) -> Array:
    """True iff the segment ``pa -> pb`` provably misses the closed box ``(x0, x1, y0, y1)``.

    Separating-axis test: two convex sets are disjoint iff their projections on some axis are;
    for a segment and an axis-aligned box the candidates are the x axis, the y axis and the
    segment's normal. Any axis that separates the projections proves disjointness, so the float32
    normal need not be exact; the x and y tests compare float32 values with the box's small
    integers (exact), the normal test keeps ``POS_REL * scale * |n|_1`` to spare (the rounding of
    the four dot products). ``scale`` bounds the magnitude of the coordinates involved."""
    x0, x1, y0, y1 = (jnp.float32(v) for v in box)
    sep_x = (jnp.maximum(pa[0], pb[0]) < x0) | (jnp.minimum(pa[0], pb[0]) > x1)
    sep_y = (jnp.maximum(pa[1], pb[1]) < y0) | (jnp.minimum(pa[1], pb[1]) > y1)
    n = jnp.stack([pa[1] - pb[1], pb[0] - pa[0]])
    corners = jnp.asarray([[box[0], box[2]], [box[0], box[3]], [box[1], box[2]],
                           [box[1], box[3]]], jnp.float32)
    proj_box = corners @ n
    proj_seg = jnp.stack([jnp.dot(pa, n), jnp.dot(pb, n)])
    tol = jnp.float32(POS_REL) * (scale + jnp.float32(max(abs(v) for v in box))) \
        * jnp.sum(jnp.abs(n))
    sep_n = ((jnp.max(proj_seg) < jnp.min(proj_box) - tol)
             | (jnp.min(proj_seg) > jnp.max(proj_box) + tol))
    return sep_x | sep_y | sep_n
