"""Exploration noise: Ornstein-Uhlenbeck (static tasks) or i.i.d. Gaussian (dynamic tasks).

OU as in the reference: ``x <- x + theta (mu - x) dt + sigma sqrt(dt) N(0, 1)``, ``mu = 0``,
``x_0 = 0``; the returned noise is the new ``x``. The trainer creates the state once per seed,
never resets it at episode ends, and advances it only after warm-up. Gaussian noise is
``N(0, sigma)`` per component and has no state (its state is kept for a uniform interface).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

KINDS = ("ou", "gaussian")


@dataclasses.dataclass(frozen=True)
class ExplorationNoise:
    kind: str = "gaussian"
    sigma: float = 0.2
    theta: float = 0.15
    dt: float = 0.01

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"exploration must be one of {KINDS}, got {self.kind!r}")

    def init(self, action_dim: int) -> jax.Array:
        return jnp.zeros((action_dim,), jnp.float32)

    def sample(self, state: jax.Array, key) -> tuple[jax.Array, jax.Array]:
        """``(noise, new_state)``."""
        z = jax.random.normal(key, state.shape, jnp.float32)
        if self.kind == "gaussian":
            return self.sigma * z, state
        x = state + self.theta * (0.0 - state) * self.dt + self.sigma * float(self.dt) ** 0.5 * z
        return x, x
