"""The on-policy learners' shared parts: the Gaussian actor-critic `OnPolicy` (PPO and CPO
subclass it), its state, the config section `OnPolicyParams`, and `OnPolicyLearner`, the trainer's
learner contract around any of them.

Policy: a Gaussian ``N(mu(obs), diag(exp(log_std)^2))`` with a state-independent, learned
log-std (OmniSafe's ``gaussian_learning`` actor), NOT squashed: the sample is stored with its
log-probability and the env clips it to [-1, 1] (`dmps_jax.envs.sanitize_action`), so the
log-probabilities stay exact and cheap (no tanh Jacobian). The deterministic action (the mean,
clipped to [-1, 1]) is what evaluation and a shield's proposal use. Critics: a reward value
``V(obs)`` and a cost value ``V_C(obs)`` (same architecture). Observations are normalised by
running statistics (`dmps_jax.agents.normalizer`) that are frozen during a rollout and its update
and refreshed with the rollout's observations at the end of the update, so the stored
log-probabilities are exactly those the update's "old" policy gives.

Safety cost: the trainer writes ``cost = 1.0`` for a step whose next state is unsafe
(``info["unsafe"]``); episode costs are counted by `dmps_jax.agents.rollout`; rewards carry no
penalty. ``cost_limit`` is per episode.

The learners: `dmps_jax.agents.ppo` (PPO, PPO-Lagrangian), `dmps_jax.agents.cpo` (CPO). All
hyper-parameter defaults and their sources: ``docs/learners.md``. Everything is pure and
jittable; vmap `init` / `update` over seeds.
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dmps_jax.agents.learner import Learner, Mean
from dmps_jax.agents.networks import (
    GaussianMeanApply, ValueApply, init_gaussian_actor, init_value,
)
from dmps_jax.agents.normalizer import Normalized, ObsStats, init_stats, normalize, update_stats
from dmps_jax.agents.rollout import (
    Rollout, RolloutStorage, clear, gae, mean_episode_cost, normalize_advantage,
)
from dmps_jax.hyperparams import param

_LOG_2PI = math.log(2.0 * math.pi)


# ---- diagonal Gaussian with a state-independent log-std ---------------------------------------
def gaussian_logp(mean, log_std, action):
    """log N(action; mean, exp(log_std)^2), summed over the last axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q):
    """KL(p || q) of two diagonal Gaussians, summed over the last axis."""
    var_p, var_q = jnp.exp(2.0 * log_std_p), jnp.exp(2.0 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + (var_p + jnp.square(mean_p - mean_q)) / (2.0 * var_q)
                   - 0.5, axis=-1)


@dataclasses.dataclass(frozen=True)
class DeterministicPolicy:
    """``DeterministicPolicy(hidden, action_dim)(actor_params, obs) = clip(mu(obs), -1, 1)``
    (observations already normalised: wrap in `Normalized`); hashable by value."""

    hidden: tuple
    action_dim: int

    def __call__(self, params, obs):
        return jnp.clip(GaussianMeanApply(self.hidden, self.action_dim)(params, obs), -1.0, 1.0)


# ---- state and diagnostics ----------------------------------------------------------------------
@struct.dataclass
class OnPolicyState:
    actor: dict              # {"mean": MLP params, "log_std": (action_dim,)}
    critics: object          # value networks stacked on a leading axis K: [V] (plain PPO) or
                             # [V, V_C] (reward, cost): one batched network, two critics
    actor_opt: object        # Adam state (None for CPO, whose actor step is not gradient descent)
    critics_opt: object      # Adam state of the critics (rows of the raveled stack)
    obs_stats: ObsStats
    lagrange: object         # LagrangeState (PPO-Lag) or None
    ep_cost: jax.Array       # () latest mean episode cost measured (0 before any episode ended)
    ep_cost_seen: jax.Array  # () bool: an episode has ended at some update
    updates: jax.Array       # () int32: updates done (drives the actor's linear LR decay)


@struct.dataclass
class UpdateInfo:
    """Scalars of one update; the same fields for every on-policy learner (NaN / -1 where a
    field does not apply)."""

    actor_loss: jax.Array       # surrogate loss (PPO: clipped, mean over active epochs)
    value_loss: jax.Array       # reward critic MSE (mean over critic steps)
    cost_value_loss: jax.Array  # cost critic MSE (NaN for plain PPO)
    kl: jax.Array               # KL(old || new) on the whole batch after the update
    entropy: jax.Array          # policy entropy after the update
    epochs: jax.Array           # PPO epochs actually run (KL early stop); CPO: critic epochs
    multiplier: jax.Array       # PPO-Lag's lambda after its update (NaN otherwise)
    ep_cost: jax.Array          # the mean episode cost the update used
    cpo_case: jax.Array         # CPO's optimisation case 0..4 (-1 otherwise)
    accept_step: jax.Array      # CPO's accepted line-search step (1-based, 0: none; -1 otherwise)


