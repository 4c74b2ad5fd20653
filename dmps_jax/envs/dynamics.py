"""Agent dynamics and state types shared by the 8 dynamic benchmarks (gates and obstacles).

Units: lengths in world units ("metres"), time in seconds, angles in radians. Both models are one
explicit Euler step of length ``dt`` that uses only the *old* state on the right-hand side (the
position moves with the previous, already clipped velocity), exactly as the reference code
(GitHub ``arkobnrjee/dmps``, ``envs/*.py``). The functions are pure and jittable and take the
*physical* input (the policy action in [-1, 1]^2 times ``max_act``); they never clip the input.

State pytrees (``flax.struct``; every field a JAX array, float32 except ``steps``):

- `PointState` (double integrator): ``pos`` (2,) position, ``vel`` (2,) velocity [1/s],
  ``hazard`` (k,) hazard angles [rad], ``steps`` int32 steps taken this episode.
- `CarState` (differential drive): ``pose`` (5,) = (x, y, theta, v, omega): position, heading
  [rad, never wrapped], forward speed [1/s], turn rate [rad/s]; ``hazard``, ``steps`` as above.

``hazard`` holds the gate angles (k = 1 single gate, k = 2 double gates; the centre of each ring's
opening) or the 6 obstacle angles on their orbits (dynamic-obstacles).
"""
from __future__ import annotations

import abc
import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.envs.base import EnvParams, SafeEnv, all_finite, next_step_count

Array = jax.Array


@struct.dataclass
class PointState:
    """Double-integrator agent plus hazards. ``pos`` (2,) [m], ``vel`` (2,) [m/s] (each component
    in [-max_vel, max_vel]), ``hazard`` (k,) [rad], ``steps`` int32."""

    pos: Array
    vel: Array
    hazard: Array
    steps: Array


@struct.dataclass
class CarState:
    """Differential-drive agent plus hazards. ``pose`` (5,) = (x [m], y [m], theta [rad, heading,
    not wrapped], v [m/s, forward speed in [-max_vel, max_vel]], omega [rad/s, in
    [-max_omega, max_omega]]), ``hazard`` (k,) [rad], ``steps`` int32."""

    pose: Array
    hazard: Array
    steps: Array


def double_integrator(pos: Array, vel: Array, a: Array, dt, max_v) -> tuple[Array, Array]:
    """One step of the point agent.

    ``pos`` (2,) [m], ``vel`` (2,) [m/s], ``a`` (2,) acceleration [m/s^2] (physical, not clipped),
    ``dt`` [s], ``max_v`` [m/s] per-component speed limit. Returns ``(pos', vel')`` with
    ``pos' = pos + vel dt`` (the old velocity) and ``vel' = clip(vel + a dt, -max_v, max_v)``
    component-wise (so the speed is at most ``sqrt(2) max_v``)."""
    new_pos = pos + vel * dt
    new_vel = jnp.clip(vel + a * dt, -max_v, max_v)
    return new_pos, new_vel


def differential_drive(pose5: Array, a: Array, dt, max_v, max_omega, turn_gain=3.0) -> Array:
    """One step of the car (unicycle driven by two wheel accelerations).

    ``pose5`` = (x [m], y [m], theta [rad], v [m/s], omega [rad/s]); ``a`` (2,) = (left, right)
    wheel inputs [m/s^2] (physical, not clipped); ``dt`` [s]; ``max_v`` [m/s] and ``max_omega``
    [rad/s] the limits of v and omega; ``turn_gain`` [1/m] turns the wheel difference into angular
    acceleration. Explicit Euler with the old values, as the reference:

        x += v cos(theta) dt;  y += v sin(theta) dt;  theta += omega dt;
        v += (a0 + a1)/2 dt;   omega += turn_gain (a0 - a1) dt

    then ``v`` is clipped to [-max_v, max_v] and ``omega`` to [-max_omega, max_omega]; ``theta`` is
    never wrapped. Braking with equal wheel inputs leaves ``omega`` unchanged."""
    theta, v, omega = pose5[2], pose5[3], pose5[4]
    delta = jnp.stack([v * jnp.cos(theta), v * jnp.sin(theta), omega,
                       0.5 * (a[0] + a[1]), turn_gain * (a[0] - a[1])])
    nxt = pose5 + delta * dt
    v_new = jnp.clip(nxt[3], -max_v, max_v)
    omega_new = jnp.clip(nxt[4], -max_omega, max_omega)
    return jnp.stack([nxt[0], nxt[1], nxt[2], v_new, omega_new])


