"""Batched sampling-based shooting planner with CEM refinement (the design-card DMPS planner).

`ShootingPlanner.plan(env, params, state, q_fn, pi_fn, key) -> (action, PlanInfo)` is one jitted,
pure function (``env`` and the planner are static; ``params``, ``state``, the critic/actor pytrees
and ``key`` are traced, so new network weights never recompile). It searches for the best
*recoverable* H-step plan from ``state`` under the paper's objective

    J(a_0..a_{H-1}) = sum_{i<L} gamma^i r_i + gamma^L Q(s_L, pi(s_L)),

where ``L`` is the length of the plan's certified prefix: ``s_{i+1} = env.dynamics(s_i, a_i)``
(never ``env.step``, so there is no auto-reset), every look-ahead state ``s_1..s_H`` is checked with
`certify_state` (vmapped), and at the first uncertified state the plan is truncated: only the
prefix is scored and the critic bootstraps at ``s_L``, the last certified state. A candidate whose
first state ``s_1`` is not certified is invalid. After a terminating (success) step the rewards are
0 and the critic term is dropped; the state entered by the terminating step must be certified like
any other, the states after it do not shorten the prefix (the episode ends there). The time limit
is ignored. ``Q(s_L, pi(s_L))`` is ``q_fn(obs(s_L), clip(pi_fn(obs(s_L)), -1, 1))``: the critic is
evaluated once per candidate, at its prefix end only.

Candidates (``num_candidates`` per iteration, each an H-step action sequence in [-1, 1]^d):

- iteration 0: candidate 0 is ALWAYS the backup sequence (the backup policy rolled out in closed
  loop); candidate 1 the actor rolled out in closed loop without noise; then
  ``round(actor_frac * N) - 1`` closed-loop actor roll-outs with N(0, noise_std) noise added at every
  step (``pi_fn`` is evaluated on each candidate's own look-ahead observation); the rest uniform
  in [-1, 1]^{H x d}.
- iterations 1..num_iters-1 (CEM): the per-step mean / std of the elite (valid, finite-score,
  top ``elite_frac``) sequences of the previous iteration are refit (std floored at ``min_std``);
  candidate 0 is the new mean, the others mean + std * N(0, 1), clipped to [-1, 1]. The best plan
  seen so far is kept (it is never lost to a worse resample).

Selection: ``argmax(where(valid & isfinite(score), score, -inf))``; if no valid candidate has a
finite score (garbage critic: NaN, +-inf) the first valid candidate is taken; if no candidate is
valid (even the backup's successor fails, only possible from a state that was not reached through
a shield) the backup action is returned with ``first_certified = False``. Safety therefore never
depends on the critic: a returned action with ``first_certified`` has a certified successor, and
the backup candidate is always there to provide one.

`PlanInfo.plan` is the chosen sequence with the entries past ``plan_len`` replaced by the backup
policy rolled out from ``s_L``; ``num_candidates`` counts the candidate look-ahead states evaluated
(``num_iters * num_candidates * horizon``, each checked for recoverability); the backup states
simulated inside those checks are reported separately by `ShootingPlanner.plan_detailed`
(``extras["backup_states"]``).

Test-time horizon: ``horizon`` is just a config field, so a planner with a shorter horizon than
training used runs with the same ``q_fn`` / ``pi_fn`` (the critic bootstraps earlier). The paper's
ablation reports that H = 1 or 2 at test time keeps most of the return of H = 5.

Defaults: ``num_candidates=128, num_iters=2, horizon=5`` evaluates 1,280 candidate look-ahead
states per call while calling the actor+critic at only 256 prefix ends (plus 32 x 5 closed-loop
actor calls), so the networks, not the env, dominate the cost. All iterations run in one
``lax.scan`` (the checks and networks are compiled once). Measured costs:
``benchmarks/bench_planners.py``, ``benchmarks/results/planners_cpu.md``.

Random numbers: two seed words are derived from ``key`` (any PRNG implementation) and the samples
come from a counter-based integer hash; jax.random's threefry added ~3 s of XLA compile time per
planner instance on CPU. The samples only steer the search, never safety.

Robust planning: ``plan(..., disturbance=W)`` (W the half widths of an additive disturbance box,
may be traced) certifies each candidate's look-ahead *boxes* instead of its nominal states: the
box ``X_{i+1}`` encloses ``disturb(dynamics(s, a_i), w)`` for every ``s`` in ``X_i`` and ``|w| <=
W`` (`RobustEnv.box_step`, ``X_0 = {state}``), and each is certified with
`dmps_jax.shield.robust.certify_box`; the returned first action is then certified for every
disturbance. Rewards and the critic still follow the nominal look-ahead (``docs/robust.md``).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs.base import EnvParams, SafeEnv, sanitize_action
from dmps_jax.shield.planners.types import PlanInfo
from dmps_jax.shield.recoverable import certify_state
from dmps_jax.shield.robust import certify_box

Array = jax.Array


# ---- random numbers: a counter-based integer hash -------------------------------------------
# The samples only steer the search (never safety). jax.random's threefry costs ~3 s of XLA compile
# time on CPU per planner instance (several per test module, one per trainer), so the planner
# derives two seed words from ``key`` once and draws with a counter-based hash (the "lowbias32"
# finaliser of C. Wellons, applied three times): cheap to compile, statistically plenty here.
def _hash32(x: Array) -> Array:
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _seed_words(key: Array) -> tuple[Array, Array]:
    """Two uint32 words from a (typed or raw uint32) PRNG key of any implementation."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    data = jnp.ravel(key).astype(jnp.uint32)
    s0, s1 = jnp.uint32(0x243F6A88), jnp.uint32(0x85A308D3)
    for i in range(data.shape[0]):
        if i % 2 == 0:
            s0 = _hash32(s0 ^ data[i])
        else:
            s1 = _hash32(s1 ^ data[i])
    return s0, s1


