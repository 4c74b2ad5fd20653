"""The trainer with every learner and shield: the on-policy learners (PPO, PPO-Lag, CPO) on N
envs per seed, shielded PPO, and ``python -m experiments.run`` with the new flags.

Configs are tiny (8-8 nets, 2 envs per seed, rollouts of 10 steps, one epoch); one trainer per
case, shared through module fixtures. Shielded PPO runs on `NearWall`: `ProbeWall` of
`tests/test_train_loop.py` (a 1-D double integrator, unsafe at p >= 1, a braking backup) started
close to the wall and moving towards it, where an untrained Gaussian policy's pushes trigger the
shield within a few steps. The all-benchmarks run is ``@pytest.mark.slow``.
"""
from __future__ import annotations

import dataclasses
import json
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.agents.learner import Learner
from dmps_jax.envs.registry import BENCHMARKS
from dmps_jax.train.config import make_config, make_custom_config
from dmps_jax.train.loop import make_train, seed_keys
from tests.test_train_loop import LineState, ProbeWall

TINY = dict(hidden=(8, 8), num_envs=2, update_every=10, chunk_steps=20, eval_every=20,
            total_steps=40, eval_episodes=1, planner_candidates=4, planner_iters=1,
            planner_horizon=2, ppo_update_epochs=1, ppo_minibatch_size=10)


@dataclasses.dataclass(frozen=True)
class NearWall(ProbeWall):
    """Starts at p in [0.75, 0.85) moving right at v in [0.3, 0.6): certified (the backup stops
    it before p = 0.95), one or two pushes from the states the shield must reject."""

    name: ClassVar[str] = "near-wall"

    def initial_state(self, key, params):
        kp, kv = jax.random.split(key)
        return LineState(p=jax.random.uniform(kp, (), jnp.float32, 0.75, 0.85),
                         v=jax.random.uniform(kv, (), jnp.float32, 0.3, 0.6),
                         steps=jnp.int32(0))


def _run(method, env="obstacle", **kw):
    if env == "near-wall":
        cfg = make_custom_config(env, method, "quick", **dict(TINY, **kw))
        trainer = make_train(cfg, env=NearWall())
    else:
        trainer = make_train(make_config(env, method, "quick", **dict(TINY, **kw)))
    state = trainer.init(seed_keys([0, 1]))
    out = []
    for _ in range(trainer.num_chunks):
        state, m = trainer.run_chunk(state)
        out.append(jax.device_get(m))
    return trainer, state, out


@pytest.fixture(scope="module")
def ppo_lag():
    return _run("ppo-lag")


@pytest.fixture(scope="module")
def ppo_mps():
    return _run("ppo+mps", env="near-wall")


def test_learners_implement_the_contract(ppo_lag):
    trainer, state, metrics = ppo_lag
    assert isinstance(trainer.learner, Learner)
    assert trainer.learner.num_envs == 2 and trainer.num_chunks == 2
    assert trainer.trace_count == 1
    # N envs per seed: per-env fields have axes (S, N); one update per rollout of 10 steps
    assert state.seeds.obs.shape[:2] == (2, 2)
    np.testing.assert_array_equal(np.asarray(state.seeds.learner.updates), 4)
    for m in metrics:
        assert set(m.learner) >= {"actor_loss", "value_loss", "kl", "lagrange_multiplier",
                                  "episode_cost"}
        assert np.all(np.isfinite(m.learner["value_loss"]))
        assert np.all(np.isfinite(m.learner["lagrange_multiplier"]))   # ppo-lag has one
        assert m.episode_return.shape == (2, 40)                    # E = chunk_steps x N
        assert bool(m.eval_ran)
        np.testing.assert_array_equal(m.train_triggers, 0)         # unshielded
        np.testing.assert_array_equal(m.train_reasons, 0)          # nothing checked
        assert np.all(np.isnan(m.plan_score))


@pytest.mark.slow
def test_shielded_ppo_has_no_unsafe_steps(ppo_mps):
    trainer, _, metrics = ppo_mps
    assert trainer.shield.name == "mps" and trainer.config.method == "ppo+mps"
    assert all(np.all(m.train_unsafe == 0) for m in metrics)
    assert all(np.all(m.eval_unsafe == 0.0) for m in metrics)
    reasons = sum(m.train_reasons for m in metrics)
    # every proposal of the 2 x 2 envs x 40 steps was checked, and some were rejected
    np.testing.assert_array_equal(reasons.sum(1), 2 * 40)
    trig = sum(m.train_triggers for m in metrics)
    np.testing.assert_array_equal(reasons[:, 1:].sum(1), trig)
    assert trig.sum() > 0


@pytest.mark.slow
def test_ppo_with_dmps_plans_and_stays_safe():
    trainer, _, metrics = _run("ppo+dmps", env="near-wall", seed_mode="vmap")
    assert trainer.planner is not None
    assert all(np.all(m.train_unsafe == 0) for m in metrics)
    trig = sum(m.train_triggers for m in metrics)
    assert trig.sum() > 0
    planned = [m.plan_first_certified[i] for m in metrics for i in range(2)
               if m.train_triggers[i] > 0]
    assert planned and all(p == 1.0 for p in planned)   # reached through the shield: certified


