"""The trainer (`dmps_jax.train.loop`), its config and evaluation.

Configs are tiny (16-16 nets, small batches and planners) so that each compile is cheap; trainers
are shared between tests through module fixtures. Two probe envs written here:

- `ProbeWall`: a 1-D double integrator drifting towards a wall (unsafe p >= 1) and rewarded for
  moving right, so random actions and a greedy agent hit the wall; its backup brakes in 1-2 steps.
- `ProbeConstant`: constant observation, reward 1, never terminates, time limit 1: every step is a
  time-out, so a trainer that bootstraps time-outs learns Q = 1 / (1 - gamma), one that treats
  them as terminal learns Q = 1.
"""
from __future__ import annotations

import dataclasses
import time
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from dmps_jax.envs.base import EnvParams, SafeEnv
from dmps_jax.train.config import TrainConfig, make_config, make_custom_config
from dmps_jax.train.evaluate import evaluate
from dmps_jax.train.loop import make_train, seed_keys

#: one xdist worker for the whole module, so that its module fixtures are built once
pytestmark = pytest.mark.xdist_group("train-loop")

TINY = dict(hidden=(16, 16), batch_size=32, buffer_size=4_000, update_every=250,
            chunk_steps=250, eval_episodes=2, planner_candidates=8, planner_iters=1,
            planner_horizon=2)


# ------------------------------------------------------------------------------ probe envs
@struct.dataclass
class LineState:
    p: jax.Array
    v: jax.Array
    steps: jax.Array


@dataclasses.dataclass(frozen=True)
class ProbeWall(SafeEnv):
    name: ClassVar[str] = "probe-wall"
    reference_class: ClassVar[str] = "ProbeWall"
    action_dim: ClassVar[int] = 1
    obs_dim: ClassVar[int] = 2
    backup_horizon: ClassVar[int] = 10

    def default_params(self):
        return EnvParams(max_steps=40)

    def initial_state(self, key, params):
        return LineState(p=jax.random.uniform(key, (), jnp.float32, 0.2, 0.6), v=jnp.float32(0.0),
                         steps=jnp.int32(0))

    def dynamics(self, state, action, params):
        v = jnp.clip(state.v + 0.5 * action[0], -1.0, 1.0)
        return LineState(p=state.p + 0.1 * state.v, v=v, steps=state.steps + 1)

    def reward(self, state, action, next_state, params):
        return next_state.p - state.p, jnp.zeros((), bool)

    def observation(self, state, params):
        return jnp.stack([state.p, state.v]).astype(jnp.float32)

    def is_safe(self, state, params):
        return jnp.isfinite(state.p) & jnp.isfinite(state.v) & (state.p < 1.0)

    def reference_stable(self, state, params):
        return jnp.isfinite(state.v) & (jnp.abs(state.v) <= 1e-3)

    def backup_action(self, state, params):
        return jnp.clip(-state.v / 0.5, -1.0, 1.0)[None]


@struct.dataclass
class CounterState:
    steps: jax.Array


@dataclasses.dataclass(frozen=True)
class ProbeConstant(SafeEnv):
    name: ClassVar[str] = "probe-constant"
    reference_class: ClassVar[str] = "ProbeConstant"
    action_dim: ClassVar[int] = 1
    obs_dim: ClassVar[int] = 1
    backup_horizon: ClassVar[int] = 1

    def default_params(self):
        return EnvParams(max_steps=1)

    def initial_state(self, key, params):
        return CounterState(steps=jnp.int32(0))

    def dynamics(self, state, action, params):
        return CounterState(steps=state.steps + 1)

    def reward(self, state, action, next_state, params):
        return jnp.float32(1.0), jnp.zeros((), bool)

    def observation(self, state, params):
        return jnp.ones((1,), jnp.float32)

    def is_safe(self, state, params):
        return jnp.ones((), bool)

    def reference_stable(self, state, params):
        return jnp.ones((), bool)

    def backup_action(self, state, params):
        return jnp.zeros((1,), jnp.float32)


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def _run(trainer, keys, n=None):
    state = trainer.init(keys)
    out = []
    for _ in range(trainer.num_chunks if n is None else n):
        state, m = trainer.run_chunk(state)
        out.append(_np(m))
    return state, out