def _uniform(seed: tuple[Array, Array], stream, shape, low=0.0, high=1.0) -> Array:
    """Uniform float32 in [low, high); ``stream`` (int, may be traced) selects an independent
    draw."""
    s0, s1 = seed
    n = int(np.prod(shape))
    stream = jnp.asarray(stream).astype(jnp.uint32)
    i = jax.lax.iota(jnp.uint32, n)
    x = _hash32(i * jnp.uint32(0x9E3779B9) + s0)
    x = _hash32(x ^ (s1 + stream * jnp.uint32(0x632BE5AB)))
    x = _hash32(x + _hash32(stream ^ s0))
    u = (x >> 8).astype(jnp.float32) * jnp.float32(2.0 ** -24)
    return (low + (high - low) * u).reshape(shape)


def _normal(seed, stream, shape) -> Array:
    """Standard normal float32 (Box-Muller on two uniform draws)."""
    stream = jnp.asarray(stream).astype(jnp.uint32) * 2
    u1 = 1.0 - _uniform(seed, stream, shape)            # (0, 1]
    u2 = _uniform(seed, stream + 1, shape)
    return jnp.sqrt(-2.0 * jnp.log(u1)) * jnp.cos(2.0 * jnp.pi * u2)


def _tree_take(tree: Any, idx: Array, axis: int = 0) -> Any:
    return jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=axis), tree)


