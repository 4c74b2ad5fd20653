"""The `SafeEnv` contract shared by all 13 benchmarks.

An env object is a frozen dataclass: it holds only what fixes array shapes (action and
observation sizes, the backup horizon), hashes by value, and is passed to `jit` as a static
argument. Everything numeric lives in an `EnvParams` pytree (traced), and the episode lives in an
env-specific state pytree with at least a `steps` field (int32, steps taken this episode).

Pure functions every env implements (all jittable, all vmappable, none of them call `step`):

- ``initial_state(key, params) -> state``            a fresh episode's first state
- ``dynamics(state, action, params) -> state``       the deterministic transition the shield uses as
                                                     its perfect model; it moves the hazards and
                                                     increments ``steps``; ``action`` is in
                                                     [-1, 1]^d (it is not clipped here, exactly as in
                                                     the reference code)
- ``reward(state, action, next_state, params) -> (reward, terminated)``  terminated = task success
- ``observation(state, params) -> obs``              float32 vector of length ``obs_dim``
- ``is_safe(state, params) -> bool``                 False for any non-finite state; conservative
                                                     with respect to the real-number hazard
                                                     definition (`dmps_jax.envs.borders`)
- ``reference_stable(state, params) -> bool``        the reference code's ``stable`` predicate
- ``backup_action(state, params) -> action``         the backup policy, an action in [-1, 1]^d

Provided here:

- ``is_stable``: the stable set the shields use, ``reference_stable`` tightened so that it is
  closed under the backup (see `is_stable`).
- ``is_safe_between(state, next_state, params)``: continuous-time safety of one step (the whole
  motion between the two samples; the shields' ``continuous=True`` option).
- ``validate_params(params)``: host-side check that ``params`` lie in the range where the
  safety guarantee is tested; ``ValueError`` naming the field and its range otherwise.
- ``reset(key, params) -> (obs, state)``
- ``step(key, state, action, params) -> (obs, state, reward, terminated, truncated, info)``
  = sanitise the action + ``dynamics`` + ``commit``.
- ``commit(key, state, action, next_state, params)``: ``step`` with the successor given (a
  shield's certified ``info.next_state``): ``reward`` + time limit + auto-reset.  ``terminated`` is success,
  ``truncated`` is the time limit without success. On either, the returned ``obs``/``state`` are
  those of a new episode and ``info["final_obs"]``/``info["final_state"]`` hold the true last ones
  (bootstrap time-outs from ``final_obs``). ``info["unsafe"]`` says whether the state reached by
  this step (before any reset) is unsafe.

Out-of-range actions: the one clamp rule of the package is `sanitize_action` (NaN -> 0,
+-inf -> +-1, then clip to [-1, 1]); ``step`` applies it, and so do the shields, the planners
and the wrappers. `validate_action` adds the validity flag the shields act on: a proposal with
a non-finite component is invalid (reason ``INVALID_ACTION``, a trigger, never executed by MPS
or DMPS). A wrongly shaped action raises ``ValueError`` at trace time. Why +-inf saturates
instead of mapping to 0: see ``docs/benchmarks.md`` ("The action clamp").
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array


@struct.dataclass
class EnvParams:
    """Traced numeric parameters common to all envs. ``max_steps``: the episode's time limit."""

    max_steps: int = 500


