"""The on-policy learners (`dmps_jax.agents.ppo.PPO`, `dmps_jax.agents.cpo.CPO`) behind the
trainer's `Learner` contract, with `RolloutStorage` as their `Storage`.

``OnPolicyLearner(algo, num_envs, update_every)``: ``num_envs`` envs per seed, a rollout of
``update_every`` steps of all of them, then one ``algo.update`` on the full rollout and the
rollout cleared (no warm-up). Acting samples the Gaussian policy (``extras = {"logp": ...}``);
the rollout stores the *proposal* (the sample whose log-probability is known), so under a shield
the learner treats the shield as part of its environment: the reward, cost and successor are
those of the executed action. ``actor_fn`` is the clipped mean action; ``critic_fn(obs,
action) = V(obs)``, the reward value, the action ignored: the DMPS planner's bootstrap
``Q(s_L, pi(s_L))`` becomes ``V(s_L)``, which is the same quantity for the policy being
evaluated (``docs/trainer_contract.md``).
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from dmps_jax.agents import rollout as ro
from dmps_jax.agents.learner import Learner, Mean, StepRecord, Storage
from dmps_jax.agents.ppo import UpdateInfo


@dataclasses.dataclass(frozen=True)
class RolloutStorage(Storage):
    """A `dmps_jax.agents.rollout.Rollout` of ``num_steps`` x ``num_envs`` as a `Storage`."""

    num_steps: int
    num_envs: int

    def init(self, example: StepRecord) -> ro.Rollout:
        return ro.init_rollout(self.num_steps, self.num_envs, example.obs.shape[-1],
                               example.proposed.shape[-1])

    def add(self, store: ro.Rollout, record: StepRecord, mask=True) -> ro.Rollout:
        if mask is not True:
            raise ValueError("RolloutStorage writes every step (no masked writes)")
        return ro.add(store, record.obs, record.proposed, record.extras["logp"], record.reward,
                      record.cost, record.terminated, record.truncated, record.next_obs)


def _value_ignoring_action(value_fn, obs, action):
    return value_fn(obs)


@dataclasses.dataclass(frozen=True)
class OnPolicyLearner(Learner):
    """See the module docstring."""

    algo: Any                 # PPO or CPO
    num_envs: int
    update_every: int
    warmup_steps: int = 0

    num_act_keys: ClassVar[int] = 1
    metric_names: ClassVar[tuple[str, ...]] = tuple(
        f.name for f in dataclasses.fields(UpdateInfo))

    def __post_init__(self):
        if int(self.num_envs) < 1 or int(self.update_every) < 1:
            raise ValueError("OnPolicyLearner: num_envs and update_every must be >= 1")
        if int(self.warmup_steps) != 0:
            raise ValueError("OnPolicyLearner: warmup_steps must be 0 (every rollout is "
                             "collected by the current policy)")

    @property
    def obs_dim(self) -> int:
        return self.algo.obs_dim

    @property
    def action_dim(self) -> int:
        return self.algo.action_dim

    def init(self, key):
        return self.algo.init(key)

    def act(self, state, explore, obs, keys, step):
        action, logp = self.algo.act(state, obs, keys[0])
        return action, explore, {"logp": logp}

    def actor_fn(self, state) -> jax.tree_util.Partial:
        return self.algo.pi_fn(state)

    def critic_fn(self, state) -> jax.tree_util.Partial:
        return jax.tree_util.Partial(_value_ignoring_action, self.algo.value_fn(state))

    def update(self, storage: Storage, store, state, key, phase):
        state, info = self.algo.update(state, store, key)
        one = jnp.int32(1)
        metrics = {k: Mean(jnp.asarray(getattr(info, k), jnp.float32), one)
                   for k in self.metric_names}
        return state, ro.clear(store), metrics
