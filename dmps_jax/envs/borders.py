"""Outward-rounded hazard borders: the float32 margins that make `is_safe` conservative.

The benchmarks define their hazards over the real numbers (a ring ``1.0 <= r <= 1.1``, an
opening of half width ``pi/3``, an obstacle disc of radius 0.2, ``norm(v) >= 10``). The envs
evaluate them in float32, where ``float32(pi/3) > pi/3``, ``float32(2.6) < 2.6``, and ``sqrt``,
``atan2``, ``cos`` and ``sin`` round. Each predicate whose float32 evaluation can disagree with
the real-number definition widens the hazard by one of the margins below, so that a state the
env calls safe is safe under the exact definition (derivation and measured errors:
``docs/safety.md``). Borders that float32 evaluates exactly (the static boxes against small
integers, ``|v| < 10`` on road, ``p > -pi/3`` on mount-car) keep the reference comparison.

All margins are far below anything physical (at most 0.005 % of a hazard's size) and far above
the float32 errors they cover (>= 10x, measured by ``tests/test_borders.py`` on the running
backend).
"""
from __future__ import annotations

#: relative margin on radii and squared speeds (ring radii, road2d's speed limit): 2e-6 is ~34
#: float32 rounding units (2^-24), against a measured error of at most 2.5 of them
REL_MARGIN = 2e-6
#: absolute margin [rad] on the gate openings' angle test; float32 ``atan2`` is within
#: 2.6e-7 rad of the exact angle (measured), the subtraction and ``float32(pi/3)`` add < 5e-7
ANGLE_MARGIN = 1e-5
#: absolute margin [m] on the distance to a dynamic obstacle; the float32 obstacle position
#: (centre, ``0.85 cos``, ``0.85 sin``) and the distance are within 1e-6 of the exact ones
DIST_MARGIN = 1e-5
#: the stable set keeps this many ``DIST_MARGIN`` clear of the obstacles' annuli, so that a
#: stable (resting) state stays safe under the widened obstacle test whatever the rounding
STABLE_DIST_FACTOR = 3.0
