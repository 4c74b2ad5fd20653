"""Evaluation keeps the trained shield: every evaluation path reports (and runs) the shield the
run trained with, continuous time, disturbance and planner slots included, and an override
changes only what it names (`dmps_jax.train.evaluate.resolve_shield`,
`dmps_jax.train.registry.make_shield`, `dmps_jax.shield.protocol.describe`).

Part A needs no trainer. Part B trains three tiny runs through the command line's parser
(`experiments.run.resolve`) and the runner: MPS robust (``--disturbance``), MPS in continuous time
(``--continuous true``) and PPO + DMPS with planner slots; then checks `Trainer.evaluate`,
`evaluate`, the episode picture's record (`episode_states`, `redraw_run_picture`), `load_agent`
with `make_shield(config)`, `runner.evaluate_agent`, `experiments.evaluate` and the gymnasium
wrapper given the trained shield object against the description the training recorded in
``run.json``.
"""
import dataclasses
import json

import jax
import pytest

from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.protocol import DMPSShield, MPSShield, NoShield, describe, make_shield
from dmps_jax.train import plots, runner
from dmps_jax.train import results as R
from dmps_jax.train.config import make_config
from dmps_jax.train.evaluate import evaluate, resolve_shield
from dmps_jax.train.registry import make_shield as config_shield

pytestmark = pytest.mark.xdist_group("eval_shield")

ENV = "obstacle"


# ==========================================================================================
# Part A: descriptions and overrides, no trainer
# ==========================================================================================
def test_descriptions_name_every_option():
    p = ShootingPlanner(horizon=2, num_candidates=8)
    assert describe(NoShield()) == "none (unshielded)"
    assert describe(MPSShield()) == "mps (sample-time)"
    assert describe(MPSShield(continuous=True)) == "mps (continuous-time)"
    assert describe(MPSShield(disturbance=1e-3)) == "mps (robust, disturbance 0.001)"
    assert (DMPSShield(p, 2, disturbance=1e-3).describe()
            == "dmps (robust, disturbance 0.001, ShootingPlanner(horizon=2, num_candidates=8), "
               "2 planner slots)")
    assert describe(make_shield("dmps")) == "dmps (sample-time, ShootingPlanner())"
    # stable: equal shields, equal descriptions; any option changes it
    assert describe(DMPSShield(p, 1)) == describe(DMPSShield(ShootingPlanner(2, 8), 1))
    assert len({describe(s) for s in (DMPSShield(p), DMPSShield(p, 1),
                                      DMPSShield(p, continuous=True),
                                      DMPSShield(dataclasses.replace(p, horizon=3)))}) == 4


def test_config_shield_keeps_options_and_overrides_only_what_they_name():
    robust = make_config(ENV, "dmps", "quick", disturbance=1e-3, planner_horizon=3)
    own = config_shield(robust)
    assert own.disturbance == 1e-3 and own.planner.horizon == 3
    mps = config_shield(robust, "mps")              # the name changes, the certification stays
    assert describe(mps) == "mps (robust, disturbance 0.001)"
    assert config_shield(robust, "none") == NoShield()
    h1 = config_shield(robust, planner=ShootingPlanner(horizon=1))
    assert h1.planner.horizon == 1 and h1.disturbance == 1e-3
    cont = make_config(ENV, "mps", "quick", continuous=True)
    assert describe(config_shield(cont, "dmps")).startswith("dmps (continuous-time, ")
    slots = make_config(ENV, "ppo+dmps", "quick", num_envs=4, planner_slots=2)
    assert config_shield(slots).slots == 2 and config_shield(slots, "mps") == MPSShield()


def test_resolve_shield():
    robust = MPSShield(disturbance=1e-3)
    assert resolve_shield(robust) is robust                         # kept, all options
    assert resolve_shield(robust, ShootingPlanner(horizon=1)) is robust  # mps does not plan
    d = DMPSShield(ShootingPlanner(horizon=5), 2, disturbance=1e-3)
    d1 = resolve_shield(d, ShootingPlanner(horizon=1))
    assert d1 == dataclasses.replace(d, planner=ShootingPlanner(horizon=1))
    assert resolve_shield("mps") == MPSShield()                      # a name: the plain shield
    assert resolve_shield("dmps", ShootingPlanner(horizon=1)).planner.horizon == 1
    with pytest.raises(ValueError, match="shield must be one of"):
        resolve_shield("robust-mps")
    with pytest.raises(TypeError, match="shield must be one of"):
        resolve_shield(3)


# ==========================================================================================
# Part B: tiny runs through the runner
# ==========================================================================================
TINY = ["--env", ENV, "--profile", "quick", "--seeds", "1", "--no-progress",
        "--warmup-steps", "0", "--chunk-steps", "256", "--eval-every", "256",
        "--eval-episodes", "1", "--hidden", "16,16", "--planner-candidates", "4",
        "--planner-iters", "1", "--planner-horizon", "2"]