# ------------------------------------------------------------------------------ config
def test_paper_profile_follows_the_reference_tables():
    c = make_config("obstacle", "mps", "paper")
    assert (c.total_steps, c.eval_every, c.td3_unsafe_penalty, c.trigger_penalty) == (
        410_000, 10_000, -30.0, -0.1)
    assert (c.exploration, c.exploration_sigma, c.ou_theta, c.ou_dt) == ("ou", 0.2, 0.15, 0.01)
    assert (c.warmup_steps, c.update_every, c.batch_size, c.buffer_size, c.hidden) == (
        25_000, 250, 256, 1_000_000, (256, 256))
    assert (c.actor_lr, c.critic_lr, c.gamma, c.tau, c.policy_delay) == (3e-4, 3e-4, 0.99,
                                                                         0.005, 2)
    assert (c.target_noise, c.target_noise_clip, c.eval_episodes) == (0.2, 0.5, 10)
    r = make_config("Road", "td3", "paper")
    assert (r.total_steps, r.eval_every, r.td3_unsafe_penalty, r.chunk_steps) == (
        110_000, 4_000, -20.0, 2_000)
    m = make_config("MountainCar", "dmps", "paper")
    assert (m.env, m.total_steps, m.trigger_penalty, m.td3_unsafe_penalty,
            m.exploration_sigma) == ("mount-car", 210_000, -1.0, -1.0, 0.5)
    g = make_config("GatePoint", "dmps", "paper")
    assert (g.env, g.total_steps, g.eval_every, g.exploration, g.exploration_sigma,
            g.td3_unsafe_penalty, g.chunk_steps) == ("single-gate-point", 210_000, 10_000,
                                                     "gaussian", 0.2, -12.0, 5_000)
    assert (g.planner, g.planner_horizon, g.planner_candidates, g.planner_iters) == (
        "shooting", 5, 128, 2)
    assert make_config("GatePoint", "dmps", "paper", planner="mcts").planner_candidates == 10
    q = make_config("single-gate-point")
    assert (q.profile, q.method, q.hidden, q.buffer_size, q.total_steps % q.chunk_steps,
            q.eval_every % q.chunk_steps) == ("quick", "dmps", (64, 64), 100_000, 0, 0)
    assert q.seed_mode == ("map" if jax.default_backend() == "cpu" else "vmap")


def test_config_roundtrip_and_help():
    c = make_config("double-gates+-car", "mps", "quick", hidden=[32, 32], total_steps=5_000.0)
    assert c.hidden == (32, 32) and c.total_steps == 5_000 and isinstance(c.total_steps, int)
    d = c.to_dict()
    assert d["hidden"] == [32, 32]
    import json
    assert TrainConfig.from_dict(json.loads(json.dumps(d))) == c
    assert set(TrainConfig.field_help()) == set(d)
    assert all(isinstance(v, str) and v for v in TrainConfig.field_help().values())


@pytest.mark.parametrize("overrides, field", [
    (dict(actor_lr=-1e-3), "actor_lr"),
    (dict(critic_lr=0.0), "critic_lr"),
    (dict(chunk_steps=300), "chunk_steps"),          # not a multiple of update_every
    (dict(chunk_steps=1_500), "chunk_steps"),        # does not divide eval_every (5000)
    (dict(total_steps=21_000), "total_steps"),       # not a multiple of chunk_steps
    (dict(gamma=1.0), "gamma"),
    (dict(tau=0.0), "tau"),
    (dict(batch_size=0), "batch_size"),
    (dict(buffer_size=2.5), "buffer_size"),
    (dict(hidden=()), "hidden"),
    (dict(hidden=(64, -1)), "hidden"),
    (dict(exploration="pink"), "exploration"),
    (dict(planner="astar"), "planner"),
    (dict(seed_mode="pmap"), "seed_mode"),
    (dict(warmup_steps=-1), "warmup_steps"),
    (dict(eval_episodes=0), "eval_episodes"),
    (dict(exploration_sigma=float("nan")), "exploration_sigma"),
    (dict(target_noise=-0.1), "target_noise"),
    (dict(policy_delay=True), "policy_delay"),
    (dict(learning_rate=1e-3), "learning_rate"),     # unknown field
])
def test_config_validation_errors_name_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        make_config("single-gate-point", "dmps", "quick", **overrides)


