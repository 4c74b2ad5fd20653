"""TD3's networks: a tanh actor and twin Q critics, MLPs with ReLU hidden layers.

Initialisation follows PyTorch's ``nn.Linear`` (the reference code's): kernel and bias uniform in
``[-1/sqrt(fan_in), 1/sqrt(fan_in)]``, so the untrained networks behave like the reference's.

The twin critics are one `Critic` module applied to *stacked* parameters (leading axis 2, see
`init_twin_critic` / `twin_q`): both critics run as one batched matmul, and the first critic (the
one DMPS's planner and the actor loss use) is ``tree_map(lambda x: x[0], params)``.

`ActorApply` and `CriticApply` are frozen (hashable-by-value) callables, so that
``jax.tree_util.Partial(ActorApply(...), actor_params)`` is a pytree whose static part compares
equal across trainers: new weights never recompile a jitted function that takes it.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def _torch_uniform(fan_in: int):
    bound = 1.0 / float(fan_in) ** 0.5

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class TorchDense(nn.Module):
    """``nn.Dense`` with PyTorch's default ``nn.Linear`` initialisation."""

    features: int

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", _torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        return x @ kernel + bias


class MLP(nn.Module):
    """ReLU hidden layers of sizes ``hidden``, then a linear layer of size ``out``."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(TorchDense(width)(x))
        return TorchDense(self.out)(x)


class Actor(nn.Module):
    """Deterministic policy ``obs -> tanh(MLP(obs))`` in [-1, 1]^action_dim."""

    hidden: Sequence[int]
    action_dim: int

    @nn.compact
    def __call__(self, obs):
        return jnp.tanh(MLP(tuple(self.hidden), self.action_dim)(obs))


class Critic(nn.Module):
    """One Q network ``(obs, action) -> scalar`` (shape ``obs.shape[:-1]``)."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(tuple(self.hidden), 1)(x)[..., 0]


@dataclasses.dataclass(frozen=True)
class ActorApply:
    """``ActorApply(hidden, action_dim)(params, obs) -> action``; hashable by value."""

    hidden: tuple
    action_dim: int

    def __call__(self, params, obs):
        return Actor(self.hidden, self.action_dim).apply(params, obs)


@dataclasses.dataclass(frozen=True)
class CriticApply:
    """``CriticApply(hidden)(params, obs, action) -> Q`` for ONE critic's parameters."""

    hidden: tuple

    def __call__(self, params, obs, action):
        return Critic(self.hidden).apply(params, obs, action)


def init_actor(key, hidden, obs_dim: int, action_dim: int):
    return Actor(tuple(hidden), action_dim).init(key, jnp.zeros((obs_dim,), jnp.float32))


def init_twin_critic(key, hidden, obs_dim: int, action_dim: int):
    """Parameters of both critics, stacked on a leading axis of size 2."""
    critic = Critic(tuple(hidden))
    keys = jax.random.split(key, 2)
    return jax.vmap(lambda k: critic.init(
        k, jnp.zeros((obs_dim,), jnp.float32), jnp.zeros((action_dim,), jnp.float32)))(keys)


def first_critic(twin_params):
    """The first critic's parameters out of the stacked twin parameters."""
    return jax.tree_util.tree_map(lambda x: x[0], twin_params)


def twin_q(hidden, twin_params, obs, action):
    """Both critics' values, shape ``(2,) + obs.shape[:-1]``."""
    apply = CriticApply(tuple(hidden))
    return jax.vmap(apply, in_axes=(0, None, None))(twin_params, obs, action)
