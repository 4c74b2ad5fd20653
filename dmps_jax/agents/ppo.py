"""PPO and PPO-Lagrangian on the shared on-policy actor-critic (`dmps_jax.agents.on_policy`).

`PPO` (``lagrangian=False``: plain PPO, no cost critic; ``lagrangian=True``: PPO-Lagrangian):
the multiplier is updated first from the mean episode cost (`dmps_jax.agents.lagrange`), then
``update_epochs`` epochs of shuffled minibatches, each minibatch one step of the reward critic,
the cost critic and the actor (OmniSafe's order), on the clipped surrogate with the advantage
``(A_R - lambda A_C) / (1 + lambda)``; after each epoch the KL(old || new) on the whole batch is
measured and, above ``target_kl``, the remaining epochs are skipped (masked, fixed shapes).
CPO (`dmps_jax.agents.cpo`) shares everything but the actor step.

All hyper-parameter defaults and their sources: ``docs/learners.md``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dmps_jax.agents.lagrange import Lagrange
from dmps_jax.agents.on_policy import (  # the base's update helpers, shared with PPO
    OnPolicy, OnPolicyState, UpdateInfo, _descend, _select, _stack1, _unstack1, gaussian_entropy,
    gaussian_kl, gaussian_logp,
)
from dmps_jax.agents.rollout import Rollout


@dataclasses.dataclass(frozen=True)
class PPO(OnPolicy):
    """PPO (Schulman et al. 2017) with the clipped surrogate; ``lagrangian=True`` is
    PPO-Lagrangian (Ray et al. 2019, OmniSafe's ``PPOLag``). ``total_updates > 0`` decays the
    actor's learning rate linearly to 0 over that many updates (OmniSafe's ``linear_lr_decay``);
    0 keeps it constant."""

    actor_lr: float = 3e-4
    clip: float = 0.2
    target_kl: float = 0.02
    kl_early_stop: bool = True
    entropy_coef: float = 0.0
    lagrangian: bool = False
    multiplier_init: float = 0.001
    lambda_lr: float = 0.035
    total_updates: int = 0

    def __post_init__(self):
        super().__post_init__()
        if not float(self.actor_lr) > 0.0:
            raise ValueError(f"PPO: actor_lr must be > 0, got {self.actor_lr}")
        if not 0.0 < float(self.clip) < 1.0:
            raise ValueError(f"PPO: clip must be in (0, 1), got {self.clip}")
        if not float(self.target_kl) > 0.0:
            raise ValueError(f"PPO: target_kl must be > 0, got {self.target_kl}")
        if int(self.total_updates) < 0:
            raise ValueError(f"PPO: total_updates must be >= 0, got {self.total_updates}")
        self.lagrange  # validates cost_limit / lambda_lr

    @property
    def use_cost(self) -> bool:
        return bool(self.lagrangian)

    @property
    def lagrange(self) -> Lagrange:
        return Lagrange(self.cost_limit, self.multiplier_init, self.lambda_lr)

    def _lagrange_init(self):
        return self.lagrange.init() if self.lagrangian else None

    def actor_loss(self, actor, mb, adv):
        """Clipped surrogate ``-mean(min(rho A, clip(rho, 1 -+ eps) A)) - c_ent H``."""
        logp = gaussian_logp(self.mean_apply(actor, mb["obs"]), actor["log_std"], mb["action"])
        ratio = jnp.exp(logp - mb["logp"])
        clipped = jnp.clip(ratio, 1.0 - self.clip, 1.0 + self.clip)
        loss = -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))
        return loss - self.entropy_coef * gaussian_entropy(actor["log_std"])

    def actor_lr_at(self, updates):
        if self.total_updates <= 0:
            return jnp.float32(self.actor_lr)
        frac = jnp.maximum(1.0 - updates.astype(jnp.float32) / self.total_updates, 0.0)
        return self.actor_lr * frac

    def update(self, state: OnPolicyState, rollout: Rollout, key):
        """One PPO(-Lag) update on a full rollout: ``(state, UpdateInfo)``."""
        batch = self._prepare(state, rollout)
        ep_cost, seen = self._episode_cost(state, rollout)
        multiplier = jnp.float32(jnp.nan)
        adv = batch["adv_r"]
        if self.lagrangian:
            lag = self.lagrange.update(state.lagrange, ep_cost, seen)
            state = state.replace(lagrange=lag)
            multiplier = lag.multiplier
            adv = (adv - multiplier * batch["adv_c"]) / (1.0 + multiplier)
        keep = ("obs", "action", "logp", "ret_r") + (("ret_c",) if self.use_cost else ())
        batch = dict({k: batch[k] for k in keep}, adv=adv)    # what the minibatches read
        n = batch["logp"].shape[0]
        lr = self.actor_lr_at(state.updates)
        old_mean, old_log_std = self.mean_apply(state.actor, batch["obs"]), state.actor["log_std"]

        def kl_to_old(actor):
            return jnp.mean(gaussian_kl(old_mean, old_log_std,
                                        self.mean_apply(actor, batch["obs"]), actor["log_std"]))

        def minibatch(s, idx):
            mb = jax.tree_util.tree_map(lambda x: x[idx], batch)
            s, vloss, closs = self._critics_step(s, mb)
            aloss, grads = jax.value_and_grad(self.actor_loss)(s.actor, mb, mb["adv"])
            actor, aopt = _descend(_stack1(s.actor), s.actor_opt, _stack1(grads), lr,
                                   self.max_grad_norm)
            return s.replace(actor=_unstack1(actor), actor_opt=aopt), (aloss, vloss, closs)

        def epoch(carry, k):
            s, active, kl = carry
            new, losses = jax.lax.scan(minibatch, s, self._minibatches(k, n))
            new_kl = kl_to_old(new.actor)
            s, kl = _select(active, new, s), jnp.where(active, new_kl, kl)
            stop = self.kl_early_stop & (new_kl > self.target_kl)
            return (s, active & ~stop, kl), (jax.tree_util.tree_map(jnp.mean, losses), active)

        keys = jax.random.split(key, self.update_epochs)
        (state, _, kl), ((aloss, vloss, closs), ran) = jax.lax.scan(
            epoch, (state, jnp.array(True), jnp.float32(0.0)), keys)
        w = ran.astype(jnp.float32) / jnp.sum(ran)
        info = UpdateInfo(
            actor_loss=jnp.sum(w * aloss), value_loss=jnp.sum(w * vloss),
            cost_value_loss=jnp.sum(w * closs), kl=kl,
            entropy=gaussian_entropy(state.actor["log_std"]),
            epochs=jnp.sum(ran).astype(jnp.int32), multiplier=multiplier, ep_cost=ep_cost,
            cpo_case=jnp.int32(-1), accept_step=jnp.int32(-1))
        return self._finish(state, rollout, ep_cost, seen), info


