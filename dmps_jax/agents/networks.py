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
import math
from typing import Mapping, Sequence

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


def torch_init(key, module: nn.Module, *example, stack: int | None = None):
    """Parameters of ``module`` (a stack of `TorchDense` layers) drawn like ``nn.Linear``'s:
    uniform in +-1/sqrt(fan_in), kernel and bias alike. Same distribution as ``module.init``, but
    from ONE uniform draw for the whole tree (each separate draw costs XLA compile time, ~0.1-0.3 s
    of CPU each; a vmapped ``module.init`` costs seconds). ``stack``: draw that many independent
    copies, stacked on a leading axis."""
    shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), *example)
    leaves, treedef = jax.tree_util.tree_flatten(shapes)

    bounds = {}

    def visit(tree):
        if isinstance(tree, Mapping):
            if "kernel" in tree and "bias" in tree:
                bounds[id(tree["kernel"])] = bounds[id(tree["bias"])] = (
                    1.0 / float(tree["kernel"].shape[0]) ** 0.5)
            for v in tree.values():
                visit(v)

    visit(shapes)
    sizes = [math.prod(int(d) for d in x.shape) for x in leaves]
    lead = () if stack is None else (int(stack),)
    u = jax.random.uniform(key, lead + (sum(sizes),), jnp.float32, -1.0, 1.0)
    out, start = [], 0
    for x, n in zip(leaves, sizes):
        bound = bounds.get(id(x))
        if bound is None:
            raise ValueError("torch_init: every parameter must belong to a kernel/bias layer")
        out.append(bound * u[..., start:start + n].reshape(lead + tuple(x.shape)))
        start += n
    return jax.tree_util.tree_unflatten(treedef, out)


def init_actor(key, hidden, obs_dim: int, action_dim: int):
    return torch_init(key, Actor(tuple(hidden), action_dim), jnp.zeros((obs_dim,), jnp.float32))


def init_twin_critic(key, hidden, obs_dim: int, action_dim: int):
    """Parameters of both critics (independent draws), stacked on a leading axis of size 2."""
    return torch_init(key, Critic(tuple(hidden)), jnp.zeros((obs_dim,), jnp.float32),
                      jnp.zeros((action_dim,), jnp.float32), stack=2)


def first_critic(twin_params):
    """The first critic's parameters out of the stacked twin parameters."""
    return jax.tree_util.tree_map(lambda x: x[0], twin_params)


def twin_q(hidden, twin_params, obs, action):
    """Both critics' values, shape ``(2,) + obs.shape[:-1]``."""
    apply = CriticApply(tuple(hidden))
    return jax.vmap(apply, in_axes=(0, None, None))(twin_params, obs, action)


# ---- on-policy (PPO family) networks ----------------------------------------------------------
# OmniSafe's on-policy defaults (omnisafe/configs/on-policy/PPOLag.yaml, CPO.yaml, `model_cfgs`):
# hidden [64, 64], tanh activations, weights "kaiming_uniform" with a = sqrt(5) and PyTorch's
# default bias, i.e. exactly `torch_init`'s uniform +-1/sqrt(fan_in); a state-independent
# log-std initialised to 0 (`GaussianLearningActor`).

class TanhMLP(nn.Module):
    """tanh hidden layers of sizes ``hidden``, then a linear layer of size ``out``."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = jnp.tanh(TorchDense(width)(x))
        return TorchDense(self.out)(x)


@dataclasses.dataclass(frozen=True)
class GaussianMeanApply:
    """``GaussianMeanApply(hidden, action_dim)(params, obs) -> mean`` of the Gaussian policy
    (unsquashed); ``params = {"mean": <TanhMLP params>, "log_std": (action_dim,)}``."""

    hidden: tuple
    action_dim: int

    def __call__(self, params, obs):
        return TanhMLP(self.hidden, self.action_dim).apply(params["mean"], obs)


@dataclasses.dataclass(frozen=True)
class ValueApply:
    """``ValueApply(hidden)(params, obs) -> V(obs)``, shape ``obs.shape[:-1]``."""

    hidden: tuple

    def __call__(self, params, obs):
        return TanhMLP(self.hidden, 1).apply(params, obs)[..., 0]


def init_gaussian_actor(key, hidden, obs_dim: int, action_dim: int):
    """``{"mean": MLP params (torch init), "log_std": zeros(action_dim)}``."""
    mean = torch_init(key, TanhMLP(tuple(hidden), action_dim), jnp.zeros((obs_dim,), jnp.float32))
    return {"mean": mean, "log_std": jnp.zeros((action_dim,), jnp.float32)}


def init_value(key, hidden, obs_dim: int, stack: int | None = None):
    """Parameters of a state-value network ``obs -> scalar`` (torch init); ``stack``: that many
    independent networks stacked on a leading axis."""
    return torch_init(key, TanhMLP(tuple(hidden), 1), jnp.zeros((obs_dim,), jnp.float32),
                      stack=stack)
