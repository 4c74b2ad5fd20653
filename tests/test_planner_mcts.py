"""Tests of the UCT planner `dmps_jax.shield.planners.mcts.MCTSPlanner`.

Compile time dominates (a planner embeds the env's recoverability check), so there are few jitted
functions, each built once per (env, planner) and cached:

- `rollout_fn`: B shielded rollouts of T steps with the small planner, on all 13 envs; every step
  records the planner's action, `PlanInfo` and whole `SearchTree`, and an independent
  recoverability check of the action. Most tests read these records.
- `detailed_fn`: one ``plan_detailed`` call (reference defaults on double-gates-point, and a deep
  configuration on single-gate-point) plus an independent check.

All critics share one pytree structure (`critic_apply` with a weights dict): random, garbage and
probe critics are different weights of it and reuse one compilation, which
`test_single_compilation_across_new_critic_weights` asserts with a trace counter.
"""
from __future__ import annotations

import collections
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.envs.base import tree_select
from dmps_jax.envs.dynamics import CarState, PointState
from dmps_jax.shield.planners.mcts import MCTSPlanner, SearchTree
from dmps_jax.shield.planners.types import PlanInfo
from selection import benchmarks
from dmps_jax.shield.recoverable import check_recoverable

Partial = jax.tree_util.Partial

SMALL = MCTSPlanner(branch_factor=6, num_iters=20, path_len=5)
DEFAULT = MCTSPlanner()
DEEP = MCTSPlanner(branch_factor=6, num_iters=30, path_len=8, c=2.0)   # rarely exits early
B, T = 4, 100           # rollouts per env, steps per rollout
HIDDEN = 16
TRACES: collections.Counter = collections.Counter()

FEW = settings(max_examples=4, deadline=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ------------------------------------------------------------------------------ critic family
def critic_weights(env, seed=0, scale=1.0, lin=None, bias=0.0, nan_above=2.0):
    """Weights of `critic_apply`: ``scale`` times a small random ReLU MLP, plus ``lin . a +
    bias``, plus NaN wherever ``a[0] > nan_above`` (2: never). Any values (NaN, inf, 1e30)."""
    rng = np.random.default_rng(seed)
    sizes = [env.obs_dim + env.action_dim, HIDDEN, HIDDEN, 1]
    mlp = [(jnp.asarray(rng.normal(0, 1 / np.sqrt(i), (i, o)), jnp.float32),
            jnp.asarray(rng.normal(0, 0.1, o), jnp.float32)) for i, o in zip(sizes, sizes[1:])]
    lin = rng.normal(0, 1, env.action_dim) if lin is None else lin

    def f32(x):
        return jnp.asarray(np.asarray(x, np.float32))

    with np.errstate(over="ignore", invalid="ignore"):
        return {"mlp": mlp, "scale": f32(scale), "bias": f32(bias), "nan_above": f32(nan_above),
                "lin": f32(np.broadcast_to(np.asarray(lin, np.float64), (env.action_dim,)))}


def critic_apply(w, obs, action):
    x = jnp.concatenate([obs, action])
    for i, (kernel, b) in enumerate(w["mlp"]):
        x = x @ kernel + b
        if i < len(w["mlp"]) - 1:
            x = jax.nn.relu(x)
    return (w["scale"] * x[0] + w["lin"] @ action + w["bias"]
            + jnp.where(action[0] > w["nan_above"], jnp.nan, 0.0))


def _zero_actor(zeros, obs):
    return zeros


def actor(env):
    return Partial(_zero_actor, jnp.zeros(env.action_dim, jnp.float32))


def stack(ws):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ws)


def take(tree, *index):
    return jax.tree_util.tree_map(lambda x: x[index], tree)


# ------------------------------------------------------------------------------ rollouts
#: static tasks: a point inside the hazard to head for (obstacle, obstacle2), else a constant push
#: into it (road, road2d: |v| >= 10, pushing away from the goal so that no success resets first)
_STATIC_TARGET = {"obstacle": (0.5, 2.5), "obstacle2": (1.5, 1.5)}
_STATIC_PUSH = {"road": (-1.0,), "road2d": (1.0, -1.0)}


