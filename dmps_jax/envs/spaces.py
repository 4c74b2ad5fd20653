"""JAX-side spaces in the gymnax style: ``env.action_space(params)`` and
``env.observation_space(params)`` return a `Box`.

    space = env.observation_space(params)
    x = space.sample(key)            # jittable
    ok = space.contains(x)           # jittable, a bool array
    gym_space = space.to_gymnasium() # the equivalent gymnasium.spaces.Box

Bounds are host constants (NumPy float32), fixed by the env class and the parameters' scales, so
a space is the same inside and outside ``jit``. Observation bounds (`observation_bounds`):

- the five static tasks clip their normalised observation to [-4, 4];
- the dynamic tasks: positions (and, for dynamic-obstacles, the obstacle offsets) are unbounded;
  velocities divided by their limits, ``cos`` / ``sin`` of headings and gate angles lie in
  [-1, 1] (the dynamics clip speeds to their limits);
- any other `SafeEnv` (e.g. a user `System`): unbounded.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class Box:
    """A box ``[low, high]`` of float32 vectors; ``low`` / ``high`` may hold ``-inf`` / ``inf``."""

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self):
        low = np.asarray(self.low, np.float32)
        high = np.asarray(self.high, np.float32)
        if low.shape != high.shape or low.ndim != 1:
            raise ValueError(f"Box: low and high must be vectors of one shape, got "
                             f"{low.shape} and {high.shape}")
        if np.any(np.isnan(low)) or np.any(np.isnan(high)) or np.any(low > high):
            raise ValueError("Box: need low <= high, without NaN")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.low.shape

    dtype = jnp.float32

    def sample(self, key: jax.Array) -> jax.Array:
        """A random element, as gymnasium samples a Box: uniform where both bounds are finite,
        ``low + Exp(1)`` / ``high - Exp(1)`` where one is, standard normal where neither is."""
        k_u, k_e, k_n = jax.random.split(key, 3)
        lo_fin, hi_fin = np.isfinite(self.low), np.isfinite(self.high)
        lo = np.where(lo_fin, self.low, 0.0)
        hi = np.where(hi_fin, self.high, 0.0)
        uniform = jax.random.uniform(k_u, self.shape, jnp.float32, lo, hi)
        expo = jax.random.exponential(k_e, self.shape, jnp.float32)
        normal = jax.random.normal(k_n, self.shape, jnp.float32)
        return jnp.where(lo_fin & hi_fin, uniform,
                         jnp.where(lo_fin, lo + expo, jnp.where(hi_fin, hi - expo, normal)))

    def contains(self, x) -> jax.Array:
        """True iff ``x`` has this shape and every component lies in ``[low, high]`` (NaN does
        not)."""
        x = jnp.asarray(x)
        if x.shape != self.shape:
            return jnp.array(False)
        return jnp.all((x >= self.low) & (x <= self.high))

    def to_gymnasium(self):
        """The equivalent ``gymnasium.spaces.Box`` (float32)."""
        import gymnasium
        return gymnasium.spaces.Box(self.low, self.high, self.shape, np.float32)


def action_bounds(env) -> tuple[np.ndarray, np.ndarray]:
    """``([-1]*d, [1]*d)``: every env's actions are normalised to [-1, 1]^d."""
    d = int(env.action_dim)
    return -np.ones(d, np.float32), np.ones(d, np.float32)


def observation_bounds(env, params) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of ``env.observation`` (see the module docstring)."""
    from dmps_jax.envs.dynamics import DynamicEnv
    from dmps_jax.envs.gates import GateParams
    from dmps_jax.envs.static import StaticEnv

    n = int(env.obs_dim)
    if isinstance(env, StaticEnv):
        return np.full(n, -4.0, np.float32), np.full(n, 4.0, np.float32)
    bound = np.full(n, np.inf, np.float32)
    if isinstance(env, DynamicEnv):
        head = 6 if env.car else 4
        # point (px, py, vx, vy): velocities; car (x, y, cos, sin, v, omega): all but x, y
        bound[2:head] = 1.0
        if isinstance(params, GateParams):
            bound[head:] = 1.0
    return -bound, bound
