"""Training on a mismatched true system (``TrainConfig.true_system``, ``docs/model_error.md``).

Claims tested: the config refuses what it cannot do (a preset of another env, actuator delay,
calibration without a true system or beside ``disturbance``); the calibrated box is the one
`calibrate` gives on `collect_transitions`' data; the trainer executes the true system's
successor (not the model's) in both of its step paths (one env: TD3; a batch of envs:
PPO-Lag), counts the steps that leave the certified box (every step for the nominal shield,
none for the calibrated robust one), trains with 0 unsafe steps behind the calibrated robust
DMPS shield, and every later evaluation path (`Trainer.evaluate`, `evaluate_agent`, the
episode picture) runs on the same true system.
"""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs.mismatch import make_true
from dmps_jax.shield.calibrate import calibrate, collect_transitions, residuals
from dmps_jax.train import registry
from dmps_jax.train.config import TrainConfig
from dmps_jax.train.loop import make_train, seed_keys

PRESET = "single-gate-point/slight"
TINY = dict(env="single-gate-point", total_steps=1000, warmup_steps=250, chunk_steps=500,
            eval_every=500, eval_episodes=2)


@pytest.mark.parametrize("changes, match", [
    (dict(true_system="single-gate-car/slight"), "is a true single-gate-car"),
    (dict(true_system="single-gate-point/delay"), "actuator delay"),
    (dict(true_system="no-such"), "unknown preset"),
    (dict(calibrate=100), "needs a true_system"),
    (dict(true_system=PRESET, calibrate=100, disturbance=0.001), "replaces --disturbance"),
    (dict(true_system=PRESET, calibrate=-1), "must be >= 0"),
    (dict(true_system=PRESET, calibrate=100, calibrate_factor=0.5), "calibrate_factor: must be >= 1"),
])
def test_config_refuses_what_training_on_a_true_system_cannot_do(changes, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**{**TINY, **changes})


def test_calibrated_box_is_calibrate_on_the_collected_transitions():
    config = TrainConfig(**TINY, true_system=PRESET, calibrate=700)
    cal = registry.calibration(config)
    true, env, params = make_true(PRESET)
    data = collect_transitions(true, params, jax.random.PRNGKey(0), 2, int(params.max_steps))
    data = jax.tree_util.tree_map(lambda x: x[:700], data)
    want = calibrate(residuals(env, params, *data), "max", 1.5)
    np.testing.assert_array_equal(cal.W, want.W)
    assert cal.n == 700 and np.all(cal.W[2:] > 0) and np.all(cal.W[:2] == 0)
    assert registry.shield_disturbance(config) == tuple(float(w) for w in cal.W)
    assert registry.shield_disturbance(TrainConfig(**TINY, true_system=PRESET)) is None


def test_the_trainer_executes_the_true_systems_successor():
    trainer = make_train(TrainConfig(**TINY, shield="mps", true_system=PRESET))
    env, params, true = trainer.env, trainer.env_params, trainer.true_system
    _, state = env.reset(jax.random.PRNGKey(3), params)
    state = state.replace(vel=jnp.array([0.4, -0.3], jnp.float32))
    action = jnp.array([1.0, 0.5], jnp.float32)
    model = env.dynamics(state, action, params)
    entered, outside = trainer._executed(state, action, model)
    want = true.dynamics(state, action, params, true.init_memory())[0]
    np.testing.assert_array_equal(np.asarray(entered.vel), np.asarray(want.vel))
    assert not np.array_equal(np.asarray(entered.vel), np.asarray(model.vel))
    assert bool(outside)
    exact = make_train(TrainConfig(**TINY, shield="mps"))
    assert exact._executed(state, action, model) == (model, None)
    # the none shield certifies nothing: no box to leave, nothing counted
    bare = make_train(TrainConfig(**TINY, shield="none", true_system=PRESET))
    assert bare._executed(state, action, model)[1] is None


