"""Mismatched "true" systems: the real plant differs from the model the shield certifies with.

A shield certifies with its env's ``dynamics`` (the *model*). `TrueSystem` wraps an env and
executes a different transition, the *true system*, while the shield keeps the nominal model:

    action, info = mps_shield(env, params, state, proposal, disturbance=W)   # nominal model
    obs, state, memory, reward, terminated, truncated, info = true.step(key, state, memory,
                                                                        action, params)

Mismatches a user meets (`docs/model_error.md`):

- ``gain``: the actuator's gain is ``gain`` times the model's (the physical input is
  ``action * max_act * gain``); 0.85 is an actuator 15 % weaker than modelled.
- ``drag``: linear drag [1/s] the model leaves out: every speed component ``u`` (the point's
  ``vx, vy``; the car's ``v`` and ``omega``) loses ``drag * u_old * dt`` per step, after the
  actuator's update and before the speed limit's clip (``clip(u' - drag dt u, -max, max)``).
- ``delay``: one step of actuator delay: the action applied is the previous step's (the
  actuator starts at rest, action 0, at every episode's start). The true system then carries
  that action as ``memory`` (``(action_dim,)`` float32), which the model does not see.

Positions, headings, the hazards and the step counter follow the model's own float32 step:
``dynamics`` with ``max_act`` scaled, so the only residual against the model is in the speed
components, a bounded function of the state and the action (`dmps_jax.shield.calibrate`).

`TrueReacher` is the same for the MJX reacher (`dmps_jax.envs.mjx_reacher`): brax's reacher
with MuJoCo model parameters changed (joint damping, armature, the motors' gear, the links'
mass and inertia), stepped by the same ``pipeline_step``; the shield keeps brax's unchanged
model.

Presets used by the tests, the docs and `benchmarks/bench_model_error.py`: `PRESETS`,
`make_true(preset)`.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import EnvParams, SafeEnv, next_step_count
from dmps_jax.hyperparams import param

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ModelErrorParams:
    """Training on a true system in a `dmps_jax.train.config.TrainConfig`
    (`dmps_jax.hyperparams`; ``docs/model_error.md``)."""

    TITLE: ClassVar[str] = "model error"
    true_system: str = param("", "train and evaluate on a mismatched true system (a preset of "
                             "dmps_jax.envs.mismatch.PRESETS for this env, e.g. "
                             "single-gate-point/slight): it executes, the shield keeps the "
                             "env's model (docs/model_error.md); '' = the model itself")
    calibrate: int = param(0, "with true_system: before training, measure the true system's "
                           "one-step residuals on this many transitions (random proposals, "
                           "nominal MPS shield) and certify against W = calibrate_factor x "
                           "the worst seen (0 = no calibration: the nominal shield, or "
                           "--disturbance)", ge=0)
    calibrate_factor: float = param(1.5, "the calibrated box's safety factor on the worst "
                                    "residual (>= 1)", ge=1)
    recalibrate: bool = param(False, "with true_system, mps/dmps: re-calibrate online: each "
                              "seed's shield certifies against a box W carried in the "
                              "trainer's state (starting at the calibrated box, "
                              "--disturbance or 0), widened to calibrate_factor x the worst "
                              "residual seen whenever a true successor leaves it; a box past "
                              "the brake limit is not certifiable, and that seed executes the "
                              "backup from then on (docs/model_error.md)")


@dataclasses.dataclass(frozen=True)
class TrueSystem:
    """The true system around a dynamic benchmark's model (point or car agent; the gate and
    obstacle envs). Static and hashable like the env (pass it to ``jit`` as static).

    ``env``: the nominal model (a `DynamicEnv`); ``gain`` (> 0), ``drag`` [1/s] (>= 0),
    ``delay``: see the module docstring. ``drift_at`` (>= 0) and ``drift_gain`` (> 0): a system
    that changes mid-episode: from the step whose state has ``steps >= drift_at`` on, the gain
    is ``gain * drift_gain`` (``drift_at = -1``: never). ``ValueError`` for values outside those
    ranges or an env without a point or car agent."""

    env: SafeEnv
    gain: float = 1.0
    drag: float = 0.0
    delay: bool = False
    drift_at: int = -1
    drift_gain: float = 1.0

    def __post_init__(self):
        if not hasattr(self.env, "car"):
            raise ValueError(f"TrueSystem: {self.env.name} has no point or car agent (the "
                             "gate and obstacle benchmarks do); use TrueReacher for mjx-reacher")
        if not (float(self.gain) > 0.0 and float(self.drag) >= 0.0
                and float(self.drift_gain) > 0.0):
            raise ValueError(f"TrueSystem: gain and drift_gain must be > 0 and drag >= 0, got "
                             f"gain={self.gain}, drift_gain={self.drift_gain}, drag={self.drag}")

    @property
    def name(self) -> str:
        parts = [f"gain {self.gain:g}"] if self.gain != 1.0 else []
        parts += [f"drag {self.drag:g}"] if self.drag else []
        parts += ["delay 1"] if self.delay else []
        if self.drift_at >= 0:
            parts.append(f"gain x{self.drift_gain:g} from step {self.drift_at}")
        return f"{self.env.name} [{', '.join(parts) or 'exact'}]"

    def init_memory(self) -> Array:
        """The actuator's held action at an episode's start: zeros ``(action_dim,)``."""
        return jnp.zeros((self.env.action_dim,), jnp.float32)

    def dynamics(self, state: Any, action: Array, params: EnvParams,
                 memory: Array) -> tuple[Any, Array]:
        """``(next_state, next_memory)``: one step of the true system from ``state`` under
        ``action`` (in [-1, 1]^d, as the shields return it); ``memory`` the actuator's held
        action (`init_memory`; used only with ``delay``)."""
        applied = memory if self.delay else jnp.asarray(action, jnp.float32)
        env = self.env
        gain = jnp.float32(self.gain)
        if self.drift_at >= 0:
            gain = jnp.where(state.steps >= self.drift_at, gain * jnp.float32(self.drift_gain),
                             gain)
        true_params = params.replace(max_act=jnp.asarray(params.max_act, jnp.float32) * gain)
        nxt = env.dynamics(state, applied, true_params)
        if self.drag:
            c = jnp.float32(self.drag) * jnp.asarray(params.dt, jnp.float32)
            if env.car:
                old, new = state.pose, nxt.pose
                v = jnp.clip(new[3] - c * old[3], -params.max_vel, params.max_vel)
                om = jnp.clip(new[4] - c * old[4], -params.max_omega, params.max_omega)
                nxt = nxt.replace(pose=new.at[3].set(v).at[4].set(om))
            else:
                nxt = nxt.replace(vel=jnp.clip(nxt.vel - c * state.vel, -params.max_vel,
                                               params.max_vel))
        return nxt, jnp.asarray(action, jnp.float32)

    def step(self, key: Array, state: Any, memory: Array, action: Array, params: EnvParams):
        """``(obs, state, memory, reward, terminated, truncated, info)``: `SafeEnv.commit` of
        the true successor (reward, time limit, auto-reset; ``info["unsafe"]`` judges the true
        state entered, ``info["final_state"]`` is it); the memory is reset with the episode.
        ``action`` must be in range (a shield's output, or `sanitize_action`'s)."""
        nxt, new_memory = self.dynamics(state, action, params, memory)
        obs, state_out, reward, terminated, truncated, info = self.env.commit(
            key, state, action, nxt, params)
        new_memory = jnp.where(terminated | truncated, self.init_memory(), new_memory)
        return obs, state_out, new_memory, reward, terminated, truncated, info


@functools.lru_cache(maxsize=None)
def _true_brax_reacher(damping: float, armature: float, gear: float, link_mass: float):
    """brax's reacher (MJX) with the arm's two joints' damping and armature, the two motors'
    gear, and the two links' mass and rotational inertia scaled by the given factors (the
    target's slide joints and the world body are left alone). Built once per setting."""
    from dmps_jax.envs.mjx_reacher import brax_reacher
    base = brax_reacher()
    with jax.ensure_compile_time_eval():
        sys = base.sys
        arm = jnp.array([1.0, 1.0, 0.0, 0.0], jnp.float32)        # the two hinges, not the target
        # bodies: world, link0, link1, fingertip
        links = jnp.array([0.0, 1.0, 1.0, 0.0], jnp.float32)
        new = copy.copy(base)
        new.sys = sys.replace(
            dof_damping=sys.dof_damping * (1.0 + (damping - 1.0) * arm),
            dof_armature=sys.dof_armature * (1.0 + (armature - 1.0) * arm),
            actuator_gear=sys.actuator_gear.at[:, 0].multiply(gear),
            body_mass=sys.body_mass * (1.0 + (link_mass - 1.0) * links),
            body_inertia=sys.body_inertia * (1.0 + (link_mass - 1.0) * links)[:, None],
        )
    return new