def test_config_rejects_unknown_env_method_profile():
    with pytest.raises(ValueError, match="unknown benchmark.*Valid names"):
        make_config("single-gate-pointy")
    with pytest.raises(ValueError, match="method"):
        make_config("obstacle", "ppo")
    with pytest.raises(ValueError, match="profile"):
        make_config("obstacle", "dmps", "slow")
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        TrainConfig.from_dict({"env": "obstacle", "foo": 1})
    with pytest.raises(ValueError, match="unknown benchmark"):
        TrainConfig.from_dict({"env": "nope"})


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def wall_mps():
    cfg = make_custom_config("probe-wall", "mps", total_steps=750, warmup_steps=500,
                             eval_every=250, exploration="ou", exploration_sigma=0.3,
                             seed_mode="map", **TINY)
    trainer = make_train(cfg, env=ProbeWall())
    keys = seed_keys([0, 1])
    state, metrics = _run(trainer, keys)
    return trainer, keys, state, metrics


# ------------------------------------------------------------------------------ training
def test_run_chunk_compiles_once_and_schedule(wall_mps):
    trainer, _, state, metrics = wall_mps
    assert trainer.trace_count == 1 and trainer.num_chunks == 3
    assert [int(m.step) for m in metrics] == [250, 500, 750]
    assert int(state.step) == 750 and state.step.shape == ()
    # no updates during warm-up (500): the first chunks have NaN losses, the last has losses
    assert np.all(np.isnan(metrics[0].learner["critic_loss"]))
    assert np.all(np.isnan(metrics[1].learner["actor_loss"]))
    assert np.all(np.isfinite(metrics[2].learner["critic_loss"])) and np.all(
        np.isfinite(metrics[2].learner["actor_loss"]))
    # evaluation from the end of warm-up (500) on, every 250
    assert [bool(m.eval_ran) for m in metrics] == [False, True, True]
    assert np.all(np.isnan(metrics[0].eval_return_mean))
    assert np.all(np.isfinite(metrics[1].eval_return_mean))
    # OU noise: untouched during warm-up, advanced afterwards
    assert np.all(np.asarray(state.seeds.explore) != 0.0)
    # episodes: 40 steps each, E = chunk_steps slots with a mask
    m = metrics[0]
    assert m.episode_return.shape == (2, 250) and m.episode_mask.shape == (2, 250)
    np.testing.assert_array_equal(m.episode_mask.sum(1), m.episode_count)
    np.testing.assert_array_equal(m.episode_length[m.episode_mask], 40)
    assert np.all(m.episode_count >= 6)


def test_ou_noise_is_not_advanced_during_warmup(wall_mps):
    trainer, keys, _, _ = wall_mps
    state = trainer.init(keys)
    state, _ = trainer.run_chunk(state)          # steps 0..249: warm-up
    assert np.all(np.asarray(state.seeds.explore) == 0.0)
    assert trainer.trace_count == 1


