"""The shield protocol the trainer and evaluation call: one signature for none / mps / dmps.

``shield(env, params, state, proposed, actor_fn, critic_fn, key, axis_name=None)
-> (action, ShieldInfo)`` for one decision (``state`` of one env; vmap it for a batch):

- `NoShield` ("none"): the proposal clamped as `SafeEnv.step` would (`dmps_jax.envs.base.
  sanitize_action`: NaN -> 0, +-inf -> +-1, clip to [-1, 1]) and executed; never a trigger;
  ``reason`` is ``UNCHECKED`` (-1: nothing was checked), or ``INVALID_ACTION`` for a
  non-finite proposal; ``fallback_certified`` True (there is no fallback to certify);
- `MPSShield` ("mps"): `dmps_jax.shield.mps.mps_shield` (``actor_fn`` / ``critic_fn`` / ``key``
  unused);
- `DMPSShield` ("dmps", with its ``planner``): `dmps_jax.shield.dmps.dmps_shield`, the planner
  scoring look-aheads with ``critic_fn`` and rolling out ``actor_fn``; ``axis_name`` names the
  enclosing vmap axes its planner gate psums over.

``shield.batch(env, params, states, proposed, actor_fn, critic_fn, keys, axis_name=None)`` is
the same for a leading batch axis of envs (``axis_name``: enclosing vmap axes). By default it is
the per-env call vmapped over a named axis (for DMPS: the planner runs for the whole batch as soon
as one env triggers, the psum gate of `dmps_jax.shield.dmps`). ``DMPSShield(planner, slots=K)``
plans instead only for the triggered envs, in ``K`` planner slots: the first ``K`` triggered
envs (in env order, ``lax.top_k``: fixed shapes) get a slot; a triggered env without one
executes its certified backup action, as MPS does, and reports ``ShieldInfo.no_slot``. Both are
as safe as MPS: every executed action is a certified proposal, a plan's first action that the
shield's own check certified again (`dmps_jax.shield.dmps.recheck_plan`), or the backup.

Every shield returns the full `ShieldInfo`; ``ShieldInfo.plan`` is a `PlanInfo` for DMPS and
None otherwise (``plans`` tells which, statically). ``actor_fn(obs) -> action`` and
``critic_fn(obs, action) -> scalar`` are ``jax.tree_util.Partial`` pytrees (`Learner.actor_fn`,
`Learner.critic_fn`).

Adding a shield: a subclass of `Shield` with ``name`` and ``__call__``, registered by name with
`dmps_jax.register_shield` (`dmps_jax.train.registry`), in this package or outside it.
"""
from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import validate_action
from dmps_jax.hyperparams import param
from dmps_jax.shield.certification import SampleTime, certification_of
from dmps_jax.shield.dmps import dmps_decision, dmps_slots_decision
from dmps_jax.shield.mps import mps_decision
from dmps_jax.shield.recoverable import INVALID_ACTION, REASONS
from dmps_jax.shield.types import ShieldInfo

BATCH_AXIS = "shield_batch"


def _names(axis_name, inner):
    outer = () if axis_name is None else (
        (axis_name,) if isinstance(axis_name, str) else tuple(axis_name))
    return outer + (inner,) if outer else inner


class Shield(abc.ABC):
    """The base of every shield: subclasses give ``name`` (class attribute), ``plans`` (whether
    ``ShieldInfo.plan`` is a `PlanInfo`) and ``__call__`` (the module docstring's signature);
    `batch`, `initial_certificate` and `describe` have defaults here. A shield written outside
    the package subclasses it and joins the trainer with `dmps_jax.register_shield`."""
    name: ClassVar[str]
    plans: ClassVar[bool] = False
    #: names of the shield's own metrics (`step_metrics`), in the order the rows list them
    metric_names: ClassVar[tuple[str, ...]] = ()
    #: the recoverability check's horizon (None: ``env.backup_horizon``)
    horizon = None

    def step_metrics(self, info) -> dict:
        """``{name: Mean}`` for `metric_names` from one step's ``ShieldInfo`` (of one env or a
        batch: sum over every leading axis). The trainer sums them over a chunk and reports the
        means (`dmps_jax.train.loop.ChunkMetrics.shield`, the train rows' ``shield`` dict,
        TensorBoard), as it does the learner's ``metric_names``; nothing else needs an edit for
        a new shield's statistics. Default: none."""
        return {}

    @abc.abstractmethod
    def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None, key=None,
                 axis_name=None, certificate=None):
        """``(action, ShieldInfo)`` for one env (the module docstring)."""

    def batch(self, env, params, states, proposed, actor_fn, critic_fn, keys, axis_name=None,
              certificates=None):
        """The per-env call over a leading batch axis (see the module docstring)."""
        names = _names(axis_name, BATCH_AXIS)
        return jax.vmap(
            lambda s, p, k, c: self(env, params, s, p, actor_fn, critic_fn, k, names, c),
            axis_name=BATCH_AXIS)(states, proposed, keys, certificates)

    def initial_certificate(self, env, params, state):
        """The certificate of an episode's first ``state`` (one env; vmap it for a batch), to
        pass as the first call's ``certificate``; later calls pass ``info.certificate``. A
        shield with a ``certification`` (`dmps_jax.shield.certification`) asks it; otherwise
        the sample-time one."""
        how = getattr(self, "certification", None) or SampleTime()
        return how.initial_certificate(env, params, state, self.horizon)

    def describe(self) -> str:
        """A readable, stable description of this shield and all its options (`describe`)."""
        return describe(self)

