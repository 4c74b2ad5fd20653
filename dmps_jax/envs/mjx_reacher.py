"""``mjx-reacher``: brax's 2-link ``reacher`` arm on the MJX pipeline, with a keep-out disc for
its fingertip and a joint-speed limit, as a `SafeEnv` the shields accept.

    from dmps_jax.envs.mjx_reacher import MjxReacher
    env = MjxReacher(); params = env.default_params()
    action, info = mps_shield(env, params, state, proposal)     # the MJX step is the model

Needs the ``[brax]`` extra (brax 0.14 and MuJoCo MJX). Not in `dmps_jax.envs.make` (the 13
benchmarks are the paper's; this one compiles for tens of seconds on CPU).

The robot is brax's own (``brax.envs.reacher.Reacher(backend="mjx")``, unchanged): a planar arm
of two 0.1 m / 0.11 m links with hinge joints about z (joint1 limited to [-3, 3] rad by the
MuJoCo limit constraint), armature 1, damping 1, motors of gear 200 (``ctrl`` in [-1, 1] is
the normalised action), gravity along -z (no torque about the joint axes), no collisions;
timestep 0.01 s, two MJX steps per control step (``dt = 0.02`` s). The target is brax's too
(two zero-force slide joints, a point drawn in the disc of radius 0.2).

- ``dynamics``: brax's ``pipeline_step`` (``mujoco.mjx.step``, float32), i.e. exactly the
  simulator step, plus the step counter. The action is used as given (the shields clip it).
- ``is_safe``: finite, joint speeds ``|qd0|, |qd1| <= QD_MAX`` and the fingertip outside the
  keep-out disc (centre `HAZARD_CENTRE`, radius `HAZARD_RADIUS`) by ``DIST_MARGIN``
  (`dmps_jax.envs.borders`): the fingertip is computed from ``q`` by the model's forward
  kinematics (`fingertip`), in float32 within ~1e-7 m of its exact value.
- ``backup_action``: joint-velocity damping ``clip(-BACKUP_GAIN * qd, -1, 1)`` (unsaturated on
  every safe state: ``BACKUP_GAIN * QD_MAX = 1``), which brakes each joint by a factor ~0.2 per
  control step.
- ``is_stable`` (the shields' stable set, overriding the look-ahead of `SafeEnv.is_stable`):
  both joint speeds ``<= QD_REST``, ``|q1| + Q1_DRIFT_PER_SPEED * w <= Q1_REST`` (clear of
  the joint-limit constraint) and fingertip clearance ``>= HAZARD_RADIUS + STABLE_DIST_FACTOR *
  DIST_MARGIN + DRIFT_PER_SPEED * w``, with ``w = |qd0| + |qd1|``. The backup contracts the
  speeds by ~0.19 per step and moves the joints by ~0.0079 s times their speed per step, so
  that clearance minus ``DRIFT_PER_SPEED * w`` (and the joint1 room) never decreases: the set
  is closed under the backup
  (derivation and its limits: ``docs/physics_systems.md``; ``tests/test_mjx_system.py`` checks
  it on the MJX model). No look-ahead step is needed, which keeps one MJX step per backup
  iteration in the compiled check.
- ``backup_horizon``: 12 control steps, three times the longest backup measured from safe
  states at up to the speed limit (4; ``docs/physics_systems.md``).
- ``reward``: brax's: ``-|fingertip - target| - |action|^2``; never terminates (episodes end at
  ``max_steps``). ``observation`` (12): cos and sin of both joint angles, the target, both joint
  speeds, fingertip minus target, fingertip minus hazard centre.
- ``is_safe_between`` (the shields' ``continuous=True``) is not available: ``NotImplementedError``.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.envs.base import EnvParams, SafeEnv, all_finite, next_step_count
from dmps_jax.envs.borders import DIST_MARGIN, STABLE_DIST_FACTOR

#: centre [m] and radius [m] of the fingertip's keep-out disc: straight up from the base, where
#: the stretched arm (reach 0.21 m) passes through it; the start pose points along +x
HAZARD_CENTRE = (0.0, 0.17)
HAZARD_RADIUS = 0.05
#: joint-speed limit [rad/s] (both joints): part of the hazard
QD_MAX = 5.0
#: backup gain: action = -BACKUP_GAIN * qd (torque -200 * BACKUP_GAIN * qd N m)
BACKUP_GAIN = 0.2
#: the stable set: joint speeds at most QD_REST [rad/s], |q1| at most Q1_REST [rad]
QD_REST = 0.01
Q1_REST = 2.9
#: the stable set's extra fingertip clearance [m] and joint1 room [rad] per rad/s of summed
#: joint speed: bound the drift under the backup from there on (about 5x the bounds 0.0020 m
#: and 0.0097 rad derived in docs/physics_systems.md)
DRIFT_PER_SPEED = 0.01
Q1_DRIFT_PER_SPEED = 0.05
#: link lengths [m]: body1 sits 0.1 along body0's x, the fingertip 0.11 along body1's
LINK0, LINK1 = 0.1, 0.11


@functools.lru_cache(maxsize=None)
def brax_reacher():
    """brax's ``Reacher`` on the MJX backend (built once per process; its ``sys`` holds the
    ``mujoco.MjModel`` as ``sys.mj_model``). Built eagerly even when first called inside a
    trace, so that its arrays are constants, not leaked tracers."""
    from brax.envs.reacher import Reacher
    with jax.ensure_compile_time_eval():
        return Reacher(backend="mjx")


@struct.dataclass
class ReacherState:
    """``pipeline``: brax's MJX pipeline state (``q = (q0, q1, target_x, target_y)``, ``qd``
    likewise, ``x``/``xd`` as brax's pipeline left them); ``steps``: steps this episode."""

    pipeline: object
    steps: jax.Array


