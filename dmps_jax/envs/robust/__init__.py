"""Building blocks of robust certification: box enclosures of states under a bounded disturbance.

The disturbed model: one step is ``s' = disturb(dynamics(s, a), w)``, the env's own float32 step
followed by the float32 addition of a disturbance ``w`` to the agent's state vector
(`RobustEnv.agent_vector`), ``|w_j| <= W_j`` for a box ``W`` of half widths (a traced array; the
hazards and the step counter are not disturbed). Robust certification propagates an **interval
box** ``[lo, hi]`` of agent states (two states of the env's own pytree type, equal in every field
but the agent's vector) through this model in closed loop with the backup policy, and tests
whole boxes against the hazards. Derivation and limits: ``docs/robust.md``.

Soundness of a box image. Most of the benchmarks' closed-loop maps are monotone (non-decreasing
in every input component) over the reals in each backup mode, so the image of a box is enclosed
by the images of its two corners; where they are not (the car's position through ``cos`` /
``sin`` of its heading, mount-car's ``cos(3 p)``), interval arithmetic bounds them
(`dmps_jax.envs.interval`). Float32 evaluation can break that monotonicity by a few units in the
last place; `pad` widens each image by `REL_PAD` of the magnitudes involved (more than 5x the
worst rounding of the few operations of one step). Where the backup switches mode inside the box
(a box that straddles a ring border), both modes' images are taken and their hull kept. The
disturbance is then added to the padded corners in float32: ``fl(x + w)`` is monotone in ``x``
and ``w``, so ``fl(lo - W) <= fl(s + w) <= fl(hi + W)`` for every state and disturbance of the
box.

Robust certification is an optional capability: an env that has it is also a `RobustEnv`
(``disturbance_dim > 0``, `supports_robust`), with its family's pieces in this package
(`dmps_jax.envs.robust.dynamic`, ``.gates``, ``.obstacles``, ``.static``; a user's
`dmps_jax.envs.system.System` with box bounds); every other env is a plain
`dmps_jax.envs.base.SafeEnv`, and asking it for robust certification raises `not_robust`'s
``NotImplementedError``.
"""
from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array

#: relative widening of a box image for float32 rounding (1e-6 ~ 17 units in the last place,
#: against <= 3 for the few roundings of one model step)
REL_PAD = 1e-6


def disturbance_box(env, disturbance, params=None) -> Array:
    """``disturbance`` as the float32 half widths ``W`` of shape ``(env.disturbance_dim,)`` (a
    scalar is broadcast to every component). ``NotImplementedError`` for an env without robust
    certification; ``ValueError`` for a wrong shape, and, when the values are concrete, for a
    negative or non-finite entry or one that breaks the env's relations with ``params``
    (`RobustEnv.disturbance_relations`)."""
    n = env.disturbance_dim
    if not n:
        raise not_robust(env)
    w = jnp.asarray(disturbance, jnp.float32)
    if w.ndim == 0:
        w = jnp.broadcast_to(w, (n,))
    if w.shape != (n,):
        raise ValueError(f"{env.name}: disturbance must be a scalar or have shape ({n},) "
                         f"(the agent's state vector), got {jnp.shape(disturbance)}")
    if not isinstance(w, jax.core.Tracer):
        import numpy as np
        arr = np.asarray(w, np.float64)
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{env.name}: disturbance half widths must be finite and >= 0, "
                             f"got {arr.tolist()}")
        leaves = jax.tree_util.tree_leaves(params)
        if params is not None and not any(isinstance(x, jax.core.Tracer) for x in leaves):
            problems = env.disturbance_relations(arr, params)
            if problems:
                raise ValueError(f"{env.name}: disturbance outside the range robust "
                                 f"certification supports: {'; '.join(problems)} "
                                 f"(docs/robust.md)")
    return w


def pad(lo: Array, hi: Array, scale: Array) -> tuple[Array, Array]:
    """``(lo - p, hi + p)`` with ``p = REL_PAD * scale`` (``scale`` >= the magnitudes involved,
    a scalar or per component)."""
    p = jnp.float32(REL_PAD) * scale
    return lo - p, hi + p


def hull(a: tuple[Array, Array], b: tuple[Array, Array], use_a: Array, use_b: Array):
    """The hull of the boxes ``a`` and ``b`` (pairs ``(lo, hi)``) restricted to those in use
    (``use_a``, ``use_b``: bool scalars, at least one True)."""
    big = jnp.float32(jnp.inf)
    lo = jnp.minimum(jnp.where(use_a, a[0], big), jnp.where(use_b, b[0], big))
    hi = jnp.maximum(jnp.where(use_a, a[1], -big), jnp.where(use_b, b[1], -big))
    return lo, hi


def box_radius_range(lo: Array, hi: Array, centre: Array) -> tuple[Array, Array]:
    """Exact (up to rounding) ``(min, max)`` of ``norm(p - centre)`` over the position box
    ``[lo, hi]`` (2,) for each centre (k, 2): the minimum at the box point nearest the centre,
    the maximum at the farthest corner."""
    near = jnp.clip(centre, lo[None, :], hi[None, :])
    dmin = jnp.sqrt(jnp.sum(jnp.square(near - centre), axis=-1))
    far = jnp.where(jnp.abs(lo[None, :] - centre) > jnp.abs(hi[None, :] - centre),
                    lo[None, :], hi[None, :])
    dmax = jnp.sqrt(jnp.sum(jnp.square(far - centre), axis=-1))
    return dmin, dmax