@dataclasses.dataclass(frozen=True)
class ShootingPlanner:
    """Batched shooting + CEM planner (see the module docstring).

    horizon: plan length H (test time may use a shorter H than training; same networks).
    num_candidates: candidate sequences per iteration (N).
    num_iters: iterations (1 = pure shooting; each further one is a CEM refit + resample).
    elite_frac: fraction of an iteration's candidates used to refit the CEM distribution.
    noise_std: std of the Gaussian noise on the actor's closed-loop proposals.
    actor_frac: fraction of iteration 0's candidates from the actor (+ noise); the rest (minus
        the backup candidate) are uniform in [-1, 1].
    gamma: discount of the objective.
    min_std: floor of the CEM std.
    check_horizon: backup horizon of the recoverability checks (None: ``env.backup_horizon``).
    continuous: certify in continuous time: every look-ahead step (from its predecessor on the
        candidate's trajectory) must pass `SafeEnv.is_safe_between`, and each look-ahead state is
        certified with ``certify_state(..., continuous=True)``.
    """

    horizon: int = 5
    num_candidates: int = 128
    num_iters: int = 2
    elite_frac: float = 0.1
    noise_std: float = 0.3
    actor_frac: float = 0.25
    gamma: float = 0.99
    min_std: float = 0.05
    check_horizon: int | None = None
    continuous: bool = False
    #: ``plan`` accepts ``disturbance=W`` (robust certification of the candidates)
    robust = True

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.num_candidates < 2:
            raise ValueError(f"num_candidates must be >= 2, got {self.num_candidates}")
        if self.num_iters < 1:
            raise ValueError(f"num_iters must be >= 1, got {self.num_iters}")
        if not 0.0 < self.elite_frac <= 1.0:
            raise ValueError(f"elite_frac must be in (0, 1], got {self.elite_frac}")
        if not 0.0 <= self.actor_frac <= 1.0:
            raise ValueError(f"actor_frac must be in [0, 1], got {self.actor_frac}")

    # ---- derived sizes ------------------------------------------------------------------
    @property
    def num_actor(self) -> int:
        """Actor candidates of iteration 0 (noise-free one included)."""
        return int(min(self.num_candidates - 1, max(0, round(self.actor_frac * self.num_candidates))))

    @property
    def num_elite(self) -> int:
        return int(max(1, round(self.elite_frac * self.num_candidates)))

    @property
    def states_per_call(self) -> int:
        """Candidate look-ahead states evaluated (and certified) per call."""
        return self.num_iters * self.num_candidates * self.horizon

    # ---- public API ---------------------------------------------------------------------
    def plan(self, env: SafeEnv, params: EnvParams, state: Any, q_fn, pi_fn,
             key: Array, disturbance=None) -> tuple[Array, PlanInfo]:
        """Plan from ``state``; returns ``(first action, PlanInfo)``. Pure and jitted.
        ``disturbance``: None, or the half widths ``W`` of a disturbance box (robust
        certification of the candidates, see the module docstring)."""
        action, info, _ = self.plan_detailed(env, params, state, q_fn, pi_fn, key, disturbance)
        return action, info

    def plan_detailed(self, env: SafeEnv, params: EnvParams, state: Any, q_fn, pi_fn,
                      key: Array, disturbance=None) -> tuple[Array, PlanInfo, dict]:
        """As `plan`, plus ``extras``: ``backup_states`` (backup steps simulated inside all the
        recoverability checks), and per iteration and candidate ``candidates`` (I, N, H, d),
        ``scores`` (I, N), ``valid`` (I, N), ``plan_lens`` (I, N)."""
        W = None
        if disturbance is not None:
            from dmps_jax.envs.robust import disturbance_box
            if self.continuous:
                raise ValueError("robust (disturbance) certification is sample-time only: "
                                 "continuous=True cannot be combined with a disturbance")
            W = disturbance_box(env, disturbance, params)
        return _plan_jit(self, env, params, state, q_fn, pi_fn, key, W)

    # ---- internals ----------------------------------------------------------------------
    def _evaluate(self, env, params, state, seqs, traj, q_fn, pi_fn, W=None):
        """Score N candidates. ``seqs`` (N, H, d); ``traj`` leaves (N, H + 1, ...) with
        ``traj[:, 0] == state``; ``W`` None or a disturbance box (robust certification of the
        look-ahead boxes). Returns (score, valid, plan_len, end_state, backup_steps)."""
        H, gamma = self.horizon, self.gamma
        n = seqs.shape[0]
        prev = jax.tree_util.tree_map(lambda x: x[:, :-1], traj)
        nxt = jax.tree_util.tree_map(lambda x: x[:, 1:], traj)
        rew, term = jax.vmap(jax.vmap(lambda s, a, s2: env.reward(s, a, s2, params)))(prev, seqs, nxt)
        rew = jnp.asarray(rew, jnp.float32)
        term = jnp.asarray(term, bool)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((n * H,) + x.shape[2:]), nxt)
        if W is None:
            rec = jax.vmap(lambda s: certify_state(env, params, s, self.check_horizon,
                                                   self.continuous))(flat)
        else:
            lo, hi = self._box_rollout(env, params, state, seqs, W)
            rec = jax.vmap(lambda a, b: certify_box(env, params, a, b, W, self.check_horizon))(
                lo, hi)
        cert = rec.certified.reshape(n, H)
        if self.continuous:
            flat_prev = jax.tree_util.tree_map(lambda x: x.reshape((n * H,) + x.shape[2:]), prev)
            between = jax.vmap(lambda s, s2: env.is_safe_between(s, s2, params))(flat_prev, flat)
            cert = cert & between.reshape(n, H)
        backup_steps = jnp.sum(rec.backup_steps)
        # alive[:, i]: no step before i terminated (i = 0..H)
        alive = jnp.concatenate(
            [jnp.ones((n, 1), bool), jnp.cumprod(~term, axis=1).astype(bool)], axis=1)
        ok = cert | ~alive[:, :-1]          # states after a terminating step do not matter
        plan_len = jnp.sum(jnp.cumprod(ok, axis=1), axis=1).astype(jnp.int32)
        valid = cert[:, 0]
        idx = jnp.arange(H)
        disc = gamma ** idx.astype(jnp.float32)
        use = (idx[None, :] < plan_len[:, None]) & alive[:, :-1]
        ret = jnp.sum(jnp.where(use, disc[None, :] * rew, 0.0), axis=1)
        end_state = jax.tree_util.tree_map(
            lambda x: jax.vmap(lambda xi, li: xi[li])(x, plan_len), traj)
        alive_end = jnp.take_along_axis(alive, plan_len[:, None], axis=1)[:, 0]

        def value(s):
            obs = env.observation(s, params)
            a = jnp.clip(jnp.asarray(pi_fn(obs), jnp.float32), -1.0, 1.0)
            return jnp.asarray(q_fn(obs, a), jnp.float32).reshape(())

        q = jax.vmap(value)(end_state)
        boot = jnp.where(alive_end, (gamma ** plan_len.astype(jnp.float32)) * q, 0.0)
        score = ret + boot
        return score, valid, plan_len, end_state, backup_steps

    def _box_rollout(self, env, params, state, seqs, W):
        """The look-ahead boxes of N sequences (N, H, d) under the disturbance ``W``: leaves
        (N * H, ...) of ``lo`` and ``hi``, ``X_1 .. X_H`` per candidate."""
        def one(seq):
            def body(box, a):
                box = env.box_step(box[0], box[1], a, W, params)
                return box, box
            _, tail = jax.lax.scan(body, (state, state), seq)
            return tail
        lo, hi = jax.vmap(one)(seqs)
        flat = lambda t: jax.tree_util.tree_map(  # noqa: E731
            lambda x: x.reshape((-1,) + x.shape[2:]), t)
        return flat(lo), flat(hi)

    def _rollout_open_loop(self, env, params, state, seqs):
        """Roll N open-loop sequences (N, H, d) out; returns traj leaves (N, H + 1, ...)."""
        def one(seq):
            def body(s, a):
                s2 = env.dynamics(s, a, params)
                return s2, s2
            _, tail = jax.lax.scan(body, state, seq)
            return tail
        tail = jax.vmap(one)(seqs)
        return _prepend(state, tail)

    def _initial_candidates(self, env, params, state, pi_fn, seed):
        """Iteration 0: backup (closed loop), actor (closed loop, noisy) and uniform sequences,
        rolled out in one scan. Returns (seqs (N, H, d), traj)."""
        H, N, d = self.horizon, self.num_candidates, env.action_dim
        na = self.num_actor
        nu = N - 1 - na
        noise = self.noise_std * _normal(seed, 0, (H, na, d))
        if na > 0:
            noise = noise.at[:, 0].set(0.0)  # the actor's own closed-loop plan
        unif = _uniform(seed, 0xFFFF, (H, nu, d), -1.0, 1.0)   # (normal draws use streams 2k, 2k+1)
        batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (N,) + jnp.shape(x)), state)

        def body(s, xs):
            eps, u = xs
            s_b = jax.tree_util.tree_map(lambda x: x[0], s)
            a_b = jnp.asarray(env.backup_action(s_b, params), jnp.float32)[None]
            parts = [a_b]
            if na > 0:
                s_a = jax.tree_util.tree_map(lambda x: x[1:1 + na], s)
                pi = jax.vmap(lambda si: sanitize_action(pi_fn(env.observation(si, params))))(s_a)
                parts.append(jnp.clip(pi + eps, -1.0, 1.0))
            if nu > 0:
                parts.append(u)
            a = jnp.concatenate(parts, axis=0)
            s2 = jax.vmap(lambda si, ai: env.dynamics(si, ai, params))(s, a)
            return s2, (a, s2)

        _, (acts, tail) = jax.lax.scan(body, batch, (noise, unif))
        seqs = jnp.swapaxes(acts, 0, 1)                                 # (N, H, d)
        tail = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), tail)
        return seqs, _prepend(state, tail)

    def _pick(self, score, valid):
        """Index of the best candidate and its rank (2 valid & finite, 1 valid, 0 invalid)."""
        vf = valid & jnp.isfinite(score)
        key = jnp.where(vf, score, -jnp.inf)
        idx = jnp.where(jnp.any(vf), jnp.argmax(key),
                        jnp.where(jnp.any(valid), jnp.argmax(valid), 0))
        rank = jnp.where(vf[idx], 2, jnp.where(valid[idx], 1, 0)).astype(jnp.int32)
        return idx.astype(jnp.int32), rank

    def _refit(self, seqs, score, valid, mean, std):
        """CEM refit on the valid, finite-score elites; keeps (mean, std) if there are none."""
        vf = valid & jnp.isfinite(score)
        key = jnp.where(vf, score, -jnp.inf)
        top_val, top_idx = jax.lax.top_k(key, self.num_elite)
        w = jnp.isfinite(top_val).astype(jnp.float32)
        elite = seqs[top_idx]                                           # (K, H, d)
        wsum = jnp.sum(w)
        wn = w / jnp.maximum(wsum, 1.0)
        new_mean = jnp.einsum("k,khd->hd", wn, elite)
        new_var = jnp.einsum("k,khd->hd", wn, (elite - new_mean) ** 2)
        new_std = jnp.maximum(jnp.sqrt(new_var), self.min_std)
        has = wsum > 0
        return jnp.where(has, new_mean, mean), jnp.where(has, new_std, std)