def _ravel_rows(tree):
    """``(flat (K, P), unravel)`` for a pytree whose leaves share a leading axis ``K``."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    k = leaves[0].shape[0]
    sizes = [math.prod(x.shape[1:]) for x in leaves]
    flat = jnp.concatenate([x.reshape(k, -1) for x in leaves], axis=1)

    def unravel(f):
        out, start = [], 0
        for x, n in zip(leaves, sizes):
            out.append(f[:, start:start + n].reshape(x.shape))
            start += n
        return jax.tree_util.tree_unflatten(treedef, out)

    return flat, unravel


def _adam_init(rows_tree):
    """Adam state of a stack of networks (`_descend`)."""
    return optax.scale_by_adam().init(_ravel_rows(rows_tree)[0])


def _descend(rows_tree, opt_state, grads, lr, max_grad_norm):
    """One step for each network of a stack (leading axis ``K``): its gradient clipped to a
    global norm of ``max_grad_norm`` (per network, as ``clip_grad_norm_`` per optimiser in
    OmniSafe), then Adam, then ``- lr * update``. Raveled into one ``(K, P)`` array: the same
    numbers as leaf by leaf and network by network (Adam is element-wise), in far fewer XLA
    ops."""
    flat, unravel = _ravel_rows(rows_tree)
    g = _ravel_rows(grads)[0]
    norm = jnp.sqrt(jnp.sum(jnp.square(g), axis=1, keepdims=True))
    g = jnp.where(norm < max_grad_norm, g, g * (max_grad_norm / norm))
    upd, opt_state = optax.scale_by_adam().update(g, opt_state, flat)
    return unravel(flat - lr * upd), opt_state


def _stack1(tree):
    return jax.tree_util.tree_map(lambda x: x[None], tree)


def _unstack1(tree):
    return jax.tree_util.tree_map(lambda x: x[0], tree)


def _select(pred, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


@dataclasses.dataclass(frozen=True)
class OnPolicyParams:
    """The on-policy learners' hyper-parameters in a `dmps_jax.train.config.TrainConfig`
    (`dmps_jax.hyperparams`): None leaves the learner's own default (`PPO`, `CPO`: OmniSafe's,
    ``docs/learners.md``); ``target`` names the learner's field each one sets, and a learner
    without that field refuses it (`dmps_jax.train.registry.build_on_policy`)."""

    TITLE: ClassVar[str] = "learner: ppo, ppo-lag, cpo"
    ppo_actor_lr: float | None = param(None, "on-policy: actor learning rate (None: the "
                                       "learner's default)", gt=0, target="actor_lr")
    ppo_critic_lr: float | None = param(None, "on-policy: critic learning rate (None: the "
                                        "learner's default)", gt=0, target="critic_lr")
    ppo_lam: float | None = param(None, "on-policy: GAE lambda (None: the learner's default)",
                                  ge=0, le=1, target="lam")
    ppo_update_epochs: int | None = param(None, "on-policy: epochs per update (None: the "
                                          "learner's default)", ge=1, target="update_epochs")
    ppo_minibatch_size: int | None = param(None, "on-policy: minibatch size (None: the "
                                           "learner's default)", ge=1,
                                           target="minibatch_size")
    ppo_clip: float | None = param(None, "ppo / ppo-lag: surrogate clip epsilon (None: the "
                                   "learner's default)", target="clip")
    ppo_target_kl: float | None = param(None, "on-policy: KL early-stop / trust-region size "
                                        "(None: the default)", target="target_kl")
    ppo_entropy_coef: float | None = param(None, "ppo / ppo-lag: entropy bonus (None: the "
                                           "learner's default)", target="entropy_coef")
    ppo_max_grad_norm: float | None = param(None, "on-policy: gradient clip norm (None: the "
                                            "learner's default)", target="max_grad_norm")
    cost_limit: float | None = param(None, "ppo-lag / cpo: per-episode safety cost limit "
                                     "(None: the learner's default)", target="cost_limit")
    lagrange_multiplier_init: float | None = param(None, "ppo-lag: initial multiplier (None: "
                                                   "the learner's default)",
                                                   target="multiplier_init")
    lagrange_lr: float | None = param(None, "ppo-lag: multiplier learning rate (None: the "
                                      "learner's default)", target="lambda_lr")
    cpo_cg_iters: int | None = param(None, "cpo: conjugate-gradient iterations (None: the "
                                     "learner's default)", ge=1, target="cg_iters")
    cpo_cg_damping: float | None = param(None, "cpo: Fisher damping (None: the learner's "
                                         "default)", target="cg_damping")
    cpo_line_search_steps: int | None = param(None, "cpo: backtracking steps (None: the "
                                              "learner's default)", ge=1,
                                              target="line_search_steps")
    cpo_line_search_decay: float | None = param(None, "cpo: backtracking factor (None: the "
                                                "learner's default)",
                                                target="line_search_decay")


# ---- shared actor-critic ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class OnPolicy:
    """Shared parts of the on-policy learners (hyper-parameters are static, hashable)."""

    obs_dim: int
    action_dim: int
    hidden: tuple = (64, 64)
    gamma: float = 0.99
    lam: float = 0.95
    cost_gamma: float = 0.99
    cost_lam: float = 0.95
    critic_lr: float = 3e-4
    critic_norm_coef: float = 0.001
    max_grad_norm: float = 40.0
    obs_normalize: bool = True
    update_epochs: int = 40
    minibatch_size: int = 64
    cost_limit: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        for name in ("obs_dim", "action_dim", "update_epochs", "minibatch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{type(self).__name__}: {name} must be >= 1, "
                                 f"got {getattr(self, name)}")
        for name in ("gamma", "lam", "cost_gamma", "cost_lam"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"{type(self).__name__}: {name} must be in [0, 1], "
                                 f"got {getattr(self, name)}")
        for name in ("critic_lr", "max_grad_norm"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"{type(self).__name__}: {name} must be > 0, "
                                 f"got {getattr(self, name)}")
        if not float(self.cost_limit) >= 0.0:
            raise ValueError(f"{type(self).__name__}: cost_limit must be >= 0, "
                             f"got {self.cost_limit}")

    # -- what differs between learners ------------------------------------------------------
    @property
    def use_cost(self) -> bool:
        """Whether the learner trains a cost critic and reads episode costs."""
        return True

    @property
    def num_critics(self) -> int:
        return 2 if self.use_cost else 1

    def _actor_opt_init(self, actor):
        return _adam_init(_stack1(actor))

    def _lagrange_init(self):
        return None

    # -- networks ---------------------------------------------------------------------------
    @property
    def mean_apply(self) -> GaussianMeanApply:
        return GaussianMeanApply(self.hidden, self.action_dim)

    @property
    def value_apply(self) -> ValueApply:
        return ValueApply(self.hidden)

    def init(self, key) -> OnPolicyState:
        ka, kv = jax.random.split(key)
        actor = init_gaussian_actor(ka, self.hidden, self.obs_dim, self.action_dim)
        critics = init_value(kv, self.hidden, self.obs_dim, stack=self.num_critics)
        return OnPolicyState(
            actor=actor, critics=critics, actor_opt=self._actor_opt_init(actor),
            critics_opt=_adam_init(critics),
            obs_stats=init_stats(self.obs_dim), lagrange=self._lagrange_init(),
            ep_cost=jnp.float32(0.0), ep_cost_seen=jnp.array(False), updates=jnp.int32(0))

    def _norm(self, state: OnPolicyState, obs):
        return normalize(state.obs_stats, obs) if self.obs_normalize else obs

    def _stats(self, state: OnPolicyState):
        return state.obs_stats if self.obs_normalize else None

    def act(self, state: OnPolicyState, obs, key):
        """A stochastic action and its log-probability: ``(action, logp)``, ``action`` of shape
        ``obs.shape[:-1] + (action_dim,)``, NOT clipped (store it as is; the env clips)."""
        mean = self.mean_apply(state.actor, self._norm(state, obs))
        log_std = state.actor["log_std"]
        action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
        return action, gaussian_logp(mean, log_std, action)

    def value(self, state: OnPolicyState, obs):
        return self.value_fn(state)(obs)

    def cost_value(self, state: OnPolicyState, obs):
        """``V_C(obs)`` (learners with a cost critic)."""
        cost = jax.tree_util.tree_map(lambda x: x[1], state.critics)
        return self.value_apply(cost, self._norm(state, obs))

    def _values(self, critics, obs):
        """All critics at once: shape ``(K,) + obs.shape[:-1]``."""
        return jax.vmap(self.value_apply, in_axes=(0, None))(critics, obs)

    def pi_fn(self, state: OnPolicyState) -> jax.tree_util.Partial:
        """``pi_fn(obs) -> clip(mean, -1, 1)`` as a pytree (weights and obs stats are leaves)."""
        return jax.tree_util.Partial(
            Normalized(DeterministicPolicy(self.hidden, self.action_dim)),
            (state.actor, self._stats(state)))

    def value_fn(self, state: OnPolicyState) -> jax.tree_util.Partial:
        """``value_fn(obs) -> V(obs)`` as a pytree: what the DMPS planner scores look-aheads with
        (the trainer wraps it as a critic that ignores the action)."""
        return jax.tree_util.Partial(Normalized(self.value_apply),
                                     (_unstack1(state.critics), self._stats(state)))

    # -- the update's shared parts ----------------------------------------------------------
    def _episode_cost(self, state: OnPolicyState, rollout: Rollout):
        jc, any_done = mean_episode_cost(rollout)
        return jnp.where(any_done, jc, state.ep_cost), state.ep_cost_seen | any_done

    def _prepare(self, state: OnPolicyState, rollout: Rollout):
        """Values, GAE and normalised advantages, flattened to ``B = T * N`` samples."""
        n = rollout.reward.shape[0] * rollout.reward.shape[1]
        if n < self.minibatch_size:
            raise ValueError(f"{type(self).__name__}: the rollout's T * N = {n} samples must be "
                             f"at least minibatch_size = {self.minibatch_size}")
        obs, next_obs = self._norm(state, rollout.obs), self._norm(state, rollout.next_obs)
        vals = self._values(state.critics, jnp.stack([obs, next_obs]))   # (K, 2, T, N)
        v, nv = vals[:, 0], vals[:, 1]                                    # V(s), V(s') per critic
        adv_r, ret_r = gae(rollout.reward, v[0], nv[0], rollout.terminated, rollout.truncated,
                           self.gamma, self.lam)
        flat = lambda x: jnp.reshape(x, (-1,) + x.shape[2:])
        batch = {"obs": flat(obs), "action": flat(rollout.action), "logp": flat(rollout.logp),
                 "adv_r": normalize_advantage(flat(adv_r)), "ret_r": flat(ret_r)}
        if self.use_cost:
            adv_c, ret_c = gae(rollout.cost, v[1], nv[1], rollout.terminated,
                               rollout.truncated, self.cost_gamma, self.cost_lam)
            batch["adv_c"] = normalize_advantage(flat(adv_c), center_only=True)
            batch["ret_c"] = flat(ret_c)
        return batch

    def _critics_loss(self, critics, obs, targets):
        """``sum_k (MSE_k + critic_norm_coef * |params_k|^2)`` and the MSEs ``(K,)``; the
        critics' parameters are disjoint, so each gets the gradient of its own loss."""
        mse = jnp.mean(jnp.square(self._values(critics, obs) - targets), axis=1)
        sq = sum(jnp.sum(jnp.square(x).reshape(x.shape[0], -1), axis=1)
                 for x in jax.tree_util.tree_leaves(critics))
        return jnp.sum(mse + self.critic_norm_coef * sq), mse

    def _critics_step(self, state: OnPolicyState, mb):
        """One step of every critic on a minibatch: ``(state, reward MSE, cost MSE or NaN)``."""
        targets = jnp.stack([mb["ret_r"], mb["ret_c"]]) if self.use_cost else mb["ret_r"][None]
        (_, mse), grads = jax.value_and_grad(self._critics_loss, has_aux=True)(
            state.critics, mb["obs"], targets)
        critics, opt = _descend(state.critics, state.critics_opt, grads, self.critic_lr,
                                self.max_grad_norm)
        closs = mse[1] if self.use_cost else jnp.float32(jnp.nan)
        return state.replace(critics=critics, critics_opt=opt), mse[0], closs

    def _minibatches(self, key, n: int):
        """``(n // m, m)`` indices: a random permutation of ``range(n)`` cut into minibatches of
        ``m``; when ``m`` does not divide ``n``, the permutation's last ``n % m`` samples sit
        this epoch out (a fresh permutation every epoch, so every sample is equally likely to;
        OmniSafe's DataLoader keeps them as a smaller last minibatch instead, which fixed
        shapes cannot). When ``m`` divides ``n`` this is the whole permutation."""
        m = self.minibatch_size
        perm = jnp.argsort(jax.random.uniform(key, (n,)))
        return jnp.reshape(perm[:(n // m) * m], (n // m, m))

    def _finish(self, state: OnPolicyState, rollout: Rollout, ep_cost, seen) -> OnPolicyState:
        stats = update_stats(state.obs_stats, rollout.obs) if self.obs_normalize \
            else state.obs_stats
        return state.replace(obs_stats=stats, ep_cost=ep_cost, ep_cost_seen=seen,
                             updates=state.updates + 1)




# ---- behind the trainer's learner contract ----------------------------------------------------
@dataclasses.dataclass(frozen=True)
class IgnoreAction:
    """``IgnoreAction(value)(params, obs, action) = value(params, obs)``: a state value as the
    ``critic(obs, action)`` the DMPS planner scores its look-aheads with."""

    value: object

    def __call__(self, params, obs, action):
        del action
        return self.value(params, obs)


#: the `UpdateInfo` fields reported per chunk, as (metric name, field)
_METRICS = (("actor_loss", "actor_loss"), ("value_loss", "value_loss"),
            ("cost_value_loss", "cost_value_loss"), ("kl", "kl"), ("entropy", "entropy"),
            ("update_epochs", "epochs"), ("lagrange_multiplier", "multiplier"),
            ("episode_cost", "ep_cost"), ("cpo_case", "cpo_case"),
            ("line_search_step", "accept_step"))


@dataclasses.dataclass(frozen=True)
class OnPolicyLearner(Learner):
    """A `PPO` (plain or Lagrangian) or `dmps_jax.agents.cpo.CPO` behind the trainer's
    `Learner` contract: ``num_envs`` envs per seed, one update per rollout of ``num_steps``
    steps per env (``update_every = num_steps``, no warm-up), its experience in a
    `dmps_jax.agents.rollout.RolloutStorage` of the same size (`storage`).

    Acting: the Gaussian sample (unclipped; the shield or the env clips it) with its
    log-probability in ``extras["logp"]``. ``actor_fn``: the clipped mean. ``critic_fn``:
    ``V(obs)``, ignoring the action (``docs/learners.md``: why V for DMPS with on-policy
    learners). Metrics (a `Mean` each, count 0 where a learner has no such number): see
    ``metric_names``."""

    algo: OnPolicy
    num_envs: int
    num_steps: int
    warmup_steps: int = 0

    num_act_keys: ClassVar[int] = 1
    metric_names: ClassVar[tuple[str, ...]] = tuple(name for name, _ in _METRICS)

    def __post_init__(self):
        if int(self.num_envs) < 1 or int(self.num_steps) < 1:
            raise ValueError(f"OnPolicyLearner: num_envs and num_steps must be >= 1, got "
                             f"{self.num_envs}, {self.num_steps}")
        if int(self.num_envs) * int(self.num_steps) < self.algo.minibatch_size:
            raise ValueError(
                f"OnPolicyLearner: num_envs * num_steps = {self.num_envs * self.num_steps} "
                f"must be at least minibatch_size = {self.algo.minibatch_size}")
        if int(self.warmup_steps) != 0:
            raise ValueError("OnPolicyLearner: warmup_steps must be 0 (every rollout is "
                             "on-policy)")

    @property
    def obs_dim(self) -> int:
        return self.algo.obs_dim

    @property
    def action_dim(self) -> int:
        return self.algo.action_dim

    @property
    def update_every(self) -> int:
        return int(self.num_steps)

    def storage(self) -> RolloutStorage:
        """The `Storage` this learner's updates expect."""
        return RolloutStorage(int(self.num_steps), int(self.num_envs))

    def init(self, key) -> OnPolicyState:
        return self.algo.init(key)

    def act(self, state: OnPolicyState, explore, obs, keys, step):
        action, logp = self.algo.act(state, obs, keys[0])
        return action, explore, {"logp": logp}

    def actor_fn(self, state: OnPolicyState) -> jax.tree_util.Partial:
        return self.algo.pi_fn(state)

    def critic_fn(self, state: OnPolicyState) -> jax.tree_util.Partial:
        v = self.algo.value_fn(state)
        return jax.tree_util.Partial(IgnoreAction(v.func), *v.args)

    def update(self, storage, store: Rollout, state: OnPolicyState, key, phase):
        del storage, phase
        state, info = self.algo.update(state, store, key)
        metrics = {}
        for name, field in _METRICS:
            v = jnp.asarray(getattr(info, field), jnp.float32)
            known = jnp.isfinite(v) & (v >= 0 if field in ("cpo_case", "accept_step") else True)
            metrics[name] = Mean(jnp.where(known, v, 0.0), known.astype(jnp.int32))
        return state, clear(store), metrics

