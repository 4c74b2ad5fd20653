"""A runtime monitor for robust shields: is the real system still inside the certified box?

A robust shield (``disturbance=W``, ``docs/robust.md``) certifies the executed action's
successor *box*: ``box_step(state, action, W)``, the model's successor padded for float32 and
widened by ``W``. Its guarantee holds only while the real successor lies in that box. The
monitor checks exactly that on every executed step, from what was observed:

    mon = monitor.init(W)                                   # W: e.g. a `calibrate` result
    action, info = mps_shield(env, params, state, proposal, disturbance=mon.W)
    action = monitor.act(params, state, action, mon)        # the backup in conservative mode
    observed = ...                                          # the real successor (before reset)
    mon, minfo = monitor.observe(params, state, action, observed, mon)

A step is *outside* when the observed successor's agent vector (`RobustEnv.agent_vector`) leaves
``[lo, hi] = box_step(state, state, action, W)`` in any component, or any other state field
(hazards, step counter) differs from the model's successor: both break the additive-disturbance
assumption the certificate rests on. Outside steps are counted (`MonitorState.violations`) and
reported (`MonitorInfo`), and from the first one on the monitor is in its declared
**conservative mode** (``mode``, static):

- ``"backup"``: every later step executes the env's backup action, whatever the shield
  accepted, until the caller re-calibrates (`Monitor.init` with a new ``W``).
- ``"widen"``: online re-calibration: ``W`` becomes ``max(W, factor * worst |residual|
  seen)`` per component, and the robust shield certifies against that from the next step on
  (``W`` is traced: no recompilation). Where the widened box exceeds ``w_max`` (the largest box
  the env's robust certification supports, e.g. `brake_limit`: a disturbance faster than the
  brake is refused by the shields), the monitor keeps ``W`` and falls to ``"backup"`` instead:
  it never certifies against less than the data show.
- ``"report"``: count and report only; nothing changes (the plain robust shield, watched).

What the monitor does not do (``docs/model_error.md``): it sees a residual only on a step that
excites it (a gain error is invisible while the actuator is idle), it judges the step *after*
it was executed (the first outside step is not prevented, only the ones after it are changed),
and from an outside state no certificate holds: the conservative mode is a declared reaction,
not a proof (``fallback_certified`` says when the robust fallback is not certified).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dmps_jax.envs.base import EnvParams, SafeEnv
from dmps_jax.envs.robust import not_robust

Array = jax.Array
MODES = ("backup", "widen", "report")


@struct.dataclass
class MonitorState:
    """The monitor's carry (a pytree; scalars, or arrays for a batch).

    ``W`` (d,) float32: the box the shield certifies against now (`Monitor.init`'s, widened in
    ``"widen"`` mode); ``violations`` int32: steps observed outside the certified box so far;
    ``steps`` int32: steps observed; ``first`` int32: the step index (0-based, counted by
    ``steps``) of the first outside step, -1 if none; ``worst`` (d,) float32: the largest
    ``|observed - model successor|`` seen per agent component; ``conservative`` bool: a step
    was outside (the conservative mode is in force; ``"report"``: only flagged);
    ``backup_only`` bool: the backup runs (``"widen"``: the widened box would exceed
    ``w_max``; equal to ``conservative`` in ``"backup"`` mode, always False in ``"report"``)."""

    W: Array
    violations: Array
    steps: Array
    first: Array
    worst: Array
    conservative: Array
    backup_only: Array


@struct.dataclass
class MonitorInfo:
    """One observed step: ``outside`` bool (the observed successor left the certified box);
    ``residual`` (d,) float32: observed agent vector minus the model's successor's; ``excess``
    (d,) float32: how far each component lies beyond the box (0 inside); ``conservative`` bool:
    the mode in force from the next step on."""

    outside: Array
    residual: Array
    excess: Array
    conservative: Array


def brake_limit(env: SafeEnv, params: EnvParams) -> np.ndarray:
    """The largest disturbance box the dynamic benchmarks' robust certification supports
    (host side, float32 ``(disturbance_dim,)``): speed components ``max_act dt / 2`` rounded
    down to float32 (the shields refuse a faster disturbance,
    `RobustEnv.disturbance_relations`), positions and headings unbounded (``inf``). ``ValueError`` for an env without point or car agent."""
    if not hasattr(env, "car"):
        raise ValueError(f"brake_limit: {env.name} is not a point or car benchmark; pass "
                         "w_max yourself")
    limit = np.full(env.disturbance_dim, np.inf, np.float32)
    half = float(params.max_act) * float(params.dt) / 2
    stop = np.float32(half)
    if float(stop) > half:          # rounded down: the shields' check is in float64
        stop = np.nextafter(stop, np.float32(0))
    if env.car:
        limit[3] = stop
    else:
        limit[2:] = stop
    return limit


@dataclasses.dataclass(frozen=True)
class Monitor:
    """The monitor of one env (static, hashable). ``mode``: ``"backup"``, ``"widen"`` or
    ``"report"`` (module docstring); ``factor`` (>= 1): the widening's safety factor on the
    worst residual seen; ``w_max``: a tuple of ``disturbance_dim`` floats, the largest box the
    widening may reach (``None``: unbounded; for the point and car benchmarks use
    ``tuple(brake_limit(env, params))``)."""

    env: SafeEnv
    mode: str = "backup"
    factor: float = 1.5
    w_max: tuple | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"Monitor: mode must be one of {MODES}, got {self.mode!r}")
        if not float(self.factor) >= 1.0:
            raise ValueError(f"Monitor: factor must be >= 1 (it widens), got {self.factor}")
        if not self.env.disturbance_dim:
            raise not_robust(self.env)
        if self.w_max is not None and len(self.w_max) != self.env.disturbance_dim:
            raise ValueError(f"Monitor: w_max needs {self.env.disturbance_dim} entries, got "
                             f"{len(self.w_max)}")

    def init(self, W, params: EnvParams | None = None) -> MonitorState:
        """A fresh monitor certifying against ``W`` (a scalar or ``(disturbance_dim,)``; a
        `Calibration`'s ``W``); nothing observed yet. With concrete ``W`` and ``params``, a box
        the robust shields refuse (faster than the brake) raises their ``ValueError`` here
        (`dmps_jax.envs.robust.disturbance_box`)."""
        from dmps_jax.envs.robust import disturbance_box
        W = disturbance_box(self.env, getattr(W, "W", W), params)
        d = self.env.disturbance_dim
        no = jnp.zeros((), bool)
        return MonitorState(W=W, violations=jnp.int32(0), steps=jnp.int32(0),
                            first=jnp.int32(-1), worst=jnp.zeros((d,), jnp.float32),
                            conservative=no, backup_only=no)

    def act(self, params: EnvParams, state: Any, action: Array, mon: MonitorState) -> Array:
        """The action to execute: the shield's ``action``, or the env's backup action from
        ``state`` while the backup runs (``mon.backup_only``)."""
        return jnp.where(mon.backup_only, self.env.backup_action(state, params), action)

    def check(self, params: EnvParams, state: Any, action: Array, observed: Any,
              W: Array) -> MonitorInfo:
        """Is ``observed`` (the real successor of ``state`` under the executed ``action``) in
        the box the robust check certified for that action: ``box_step(state, state, action,
        W)`` for the agent vector, the model's successor for every other field? (``conservative``
        is left False here; `observe` sets it.)"""
        env = self.env
        lo, hi = env.box_step(state, state, action, W, params)
        xl, xh = env.agent_vector(lo), env.agent_vector(hi)
        x = env.agent_vector(observed)
        nominal = env.dynamics(state, action, params)
        excess = jnp.maximum(jnp.maximum(xl - x, x - xh), 0.0)
        excess = jnp.where(jnp.isfinite(x), excess, jnp.inf)
        same = jax.tree_util.tree_map(
            lambda a, b: jnp.all(a == b),
            env.with_agent_vector(observed, env.agent_vector(nominal)), nominal)
        rest_same = jnp.all(jnp.stack(jax.tree_util.tree_leaves(same)))
        outside = jnp.any(excess > 0) | ~rest_same
        return MonitorInfo(outside=outside, residual=x - env.agent_vector(nominal),
                           excess=excess, conservative=jnp.zeros((), bool))

    def observe(self, params: EnvParams, state: Any, action: Array, observed: Any,
                mon: MonitorState) -> tuple[MonitorState, MonitorInfo]:
        """Record one executed step (`check` against ``mon.W``) and update the mode (module
        docstring). Returns the new state and this step's `MonitorInfo`."""
        info = self.check(params, state, action, observed, mon.W)
        new = self._advance(mon, info.outside[None], info.residual[None])
        return new, info.replace(conservative=new.conservative)

    def observe_batch(self, params: EnvParams, states: Any, actions: Array, observed: Any,
                      mon: MonitorState) -> tuple[MonitorState, MonitorInfo]:
        """`observe` for B envs of one system stepped at once (a leading axis B on
        ``states``, ``actions`` and ``observed``; one ``mon`` for all): each step is checked
        against ``mon.W``, then the mode is updated once from all of them (the worst residual
        over the batch; ``steps`` grows by B, ``first`` is the count before the batch). The
        `MonitorInfo` has the leading axis B."""
        info = jax.vmap(lambda s, a, o: self.check(params, s, a, o, mon.W))(
            states, actions, observed)
        new = self._advance(mon, info.outside, info.residual)
        return new, info.replace(conservative=jnp.broadcast_to(new.conservative,
                                                               info.outside.shape))

    def _advance(self, mon: MonitorState, outside: Array, residual: Array) -> MonitorState:
        """The monitor after steps with flags ``outside`` (B,) and residuals (B, d)."""
        seen = jnp.max(jnp.abs(jnp.nan_to_num(residual, nan=jnp.inf)), axis=0)
        worst = jnp.maximum(mon.worst, seen)
        any_out = jnp.any(outside)
        conservative = mon.conservative | any_out
        first = jnp.where((mon.first < 0) & any_out, mon.steps, mon.first)
        W, backup_only = mon.W, conservative
        if self.mode == "report":
            backup_only = jnp.zeros((), bool)
        elif self.mode == "widen":
            wide = jnp.maximum(mon.W, jnp.float32(self.factor) * worst)
            limit = (jnp.full_like(wide, jnp.inf) if self.w_max is None
                     else jnp.asarray(self.w_max, jnp.float32))
            over = ~jnp.all(wide <= limit)
            backup_only = mon.backup_only | (any_out & over)
            W = jnp.where(any_out & ~backup_only, wide, mon.W)
        return MonitorState(W=W, violations=mon.violations + jnp.sum(outside.astype(jnp.int32)),
                            steps=mon.steps + outside.shape[0], first=first, worst=worst,
                            conservative=conservative, backup_only=backup_only)