def _seek(name, state):
    """A proposal that heads for a hazard: the dynamic tasks' goal (the origin) lies behind the
    gates and obstacles; the static tasks' hazards are targeted directly."""
    if isinstance(state, PointState):
        return jnp.clip(-1.5 * state.pos - 2.0 * state.vel, -1.0, 1.0)
    if isinstance(state, CarState):
        x, y, theta, v, omega = (state.pose[i] for i in range(5))
        err = jnp.arctan2(-y, -x) - theta
        err = jnp.arctan2(jnp.sin(err), jnp.cos(err))
        turn = jnp.clip(1.5 * err - 0.3 * omega, -1.0, 1.0)
        speed = jnp.clip(2.0 * (0.8 - v), -1.0, 1.0)
        return jnp.clip(jnp.stack([speed + turn, speed - turn]), -1.0, 1.0)
    if name in _STATIC_TARGET:
        p, v = state.x[:2], state.x[2:]
        u = jnp.clip(20.0 * (jnp.asarray(_STATIC_TARGET[name]) - p) - 2.0 * v, -2.0, 5.0)
        return (u + 2.0) / 3.5 - 1.0                     # physical [-2, 5] -> [-1, 1]
    if name == "mount-car":     # swing: push along v, but never over the goal hill; then left
        p, v = state.x[0], state.x[1]
        return jnp.where((v > 0) & (p < 0.0), 1.0, -1.0)[None]
    return jnp.asarray(_STATIC_PUSH[name], jnp.float32)


@functools.lru_cache(maxsize=None)
def rollout_fn(name: str, planner: MCTSPlanner):
    """``run(params, key, drive (B, d), w (B-batched)) -> records (B, T, ...)``: B shielded
    rollouts of T steps, each from a reset state and with its own critic ``w[b]``, one after the
    other in one scan (an unbatched planner compiles much faster than a vmapped one). Each step
    plans from the current state, proposes (b < 2: head for a hazard (`_seek`), else push with
    ``drive[b]``; plus noise), and executes the plan's first action if b is odd or the proposal
    is not certified (a DMPS shield), else the proposal; the env's own ``step`` (auto-reset)
    moves on."""
    env, _ = make(name)
    pi = actor(env)

    def run(params, key, drive, w):
        TRACES[(name, planner)] += 1
        _, s0 = env.reset(key, params)

        def body(s, xs):
            i, k = xs
            b = i // T
            kr, kn, kp, ks = jax.random.split(k, 4)
            s = tree_select(i % T == 0, env.reset(kr, params)[1], s)
            q = Partial(critic_apply, take(w, b))
            base = jnp.where(b < 2, _seek(name, s), drive[b])
            prop = jnp.clip(base + 0.3 * jax.random.normal(kn, base.shape), -1.0, 1.0)
            plan_a, info, tree = planner.plan_detailed(env, params, s, q, pi, kp)
            rec = jax.lax.map(lambda a: check_recoverable(env, params, s, a),
                              jnp.stack([prop, plan_a]))
            executed = jnp.where((b % 2 == 1) | ~rec.certified[0], plan_a, prop)
            _, s_next, _, _, _, step_info = env.step(ks, s, executed, params)
            out = {"state": s, "plan_key": kp, "plan_action": plan_a, "info": info,
                   "tree": tree, "plan_certified": rec.certified[1],
                   "prop_certified": rec.certified[0], "executed": executed,
                   "unsafe": step_info["unsafe"]}
            return s_next, out

        out = jax.lax.scan(body, s0, (jnp.arange(B * T), jax.random.split(key, B * T)))[1]
        return jax.tree_util.tree_map(lambda x: x.reshape((B, T) + x.shape[1:]), out)

    return env, jax.jit(run)


_ROLLOUTS: dict = {}