@dataclasses.dataclass(frozen=True)
class TrueReacher:
    """The true MJX reacher: brax's arm with MuJoCo parameters changed by factors (1 = the
    model's): ``damping`` and ``armature`` of both arm joints (model: 1 and 1), the motors'
    ``gear`` (model: 200), the links' ``link_mass`` (mass and inertia together). The shield keeps
    `MjxReacher`'s unchanged model. Same interface as `TrueSystem` (``memory`` is unused; it has
    no delay)."""

    env: SafeEnv
    damping: float = 1.0
    armature: float = 1.0
    gear: float = 1.0
    link_mass: float = 1.0

    def __post_init__(self):
        if min(self.damping, self.armature, self.gear, self.link_mass) <= 0.0:
            raise ValueError("TrueReacher: every factor must be > 0, got "
                             f"damping={self.damping}, armature={self.armature}, "
                             f"gear={self.gear}, link_mass={self.link_mass}")

    @property
    def name(self) -> str:
        f = dataclasses.asdict(self)
        parts = [f"{k} x{v:g}" for k, v in f.items() if k != "env" and v != 1.0]
        return f"{self.env.name} [{', '.join(parts) or 'exact'}]"

    def init_memory(self) -> Array:
        return jnp.zeros((self.env.action_dim,), jnp.float32)

    def dynamics(self, state, action, params, memory):
        from dmps_jax.envs.mjx_reacher import ReacherState
        brax_env = _true_brax_reacher(float(self.damping), float(self.armature),
                                      float(self.gear), float(self.link_mass))
        pipeline = brax_env.pipeline_step(state.pipeline, jnp.asarray(action, jnp.float32))
        return ReacherState(pipeline=pipeline, steps=next_step_count(state.steps)), memory

    step = TrueSystem.step


