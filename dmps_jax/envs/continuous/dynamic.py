"""Continuous-time safety of the 8 dynamic benchmarks' steps, `DynamicContinuous`.

`is_safe_between` and `rests_clear` for the agents of `dmps_jax.envs.dynamics` (the straight
Euler segment of one step, the hazard angles advancing linearly); the hazards' part (which
pieces of the motion provably miss a ring or an obstacle, the regions they can reach) comes
from the family's mixin (`dmps_jax.envs.continuous.gates`, ``.obstacles``). Derivation:
``docs/continuous_time.md``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dmps_jax.envs.continuous import grid
from dmps_jax.envs.dynamics import f32

Array = jax.Array


class DynamicContinuous:
    """Continuous-time safety for a `dmps_jax.envs.dynamics.DynamicEnv` (a mixin before it in
    the bases); the family gives `_pieces_clear` and `_region_clear`."""

    def _hazard_sweep(self, params) -> Array:
        """The hazard angle's continuous advance over one step [rad], unwrapped: ``rate dt``,
        twice that with ``double_hazard_update`` (the effective rate of ObstaclesCar)."""
        step = f32(params.hazard_rate) * f32(params.dt)
        return step * 2 if self.double_hazard_update else step

    def _pieces_clear(self, state, next_state, params, t: Array) -> Array:
        """(n,) bool: the motion over each piece ``[t_j, t_{j+1}]`` of the step (``t`` the
        (n + 1,) grid) provably avoids every hazard (implemented by the gate and obstacle
        envs)."""
        raise NotImplementedError

    def _region_clear(self, qa: Array, qb: Array, scale: Array, params,
                      factor: float = 1.0) -> Array:
        """(n, k) bool: segment piece ``qa_j -> qb_j`` lies outside the region hazard i can
        ever reach (ring i; obstacle i's annulus), with ``factor`` times the tolerance of
        `is_safe_between`; ``scale`` bounds the coordinates' magnitude (gate and obstacle envs)."""
        raise NotImplementedError

    def rests_clear(self, state, params) -> Array:
        p = self._pos(state)[None, :]
        return jnp.all(self._region_clear(p, p, self._scale(p, p, params), params, 2.0))

    def is_safe_between(self, state, next_state, params) -> Array:
        """Both samples `is_safe`, and the motion between them provably avoids every hazard:
        the agent on the straight segment from its old to its new position (the model's Euler
        step: the point at its old velocity, the car along its old heading at its old speed),
        the hazard angles advancing linearly from ``state.hazard`` by `_hazard_sweep`
        (unwrapped; ``next_state.hazard`` is the same angle up to the wrap and rounding). Bounds
        per piece of the step (`dmps_jax.envs.continuous.PIECES` pieces); inconclusive means
        False. ``next_state`` must be ``dynamics(state, a, params)``."""
        ends_ok = self.is_safe(state, params) & self.is_safe(next_state, params)
        return ends_ok & jnp.all(self._pieces_clear(state, next_state, params, grid()))