def box_polar_range(lo: Array, hi: Array) -> tuple[Array, Array]:
    """``(centre angle, half width)`` of an interval of polar angles containing every point of
    the position box ``[lo, hi]`` (2,) that does not contain the origin: the angles of a convex
    set that misses the origin span less than pi and their extremes are at corners; measured
    relative to the box centre's direction."""
    c = 0.5 * (lo + hi)
    corners = jnp.stack([lo, jnp.stack([lo[0], hi[1]]), jnp.stack([hi[0], lo[1]]), hi])
    rel = jnp.arctan2(c[0] * corners[:, 1] - c[1] * corners[:, 0],
                      c[0] * corners[:, 0] + c[1] * corners[:, 1])
    a_lo, a_hi = jnp.min(rel), jnp.max(rel)
    return jnp.arctan2(c[1], c[0]) + 0.5 * (a_lo + a_hi), 0.5 * (a_hi - a_lo)


def not_robust(env) -> NotImplementedError:
    """The error for asking ``env`` (no robust capability) for robust certification."""
    return NotImplementedError(
        f"{env.name}: robust certification under a disturbance is not available for this "
        f"env (docs/robust.md lists the supported ones); use disturbance=None")


def supports_robust(env) -> bool:
    """Whether ``env`` certifies robustly: a `RobustEnv` with ``disturbance_dim > 0``."""
    return isinstance(env, RobustEnv) and int(env.disturbance_dim) > 0


class RobustEnv(abc.ABC):
    """The robust capability of an env (a mixin before `dmps_jax.envs.base.SafeEnv` in its
    bases): the agent's state vector the disturbance acts on, and sound box enclosures of one
    step, of the backup's closed loop, of the safe set and of a robust stable set. States of a
    box are two env states equal but for `agent_vector`."""

    @property
    @abc.abstractmethod
    def disturbance_dim(self) -> int:
        """Length of `agent_vector` (> 0)."""

    @abc.abstractmethod
    def agent_vector(self, state: Any) -> Array:
        """(disturbance_dim,) float32: the agent's state components the disturbance acts on."""

    @abc.abstractmethod
    def with_agent_vector(self, state: Any, x: Array) -> Any:
        """``state`` with its agent components replaced by ``x`` (inverse of `agent_vector`)."""

    def disturb(self, state: Any, w: Array) -> Any:
        """The disturbed state: ``agent_vector(state) + w`` in float32 (hazards and the step
        counter are not disturbed). The disturbed model's step is ``disturb(dynamics(s, a), w)``
        with ``|w_j| <= W_j``."""
        x = self.agent_vector(state)
        return self.with_agent_vector(state, x + jnp.asarray(w, x.dtype))

    def disturbance_relations(self, W, params) -> list[str]:
        """Violated relations between a concrete disturbance box ``W`` (NumPy float64) and
        ``params``; one message each (e.g. the disturbance must not outrun the brake)."""
        del W, params
        return []

    @abc.abstractmethod
    def box_step(self, lo: Any, hi: Any, action: Array, W: Array, params):
        """``(lo', hi')``: a box containing ``disturb(dynamics(s, action), w)`` for every state
        ``s`` of the box ``[lo, hi]`` and every ``|w| <= W``."""

    @abc.abstractmethod
    def box_backup_step(self, lo: Any, hi: Any, W: Array, params):
        """As `box_step`, in closed loop with the backup: a box containing
        ``disturb(dynamics(s, backup_action(s)), w)`` for every ``s`` of the box and ``|w| <=
        W``."""

    @abc.abstractmethod
    def box_is_safe(self, lo: Any, hi: Any, params) -> Array:
        """True only if every state of the box ``[lo, hi]`` passes `is_safe`."""

    @abc.abstractmethod
    def box_is_stable(self, lo: Any, hi: Any, W: Array, params) -> Array:
        """The robust stable set: True only if every state of the box is safe and, for every
        disturbance sequence in ``W``, the backup keeps it safe until the episode ends (its time
        limit ``params.max_steps``), with `box_backup_step` of a stable box stable again one
        step later (robustly invariant over the episode), or every state of the box ends the
        episode itself (mount-car's goal, where success terminates it; ``docs/robust.md``)."""

    def _monotone_image(self, lo: Any, hi: Any, f, scale_fn, params):
        """``(flo, fhi, xlo, xhi)``: the states ``f(lo)``, ``f(hi)`` and padded agent vectors
        enclosing ``agent_vector(f(s))`` for every ``s`` of the box, for a map ``f`` that is
        monotone (non-decreasing in every component) over the reals; ``scale_fn(x_lo, x_hi,
        fx_lo, fx_hi, params)`` bounds the magnitudes involved per component (the float32 pad,
        `pad`)."""
        flo, fhi = f(lo), f(hi)
        xl, xh = self.agent_vector(flo), self.agent_vector(fhi)
        scale = scale_fn(self.agent_vector(lo), self.agent_vector(hi), xl, xh, params)
        xl, xh = pad(jnp.minimum(xl, xh), jnp.maximum(xl, xh), scale)
        return flo, fhi, xl, xh

    def _box_out(self, flo: Any, fhi: Any, xl: Array, xh: Array, W: Array):
        """The disturbed box ``(fl(xl - W), fl(xh + W))`` as two states."""
        return self.with_agent_vector(flo, xl - W), self.with_agent_vector(fhi, xh + W)