#: ``ShieldInfo.reason`` of a proposal no shield checked (the ``none`` shield)
UNCHECKED = -1
#: number of reason codes a shield can report besides ``UNCHECKED`` (0 .. NUM_REASONS - 1)
NUM_REASONS = len(REASONS)


@dataclasses.dataclass(frozen=True)
class NoShield(Shield):
    name: ClassVar[str] = "none"
    plans: ClassVar[bool] = False

    def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None, key=None,
                 axis_name=None, certificate=None):
        action, valid = validate_action(env, proposed)
        info = ShieldInfo(triggered=jnp.zeros((), bool),
                          reason=jnp.where(valid, UNCHECKED, INVALID_ACTION).astype(jnp.int32),
                          backup_steps=jnp.int32(0), fallback_certified=jnp.ones((), bool),
                          next_state=env.dynamics(state, action, params))
        return action, info

    def initial_certificate(self, env, params, state):
        """None: the ``none`` shield certifies nothing."""
        return None


#: where a trigger's penalty transition goes (`ShieldParams.trigger_penalty_on`)
PENALTY_TARGETS = ("proposal", "proposal+actor")


@dataclasses.dataclass(frozen=True)
class ShieldParams:
    """The shields' hyper-parameters in a `dmps_jax.train.config.TrainConfig`
    (`dmps_jax.hyperparams`): the trigger penalty the learner stores, and the certification
    options of the mps / dmps shields (`make_shield`)."""

    TITLE: ClassVar[str] = "shield"
    trigger_penalty: float = param(-0.1, "mps/dmps: reward of the synthetic terminal "
                                   "transition stored on a trigger")
    trigger_penalty_on: str = param("proposal", "td3 with mps/dmps: proposal (the reference: "
                                    "the penalty on the rejected proposal) or proposal+actor "
                                    "(also on the deterministic actor's action pi(obs) "
                                    "whenever the shield would reject it)",
                                    choices=PENALTY_TARGETS)
    continuous: bool = param(False, "mps/dmps: certify the motion between samples too "
                             "(docs/continuous_time.md)")
    disturbance: float = param(0.0, "half width of an additive disturbance on the agent's "
                               "state, every step: the env draws it uniformly, the shield "
                               "certifies against all of it (docs/robust.md); 0 = the "
                               "deterministic model; with true_system: only the box the "
                               "shield certifies against (the true system makes the error)",
                               ge=0)


class _Certifying:
    """A shield whose options ``continuous`` / ``disturbance`` choose its `Certification`
    once, when it is built (``self.certification``; ``ValueError`` for both at once), which
    every call passes down."""

    def __post_init__(self):
        object.__setattr__(self, "certification",
                           certification_of(bool(self.continuous), self.disturbance))


@dataclasses.dataclass(frozen=True)
class MPSShield(_Certifying, Shield):
    continuous: bool = False
    disturbance: float | None = None
    name: ClassVar[str] = "mps"
    plans: ClassVar[bool] = False

    def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None, key=None,
                 axis_name=None, certificate=None):
        return mps_decision(env, params, state, proposed, self.certification,
                            certificate=certificate)