def wrap_angle(theta: Array) -> Array:
    """The reference hazard wrap: ``if t > pi: t -= 2 pi``, then ``if t < -pi: t += 2 pi``, per
    element, with strict comparisons (so +-pi themselves are kept) and one correction each way
    (it assumes the angle moved by less than 2 pi since the last wrap). In float32, "pi" is
    ``float32(pi)`` (slightly above the real pi)."""
    theta = jnp.where(theta > jnp.pi, theta - 2 * jnp.pi, theta)
    return jnp.where(theta < -jnp.pi, theta + 2 * jnp.pi, theta)


def f32(x) -> Array:
    """``x`` as a float32 array. Arithmetic that combines parameters with each other
    (``rate * dt``, ``0.85 - 0.2``) goes through this, so that it is done in float32 whether the
    parameters are traced or concrete Python floats (which Python would combine in float64:
    ``0.85 - 0.2`` is 0.6499999999999999, rounding to float32 0.65 instead of float32's own
    0.65000004; a closed-over and a traced ``params`` would then disagree at a border)."""
    return jnp.asarray(x, jnp.float32)


def advance_hazard(theta: Array, rate, dt, double_update: bool = False) -> Array:
    """Move hazard angles by ``rate dt`` [rad] and wrap (`wrap_angle`). With ``double_update``
    (the reference ObstaclesCar), ``rate dt`` is added a second time *after* the wrap, so the
    returned angle can exceed pi by up to ``rate dt`` and the effective rate is ``2 rate``.
    ``rate dt`` is computed in float32. The sum is rounded before the wrap in every
    compilation: without the barrier XLA may fold ``(theta + step) - 2 pi`` into ``theta +
    (step - 2 pi)`` in one compiled function and not in another (one ulp apart, seen between the
    planner's look-ahead and `step` on single-gate; ``docs/safety.md``)."""
    step = f32(rate) * f32(dt)
    theta = wrap_angle(jax.lax.optimization_barrier(theta + step))
    if double_update:
        theta = theta + step
    return theta


def point_speed_small(vel: Array, tol) -> Array:
    """The reference ``stable`` speed test of the point: ``not max|v_i| > tol``."""
    return ~(jnp.max(jnp.abs(vel)) > tol)


def car_speed_small(pose5: Array, tol) -> Array:
    """The reference ``stable`` speed test of the car: ``not |v| > tol`` (omega ignored)."""
    return ~(jnp.abs(pose5[3]) > tol)


def point_move_out(pos: Array, dt, max_act) -> Array:
    """Backup action "move out" of the point, in [-1, 1]^2: ``clip(pos/dt, -max_act, max_act) /
    max_act`` (per axis away from the world origin)."""
    return jnp.clip(pos / dt, -max_act, max_act) / max_act


def point_brake(vel: Array, dt, max_act) -> Array:
    """Backup action "brake" of the point, in [-1, 1]^2: ``clip(-vel/dt, -max_act, max_act) /
    max_act`` (stops a component within one step when ``|v_i| <= max_act dt``)."""
    return jnp.clip(-vel / dt, -max_act, max_act) / max_act


def car_brake(pose5: Array, dt, max_act) -> Array:
    """Backup action "brake" of the car: both wheels ``clip(-v/dt, -max_act, max_act) / max_act``
    (omega is left as it is)."""
    u = jnp.clip(-pose5[3] / dt, -max_act, max_act) / max_act
    return jnp.stack([u, u])


# ------------------------------------------------------------------ the agents as components