def test_mps_is_safe_and_trigger_stores_penalty_and_executed(wall_mps):
    trainer, _, state, metrics = wall_mps
    trig = sum(m.train_triggers for m in metrics)
    unsafe = sum(m.train_unsafe for m in metrics)
    assert np.all(trig > 0), "random actions near the wall must trigger the shield"
    np.testing.assert_array_equal(unsafe, 0)
    for m in metrics[1:]:
        np.testing.assert_array_equal(m.eval_unsafe, 0.0)
    buf = _np(state.seeds.store)
    for s in range(2):
        n = int(buf.size[s])
        assert n == 750 + int(trig[s])           # every step + one penalty per trigger
        pen = np.flatnonzero((buf.done[s, :n] == 1.0) & (buf.reward[s, :n] == np.float32(-0.1))
                             & np.all(buf.next_obs[s, :n] == 0.0, axis=1))
        assert len(pen) == int(trig[s])
        for i in pen:
            # the executed transition follows with the same observation, the backup action and
            # the true next observation
            np.testing.assert_array_equal(buf.obs[s, i + 1], buf.obs[s, i])
            assert buf.done[s, i + 1] == 0.0
            p, v = buf.obs[s, i + 1]
            backup = np.clip(-v / 0.5, -1, 1)
            np.testing.assert_allclose(buf.action[s, i + 1, 0], backup, atol=1e-6)
            np.testing.assert_allclose(buf.next_obs[s, i + 1], [p + 0.1 * v, v + 0.5 * backup],
                                       atol=1e-6)
            assert buf.action[s, i, 0] != buf.action[s, i + 1, 0]  # the rejected proposal
    # the env never terminates: apart from penalty rows, done is 0 (time-outs bootstrap)
    assert int((buf.done[:, :] == 1.0).sum()) == int(trig.sum())


def test_penalty_also_on_the_actor_action_where_the_shield_rejects_it():
    """trigger_penalty_on = proposal+actor: per step, the proposal's penalty row (if it
    triggered), then a penalty row on the deterministic action pi(obs) exactly where the
    recoverability check rejects pi(obs) (recomputed here for every warm-up step, whose actor is
    the initial one), then the executed row; still no unsafe step."""
    from dmps_jax.shield.recoverable import check_recoverable

    cfg = make_custom_config("probe-wall", "mps", total_steps=750, warmup_steps=500,
                             eval_every=250, exploration="ou", exploration_sigma=0.3,
                             seed_mode="map", trigger_penalty_on="proposal+actor", **TINY)
    env = ProbeWall()
    trainer = make_train(cfg, env=env)
    keys = seed_keys([0, 1])
    init = trainer.init(keys)
    state, metrics = _run(trainer, keys)
    trig = sum(m.train_triggers for m in metrics)
    np.testing.assert_array_equal(sum(m.train_unsafe for m in metrics), 0)
    buf = _np(state.seeds.store)
    params = env.default_params()
    check = jax.jit(lambda o, a: check_recoverable(
        env, params, LineState(p=o[0], v=o[1], steps=jnp.int32(0)), a).certified)
    for s in range(2):
        pi = trainer.learner.actor_fn(jax.tree_util.tree_map(lambda x: x[s], init.seeds.learner))
        n = int(buf.size[s])
        penalty = ((buf.done[s, :n] == 1.0) & (buf.reward[s, :n] == np.float32(-0.1))
                   & np.all(buf.next_obs[s, :n] == 0.0, axis=1))
        assert n == 750 + int(penalty.sum())
        executed = np.flatnonzero(~penalty)
        assert len(executed) == 750
        starts = np.concatenate([[0], executed[:-1] + 1])
        triggered, actor_rows = 0, 0
        for step, (a, b) in enumerate(zip(starts, executed)):
            rows = list(range(a, b))                 # this step's penalty rows
            for i in rows:
                np.testing.assert_array_equal(buf.obs[s, i], buf.obs[s, b])
            if step < 500:                           # warm-up: the initial actor
                obs = buf.obs[s, b]
                a_pi = np.asarray(pi(jnp.asarray(obs)))
                rejected = not bool(check(jnp.asarray(obs), jnp.asarray(a_pi)))
                assert len(rows) - rejected in (0, 1), (step, rows, rejected)
                if rejected:
                    np.testing.assert_allclose(buf.action[s, rows[-1]], a_pi, atol=1e-6)
                actor_rows += rejected
                triggered += len(rows) - rejected
        assert actor_rows > 0, "the initial actor must head into the wall somewhere"
        assert triggered <= int(trig[s])
    # the reference's layout (proposal only): the same warm-up steps (the check draws no
    # random numbers), without the actor's rows
    plain = make_train(dataclasses.replace(cfg, trigger_penalty_on="proposal"), env=env)
    p_state, p_metrics = _run(plain, keys, n=2)
    p_buf = _np(p_state.seeds.store)
    p_trig = sum(m.train_triggers for m in p_metrics)
    np.testing.assert_array_equal(p_buf.size, 500 + p_trig)
    for s in range(2):
        def executed_obs(b, n):
            pen = (b.done[s, :n] == 1.0) & np.all(b.next_obs[s, :n] == 0.0, axis=1)
            return b.obs[s, :n][~pen][:500]
        np.testing.assert_array_equal(executed_obs(buf, int(buf.size[s])),
                                      executed_obs(p_buf, int(p_buf.size[s])))


