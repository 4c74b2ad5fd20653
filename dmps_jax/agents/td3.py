"""TD3 (Fujimoto et al. 2018) as pure functions, with the reference code's details.

- critic target ``y = r + gamma (1 - done) min(Q1'(s', a'), Q2'(s', a'))`` with
  ``a' = clip(pi'(s') + clip(N(0, target_noise), -noise_clip, noise_clip), -1, 1)``;
- both critics regress on ``y`` (MSE; one Adam on the stacked twin parameters is exactly two
  independent Adams, Adam being element-wise and the two losses touching disjoint parameters);
- actor loss ``-mean Q1(s, pi(s))`` with the freshly updated critic, on the same batch;
- policy delay: the actor and all three targets (polyak ``tau``) are updated on critic updates
  number 0, d, 2d, ... (the reference's ``num_updates % policy_delay == 0``).

`TD3` is a frozen (static, hashable) dataclass of hyper-parameters (its defaults are the paper's
and the only declaration of them: the trainer's config reads them from here); `TD3State` the
pytree. `TD3Learner` puts TD3 behind the trainer's `Learner` contract.
`TD3.update(state, batch, key, do_actor)` is one full update; ``do_actor`` may be traced (the
trainer derives it from the unbatched global step so that it stays a real ``cond``).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dmps_jax.agents import buffer as rb
from dmps_jax.agents.noise import KINDS
from dmps_jax.agents.learner import Learner, Mean, StepRecord, Storage
from dmps_jax.agents.noise import ExplorationNoise
from dmps_jax.hyperparams import param
from dmps_jax.agents.networks import (
    ActorApply, CriticApply, first_critic, init_actor, init_twin_critic, twin_q,
)


@struct.dataclass
class TD3State:
    actor: object            # actor parameters
    critic: object           # twin critic parameters (stacked, leading axis 2)
    actor_target: object
    critic_target: object
    actor_opt: object
    critic_opt: object


@dataclasses.dataclass(frozen=True)
class TD3Params:
    """TD3's hyper-parameters in a `dmps_jax.train.config.TrainConfig` (`dmps_jax.hyperparams`;
    defaults: the ``quick`` profile's, the reference's values; ``td3_unsafe_penalty`` and the
    exploration noise are also set per benchmark by the profiles)."""

    TITLE: ClassVar[str] = "learner: td3"
    batch_size: int = param(256, "TD3 minibatch size", ge=1)
    actor_lr: float = param(3e-4, "Adam learning rate of the actor", gt=0)
    critic_lr: float = param(3e-4, "Adam learning rate of the critics", gt=0)
    tau: float = param(0.005, "polyak rate of the target networks, in (0, 1]", gt=0, le=1)
    policy_delay: int = param(2, "critic updates per actor/target update", ge=1)
    target_noise: float = param(0.2, "std of the target policy smoothing noise", ge=0)
    target_noise_clip: float = param(0.5, "clip of the target policy smoothing noise", ge=0)
    exploration: str = param("gaussian", "ou (Ornstein-Uhlenbeck, never reset, advanced after "
                             "warm-up) or gaussian", choices=KINDS)
    exploration_sigma: float = param(0.2, "sigma of the exploration noise", ge=0)
    ou_theta: float = param(0.15, "OU mean-reversion rate theta", ge=0)
    ou_dt: float = param(0.01, "OU time step dt", gt=0)
    buffer_size: int = param(100_000, "replay buffer capacity (transitions per seed)", ge=1,
                             paper=1_000_000)
    td3_unsafe_penalty: float = param(-12.0, "td3 only: reward stored for a step that enters "
                                      "an unsafe state")
    bootstrap_timeouts: bool = param(True, "td3: true (the reference's MPS/DMPS trainers) "
                                     "stores a time-out as non-terminal, so its target "
                                     "bootstraps; false (the reference's unshielded TD3 "
                                     "trainer) stores it as terminal (docs/fidelity.md)")
    td3_clip_targets: bool = param(False, "td3, not the reference's: clip the critics' TD "
                                   "targets at the task's return bound "
                                   "(dmps_jax.train.health.return_bound; docs/fidelity.md), "
                                   "so the critic cannot learn values the task never pays")
    critic_bound: float | None = param(None, "td3: the critic health check's bound on the "
                                       "training batches' largest Q (None: the task's return "
                                       "bound, dmps_jax.train.health.return_bound); a chunk "
                                       "above it is flagged, warned of and counted")


@dataclasses.dataclass(frozen=True)
class TD3:
    obs_dim: int
    action_dim: int
    hidden: tuple = (256, 256)
    actor_lr: float = TD3Params.actor_lr
    critic_lr: float = TD3Params.critic_lr
    gamma: float = 0.99
    tau: float = TD3Params.tau
    policy_delay: int = TD3Params.policy_delay
    target_noise: float = TD3Params.target_noise
    target_noise_clip: float = TD3Params.target_noise_clip
    #: the largest TD target (None: unclipped, the reference's); `TD3Params.td3_clip_targets`
    target_max: float | None = None

    # ---- networks ---------------------------------------------------------------------------
    @property
    def actor_apply(self) -> ActorApply:
        return ActorApply(tuple(self.hidden), self.action_dim)

    @property
    def critic_apply(self) -> CriticApply:
        return CriticApply(tuple(self.hidden))

    def actor_opt(self):
        return optax.adam(self.actor_lr)

    def critic_opt(self):
        return optax.adam(self.critic_lr)

    def init(self, key) -> TD3State:
        ka, kc = jax.random.split(key)
        actor = init_actor(ka, self.hidden, self.obs_dim, self.action_dim)
        critic = init_twin_critic(kc, self.hidden, self.obs_dim, self.action_dim)
        return TD3State(
            actor=actor, critic=critic, actor_target=actor, critic_target=critic,
            actor_opt=self.actor_opt().init(actor), critic_opt=self.critic_opt().init(critic),
        )

    def act(self, state: TD3State, obs):
        """The deterministic policy ``pi(obs)`` in [-1, 1]^d."""
        return self.actor_apply(state.actor, obs)

    def q1(self, state: TD3State, obs, action):
        return self.critic_apply(first_critic(state.critic), obs, action)

    def pi_fn(self, state: TD3State) -> jax.tree_util.Partial:
        """``pi_fn(obs) -> action`` as a pytree (weights are leaves)."""
        return jax.tree_util.Partial(self.actor_apply, state.actor)

    def q_fn(self, state: TD3State) -> jax.tree_util.Partial:
        """``q_fn(obs, action) -> scalar``: the first critic, as a pytree."""
        return jax.tree_util.Partial(self.critic_apply, first_critic(state.critic))

    # ---- losses -----------------------------------------------------------------------------
    def critic_target_value(self, state: TD3State, batch, key):
        next_obs = batch["next_obs"]
        a = self.actor_apply(state.actor_target, next_obs)
        noise = jnp.clip(self.target_noise * jax.random.normal(key, a.shape, a.dtype),
                         -self.target_noise_clip, self.target_noise_clip)
        a = jnp.clip(a + noise, -1.0, 1.0)
        q = twin_q(self.hidden, state.critic_target, next_obs, a)
        target = batch["reward"] + self.gamma * (1.0 - batch["done"]) * jnp.min(q, axis=0)
        if self.target_max is not None:
            target = jnp.minimum(target, jnp.float32(self.target_max))
        return target

    def critic_loss(self, critic_params, batch, target):
        return self._critic_loss_and_q(critic_params, batch, target)[0]

    def _critic_loss_and_q(self, critic_params, batch, target):
        """``(loss, max of Q1 and Q2 over the batch)`` (the second for the health check)."""
        q = twin_q(self.hidden, critic_params, batch["obs"], batch["action"])   # (2, B)
        return jnp.sum(jnp.mean(jnp.square(q - target[None]), axis=1)), jnp.max(q)

    def actor_loss(self, actor_params, critic_params, batch):
        a = self.actor_apply(actor_params, batch["obs"])
        return -jnp.mean(self.critic_apply(first_critic(critic_params), batch["obs"], a))

    # ---- updates ----------------------------------------------------------------------------
    def update_critic(self, state: TD3State, batch, key):
        """One critic step; returns ``(state, loss)`` (loss = Q1 MSE + Q2 MSE)."""
        state, loss, _ = self.update_critic_q(state, batch, key)
        return state, loss

    def update_critic_q(self, state: TD3State, batch, key):
        """`update_critic` plus the largest Q1 / Q2 of the batch before the step."""
        target = jax.lax.stop_gradient(self.critic_target_value(state, batch, key))
        (loss, q_max), grads = jax.value_and_grad(self._critic_loss_and_q, has_aux=True)(
            state.critic, batch, target)
        updates, opt = self.critic_opt().update(grads, state.critic_opt, state.critic)
        return state.replace(critic=optax.apply_updates(state.critic, updates),
                             critic_opt=opt), loss, q_max

    def update_actor_and_targets(self, state: TD3State, batch):
        """One actor step, then polyak averaging of all targets; returns ``(state, loss)``."""
        loss, grads = jax.value_and_grad(self.actor_loss)(state.actor, state.critic, batch)
        updates, opt = self.actor_opt().update(grads, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, updates)
        tau = self.tau
        soft = lambda t, p: jax.tree_util.tree_map(lambda x, y: (1.0 - tau) * x + tau * y, t, p)
        return state.replace(
            actor=actor, actor_opt=opt,
            actor_target=soft(state.actor_target, actor),
            critic_target=soft(state.critic_target, state.critic),
        ), loss

    def update(self, state: TD3State, batch, key, do_actor):
        """Critic step, then (if ``do_actor``) actor step + targets.
        Returns ``(state, critic_loss, actor_loss)`` (actor_loss is 0 when skipped)."""
        return self.update_q(state, batch, key, do_actor)[:3]

    def update_q(self, state: TD3State, batch, key, do_actor):
        """`update` plus the batch's largest Q1 / Q2 (before the critic step)."""
        state, closs, q_max = self.update_critic_q(state, batch, key)
        state, aloss = jax.lax.cond(
            do_actor,
            lambda s: self.update_actor_and_targets(s, batch),
            lambda s: (s, jnp.zeros((), jnp.float32)),
            state)
        return state, closs, aloss, q_max


