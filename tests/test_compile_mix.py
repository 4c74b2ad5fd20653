"""The guarantee however the shield and the step are compiled (certify then commit).

The shields hand back the successor they certified (`ShieldInfo.next_state`) with its certified
backup roll-out (`ShieldInfo.certificate`), and the env commits that state (`SafeEnv.commit`), so
nothing rests on two compilations of the model rounding alike (`dmps_jax.shield.certificate`,
``docs/safety.md``). Here the parts are compiled differently on purpose: the shield jitted with
``params`` closed over (constants folded), the adversaries with ``params`` traced, the commit
eagerly; in processes where XLA contracts multiply-adds (FMA, as on a GPU or an ARM CPU) or
computes with fast-math. Every committed state is judged by the float64 oracle.

The adversary that matters is the bisection lander (`compile_mix_worker.bisection_lander`): it
proposes the certified action nearest the uncertified ones, so its successor lies within a
rounding of the certified set's edge. With the env stepping the model again instead of
committing, the same roll-outs (FMA allowed) entered 392 unsafe states on road and 592 on
obstacle (716 uncertified fallbacks) in 1,600 steps each; committed, 0 (measured 2026-12-22,
``docs/safety.md``).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.shield.certificate import certificate_of
from dmps_jax.shield.mps import mps_shield
from oracle import ORACLES, jax_state_to_dict

TESTS = Path(__file__).resolve().parent


def test_issue_reproducer_params_closed_over_shield_and_eager_commit():
    """The reproducer of issue 23 (road, |v| < 10 has no float32 margin): with the env stepping
    the model again the run ended at v = -10.0, unsafe, with the shield reporting certified."""
    env, params = make("road")
    shield = jax.jit(lambda s, a, c: mps_shield(env, params, s, a, certificate=c))
    key = jax.random.PRNGKey(0)
    _, s = env.reset(key, params)
    cert = certificate_of(env, params, s)[1]
    for t in range(51):
        a = jnp.array([-1.0 if t < 50 else -0.42858368158340454], jnp.float32)
        act, info = shield(s, a, cert)
        _, s, *_ = env.commit(key, s, act, info.next_state, params)      # eager
        cert = info.certificate
        assert bool(info.fallback_certified)
        assert ORACLES["road"].safe(jax_state_to_dict(s)), (t, float(s.x[1]))
    assert float(s.x[1]) > -10.0


def _worker_env(flags: str) -> dict:
    env = dict(os.environ)
    kept = [f for f in env.get("XLA_FLAGS", "").split() if "xla_cpu_max_isa" not in f]
    env["XLA_FLAGS"] = " ".join(kept + ([flags] if flags else []))
    env["DMPS_JAX_ALLOW_FMA"] = "1"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(TESTS.parent),
                                         env.get("PYTHONPATH", "")])
    return env


def _run_worker(names, shield, steps, flags=""):
    out = subprocess.run(
        [sys.executable, str(TESTS / "compile_mix_worker.py"), ",".join(names), shield,
         str(steps)], env=_worker_env(flags), cwd=TESTS, capture_output=True, text=True,
        timeout=1800)
    assert out.returncode == 0, out.stderr[-3000:]
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


#: where these adversaries do not reach the certified set's edge within a test's steps:
#: mount-car's car moves slowly (`test_shield_mps.py` gives it 400 steps to make its shield act)
NEVER_TRIGGERED = {"mount-car"}


def _assert_safe(rows, names):
    assert [r["env"] for r in rows] == list(names)
    for r in rows:
        assert r["unsafe"] == 0, r
        assert r["uncertified"] == 0, r
    for r in rows:                           # the adversaries made the shield act
        assert r["triggers"] > 0 or r["env"] in NEVER_TRIGGERED, r


#: contraction allowed (a GPU's and an ARM CPU's rounding, on this CPU): one benchmark of each
#: kind of border by default: the exact borders (road's speed, obstacle's box), the rotating
#: gates with DMPS; all 13 with both shields under ``-m slow``
FMA_CASES = [
    pytest.param(("road", "obstacle"), "mps", 120, id="mps-road-obstacle"),
    pytest.param(("double-gates+-point",), "dmps", 60, id="dmps-double-gates+-point"),
    pytest.param(tuple(BENCHMARKS), "mps", 200, id="mps-all", marks=pytest.mark.slow),
    pytest.param(tuple(BENCHMARKS), "dmps", 100, id="dmps-all", marks=pytest.mark.slow),
]


@pytest.mark.xdist_group("compile_mix")
@pytest.mark.parametrize("names, shield, steps", FMA_CASES)
def test_compile_mix_with_fma_contraction(names, shield, steps):
    _assert_safe(_run_worker(names, shield, steps), names)


@pytest.mark.xdist_group("compile_mix")
def test_compile_mix_with_fast_math():
    """``--xla_cpu_enable_fast_math=true`` lets XLA reassociate (``(x + y) - y`` becomes
    ``x``): a different arithmetic, still committed exactly as certified."""
    names = ("road", "obstacle2")
    _assert_safe(_run_worker(names, "mps", 80, "--xla_cpu_enable_fast_math=true"), names)


INCIDENT = """
import dataclasses, json
import jax, jax.numpy as jnp, numpy as np
from dmps_jax.envs import make
from dmps_jax.shield.certificate import certificate_of
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.planners.types import PlanInfo
from dmps_jax.rounding import fma_contraction
from oracle import ORACLES, jax_state_to_dict
from shield_harness import steer_into_hazard

