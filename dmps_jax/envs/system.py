"""Shields around your own dynamics: wrap plain functions as a `SafeEnv` the shields accept.

    from dmps_jax.shield import mps_shield
    from dmps_jax.envs.system import make_system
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

Robust certification under a disturbance (``mps_shield(..., disturbance=W)``, ``docs/robust.md``)
needs the state to be a 1-D float array of length ``disturbance_dim`` (the disturbance is added
to all of it) and four bounds, given as keywords of `make_system`:

- ``box_step(lo, hi, action, W, params) -> (lo', hi')`` and ``box_backup_step(lo, hi, W, params)
  -> (lo', hi')``: boxes containing ``dynamics(s, action) + w`` (resp. with ``action =
  backup(s)``) for every ``lo <= s <= hi`` and ``|w| <= W``. Derived for you where the package
  can: `monotone_box_step` / `monotone_box_backup_step` when the (closed-loop) step is monotone
  non-decreasing in every state component over the reals (e.g. a double integrator with a
  clipped brake), `affine_box_step` for ``A s + B a + c`` with any ``A``;
- ``box_is_safe(lo, hi, params) -> bool``: True only if every state of the box is safe;
- ``box_is_stable(lo, hi, W, params) -> bool``: a robustly invariant stable set: True only if
  every state of the box is safe and ``box_backup_step`` of the box is stable again.

The package checks shapes and booleans; the soundness of your bounds is yours, as that of your
``is_safe``.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax.numpy as jnp

from dmps_jax.envs.base import SafeEnv, all_finite
from dmps_jax.envs.robust import REL_PAD, RobustEnv, not_robust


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
class System(RobustEnv, SafeEnv):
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
    #: robust certification (see the module docstring): the state's length, 0 if not given
    disturbance_dim: int = 0
    box_step_fn: Optional[Callable] = None
    box_backup_step_fn: Optional[Callable] = None
    box_is_safe_fn: Optional[Callable] = None
    box_is_stable_fn: Optional[Callable] = None

    def __post_init__(self):
        for field in ("dynamics_fn", "is_safe_fn", "reference_stable_fn", "backup_action_fn"):
            if not callable(getattr(self, field)):
                raise TypeError(f"System: `{field[:-3]}` must be a callable")
        if int(self.action_dim) < 1 or int(self.backup_horizon) < 0:
            raise ValueError("System: action_dim must be >= 1 and backup_horizon >= 0")
        robust = ("box_step_fn", "box_backup_step_fn", "box_is_safe_fn", "box_is_stable_fn")
        given = [f for f in robust if getattr(self, f) is not None]
        if given and (len(given) < len(robust) or int(self.disturbance_dim) < 1):
            raise ValueError("System: robust certification needs disturbance_dim >= 1 and all "
                             "of box_step, box_backup_step, box_is_safe, box_is_stable")
        if not given and int(self.disturbance_dim):
            raise ValueError("System: disturbance_dim given without the box bounds")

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

    # ---- robust certification
    def agent_vector(self, state):
        state = jnp.asarray(state)
        if not self.disturbance_dim:
            raise not_robust(self)
        if state.shape != (self.disturbance_dim,):
            raise ValueError(f"System: robust certification needs a state of shape "
                             f"({self.disturbance_dim},), got {state.shape}")
        return state

    def with_agent_vector(self, state, x):
        return x

    def _box(self, name, out):
        lo, hi = out
        return self.agent_vector(lo), self.agent_vector(hi)

    def box_step(self, lo, hi, action, W, params):
        return self._box("box_step", self.box_step_fn(lo, hi, action, W, params))

    def box_backup_step(self, lo, hi, W, params):
        return self._box("box_backup_step", self.box_backup_step_fn(lo, hi, W, params))

    def box_is_safe(self, lo, hi, params):
        return (_boolean_scalar("box_is_safe", self.box_is_safe_fn(lo, hi, params))
                & all_finite(lo) & all_finite(hi))

    def box_is_stable(self, lo, hi, W, params):
        return (_boolean_scalar("box_is_stable", self.box_is_stable_fn(lo, hi, W, params))
                & all_finite(lo) & all_finite(hi))

    def observation(self, state, params):
        return (self.observation_fn or _missing("observation"))(state, params)


def make_system(dynamics, is_safe, stable, backup, action_dim, backup_horizon=100,
                reward=None, observation=None, name="custom-system", disturbance_dim=0,
                box_step=None, box_backup_step=None, box_is_safe=None,
                box_is_stable=None) -> System:
    """Keyword-friendly constructor of a `System` (the ``box_*`` bounds and
    ``disturbance_dim`` for robust certification, see the module docstring)."""
    return System(dynamics_fn=dynamics, is_safe_fn=is_safe, reference_stable_fn=stable,
                  backup_action_fn=backup, action_dim=action_dim, backup_horizon=backup_horizon,
                  reward_fn=reward, observation_fn=observation, name=name,
                  disturbance_dim=disturbance_dim, box_step_fn=box_step,
                  box_backup_step_fn=box_backup_step, box_is_safe_fn=box_is_safe,
                  box_is_stable_fn=box_is_stable)


def _pad_disturb(flo, fhi, scale, W):
    p = jnp.float32(REL_PAD) * scale
    return flo - p - W, fhi + p + W


def _monotone(step):
    """The box bound of a map ``step(s) -> s'`` monotone non-decreasing in every component
    over the reals: its corners' images, widened by `REL_PAD` of the magnitudes (float32
    rounding), plus the disturbance."""
    def box(lo, hi, W):
        flo, fhi = step(lo), step(hi)
        scale = (jnp.max(jnp.abs(jnp.concatenate([lo, hi])))
                 + jnp.max(jnp.abs(jnp.concatenate([flo, fhi]))))
        return _pad_disturb(jnp.minimum(flo, fhi), jnp.maximum(flo, fhi), scale, W)
    return box


def monotone_box_step(dynamics):
    """``box_step`` for a ``dynamics(s, a, params)`` monotone non-decreasing in every component
    of ``s`` for each fixed ``a`` (over the reals)."""
    def box_step(lo, hi, action, W, params):
        return _monotone(lambda s: dynamics(s, action, params))(lo, hi, W)
    return box_step


def monotone_box_backup_step(dynamics, backup):
    """``box_backup_step`` for a closed loop ``s -> dynamics(s, backup(s))`` monotone
    non-decreasing in every component over the reals."""
    def box_backup_step(lo, hi, W, params):
        return _monotone(lambda s: dynamics(s, backup(s, params), params))(lo, hi, W)
    return box_backup_step


def affine_box_step(A, B, c):
    """``box_step`` of the affine dynamics ``A s + B a + c`` (any ``A``; the dynamics you give
    `make_system` must be the same map): centre ``A m + B a + c``, radius ``|A| r``, the exact
    box hull of the image, widened for float32 rounding, plus the disturbance."""
    A, B, c = (jnp.asarray(x, jnp.float32) for x in (A, B, c))

    def box_step(lo, hi, action, W, params):
        m, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
        centre = A @ m + B @ jnp.asarray(action, jnp.float32) + c
        rad = jnp.abs(A) @ r
        scale = (jnp.abs(A) @ jnp.maximum(jnp.abs(lo), jnp.abs(hi))
                 + jnp.abs(B) @ jnp.abs(jnp.asarray(action, jnp.float32)) + jnp.abs(c))
        return _pad_disturb(centre - rad, centre + rad, 4 * scale, W)
    return box_step