@dataclasses.dataclass(frozen=True)
class TD3Learner(Learner):
    """TD3 behind the `Learner` contract (off-policy: one env per seed, a replay `Storage`).

    Acting: uniform random actions in [-1, 1]^d while ``step < warmup_steps``, then
    ``clip(pi(obs) + noise, -1, 1)`` with the exploration ``noise`` (OU advanced only after
    warm-up, never reset). Recording (per step): on a shield trigger the synthetic transition
    ``(obs, proposed, trigger_penalty, 0, terminal)`` (the reference's way of teaching the actor
    what the shield rejects; masked out when nothing triggered), then, when the record carries
    ``actor_triggered`` (``trigger_penalty_on = "proposal+actor"``), the same transition on the
    deterministic action ``(obs, actor_action, trigger_penalty, 0, terminal)`` where the shield
    would reject that action, then the executed transition
    ``(obs, action, reward, next_obs, terminated)``, whose reward is ``unsafe_penalty`` on a step
    with cost (entering an unsafe state) when ``unsafe_penalty`` is not None (the paper's
    unshielded TD3; shielded runs pass None), and whose ``terminated`` also covers a time-out
    when ``bootstrap_timeouts`` is False. Updating: ``update_every`` TD3 updates of
    ``batch_size`` transitions sampled uniformly from the store; the actor and targets update on
    update numbers 0, d, 2d, ... counted over the whole run (``phase * update_every + i``).
    """

    td3: TD3
    noise: ExplorationNoise
    batch_size: int
    update_every: int
    warmup_steps: int
    trigger_penalty: float
    unsafe_penalty: float | None = None
    #: False: a time-out (``truncated``) is stored as terminal, no bootstrap (the reference's
    #: unshielded ``td3_trainer.py`` stores ``done``); True: only success is terminal (its
    #: ``mcts_trainer.py`` / ``mps_trainer.py``: ``terminated = done and ep_len < max_ep_len``)
    bootstrap_timeouts: bool = True
    num_envs: None = None

    num_act_keys: ClassVar[int] = 2
    #: ``q_max``: the largest Q1 / Q2 over the training batches of one update phase (the
    #: critic health check, docs/fidelity.md), averaged over the chunk's phases
    metric_names: ClassVar[tuple[str, ...]] = ("critic_loss", "actor_loss", "q_max")

    @property
    def obs_dim(self) -> int:
        return self.td3.obs_dim

    @property
    def action_dim(self) -> int:
        return self.td3.action_dim

    def init(self, key) -> TD3State:
        return self.td3.init(key)

    def init_explore(self) -> jax.Array:
        return self.noise.init(self.td3.action_dim)

    def act(self, state: TD3State, explore, obs, keys, step):
        k_rand, k_noise = keys[0], keys[1]
        warm = step < self.warmup_steps
        pi = self.td3.act(state, obs)
        noise, noise_state = self.noise.sample(explore, k_noise)
        explore_action = jnp.clip(pi + noise, -1.0, 1.0)
        random = jax.random.uniform(k_rand, (self.td3.action_dim,), jnp.float32, -1.0, 1.0)
        proposed = jnp.where(warm, random, explore_action)
        return proposed, jnp.where(warm, explore, noise_state), {}

    def actor_fn(self, state: TD3State) -> jax.tree_util.Partial:
        return self.td3.pi_fn(state)

    def critic_fn(self, state: TD3State) -> jax.tree_util.Partial:
        return self.td3.q_fn(state)

    def record(self, storage: Storage, store, record: StepRecord):
        penalty = record.replace(action=record.proposed,
                                 reward=jnp.float32(self.trigger_penalty),
                                 next_obs=jnp.zeros_like(record.obs),
                                 terminated=jnp.ones((), bool))
        store = storage.add(store, penalty, mask=record.triggered)
        if record.actor_triggered is not None:
            store = storage.add(store, penalty.replace(action=record.actor_action),
                                mask=record.actor_triggered)
        reward = record.reward
        if self.unsafe_penalty is not None:
            reward = jnp.where(record.cost > 0, jnp.float32(self.unsafe_penalty), reward)
        record = record.replace(reward=reward)
        if not self.bootstrap_timeouts:
            record = record.replace(terminated=record.terminated | record.truncated)
        return storage.add(store, record)

    def update(self, storage: Storage, store, state: TD3State, key, phase):
        first = phase * self.update_every

        def one(carry, i):
            state, closs, aloss, n_actor, q_max = carry
            k_sample, k_target = jax.random.split(jax.random.fold_in(key, i))
            batch = rb.sample(store, k_sample, self.batch_size)
            do_actor = (first + i) % self.td3.policy_delay == 0    # unbatched
            state, c, a, q = self.td3.update_q(state, batch, k_target, do_actor)
            return (state, closs + c, aloss + a, n_actor + do_actor.astype(jnp.int32),
                    jnp.maximum(q_max, q)), None

        init = (state, jnp.float32(0.0), jnp.float32(0.0), jnp.int32(0), jnp.float32(-jnp.inf))
        (state, closs, aloss, n_actor, q_max), _ = jax.lax.scan(one, init,
                                                                jnp.arange(self.update_every))
        return state, store, {"critic_loss": Mean(closs, jnp.int32(self.update_every)),
                              "actor_loss": Mean(aloss, n_actor),
                              "q_max": Mean(q_max, jnp.int32(1))}