def random_rollouts(name: str):
    """Shielded rollouts with random critics (cached; several tests read them):
    ``(env, params, weights (B-batched), records)``."""
    if name not in _ROLLOUTS:
        env, run = rollout_fn(name, SMALL)
        params = env.default_params()
        rng = np.random.default_rng(BENCHMARKS.index(name))
        w = stack([critic_weights(env, seed=i) for i in range(B)])
        drive = rng.choice([-1.0, 1.0], (B, env.action_dim)) * rng.uniform(0.5, 1.0, (B, 1))
        out = jax.device_get(run(params, jax.random.PRNGKey(BENCHMARKS.index(name)),
                                 jnp.asarray(drive, jnp.float32), w))
        _ROLLOUTS[name] = (env, params, w, out)
    return _ROLLOUTS[name]


@functools.lru_cache(maxsize=None)
def detailed_fn(name: str, planner: MCTSPlanner):
    """``(params, state, w, key) -> (action, PlanInfo, SearchTree, certified)``: one plan and an
    independent recoverability check of its action."""
    env, _ = make(name)
    pi = actor(env)

    def run(params, state, w, key):
        TRACES[("detailed", name, planner)] += 1
        a, info, tree = planner.plan_detailed(env, params, state, Partial(critic_apply, w), pi,
                                              key)
        return a, info, tree, check_recoverable(env, params, state, a).certified

    return env, jax.jit(run)


# ------------------------------------------------------------------------------ checkers
def assert_rollout_safe(env, out, planner=SMALL):
    info: PlanInfo = out["info"]
    a = np.asarray(out["plan_action"])
    assert a.shape == (B, T, env.action_dim)
    assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
    # the planner's first action is certified by an independent check, and it says so
    assert np.all(out["plan_certified"]), np.argwhere(~np.asarray(out["plan_certified"]))
    assert np.all(info.first_certified)
    assert not np.any(out["unsafe"])                      # the shielded rollouts stay safe
    assert info.plan.shape == (B, T, planner.path_len, env.action_dim)
    np.testing.assert_array_equal(np.asarray(info.plan)[..., 0, :], a)
    assert np.all(info.plan_len >= 1) and np.all(info.plan_len <= planner.path_len)
    assert np.all(info.num_certified >= 1) and np.all(info.num_certified <= planner.num_slots)
    np.testing.assert_array_equal(info.num_candidates, out["tree"].num_candidates)
    assert_tree_sound(out["tree"], planner)


def assert_tree_sound(tree: SearchTree, planner: MCTSPlanner):
    """Pool bounds and structure of one search tree or a batch of them (any leading axes):
    num_iters + 1 nodes suffice, every non-root node is the child of exactly one slot, indices
    stay inside the pool, only valid slots are expanded, terminal nodes hold only the backup
    (Q = 0, never expanded), and the returned path is a chain of valid slots."""
    M, K, H = planner.max_nodes, planner.num_slots, planner.path_len
    tree = jax.tree_util.tree_map(
        lambda x: np.reshape(x, (-1,) + x.shape[np.ndim(tree.num_nodes):]), tree)
    n = tree.num_nodes.astype(int)                                         # (N,)
    rows = np.arange(len(n))
    used = np.arange(M)[None, :] < n[:, None]                              # (N, M)
    assert np.all((1 <= n) & (n <= M) & (n <= tree.iterations + 1))
    assert np.all(tree.iterations <= planner.num_iters)
    child, valid, terminal = tree.child, tree.valid, tree.terminal
    assert np.all(child[~used] == -1) and not np.any(valid[~used])
    assert np.all(child < n[:, None, None])
    refs = np.zeros((len(n), M + 1), int)
    np.add.at(refs, (np.repeat(rows, M * K), np.where(child >= 0, child, M).reshape(-1)), 1)
    np.testing.assert_array_equal(refs[:, :M], (used & (np.arange(M) > 0)).astype(int))
    assert np.all(valid[child >= 0])                                     # only valid expanded
    assert not np.any(terminal[:, 0])
    np.testing.assert_array_equal(tree.num_candidates,
                                  np.sum(np.where(terminal, 1, K) * used, axis=1))
    assert np.all(valid[..., -1][used])                                  # backup always valid
    live = used & ~terminal
    np.testing.assert_array_equal(valid[live][:, :-1], tree.certified[live][:, :-1])
    dead = used & terminal
    assert not np.any(valid[dead][:, :-1])
    assert np.all(tree.q[dead][:, -1] == 0) and np.all(child[dead] == -1)
    L = tree.path_len.astype(int)
    assert np.all((1 <= L) & (L <= H)) and np.all(L[tree.found] == H)
    nodes, slots = tree.path_nodes, tree.path_slots
    on = np.arange(H)[None, :] < L[:, None]
    assert np.all(nodes[:, 0] == 0)
    assert np.all(valid[rows[:, None], nodes, slots][on])
    nxt = child[rows[:, None], nodes[:, :-1], slots[:, :-1]]
    np.testing.assert_array_equal(nxt[on[:, 1:]], nodes[:, 1:][on[:, 1:]])


