"""Running observation statistics (OmniSafe's ``obs_normalize: True``), as a pytree.

`ObsStats` holds the running mean and the sum of squared deviations (parallel Welford / Chan et
al. combine), so adding a batch is exact whatever its size. `normalize` uses the unbiased std
floored at 1e-2 and no clip (OmniSafe's `Normalizer`: ``std = max(std, 1e-2)``, ``clip = 1e6``);
with fewer than two samples it is the identity.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

STD_FLOOR = 1e-2


@struct.dataclass
class ObsStats:
    mean: jax.Array    # (obs_dim,) float32
    sumsq: jax.Array   # (obs_dim,) float32: sum of squared deviations from the mean
    count: jax.Array   # () float32: number of observations seen


def init_stats(obs_dim: int) -> ObsStats:
    return ObsStats(mean=jnp.zeros((obs_dim,), jnp.float32),
                    sumsq=jnp.zeros((obs_dim,), jnp.float32), count=jnp.float32(0.0))


def update_stats(stats: ObsStats, obs) -> ObsStats:
    """Add a batch ``obs`` of shape ``(..., obs_dim)`` (all leading axes are samples)."""
    x = jnp.reshape(jnp.asarray(obs, jnp.float32), (-1, stats.mean.shape[-1]))
    n = jnp.float32(x.shape[0])
    bmean = jnp.mean(x, axis=0)
    bsumsq = jnp.sum(jnp.square(x - bmean), axis=0)
    total = stats.count + n
    delta = bmean - stats.mean
    return ObsStats(mean=stats.mean + delta * n / total,
                    sumsq=stats.sumsq + bsumsq + jnp.square(delta) * stats.count * n / total,
                    count=total)


def normalize(stats: ObsStats, obs):
    """``(obs - mean) / max(std, 1e-2)``; ``obs`` unchanged while ``count < 2``."""
    std = jnp.maximum(jnp.sqrt(stats.sumsq / jnp.maximum(stats.count - 1.0, 1.0)), STD_FLOOR)
    ready = stats.count >= 2.0
    return jnp.where(ready, (obs - stats.mean) / std, obs)


@dataclasses.dataclass(frozen=True)
class Normalized:
    """``Normalized(apply)((net_params, stats), obs) = apply(net_params, normalize(stats, obs))``;
    hashable by value when ``apply`` is (so a `jax.tree_util.Partial` of it keeps its static part
    across weight updates). ``stats=None`` skips normalisation."""

    apply: Callable

    def __call__(self, params, obs):
        net, stats = params
        return self.apply(net, obs if stats is None else normalize(stats, obs))
