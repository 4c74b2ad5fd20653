"""A fixed-size circular replay buffer as a pytree (it lives inside the train state).

``capacity`` is the leading size of the storage arrays (static); ``ptr`` is the next slot to
write, ``size`` the number of valid entries (``min(writes, capacity)``). Adding is a masked write
at ``ptr`` (a write with ``mask=False`` leaves the buffer unchanged), so a step can add a
variable number of transitions without Python control flow. Sampling is uniform over the valid
entries ``[0, size)``, with replacement, as in the reference (``np.random.randint(0, size)``).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.agents.learner import Storage, StepRecord


@struct.dataclass
class ReplayBuffer:
    obs: jax.Array        # (N, obs_dim) float32
    action: jax.Array     # (N, action_dim) float32
    reward: jax.Array     # (N,) float32
    next_obs: jax.Array   # (N, obs_dim) float32
    done: jax.Array       # (N,) float32: 1.0 = terminal (no bootstrap)
    ptr: jax.Array        # () int32
    size: jax.Array       # () int32

    @property
    def capacity(self) -> int:
        return self.reward.shape[-1]


def init_buffer(capacity: int, obs_dim: int, action_dim: int) -> ReplayBuffer:
    capacity = int(capacity)
    if capacity < 1:
        raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
    return ReplayBuffer(
        obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        action=jnp.zeros((capacity, action_dim), jnp.float32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        done=jnp.zeros((capacity,), jnp.float32),
        ptr=jnp.int32(0),
        size=jnp.int32(0),
    )


def add(buf: ReplayBuffer, obs, action, reward, next_obs, done, mask=True) -> ReplayBuffer:
    """Write one transition at ``ptr`` if ``mask`` (a traced bool is fine), then advance."""
    mask = jnp.asarray(mask, bool)
    i = buf.ptr

    def put(store, value):
        value = jnp.asarray(value, store.dtype)
        return store.at[i].set(jnp.where(mask, value, store[i]))

    n = buf.capacity
    inc = mask.astype(jnp.int32)
    return buf.replace(
        obs=put(buf.obs, obs),
        action=put(buf.action, action),
        reward=put(buf.reward, reward),
        next_obs=put(buf.next_obs, next_obs),
        done=put(buf.done, done),
        ptr=(buf.ptr + inc) % n,
        size=jnp.minimum(buf.size + inc, n),
    )


def sample(buf: ReplayBuffer, key, batch_size: int) -> dict:
    """``batch_size`` transitions drawn uniformly (with replacement) from the valid entries.
    The buffer must not be empty (the trainer samples only after warm-up)."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return {
        "obs": buf.obs[idx],
        "action": buf.action[idx],
        "reward": buf.reward[idx],
        "next_obs": buf.next_obs[idx],
        "done": buf.done[idx],
    }


@dataclasses.dataclass(frozen=True)
class ReplayStorage(Storage):
    """The replay buffer as the trainer's injected `Storage`: `add` writes ``(obs, action,
    reward, next_obs, terminated)`` of a `StepRecord` (the executed action; ``done`` = 1.0 for a
    terminal step, 0.0 otherwise, so time-outs bootstrap)."""

    capacity: int

    def init(self, example: StepRecord) -> ReplayBuffer:
        return init_buffer(self.capacity, example.obs.shape[-1], example.action.shape[-1])

    def add(self, store: ReplayBuffer, record: StepRecord, mask=True) -> ReplayBuffer:
        return add(store, record.obs, record.action, record.reward, record.next_obs,
                   jnp.asarray(record.terminated, jnp.float32), mask=mask)
