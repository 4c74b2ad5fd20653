"""How a shield certifies, chosen once: at sample times, in continuous time, or robustly.

A `Certification` is picked when a shield is built (`certification_of(continuous,
disturbance)`; the protocol's shields hold theirs as ``shield.certification``) and passed down
to every check the shield makes, so no function below the shield branches on flags:

- `SampleTime` (the paper's): the successor and every backup state are safe at the samples;
- `ContinuousTime`: also along the motion between samples (``docs/continuous_time.md``);
- `Robust(W)`: for every additive disturbance sequence in the box ``W`` (``docs/robust.md``);
  its certificates carry no roll-out (no single trajectory is the executed one), so its
  fallback is certified afresh on every step.

Each gives the proposal's check with the successor it judged and that successor's certified
roll-out (`successor`), the shield's fallback (`fallback`), the certificate of an episode's
first state (`initial_certificate`), the planner switched to the same certification
(`planner`; ``TypeError`` for a planner that cannot) and the planner's call (`plan`).
"""
from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import EnvParams, SafeEnv, tree_select
from dmps_jax.shield.certificate import (
    Certificate, Fallback, certificate_of, covers, empty_certificate, stable_certificate,
)
from dmps_jax.shield.recoverable import Recoverability, check_recoverable, check_successor


def _horizon(env: SafeEnv, horizon: int | None) -> int:
    return env.backup_horizon if horizon is None else int(horizon)


class Certification(abc.ABC):
    """See the module docstring. ``continuous``: whether the checks cover the motion between
    samples."""

    continuous: ClassVar[bool] = False

    @abc.abstractmethod
    def successor(self, env: SafeEnv, params: EnvParams, state: Any, action: jax.Array,
                  horizon: int | None = None) -> tuple[Recoverability, Any, Certificate]:
        """``(check, next_state, certificate)``: the verdict on ``action`` (in range and
        finite: the shields validate proposals first) from ``state``, the successor it judged
        (the state to commit) and its certified roll-out."""

    @abc.abstractmethod
    def fallback(self, env: SafeEnv, params: EnvParams, state: Any, cert: Certificate | None,
                 horizon: int | None = None) -> Fallback:
        """The shield's fallback from ``state`` (the backup action), ``cert`` the previous
        call's certificate (None: none)."""

    @abc.abstractmethod
    def initial_certificate(self, env: SafeEnv, params: EnvParams, state: Any,
                            horizon: int | None = None) -> Certificate:
        """The certificate of an episode's first ``state``."""

    def planner(self, planner):
        """``planner`` certifying as this does (``TypeError`` if it cannot)."""
        return planner

    def plan(self, planner, env, params, state, q_fn, pi_fn, key):
        """``planner.plan(...)`` under this certification."""
        return planner.plan(env, params, state, q_fn, pi_fn, key)

    @abc.abstractmethod
    def describe(self) -> str:
        """``"sample-time"``, ``"continuous-time"`` or ``"robust, disturbance W"``."""


@dataclasses.dataclass(frozen=True)
class SampleTime(Certification):
    """Safe at the samples (the paper's certification)."""

    def successor(self, env, params, state, action, horizon=None):
        rec, nxt, states = check_successor(env, params, state, action, _horizon(env, horizon),
                                           self.continuous, record=True)
        return rec, nxt, Certificate(states=states, pos=jnp.int32(0), end=rec.backup_steps,
                                     valid=rec.certified)

    def fallback(self, env, params, state, cert, horizon=None):
        """When ``cert`` covers ``state`` (`covers`), the next state of the certified roll-out,
        with the certificate advanced by one; otherwise the backup action's successor computed
        here and checked afresh (not recorded: the cheap early-exit check; the fresh successor
        gets a certificate only where it is stable itself)."""
        h = _horizon(env, horizon)
        action = jnp.asarray(env.backup_action(state, params), jnp.float32)
        rec, nxt, _ = check_successor(env, params, state, action, h, self.continuous)
        fresh = stable_certificate(env, nxt, rec.certified & (rec.backup_steps == 0), h)
        if cert is None:
            return Fallback(action=action, next_state=nxt, certificate=fresh,
                            certified=rec.certified, time_limited=rec.time_limited)
        use = covers(cert, state)
        carried_next = jax.tree_util.tree_map(lambda xs: xs[cert.pos + 1], cert.states)
        advanced = cert.replace(pos=cert.pos + 1)
        return Fallback(action=action, next_state=tree_select(use, carried_next, nxt),
                        certificate=tree_select(use, advanced, fresh),
                        certified=use | rec.certified)

    def initial_certificate(self, env, params, state, horizon=None):
        return certificate_of(env, params, state, horizon, self.continuous)[1]

    def describe(self) -> str:
        return "sample-time"


@dataclasses.dataclass(frozen=True)
class ContinuousTime(SampleTime):
    """Safe along the whole motion between samples too (``docs/continuous_time.md``)."""

    continuous: ClassVar[bool] = True

    def planner(self, planner):
        if not hasattr(planner, "continuous"):
            raise TypeError(f"{type(planner).__name__} has no `continuous` option")
        return dataclasses.replace(planner, continuous=True)

    def describe(self) -> str:
        return "continuous-time"


@dataclasses.dataclass(frozen=True)
class Robust(Certification):
    """Safe for every additive disturbance sequence in the box ``W`` (a scalar or
    ``(env.disturbance_dim,)`` half widths; may be traced; ``docs/robust.md``)."""

    W: Any

    def successor(self, env, params, state, action, horizon=None):
        h = _horizon(env, horizon)
        rec = check_recoverable(env, params, state, action, h, False, self.W)
        nxt = env.dynamics(state, action, params)
        return rec, nxt, empty_certificate(env, nxt, h)

    def fallback(self, env, params, state, cert, horizon=None):
        """The backup action's successor, certified afresh on every step (no roll-out to
        carry)."""
        action = jnp.asarray(env.backup_action(state, params), jnp.float32)
        rec, nxt, fresh = self.successor(env, params, state, action, horizon)
        return Fallback(action=action, next_state=nxt, certificate=fresh,
                        certified=rec.certified, time_limited=rec.time_limited)

    def initial_certificate(self, env, params, state, horizon=None):
        return empty_certificate(env, state, horizon)

    def planner(self, planner):
        if not getattr(planner, "robust", False):
            raise TypeError(f"{type(planner).__name__} has no robust (disturbance) "
                            "certification")
        return planner

    def plan(self, planner, env, params, state, q_fn, pi_fn, key):
        return planner.plan(env, params, state, q_fn, pi_fn, key, disturbance=self.W)

    def describe(self) -> str:
        import numpy as np
        arr = np.asarray(self.W, np.float64)
        text = (f"{float(arr):g}" if arr.ndim == 0
                else "[" + ", ".join(f"{v:g}" for v in arr) + "]")
        return f"robust, disturbance {text}"


def certification_of(continuous: bool = False, disturbance=None) -> Certification:
    """The certification of the shields' options: ``disturbance`` (a box ``W``) is `Robust`,
    else ``continuous`` is `ContinuousTime`, else `SampleTime`. ``ValueError`` for both
    (robust certification is sample-time only)."""
    if disturbance is not None:
        if continuous:
            raise ValueError("robust (disturbance) certification is sample-time only: "
                             "continuous=True cannot be combined with a disturbance")
        return Robust(disturbance)
    return ContinuousTime() if continuous else SampleTime()
