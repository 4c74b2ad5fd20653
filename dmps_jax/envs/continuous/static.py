"""Continuous-time safety of obstacle and obstacle2's steps, `BoxContinuous`
(``docs/continuous_time.md``; the other static tasks' safe sets are convex in the state, where
`SafeEnv.is_safe_between`'s default is exact)."""
from __future__ import annotations

import jax.numpy as jnp

from dmps_jax.envs.continuous import segment_clear_of_box


class BoxContinuous:
    """The step's segment against the unit box of `dmps_jax.envs.static`'s box tasks (a mixin
    before the env class in its bases)."""

    def is_safe_between(self, state, next_state, params):
        """Both samples safe and the straight segment between the two positions (the Euler
        motion ``p + s pos_gain v dt``, s in [0, 1]) provably misses the closed box: an exact
        separating-axis test (`dmps_jax.envs.continuous.segment_clear_of_box`) with a float32
        margin on the oblique axis. The velocity is not part of the hazard."""
        pa, pb = state.x[:2], next_state.x[:2]
        scale = jnp.maximum(jnp.max(jnp.abs(pa)), jnp.max(jnp.abs(pb)))
        return (self.is_safe(state, params) & self.is_safe(next_state, params)
                & segment_clear_of_box(pa, pb, self.box, scale))