CASES = {
    "robust": (["--method", "mps", "--steps", "256", "--update-every", "256",
                "--batch-size", "32", "--buffer-size", "512", "--disturbance", "0.001"],
               "mps (robust, disturbance 0.001)"),
    "continuous": (["--method", "mps", "--steps", "256", "--update-every", "256",
                    "--batch-size", "32", "--buffer-size", "512", "--continuous", "true"],
                   "mps (continuous-time)"),
    "slots": (["--method", "ppo+dmps", "--steps", "256", "--update-every", "128",
               "--num-envs", "2", "--planner-slots", "1"],
              "dmps (sample-time, ShootingPlanner(horizon=2, num_candidates=4, num_iters=1), "
              "1 planner slot)"),
}


#: the case the default test run keeps (each case trains, compiles and evaluates a trainer,
#: 1-2 minutes on a 2-core CPU; the others run with ``-m slow``)
DEFAULT_CASE = "robust"


@pytest.fixture(scope="module", params=[
    c if c == DEFAULT_CASE else pytest.param(c, marks=pytest.mark.slow) for c in CASES])
def trained(request, tmp_path_factory):
    from experiments.run import resolve

    argv, expected = CASES[request.param]
    out = tmp_path_factory.mktemp(request.param)
    _, config, seeds, kwargs = resolve(TINY + argv + ["--out", str(out)])
    result = runner.run(config, seeds, **kwargs)
    assert result.completed
    return request.param, result, expected


def test_every_evaluation_path_reports_the_trained_shield(trained, monkeypatch, tmp_path):
    from experiments import evaluate as cli

    case, r, expected = trained
    trained_with = json.loads((r.run_dir / runner.RUN_FILE).read_text())["shield"]
    assert trained_with == describe(r.trainer.shield) == expected
    # the trainer counts the robust fallbacks certified only until the time limit
    rows = R.read_jsonl(r.run_dir / R.TRAIN_FILE)
    limited = sum(row["fallback_time_limited"] for row in rows)
    assert (limited > 0) if case == "robust" else (limited == 0)
    key = jax.random.PRNGKey(3)

    # the trainer's own evaluation
    assert r.trainer.evaluate(r.state, key, episodes=1)["shield"] == trained_with
    # evaluate() with the trainer's shield object, and with the config's rebuilt one
    pi_fn, q_fn = r.trainer.agent_fns(r.state, 0)
    env, params = r.trainer.env, r.trainer.env_params
    assert evaluate(env, params, pi_fn, q_fn, key, shield=r.trainer.shield,
                    episodes=1)["shield"] == trained_with
    # the episode picture's record, as write_run_pictures and redraw_run_picture make it
    assert plots.episode_states(env, params, pi_fn, q_fn, key, r.trainer.shield)["shield"] \
        == trained_with
    seen = []
    real = plots.episode_states

    def spy(*args, **kwargs):
        ep = real(*args, **kwargs)
        seen.append(ep["shield"])
        return ep

    monkeypatch.setattr(plots, "episode_states", spy)
    assert plots.redraw_run_picture(r.run_dir) is not None and seen == [trained_with]
    # load_agent + make_shield(config), evaluate_agent, experiments.evaluate
    env, params, pi_fn, q_fn, config = runner.load_agent(r.run_dir, seed=0)
    assert evaluate(env, params, pi_fn, q_fn, key, shield=config_shield(config),
                    episodes=1)["shield"] == trained_with
    assert runner.evaluate_agent(r.run_dir, episodes=1)["shield"] == trained_with
    assert cli.evaluate_run(r.run_dir, episodes=1)["shield"] == trained_with
    assert cli.main([str(r.run_dir), "--episodes", "1", "--out", str(tmp_path)]) == 0
    assert f"shield {trained_with}, 1 deterministic" in (tmp_path / "evaluation.md").read_text()

    # the wrappers take the trained shield object itself, every option with it
    from dmps_jax.wrappers.gymnasium import ShieldedGymEnv
    g = ShieldedGymEnv(ENV, shield=r.trainer.shield)
    assert g.shield.shield is r.trainer.shield and describe(g.shield.shield) == trained_with
    g.reset(seed=0)
    info = g.step(g.action_space.sample())[-1]
    assert {"triggered", "reason", "fallback_certified"} <= set(info)

    # overrides change only what they name
    if case == "slots":
        h1 = cli.evaluate_run(r.run_dir, episodes=1, planner_horizon=1)["shield"]
        assert h1 == trained_with.replace("horizon=2", "horizon=1")
        assert cli.evaluate_run(r.run_dir, episodes=1, shield="mps")["shield"] \
            == "mps (sample-time)"
    else:
        certification = trained_with[len("mps "):]
        assert describe(config_shield(config, "dmps")).startswith("dmps " + certification[:-1])
        assert r.trainer.evaluate(r.state, key, episodes=1, shield="none")["shield"] \
            == "none (unshielded)"
        # a name given to evaluate() itself is the plain shield, and says so
        assert evaluate(env, params, pi_fn, q_fn, key, shield="mps", episodes=1)["shield"] \
            == "mps (sample-time)"
