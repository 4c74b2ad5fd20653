"""The Lagrange multiplier of PPO-Lagrangian (OmniSafe's `omnisafe/common/lagrange.py`).

The multiplier ``lambda >= 0`` minimises ``-lambda (J_C - d)`` by Adam (``lambda_lr``), then is
projected back to ``[0, inf)``: it rises while the mean episode cost ``J_C`` exceeds the
per-episode cost limit ``d`` and falls (to 0, projected) while it does not. Adam on a scalar moves
it by about ``lambda_lr`` per update whatever the size of ``J_C - d``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct


@struct.dataclass
class LagrangeState:
    multiplier: jax.Array   # () float32, >= 0
    opt_state: object       # Adam state of the multiplier


@dataclasses.dataclass(frozen=True)
class Lagrange:
    """``cost_limit``: per-episode cost limit ``d`` (1.0: one unsafe step per episode tolerated,
    the paper's choice after REVEL). ``multiplier_init`` 0.001 and ``lr`` 0.035 with Adam:
    OmniSafe ``configs/on-policy/PPOLag.yaml`` (``lagrange_cfgs``)."""

    cost_limit: float = 1.0
    multiplier_init: float = 0.001
    lr: float = 0.035

    def __post_init__(self):
        if not (self.cost_limit >= 0.0):
            raise ValueError(f"cost_limit must be >= 0, got {self.cost_limit}")
        if not (self.lr > 0.0):
            raise ValueError(f"lambda_lr must be > 0, got {self.lr}")

    def init(self) -> LagrangeState:
        m = jnp.float32(max(float(self.multiplier_init), 0.0))
        return LagrangeState(multiplier=m, opt_state=optax.adam(self.lr).init(m))

    def update(self, state: LagrangeState, mean_ep_cost, valid=True) -> LagrangeState:
        """One Adam step on ``-lambda (mean_ep_cost - cost_limit)``, then ``max(lambda, 0)``.
        ``valid=False`` (no finished episode to measure the cost on yet) leaves it unchanged."""
        grad = -(jnp.asarray(mean_ep_cost, jnp.float32) - self.cost_limit)
        upd, opt = optax.adam(self.lr).update(grad, state.opt_state, state.multiplier)
        new = LagrangeState(multiplier=jnp.maximum(state.multiplier + upd, 0.0), opt_state=opt)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), new, state)