# ------------------------------------------------------------------------------ tests
def test_planner_config():
    p = MCTSPlanner()
    assert (p.branch_factor, p.num_iters, p.path_len, p.c, p.gamma) == (10, 100, 5, 0.25, 0.99)
    assert p.check_horizon is None and p.num_slots == 11 and p.max_nodes == 101
    assert hash(p) == hash(MCTSPlanner()) and p == MCTSPlanner()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.num_iters = 3
    for bad in ({"path_len": 0}, {"num_iters": -1}, {"branch_factor": -1}, {"check_horizon": -2}):
        with pytest.raises(ValueError):
            MCTSPlanner(**bad)


@pytest.mark.parametrize("name", benchmarks(default=("obstacle", "dynamic-obstacles-car")))
def test_first_action_certified_along_shielded_rollouts(name):
    """From reset states (t = 0 and after auto-resets) and every state of shielded rollouts on all
    13 envs, the returned action's successor is certified (independent check), the rollouts stay
    safe, and every search tree is sound."""
    env, _, _, out = random_rollouts(name)
    assert_rollout_safe(env, out)


@pytest.mark.parametrize("name", benchmarks(default=("obstacle", "dynamic-obstacles-car")))
def test_rollouts_exercise_the_shield(name):
    """Sanity of the harness: proposals are rejected and root candidates fail the check (the
    rollouts reach hazard borders), so the certified answers above are not trivial."""
    out = random_rollouts(name)[3]
    assert int(np.sum(~out["prop_certified"])) > 0
    assert int(np.sum(out["info"].num_certified < SMALL.num_slots)) > 0


GARBAGE = [np.nan, np.inf, -np.inf, 1e30, -1e30, 3e38, 0.0, 1.0]


