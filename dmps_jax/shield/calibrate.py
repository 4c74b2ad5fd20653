"""Calibrating the disturbance box ``W`` of a robust shield from data of the real system.

The robust shields (``disturbance=W``, ``docs/robust.md``) certify against every additive
residual ``|x' - f(s, a)|_j <= W_j`` on the agent's state vector (`RobustEnv.agent_vector`), where
``f`` is the env's model and ``x'`` the real successor. This module measures those residuals on
transitions of the real system and turns them into a box with a stated meaning:

    res = residuals(env, params, states, actions, next_states)     # (n, d) float64
    cal = calibrate(res, method="max", factor=1.5)                 # or method="conformal"
    mps_shield(env, params, state, proposal, disturbance=cal.W)

Two methods (``docs/model_error.md`` has the derivations):

- ``"max"``: ``W_j = factor * max_i |r_ij|``, the worst residual seen on each component times a
  safety factor (>= 1). The data guarantee nothing by themselves; what holds: if the future
  residuals are exchangeable with the ``n`` calibration residuals, a new one exceeds the largest
  seen on a given component with probability at most ``1 / (n + 1)`` (an order statistic), and
  the factor is a margin on top, not a probability.
- ``"conformal"``: ``W_j = factor * (the k-th smallest |r_ij|)`` with ``k = ceil((n + 1)(1 -
  alpha / d))`` (split conformal per component, a Bonferroni split over the ``d`` components):
  if a new transition is exchangeable with the calibration ones, its residual lies in ``W`` in
  every component with probability at least ``1 - alpha`` (per step). It needs ``n >= d /
  alpha - 1`` samples (``ValueError`` below that). Over an episode of ``T`` steps a union bound
  gives ``1 - T alpha``, so an episode-level ``1 - delta`` needs ``alpha = delta / T``, i.e.
  ``n >= d T / delta - 1`` (``samples_needed``).

What neither guarantees: residuals under a *different* state-action distribution than the
calibration data's (a shielded policy goes where a calibration policy did not), a system that
changes after calibration (wear, a payload), a residual outside the agent's vector. The runtime
monitor (`dmps_jax.shield.monitor`) checks the box on every executed step.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs.base import EnvParams, SafeEnv
from dmps_jax.envs.robust import not_robust

METHODS = ("max", "conformal")


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A calibrated disturbance box. ``W``: (d,) float32 half widths, rounded up to float32
    (never below ``factor`` times the bound); ``bound``: (d,) float64, the order statistic
    before the factor (``"max"``: the worst ``|residual|``; ``"conformal"``: the k-th smallest);
    ``worst``: (d,) float64, the largest ``|residual|`` seen; ``method``, ``factor``, ``n``
    (samples), ``alpha`` (``"conformal"``; None for ``"max"``), ``k`` (the order statistic's
    rank, 1-based)."""

    W: np.ndarray
    bound: np.ndarray
    worst: np.ndarray
    method: str
    factor: float
    n: int
    alpha: float | None
    k: int

    def meaning(self) -> str:
        """One sentence: what the box means (module docstring)."""
        if self.method == "max":
            return (f"W = {self.factor:g} x the worst |residual| of {self.n} transitions per "
                    f"component; if future transitions are exchangeable with these, a new "
                    f"residual exceeds the worst seen on a component with probability <= "
                    f"1/{self.n + 1}")
        return (f"W = {self.factor:g} x order statistic {self.k} of {self.n} per component; if "
                f"a new transition is exchangeable with these, its residual lies in W with "
                f"probability >= {1 - self.alpha:g} per step (Bonferroni over components)")


def residuals(env: SafeEnv, params: EnvParams, states: Any, actions, next_states: Any,
              tol: float = 0.0) -> np.ndarray:
    """``(n, d)`` float64: ``agent_vector(next_i) - agent_vector(dynamics(state_i, action_i))``
    for a batch of ``n`` real transitions (``states``, ``next_states``: the env's state pytree
    with a leading axis ``n``; ``actions`` ``(n, action_dim)``, the executed, in-range actions;
    ``next_states`` before any reset: `SafeEnv.commit`'s ``info["final_state"]``).

    ``ValueError`` if a state field outside the agent vector (hazards, step counter) differs
    from the model's successor by more than ``tol`` (the additive model does not cover it), or
    if a residual is not finite."""
    if not env.disturbance_dim:
        raise not_robust(env)
    actions = jnp.asarray(actions, jnp.float32)

    @jax.jit
    def one(s, a, nxt):
        model = env.dynamics(s, a, params)
        rest = env.with_agent_vector(nxt, env.agent_vector(model))
        gap = jax.tree_util.tree_map(
            lambda x, y: jnp.max(jnp.abs(jnp.asarray(x, jnp.float32)
                                         - jnp.asarray(y, jnp.float32))), rest, model)
        return env.agent_vector(nxt), env.agent_vector(model), jnp.max(jnp.stack(
            jax.tree_util.tree_leaves(gap)))

    x, m, gap = jax.vmap(one)(states, actions, next_states)
    gap = float(np.max(np.asarray(gap))) if np.size(gap) else 0.0
    if not gap <= tol:
        raise ValueError(f"{env.name}: the real successors differ from the model's outside "
                         f"the agent's state vector (by {gap:g}); an additive disturbance on "
                         "agent_vector does not describe them")
    res = np.asarray(x, np.float64) - np.asarray(m, np.float64)
    if not np.all(np.isfinite(res)):
        raise ValueError(f"{env.name}: non-finite residuals in the calibration data")
    return res


