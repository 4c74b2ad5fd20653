"""A float64 judge of safety *between* samples, independent of the envs' JAX code.

`unsafe_between(name, before, after, n_sub=1000)` takes batched JAX (or NumPy) states of one
benchmark, ``after[j]`` the model successor of ``before[j]``, and returns a bool array: True where
some of the ``n_sub + 1`` evenly spaced instants of the step ``t = k / n_sub`` (both samples
included) is unsafe under the benchmark's exact real-number hazard (the constants of the float64
oracle, `oracle.ORACLES`). The motion between the samples is the model's: the agent's position on
the straight segment between its two positions (the Euler step), the static tasks' state
interpolated linearly, the gate and obstacle angles advancing linearly from ``before.hazard`` at
their rate (ObstaclesCar's doubled), unwrapped.
"""
from __future__ import annotations

import numpy as np

from oracle import ORACLES

_CHUNK = 128


def _field(state, name):
    value = state[name] if isinstance(state, dict) else getattr(state, name)
    return np.asarray(value, np.float64)


def _positions(state):
    if isinstance(state, dict):
        has_pos = "pos" in state
    else:
        has_pos = hasattr(state, "pos")
    return _field(state, "pos") if has_pos else _field(state, "pose")[..., :2]


def _unsafe_points(oracle, x, hazard):
    """(b, m) bool: points of the motion unsafe. ``x`` (b, m, D): positions (dynamic) or full
    states (static); ``hazard`` (b, m, k) angles or None."""
    name = oracle.name
    if name in ("obstacle", "obstacle2"):
        x0, x1, y0, y1 = (0.0, 1.0, 2.0, 3.0) if name == "obstacle" else (1.0, 2.0, 1.0, 2.0)
        return (x[..., 0] >= x0) & (x[..., 0] <= x1) & (x[..., 1] >= y0) & (x[..., 1] <= y1)
    if name == "road":
        return np.abs(x[..., 1]) >= 10.0
    if name == "road2d":
        return x[..., 2] ** 2 + x[..., 3] ** 2 >= 100.0
    if name == "mount-car":
        return x[..., 0] <= -np.pi / 3
    if hasattr(oracle, "orbit_centers"):
        obst = (oracle.orbit_centers[None, None] + oracle.orbit_radius
                * np.stack([np.cos(hazard), np.sin(hazard)], axis=-1))   # (b, m, 6, 2)
        d2 = np.sum((x[:, :, None, :] - obst) ** 2, axis=-1)
        return np.min(d2, axis=-1) <= oracle.obstacle_radius ** 2
    r = np.linalg.norm(x, axis=-1)
    phi = np.arctan2(x[..., 1], x[..., 0])
    unsafe = np.zeros(r.shape, bool)
    for i, (inner, outer) in enumerate(zip(oracle.inner, oracle.outer)):
        diff = np.abs(((phi - hazard[..., i] + np.pi) % (2 * np.pi)) - np.pi)
        unsafe |= (r >= inner) & (r <= outer) & (diff >= oracle.opening)
    return unsafe


def unsafe_between(name, before, after, n_sub: int = 1000) -> np.ndarray:
    """See the module docstring. ``before``/``after``: state pytrees with one leading batch axis."""
    oracle = ORACLES[name]
    t = np.linspace(0.0, 1.0, n_sub + 1)
    dynamic = not hasattr(before, "x") and not (isinstance(before, dict) and "x" in before)
    if dynamic:
        xa, xb = _positions(before), _positions(after)
        h0 = _field(before, "hazard").reshape(xa.shape[0], -1)
        rate = oracle.obstacle_rate * oracle.dt * (2 if name == "dynamic-obstacles-car" else 1)
    else:
        xa, xb = _field(before, "x"), _field(after, "x")
    out = np.zeros(xa.shape[0], bool)
    for j in range(0, xa.shape[0], _CHUNK):
        a, b = xa[j:j + _CHUNK], xb[j:j + _CHUNK]
        x = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
        hazard = h0[j:j + _CHUNK, None, :] + rate * t[None, :, None] if dynamic else None
        out[j:j + _CHUNK] = np.any(_unsafe_points(oracle, x, hazard), axis=1)
    return out