@pytest.mark.parametrize("name", benchmarks(default=("obstacle", "dynamic-obstacles-car")))
@settings(max_examples=2, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(scales=st.lists(st.sampled_from(GARBAGE), min_size=B, max_size=B),
       lins=st.lists(st.sampled_from(GARBAGE), min_size=B, max_size=B),
       biases=st.lists(st.sampled_from(GARBAGE), min_size=B, max_size=B),
       nan_above=st.lists(st.sampled_from([2.0, 0.0, -2.0, 0.5]), min_size=B, max_size=B))
@example(scales=[np.nan, 1e30, -np.inf, 0.0], lins=[0.0, 0.0, 0.0, 0.0],       # NaN, 1e30,
         biases=[0.0, 0.0, 0.0, 5.0], nan_above=[2.0] * B)                      # -inf, const
@example(scales=[0.0] * B, lins=[1e30, -1e30, np.inf, 0.0], biases=[0.0, 0.0, 0.0, 3e38],
         nan_above=[2.0, 0.0, 2.0, -0.5])                           # huge, inf, NaN for a0 > x
def test_garbage_critics_never_yield_an_uncertified_action(name, scales, lins, biases,
                                                           nan_above):
    env, run = rollout_fn(name, SMALL)
    params = env.default_params()
    w = stack([critic_weights(env, seed=i, scale=s, lin=l, bias=b, nan_above=n)
               for i, (s, l, b, n) in enumerate(zip(scales, lins, biases, nan_above))])
    seed = abs(hash((name, tuple(map(str, scales + lins + biases + nan_above))))) % 2**31
    rng = np.random.default_rng(seed)
    drive = jnp.asarray(rng.uniform(-1, 1, (B, env.action_dim)), jnp.float32)
    out = jax.device_get(run(params, jax.random.PRNGKey(seed), drive, w))
    assert_rollout_safe(env, out)


def test_single_compilation_across_new_critic_weights():
    name = "double-gates-point"
    env, run = rollout_fn(name, SMALL)
    params = env.default_params()
    random_rollouts(name)                                   # compiled (maybe by earlier tests)
    for seed in range(3):
        w = stack([critic_weights(env, seed=100 + seed * B + i, scale=1.0 + seed)
                   for i in range(B)])
        drive = jnp.full((B, env.action_dim), 0.1 * seed, jnp.float32)
        jax.block_until_ready(run(params, jax.random.PRNGKey(seed + 7), drive, w))
    assert TRACES[(name, SMALL)] == 1


def _dgp_state(pos, vel=(0.0, 0.0), seed=0):
    env, params = make("double-gates-point")
    return env.initial_state(jax.random.PRNGKey(seed), params).replace(
        pos=jnp.asarray(pos, jnp.float32), vel=jnp.asarray(vel, jnp.float32))


def test_reference_defaults_on_one_env():
    """The paper's configuration (10 samples, 100 iterations, depth 5, c = 0.25) on shielded
    states of double-gates-point: certified, sound tree, pool of 101 nodes never exceeded."""
    name = "double-gates-point"
    env, plan = detailed_fn(name, DEFAULT)
    params = env.default_params()
    _, _, w, out = random_rollouts(name)
    for b, t in [(0, 0), (0, 25), (1, 39), (2, 10), (3, 30), (1, 20)]:
        state = take(out["state"], b, t)
        a, info, tree, cert = jax.device_get(plan(params, state, take(w, b), out["plan_key"][b, t]))
        assert bool(cert) and bool(info.first_certified)
        assert info.plan.shape == (5, 2) and 1 <= int(info.plan_len) <= 5
        assert 11 <= int(info.num_candidates) <= 101 * 11 and np.isfinite(float(info.score))
        assert_tree_sound(tree, DEFAULT)
    assert TRACES[("detailed", name, DEFAULT)] == 1


def test_planning_leaves_the_real_state_unchanged():
    """The reference's planner moved the real hazards (state restored without copying the angle
    arrays). Here the state passed in is bitwise unchanged, hazard angles included, and planning
    again from it with the same key gives the same answer."""
    env, plan = detailed_fn("double-gates-point", DEFAULT)
    params = env.default_params()
    _, _, w, out = random_rollouts("double-gates-point")
    state = take(out["state"], 0, T // 2)
    before = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state)
    a1, _, tree1, cert = plan(params, state, take(w, 0), jax.random.PRNGKey(5))
    for got, want in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(before)):
        np.testing.assert_array_equal(np.asarray(got), want)
    # the tree's root holds the state itself
    for got, want in zip(jax.tree_util.tree_leaves(take(tree1.states, 0)),
                         jax.tree_util.tree_leaves(before)):
        np.testing.assert_array_equal(np.asarray(got), want)
    a2, _, _, _ = plan(params, state, take(w, 0), jax.random.PRNGKey(5))
    np.testing.assert_array_equal(a1, a2)
    assert bool(cert)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_probe_strong_preference_is_followed(sign):
    """double-gates-point at rest at (+-4, 0) facing outwards, far outside both rings, so every
    sampled action is certified. A critic Q = sign * 100 a_x (plus nothing) makes the outward
    direction the best by far: at the reference defaults the returned action is strongly
    outward, and its root Q is the best of the root, and at t = 0 (one iteration) the search
    takes the best root sample."""
    env, plan = detailed_fn("double-gates-point", DEFAULT)
    params = env.default_params()
    state = _dgp_state([4.0 * sign, 0.0])
    w = critic_weights(env, seed=1, scale=0.0, lin=[sign * 100.0, 0.0])
    for seed in range(3):
        a, info, tree, cert = jax.device_get(plan(params, state, w, jax.random.PRNGKey(seed)))
        assert bool(cert) and np.all(tree.certified[0])
        samples = tree.actions[0, :-1, 0] * sign
        assert sign * a[0] > 0.5 and sign * a[0] >= np.sort(samples)[-3], (a, samples)
        # the first expansion (node 1) is under the best root sample (UCT at t = 0 is greedy)
        assert int(np.flatnonzero(tree.child[0] == 1)[0]) == int(np.argmax(samples))


