"""One float32 rounding per operation (`dmps_jax.rounding`): reproducible arithmetic.

The shields' guarantee does not rest on it (they commit what they certified:
`test_compile_mix.py`); these tests pin what the flag does for reproducibility.
(a) `configure_cpu_rounding()` (called by ``conftest.py`` for this session) caps XLA's CPU code
generation below FMA, so this process does not contract multiply-adds; with the opt-out it
does, and ``provenance.json`` says so;
(b) the soundness hole the flag closed before the shields committed their certified successor
(replayed with contraction allowed in `test_compile_mix.py`), on its own state: the
paper-profile DMPS training with H = 1 on double-gates+ (point) (seed 1, step 144,266) certified a planner action on a
look-ahead successor rounded once by a fused multiply-add, while the env executed it with two
roundings; the two differ in the last bit of one speed, and only the planner's one is
certified. Without contraction the look-ahead is the executed step, bit for bit;
(c) on every benchmark, the planner's batched look-ahead, open loop and the backup's closed
loop, equals the executed steps bit for bit (which also needs the hazard angle's sum rounded
before its wrap, `advance_hazard`).
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.rounding import FLAG, OPT_OUT, configure_cpu_rounding, fma_contraction
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.recoverable import certify_state
from selection import benchmarks

X86 = platform.machine().lower() in ("x86_64", "amd64")


def _cpu_has_fma() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " fma" in line for line in f)
    except OSError:
        return False


def _bits(values) -> np.ndarray:
    return np.asarray(values, np.uint32).view(np.float32)


# the incident (runs/hole_h1, seed 1, step 144,266), as float32 bit patterns
INCIDENT_POS = _bits([1059272450, 1063606815])
INCIDENT_VEL = _bits([1053858143, 3180933151])
INCIDENT_HAZARD = _bits([1069380118, 3204901852])
INCIDENT_ACTION = _bits([1065350390, 1065353216])     # (0.99983156, 1.0), the planner's


# ================================================================== (a) the flag
def test_configure_cpu_rounding_appends_once_and_respects_the_user():
    env = {}
    assert configure_cpu_rounding(env) == X86
    if X86:
        assert env["XLA_FLAGS"] == FLAG
        assert not configure_cpu_rounding(env) and env["XLA_FLAGS"] == FLAG   # not twice
        env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
        assert configure_cpu_rounding(env)
        assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {FLAG}"
    env = {"XLA_FLAGS": "--xla_cpu_max_isa=AVX2"}                          # the user's choice
    assert not configure_cpu_rounding(env) and env["XLA_FLAGS"] == "--xla_cpu_max_isa=AVX2"
    env = {OPT_OUT: "1"}
    assert not configure_cpu_rounding(env) and "XLA_FLAGS" not in env


@pytest.mark.skipif(not X86 or jax.default_backend() != "cpu", reason="x86-64 CPU only")
def test_this_process_does_not_contract():
    if os.environ.get(OPT_OUT) == "1" or FLAG not in os.environ.get("XLA_FLAGS", ""):
        pytest.skip("the flag was overridden for this test run")
    assert not fma_contraction()


@pytest.mark.skipif(not X86 or not _cpu_has_fma(), reason="needs an x86-64 CPU with FMA")
def test_opt_out_contracts_and_provenance_records_it():
    code = textwrap.dedent("""
        import warnings
        import dmps_jax
        from dmps_jax.rounding import fma_contraction
        from dmps_jax.train.provenance import device_info
        import jax, jax.numpy as jnp
        from dmps_jax.envs import make
        from dmps_jax.shield.mps import mps_shield
        env, params = make("single-gate-point")
        state = env.reset(jax.random.PRNGKey(0), params)[1]
        with warnings.catch_warnings():
            warnings.simplefilter("error")       # the shields need no warning: they commit
            jax.jit(lambda s, a: mps_shield(env, params, s, a))(state, jnp.zeros(2))
        assert fma_contraction()
        assert device_info()["fma_contraction"] is True
        print("ok")
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env[OPT_OUT] = "1"
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


