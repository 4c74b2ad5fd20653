"""Parameters: the guarantee holds over the tested ranges (`SafeEnv.param_ranges`), the rest is
refused before anything compiles, and where a user goes around the check (traced parameters)
the shields say so (`ShieldInfo.fallback_certified`).

- every default validates; each known bad setting (``rest_snap = 0`` on obstacle, a weak
  mount-car engine or strong gravity, a start inside a hazard, NaN, ...) gets one clear line;
- shields with concrete out-of-range params and the trainer refuse them at trace time;
- sweeps: parameter sets drawn inside the ranges (corners and random, by rejection against
  `validate_params`) drive adversarial MPS rollouts on all 13 benchmarks: zero unsafe states,
  every entered state certified, the fallback certified on every step;
- mount-car's full-throttle backup over the corners of its box: 2000 backup steps from stable
  states stay safe and come back to the stable set within the horizon; outside the box it fails,
  and the shield's fallback report catches it before the car is lost;
- obstacle with ``rest_snap = 0`` (traced, so not refused): the creeping point's fallback is
  reported uncertified before it enters the box;
- the step counter saturates instead of wrapping.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import platform
import subprocess
import sys
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.envs.base import MAX_STEPS_COUNT
from dmps_jax.envs.static import StaticState
from dmps_jax.shield import mps_shield
from dmps_jax.shield.recoverable import certify_state
from selection import benchmarks
from shield_harness import boundary_adversary, steer_into_hazard

SETS, BATCH, STEPS = 6, 2, 60


# ------------------------------------------------------------------------- refusals
def test_defaults_validate():
    for name in BENCHMARKS:
        env, params = make(name)
        assert env.validate_params(params) is params


BAD = [
    ("obstacle", dict(rest_snap=0.0), r"rest_snap=0 < .*creeps"),
    ("obstacle2", dict(act_gain=0.1, dt=1e-3), r"act_gain\*dt=0.0001 < 0.0005"),
    ("mount-car", dict(act_gain=3e-4), r"act_gain=0.0003 outside \[0.0008, 0.002\]"),
    ("mount-car", dict(gravity=0.01), r"gravity=0.01 outside"),
    ("mount-car", dict(act_gain=8e-4, gravity=2.9e-3), r"gravity=0.0029 > 3\*act_gain"),
    ("mount-car", dict(dt=0.5), r"dt=0.5 outside \[1, 1\]"),
    ("road", dict(dt=float("nan")), r"dt=nan is not finite"),
    ("road2d", dict(act_gain=-5.0), r"act_gain=-5 outside"),
    ("single-gate-point", dict(init_dist=1.05), r"init_dist=1.05 lies in .* ring 0"),
    ("double-gates-car", dict(dt=0.01, max_act=0.5, stable_speed=0.008),
     r"stable_speed=0.008 > max_act\*dt=0.005"),
    ("double-gates+-point", dict(opening=4.0), r"opening=4 outside \[0, 3.14159\]"),
    ("dynamic-obstacles-point", dict(init_dist=2.5), r"start circle .* meets obstacle"),
    ("dynamic-obstacles-car", dict(hazard_rate=20.0), r"hazards move 4 rad per step"),
    ("single-gate-car", dict(max_steps=0), r"max_steps=0 outside"),
]


@pytest.mark.parametrize("name,overrides,match", BAD, ids=[f"{b[0]}-{list(b[1])[0]}" for b in BAD])
def test_out_of_range_parameters_are_refused_in_one_line(name, overrides, match):
    env, params = make(name)
    with pytest.raises(ValueError, match=match) as err:
        env.validate_params(params.replace(**overrides))
    assert "\n" not in str(err.value) and name in str(err.value)


def test_gate_rings_must_be_ordered():
    env, params = make("double-gates-point")
    bad = params.replace(inner_radii=jnp.asarray([1.0, 2.7], jnp.float32))
    with pytest.raises(ValueError, match=r"ring 1: inner_radii=2.7 must be < outer_radii=2.6"):
        env.validate_params(bad)


def test_refused_before_compiling():
    """Concrete bad params stop a jitted shield at trace time and the trainer at construction;
    traced params cannot be validated (TypeError) and are left to ``fallback_certified``."""
    env, params = make("obstacle")
    bad = params.replace(rest_snap=0.0)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match="rest_snap"):
        jax.jit(lambda s, a: mps_shield(env, bad, s, a))(state, jnp.zeros(2))
    from dmps_jax.train.config import make_config
    from dmps_jax.train.loop import make_train
    with pytest.raises(ValueError, match="rest_snap"):
        make_train(make_config("obstacle", "mps", "quick"), env=env, env_params=bad)
    with pytest.raises(TypeError, match="concrete"):
        jax.jit(env.validate_params)(params)


# ------------------------------------------------------------------------- sweeps
def _draw(env, base, rng):
    """A parameter set inside the tested ranges: each ranged scalar at its low or high end or
    in between (log-uniform across decades), gate radii and start radius scaled together."""
    ranges = env.param_ranges()
    values = {}
    for field in dataclasses.fields(base):
        name = field.name
        cur = np.asarray(getattr(base, name))
        if name not in ranges or name == "max_steps" or cur.ndim:
            continue
        lo, hi = ranges[name]
        pick = rng.integers(3)
        if pick == 0 or lo == hi:
            v = lo
        elif pick == 1:
            v = hi
        elif lo > 0 and hi / lo > 10:
            v = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        else:
            v = float(rng.uniform(lo, hi))
        values[name] = v
    if hasattr(base, "inner_radii"):
        scale = float(rng.uniform(0.5, 2.0))
        values.update(inner_radii=base.inner_radii * scale, outer_radii=base.outer_radii * scale,
                      init_dist=float(base.init_dist) * scale)
    elif hasattr(base, "orbit_centers"):
        values.pop("init_dist", None)
    if "rest_snap" in values and env.name in ("obstacle", "obstacle2"):
        # the tightest allowed snap for this engine: the creep bound's own corner
        gdt = values["act_gain"] * values["dt"]
        values["rest_snap"] = max(values["rest_snap"], 5e-7 * gdt * 3.5 * 1.0001)
    return base.replace(**values)


def parameter_sets(name):
    env, base = make(name)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    sets = [base]
    while len(sets) < SETS:
        p = _draw(env, base, rng)
        try:
            env.validate_params(p)
        except ValueError:
            continue
        sets.append(p)
    return env, sets


def _stack(sets):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *sets)


@functools.lru_cache(maxsize=None)
def sweep_rollout(name):
    env, _ = make(name)

    def one(params, key, mode):
        key, k0 = jax.random.split(key)
        _, state = env.reset(k0, params)

        def step(carry, _):
            state, key = carry
            key, k_adv, k_rand, k_env = jax.random.split(key, 4)
            rand = jax.random.uniform(k_rand, (env.action_dim,), minval=-3.0, maxval=3.0)
            proposal = jnp.select([mode == 0, mode == 1],
                                  [rand, boundary_adversary(env, params, state, k_adv, rand)],
                                  steer_into_hazard(env, params, state))
            action, info = mps_shield(env, params, state, proposal)
            _, nxt, _, _, _, env_info = env.step(k_env, state, action, params)
            entered = env_info["final_state"]
            return (nxt, key), dict(unsafe=env_info["unsafe"], triggered=info.triggered,
                                    fallback=info.fallback_certified,
                                    certified=certify_state(env, params, entered).certified)

        _, out = jax.lax.scan(step, (state, key), None, length=STEPS)
        return out

    def per_set(params, key):
        keys = jax.random.split(key, BATCH * 3)
        modes = jnp.repeat(jnp.arange(3), BATCH)
        return jax.vmap(one, in_axes=(None, 0, 0))(params, keys, modes)

    return jax.jit(jax.vmap(per_set, in_axes=(0, None)))


@pytest.mark.parametrize("name", benchmarks(default=("obstacle", "mount-car",
                                                     "double-gates+-point")))
def test_parameter_sweep_keeps_mps_safe(name):
    env, sets = parameter_sets(name)
    out = sweep_rollout(name)(_stack(sets), jax.random.PRNGKey(3))
    assert not bool(jnp.any(out["unsafe"])), "an MPS rollout entered an unsafe state"
    assert bool(jnp.all(out["certified"])), "an MPS rollout entered an uncertified state"
    assert bool(jnp.all(out["fallback"])), "the fallback was uncertified from a shielded state"
    assert bool(jnp.any(out["triggered"])), "the adversaries never made the shield act"


# ------------------------------------------------------------------------- mount-car
def _mount_car_backup(params, xs, steps=2000):
    env, _ = make("mount-car")

    def run(x):
        s = StaticState(x=x, steps=jnp.int32(0))

        def body(s, _):
            n = env.dynamics(s, env.backup_action(s, params), params)
            return n, (env.is_safe(n, params), env.is_stable(n, params))
        _, (safe, stable) = jax.lax.scan(body, s, None, length=steps)
        return env.is_stable(s, params), safe, stable
    return [np.asarray(a) for a in jax.jit(jax.vmap(run))(jnp.asarray(xs, jnp.float32))]


def _longest_excursion(stable_rows):
    longest = 0
    for row in ~stable_rows:
        edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        if len(edges):
            longest = max(longest, int((edges[1::2] - edges[::2]).max()))
    return longest


def _mount_car_states(act_gain, gravity):
    pp, vv = np.meshgrid(np.linspace(-1.04, 0.7, 50), np.linspace(0.0, 0.07, 20))
    xs = [np.column_stack([pp.ravel(), vv.ravel()])]
    if act_gain < gravity:    # float32 neighbours of the unstable equilibrium acos(a/g)/3
        pstar = np.float32(math.acos(act_gain / gravity) / 3)
        ulp = np.spacing(pstar)
        xs.append(np.array([(pstar + k * ulp, v) for k in range(-20, 21, 4)
                            for v in (0.0, 1e-6)]))
    return np.concatenate(xs)


@pytest.mark.parametrize("act_gain,gravity", [(8e-4, 1.5e-3), (8e-4, 2.4e-3), (1e-3, 3e-3),
                                              (2e-3, 3e-3), (2e-3, 1.5e-3)])
def test_mount_car_backup_over_the_tested_box(act_gain, gravity):
    env, params = make("mount-car")
    params = env.validate_params(params.replace(act_gain=act_gain, gravity=gravity))
    stable0, safe, stable = _mount_car_backup(params, _mount_car_states(act_gain, gravity))
    assert stable0.sum() > 500
    assert safe[stable0].all()
    assert _longest_excursion(stable[stable0]) <= env.backup_horizon


def test_mount_car_outside_the_box_fails_and_the_shield_reports_it():
    """Outside the box (refused by validate_params) full throttle does not save the car: stable
    states roll back past -pi/3 (a weaker engine), and from the certified reset state the MPS
    rollout is lost (the review's settings: act_gain 3e-4, or gravity 0.01). Traced past the
    check, the shield reports its uncertified fallback before the first unsafe state."""
    env, params = make("mount-car")
    weak = params.replace(act_gain=5e-4, gravity=2e-3)
    with pytest.raises(ValueError):
        env.validate_params(weak)
    stable0, safe, _ = _mount_car_backup(weak, _mount_car_states(5e-4, 2e-3))
    assert not safe[stable0].all()

    def rollout(p, push):
        _, state = env.reset(jax.random.PRNGKey(0), p)

        def step(s, _):
            a, info = mps_shield(env, p, s, jnp.full((1,), push))
            n = env.dynamics(s, a, p)
            return n, (env.is_safe(n, p), info.fallback_certified)
        _, (safe, fallback) = jax.lax.scan(step, state, None, length=3000)
        return safe, fallback

    jrollout = jax.jit(rollout)
    for bad, push in ((params.replace(act_gain=3e-4), 0.0),
                      (params.replace(gravity=1e-2), -1.0)):
        with pytest.raises(ValueError):
            env.validate_params(bad)
        safe, fallback = (np.asarray(a) for a in jrollout(bad, push))
        assert not safe.all(), "outside the box the backup should fail: revisit the ranges"
        assert not fallback.all() and int(np.argmin(fallback)) < int(np.argmin(safe))
    safe, fallback = (np.asarray(a) for a in jrollout(params, -1.0))
    assert safe.all() and fallback.all()


_CREEP = """
import jax, jax.numpy as jnp, numpy as np
import dmps_jax
dmps_jax.configure_cpu_rounding()       # nothing under DMPS_JAX_ALLOW_FMA=1
from dmps_jax.envs import make
from dmps_jax.envs.static import StaticState
from dmps_jax.rounding import fma_contraction
from dmps_jax.shield import mps_shield
from dmps_jax.shield.recoverable import certify_state
env, params = make("obstacle")
p0 = params.replace(rest_snap=0.0)
s0 = StaticState(x=jnp.asarray([-1e-9, 2.5, 0.0, 0.0], jnp.float32), steps=jnp.int32(0))
assert bool(certify_state(env, p0, s0).certified)

def rollout(p):
    def step(s, _):
        a, info = mps_shield(env, p, s, jnp.ones(2))        # into the box, always
        n = env.dynamics(s, a, p)
        return n, (env.is_safe(n, p), info.fallback_certified)
    _, out = jax.lax.scan(step, s0, None, length=200)
    return out

safe, fallback = (np.asarray(a) for a in jax.jit(rollout)(p0))
if fma_contraction():
    assert not safe.all(), "the reference update no longer creeps: revisit the rest_snap bound"
    assert int(np.argmin(fallback)) <= int(np.argmin(safe))
else:
    assert safe.all()
safe, fallback = (np.asarray(a) for a in jax.jit(rollout)(params))
assert safe.all() and fallback.all()
print("creeps" if fma_contraction() else "holds")
"""


@pytest.mark.parametrize("allow_fma", ["1", "0"])
def test_obstacle_creep_without_rest_snap_is_reported(allow_fma):
    """rest_snap = 0 (the reference update, refused by validate_params): from the certified
    state (-1e-9, 2.5, 0, 0) next to the box, the braked point creeps in where XLA contracts
    multiply-adds (``DMPS_JAX_ALLOW_FMA=1`` on an FMA CPU; a GPU), and the shield reports its
    fallback uncertified no later than the step before it enters; with one rounding per
    operation (the default, `dmps_jax.rounding`) it stays out. The default rest_snap holds in
    both. Each in its own process (the rounding is fixed when XLA starts)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    root = str(Path(__file__).resolve().parents[1])
    env.update(DMPS_JAX_ALLOW_FMA=allow_fma, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p))
    out = subprocess.run([sys.executable, "-c", _CREEP], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    verdict = out.stdout.strip().splitlines()[-1]
    if allow_fma == "0" and platform.machine().lower() in ("x86_64", "amd64"):
        assert verdict == "holds"


# ------------------------------------------------------------------------- step counter
@pytest.mark.parametrize("name", ["road", "single-gate-car"])
def test_step_counter_saturates_and_truncates(name):
    env, params = make(name)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    state = state.replace(steps=jnp.int32(MAX_STEPS_COUNT - 1))
    nxt = env.dynamics(state, jnp.zeros(env.action_dim), params)
    assert int(nxt.steps) == MAX_STEPS_COUNT
    again = env.dynamics(nxt, jnp.zeros(env.action_dim), params)
    assert int(again.steps) == MAX_STEPS_COUNT
    big = params.replace(max_steps=MAX_STEPS_COUNT)
    _, _, _, terminated, truncated, _ = env.step(jax.random.PRNGKey(1), nxt,
                                                 jnp.zeros(env.action_dim), big)
    assert bool(truncated) or bool(terminated)