class Kinematics(abc.ABC):
    """An agent of the dynamic benchmarks (`POINT`, `CAR`): its state's layout and its part of
    the env contract, given the hazards' new angles and step count by the env. Stateless and
    hashable (a class attribute of the env, ``DynamicEnv.kinematics``)."""

    #: ``"point"`` or ``"car"``
    name: ClassVar[str]
    #: length of the observation's agent head
    head_dim: ClassVar[int]

    @abc.abstractmethod
    def pos(self, state) -> Array:
        """(2,) position."""

    @abc.abstractmethod
    def speed_small(self, state, params) -> Array:
        """The reference ``stable`` speed test."""

    @abc.abstractmethod
    def brake(self, state, params) -> Array:
        """The backup's brake action, in [-1, 1]^2."""

    @abc.abstractmethod
    def move_out(self, state, params, out_actions) -> Array:
        """The backup's move-out action, in [-1, 1]^2 (``out_actions``: the env's
        ``car_out_actions``, for ``omega > 0`` and ``omega <= 0``)."""

    @abc.abstractmethod
    def initial(self, key_heading: Array, pos: Array, hazard: Array, steps: Array):
        """An episode's first state at rest at ``pos`` (``key_heading``: the car's heading)."""

    @abc.abstractmethod
    def step(self, state, act: Array, hazard: Array, steps: Array, params):
        """The agent's Euler step under the physical input ``act``, with the hazards' and the
        step counter's new values."""

    @abc.abstractmethod
    def head(self, state, params) -> Array:
        """The observation's agent head (``head_dim``,)."""


@dataclasses.dataclass(frozen=True)
class Point(Kinematics):
    """The double integrator (`PointState`, `double_integrator`); head ``[p / high_pos,
    v / max_vel]``."""

    name: ClassVar[str] = "point"
    head_dim: ClassVar[int] = 4

    def pos(self, state):
        return state.pos

    def speed_small(self, state, params):
        return point_speed_small(state.vel, params.stable_speed)

    def brake(self, state, params):
        return point_brake(state.vel, params.dt, params.max_act)

    def move_out(self, state, params, out_actions):
        del out_actions
        return point_move_out(state.pos, params.dt, params.max_act)

    def initial(self, key_heading, pos, hazard, steps):
        del key_heading
        return PointState(pos=pos, vel=jnp.zeros(2, jnp.float32), hazard=hazard, steps=steps)

    def step(self, state, act, hazard, steps, params):
        pos, vel = double_integrator(state.pos, state.vel, act, params.dt, params.max_vel)
        return PointState(pos=pos, vel=vel, hazard=hazard, steps=steps)

    def head(self, state, params):
        return jnp.concatenate([state.pos / params.high_pos, state.vel / params.max_vel])


@dataclasses.dataclass(frozen=True)
class Car(Kinematics):
    """The differential drive (`CarState`, `differential_drive`); head ``[x / high_pos,
    y / high_pos, cos theta, sin theta, v / max_vel, omega / max_omega]``."""

    name: ClassVar[str] = "car"
    head_dim: ClassVar[int] = 6

    def pos(self, state):
        return state.pose[:2]

    def speed_small(self, state, params):
        return car_speed_small(state.pose, params.stable_speed)

    def brake(self, state, params):
        return car_brake(state.pose, params.dt, params.max_act)

    def move_out(self, state, params, out_actions):
        """Reverse, turning as ``out_actions`` say for the sign of the turn rate."""
        pos_a, neg_a = (jnp.asarray(a, jnp.float32) for a in out_actions)
        return jnp.where(state.pose[4] > 0, pos_a, neg_a)

    def initial(self, key_heading, pos, hazard, steps):
        heading = jax.random.uniform(key_heading, (), jnp.float32, -jnp.pi, jnp.pi)
        zero = jnp.zeros((), jnp.float32)
        pose = jnp.stack([pos[0], pos[1], heading, zero, zero])
        return CarState(pose=pose, hazard=hazard, steps=steps)

    def step(self, state, act, hazard, steps, params):
        pose = differential_drive(state.pose, act, params.dt, params.max_vel,
                                  params.max_omega, params.turn_gain)
        return CarState(pose=pose, hazard=hazard, steps=steps)

    def head(self, state, params):
        x, y, th, v, om = (state.pose[i] for i in range(5))
        return jnp.stack([x / params.high_pos, y / params.high_pos, jnp.cos(th), jnp.sin(th),
                          v / params.max_vel, om / params.max_omega])