@struct.dataclass
class ReacherParams(EnvParams):
    """Only the time limit (the hazard and the robot are fixed module constants)."""

    max_steps: int = 200


def fingertip(q: jax.Array) -> jax.Array:
    """The fingertip's (x, y) [m] for joint angles ``q[:2]``: the model's forward kinematics
    (body0 at the origin turning by q0 about z, body1 at LINK0 along it turning by q1, the
    fingertip at LINK1 along body1)."""
    q0, q01 = q[0], q[0] + q[1]
    return jnp.stack([LINK0 * jnp.cos(q0) + LINK1 * jnp.cos(q01),
                      LINK0 * jnp.sin(q0) + LINK1 * jnp.sin(q01)])


def hazard_distance(q: jax.Array) -> jax.Array:
    """Distance [m] from the fingertip to the keep-out disc's centre."""
    return jnp.linalg.norm(fingertip(q) - jnp.asarray(HAZARD_CENTRE, jnp.float32))


@dataclasses.dataclass(frozen=True)
class MjxReacher(SafeEnv):
    """brax's reacher arm (MJX) with a fingertip keep-out disc (see the module docstring)."""

    name: ClassVar[str] = "mjx-reacher"
    reference_class: ClassVar[str] = "brax.envs.reacher.Reacher"
    action_dim: ClassVar[int] = 2
    obs_dim: ClassVar[int] = 12
    backup_horizon: ClassVar[int] = 12

    def __post_init__(self):
        # build brax's robot here, in the caller's (eager) context: built first inside a
        # trace, e.g. the shard_map behind brax's pmap'd reset, its arrays would carry that
        # trace's mesh and clash with arrays of the next jit
        brax_reacher()

    def default_params(self) -> ReacherParams:
        return ReacherParams()

    def initial_state(self, key: jax.Array, params: ReacherParams) -> ReacherState:
        """brax's reset: joint angles U(-0.1, 0.1), joint speeds U(-0.005, 0.005), the target
        uniform in angle and U(0, 0.2) in radius."""
        env = brax_reacher()
        k_q, k_qd, k_r, k_a = jax.random.split(key, 4)
        q = env.sys.init_q + jax.random.uniform(k_q, (4,), minval=-0.1, maxval=0.1)
        qd = jax.random.uniform(k_qd, (4,), minval=-0.005, maxval=0.005)
        r = 0.2 * jax.random.uniform(k_r)
        ang = 2.0 * jnp.pi * jax.random.uniform(k_a)
        q = q.at[2:].set(jnp.stack([r * jnp.cos(ang), r * jnp.sin(ang)]))
        qd = qd.at[2:].set(0.0)
        return ReacherState(pipeline=env.pipeline_init(q, qd), steps=jnp.int32(0))

    def dynamics(self, state: ReacherState, action: jax.Array,
                 params: ReacherParams) -> ReacherState:
        pipeline = brax_reacher().pipeline_step(state.pipeline, jnp.asarray(action, jnp.float32))
        return ReacherState(pipeline=pipeline, steps=next_step_count(state.steps))

    def reward(self, state, action, next_state, params):
        q = next_state.pipeline.q
        dist = jnp.linalg.norm(fingertip(q) - q[2:4])
        reward = -dist - jnp.sum(jnp.square(action))
        return reward.astype(jnp.float32), jnp.array(False)

    def observation(self, state: ReacherState, params: ReacherParams) -> jax.Array:
        q, qd = state.pipeline.q, state.pipeline.qd
        tip = fingertip(q)
        return jnp.concatenate([
            jnp.cos(q[:2]), jnp.sin(q[:2]), q[2:4], qd[:2], tip - q[2:4],
            tip - jnp.asarray(HAZARD_CENTRE, jnp.float32),
        ]).astype(jnp.float32)

    def is_safe(self, state: ReacherState, params: ReacherParams) -> jax.Array:
        q, qd = state.pipeline.q, state.pipeline.qd
        return (all_finite(state.pipeline) & jnp.all(jnp.abs(qd[:2]) <= QD_MAX)
                & (hazard_distance(q) > HAZARD_RADIUS + DIST_MARGIN))

    def reference_stable(self, state: ReacherState, params: ReacherParams) -> jax.Array:
        q, qd = state.pipeline.q, state.pipeline.qd
        speed = jnp.abs(qd[0]) + jnp.abs(qd[1])
        need = HAZARD_RADIUS + STABLE_DIST_FACTOR * DIST_MARGIN + DRIFT_PER_SPEED * speed
        return (jnp.all(jnp.abs(qd[:2]) <= QD_REST)
                & (jnp.abs(q[1]) + Q1_DRIFT_PER_SPEED * speed <= Q1_REST)
                & (hazard_distance(q) >= need))

    def is_stable(self, state, params, continuous: bool = False) -> jax.Array:
        """``reference_stable`` and safe, without `SafeEnv.is_stable`'s look-ahead: closed
        under the backup by the clearance-minus-drift argument of the module docstring."""
        if continuous:
            self.is_safe_between(state, state, params)
        return self.reference_stable(state, params) & self.is_safe(state, params)

    def is_safe_between(self, state, next_state, params):
        raise NotImplementedError(
            f"{self.name}: continuous-time certification is not available (the motion between "
            "MJX samples is not bounded here); use the default sample-time shields")

    def backup_action(self, state: ReacherState, params: ReacherParams) -> jax.Array:
        qd = state.pipeline.qd[:2]
        return jnp.clip(-BACKUP_GAIN * jnp.nan_to_num(qd), -1.0, 1.0).astype(jnp.float32)
