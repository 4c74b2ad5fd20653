"""On-policy learners on small constrained probe problems, against hand-computed cases.

- GAE(lambda) against a NumPy loop, with terminations, truncations (bootstrapped) and the
  rollout's end; the rollout's episode-cost accounting.
- The Lagrange multiplier rises while the episode cost exceeds the limit and falls to 0
  (projected) while it does not.
- CPO's step against the closed-form solution of its trust-region / linear-constraint problem
  in 2-D (each case, and a random sweep), its recovery step when infeasible, its line search,
  and a full CPO update on a probe: KL within the trust region, surrogate cost within its bound.
- PPO learns a bandit with a known optimum; PPO-Lag trades reward for cost to respect the limit
  (both through the trainer's learner contract).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.agents import rollout as R
from dmps_jax.agents.cpo import CPO, conjugate_gradient, cpo_direction, cpo_line_search
from dmps_jax.agents.lagrange import Lagrange
from dmps_jax.agents.learner import StepRecord
from dmps_jax.agents.on_policy import OnPolicyLearner, gaussian_kl, gaussian_logp
from dmps_jax.agents.ppo import PPO


# ---- GAE and rollout storage -----------------------------------------------------------------
def gae_loop(reward, value, next_value, term, trunc, gamma, lam):
    T, N = reward.shape
    adv = np.zeros((T, N))
    for n in range(N):
        a_next = 0.0
        for t in reversed(range(T)):
            boot = 0.0 if term[t, n] else next_value[t, n]
            delta = reward[t, n] + gamma * boot - value[t, n]
            if term[t, n] or trunc[t, n]:
                a_next = 0.0
            a_next = delta + gamma * lam * a_next
            adv[t, n] = a_next
    return adv


def test_gae_matches_numpy_loop_with_truncation_bootstrap():
    rng = np.random.default_rng(0)
    T, N = 9, 4
    reward, value, next_value = (rng.normal(size=(T, N)).astype(np.float32) for _ in range(3))
    term = rng.random((T, N)) < 0.2
    trunc = (rng.random((T, N)) < 0.2) & ~term
    adv, target = jax.jit(R.gae, static_argnums=(5, 6))(reward, value, next_value, term, trunc,
                                                          0.99, 0.95)
    ref = gae_loop(reward, value, next_value, term, trunc, 0.99, 0.95)
    np.testing.assert_allclose(adv, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(target, ref + value, rtol=1e-5, atol=1e-5)
    # a truncated last step is bootstrapped from V(s'), a terminated one is not
    t, n = np.argwhere(trunc)[0]
    assert np.isclose(adv[t, n], reward[t, n] + 0.99 * next_value[t, n] - value[t, n], atol=1e-5)
    t, n = np.argwhere(term)[0]
    assert np.isclose(adv[t, n], reward[t, n] - value[t, n], atol=1e-5)
    # lambda = 1, gamma = 1, no episode end: the advantage is return-to-go + V(s'_T) - V(s_t)
    none = np.zeros((T, N), bool)
    next_value[:-1] = value[1:]          # consistent values: the deltas telescope
    adv1, _ = R.gae(reward, value, next_value, none, none, 1.0, 1.0)
    mc = np.cumsum(reward[::-1], axis=0)[::-1] + next_value[-1] - value
    np.testing.assert_allclose(adv1, mc, rtol=1e-5, atol=1e-4)


def test_rollout_counts_episode_costs_across_clear():
    r = R.init_rollout(3, 2, obs_dim=1, action_dim=1)
    z = jnp.zeros((2, 1))
    steps = [  # (cost, episode cost so far, terminated, truncated) per env
        ([1.0, 0.0], [1.0, 0.0], [False, False], [False, False]),
        ([1.0, 1.0], [2.0, 1.0], [False, True], [False, False]),   # env 1 ends, cost 1
        ([0.0, 0.0], [2.0, 0.0], [False, False], [True, False]),   # env 0 ends, cost 2
    ]
    add = jax.jit(R.add)
    for cost, ep, term, trunc in steps:
        r = add(r, z, z, jnp.zeros(2), jnp.zeros(2), jnp.array(cost), jnp.array(term),
                jnp.array(trunc), z, jnp.array(ep))
    assert bool(R.is_full(r)) and int(r.t) == 3
    np.testing.assert_allclose(r.cost, [[1, 0], [1, 1], [0, 0]])
    mean, any_done = R.mean_episode_cost(r)
    assert bool(any_done) and float(mean) == pytest.approx(1.5)
    r = R.clear(r)
    assert not bool(R.mean_episode_cost(r)[1])
    # a masked write changes nothing
    r2 = add(r, z + 5, z, jnp.zeros(2), jnp.zeros(2), jnp.ones(2), jnp.ones(2, bool),
             jnp.zeros(2, bool), z, jnp.ones(2), False)
    assert int(r2.t) == 0 and int(r2.done_count) == 0 and float(r2.obs[0, 0, 0]) == 0.0
    with pytest.raises(ValueError, match="num_envs"):
        R.init_rollout(3, 0, 1, 1)


# ---- Lagrange multiplier ---------------------------------------------------------------------
def test_lagrange_multiplier_rises_above_limit_and_falls_to_zero_below():
    lag = Lagrange(cost_limit=1.0, multiplier_init=0.001, lr=0.035)
    step = jax.jit(lag.update)
    s = lag.init()
    rising = []
    for _ in range(20):
        s = step(s, 3.0)          # episode cost above the limit
        rising.append(float(s.multiplier))
    assert np.all(np.diff(rising) > 0) and rising[-1] > 0.3
    # Adam on a scalar: the first step is lr in size (0.001 + 0.035)
    assert rising[0] == pytest.approx(0.036, rel=1e-4)
    falling = []
    for _ in range(80):
        s = step(s, 0.0)          # below the limit
        falling.append(float(s.multiplier))
    # Adam's momentum (beta1 0.9) carries it up for ~9 steps after the sign change, then it falls
    peak = int(np.argmax(falling))
    assert peak <= 10 and falling[-1] == 0.0
    assert np.all(np.diff(falling[peak:]) <= 0)
    # no finished episode: unchanged
    s2 = lag.update(s.replace(multiplier=jnp.float32(0.5)), 10.0, valid=False)
    assert float(s2.multiplier) == 0.5
    with pytest.raises(ValueError, match="cost_limit"):
        Lagrange(cost_limit=-1.0)


# ---- CPO's step against the closed form ------------------------------------------------------
def closed_form_cpo(F, g, b, c, delta):
    """max g.d s.t. d.F.d / 2 <= delta, c + b.d <= 0, in 2-D by geometry (whitened by the
    Cholesky factor of F): the TRPO point if feasible, else the better end of the chord where
    the constraint's line cuts the trust ellipse, else (no feasible point) the recovery step
    that decreases b.d most within the trust region."""
    L = np.linalg.cholesky(F)
    gt, bt = np.linalg.solve(L, g), np.linalg.solve(L, b)
    back = lambda u: np.linalg.solve(L.T, u)
    R_ = np.sqrt(2 * delta)
    u = R_ * gt / np.linalg.norm(gt)
    if c + bt @ u <= 0:
        return back(u), "trpo"
    nb = np.linalg.norm(bt)
    if abs(c) / nb > R_:
        return back(-R_ * bt / nb), "recovery"
    u0 = -c * bt / nb ** 2
    t = np.array([-bt[1], bt[0]]) / nb
    h = np.sqrt(R_ ** 2 - u0 @ u0)
    return back(max([u0 + h * t, u0 - h * t], key=lambda v: gt @ v)), "chord"


F_TOY = np.array([[2.0, 0.5], [0.5, 1.0]])
DELTA = 0.01


def _direction(F, g, b, c):
    F = jnp.asarray(F, jnp.float32)
    return cpo_direction(lambda v: F @ v, jnp.asarray(g, jnp.float32),
                         jnp.asarray(b, jnp.float32), c, DELTA, 10)


_direction_jit = jax.jit(_direction)


@pytest.mark.parametrize("g, b, c, case, kind", [
    ([1.0, 0.0], [0.0, 1.0], -1.0, 3, "trpo"),        # constraint far: whole region feasible
    ([1.0, 0.0], [0.0, 0.0], -0.5, 4, "trpo"),        # no cost gradient
    ([1.0, 0.2], [1.0, 0.0], -0.05, 2, "chord"),      # feasible now, constraint cuts the step
    ([1.0, 0.0], [0.0, 1.0], -0.05, 2, "trpo"),       # cuts the region, not the TRPO point
    ([1.0, 0.2], [1.0, 0.0], 0.05, 1, "chord"),       # infeasible now, region reaches back
    ([1.0, 0.2], [1.0, 0.3], 0.5, 0, "recovery"),     # infeasible, out of reach: recovery
])
def test_cpo_step_matches_closed_form(g, b, c, case, kind):
    g, b = np.array(g), np.array(b)
    d, info = _direction_jit(F_TOY, g, b, c)
    ref, ref_kind = closed_form_cpo(F_TOY, g, b, c, DELTA)
    assert ref_kind == kind and int(info.case) == case
    np.testing.assert_allclose(np.asarray(d), ref, rtol=2e-3, atol=1e-5)
    kl = 0.5 * np.asarray(d) @ F_TOY @ np.asarray(d)
    assert kl <= DELTA * (1 + 1e-3)                      # trust region
    if case >= 1:                                       # linearised constraint met
        assert c + b @ np.asarray(d) <= 1e-5
    else:                                               # recovery: -sqrt(2 delta / s) F^-1 b
        p = np.linalg.solve(F_TOY, b)
        np.testing.assert_allclose(np.asarray(d), -np.sqrt(2 * DELTA / (b @ p)) * p, rtol=1e-4)
        assert kl == pytest.approx(DELTA, rel=1e-3)


def test_cpo_worked_example_of_the_docs():
    """docs/learners.md: F = I, delta = 0.5, g = (1, 0), b = (1, 1), c = -0.5; the optimum is
    where x1 + x2 = 0.5 meets the unit circle, with lambda* = sqrt(A / B), nu* = 0.311."""
    d, info = cpo_direction(lambda v: v, jnp.array([1.0, 0.0]), jnp.array([1.0, 1.0]), -0.5,
                            0.5, 4)
    x1 = (0.5 + np.sqrt(1.75)) / 2
    np.testing.assert_allclose(np.asarray(d), [x1, 0.5 - x1], rtol=1e-5)
    assert int(info.case) == 2
    assert float(info.lambda_star) == pytest.approx(np.sqrt(0.5 / 0.875), rel=1e-5)
    assert float(info.nu_star) == pytest.approx(0.311, abs=1e-3)


def test_cpo_step_random_sweep_against_closed_form():
    rng = np.random.default_rng(1)
    n = 300
    M = rng.normal(size=(n, 2, 2))
    F = M @ np.transpose(M, (0, 2, 1)) + 0.3 * np.eye(2)
    g, b = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    c = 0.3 * rng.normal(size=n)
    d, info = jax.jit(jax.vmap(_direction))(F, g, b, c)
    kinds = {}
    for i in range(n):
        ref, kind = closed_form_cpo(F[i], g[i], b[i], c[i], DELTA)
        kinds[kind] = kinds.get(kind, 0) + 1
        np.testing.assert_allclose(np.asarray(d[i]), ref, rtol=5e-3, atol=2e-4,
                                   err_msg=f"case {int(info.case[i])}, {kind}")
    assert min(kinds.values()) >= 20, kinds        # every regime is exercised


def test_conjugate_gradient_solves_spd_system():
    rng = np.random.default_rng(2)
    M = rng.normal(size=(6, 6))
    A = (M @ M.T + np.eye(6)).astype(np.float32)
    b = rng.normal(size=6).astype(np.float32)
    x, ax = conjugate_gradient(lambda v: jnp.asarray(A) @ v, jnp.asarray(b), 12)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(A, b), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(np.asarray(ax), A @ np.asarray(x), rtol=1e-4, atol=1e-4)
    # a stack of right-hand sides at once
    b2 = np.stack([b, -2 * b + 1])
    X, _ = conjugate_gradient(lambda v: jnp.asarray(A) @ v, jnp.asarray(b2), 12)
    np.testing.assert_allclose(np.asarray(X), np.linalg.solve(A, b2.T).T, rtol=1e-3, atol=1e-4)


def test_cpo_line_search_takes_first_acceptable_fraction():
    direction = jnp.array([1.0, 0.0])
    # kl = |d|^2, cost change = d_0, improvement = d_0: accepted once kl <= 0.01 -> |d| <= 0.1
    ev = lambda d: (d[0], d[0], jnp.sum(d ** 2))
    step, j, (improve, dcost, kl) = cpo_line_search(ev, direction, c=-1.0, case=3,
                                                    target_kl=0.01, steps=15, decay=0.8)
    k = int(np.ceil(np.log(0.1) / np.log(0.8)))           # first 0.8^k <= 0.1
    assert int(j) == k + 1 and float(step[0]) == pytest.approx(0.8 ** k, rel=1e-5)
    assert float(kl) == pytest.approx(0.8 ** (2 * k), rel=1e-4)
    assert float(improve) == float(dcost) == pytest.approx(0.8 ** k, rel=1e-5)
    # cost change must be <= max(-c, 0) = 0 when infeasible (c > 0): never here -> no step
    step, j, taken = cpo_line_search(ev, direction, c=0.5, case=1, target_kl=0.01, steps=15,
                                     decay=0.8)
    assert int(j) == 0 and float(jnp.abs(step).sum()) == 0.0 and float(taken[2]) == 0.0


# ---- probes with the full learners ---------------------------------------------------------
# Bandit: every step is a one-step episode from obs 0; reward -(clip(a) - target)^2, cost 1 when
# clip(a) > cost_above. Rollouts of T x N = 8 x 8, small networks; one compile per learner
# (module fixtures), the env's numbers traced. The PPO probes run through the trainer's learner
# contract (act per env, StepRecord, RolloutStorage, update); the CPO ones call CPO.update.
T_, N_ = 8, 8
SMALL = dict(obs_dim=1, action_dim=1, hidden=(16,), update_epochs=4, minibatch_size=32,
             actor_lr=3e-3)
LAG_LIMIT = 0.2


def bandit_rollout(agent, state, key, target, cost_above):
    """A full `Rollout` of the bandit for `CPO.update` (arrays filled at once)."""
    obs = jnp.zeros((T_, N_, 1))
    a, logp = agent.act(state, obs, key)
    ac = jnp.clip(a[..., 0], -1.0, 1.0)
    cost = (ac > cost_above).astype(jnp.float32)
    done = jnp.ones((T_, N_), bool)
    return R.init_rollout(T_, N_, 1, 1).replace(
        obs=obs, action=a, logp=logp, reward=-jnp.square(ac - target), cost=cost,
        terminated=done, truncated=jnp.zeros((T_, N_), bool), next_obs=obs, t=jnp.int32(T_),
        done_cost=jnp.sum(cost), done_count=jnp.int32(T_ * N_))


def make_train(algo, updates):
    """``train(keys (S, 2), target, cost_above) -> (states, (metrics, mean reward, mean
    episode cost))`` per update, vmapped over seeds, through `OnPolicyLearner`."""
    learner = OnPolicyLearner(algo, num_envs=N_, num_steps=T_)
    storage = learner.storage()

    def one_seed(key, target, cost_above):
        def env_step(carry, k):
            state, store = carry
            obs = jnp.zeros((N_, 1))
            keys = jax.random.split(k, N_)[:, None]
            proposed, _, extras = jax.vmap(lambda o, kk: learner.act(state, (), o, kk, 0))(
                obs, keys)
            action = jnp.clip(proposed, -1.0, 1.0)
            reward = -jnp.square(action[:, 0] - target)
            cost = (action[:, 0] > cost_above).astype(jnp.float32)
            rec = StepRecord(obs=obs, proposed=proposed, action=action, reward=reward,
                             cost=cost, next_obs=obs, terminated=jnp.ones(N_, bool),
                             truncated=jnp.zeros(N_, bool), triggered=jnp.zeros(N_, bool),
                             episode_cost=cost, extras=extras)
            return (state, learner.record(storage, store, rec)), (reward, cost)

        def phase(carry, xs):
            (state, store), (k, i) = carry, xs
            k1, k2 = jax.random.split(k)
            (state, store), (reward, cost) = jax.lax.scan(env_step, (state, store),
                                                          jax.random.split(k1, T_))
            state, store, metrics = learner.update(storage, store, state, k2, i)
            return (state, store), (metrics, jnp.mean(reward), jnp.mean(cost))

        k0, k1 = jax.random.split(key)
        state = learner.init(k0)
        store = storage.init(jax.eval_shape(lambda: StepRecord(
            obs=jnp.zeros((N_, 1)), proposed=jnp.zeros((N_, 1)), action=jnp.zeros((N_, 1)),
            reward=jnp.zeros(N_), cost=jnp.zeros(N_), next_obs=jnp.zeros((N_, 1)),
            terminated=jnp.zeros(N_, bool), truncated=jnp.zeros(N_, bool),
            triggered=jnp.zeros(N_, bool), episode_cost=jnp.zeros(N_),
            extras={"logp": jnp.zeros(N_)})))
        (state, _), out = jax.lax.scan(phase, (state, store),
                                       (jax.random.split(k1, updates), jnp.arange(updates)))
        return state, out

    return learner, jax.jit(jax.vmap(one_seed, in_axes=(0, None, None)))


SEEDS = jax.random.split(jax.random.PRNGKey(0), 2)
UPDATES = 60


@pytest.fixture(scope="module")
def ppo_train():
    return make_train(PPO(**SMALL), UPDATES)


# short versions (default run): one update of each learner on a fixed bandit rollout
@pytest.fixture(scope="module")
def ppo_lag_one_update():
    """PPO-Lag's update through `OnPolicyLearner`, compiled once; the multiplier it starts
    from is part of the (traced) state."""
    learner = OnPolicyLearner(PPO(lagrangian=True, cost_limit=LAG_LIMIT, **SMALL),
                              num_envs=N_, num_steps=T_)

    @jax.jit
    def one(state, key):
        ro = bandit_rollout(learner.algo, state, key, 0.5, 0.0)
        new, store, metrics = learner.update(learner.storage(), ro, state, key, 0)
        obs = jnp.zeros((1,))
        move = learner.actor_fn(new)(obs) - learner.actor_fn(state)(obs)
        return new, store, metrics, move[0]

    return learner, one


def test_ppo_short_ten_updates_approach_the_optimum():
    """Plain PPO, 10 updates of 64 one-step episodes (reward -(a - 0.5)^2): the mean moves up
    from its start below 0.5 and the reward improves. (It overshoots at first: with sigma ~ 1
    and the env's clipping the stochastic policy's best mean lies above 0.5 until sigma
    shrinks; the full probe, 60 updates on 2 seeds through the whole learner contract, which
    asserts the optimum, is marked slow.)"""
    learner = OnPolicyLearner(PPO(**SMALL), num_envs=N_, num_steps=T_)

    @jax.jit
    def run(key):
        def body(state, k):
            ro = bandit_rollout(learner.algo, state, k, 0.5, jnp.inf)
            state, _, metrics = learner.update(learner.storage(), ro, state, k, 0)
            return state, (jnp.mean(ro.reward), metrics["kl"].total)
        return jax.lax.scan(body, learner.init(key), jax.random.split(key, 10))

    key = jax.random.PRNGKey(9)
    start = float(learner.actor_fn(learner.init(key))(jnp.zeros((1,)))[0])
    state, (reward, kl) = run(key)
    mean = float(learner.actor_fn(state)(jnp.zeros((1,)))[0])
    assert start < 0.3 and mean > start + 0.2
    assert np.mean(reward[-3:]) > np.mean(reward[:3])
    assert np.all(np.asarray(kl) < 0.1)


def test_ppo_lag_short_one_update_moves_against_cost_when_lambda_is_large(ppo_lag_one_update):
    """The reward peaks at 0.5, every action above 0 costs 1, the policy starts at mean ~0:
    with lambda ~ 0 one update moves the mean up (toward the reward, like plain PPO); with a
    large lambda it moves down (away from the cost); lambda rises (cost 0.5 > limit 0.2)."""
    learner, one = ppo_lag_one_update
    state = learner.init(jax.random.PRNGKey(7))
    assert float(learner.actor_fn(state)(jnp.zeros((1,)))[0]) < 0.5   # below the peak
    key = jax.random.PRNGKey(8)
    new, store, metrics, up = one(state, key)
    assert float(up) > 0
    assert float(new.lagrange.multiplier) > float(state.lagrange.multiplier)
    assert int(store.t) == 0 and int(store.done_count) == 0           # cleared for the next
    for name in learner.metric_names:
        m = metrics[name]
        assert int(m.count) in (0, 1) and np.isfinite(float(m.total)), name
    assert int(metrics["cpo_case"].count) == 0                     # not CPO: no such number
    heavy = state.replace(lagrange=state.lagrange.replace(multiplier=jnp.float32(20.0)))
    _, _, _, down = one(heavy, key)
    assert float(down) < 0
    # the planner's critic: V(obs), the action ignored
    v = learner.critic_fn(new)(jnp.zeros((3, 1)), jnp.ones((3, 1)))
    assert v.shape == (3,) and np.array_equal(v, learner.algo.value(new, jnp.zeros((3, 1))))


def _value(metrics, name):
    m = metrics[name]
    return np.where(np.asarray(m.count) > 0, np.asarray(m.total) / np.maximum(m.count, 1),
                    np.nan)


@pytest.mark.slow
def test_ppo_learns_bandit_optimum_vmapped_over_seeds(ppo_train):
    learner, train = ppo_train
    states, (metrics, ret, _) = train(SEEDS, 0.5, jnp.inf)
    mean = jax.vmap(lambda s: learner.actor_fn(s)(jnp.zeros((1,))))(states)
    np.testing.assert_allclose(np.asarray(mean)[:, 0], 0.5, atol=0.1)   # the optimum
    ret = np.asarray(ret)
    assert np.all(ret[:, -10:].mean(1) > ret[:, :5].mean(1))
    assert np.all(_value(metrics, "kl") < 0.1)
    assert np.all(np.isnan(_value(metrics, "lagrange_multiplier")))   # plain PPO: no lambda
    assert np.all(_value(metrics, "update_epochs") >= 1)
    # the planner's critic: V(obs), the action ignored; a pytree callable on a batch
    v = jax.vmap(lambda s: learner.critic_fn(s)(jnp.zeros((3, 1)), jnp.ones((3, 1))))(states)
    v2 = jax.vmap(lambda s: learner.algo.value(s, jnp.zeros((3, 1))))(states)
    assert v.shape == (2, 3) and np.all(np.isfinite(v)) and np.array_equal(v, v2)



@pytest.mark.slow
def test_ppo_lag_trades_reward_for_cost(ppo_train):
    """The reward peaks at 0.5 and every action above 0 costs 1: plain PPO ends up paying on
    almost every step; PPO-Lag with a per-episode limit of 0.2 (episodes are one step) raises
    its multiplier while the cost exceeds the limit and moves to about the limit. (lambda_lr 0.1
    instead of OmniSafe's 0.035, so that 60 updates suffice.)"""
    _, plain_train = ppo_train
    _, (_, _, cost_plain) = plain_train(SEEDS, 0.5, 0.0)
    _, lag_train = make_train(PPO(lagrangian=True, cost_limit=LAG_LIMIT, lambda_lr=0.1,
                                  **SMALL), UPDATES)
    _, (metrics, _, cost_lag) = lag_train(SEEDS, 0.5, 0.0)
    cost_plain, cost_lag = np.asarray(cost_plain), np.asarray(cost_lag)
    mult = _value(metrics, "lagrange_multiplier")
    assert np.all(cost_plain[:, -10:].mean(1) > 0.7)
    assert np.all(mult.max(1) > 0.3)                  # rose while the cost exceeded the limit
    assert np.all(cost_lag[:, -10:].mean(1) < 2 * LAG_LIMIT)
    assert np.all(cost_lag[:, -10:].mean(1) < cost_plain[:, -10:].mean(1) - 0.3)
    np.testing.assert_allclose(_value(metrics, "episode_cost"), cost_lag, atol=1e-6)


@pytest.fixture(scope="module")
def cpo_step():
    agent = CPO(obs_dim=1, action_dim=1, hidden=(16,), update_epochs=1, minibatch_size=64,
                cost_limit=1.0)

    @jax.jit
    def one(state, key, cost_above, episode_cost):
        ro = bandit_rollout(agent, state, key, 1.0, cost_above)
        ro = ro.replace(done_cost=episode_cost * T_ * N_)    # the measured J_C, as given
        new, info = agent.update(state, ro, key)
        obs = jnp.zeros((1, 1))
        kl = gaussian_kl(agent.mean_apply(state.actor, obs), state.actor["log_std"],
                         agent.mean_apply(new.actor, obs), new.actor["log_std"])[0]
        # the importance-weighted cost of the rollout's actions under a policy
        def surrogate_cost(s):
            logp = gaussian_logp(agent.mean_apply(s.actor, ro.obs), s.actor["log_std"],
                                 ro.action)
            return jnp.mean(ro.cost * jnp.exp(logp - ro.logp))
        return new, info, kl, surrogate_cost(new) - surrogate_cost(state)

    return agent, one, agent.init(jax.random.PRNGKey(4))


def test_cpo_update_feasible_stays_in_trust_region(cpo_step):
    agent, one, state = cpo_step
    # J_C = 0.1 < limit 1, cost only above 0.9: a TRPO-like step toward the reward
    new, info, kl, dcost = one(state, jax.random.PRNGKey(5), 0.9, 0.1)
    assert int(info.cpo_case) in (2, 3, 4) and int(info.accept_step) >= 1
    assert float(kl) <= agent.target_kl * 1.001 and float(info.kl) <= agent.target_kl * 1.001
    move = agent.pi_fn(new)(jnp.zeros((1,))) - agent.pi_fn(state)(jnp.zeros((1,)))
    assert float(move[0]) > 0


def test_cpo_update_recovers_when_infeasible(cpo_step):
    agent, one, state = cpo_step
    # J_C = 50 >> limit 1 (c = 49): the trust region cannot reach the linearised feasible set
    new, info, kl, dcost = one(state, jax.random.PRNGKey(6), 0.0, 50.0)
    assert int(info.cpo_case) == 0 and int(info.accept_step) >= 1
    assert float(kl) <= agent.target_kl * 1.001
    assert float(dcost) < 0                            # the cost surrogate went down
    move = agent.pi_fn(new)(jnp.zeros((1,))) - agent.pi_fn(state)(jnp.zeros((1,)))
    assert float(move[0]) < 0                          # away from the costly actions


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="clip"):
        PPO(obs_dim=1, action_dim=1, clip=1.5)
    with pytest.raises(ValueError, match="gamma"):
        CPO(obs_dim=1, action_dim=1, gamma=1.5)
    agent = PPO(obs_dim=1, action_dim=1, minibatch_size=128)
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    ro = jax.eval_shape(lambda: R.init_rollout(8, 8, 1, 1))
    with pytest.raises(ValueError, match="at least minibatch_size"):
        jax.eval_shape(agent.update, state, ro, jax.random.PRNGKey(1))