def samples_needed(d: int, alpha: float) -> int:
    """The smallest ``n`` for which ``"conformal"`` with ``d`` components and level ``alpha``
    is defined: ``ceil((n + 1)(1 - alpha / d)) <= n``, i.e. ``n >= d / alpha - 1``."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    n = max(1, math.ceil(d / alpha - 1))
    while math.ceil((n + 1) * (1 - alpha / d) - 1e-12) > n:
        n += 1
    return n


def calibrate(res, method: str = "max", factor: float = 1.5,
              alpha: float | None = None) -> Calibration:
    """A `Calibration` from residuals ``res`` (``(n, d)``, e.g. `residuals`'s): see the module
    docstring for ``method`` (``"max"`` or ``"conformal"``, which needs ``alpha``). ``factor``
    (>= 1) multiplies the bound. ``ValueError`` for an unknown method, ``factor < 1``, an empty
    or non-finite ``res``, or too few samples for ``alpha``. The box is rounded up to float32
    (``W >= factor * bound`` exactly); it is never below what the data show."""
    res = np.abs(np.asarray(res, np.float64))
    if res.ndim != 2 or res.shape[0] < 1:
        raise ValueError(f"calibrate: residuals must have shape (n >= 1, d), got {res.shape}")
    if not np.all(np.isfinite(res)):
        raise ValueError("calibrate: non-finite residuals")
    if method not in METHODS:
        raise ValueError(f"calibrate: method must be one of {METHODS}, got {method!r}")
    if not float(factor) >= 1.0:
        raise ValueError(f"calibrate: factor must be >= 1 (a margin), got {factor}")
    n, d = res.shape
    worst = res.max(0)
    if method == "max":
        if alpha is not None:
            raise ValueError("calibrate: alpha is for method='conformal'")
        k, bound = n, worst
    else:
        if alpha is None:
            raise ValueError("calibrate: method='conformal' needs alpha")
        need = samples_needed(d, alpha)
        if n < need:
            raise ValueError(f"calibrate: conformal level alpha={alpha:g} over {d} components "
                             f"needs at least {need} samples, got {n}")
        k = math.ceil((n + 1) * (1 - alpha / d) - 1e-12)
        bound = np.sort(res, axis=0)[k - 1]
    want = float(factor) * bound
    W = want.astype(np.float32)
    W = np.where(W.astype(np.float64) < want, np.nextafter(W, np.float32(np.inf)), W)
    return Calibration(W=W.astype(np.float32), bound=bound, worst=worst, method=method,
                       factor=float(factor), n=n, alpha=alpha, k=int(k))


def collect_transitions(true, params: EnvParams, key, batch: int = 8, steps: int = 200):
    """Calibration data from a true system (`dmps_jax.envs.mismatch.TrueSystem`): ``batch``
    runs of ``steps`` steps of uniform random proposals in [-1, 1]^d through the nominal MPS
    shield (``true.env``'s model), each run from a reset and reset as `SafeEnv.commit` does.
    Returns ``(states, actions, next_states)`` with one leading axis of ``batch * steps``
    (`residuals`' arguments; ``next_states`` before any reset)."""
    from dmps_jax.shield.certificate import certificate_of
    from dmps_jax.shield.mps import mps_shield
    env = true.env

    def run(k):
        k0, k = jax.random.split(k)
        _, state = env.reset(k0, params)

        def step(carry, _):
            state, memory, cert, k = carry
            k, k_prop, k_env = jax.random.split(k, 3)
            proposal = jax.random.uniform(k_prop, (env.action_dim,), jnp.float32, -1.0, 1.0)
            action, info = mps_shield(env, params, state, proposal, certificate=cert)
            entered, memory2 = true.dynamics(state, action, params, memory)
            _, nxt, _, term, trunc, _ = env.commit(k_env, state, action, entered, params)
            memory2 = jnp.where(term | trunc, true.init_memory(), memory2)
            return (nxt, memory2, info.certificate, k), (state, action, entered)

        carry = (state, true.init_memory(), certificate_of(env, params, state)[1], k)
        return jax.lax.scan(step, carry, None, length=steps)[1]

    out = jax.jit(jax.vmap(run))(jax.random.split(jnp.asarray(key), batch))
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)
