"""The reference DMPS planner, UCT Monte-Carlo tree search, as one jittable JAX function.

`MCTSPlanner(branch_factor=10, num_iters=100, path_len=5, c=0.25, gamma=0.99, check_horizon=None)`
is a frozen, hashable dataclass (static under ``jit``) with the shared planner method

    plan(env, params, state, q_fn, pi_fn, key) -> (action, PlanInfo)

plus ``plan_detailed(...) -> (action, PlanInfo, SearchTree)`` and ``search(env, params, state, q_fn,
key) -> SearchTree`` (the whole tree, for tests and diagnostics). ``q_fn(obs, action) -> scalar``
is the agent's first critic and ``pi_fn(obs) -> action`` its actor, both pytrees
(``jax.tree_util.Partial(apply_fn, weights)``) so that new weights do not recompile; MCTS does not
call ``pi_fn`` (the reference bootstraps with the critic alone) but keeps the signature every
planner shares. ``plan`` vmaps over states and keys.

The search (after ``mcts.py`` of the authors' code, GitHub ``arkobnrjee/dmps``)
-----------------------------------------------------------------------------
Expanding a node with state s: sample ``branch_factor`` actions uniformly in [-1, 1]^d and keep
those whose successor is certified recoverable (`check_recoverable` from s); the backup action
``env.backup_action(s)`` is always added (last slot). Prior Q(a) = q_fn(obs(s), a), visit count 1.
A terminal node (``env.reward``'s ``terminated`` on the step into it) has only the backup action,
with Q = 0. The root is expanded from ``state`` and is never terminal.
Iteration t = 0, 1, ..., num_iters - 1:

1. walk from the root, at each node taking ``argmax Q(a) + c sqrt(ln(t + 1) / N(a))`` over its
   valid slots, until the chosen slot has no child;
2. if the walk holds ``path_len`` actions, stop and return that path;
3. otherwise, unless the last node is terminal, expand the chosen slot's child (one
   ``env.dynamics`` step; if that step terminates, the slot's Q is overwritten with its reward),
   and select the new node's slot with the same rule;
4. back up: G = Q(last selected slot) (0 at a terminal node), then for each earlier node on the
   path, G <- r + gamma G (r: the reward of the step out of that node) and
   Q(a) <- (N(a) Q(a) + G) / (N(a) + 1), N(a) <- N(a) + 1 (the critic prior counts as one visit).

If no walk reaches ``path_len`` actions, the greedy path is returned: from the root follow
``argmax Q`` (no bonus) until an unexpanded slot or a terminal child. Only the first action is
executed (receding horizon, as the reference trainer's ``single_action=True``); nothing is reused
between calls.

Safety. Selection everywhere is ``argmax(where(valid & isfinite(score), score, -inf))`` with the
backup slot as the fallback when no slot qualifies (a NaN, +-inf or overflowing critic can never
select an uncertified sampled action; the sampled slots are valid only if certified and the node is
not terminal). So the returned action is either a certified sample or the backup action; the
backup's own check is computed too, and ``first_certified`` is False only if even the backup from
``state`` fails (``state`` was not reached through a shield).

How this differs from the reference, and why
--------------------------------------------
- Fixed-size node pool. Each iteration expands at most one node, so ``num_iters + 1`` nodes always
  suffice; each node has ``branch_factor + 1`` slots (action, Q, N, child index or -1, valid,
  certified). Rejected samples stay in their slots, masked out, instead of being dropped from a
  variable-length list; the order of the surviving slots (and so argmax tie-breaking) is the
  reference's. Env states live in the pool as a stacked pytree. The loops are ``lax.while_loop``s;
  the reference's ``return`` from inside the loop is a loop flag.
- Pure functional envs. The reference saves and restores env states without copying its
  obstacle-angle arrays, so a planner call moves the real obstacles in 6 of the 8 dynamic envs
  (benchmarks.md, "Known defects"); here the tree holds immutable state values and planning cannot
  change ``state`` (tested).
- Look-ahead uses ``env.dynamics`` + ``env.reward`` only (never ``step``): no auto-reset, and
  ``terminated`` is task success alone, so the time limit does not end a look-ahead (the reference's
  ``step`` ``done`` includes it, which makes nodes near the episode end terminal there). After a
  terminated step rewards are 0 (terminal nodes are never expanded).
- The recoverability check has a fixed horizon (``env.backup_horizon``) and the tightened stable
  set of `SafeEnv.is_stable`; the reference loops without a cap on the raw ``stable``.
- The backup slot's successor is checked too (the reference adds it unchecked); this costs one
  more check per node and gives ``first_certified`` and the certified-prefix length ``plan_len``.
- Objective (kept as in the reference, not as in the paper). The paper maximises
  sum_{i<H} gamma^i r_i + gamma^H Q(s_H, pi(s_H)); the reference bootstraps each new leaf with
  critic1 at the newest node's selected slot (all its counts are 1, so that is the best certified
  sample or the backup by the critic), at any depth < ``path_len``, so ``pi_fn`` is unused.
  ``PlanInfo.score`` is the tree's estimate of the returned path in the same terms:
  sum_{i<L-1} gamma^i r_i + gamma^{L-1} Q(s_{L-1}, a_{L-1}) over its L actions, with the tree's
  (backed-up) Q at the last slot (0 after a terminal node), not the shooting planner's objective.
- Random numbers: node i draws its samples from ``jax.random.fold_in(key, i)`` (i = expansion
  order, root 0) instead of NumPy's global generator.
- The running mean is computed as Q + (G - Q) / (N + 1) (same value; no overflow of N Q).
- The reference's plan output is the list of chosen actions; ``PlanInfo.plan`` is
  ``(path_len, d)``, padded past ``plan_len`` with the backup actions of the states the plan
  reaches.

``PlanInfo.num_candidates`` counts the look-ahead states checked for recoverability in the whole
search: ``branch_factor + 1`` per non-terminal node and 1 (the backup) per terminal node;
``num_certified`` is the number of certified root slots (backup included).

Cost. The search is inherently sequential: each iteration expands one node, i.e. ``branch_factor
+ 1`` recoverability checks (vmapped) and as many critic evaluations (the critic sees every slot,
rejected ones too, to keep shapes fixed). At most ``num_iters + 1`` expansions; an early exit stops
sooner. Under ``vmap`` the loops run until the slowest element is done (the others idle through
selects), so a batch costs about as many iterations as its longest search.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.envs.base import EnvParams, SafeEnv
from dmps_jax.shield.planners.types import PlanInfo
from dmps_jax.shield.recoverable import check_recoverable

Array = jax.Array


@struct.dataclass
class SearchTree:
    """The node pool of one search (``M = num_iters + 1`` nodes, ``K = branch_factor + 1`` slots
    per node, the last slot being the backup action).

    ``states``: the node states, a stacked state pytree (leading axis M).
    ``reward`` (M,): reward of the step into the node (0 for the root).
    ``terminal`` (M,): the step into the node terminated the task.
    ``actions`` (M, K, d), ``q`` (M, K), ``visits`` (M, K): slot actions, Q estimates, counts.
    ``child`` (M, K) int32: child node index, -1 if not expanded.
    ``valid`` (M, K): slot selectable (certified sample of a non-terminal node, or the backup).
    ``certified`` (M, K): the slot action's successor passed the recoverability check.
    ``num_nodes``: nodes in use (<= M). ``num_candidates``: recoverability checks counted.
    ``iterations``: iterations run. ``found``: a walk reached ``path_len`` actions (early exit).
    ``path_nodes``, ``path_slots`` (path_len,), ``path_len``: the returned path (walk or greedy).
    """

    states: Any
    reward: Array
    terminal: Array
    actions: Array
    q: Array
    visits: Array
    child: Array
    valid: Array
    certified: Array
    num_nodes: Array
    num_candidates: Array
    iterations: Array
    found: Array
    path_nodes: Array
    path_slots: Array
    path_len: Array


def _take(tree: Any, i: Array) -> Any:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _put(tree: Any, i: Array, value: Any) -> Any:
    return jax.tree_util.tree_map(lambda x, v: x.at[i].set(v), tree, value)


@dataclasses.dataclass(frozen=True)
class MCTSPlanner:
    """UCT search after the reference (see the module docstring). All fields are static."""

    branch_factor: int = 10
    num_iters: int = 100
    path_len: int = 5
    c: float = 0.25
    gamma: float = 0.99
    #: backup horizon of the recoverability checks (None: ``env.backup_horizon``); the DMPS
    #: shield checks proposals with the same horizon
    check_horizon: int | None = None
    #: certify the children in continuous time (``check_recoverable(..., continuous=True)``)
    continuous: bool = False

    def __post_init__(self):
        if int(self.branch_factor) < 0:
            raise ValueError(f"branch_factor must be >= 0, got {self.branch_factor}")
        if int(self.num_iters) < 0:
            raise ValueError(f"num_iters must be >= 0, got {self.num_iters}")
        if int(self.path_len) < 1:
            raise ValueError(f"path_len must be >= 1, got {self.path_len}")
        if self.check_horizon is not None and int(self.check_horizon) < 0:
            raise ValueError(f"check_horizon must be >= 0 or None, got {self.check_horizon}")

    @property
    def num_slots(self) -> int:
        """Child slots per node: the samples plus the backup action."""
        return int(self.branch_factor) + 1

    @property
    def max_nodes(self) -> int:
        """Size of the node pool: the root plus one expansion per iteration."""
        return int(self.num_iters) + 1

    # ---------------------------------------------------------------------------- pieces
    def _expand(self, env: SafeEnv, params: EnvParams, state: Any, terminal: Array, q_fn,
                key: Array):
        """Slots of a new node: ``(actions, q, valid, certified, checks)``."""
        d, bf = env.action_dim, int(self.branch_factor)
        sampled = jax.random.uniform(key, (bf, d), jnp.float32, -1.0, 1.0)
        backup = jnp.asarray(env.backup_action(state, params), jnp.float32).reshape(1, d)
        actions = jnp.concatenate([sampled, backup], axis=0)
        certified = jax.vmap(lambda a: check_recoverable(
            env, params, state, a, self.check_horizon, self.continuous).certified)(actions)
        obs = env.observation(state, params)
        q = jax.vmap(lambda a: jnp.reshape(q_fn(obs, a), ()))(actions).astype(jnp.float32)
        is_backup = jnp.arange(bf + 1) == bf
        valid = jnp.where(is_backup, True, certified & ~terminal)
        q = jnp.where(terminal & is_backup, 0.0, q)
        checks = jnp.where(terminal, 1, bf + 1).astype(jnp.int32)
        return actions, q, valid, certified, checks

    def _select(self, q: Array, visits: Array, valid: Array, t: Array, explore: bool) -> Array:
        """UCT (or greedy) choice among valid slots with finite scores; the backup slot if none."""
        if explore:
            t = jnp.asarray(t, jnp.float32)
            score = q + self.c * jnp.sqrt(jnp.log(t + 1.0) / visits)
        else:
            score = q
        ok = valid & jnp.isfinite(score)
        best = jnp.argmax(jnp.where(ok, score, -jnp.inf))
        return jnp.where(ok[best], best, self.num_slots - 1).astype(jnp.int32)

    def _walk(self, tree: SearchTree, t: Array, explore: bool):
        """Follow the selection rule from the root while the chosen slot has a child (greedy
        walks also stop before a terminal child); at most ``path_len`` actions."""
        H = int(self.path_len)

        def cond(carry):
            return carry[4]

        def body(carry):
            node, length, nodes, slots, _ = carry
            a = self._select(tree.q[node], tree.visits[node], tree.valid[node], t, explore)
            nodes = nodes.at[length].set(node)
            slots = slots.at[length].set(a)
            length = length + 1
            nxt = tree.child[node, a]
            going = (nxt >= 0) & (length < H)
            if not explore:
                going = going & ~tree.terminal[jnp.maximum(nxt, 0)]
            return nxt, length, nodes, slots, going

        init = (jnp.int32(0), jnp.int32(0), jnp.zeros(H, jnp.int32),
                jnp.full(H, self.num_slots - 1, jnp.int32), jnp.array(True))
        _, length, nodes, slots, _ = jax.lax.while_loop(cond, body, init)
        return nodes, slots, length

    # ---------------------------------------------------------------------------- search
    def search(self, env: SafeEnv, params: EnvParams, state: Any, q_fn, key: Array) -> SearchTree:
        """Run the UCT search from ``state`` and return the final tree and the chosen path.

        One loop trip per expansion: trip 0 expands the root, trip k >= 1 is UCT iteration
        t = k - 1. The env functions (and the costly vmapped recoverability check) are traced at a
        single site, which halves compile time against expanding the root separately."""
        M, K, H, d = self.max_nodes, self.num_slots, int(self.path_len), env.action_dim
        gamma = jnp.float32(self.gamma)

        tree = SearchTree(
            states=jax.tree_util.tree_map(
                lambda x: jnp.zeros((M,) + jnp.shape(x), jnp.asarray(x).dtype), state),
            reward=jnp.zeros(M, jnp.float32),
            terminal=jnp.zeros(M, bool),
            actions=jnp.zeros((M, K, d), jnp.float32),
            q=jnp.zeros((M, K), jnp.float32),
            visits=jnp.ones((M, K), jnp.float32),
            child=jnp.full((M, K), -1, jnp.int32),
            valid=jnp.zeros((M, K), bool),
            certified=jnp.zeros((M, K), bool),
            num_nodes=jnp.int32(0),
            num_candidates=jnp.int32(0),
            iterations=jnp.int32(0),
            found=jnp.array(False),
            path_nodes=jnp.zeros(H, jnp.int32),
            path_slots=jnp.full(H, K - 1, jnp.int32),
            path_len=jnp.int32(0),
        )

        def expand(tree, is_root, t, nodes, slots, length):
            """Add a node: the root (trip 0) or the child of the walk's last slot."""
            leaf, a = nodes[length - 1], slots[length - 1]
            s_leaf = _take(tree.states, leaf)
            act = tree.actions[leaf, a]
            s_next = env.dynamics(s_leaf, act, params)
            r, term = env.reward(s_leaf, act, s_next, params)
            new_state = jax.tree_util.tree_map(
                lambda x, y: jnp.where(is_root, x, y), state, s_next)
            r = jnp.where(is_root, 0.0, jnp.asarray(r, jnp.float32))
            term = ~is_root & jnp.asarray(term, bool)
            new = tree.num_nodes
            acts, q, valid, cert, checks = self._expand(
                env, params, new_state, term, q_fn, jax.random.fold_in(key, new))
            link = ~is_root
            q_pool = tree.q.at[new].set(q)     # then (the leaf row may be the new row: root)
            q_pool = q_pool.at[leaf, a].set(jnp.where(link & term, r, q_pool[leaf, a]))
            child = tree.child.at[leaf, a].set(jnp.where(link, new, tree.child[leaf, a]))
            tree = tree.replace(
                states=_put(tree.states, new, new_state),
                reward=tree.reward.at[new].set(r),
                terminal=tree.terminal.at[new].set(term),
                actions=tree.actions.at[new].set(acts),
                q=q_pool,
                valid=tree.valid.at[new].set(valid),
                certified=tree.certified.at[new].set(cert),
                child=child,
                num_nodes=new + 1,
                num_candidates=tree.num_candidates + checks,
            )
            a_new = self._select(q, tree.visits[new], valid, t, True)
            nodes = jnp.where(link, nodes.at[length].set(new), nodes)
            slots = jnp.where(link, slots.at[length].set(a_new), slots)
            return tree, nodes, slots, jnp.where(link, length + 1, length)

        def backup(tree, nodes, slots, length):
            """G <- r + gamma G up the path; count-weighted running mean of Q."""
            last, last_a = nodes[length - 1], slots[length - 1]
            target = jnp.where(tree.terminal[last], 0.0, tree.q[last, last_a])

            def body(j, carry):
                target, q, visits = carry
                k = H - 2 - j
                active = k <= length - 2
                kk = jnp.maximum(k, 0)
                n_k, a_k = nodes[kk], slots[kk]
                g = tree.reward[nodes[kk + 1]] + gamma * target
                old_q, old_n = q[n_k, a_k], visits[n_k, a_k]
                new_q = old_q + (g - old_q) / (old_n + 1.0)
                q = q.at[n_k, a_k].set(jnp.where(active, new_q, old_q))
                visits = visits.at[n_k, a_k].set(jnp.where(active, old_n + 1.0, old_n))
                return jnp.where(active, g, target), q, visits

            _, q, visits = jax.lax.fori_loop(0, H - 1, body, (target, tree.q, tree.visits))
            return tree.replace(q=q, visits=visits)

        def trip(carry):
            tree, k = carry
            is_root = k == 0
            t = jnp.maximum(k - 1, 0)       # trip 0 (the root) selects nothing that is used
            nodes, slots, length = self._walk(tree, t, explore=True)
            found = ~is_root & (length == H)
            grow = ~found & (is_root | ~tree.terminal[nodes[length - 1]])
            tree, nodes, slots, length = jax.lax.cond(
                grow, expand, lambda tr, *_: (tr, nodes, slots, length),
                tree, is_root, t, nodes, slots, length)
            tree = jax.lax.cond(found | is_root, lambda tr, *_: tr, backup,
                                tree, nodes, slots, length)
            tree = tree.replace(
                iterations=k, found=found,
                path_nodes=jnp.where(found, nodes, tree.path_nodes),
                path_slots=jnp.where(found, slots, tree.path_slots),
                path_len=jnp.where(found, length, tree.path_len))
            return tree, k + 1

        def cond(carry):
            tree, k = carry
            return (k <= int(self.num_iters)) & ~tree.found

        tree, _ = jax.lax.while_loop(cond, trip, (tree, jnp.int32(0)))

        g_nodes, g_slots, g_len = self._walk(tree, jnp.int32(0), explore=False)
        return tree.replace(
            path_nodes=jnp.where(tree.found, tree.path_nodes, g_nodes),
            path_slots=jnp.where(tree.found, tree.path_slots, g_slots),
            path_len=jnp.where(tree.found, tree.path_len, g_len))

    # ---------------------------------------------------------------------------- plan
    def plan(self, env: SafeEnv, params: EnvParams, state: Any, q_fn, pi_fn,
             key: Array) -> tuple[Array, PlanInfo]:
        """The first action of the searched path and its `PlanInfo` (see the module docstring).
        ``pi_fn`` is accepted for the shared planner signature and not used."""
        action, info, _ = self.plan_detailed(env, params, state, q_fn, pi_fn, key)
        return action, info

    def plan_detailed(self, env: SafeEnv, params: EnvParams, state: Any, q_fn, pi_fn,
                      key: Array) -> tuple[Array, PlanInfo, SearchTree]:
        """`plan` plus the final `SearchTree` (unused outputs cost nothing under ``jit``)."""
        del pi_fn
        H = int(self.path_len)
        tree = self.search(env, params, state, q_fn, key)
        nodes, slots, length = tree.path_nodes, tree.path_slots, tree.path_len
        steps = jnp.arange(H)
        in_path = steps < length
        path_actions = tree.actions[nodes, slots]            # (H, d)
        path_cert = tree.certified[nodes, slots] & in_path
        plan_len = jnp.sum(jnp.cumprod(path_cert.astype(jnp.int32))).astype(jnp.int32)

        def roll(s, i):
            a = jnp.where(i < length, path_actions[i],
                          jnp.asarray(env.backup_action(s, params), jnp.float32))
            return env.dynamics(s, a, params), a

        _, plan = jax.lax.scan(roll, state, steps)

        # the tree's estimate of the path: rewards of its expanded steps, then Q at its last slot
        disc = jnp.float32(self.gamma) ** steps.astype(jnp.float32)
        rewards = tree.reward[jnp.concatenate([nodes[1:], nodes[:1]])]
        rewards = jnp.where(steps < length - 1, rewards, 0.0)
        last = jnp.maximum(length - 1, 0)
        tail = jnp.where(tree.terminal[nodes[last]], 0.0, tree.q[nodes[last], slots[last]])
        score = jnp.sum(disc * rewards) + disc[last] * tail

        info = PlanInfo(
            plan=plan,
            plan_len=plan_len,
            score=score.astype(jnp.float32),
            num_certified=jnp.sum(tree.certified[0]).astype(jnp.int32),
            num_candidates=tree.num_candidates,
            first_certified=tree.certified[0, slots[0]],
        )
        return path_actions[0], info, tree