@dataclasses.dataclass(frozen=True)
class DMPSShield(_Certifying, Shield):
    planner: Any
    slots: int | None = None
    continuous: bool = False
    disturbance: float | None = None
    name: ClassVar[str] = "dmps"
    plans: ClassVar[bool] = True

    def __post_init__(self):
        if self.slots is not None and int(self.slots) < 1:
            raise ValueError(f"DMPSShield: slots must be None or >= 1, got {self.slots}")
        super().__post_init__()

    @property
    def horizon(self):
        return getattr(self.planner, "check_horizon", None)

    def __call__(self, env, params, state, proposed, actor_fn, critic_fn, key, axis_name=None,
                 certificate=None):
        if critic_fn is None or actor_fn is None:
            raise ValueError("the dmps shield needs actor_fn and critic_fn (the planner's "
                             "rollout policy and the critic it bootstraps with)")
        return dmps_decision(env, params, state, proposed, critic_fn, actor_fn, key,
                             self.planner, self.certification, axis_name=axis_name,
                             certificate=certificate)

    def batch(self, env, params, states, proposed, actor_fn, critic_fn, keys, axis_name=None,
              certificates=None):
        if self.slots is None:
            return super().batch(env, params, states, proposed, actor_fn, critic_fn, keys,
                                 axis_name, certificates)
        return self._slots(env, params, states, proposed, actor_fn, critic_fn, keys, axis_name,
                           certificates)

    def _slots(self, env, params, states, proposed, actor_fn, critic_fn, keys, axis_name,
               certificates):
        return dmps_slots_decision(env, params, states, proposed, critic_fn, actor_fn, keys,
                                   self.planner, int(self.slots), self.certification,
                                   axis_name, certificates)


SHIELDS = {"none": NoShield, "mps": MPSShield, "dmps": DMPSShield}


def make_shield(name: str, planner=None, slots: int | None = None, continuous: bool = False,
                disturbance: float | None = None):
    """The shield called ``name``; ``planner`` and ``slots`` are only used by ``dmps``
    (default planner: a `ShootingPlanner` with its defaults; ``slots`` None: no slots).
    ``continuous`` / ``disturbance``: the mps and dmps shields' certification options
    (`mps_shield`; ``disturbance`` None: the deterministic model); ``none`` ignores them."""
    if name not in SHIELDS:
        raise ValueError(f"shield must be one of {', '.join(SHIELDS)}, got {name!r}")
    if name == "dmps":
        if planner is None:
            from dmps_jax.shield.planners.shooting import ShootingPlanner
            planner = ShootingPlanner()
        return DMPSShield(planner, slots, bool(continuous), disturbance)
    if name == "mps":
        return MPSShield(bool(continuous), disturbance)
    return NoShield()


def _planner_text(planner) -> str:
    """A planner as ``Class(field=value, ...)``, the fields that differ from their defaults."""
    if not dataclasses.is_dataclass(planner):
        return repr(planner)
    changed = []
    for f in dataclasses.fields(planner):
        value = getattr(planner, f.name)
        default = (f.default_factory() if f.default_factory is not dataclasses.MISSING
                   else f.default)
        if default is dataclasses.MISSING or value != default:
            changed.append(f"{f.name}={value!r}")
    return f"{type(planner).__name__}({', '.join(changed)})"


def describe(shield) -> str:
    """What ``shield`` certifies, in one line: its name, the certification (``sample-time``
    against the deterministic model, ``continuous-time``, or ``robust, disturbance W``) and, for
    dmps, its planner (the fields that differ from the planner's defaults) and planner slots.
    E.g. ``"mps (robust, disturbance 0.001)"``, ``"dmps (sample-time, ShootingPlanner(horizon=2,
    num_candidates=8), 2 planner slots)"``, ``"none (unshielded)"``. The trainer records it
    (``run.json``) and every evaluation reports it (``evaluate(...)["shield"]``), so a result
    says which shield produced it. A shield of another class: its own ``describe()`` if it
    overrides `Shield.describe`, else its ``repr`` (a dataclass's shows every option)."""
    if not isinstance(shield, (NoShield, MPSShield, DMPSShield)):
        own = getattr(type(shield), "describe", None)
        if callable(own) and own is not Shield.describe:
            return shield.describe()
        return repr(shield)
    if shield.name == "none":
        return "none (unshielded)"
    parts = [shield.certification.describe()]
    if shield.plans:
        parts.append(_planner_text(shield.planner))
        if shield.slots:
            parts.append(f"{int(shield.slots)} planner slot{'s' if int(shield.slots) > 1 else ''}")
    return f"{shield.name} ({', '.join(parts)})"