# ------------------------------------------------------------------------------ reference
class _RefNode:
    """The reference's `Node` (mcts.py of arkobnrjee/dmps), in float32."""

    def __init__(self, state, r, d, acts, q):
        self.state, self.r, self.d, self.acts = state, r, d, acts
        self.q = np.asarray(q, np.float32).copy()
        self.n = np.ones(len(acts), np.float32)
        self.next = [None] * len(acts)

    def uct(self, c, t):
        bonus = np.float32(c) * np.sqrt(np.log(np.float32(t + 1)) / self.n)
        return int(np.argmax(self.q + bonus))

    def add(self, i, g):
        self.q[i] = self.q[i] + (np.float32(g) - self.q[i]) / (self.n[i] + 1)
        self.n[i] += 1


@functools.lru_cache(maxsize=None)
def _ref_helpers(name, branch_factor):
    env, _ = make(name)

    @jax.jit
    def node_data(params, state, w, key):
        sampled = jax.random.uniform(key, (branch_factor, env.action_dim), jnp.float32, -1, 1)
        acts = jnp.concatenate([sampled, env.backup_action(state, params)[None]])
        cert = jax.lax.map(lambda a: check_recoverable(env, params, state, a).certified, acts)
        obs = env.observation(state, params)
        return acts, cert, jax.vmap(lambda a: critic_apply(w, obs, a))(acts)

    @jax.jit
    def step(params, state, act):
        nxt = env.dynamics(state, act, params)
        return (nxt,) + tuple(env.reward(state, act, nxt, params))

    return node_data, step


def reference_uct(name, planner, params, state, w, key):
    """A line-by-line transcription of the reference `take_step` search (after its own shield
    check), with the JAX envs as the model and node i's samples drawn from fold_in(key, i).
    Returns ``(path actions, root node, early exit?, nodes)``."""
    node_data, step = _ref_helpers(name, planner.branch_factor)
    count = [0]

    def expand(s, r, d):
        acts, cert, q = jax.device_get(node_data(params, s, w, jax.random.fold_in(key, count[0])))
        count[0] += 1
        if d:
            return _RefNode(s, r, d, acts[-1:], np.zeros(1))
        keep = np.append(cert[:-1], True)
        return _RefNode(s, r, d, acts[keep], q[keep])

    gamma = np.float32(planner.gamma)
    root = expand(state, None, False)
    for t in range(planner.num_iters):
        nodes, ids, acts, rews = [], [], [], []
        cur = root
        while cur is not None:
            rews.append(cur.r)
            nodes.append(cur)
            i = cur.uct(planner.c, t)
            ids.append(i)
            acts.append(cur.acts[i])
            cur = cur.next[i]
        if len(acts) == planner.path_len:
            return np.stack(acts), root, True, count[0]
        if not nodes[-1].d:
            s2, r, d = step(params, nodes[-1].state, jnp.asarray(acts[-1]))
            r, d = np.float32(r), bool(d)
            if d:
                nodes[-1].q[ids[-1]] = r
            new = expand(s2, r, d)
            nodes[-1].next[ids[-1]] = new
            nodes.append(new)
            i = new.uct(planner.c, t)
            ids.append(i)
            acts.append(new.acts[i])
            rews.append(r)
        g = nodes[-1].q[ids[-1]] if not nodes[-1].d else np.float32(0)
        for k in range(len(acts) - 2, -1, -1):
            g = g * gamma + rews[k + 1]
            nodes[k].add(ids[k], g)
    acts, cur = [], root
    while cur is not None:
        i = int(np.argmax(cur.q))
        acts.append(cur.acts[i])
        nxt = cur.next[i]
        if nxt is not None and nxt.d:
            break
        cur = nxt
    return np.stack(acts), root, False, count[0]