#: named true systems: ``(benchmark, kind, factors)``; `make_true` builds them
PRESETS = {
    # a point gate task: the actuator 10 % weaker than modelled, plus drag 0.05 / s
    "single-gate-point/weak": ("single-gate-point", "dyn", dict(gain=0.9, drag=0.05)),
    # the same, milder: 5 % weak, drag 0.02 / s
    "single-gate-point/slight": ("single-gate-point", "dyn", dict(gain=0.95, drag=0.02)),
    # a car task: the wheels' gain 10 % low, plus drag 0.2 / s on speed and turn rate
    "single-gate-car/weak": ("single-gate-car", "dyn", dict(gain=0.9, drag=0.2)),
    # milder: 5 % low, drag 0.02 / s
    "single-gate-car/slight": ("single-gate-car", "dyn", dict(gain=0.95, drag=0.02)),
    # one step of actuator delay (the residual is the change of action: too large to certify)
    "single-gate-point/delay": ("single-gate-point", "dyn", dict(delay=True)),
    # the MJX reacher: motors' gear 15 % low, joint damping halved, armature (rotor inertia)
    # 20 % high, links 20 % heavier (a slower arm than modelled)
    "mjx-reacher/weak": ("mjx-reacher", "mjx",
                         dict(gear=0.85, damping=0.5, armature=1.2, link_mass=1.2)),
    # a faster arm than modelled: gear 15 % high, damping halved, armature and links 20 % lighter
    "mjx-reacher/light": ("mjx-reacher", "mjx",
                          dict(gear=1.15, damping=0.5, armature=0.8, link_mass=0.8)),
}


def make_true(preset: str):
    """``(true_system, env, params)`` for a name of `PRESETS` (``ValueError`` naming them
    otherwise); ``env`` is the nominal model the shield uses."""
    if preset not in PRESETS:
        raise ValueError(f"unknown true system {preset!r}; presets: {', '.join(PRESETS)}")
    name, kind, factors = PRESETS[preset]
    if kind == "mjx":
        from dmps_jax.envs.mjx_reacher import MjxReacher
        env = MjxReacher()
        return TrueReacher(env, **factors), env, env.default_params()
    from dmps_jax.envs import make
    env, params = make(name)
    return TrueSystem(env, **factors), env, params


def executed(true, state: Any, action: Array, params: EnvParams, certified: Any) -> Any:
    """The state an executed ``action`` enters: the shield's ``certified`` successor when
    ``true`` is None (the model executes), else the true system's (`TrueSystem.dynamics`, the
    actuator at rest: no delay; the trainer, the evaluation and the episode pictures step
    through this)."""
    if true is None:
        return certified
    return true.dynamics(state, action, params, true.init_memory())[0]


def residual(env: SafeEnv, params: EnvParams, state: Any, action: Array,
             true_next: Any) -> Array:
    """``agent_vector(true_next) - agent_vector(dynamics(state, action))`` (float32,
    ``(disturbance_dim,)``): the true system's one-step residual against the model. For the
    MJX reacher (no `agent_vector`), ``(q0, q1, qd0, qd1)``."""
    nominal = env.dynamics(state, action, params)
    return _agent(env, true_next) - _agent(env, nominal)


def _agent(env, state) -> Array:
    if env.disturbance_dim:
        return env.agent_vector(state)
    return jnp.concatenate([state.pipeline.q[:2], state.pipeline.qd[:2]])