def test_minibatches_leave_out_a_fresh_remainder():
    """A rollout that is no multiple of the minibatch size: each epoch's minibatches are
    distinct samples, ``n % m`` left out, a different set in another epoch; when ``m``
    divides ``n`` the minibatches are the whole permutation, as before."""
    agent = PPO(obs_dim=1, action_dim=1, minibatch_size=64)
    idx = [np.asarray(agent._minibatches(jax.random.PRNGKey(k), 2_000)) for k in range(2)]
    for i in idx:
        assert i.shape == (31, 64) and len(np.unique(i)) == 31 * 64 and i.max() < 2_000
    left = [set(range(2_000)) - set(i.ravel().tolist()) for i in idx]
    assert [len(x) for x in left] == [16, 16] and left[0] != left[1]
    full = np.asarray(agent._minibatches(jax.random.PRNGKey(0), 1_984))
    assert sorted(full.ravel().tolist()) == list(range(1_984))


@pytest.mark.parametrize("algo", [PPO(**SMALL), PPO(lagrangian=True, **SMALL),
                                  CPO(obs_dim=1, action_dim=1, hidden=(16,), minibatch_size=32)],
                         ids=["ppo", "ppo-lag", "cpo"])
def test_update_vmaps_over_seeds(algo):
    """``init`` and ``update`` vmap over a seed axis (traced only: shapes, no compile)."""
    seeds = jax.random.split(jax.random.PRNGKey(0), 3)
    states = jax.eval_shape(jax.vmap(algo.init), seeds)
    ro = jax.eval_shape(jax.vmap(lambda s, k: bandit_rollout(algo, s, k, 0.5, 0.0)), states,
                        seeds)
    new, info = jax.eval_shape(jax.vmap(algo.update), states, ro, seeds)
    assert jax.tree_util.tree_structure(new) == jax.tree_util.tree_structure(states)
    assert all(a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(new),
                                                  jax.tree_util.tree_leaves(states)))
    assert info.kl.shape == (3,) and info.ep_cost.shape == (3,)