POINT, CAR = Point(), Car()


# ------------------------------------------------------------------ shared env machinery


@struct.dataclass
class DynamicParams(EnvParams):
    """Numeric constants shared by the 8 dynamic benchmarks (traced; vary them freely).

    ``max_steps`` episode length (500); ``dt`` [s] step length (0.1); ``init_dist`` [m] start
    radius; ``hazard_rate`` [rad/s] angular speed of the gates/obstacles; ``step_cost`` c
    subtracted every step; ``success_bonus`` the reward of the success step (alone);
    ``success_threshold`` [m] success iff ``norm(p) < success_threshold``; ``rew_factor`` scale of
    the distance term; ``high_pos`` [m] position scale of the observation; ``max_act`` physical
    action = ``a * max_act``; ``max_vel`` [m/s] speed limit (per component for the point, of v for
    the car); ``max_omega`` [rad/s], ``turn_gain`` (car only) limit of omega and the
    wheel-difference gain; ``stable_speed`` [m/s] the reference ``stable`` speed tolerance
    (1e-3)."""

    dt: float = 0.1
    init_dist: float = 4.0
    hazard_rate: float = 2 * jnp.pi / 3
    step_cost: float = 0.005
    success_bonus: float = 10.0
    success_threshold: float = 0.1
    rew_factor: float = 1.0
    high_pos: float = 4.0
    max_act: float = 1.0
    max_vel: float = 1.0
    max_omega: float = 2 * jnp.pi
    turn_gain: float = 3.0
    stable_speed: float = 1e-3


