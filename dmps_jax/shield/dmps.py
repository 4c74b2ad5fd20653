"""The DMPS shield: execute the proposal if it is recoverable, else plan and execute the plan's
first action (receding horizon; nothing is reused between steps).

``dmps_shield(env, params, state, proposed, q_fn, pi_fn, key, planner=ShootingPlanner(),
axis_name=None) -> (action, ShieldInfo)`` is the public, pure, jittable entry point (``env`` and
``planner`` are static; ``q_fn`` / ``pi_fn`` are pytrees such as ``jax.tree_util.Partial(apply,
weights)``, so new weights do not recompile):

1. ``validate_action`` (`dmps_jax.envs.base`): a proposal with a non-finite component is
   invalid (reason ``INVALID_ACTION``, a trigger); finite proposals are clipped to [-1, 1] and
   the clipped action is the one checked and, if accepted, executed.
2. ``check_recoverable`` on the clipped proposal; if certified, execute it. The check uses the
   planner's ``check_horizon`` when it has one (else ``env.backup_horizon``), so proposals and
   plans are certified alike.
3. otherwise (a trigger) run ``planner.plan`` from ``state``; its first action is certified again
   by the shield's own `check_recoverable` (`recheck_plan`) and executed if it passes, else the
   backup action runs (``plan_rejected``). Every planner call counts as a trigger. The planner's
   backup candidate guarantees a certified action whenever ``state`` was reached through a
   shield, whatever the critic returns.

``ShieldInfo(triggered, reason, backup_steps, fallback_certified, plan, plan_rejected)``:
``reason`` / ``backup_steps`` describe the *proposal's* check; ``fallback_certified`` whether the
backup action from ``state`` is certified (see `dmps_jax.shield.mps`); ``plan`` is the planner's
`PlanInfo` when triggered (its ``first_certified`` is the planner's own claim);
``plan_rejected``: the planner claimed a certified first action that the shield's re-check
rejected, so the backup ran. When not triggered, ``plan`` is a placeholder of the same shapes and
dtypes: ``plan`` zeros except ``plan[0]`` = the executed action, ``plan_len = 0``, ``score = 0``,
``num_certified = 0``, ``num_candidates = 0`` (no state was planned), ``first_certified = True``
(the executed proposal is certified).

Cost, and how the planner is gated
- One call: the planner sits in ``lax.cond(triggered, plan, skip)``, so an accepted proposal pays
  only for its own recoverability check (one ``dynamics`` step plus at most ``backup_horizon`` backup
  steps); a trigger pays check + one planner call.
- Under ``jax.vmap`` a ``cond`` whose predicate is batched becomes a ``select``: both branches run
  for every element, i.e. the planner runs on *every* step of *every* element even if nobody
  triggered. To avoid that, vmap with a named axis and pass it: ``jax.vmap(partial(dmps_shield, ...,
  axis_name="batch"), axis_name="batch")``. The predicate becomes ``psum(triggered, "batch") > 0``,
  which is unbatched, so the ``cond`` stays a real ``cond``: a batch where nobody triggers pays only
  the B checks, and a batch where anybody triggers pays the B checks + B planner calls (the planner
  is vmapped over the whole batch; the non-triggered elements' plans are discarded).
- ``dmps_shield_batch`` does exactly that for states with a leading batch axis (equivalent to an
  explicit ``any(triggered)`` over the batch). It is the cheapest correct way without
  data-dependent shapes: planning only the triggered elements would need a dynamic gather.
  Inside another ``vmap`` (e.g. over seeds) the predicate is batched again; give that axis a name
  and psum over it too, or use ``lax.map`` for the outer loop.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import EnvParams, SafeEnv, tree_select, validate_action
from dmps_jax.shield.certificate import Certificate
from dmps_jax.shield.certification import Certification, certification_of
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.planners.types import PlanInfo
from dmps_jax.shield.recoverable import INVALID_ACTION, validate_concrete_params
from dmps_jax.shield.types import ShieldInfo

_BATCH_AXIS = "_dmps_shield_batch"


def _placeholder_info(shapes: PlanInfo, action: jax.Array) -> PlanInfo:
    zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    plan = zeros.plan
    if plan.ndim == 2 and plan.shape[0] >= 1:
        plan = plan.at[0].set(action.astype(plan.dtype))
    return dataclasses.replace(zeros, plan=plan,
                               first_certified=jnp.ones(shapes.first_certified.shape, bool))


def recheck_plan(how: Certification, env, params, state, action, horizon):
    """``(action', ok, next_state, certificate)``: ``action'`` is the planner's first
    ``action`` validated like a proposal (`validate_action`: clipped to [-1, 1]; invalid if
    non-finite), ``ok`` whether it is valid and passes the shield's own check
    (``how.successor``, the check that certifies proposals),
    ``next_state`` / ``certificate`` the successor that check certified and its roll-out. The
    shields execute ``action'`` (committing ``next_state``) only when ``ok``, else the backup.
    A planner's own certificate is never trusted: a planner may be a user's, and the shooting
    planner certifies on look-ahead states it computes batched, in another compilation
    (``docs/safety.md``)."""
    action, valid = validate_action(env, action)
    check, nxt, cert = how.successor(env, params, state, action, horizon)
    return action, valid & check.certified, nxt, cert


def dmps_shield(env: SafeEnv, params: EnvParams, state: Any, proposed: jax.Array, q_fn, pi_fn,
                key: jax.Array, planner=ShootingPlanner(),
                axis_name: str | None = None,
                continuous: bool = False, disturbance=None,
                certificate: Certificate | None = None) -> tuple[jax.Array, ShieldInfo]:
    """One DMPS-shielded decision (see the module docstring). ``axis_name``: the name of an
    enclosing ``vmap`` axis to gate the planner on "anybody in the batch triggered".
    ``continuous`` (a static Python bool): certify in continuous time (`check_recoverable`);
    the planner's candidate checks are switched to continuous time too (its ``continuous``
    field; ``TypeError`` for a planner without one). ``disturbance``: None or the half widths
    ``W`` of an additive disturbance box (may be traced): the proposal, the fallback and the
    planner's candidates are certified for every disturbance sequence in ``W`` (the planner's
    ``plan(..., disturbance=W)``; ``TypeError`` for a planner without robust certification).
    ``certificate``: the previous call's ``info.certificate`` (as in `mps_shield`); commit
    ``info.next_state`` (`SafeEnv.commit`)."""
    return dmps_decision(env, params, state, proposed, q_fn, pi_fn, key, planner,
                         certification_of(bool(continuous), disturbance), axis_name,
                         certificate)


def dmps_decision(env: SafeEnv, params: EnvParams, state: Any, proposed: jax.Array, q_fn,
                  pi_fn, key: jax.Array, planner, how: Certification,
                  axis_name: str | None = None,
                  certificate: Certificate | None = None) -> tuple[jax.Array, ShieldInfo]:
    """`dmps_shield` with its certification given as the object ``how``
    (`dmps_jax.shield.certification`; a protocol shield passes its own); the planner is
    switched to it (``how.planner``)."""
    validate_concrete_params(env, params)
    horizon = getattr(planner, "check_horizon", None)
    planner = how.planner(planner)
    action, valid = validate_action(env, proposed)
    check, nxt, cert = how.successor(env, params, state, action, horizon)
    accept = valid & check.certified
    triggered = ~accept

    def run_plan():
        return how.plan(planner, env, params, state, q_fn, pi_fn, key)

    plan_shapes = jax.eval_shape(run_plan)
    placeholder = _placeholder_info(plan_shapes[1], action)

    def plan_branch(_):
        a, info = run_plan()
        a, ok, p_nxt, p_cert = recheck_plan(how, env, params, state,
                                            jnp.asarray(a, jnp.float32), horizon)
        return a, info, ok, p_nxt, p_cert

    def skip_branch(_):
        return action, placeholder, jnp.array(True), nxt, cert

    if axis_name is None:
        pred = triggered
    else:
        pred = jax.lax.psum(triggered.astype(jnp.int32), axis_name) > 0
    plan_action, plan_info, plan_ok, plan_nxt, plan_cert = jax.lax.cond(
        pred, plan_branch, skip_branch, None)
    back = how.fallback(env, params, state, certificate, horizon)
    use_plan = triggered & plan_ok
    executed = jnp.where(accept, action, jnp.where(plan_ok, plan_action, back.action))
    plan_info = tree_select(triggered, plan_info, placeholder)
    info = ShieldInfo(
        triggered=triggered,
        reason=jnp.where(valid, check.reason, INVALID_ACTION).astype(jnp.int32),
        backup_steps=check.backup_steps,
        fallback_certified=back.certified,
        fallback_time_limited=back.time_limited,
        plan=plan_info,
        plan_rejected=triggered & plan_info.first_certified & ~plan_ok,
        next_state=tree_select(accept, nxt, tree_select(use_plan, plan_nxt, back.next_state)),
        certificate=tree_select(accept, cert, tree_select(use_plan, plan_cert,
                                                          back.certificate)),
    )
    return executed, info


def dmps_shield_batch(env: SafeEnv, params: EnvParams, states: Any, proposed: jax.Array, q_fn,
                      pi_fn, keys: jax.Array, planner=ShootingPlanner(),
                      continuous: bool = False,
                      disturbance=None,
                      certificates: Certificate | None = None,
                      slots: int | None = None) -> tuple[jax.Array, ShieldInfo]:
    """`dmps_shield` over a leading batch axis of ``states`` / ``proposed`` / ``keys`` (and
    ``certificates``, the previous call's ``info.certificate``; ``params``, ``q_fn``, ``pi_fn``
    and ``disturbance`` shared). ``slots`` None: the planner runs (for the whole batch) only if
    some element triggered (a named ``vmap`` axis + ``psum`` keeps the ``cond`` a real
    ``cond``), so one trigger costs a planner call per element; ``slots=K``: only the first K
    triggered elements plan (`dmps_shield_slots`)."""
    how = certification_of(bool(continuous), disturbance)
    if slots is not None:
        return dmps_slots_decision(env, params, states, proposed, q_fn, pi_fn, keys, planner,
                                   slots, how, None, certificates)

    def one(s, a, k, c):
        return dmps_decision(env, params, s, a, q_fn, pi_fn, k, planner, how,
                             axis_name=_BATCH_AXIS, certificate=c)

    return jax.vmap(one, axis_name=_BATCH_AXIS)(states, proposed, keys, certificates)


def dmps_shield_slots(env: SafeEnv, params: EnvParams, states: Any, proposed: jax.Array, q_fn,
                      pi_fn, keys: jax.Array, planner, slots: int, axis_name=None,
                      continuous: bool = False, disturbance=None,
                      certificates: Certificate | None = None) -> tuple[jax.Array, ShieldInfo]:
    """`dmps_shield_batch` with ``slots`` planner slots: the planner runs only for the first
    ``slots`` triggered envs of the batch (in env order, ``lax.top_k``: fixed shapes), vmapped
    over the slots; a triggered env without a slot executes its certified fallback, as MPS
    does, and reports ``ShieldInfo.no_slot``. One trigger in a batch of 1,024 so costs one
    slot's planner calls, not 1,024. ``axis_name``: enclosing vmap axes the planner gate psums
    over. As safe as MPS: every executed action is a certified proposal, a plan's first action
    the shield's own check certified (`recheck_plan`), or the fallback."""
    return dmps_slots_decision(env, params, states, proposed, q_fn, pi_fn, keys, planner,
                               slots, certification_of(bool(continuous), disturbance),
                               axis_name, certificates)