def test_nominal_shield_on_the_true_system_leaves_the_box_every_step_batched():
    """PPO-Lag + MPS, 2 envs per seed: the vmapped step path."""
    config = TrainConfig(**{**TINY, "warmup_steps": 0}, learner="ppo-lag", shield="mps",
                         num_envs=2, update_every=250, true_system=PRESET)
    trainer = make_train(config)
    assert trainer.shield.disturbance is None and trainer.disturbance is None
    state = trainer.init(seed_keys([0, 1]))
    state, m = trainer.run_chunk(state)
    # 500 steps x 2 envs per seed: the true successor is never the model's, so every step
    # leaves the (padded) point the nominal shield certified
    np.testing.assert_array_equal(np.asarray(m.train_model_outside), [1000, 1000])


def test_td3_dmps_trains_safely_behind_the_calibrated_box_and_evaluates_on_the_true_system(
        tmp_path):
    from dmps_jax.train.plots import episode_states
    from dmps_jax.train.runner import evaluate_agent, load_agent, run

    config = TrainConfig(**TINY, learner="td3", shield="dmps", planner_candidates=16,
                         planner_iters=1, true_system=PRESET, calibrate=700)
    run(config, seeds=2, out=tmp_path, progress=False)
    run_dir = next(p for p in tmp_path.iterdir() if p.is_dir())
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["true_system"] == "single-gate-point [gain 0.95, drag 0.02]"
    assert s["mean"]["train_unsafe_total"] == 0 and s["mean"]["eval_unsafe_total"] == 0
    assert s["mean"]["train_model_outside_total"] == 0
    info = json.loads((run_dir / "run.json").read_text())
    assert info["calibration"]["transitions"] == 700
    assert "robust, disturbance [0, 0," in info["shield"]
    res = evaluate_agent(run_dir, seed=0, episodes=2)
    assert res["system"] == s["true_system"] and res["shield"] == info["shield"]
    assert res["unsafe"] == 0
    env, params, pi_fn, q_fn, _ = load_agent(run_dir, seed=0)
    ep = episode_states(env, params, pi_fn, q_fn,
                        jax.random.PRNGKey(0), registry.make_shield(config),
                        true_system=registry.make_true_system(config))
    assert not ep["unsafe"].any()
    assert "**true system**: single-gate-point [gain 0.95" in (run_dir / "summary.md").read_text()


# ---- online re-calibration (config.recalibrate) ---------------------------------------------

@pytest.mark.parametrize("changes, match", [
    (dict(recalibrate=True), "recalibrate: needs a true_system"),
    (dict(true_system=PRESET, recalibrate=True, shield="none"), "not with shield='none'"),
    (dict(true_system=PRESET, recalibrate=True, shield="mps", continuous=True),
     "and continuous=true"),
])
def test_config_refuses_recalibration_it_cannot_do(changes, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**{**TINY, **changes})


def test_observe_batch_judges_every_env_and_widens_once_from_the_worst():
    from dmps_jax.shield.monitor import Monitor
    true, env, params = make_true(PRESET)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    states = jax.vmap(lambda k: env.reset(k, params)[1])(keys)
    states = states.replace(vel=jnp.array([[0.0, 0.0], [0.3, 0.2], [0.5, -0.4]], jnp.float32))
    actions = jnp.array([[0.0, 0.0], [1.0, -1.0], [0.2, 0.1]], jnp.float32)
    observed = jax.vmap(lambda s, a: true.dynamics(s, a, params, true.init_memory())[0])(
        states, actions)
    mon = Monitor(env, mode="widen", factor=2.0)
    start = mon.init(0.0, params)
    new, info = mon.observe_batch(params, states, actions, observed, start)
    res = np.abs(np.asarray(info.residual))
    # the resting env with no action has no residual: inside; the two moving ones are outside
    np.testing.assert_array_equal(np.asarray(info.outside), [False, True, True])
    assert int(new.violations) == 2 and int(new.steps) == 3 and int(new.first) == 0
    np.testing.assert_array_equal(np.asarray(new.worst), res.max(axis=0))
    np.testing.assert_array_equal(np.asarray(new.W), np.float32(2.0) * res.max(axis=0))
    # one env at a time gives the same box in the end
    seq = start
    for i in range(3):
        seq, _ = mon.observe(params, jax.tree_util.tree_map(lambda x: x[i], states), actions[i],
                             jax.tree_util.tree_map(lambda x: x[i], observed), seq)
    np.testing.assert_array_equal(np.asarray(seq.W), np.asarray(new.W))