def tree_select(pred: Array, on_true: Any, on_false: Any) -> Any:
    """Leaf-wise ``where(pred, on_true, on_false)`` for two pytrees of the same structure."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def all_finite(tree: Any) -> Array:
    """True iff every floating and complex leaf of ``tree`` is finite everywhere (a complex
    value only when both its parts are); integer and bool leaves are finite by construction.
    Any other leaf (a PRNG key, a string, an object or void array) is refused with a
    ``TypeError`` naming its dtype: finiteness is not defined for it, and a safety check must
    not pass it silently."""
    checks = []
    for x in jax.tree_util.tree_leaves(tree):
        dtype = getattr(x, "dtype", None)
        if dtype is None:
            import numpy as np
            dtype = np.asarray(x).dtype
        if jnp.issubdtype(dtype, jnp.inexact):
            checks.append(jnp.all(jnp.isfinite(x)))
        elif not (jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.bool_)):
            raise TypeError(f"all_finite: a state leaf of dtype {dtype} is neither floating, "
                            "complex, integer nor bool; its finiteness is undefined (keep "
                            "such values out of the state)")
    return jnp.all(jnp.stack(checks)) if checks else jnp.array(True)


#: the step counter saturates here instead of wrapping (int32)
MAX_STEPS_COUNT = 2**31 - 1


def next_step_count(steps: Array) -> Array:
    """``steps + 1``, saturating at `MAX_STEPS_COUNT` so that the int32 counter never wraps
    negative (a wrapped counter would never reach the time limit again)."""
    steps = jnp.asarray(steps, jnp.int32)
    return steps + (steps < MAX_STEPS_COUNT).astype(jnp.int32)


def _fmt(arr) -> str:
    """A parameter value for an error message: a scalar as ``%g``, an array as a list."""
    return f"{float(arr):g}" if arr.ndim == 0 else str([float(f"{v:g}") for v in arr.ravel()])


def sanitize_action(action: Array) -> Array:
    """The package's one action clamp (`SafeEnv.step`, the shields, the planners, the
    wrappers): float32, NaN -> 0, +-inf -> +-1, then every component clipped to [-1, 1].
    Elementwise, any shape. +-inf saturates like any finite value beyond +-1 (the clamp is
    monotone in each component); NaN has no sign and goes to the centre of the box."""
    action = jnp.nan_to_num(jnp.asarray(action, jnp.float32), nan=0.0, posinf=1.0, neginf=-1.0)
    return jnp.clip(action, -1.0, 1.0)


def validate_action(env: "SafeEnv", action: Array) -> tuple[Array, Array]:
    """``(sanitize_action(action), valid)`` for one proposal of ``env``: ``valid`` (a bool
    scalar) is False if any component is non-finite. The shields never execute an invalid
    proposal (they report ``INVALID_ACTION`` and trigger); the clamped action is only what
    their checks see. Raises ``ValueError`` at trace time unless the shape is ``(action_dim,)``."""
    env.check_action_shape(action)
    return sanitize_action(action), jnp.all(jnp.isfinite(jnp.asarray(action, jnp.float32)))


@dataclasses.dataclass(frozen=True)
class SafeEnv:
    """Base class of the 13 benchmarks. Subclasses set the class attributes below and implement
    the seven pure functions listed in the module docstring."""

    name: ClassVar[str]            # canonical id, e.g. "double-gates+-point"
    reference_class: ClassVar[str]  # the reference code's class name, e.g. "ThickDoubleGatePoint"
    action_dim: ClassVar[int]
    obs_dim: ClassVar[int]
    #: fixed number of backup steps the recoverability check may take before it gives up
    backup_horizon: ClassVar[int]

    # ---- to implement -------------------------------------------------------------------
    def default_params(self) -> EnvParams:
        raise NotImplementedError

    def initial_state(self, key: Array, params: EnvParams) -> Any:
        raise NotImplementedError

    def dynamics(self, state: Any, action: Array, params: EnvParams) -> Any:
        raise NotImplementedError

    def reward(self, state: Any, action: Array, next_state: Any, params: EnvParams):
        raise NotImplementedError

    def observation(self, state: Any, params: EnvParams) -> Array:
        raise NotImplementedError

    def is_safe(self, state: Any, params: EnvParams) -> Array:
        raise NotImplementedError

    def reference_stable(self, state: Any, params: EnvParams) -> Array:
        raise NotImplementedError

    def backup_action(self, state: Any, params: EnvParams) -> Array:
        raise NotImplementedError

    # ---- provided -----------------------------------------------------------------------
    def stable_core(self, state: Any, params: EnvParams) -> Array:
        """``reference_stable`` with its hazard regions widened by the border margins of
        `dmps_jax.envs.borders` where float32 can misjudge them (gates, dynamic obstacles,
        road2d override this); the reference predicate itself elsewhere."""
        return self.reference_stable(state, params)

    def is_safe_between(self, state: Any, next_state: Any, params: EnvParams) -> Array:
        """Continuous-time safety of one model step: True only if the whole motion from
        ``state`` to ``next_state = dynamics(state, a, params)`` (both samples included) is
        provably safe, with the agent moving as the Euler model moves it and the hazards at
        their known rates (`dmps_jax.envs.continuous`). Conservative: an inconclusive bound is
        False. This default, both end points `is_safe`, is exact where the safe set is convex in
        the state and the motion interpolates the state linearly (road, road2d, mount-car, and
        a user `System`, whose motion between samples the package does not know); the gate,
        obstacle and box envs override it."""
        return self.is_safe(state, params) & self.is_safe(next_state, params)

    def is_stable(self, state: Any, params: EnvParams, continuous: bool = False) -> Array:
        """The shields' stable set: ``stable_core(s)`` and ``is_safe(s)``, and the same two
        hold one backup step later.

        The reference's stable sets allow a small speed, so a "stable" state right at a hazard
        border can drift into the hazard on the next backup step. Requiring the backup successor
        to be safe and reference-stable too removes that: the backup brakes the successor to zero
        speed, so it is a fixed point of the backup and stays where it is, safe. (Exact zero in
        float32 needs care: in the dynamic envs the residual speed after braking moves a position
        at hazard radii (>= 0.65) by far less than half a float32 ulp, so it does not move; the
        static point tasks snap speeds below ``StaticParams.rest_snap`` to zero.) Mount-car is the
        exception: its stable set (v >= 0) is not invariant, but the backup keeps the car safe and
        brings it back into the stable set within the backup horizon (tested).

        ``continuous`` (static): the look-ahead step must also be safe between the samples
        (`is_safe_between`) and both states must rest clear of every hazard region
        (`rests_clear`), so that the stable set is closed under the backup in continuous time
        as well (a resting agent does not move, but the hazards do)."""
        nxt = self.dynamics(state, self.backup_action(state, params), params)
        core = (self.stable_core(state, params) & self.is_safe(state, params)
                & self.stable_core(nxt, params))
        if not continuous:
            return core & self.is_safe(nxt, params)
        return (core & self.rests_clear(state, params) & self.rests_clear(nxt, params)
                & self.is_safe_between(state, nxt, params))

    def rests_clear(self, state: Any, params: EnvParams) -> Array:
        """Continuous-time stable sets: True only if an agent resting at ``state``'s position
        passes `is_safe_between` whatever the hazards do (it lies outside every region a moving
        hazard can reach, with twice the tolerance `is_safe_between` uses). With it, a stable
        state's backup successor (at rest, same position) is stable again in continuous time.
        True here, where nothing but the agent moves (the static tasks, a user `System`); the
        dynamic envs override it."""
        del state, params
        return jnp.array(True)

    #: length of the agent's state vector an additive disturbance acts on, and the flag of the
    #: optional robust capability: 0 here, > 0 for an env that is also a
    #: `dmps_jax.envs.robust.RobustEnv` (its methods: ``docs/robust.md``)
    disturbance_dim: ClassVar[int] = 0

    def param_ranges(self) -> dict[str, tuple[float, float]]:
        """The tested range ``(low, high)`` (inclusive, every element of an array field) of each
        safety-relevant ``EnvParams`` field; fields not listed only need to be finite. Inside
        these ranges (and `param_relations`) the shields' guarantee is tested by parameter
        sweeps (``tests/test_param_ranges.py``); `validate_params` refuses the rest."""
        return {"max_steps": (1, MAX_STEPS_COUNT)}

    def param_relations(self, params: EnvParams) -> list[str]:
        """Violated relations between parameters (one message each), evaluated in float64 on
        concrete values; empty when all hold."""
        del params
        return []

    def validate_params(self, params: EnvParams) -> EnvParams:
        """``params`` if every field is finite and inside `param_ranges` and
        `param_relations` hold; else ``ValueError`` with one line naming each offending field
        and its tested range. Host-side: ``params`` must be concrete (call it before ``jit``;
        ``TypeError`` for traced values)."""
        import numpy as np

        problems = []
        ranges = self.param_ranges()
        for field in dataclasses.fields(params):
            value = getattr(params, field.name)
            if isinstance(value, jax.core.Tracer):
                raise TypeError(f"{self.name}: validate_params needs concrete params, "
                                f"`{field.name}` is traced (validate before jit)")
            arr = np.asarray(value, np.float64)
            if not np.all(np.isfinite(arr)):
                problems.append(f"{field.name}={_fmt(arr)} is not finite")
            elif field.name in ranges:
                lo, hi = ranges[field.name]
                if np.any(arr < lo) or np.any(arr > hi):
                    problems.append(f"{field.name}={_fmt(arr)} outside [{lo:g}, {hi:g}]")
        if not problems:
            problems = self.param_relations(params)
        if problems:
            raise ValueError(
                f"{self.name}: parameters outside the range where the shield's guarantee is "
                f"tested: {'; '.join(problems)} (docs/safety.md)")
        return params

    def check_action_shape(self, action: Array) -> None:
        """Raise ``ValueError`` (at trace time) unless ``action`` has shape ``(action_dim,)``."""
        shape = jnp.shape(action)
        if shape != (self.action_dim,):
            raise ValueError(
                f"{self.name}: action must have shape ({self.action_dim},), got {shape}")

    def reset(self, key: Array, params: EnvParams):
        """A new episode: ``(obs, state)``."""
        state = self.initial_state(key, params)
        return self.observation(state, params), state

    def step(self, key: Array, state: Any, action: Array, params: EnvParams,
             disturbance=None):
        """One environment step with auto-reset (see the module docstring). ``disturbance``:
        None (the deterministic model), or the half widths ``W`` of an additive disturbance box
        (`disturb`; a scalar or ``(disturbance_dim,)``): the state reached gets ``w ~ U[-W, W]``
        drawn from ``key`` (the disturbed system that robust certification covers).
        ``commit(key, state, action, dynamics(state, action, params), params, disturbance)``
        with the action clamped (`sanitize_action`)."""
        self.check_action_shape(action)
        action = sanitize_action(action)
        return self.commit(key, state, action, self.dynamics(state, action, params), params,
                           disturbance)

    def commit(self, key: Array, state: Any, action: Array, next_state: Any, params: EnvParams,
               disturbance=None):
        """`step` with the model's successor given: ``next_state`` (a shield's
        ``info.next_state``, the successor it certified for ``action``) is the state reached,
        with no second ``dynamics``; reward, time limit, ``info`` and auto-reset as in `step`.
        So the state a shield certified is the state executed, bit for bit, however the shield
        and this function were compiled (``docs/safety.md``). ``action`` is the executed action
        (in range; it enters the reward)."""
        if disturbance is not None:
            from dmps_jax.envs.robust import disturbance_box
            key, k_w = jax.random.split(key)
            W = disturbance_box(self, disturbance)
            next_state = self.disturb(
                next_state, jax.random.uniform(k_w, W.shape, jnp.float32, -1.0, 1.0) * W)
        reward, terminated = self.reward(state, action, next_state, params)
        terminated = jnp.asarray(terminated, bool)
        truncated = (next_state.steps >= params.max_steps) & ~terminated
        final_obs = self.observation(next_state, params)
        reset_obs, reset_state = self.reset(key, params)
        done = terminated | truncated
        info = {
            "final_obs": final_obs,
            "final_state": next_state,
            "unsafe": ~self.is_safe(next_state, params),
        }
        obs = jnp.where(done, reset_obs, final_obs)
        state_out = tree_select(done, reset_state, next_state)
        return obs, state_out, jnp.asarray(reward, jnp.float32), terminated, truncated, info

    # ---- spaces (gymnax style, `dmps_jax.envs.spaces`) ----------------------------------
    def action_space(self, params: EnvParams):
        """The `spaces.Box` [-1, 1]^action_dim of normalised actions."""
        from dmps_jax.envs.spaces import Box, action_bounds
        return Box(*action_bounds(self))

    def observation_space(self, params: EnvParams):
        """The `spaces.Box` of ``observation`` (`spaces.observation_bounds`)."""
        from dmps_jax.envs.spaces import Box, observation_bounds
        return Box(*observation_bounds(self, params))