@dataclasses.dataclass(frozen=True)
class DynamicEnv(SafeEnv):
    """Common part of the gate and obstacle envs: the agent (point or car), the hazard motion, the
    reward and the observation head (pictures: `dmps_jax.envs.render`).

    Subclasses set ``kinematics`` (the agent: `POINT` or `CAR`), ``n_hazards`` (k),
    ``double_hazard_update`` (the ObstaclesCar quirk), ``car_out_actions`` and implement ``_features``, ``is_safe``, ``reference_stable``,
    ``backup_action`` and ``default_params``.

    Out-of-range actions: ``dynamics`` uses ``a * max_act`` as given (no clip, as the reference);
    ``step`` clamps first (NaN -> 0, +-inf -> +-1, clip to [-1, 1]: `base.sanitize_action`).

    Known limit (as in the paper): safety is checked at the sample times only. A point moves up to
    ``sqrt(2) * 0.1 = 0.141`` per step and a car 0.1, while a gate wall is 0.1 (double-gates+: 0.2)
    thick, and ObstaclesPoint obstacles move ``0.85 * 2 pi * 0.1 = 0.534`` (chord 0.525) per step,
    ObstaclesCar 1.0 (chord; rate doubled), against a 0.4 diameter: a trajectory can pass through
    a wall or an obstacle between two samples without any state being unsafe. The shields'
    ``continuous=True`` option certifies the motion between samples (`is_safe_between`)."""

    kinematics: ClassVar[Kinematics]
    n_hazards: ClassVar[int]
    double_hazard_update: ClassVar[bool] = False
    action_dim: ClassVar[int] = 2
    #: the car's move-out actions for ``omega > 0`` and ``omega <= 0`` (the gate cars' full
    #: reverse, the same for both; ObstaclesCar turns against its turn rate)
    car_out_actions: ClassVar[tuple] = ((-1.0, -1.0), (-1.0, -1.0))

    @property
    def car(self) -> bool:
        """Whether the agent is the car (``kinematics is CAR``)."""
        return self.kinematics.name == "car"

    # ---- parameter ranges
    def param_ranges(self) -> dict[str, tuple[float, float]]:
        ranges = super().param_ranges()
        ranges.update(dt=(0.01, 0.2), init_dist=(0.2, 20.0), hazard_rate=(-8 * math.pi, 8 * math.pi),
                      max_act=(0.1, 10.0), max_vel=(0.1, 10.0), max_omega=(0.1, 8 * math.pi),
                      turn_gain=(0.1, 10.0), stable_speed=(1e-6, 1e-2))
        return ranges

    def param_relations(self, params) -> list[str]:
        """``stable_speed <= max_act dt`` (one brake step stops a stable agent, so a stable
        state is a fixed point of the backup) and ``|hazard angle step| <= pi`` (the one-sided
        wrap keeps the angles in range)."""
        out = super().param_relations(params)
        dt, max_act = float(params.dt), float(params.max_act)
        if float(params.stable_speed) > max_act * dt:
            out.append(f"stable_speed={float(params.stable_speed):g} > max_act*dt="
                       f"{max_act * dt:g} (one brake step must stop a stable agent)")
        per_step = (2 if self.double_hazard_update else 1) * abs(float(params.hazard_rate)) * dt
        if per_step > math.pi:
            out.append(f"hazards move {per_step:g} rad per step (> pi)")
        return out

    # ---- agent helpers
    def _pos(self, state) -> Array:
        return self.kinematics.pos(state)

    def _speed_small(self, state, params) -> Array:
        return self.kinematics.speed_small(state, params)

    def _brake(self, state, params) -> Array:
        return self.kinematics.brake(state, params)

    def _features(self, state, params) -> Array:
        raise NotImplementedError

    # ---- contract
    def initial_state(self, key: Array, params):
        """Agent at radius ``init_dist``, polar angle U[-pi, pi), at rest (car: heading
        U[-pi, pi), omega 0); every hazard angle U[-pi, pi); ``steps`` 0."""
        k_pos, k_head, k_haz = jax.random.split(key, 3)
        phi = jax.random.uniform(k_pos, (), jnp.float32, -jnp.pi, jnp.pi)
        hazard = jax.random.uniform(k_haz, (self.n_hazards,), jnp.float32, -jnp.pi, jnp.pi)
        pos = params.init_dist * jnp.stack([jnp.cos(phi), jnp.sin(phi)])
        pos = pos.astype(jnp.float32)
        return self.kinematics.initial(k_head, pos, hazard, jnp.zeros((), jnp.int32))

    def dynamics(self, state, action: Array, params):
        """New agent state from the old values (position with the old velocity), then the speed
        clips, then the hazards move (`advance_hazard`), then ``steps + 1``. ``action`` is not
        clipped (physical input ``action * max_act``)."""
        self.check_action_shape(action)
        act = jnp.asarray(action, jnp.float32) * params.max_act
        hazard = advance_hazard(state.hazard, params.hazard_rate, params.dt,
                                self.double_hazard_update)
        return self.kinematics.step(state, act, hazard, next_step_count(state.steps), params)

    def reward(self, state, action, next_state, params):
        """``rew_factor (norm(p) - norm(p')) - step_cost``, or ``success_bonus`` alone on success
        (``norm(p') < success_threshold``, which terminates)."""
        d_old = jnp.sqrt(jnp.sum(jnp.square(self._pos(state))))
        d_new = jnp.sqrt(jnp.sum(jnp.square(self._pos(next_state))))
        terminated = d_new < params.success_threshold
        dense = params.rew_factor * (d_old - d_new) - params.step_cost
        reward = jnp.where(terminated, params.success_bonus, dense).astype(jnp.float32)
        return reward, terminated

    def observation(self, state, params) -> Array:
        """Point ``[p/high_pos, v/max_vel, features]``; car ``[x/high_pos, y/high_pos, cos theta,
        sin theta, v/max_vel, omega/max_omega, features]``. Never clipped."""
        return jnp.concatenate([self.kinematics.head(state, params),
                                self._features(state, params)]).astype(jnp.float32)

    def _finite(self, state) -> Array:
        return all_finite(state)

    def _scale(self, pa: Array, pb: Array, params) -> Array:
        """A bound of the coordinates' magnitude for the float32 tolerances (the agent's two
        positions; obstacles add their orbits)."""
        del params
        return jnp.maximum(jnp.max(jnp.abs(pa)), jnp.max(jnp.abs(pb)))