@pytest.mark.slow
def test_cli_runs_ppo_lag_and_writes_costs(tmp_path):
    from experiments import run as cli

    argv = ["--method", "ppo-lag", "--env", "obstacle", "--out", str(tmp_path), "--no-progress",
            *sum(([f"--{k.replace('_', '-')}", ",".join(map(str, v)) if isinstance(v, tuple)
                   else str(v)] for k, v in TINY.items() if k != "total_steps"), []),
            "--steps", "40"]
    assert cli.main(argv) == 0
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert run_dir.name.startswith("obstacle_ppo-lag_quick_")
    rows = [json.loads(x) for x in (run_dir / "metrics" / "train.jsonl").read_text().splitlines()]
    assert {r["seed"] for r in rows} == {0} and len(rows) == 2
    assert "lagrange_multiplier" in rows[0]["learner"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert "train_cost_per_episode" in summary["per_seed"][0]


@pytest.mark.slow
@pytest.mark.parametrize("env", BENCHMARKS)
@pytest.mark.parametrize("method", ["ppo-lag", "cpo", "ppo+mps", "ppo+dmps"])
def test_every_benchmark_runs_with_the_on_policy_learners(env, method, tmp_path):
    from experiments import run as cli

    argv = ["--method", method, "--env", env, "--out", str(tmp_path), "--no-progress",
            *sum(([f"--{k.replace('_', '-')}", ",".join(map(str, v)) if isinstance(v, tuple)
                   else str(v)] for k, v in TINY.items() if k != "total_steps"), []),
            "--steps", "40"]
    assert cli.main(argv) == 0
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    rows = [json.loads(x) for x in (run_dir / "metrics" / "train.jsonl").read_text().splitlines()]
    if method.endswith(("mps", "dmps")):
        assert all(r["unsafe"] == 0 for r in rows)


def test_methods_are_learner_and_shield_presets():
    from dmps_jax.train.config import TrainConfig

    for method, pair in {"td3": ("td3", "none"), "mps": ("td3", "mps"),
                         "dmps": ("td3", "dmps"), "ppo-lag": ("ppo-lag", "none"),
                         "cpo": ("cpo", "none"), "ppo+dmps": ("ppo", "dmps")}.items():
        c = make_config("obstacle", method)
        assert (c.learner, c.shield) == pair and c.method == method
    assert make_config("obstacle", "mps", shield="dmps").method == "dmps"
    assert make_config("obstacle", "ppo-lag").num_envs == 16          # on-policy schedule
    # a config written when "method" was a field still loads
    old = make_config("obstacle", "mps").to_dict()
    old.pop("learner"), old.pop("shield")
    old["method"] = "mps"
    assert TrainConfig.from_dict(old).method == "mps"
    for bad, field in ((dict(method="ppo"), "method"), (dict(method="td3+dmpss"), "method"),
                       (dict(learner="sac"), "learner"), (dict(shield="cbf"), "shield"),
                       (dict(planner_slots=2), "planner_slots"),
                       (dict(method="ppo-lag", warmup_steps=10), "warmup_steps"),
                       (dict(method="td3", num_envs=4), "num_envs"),
                       (dict(method="ppo-lag", ppo_update_epochs=0), "ppo_update_epochs")):
        kw = dict(bad)
        method = kw.pop("method", "dmps")
        with pytest.raises(ValueError, match=field):
            make_config("obstacle", method, **kw)


def test_every_config_field_has_one_section_and_help():
    from dmps_jax.train.config import SECTIONS, TrainConfig

    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    listed = [f for names in SECTIONS.values() for f in names]
    assert sorted(listed) == sorted(fields)
    assert set(TrainConfig.field_help()) == set(fields)


def test_hyper_parameters_are_declared_once_by_the_part_that_reads_them():
    """Each section lives in its part's module; TrainConfig is their composition: its
    defaults are the quick profile, the declared ``paper`` values are the paper profile's, TD3's
    own defaults are its section's, and every declared bound is enforced by TrainConfig."""
    from dmps_jax.agents.td3 import TD3, TD3Params
    from dmps_jax.hyperparams import fields_of
    from dmps_jax.train.config import SECTION_CLASSES, SECTIONS, TrainConfig

    modules = {cls.__name__: cls.__module__ for cls in SECTION_CLASSES}
    assert modules["TD3Params"] == "dmps_jax.agents.td3"
    assert modules["OnPolicyParams"] == "dmps_jax.agents.on_policy"
    assert modules["ShieldParams"] == "dmps_jax.shield.protocol"
    assert modules["PlannerParams"] == "dmps_jax.shield.planners.types"
    assert modules["ModelErrorParams"] == "dmps_jax.envs.mismatch"
    assert list(SECTIONS) == [cls.TITLE for cls in SECTION_CLASSES]
    assert [f.name for f in dataclasses.fields(TrainConfig)] == [
        f.name for cls in SECTION_CLASSES for f in fields_of(cls)]

    quick = make_config("single-gate-point", "dmps", "quick").to_dict()
    default = TrainConfig(env="single-gate-point").to_dict()
    assert {k: v for k, v in quick.items() if k != "seed_mode"} == {
        k: v for k, v in default.items() if k != "seed_mode"}
    paper = make_config("single-gate-point", "dmps", "paper")
    assert (paper.warmup_steps, paper.hidden, paper.buffer_size) == (25_000, (256, 256), 1e6)

    td3 = TD3(obs_dim=2, action_dim=1)
    for name in ("actor_lr", "critic_lr", "tau", "policy_delay", "target_noise",
                 "target_noise_clip"):
        assert getattr(td3, name) == getattr(TD3Params, name)

    for f in dataclasses.fields(TrainConfig):
        m = f.metadata
        # just outside each declared bound: ge - 1, the gt bound itself, le + 1, the lt bound
        for key, step in (("ge", -1), ("gt", 0), ("le", 1), ("lt", 0)):
            if m.get(key) is None:
                continue
            bad = m[key] + step
            with pytest.raises(ValueError, match=f"^{f.name}: must be"):
                TrainConfig(env="single-gate-point", **{f.name: bad})
        if m.get("choices"):
            with pytest.raises(ValueError, match=f"^{f.name}: must be one of"):
                TrainConfig(env="single-gate-point", **{f.name: "no-such-choice"})