def dmps_slots_decision(env: SafeEnv, params: EnvParams, states: Any, proposed: jax.Array,
                        q_fn, pi_fn, keys: jax.Array, planner, slots: int, how: Certification,
                        axis_name=None, certificates: Certificate | None = None
                        ) -> tuple[jax.Array, ShieldInfo]:
    """`dmps_shield_slots` with its certification given as the object ``how``
    (`dmps_jax.shield.certification`)."""
    if int(slots) < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    validate_concrete_params(env, params)
    horizon = getattr(planner, "check_horizon", None)
    planner = how.planner(planner)

    def check(s, p, c):
        action, valid = validate_action(env, p)
        rec, nxt, cert = how.successor(env, params, s, action, horizon)
        return action, valid, rec, nxt, cert, how.fallback(env, params, s, c, horizon)

    action, valid, rec, nxt, cert, back = jax.vmap(check)(states, proposed, certificates)
    backup = back.action
    accept = valid & rec.certified
    triggered = ~accept
    n = triggered.shape[0]
    k = min(int(slots), n)
    # the first k triggered envs, in env order (fixed shapes)
    _, idx = jax.lax.top_k(jnp.where(triggered, n - jnp.arange(n), 0), k)
    used = triggered[idx]
    sub_states = jax.tree_util.tree_map(lambda x: x[idx], states)

    def plan_one(s, key):
        a, info = how.plan(planner, env, params, s, q_fn, pi_fn, key)
        return (info,) + recheck_plan(how, env, params, s, jnp.asarray(a, jnp.float32),
                                      horizon)

    def plan_all(_):
        return jax.vmap(plan_one)(sub_states, keys[idx])

    shapes = jax.eval_shape(plan_all, None)

    def skip(_):
        return jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    pred = jnp.any(used)
    if axis_name is not None:
        pred = jax.lax.psum(pred.astype(jnp.int32), axis_name) > 0
    plan_info, plan_action, plan_ok, plan_nxt, plan_cert = jax.lax.cond(
        pred, plan_all, skip, None)
    plan_action = jnp.where(plan_ok[:, None], plan_action, backup[idx])
    executed = jnp.where(accept[:, None], action, backup)
    executed = executed.at[idx].set(jnp.where(used[:, None], plan_action, executed[idx]))
    # the committed successor and its certificate: the proposal's, else the fallback's,
    # replaced by the plan's in the slots whose plan the re-check certified
    committed = jax.vmap(tree_select)(accept, (nxt, cert), (back.next_state,
                                                             back.certificate))
    take = used & plan_ok
    committed = jax.tree_util.tree_map(
        lambda full, got: full.at[idx].set(
            jnp.where(take.reshape((k,) + (1,) * (got.ndim - 1)), got, full[idx])),
        committed, (plan_nxt, plan_cert))
    rejected = jnp.zeros((n,), bool).at[idx].set(
        used & plan_info.first_certified & ~plan_ok)
    has_slot = jnp.zeros((n,), bool).at[idx].set(used)
    one_shape = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype),
                                       shapes[0])
    info = jax.vmap(lambda a: _placeholder_info(one_shape, a))(action)
    info = jax.tree_util.tree_map(
        lambda full, got: full.at[idx].set(
            jnp.where(used.reshape((k,) + (1,) * (got.ndim - 1)), got, full[idx])),
        info, plan_info)
    return executed, ShieldInfo(
        triggered=triggered,
        reason=jnp.where(valid, rec.reason, INVALID_ACTION).astype(jnp.int32),
        backup_steps=rec.backup_steps, fallback_certified=back.certified, plan=info,
        fallback_time_limited=back.time_limited,
        no_slot=triggered & ~has_slot, plan_rejected=rejected, next_state=committed[0],
        certificate=committed[1])