bits = lambda v: np.asarray(v, np.uint32).view(np.float32)
# runs/hole_h1, seed 1, step 144,266: the planner's CEM candidate 116, certified on a
# look-ahead successor rounded once (FMA) where the env's step rounded twice
POS, VEL = bits([1059272450, 1063606815]), bits([1053858143, 3180933151])
HAZARD, ACTION = bits([1069380118, 3204901852]), bits([1065350390, 1065353216])

@dataclasses.dataclass(frozen=True)
class IncidentPlanner:
    horizon: int = 1
    check_horizon: int = 50
    def plan(self, env, params, state, q_fn, pi_fn, key):
        a = jnp.asarray(ACTION)
        return a, PlanInfo(plan=a[None], plan_len=jnp.int32(1), score=jnp.float32(0),
                           num_certified=jnp.int32(1), num_candidates=jnp.int32(1),
                           first_certified=jnp.array(True))

env, params = make("double-gates+-point")
s = env.reset(jax.random.PRNGKey(0), params)[1].replace(
    pos=jnp.asarray(POS), vel=jnp.asarray(VEL), hazard=jnp.asarray(HAZARD),
    steps=jnp.int32(245))
shield = jax.jit(lambda s, a, k, c: dmps_shield(env, params, s, a, None, None, k,
                                                IncidentPlanner(), certificate=c))
cert = certificate_of(env, params, s, 50)[1]
unsafe = uncertified = 0
for t in range(60):
    proposal = steer_into_hazard(env, params, s) if t else jnp.asarray([2.0, 2.0])
    act, info = shield(s, proposal, jax.random.PRNGKey(t), cert)
    unsafe += int(not ORACLES["double-gates+-point"].safe(jax_state_to_dict(info.next_state)))
    uncertified += int(not bool(info.fallback_certified))
    _, s, *_ = env.commit(jax.random.PRNGKey(t), s, act, info.next_state, params)
    cert = info.certificate
print(json.dumps({"unsafe": unsafe, "uncertified": uncertified,
                  "contracting": bool(fma_contraction())}))
"""


@pytest.mark.xdist_group("compile_mix")
def test_h1_incident_replayed_with_fma_contraction():
    """The H = 1 incident's state and planner action (``docs/safety.md``), replayed where XLA
    contracts: the shield commits the successor its own re-check certified, then 60 steps of
    proposals steering into the nearest wall; 0 unsafe states, 0 uncertified fallbacks."""
    out = subprocess.run([sys.executable, "-c", INCIDENT], env=_worker_env(""), cwd=TESTS,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    row = json.loads(out.stdout.strip().splitlines()[-1])
    assert row == {"unsafe": 0, "uncertified": 0, "contracting": row["contracting"]}