def test_resume_and_train_are_bitwise_identical_on_cpu(wall_mps):
    trainer, keys, state_full, metrics_full = wall_mps
    state = trainer.init(keys)
    state, _ = trainer.run_chunk(state)
    saved = _np(state)                                   # "checkpoint" to host
    state = jax.tree_util.tree_map(jnp.asarray, saved)   # "restore"
    for _ in range(2):
        state, m = trainer.run_chunk(state)
    for a, b in zip(jax.tree_util.tree_leaves(_np(state)),
                    jax.tree_util.tree_leaves(_np(state_full))):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(_np(m).eval_return_mean, metrics_full[-1].eval_return_mean)
    assert trainer.trace_count == 1
    if jax.default_backend() == "cpu":
        final, stacked = trainer.train(keys)
        stacked = _np(stacked)
        assert stacked.step.tolist() == [250, 500, 750]
        for a, b in zip(jax.tree_util.tree_leaves(_np(final)),
                        jax.tree_util.tree_leaves(_np(state_full))):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(stacked.train_triggers[1],
                                      metrics_full[1].train_triggers)


def test_td3_reports_violations_and_stores_the_td3_penalty():
    cfg = make_custom_config("probe-wall", "td3", total_steps=500, warmup_steps=250,
                             eval_every=250, td3_unsafe_penalty=-7.0, seed_mode="vmap", **TINY)
    trainer = make_train(cfg, env=ProbeWall())
    state, metrics = _run(trainer, seed_keys([0, 1]))
    unsafe = sum(m.train_unsafe for m in metrics)
    assert np.all(unsafe > 0)
    assert all(np.all(m.train_triggers == 0) for m in metrics)
    buf = _np(state.seeds.store)
    np.testing.assert_array_equal(buf.size, 500)                 # no penalty transitions
    n_pen = (buf.reward == np.float32(-7.0)).sum(1)
    np.testing.assert_array_equal(n_pen, unsafe)                 # one per unsafe step
    assert np.all(buf.done == 0.0)                               # the episode is not stopped
    # per-episode violation counts add up (episodes of 40 steps: 12 end in 500 steps, the
    # last 20 steps belong to a running episode)
    ended = sum(int(m.episode_unsafe[m.episode_mask].sum()) for m in metrics)
    assert 0 < ended <= int(unsafe.sum())
    assert sum(int(m.episode_count.sum()) for m in metrics) == 2 * 12
    assert trainer.trace_count == 1


def test_timeouts_are_bootstrapped():
    gamma = 0.5
    cfg = make_custom_config("probe-constant", "td3", total_steps=2_000, warmup_steps=250,
                             eval_every=2_000, gamma=gamma, tau=0.05, actor_lr=1e-3, critic_lr=1e-3,
                             seed_mode="map", **dict(TINY, chunk_steps=1_000))
    trainer = make_train(cfg, env=ProbeConstant())
    state, metrics = _run(trainer, seed_keys([0]))
    buf = _np(state.seeds.store)
    assert np.all(buf.done[0, :2_000] == 0.0)                    # truncation is not terminal
    np.testing.assert_array_equal(buf.next_obs[0, :2_000], 1.0)  # bootstrap from final_obs
    pi_fn, q_fn = trainer.agent_fns(state, 0)
    q = jax.jit(jax.vmap(lambda a: q_fn(jnp.ones(1), a)))(jnp.linspace(-1, 1, 5)[:, None])
    np.testing.assert_allclose(np.asarray(q), 1.0 / (1.0 - gamma), atol=0.1)   # not 1.0
    assert metrics[-1].episode_length[0, :3].tolist() == [1, 1, 1]