def test_recalibrating_trainer_widens_from_zero_and_stays_safe(tmp_path):
    """TD3 + MPS from the robust box W = 0 on the true system: a few steps leave the box (the
    nominal shield's leave it on every step), the box grows to cover the residuals, nothing
    unsafe is entered; the summary, `shield_of`, `evaluate_agent` and a resumed run agree."""
    from dmps_jax.train.runner import evaluate_agent, load_state, run

    config = TrainConfig(**TINY, learner="td3", shield="mps", true_system=PRESET,
                         recalibrate=True)
    run(config, seeds=2, out=tmp_path, progress=False)
    run_dir = next(p for p in tmp_path.iterdir() if p.is_dir())
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["mean"]["train_unsafe_total"] == 0 and s["mean"]["eval_unsafe_total"] == 0
    assert 0 < s["mean"]["train_model_outside_total"] <= 10
    assert s["mean"]["train_model_backup_total"] == 0
    trainer, state, _, seeds, _ = load_state(run_dir)
    for i, seed in enumerate(seeds):
        rec = s["recalibration"]["seeds"][str(seed)]
        W, worst = np.asarray(rec["W"], np.float32), np.asarray(rec["worst"], np.float32)
        assert np.all(W[2:] > 0) and np.all(W[:2] == 0) and np.all(W >= worst)
        assert rec["first_outside_step"] == 0 and not rec["backup_only"]
        assert trainer.seed_box(state, i) == tuple(float(w) for w in W)
    shield = trainer.shield_of(state, 1)
    assert shield.disturbance == trainer.seed_box(state, 1)
    res = evaluate_agent(run_dir, seed=seeds[1], episodes=2)
    assert res["shield"] == shield.describe() and res["unsafe"] == 0
    assert "**re-calibrated online**" in (run_dir / "summary.md").read_text()
    # the box is trainer state: two chunks one at a time give train()'s box
    fresh = make_train(config)
    st = fresh.init(seed_keys(seeds))
    for _ in range(fresh.num_chunks):
        st, _ = fresh.run_chunk(st)
    np.testing.assert_array_equal(np.asarray(st.seeds.monitor.W),
                                  np.asarray(state.seeds.monitor.W))


def test_a_box_past_w_max_sends_the_seed_to_the_backup():
    """PPO-Lag + MPS, 2 envs per seed (the batched path), with a monitor whose largest box is
    smaller than the residuals: from the first outside step on, every step is the backup's."""
    from dmps_jax.shield.monitor import Monitor
    from dmps_jax.train.loop import Trainer

    config = TrainConfig(**{**TINY, "warmup_steps": 0}, learner="ppo-lag", shield="mps",
                         num_envs=2, update_every=250, true_system=PRESET, recalibrate=True)
    base = make_train(config)
    tiny = Monitor(base.env, mode="widen", factor=1.5, w_max=(1e-6,) * 4)
    trainer = Trainer(config, base.env, base.env_params, base.learner, base.storage,
                      base.shield, true_system=base.true_system, monitor=tiny)
    state, m = trainer.run_chunk(trainer.init(seed_keys([0])))
    mon = state.seeds.monitor
    assert bool(mon.backup_only[0]) and int(mon.first[0]) >= 0
    np.testing.assert_array_equal(np.asarray(mon.W), 0.0)          # never widened past w_max
    first_step = int(mon.first[0]) // 2                             # 2 envs per step
    assert int(m.train_model_backup[0]) == 2 * (500 - first_step - 1)
    assert int(m.train_unsafe[0]) == 0