def _prepend(state: Any, tail: Any) -> Any:
    """traj[:, 0] = state, traj[:, 1:] = tail (leaves (N, H, ...))."""
    return jax.tree_util.tree_map(
        lambda s, t: jnp.concatenate(
            [jnp.broadcast_to(jnp.asarray(s, t.dtype), (t.shape[0], 1) + t.shape[2:]), t], axis=1),
        state, tail)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _plan_jit(planner: ShootingPlanner, env: SafeEnv, params: EnvParams, state: Any, q_fn, pi_fn,
              key: Array, W=None):
    P = planner
    H, N, d = P.horizon, P.num_candidates, env.action_dim
    seed = _seed_words(key)

    # iteration 0's candidates (backup, actor, uniform); later ones are sampled inside the scan,
    # so the evaluation (checks + networks) is traced and compiled once
    seqs0, traj0 = P._initial_candidates(env, params, state, pi_fn, seed)
    dummy_end = jax.tree_util.tree_map(lambda x: x[0, 0], traj0)
    best0 = dict(seq=seqs0[0], score=jnp.float32(-jnp.inf), rank=jnp.int32(-1),
                 plan_len=jnp.int32(0), end=dummy_end)
    mean0 = seqs0[0]                                 # fallback centre: the backup sequence
    std0 = jnp.full((H, d), P.noise_std, jnp.float32)

    def iteration(carry, it):
        seqs, traj, best, mean, std, num_cert, bsteps = carry
        sc, va, pl, es, bs = P._evaluate(env, params, state, seqs, traj, q_fn, pi_fn, W)
        i, r = P._pick(sc, va)
        better = (r > best["rank"]) | ((r == best["rank"]) & (r == 2) & (sc[i] > best["score"]))
        new = dict(seq=seqs[i], score=sc[i], rank=r, plan_len=pl[i], end=_tree_take(es, i))
        best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), new, best)
        mean, std = P._refit(seqs, sc, va, mean, std)
        # the next iteration's candidates: candidate 0 the CEM mean, the others mean + std * eps
        eps = _normal(seed, 1 + it, (N, H, d)).at[0].set(0.0)
        nxt = jnp.clip(mean[None] + std[None] * eps, -1.0, 1.0)
        nxt_traj = P._rollout_open_loop(env, params, state, nxt) if P.num_iters > 1 else traj
        carry = (nxt, nxt_traj, best, mean, std, num_cert + jnp.sum(va).astype(jnp.int32),
                 bsteps + bs)
        return carry, (seqs, sc, va, pl)

    carry = (seqs0, traj0, best0, mean0, std0, jnp.int32(0), jnp.int32(0))
    (_, _, best, _, _, num_cert, bsteps), hist = jax.lax.scan(
        iteration, carry, jnp.arange(P.num_iters, dtype=jnp.uint32))

    # pad the chosen plan past its certified prefix with the backup rolled out from s_L
    def pad_body(s, _):
        a = jnp.asarray(env.backup_action(s, params), jnp.float32)
        return env.dynamics(s, a, params), a

    _, pad = jax.lax.scan(pad_body, best["end"], None, length=H)
    L = best["plan_len"]
    steps = jnp.arange(H)
    padded = jnp.where((steps < L)[:, None], best["seq"],
                       pad[jnp.clip(steps - L, 0, H - 1)])
    action = best["seq"][0]          # the backup's first action when nothing is valid
    info = PlanInfo(
        plan=padded,
        plan_len=L.astype(jnp.int32),
        score=best["score"].astype(jnp.float32),
        num_certified=num_cert,
        num_candidates=jnp.int32(P.states_per_call),
        first_certified=best["rank"] > 0,
    )
    extras = dict(backup_states=bsteps.astype(jnp.int32), candidates=hist[0], scores=hist[1],
                  valid=hist[2], plan_lens=hist[3])
    return action, info, extras