# ================================================================== (b) the incident
def test_incident_lookahead_is_the_executed_step():
    env, params = make("double-gates+-point")
    state = env.reset(jax.random.PRNGKey(0), params)[1].replace(
        pos=jnp.asarray(INCIDENT_POS), vel=jnp.asarray(INCIDENT_VEL),
        hazard=jnp.asarray(INCIDENT_HAZARD), steps=jnp.int32(245))
    action = jnp.asarray(INCIDENT_ACTION)
    # the planner's look-ahead: 128 open-loop candidates, the incident's action at index 116
    planner = ShootingPlanner(horizon=1)
    rng = np.random.default_rng(0)
    seqs = rng.uniform(-1, 1, (128, 1, 2)).astype(np.float32)
    seqs[116, 0] = INCIDENT_ACTION
    traj = jax.jit(lambda s, q: planner._rollout_open_loop(env, params, s, q))(
        state, jnp.asarray(seqs))
    looked = jax.tree_util.tree_map(lambda x: x[116, 1], traj)
    executed = jax.jit(lambda k, s, a: env.step(k, s, a, params))(
        jax.random.PRNGKey(1), state, action)[5]["final_state"]
    # both are the two-rounding value of v + a dt (numpy float32: one rounding per operation)
    dt = np.float32(params.dt)
    two_roundings = INCIDENT_VEL + INCIDENT_ACTION * dt
    np.testing.assert_array_equal(np.asarray(looked.vel), two_roundings)
    np.testing.assert_array_equal(np.asarray(executed.vel), two_roundings)
    np.testing.assert_array_equal(np.asarray(looked.pos), np.asarray(executed.pos))
    # the executed successor is not certified: its backup reaches the outer wall of ring 1 ...
    check = jax.jit(lambda s: certify_state(env, params, s))
    assert not bool(check(executed).certified)
    # ... while the one-rounding successor the trainer's planner computed was, by 1e-7
    one_rounding = (INCIDENT_VEL.astype(np.float64)
                    + INCIDENT_ACTION.astype(np.float64) * np.float64(dt)).astype(np.float32)
    assert not np.array_equal(one_rounding, two_roundings)
    assert np.max(np.abs(one_rounding - two_roundings)) < 1e-7
    assert bool(check(executed.replace(vel=jnp.asarray(one_rounding))).certified)


# ================================================================== (c) every benchmark
@pytest.mark.parametrize("name", benchmarks(BENCHMARKS))
def test_batched_lookahead_equals_the_executed_steps(name):
    env, params = make(name)
    H, N = 8, 64       # 8 steps from 6 random starts: the hazards wrap at +-pi in most
    planner = ShootingPlanner(horizon=H, num_candidates=N)
    keys = jax.random.split(jax.random.PRNGKey(7), 6)
    step = jax.jit(lambda k, s, a: env.step(k, s, a, params)[5]["final_state"])
    rollout = jax.jit(lambda s, q: planner._rollout_open_loop(env, params, s, q))
    mismatches = 0
    for i, key in enumerate(keys):
        state = env.reset(key, params)[1]
        seqs = jax.random.uniform(jax.random.fold_in(key, i), (N, H, env.action_dim),
                                  jnp.float32, -1.0, 1.0)
        traj = rollout(state, seqs)
        for n in range(0, N, 4):
            s = state
            for h in range(H):
                s = step(key, s, seqs[n, h])
                looked = jax.tree_util.tree_map(lambda x: x[n, h + 1], traj)
                for a, b in zip(jax.tree_util.tree_leaves(looked), jax.tree_util.tree_leaves(s)):
                    mismatches += int(not np.array_equal(np.asarray(a), np.asarray(b)))
    assert mismatches == 0


def _zero_actor(d, obs):
    return jnp.zeros((d,), jnp.float32)


@pytest.mark.parametrize("name", benchmarks(BENCHMARKS))
def test_batched_backup_rollout_equals_the_executed_backup(name):
    """The planner's closed-loop backup candidate (batched with the actor's and the uniform
    ones) against the backup policy executed by `step`, from states 8 random steps into an
    episode: the backup's branches (brake, move out) round alike too."""
    from jax.tree_util import Partial

    from dmps_jax.shield.planners.shooting import _seed_words
    env, params = make(name)
    H = 12
    planner = ShootingPlanner(horizon=H, num_candidates=16)
    pi = Partial(_zero_actor, env.action_dim)
    step = jax.jit(lambda k, s, a: env.step(k, s, a, params)[5]["final_state"])
    backup = jax.jit(lambda s: env.backup_action(s, params))
    initial = jax.jit(lambda s, k: planner._initial_candidates(env, params, s, pi,
                                                               _seed_words(k)))
    mismatches = 0
    for i, key in enumerate(jax.random.split(jax.random.PRNGKey(11), 6)):
        state = env.reset(key, params)[1]
        for t in range(8):
            state = step(key, state, jax.random.uniform(jax.random.fold_in(key, t),
                                                        (env.action_dim,), jnp.float32, -1, 1))
        _, traj = initial(state, key)
        s = state
        for h in range(H):
            s = step(key, s, backup(s))
            looked = jax.tree_util.tree_map(lambda x: x[0, h + 1], traj)
            for a, b in zip(jax.tree_util.tree_leaves(looked), jax.tree_util.tree_leaves(s)):
                mismatches += int(not np.array_equal(np.asarray(a), np.asarray(b)))
    assert mismatches == 0