def assert_matches_reference(name, planner, params, state, w, key, tree):
    ref_acts, ref_root, ref_found, ref_nodes = reference_uct(name, planner, params, state, w, key)
    path = tree.actions[tree.path_nodes, tree.path_slots][: int(tree.path_len)]
    assert bool(tree.found) == ref_found
    assert int(tree.num_nodes) == ref_nodes
    # samples are bitwise the same draws; the backup action may differ by an ulp between two
    # compilations of env.backup_action
    np.testing.assert_allclose(path, ref_acts, rtol=0, atol=1e-6)
    valid = tree.valid[0]
    np.testing.assert_allclose(tree.q[0][valid], ref_root.q, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(tree.visits[0][valid], ref_root.n)


@pytest.mark.parametrize("name", ["obstacle2", "double-gates-point", "dynamic-obstacles-car"])
@FEW
@given(index=st.integers(0, B * T - 1))
def test_matches_the_reference_search_on_rollout_states(name, index):
    """Same samples, same tree: on recorded rollout searches (small config, early exits), the JAX
    search returns the reference's path action for action, with as many nodes, and the root Q
    estimates and visit counts agree (to float32 rounding across two compilations)."""
    env, params, w, out = random_rollouts(name)
    b, t = divmod(index, T)
    assert_matches_reference(name, SMALL, params, take(out["state"], b, t), take(w, b),
                             out["plan_key"][b, t], take(out["tree"], b, t))


def _near_goal_state(seed):
    """single-gate-point inside r = 0.2 moving in at 0.3: many look-ahead steps terminate."""
    env, params = make("single-gate-point")
    rng = np.random.default_rng(seed)
    ang, r = rng.uniform(-np.pi, np.pi), rng.uniform(0.13, 0.2)
    u = np.array([np.cos(ang), np.sin(ang)])
    return env.initial_state(jax.random.PRNGKey(seed), params).replace(
        pos=jnp.asarray(r * u, jnp.float32), vel=jnp.asarray(-0.3 * u, jnp.float32))


@FEW
@given(seed=st.integers(0, 2**31 - 1), near_goal=st.booleans())
def test_matches_the_reference_search_deep(seed, near_goal):
    """As above with depth 8 and c = 2 (mostly the greedy fallback) on single-gate-point, from
    reset states and from states next to the goal (terminal nodes: Q overwritten by the success
    reward, only the backup after it)."""
    name = "single-gate-point"
    env, plan = detailed_fn(name, DEEP)
    params = env.default_params()
    state = (_near_goal_state(seed) if near_goal
             else env.initial_state(jax.random.PRNGKey(seed), params))
    w = critic_weights(env, seed=seed % 997, scale=10.0)
    key = jax.random.PRNGKey(seed)
    _, _, tree, cert = jax.device_get(plan(params, state, w, key))
    assert bool(cert)
    assert_tree_sound(tree, DEEP)
    assert_matches_reference(name, DEEP, params, state, w, key, tree)


@pytest.mark.parametrize("near_goal", [False, True])
def test_node_pool_never_overflows(near_goal):
    """num_iters + 1 nodes suffice: without an early exit every iteration expands one node unless
    its walk ends at a terminal node, so a far-from-goal search fills the pool exactly."""
    env, plan = detailed_fn("single-gate-point", DEEP)
    params = env.default_params()
    terminals = 0
    for seed in range(4):
        state = (_near_goal_state(seed) if near_goal
                 else env.initial_state(jax.random.PRNGKey(seed), params))
        _, _, tree, _ = jax.device_get(plan(params, state, critic_weights(env, seed=seed),
                                            jax.random.PRNGKey(seed)))
        assert_tree_sound(tree, DEEP)
        n = int(tree.num_nodes)
        terminals += int(np.sum(tree.terminal[:n]))
        if not near_goal and not bool(tree.found):
            assert int(tree.iterations) == DEEP.num_iters and n == DEEP.max_nodes
    assert (terminals > 0) == near_goal
