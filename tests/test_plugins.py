"""A learner and a shield written outside the package (here, in this test file) train,
checkpoint, resume, evaluate and report through the public registration API
(`dmps_jax.register_learner`, `dmps_jax.register_shield`) and ``--plugin``, with no package file
edited. The CLI runs are real processes (``--plugin tests.test_plugins`` imports this file)."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import pytest

import dmps_jax
from dmps_jax.agents.learner import Learner, Mean, Storage
from dmps_jax.shield.protocol import MPSShield, Shield

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- the toy parts
class RewardSum(Storage):
    """Keeps nothing but the sum of the rewards recorded."""

    def init(self, example):
        return jnp.zeros((), jnp.float32)

    def add(self, store, record, mask=True):
        return store + jnp.where(mask, record.reward, 0.0)


def _pi(w, obs):
    return jnp.tanh(w) + 0.0 * jnp.sum(obs)


def _zero_critic(obs, action):
    return jnp.zeros((), jnp.float32)


@dataclasses.dataclass(frozen=True)
class DriftLearner(Learner):
    """A deterministic policy ``tanh(w)`` whose ``w`` moves by 0.1 per update phase toward +1,
    plus uniform exploration noise; reports how many update phases it ran."""
    obs_dim: int
    action_dim: int
    update_every: int
    warmup_steps: int
    num_envs: Any = None
    metric_names: ClassVar[tuple[str, ...]] = ("drift_updates",)

    def init(self, key):
        return {"w": jnp.zeros((self.action_dim,), jnp.float32)}

    def act(self, state, explore, obs, keys, step):
        noise = jax.random.uniform(keys[0], (self.action_dim,), jnp.float32, -0.5, 0.5)
        return _pi(state["w"], obs) + noise, explore, {}

    def actor_fn(self, state):
        return jax.tree_util.Partial(_pi, state["w"])

    def critic_fn(self, state):
        return jax.tree_util.Partial(_zero_critic)

    def update(self, storage, store, state, key, phase):
        return ({"w": state["w"] + 0.1}, store,
                {"drift_updates": Mean(jnp.float32(1.0), jnp.int32(1))})


@dataclasses.dataclass(frozen=True)
class HalvingShield(Shield):
    """Halves every proposal, then lets the MPS shield check it (so it is as safe as MPS);
    reports its own statistic, the fraction of steps it replaced."""
    inner: MPSShield = MPSShield()
    name: ClassVar[str] = "halving"
    metric_names: ClassVar[tuple[str, ...]] = ("replaced_fraction",)

    def step_metrics(self, info):
        t = jnp.asarray(info.triggered)
        return {"replaced_fraction": Mean(jnp.sum(t).astype(jnp.float32), jnp.int32(t.size))}

    def __call__(self, env, params, state, proposed, actor_fn=None, critic_fn=None, key=None,
                 axis_name=None, certificate=None):
        return self.inner(env, params, state, 0.5 * proposed, certificate=certificate)

    def describe(self) -> str:
        return f"halving, then {self.inner.describe()}"


def build_drift(config, env):
    return DriftLearner(env.obs_dim, env.action_dim, config.update_every,
                        config.warmup_steps), RewardSum()


def build_halving(config, planner, slots):
    return HalvingShield(MPSShield(config.continuous, config.disturbance or None))


dmps_jax.register_learner("drift", build_drift)
dmps_jax.register_shield("halving", build_halving)


# ---------------------------------------------------------------------------- the tests
TINY = ["--env", "single-gate-point", "--steps", "1000", "--warmup-steps", "250",
        "--update-every", "250", "--chunk-steps", "250", "--eval-every", "500",
        "--eval-episodes", "2", "--hidden", "16,16", "--no-progress"]


def _cli(module, *args):
    p = subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return p


def test_a_plugin_learner_and_shield_train_resume_evaluate_and_report(tmp_path):
    run_dir = tmp_path / "run"
    _cli("experiments.run", "--plugin", "tests.test_plugins", "--method", "drift+halving",
         *TINY, "--run-dir", str(run_dir), "--stop-at-step", "500")
    info = json.loads((run_dir / "run.json").read_text())
    assert info["plugins"] == ["tests.test_plugins"]
    assert info["shield"] == "halving, then mps (sample-time)"
    # resume in a new process without --plugin: the run folder names its plugin
    _cli("experiments.run", "--resume", str(run_dir))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed"
    rows = [json.loads(line) for line in (run_dir / "metrics" / "train.jsonl").read_text()
            .splitlines()]
    updates = [r["learner"]["drift_updates"] for r in rows]
    assert updates[0] is None and updates[1:] == [1.0, 1.0, 1.0]   # warm-up, then one a chunk
    assert sum(r["unsafe"] for r in rows) == 0
    # the shield's own metric reaches the rows with no package edit: triggers / steps (250)
    assert [r["shield"]["replaced_fraction"] for r in rows] == pytest.approx(
        [r["triggers"] / 250 for r in rows], rel=1e-6)          # a float32 mean
    ev = _cli("experiments.evaluate", str(run_dir), "--episodes", "2")
    assert "halving, then mps (sample-time)" in ev.stdout
    _cli("experiments.report", str(run_dir), "--out", str(tmp_path / "report"))
    tables = (tmp_path / "report" / "tables.md").read_text()
    assert "| DRIFT+HALVING |" in tables and "| single-gate-point | 0.00 |" in tables


def test_an_unknown_plugin_is_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.run", "--plugin", "no_such_module_x",
                        "--method", "drift+halving", *TINY], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "python -m experiments.run: error: --plugin: plugin no_such_module_x: cannot import it "
        "(ModuleNotFoundError: No module named 'no_such_module_x')"]


def test_registration_refuses_clashes():
    from dmps_jax.train import registry

    with pytest.raises(ValueError, match="'mps' is a built-in shield"):
        dmps_jax.register_shield("mps", build_halving)
    with pytest.raises(ValueError, match="lower-case string without"):
        dmps_jax.register_learner("My+Learner", build_drift)

    def other(config, env):
        return build_drift(config, env)
    with pytest.raises(ValueError, match="a learner called 'drift' is already registered"):
        dmps_jax.register_learner("drift", other)
    dmps_jax.register_learner("drift", build_drift)       # the same part again: accepted
    assert registry.LEARNERS["drift"].build is build_drift


def test_registered_names_are_config_values():
    from dmps_jax.train.config import make_config
    from dmps_jax.train.registry import make_learner, make_shield, plugin_modules
    from dmps_jax.envs.registry import make

    config = make_config("single-gate-point", "drift+halving", "quick")
    assert (config.learner, config.shield) == ("drift", "halving")
    assert plugin_modules(config) == [__name__]
    env, _ = make("single-gate-point")
    learner, storage = make_learner(config, env)
    assert isinstance(learner, DriftLearner) and isinstance(storage, RewardSum)
    assert make_shield(config).describe() == "halving, then mps (sample-time)"
    with pytest.raises(ValueError, match="method: must be one of"):
        make_config("single-gate-point", "drift+nothing", "quick")
