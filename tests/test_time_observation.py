"""`dmps_jax.envs.time_observation` and ``TrainConfig.time_observation``: the elapsed time as
one more observation component, everything the shields use unchanged."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs.registry import make
from dmps_jax.envs.time_observation import with_time_observation


@pytest.mark.parametrize("name", ["obstacle2", "double-gates+-point", "dynamic-obstacles-car",
                                  "mount-car"])
def test_the_last_component_is_the_elapsed_time(name):
    env, params = make(name)
    timed = with_time_observation(env)
    assert isinstance(timed, type(env)) and timed.obs_dim == env.obs_dim + 1
    assert timed == with_time_observation(env) and hash(timed) == hash(with_time_observation(env))
    assert with_time_observation(timed) is timed
    _, state = timed.reset(jax.random.PRNGKey(3), params)
    space = timed.observation_space(params)
    step = jax.jit(timed.dynamics)
    a = jnp.zeros(env.action_dim)
    for k in range(4):
        obs = np.asarray(timed.observation(state, params))
        assert obs.shape == (env.obs_dim + 1,) and obs.dtype == np.float32
        np.testing.assert_array_equal(obs[:-1], np.asarray(env.observation(state, params)))
        assert obs[-1] == np.float32(2 * k / int(params.max_steps) - 1)
        assert np.all(space.low <= obs) and np.all(obs <= space.high)
        # the shields' predicates are the base env's
        assert bool(timed.is_safe(state, params)) == bool(env.is_safe(state, params))
        state = step(state, a, params)
    assert (space.low[-1], space.high[-1]) == (-1.0, 1.0)
    late = state.replace(steps=jnp.int32(10 * int(params.max_steps)))
    assert float(timed.observation(late, params)[-1]) == 1.0       # clipped past the limit


def test_a_run_observes_time_and_stays_safe(tmp_path):
    """A DMPS run with ``time_observation``: the learner sees obs_dim + 1 components, the
    replay buffer holds the elapsed time of each stored step, and the shield lets no unsafe
    step through; an env without a time limit is refused by name."""
    from dmps_jax.envs.system import make_system
    from dmps_jax.train import results as R
    from dmps_jax.train import runner
    from dmps_jax.train.config import make_config
    from dmps_jax.train.registry import env_with_options, make_env

    config = make_config("single-gate-point", "dmps", "quick", time_observation=True,
                         total_steps=1000, warmup_steps=250, update_every=250, chunk_steps=250,
                         eval_every=500, eval_episodes=1, hidden=(8, 8), batch_size=16,
                         buffer_size=1000, planner_candidates=8, planner_iters=1)
    env, _ = make_env(config)
    assert env.obs_dim == make("single-gate-point")[0].obs_dim + 1
    r = runner.run(config, 1, out=tmp_path, progress=False)
    assert r.trainer.env == env
    stored = np.asarray(r.state.seeds.store.obs[0])[:1000]
    t = stored[:, -1]
    assert stored.shape[1] == env.obs_dim and np.all((-1 <= t) & (t <= 1))
    assert t[0] == -1.0 and len(np.unique(t)) > 100           # a new value every step
    assert all(row["unsafe"] == 0 for row in R.read_jsonl(r.run_dir / R.TRAIN_FILE))
    system = make_system(dynamics=lambda s, a, p: s + a, is_safe=lambda s, p: jnp.bool_(True),
                         stable=lambda s, p: jnp.bool_(True), backup=lambda s, p: -s,
                         action_dim=1)
    with pytest.raises(ValueError, match="time_observation: System has no episode time limit"):
        env_with_options(config, system)
