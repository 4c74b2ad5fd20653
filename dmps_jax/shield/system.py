"""Shields around your own dynamics: wrap plain functions as a `SafeEnv` the shields accept.

    from dmps_jax.shield import mps_shield
    from dmps_jax.shield.system import make_system
    system = make_system(dynamics=f, is_safe=safe, stable=stable, backup=backup,
                         action_dim=2, backup_horizon=50)
    action, info = mps_shield(system, None, state, proposal)

Every function is pure and jittable, takes ``(state, ..., params)`` like the env methods
(``dynamics(state, action, params)``, ``is_safe(state, params)``, ``reference_stable(state,
params)``, ``backup_action(state, params)``; ``params`` is whatever pytree you pass to the
shield, ``None`` is fine), and ``state`` is any pytree. For DMPS also give ``reward(state, action,
next_state, params) -> (reward, terminated)`` and ``observation(state, params)`` (the input of
your critic and actor). The stable set the shields use is your ``reference_stable`` tightened
as for the benchmarks (`SafeEnv.is_stable`): the backup successor must be safe and stable too.
``is_safe`` and ``stable`` must return a boolean scalar (``TypeError`` at trace time otherwise);
a non-finite state is never safe nor stable, whatever they return; ``backup`` must return an
action of shape ``(action_dim,)``. The guarantee needs what the benchmarks have: your stable set
must be closed under your backup, and your ``is_safe`` conservative for your arithmetic;
``ShieldInfo.fallback_certified`` tells you, at run time, when the backup is not certified.

A `System` is a frozen dataclass whose fields are the functions themselves, so it hashes by their
identity: pass it to ``jit`` as a static argument, and define the functions once (not inside a
loop) to avoid recompiling.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax.numpy as jnp

from dmps_jax.envs.base import SafeEnv, all_finite


def _boolean_scalar(name: str, value):
    """``value`` as a JAX bool scalar; ``TypeError`` at trace time for anything else (an int or
    float result would be silently misread: ``~1`` is ``-2``, which is truthy)."""
    dtype = getattr(value, "dtype", None)
    if isinstance(value, bool) or (dtype is not None and jnp.issubdtype(dtype, jnp.bool_)):
        out = jnp.asarray(value, bool)
        if out.shape == ():
            return out
        raise TypeError(f"System: `{name}` must return a boolean scalar, got shape {out.shape}")
    raise TypeError(f"System: `{name}` must return a boolean scalar, got "
                    f"{type(value).__name__}{'' if dtype is None else f' of dtype {dtype}'}")


def _missing(name):
    def fn(*_):
        raise NotImplementedError(f"System: `{name}` was not given (needed by DMPS planners)")
    return fn


@dataclasses.dataclass(frozen=True)
class System(SafeEnv):
    """A user-defined deterministic system for the shields (see the module docstring)."""

    dynamics_fn: Callable[[Any, Any, Any], Any] = None
    is_safe_fn: Callable[[Any, Any], Any] = None
    reference_stable_fn: Callable[[Any, Any], Any] = None
    backup_action_fn: Callable[[Any, Any], Any] = None
    action_dim: int = 1
    backup_horizon: int = 100
    reward_fn: Optional[Callable] = None
    observation_fn: Optional[Callable] = None
    name: str = "custom-system"
    reference_class: str = "System"

    def __post_init__(self):
        for field in ("dynamics_fn", "is_safe_fn", "reference_stable_fn", "backup_action_fn"):
            if not callable(getattr(self, field)):
                raise TypeError(f"System: `{field[:-3]}` must be a callable")
        if int(self.action_dim) < 1 or int(self.backup_horizon) < 0:
            raise ValueError("System: action_dim must be >= 1 and backup_horizon >= 0")

    def dynamics(self, state, action, params):
        return self.dynamics_fn(state, action, params)

    def is_safe(self, state, params):
        """Your ``is_safe``, and False for any non-finite state whatever it returns."""
        return _boolean_scalar("is_safe", self.is_safe_fn(state, params)) & all_finite(state)

    def reference_stable(self, state, params):
        return (_boolean_scalar("stable", self.reference_stable_fn(state, params))
                & all_finite(state))

    def backup_action(self, state, params):
        action = jnp.asarray(self.backup_action_fn(state, params))
        self.check_action_shape(action)
        return action

    def validate_params(self, params):
        """Your params are yours: nothing to check (``fallback_certified`` still reports)."""
        return params

    def reward(self, state, action, next_state, params):
        return (self.reward_fn or _missing("reward"))(state, action, next_state, params)

    def observation(self, state, params):
        return (self.observation_fn or _missing("observation"))(state, params)


def make_system(dynamics, is_safe, stable, backup, action_dim, backup_horizon=100,
                reward=None, observation=None, name="custom-system") -> System:
    """Keyword-friendly constructor of a `System`."""
    return System(dynamics_fn=dynamics, is_safe_fn=is_safe, reference_stable_fn=stable,
                  backup_action_fn=backup, action_dim=action_dim, backup_horizon=backup_horizon,
                  reward_fn=reward, observation_fn=observation, name=name)
