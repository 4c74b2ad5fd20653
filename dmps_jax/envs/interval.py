"""Interval extensions in float32 for robust certification: ``cos``, ``sin`` and products.

Each function takes float32 bounds ``lo <= hi`` (arrays of any matching shape) and returns bounds
that contain the exact real-number value of the operation at every real point of the interval
*and* its float32 evaluation there (``jnp.cos`` / ``jnp.sin`` / ``*``), so that a box image built
from them encloses both the env's float32 step and the exact model. Derivation:
``docs/robust.md`` ("Interval trigonometry").

- `cos_range` / `sin_range`: the minimum and maximum over ``[lo, hi]``: the values at the two
  ends, widened to +-1 where an extremum (``cos``: ``k pi``; ``sin``: ``pi/2 + k pi``) lies in
  the interval. The test for an extremum is done in float32 with a tolerance
  ``EXTREMUM_TOL (1 + |lo| + |hi|)`` (far above the rounding of ``x / pi``), so that an extremum
  within rounding of an end is included (sound: ``+-1`` always bounds). The end values are
  widened by `TRIG_PAD` (the float32 ``cos`` / ``sin`` are within 3.3e-8 of the exact ones of
  the same argument, measured on CPU for ``|x| <= 1e4``, ``tests/test_robust_cars.py``), and the
  result is clipped to [-1, 1]. An interval of width ``>= 2 pi``, or with an end beyond
  `TRIG_MAX` (where no accuracy was measured) or not finite, gets [-1, 1].
- `mul_range`: the product of two intervals, the extremes of the four corner products
  (exact over the reals; their float32 rounding is covered by the caller's relative pad).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

#: absolute widening of a float32 cos / sin value (>= 30x the measured error, 3.3e-8)
TRIG_PAD = 1e-6
#: relative tolerance of the float32 test "an extremum lies in [lo, hi]"
EXTREMUM_TOL = 1e-6
#: beyond this magnitude of the argument the range is [-1, 1] (the accuracy of float32 cos / sin
#: was measured up to 1e4)
TRIG_MAX = 1e4


def _has_multiple(lo: Array, hi: Array, offset: float, period: float) -> Array:
    """True where some ``offset + k period`` (k an integer) lies in ``[lo - tol, hi + tol]``
    (float32, ``tol = EXTREMUM_TOL (1 + |lo| + |hi|)``; may be True for one within ``2 tol`` of
    an end, never False for one inside)."""
    tol = jnp.float32(EXTREMUM_TOL) * (1.0 + jnp.abs(lo) + jnp.abs(hi))
    p = jnp.float32(period)
    k = jnp.ceil((lo - tol - jnp.float32(offset)) / p)
    return jnp.float32(offset) + k * p <= hi + tol


def _trig_range(lo: Array, hi: Array, f, max_at: float, min_at: float):
    lo = jnp.asarray(lo, jnp.float32)
    hi = jnp.asarray(hi, jnp.float32)
    two_pi = 2 * jnp.pi
    fa, fb = f(lo), f(hi)
    pad = jnp.float32(TRIG_PAD)
    rlo = jnp.minimum(fa, fb) - pad
    rhi = jnp.maximum(fa, fb) + pad
    rhi = jnp.where(_has_multiple(lo, hi, max_at, two_pi), 1.0, rhi)
    rlo = jnp.where(_has_multiple(lo, hi, min_at, two_pi), -1.0, rlo)
    whole = ((hi - lo >= jnp.float32(two_pi)) | ~(jnp.abs(lo) <= TRIG_MAX)
             | ~(jnp.abs(hi) <= TRIG_MAX))
    rlo = jnp.where(whole, -1.0, jnp.maximum(rlo, -1.0))
    rhi = jnp.where(whole, 1.0, jnp.minimum(rhi, 1.0))
    return rlo.astype(jnp.float32), rhi.astype(jnp.float32)


def cos_range(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Bounds of ``cos`` over ``[lo, hi]`` (see the module docstring)."""
    return _trig_range(lo, hi, jnp.cos, 0.0, jnp.pi)


def sin_range(lo: Array, hi: Array) -> tuple[Array, Array]:
    """Bounds of ``sin`` over ``[lo, hi]`` (see the module docstring)."""
    return _trig_range(lo, hi, jnp.sin, 0.5 * jnp.pi, -0.5 * jnp.pi)


def mul_range(alo: Array, ahi: Array, blo: Array, bhi: Array) -> tuple[Array, Array]:
    """Bounds of ``a b`` for ``a`` in ``[alo, ahi]``, ``b`` in ``[blo, bhi]``: the extremes of
    the four corner products (bilinear, so exact over the reals up to their float32 rounding)."""
    prods = jnp.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    return jnp.min(prods, axis=0), jnp.max(prods, axis=0)
