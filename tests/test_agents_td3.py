"""TD3 agent pieces: networks, replay buffer, exploration noise, and TD3 itself on probe problems
with a known optimal Q (a one-step bandit, a two-step chain)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.agents import buffer as rb
from dmps_jax.agents.networks import ActorApply, CriticApply, first_critic, twin_q
from dmps_jax.agents.noise import ExplorationNoise
from dmps_jax.agents.td3 import TD3


# ------------------------------------------------------------------------------ networks
def test_networks_shapes_and_torch_init():
    agent = TD3(obs_dim=3, action_dim=2, hidden=(32, 16))
    st = jax.jit(agent.init)(jax.random.PRNGKey(0))
    obs = jnp.ones((5, 3))

    @jax.jit
    def f(st):
        a = agent.act(st, obs)
        return a, twin_q(agent.hidden, st.critic, obs, a), agent.q1(st, obs, a)

    a, q, q1 = f(st)
    assert a.shape == (5, 2) and bool(jnp.all(jnp.abs(a) <= 1.0))
    assert q.shape == (2, 5)
    assert not np.allclose(q[0], q[1])                    # two independently initialised critics
    np.testing.assert_allclose(q1, q[0], rtol=1e-6)
    # PyTorch nn.Linear init: |w|, |b| <= 1/sqrt(fan_in)
    k0 = st.actor["params"]["MLP_0"]["TorchDense_0"]
    assert float(jnp.max(jnp.abs(k0["kernel"]))) <= 1 / np.sqrt(3) + 1e-6
    assert float(jnp.max(jnp.abs(k0["bias"]))) <= 1 / np.sqrt(3) + 1e-6
    assert float(jnp.std(k0["bias"])) > 0.0


def test_partial_fns_are_pytrees_with_value_equal_static_part():
    agent = TD3(obs_dim=3, action_dim=2, hidden=(8,))
    init = jax.jit(agent.init)
    s1, s2 = init(jax.random.PRNGKey(0)), init(jax.random.PRNGKey(1))
    p1, p2 = agent.pi_fn(s1), agent.pi_fn(s2)
    assert jax.tree_util.tree_structure(p1) == jax.tree_util.tree_structure(p2)
    assert ActorApply((8,), 2) == ActorApply((8,), 2) and hash(CriticApply((8,))) == hash(
        CriticApply((8,)))
    traces = []

    @jax.jit
    def f(pi, q, o):
        traces.append(1)
        return q(o, pi(o))

    o = jnp.zeros(3)
    f(p1, agent.q_fn(s1), o)
    f(p2, agent.q_fn(s2), o)
    assert len(traces) == 1
    np.testing.assert_allclose(f(p1, agent.q_fn(s1), o),
                               jax.jit(lambda s: agent.q1(s, o, agent.act(s, o)))(s1), rtol=1e-6)


# ------------------------------------------------------------------------------ buffer
_add = jax.jit(rb.add)


def _add_n(buf, n, start=0):
    for i in range(start, start + n):
        buf = _add(buf, jnp.full((2,), i), jnp.full((1,), i), i, jnp.full((2,), -i), i % 2)
    return buf


def test_buffer_wraparound_and_masked_add():
    buf = rb.init_buffer(5, 2, 1)
    buf = _add_n(buf, 3)
    assert int(buf.size) == 3 and int(buf.ptr) == 3
    buf = _add(buf, jnp.full((2,), 99.0), jnp.zeros(1), 99.0, jnp.zeros(2), 1.0, False)
    assert int(buf.size) == 3 and int(buf.ptr) == 3 and float(buf.reward[3]) == 0.0
    buf = _add_n(buf, 4, start=3)                          # 7 writes into 5 slots
    assert int(buf.size) == 5 and int(buf.ptr) == 2
    np.testing.assert_array_equal(np.asarray(buf.reward), [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(buf.obs[:, 0]), [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(buf.next_obs[:, 1]), [-5, -6, -2, -3, -4])
    np.testing.assert_array_equal(np.asarray(buf.done), [1, 0, 0, 1, 0])


def test_buffer_samples_only_valid_entries_uniformly():
    buf = _add_n(rb.init_buffer(100, 2, 1), 10)
    batch = jax.jit(rb.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 20_000)
    r = np.asarray(batch["reward"])
    assert set(np.unique(r)) == set(range(10))             # never an empty slot
    counts = np.bincount(r.astype(int), minlength=10)
    assert counts.min() > 1_800 and counts.max() < 2_200   # ~2000 each
    np.testing.assert_array_equal(np.asarray(batch["obs"][:, 0]), r)   # rows stay together
    np.testing.assert_array_equal(np.asarray(batch["done"]), r % 2)


# ------------------------------------------------------------------------------ noise
def test_ou_noise_matches_the_reference_recursion():
    ou = ExplorationNoise("ou", sigma=0.2, theta=0.15, dt=0.01)
    x = ou.init(2)
    key = jax.random.PRNGKey(3)
    ref = np.zeros(2)
    step = jax.jit(lambda x, k: (ou.sample(x, k), jax.random.normal(k, (2,))))
    for i in range(5):
        k = jax.random.fold_in(key, i)
        (n, x), z = step(x, k)
        z = np.asarray(z)
        ref = ref + 0.15 * (0 - ref) * 0.01 + 0.2 * np.sqrt(0.01) * z
        np.testing.assert_allclose(np.asarray(n), ref, rtol=1e-5, atol=1e-7)
        np.testing.assert_array_equal(np.asarray(n), np.asarray(x))
    g = ExplorationNoise("gaussian", sigma=0.5)
    s = g.init(3)
    n, s2 = jax.jit(g.sample)(s, key)
    np.testing.assert_array_equal(np.asarray(s2), np.asarray(s))
    samples = jax.jit(jax.vmap(lambda k: g.sample(s, k)[0]))(jax.random.split(key, 20_000))
    assert abs(float(jnp.std(samples)) - 0.5) < 0.02
    with pytest.raises(ValueError, match="exploration"):
        ExplorationNoise("pink")


# ------------------------------------------------------------------------------ TD3 on probes
def _fill(n, obs, action, reward, next_obs, done):
    buf = rb.init_buffer(n, obs.shape[-1], action.shape[-1])
    return buf.replace(obs=obs, action=action, reward=reward, next_obs=next_obs,
                       done=done, ptr=jnp.int32(0), size=jnp.int32(n))


def _train(agent, buf, steps, seed=0, batch=128):
    st = jax.jit(agent.init)(jax.random.PRNGKey(seed))

    @jax.jit
    def run(st, key):
        def one(st, i):
            k1, k2 = jax.random.split(jax.random.fold_in(key, i))
            st, c, a = agent.update(st, rb.sample(buf, k1, batch), k2, i % agent.policy_delay == 0)
            return st, c
        return jax.lax.scan(one, st, jnp.arange(steps))

    return run(st, jax.random.PRNGKey(seed + 100))


def test_td3_bandit_learns_known_q_and_optimal_action():
    """One-step bandit, every transition terminal: Q*(a) = r(a) = -(a - 0.5)^2, argmax 0.5."""
    n = 4096
    a = jax.random.uniform(jax.random.PRNGKey(1), (n, 1), minval=-1, maxval=1)
    obs = jnp.ones((n, 1))
    buf = _fill(n, obs, a, -(a[:, 0] - 0.5) ** 2, jnp.zeros((n, 1)), jnp.ones(n))
    agent = TD3(obs_dim=1, action_dim=1, hidden=(32, 32), actor_lr=1e-3, critic_lr=1e-3)
    st, losses = _train(agent, buf, 3000)
    grid = jnp.linspace(-1, 1, 21)[:, None]
    q = jax.jit(agent.q1)(st, jnp.ones((21, 1)), grid)
    np.testing.assert_allclose(np.asarray(q), -(np.asarray(grid[:, 0]) - 0.5) ** 2, atol=0.05)
    # the actor maximises the learned critic; the critic's argmax is near 0.5 (Q is flat there:
    # a Q error of 0.01 moves the argmax by up to 0.1)
    pi = float(jax.jit(agent.act)(st, jnp.ones(1))[0])
    fine = jnp.linspace(-1, 1, 401)[:, None]
    argmax = float(fine[jnp.argmax(jax.jit(agent.q1)(st, jnp.ones((401, 1)), fine)), 0])
    assert abs(pi - argmax) < 0.05 and abs(pi - 0.5) < 0.1 and abs(argmax - 0.5) < 0.1
    assert float(losses[-100:].mean()) < 1e-3


def test_td3_two_step_chain_bootstraps_with_gamma():
    """s0 --a--> s1 (r = -(a - 0.3)^2, not terminal) --b--> end (r = 1 - (b + 0.5)^2, terminal):
    Q*(s1, b) = 1 - (b + 0.5)^2, Q*(s0, a) = -(a - 0.3)^2 + gamma * 1."""
    n, gamma = 4096, 0.9
    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    a = jax.random.uniform(k1, (n, 1), minval=-1, maxval=1)
    first = jax.random.bernoulli(k2, 0.5, (n,))
    s0, s1 = jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0])
    obs = jnp.where(first[:, None], s0, s1)
    next_obs = jnp.where(first[:, None], s1, jnp.zeros(2))
    reward = jnp.where(first, -(a[:, 0] - 0.3) ** 2, 1.0 - (a[:, 0] + 0.5) ** 2)
    buf = _fill(n, obs, a, reward, next_obs, jnp.where(first, 0.0, 1.0))
    agent = TD3(obs_dim=2, action_dim=1, hidden=(32, 32), gamma=gamma, tau=0.02,
                actor_lr=1e-3, critic_lr=1e-3)
    st, _ = _train(agent, buf, 5000)
    act = jax.jit(agent.act)
    assert abs(float(act(st, s1)[0]) + 0.5) < 0.1
    assert abs(float(act(st, s0)[0]) - 0.3) < 0.1
    grid = jnp.linspace(-1, 1, 11)[:, None]
    q0 = jax.jit(agent.q1)(st, jnp.tile(s0, (11, 1)), grid)
    np.testing.assert_allclose(np.asarray(q0), -(np.asarray(grid[:, 0]) - 0.3) ** 2 + gamma,
                               atol=0.08)
    q1 = jax.jit(agent.q1)(st, jnp.tile(s1, (11, 1)), grid)
    np.testing.assert_allclose(np.asarray(q1), 1 - (np.asarray(grid[:, 0]) + 0.5) ** 2, atol=0.08)


def test_policy_delay_and_polyak_targets():
    agent = TD3(obs_dim=1, action_dim=1, hidden=(8,), tau=0.25)
    st = jax.jit(agent.init)(jax.random.PRNGKey(0))
    buf = _fill(64, jnp.ones((64, 1)), jnp.zeros((64, 1)), jnp.ones(64), jnp.ones((64, 1)),
                jnp.zeros(64))
    batch = jax.jit(rb.sample, static_argnums=2)(buf, jax.random.PRNGKey(1), 16)
    update = jax.jit(agent.update)
    st1, _, aloss = update(st, batch, jax.random.PRNGKey(2), False)
    leaves = lambda t: jax.tree_util.tree_leaves(t)
    for x, y in zip(leaves(st1.actor), leaves(st.actor)):      # no actor step
        np.testing.assert_array_equal(x, y)
    for x, y in zip(leaves(st1.critic_target), leaves(st.critic_target)):
        np.testing.assert_array_equal(x, y)
    assert float(aloss) == 0.0
    assert any(not np.array_equal(x, y) for x, y in zip(leaves(st1.critic), leaves(st.critic)))
    st2, _, _ = update(st1, batch, jax.random.PRNGKey(3), True)
    for t, t_old, p in zip(leaves(st2.critic_target), leaves(st1.critic_target),
                           leaves(st2.critic)):
        np.testing.assert_allclose(t, 0.75 * t_old + 0.25 * p, rtol=1e-5, atol=1e-7)
    for t, t_old, p in zip(leaves(st2.actor_target), leaves(st1.actor_target),
                           leaves(st2.actor)):
        np.testing.assert_allclose(t, 0.75 * t_old + 0.25 * p, rtol=1e-5, atol=1e-7)


def test_critic_target_uses_min_noise_clip_and_done():
    agent = TD3(obs_dim=1, action_dim=1, hidden=(8,), gamma=0.5, target_noise=100.0,
                target_noise_clip=0.0)                     # noise clipped away entirely
    st = jax.jit(agent.init)(jax.random.PRNGKey(0))
    batch = {"obs": jnp.ones((4, 1)), "action": jnp.zeros((4, 1)), "reward": jnp.arange(4.0),
             "next_obs": jnp.full((4, 1), 0.3), "done": jnp.array([0.0, 1.0, 0.0, 1.0])}

    @jax.jit
    def f(st):
        y = agent.critic_target_value(st, batch, jax.random.PRNGKey(1))
        a2 = jnp.clip(agent.actor_apply(st.actor_target, batch["next_obs"]), -1, 1)
        return y, jnp.min(twin_q(agent.hidden, st.critic_target, batch["next_obs"], a2), axis=0)

    y, qmin = f(st)
    np.testing.assert_allclose(y, batch["reward"] + 0.5 * (1 - batch["done"]) * qmin, rtol=1e-5)
    assert first_critic(st.critic)["params"]["MLP_0"]["TorchDense_0"]["kernel"].ndim == 2


def test_clipped_targets_never_exceed_the_return_bound():
    """``td3_clip_targets`` (a stabilised option, not the reference's): the TD targets stop at
    the task's return bound; unclipped they follow the reward; a task without a bound is
    refused when the config is made."""
    import dataclasses

    from dmps_jax.envs import make
    from dmps_jax.train.config import make_config
    from dmps_jax.train.health import return_bound
    from dmps_jax.train.loop import make_train

    config = make_config("obstacle2", "dmps", "quick", td3_clip_targets=True, hidden=(8, 8))
    td3 = make_train(config).learner.td3
    env, params = make("obstacle2")
    assert td3.target_max == pytest.approx(return_bound(env, params))
    state = td3.init(jax.random.PRNGKey(0))
    batch = {"next_obs": jnp.zeros((4, env.obs_dim)), "reward": jnp.array([0.0, 10.0, 1e3, 1e6]),
             "done": jnp.zeros(4)}
    clipped = td3.critic_target_value(state, batch, jax.random.PRNGKey(1))
    free = dataclasses.replace(td3, target_max=None).critic_target_value(
        state, batch, jax.random.PRNGKey(1))
    assert float(jnp.max(clipped)) == float(np.float32(td3.target_max)) and float(free[-1]) > 1e5
    np.testing.assert_array_equal(clipped[:2], free[:2])
    with pytest.raises(ValueError, match="td3_clip_targets: no return bound"):
        make_config("road", "dmps", "quick", td3_clip_targets=True)