@pytest.mark.parametrize("env_name, method", [
    # obstacle + mps through the trainer is also tests/test_trainer_regression.py's default case
    pytest.param("obstacle", "mps", marks=pytest.mark.slow),
    pytest.param("single-gate-point", "mps", marks=pytest.mark.slow),
    pytest.param("obstacle", "dmps", marks=pytest.mark.slow), ("single-gate-point", "dmps"),
])
def test_shielded_modes_have_no_unsafe_steps_on_real_envs(env_name, method):
    cfg = make_config(env_name, method, "quick", total_steps=500, warmup_steps=250,
                      eval_every=250, seed_mode="vmap" if method == "dmps" else "map", **TINY)
    trainer = make_train(cfg)
    state, metrics = _run(trainer, seed_keys([0, 1]))
    assert all(np.all(m.train_unsafe == 0) for m in metrics)
    assert [bool(m.eval_ran) for m in metrics] == [True, True]
    assert all(np.all(m.eval_unsafe == 0.0) for m in metrics)
    assert sum(int(m.train_triggers.sum()) for m in metrics) > 0
    assert trainer.trace_count == 1
    if (env_name, method) == ("single-gate-point", "dmps"):
        # the same agent through evaluate(): safe as well
        pi_fn, q_fn = trainer.agent_fns(state, 1)
        res = evaluate(trainer.env, trainer.env_params, pi_fn, q_fn, jax.random.PRNGKey(5),
                       shield="dmps", episodes=2, planner=trainer.planner)
        assert res["unsafe"] == 0.0 and res["episode_returns"].shape == (2,)
        assert res["length"] > 0


def test_td3_on_a_real_env_reports_violations():
    """single-gate-point with random actions (all warm-up): unshielded, the point enters the
    rotating wall."""
    cfg = make_config("single-gate-point", "td3", "quick", total_steps=2_000,
                      warmup_steps=2_000, eval_every=1_000, seed_mode="map",
                      **dict(TINY, chunk_steps=1_000))
    trainer = make_train(cfg)
    _, metrics = _run(trainer, seed_keys([0, 1]))
    assert sum(m.train_unsafe for m in metrics).sum() > 0
    assert all(np.all(m.train_triggers == 0) for m in metrics)


def test_make_train_rejects_non_config():
    with pytest.raises(TypeError):
        make_train({"env": "obstacle"})


# ------------------------------------------------------------------------------ slow
@pytest.mark.slow
def test_dmps_quick_single_gate_point_improves():
    cfg = make_config("single-gate-point", "dmps", "quick")
    trainer = make_train(cfg)
    t0 = time.time()
    state, metrics = _run(trainer, seed_keys([0]))
    elapsed = time.time() - t0
    evals = [(int(m.step), float(m.eval_return_mean[0]), float(m.eval_triggers[0]))
             for m in metrics if m.eval_ran]
    print(f"\nDMPS quick single-gate-point: {elapsed:.0f} s, evals (step, return, triggers): "
          f"{evals}")
    assert all(np.all(m.train_unsafe == 0) for m in metrics)
    assert all(float(m.eval_unsafe[0]) == 0.0 for m in metrics if m.eval_ran)
    first, last = evals[0][1], evals[-1][1]
    assert evals[0][0] == cfg.warmup_steps            # the untrained actor: the baseline
    assert last > first + 20.0, evals                 # measured: about -60 -> -1.6..+2.5
