"""The learner contract: what the trainer (`dmps_jax.train.loop`) asks of a learner.

A learner is a frozen (hashable, static) object holding hyper-parameters; everything it returns
is a pytree, every method is pure and jittable. The trainer owns the env, the shield, the
episode bookkeeping and the schedule; the learner owns its networks, its exploration and what it
does with the experience. Per seed, the trainer keeps

- ``state``   = ``learner.init(key)``: parameters, optimiser states, counters;
- ``explore`` = ``learner.init_explore()`` per env: exploration state carried across steps
  (TD3's Ornstein-Uhlenbeck noise; ``()`` for a learner without one);
- ``store``   = ``storage.init(example)``: the experience store, built by the injected `Storage`
  (TD3: a replay buffer, `dmps_jax.agents.buffer.ReplayStorage`; on-policy learners: a
  fixed-shape rollout). The trainer never looks inside it.

Layout: ``num_envs`` is ``None`` for one unbatched env per seed (TD3, the paper's setting) or
an int ``N`` for ``N`` envs per seed vmapped (on-policy learners). `act` is written for ONE env
(the trainer vmaps it over the ``N`` envs, ``state`` shared); `record` and `update` see the whole
seed (a `StepRecord` with leading axis ``N`` when ``num_envs`` is an int).

One env step (per env): ``keys = split(key, 3 + num_act_keys)``; ``(proposal, explore, extras)
= act(state, explore, obs, keys[1:1 + num_act_keys], step)``; the shield executes ``proposal``
or a certified replacement; ``env.step``; then ``store = record(storage, store, StepRecord)``.
(With ``num_act_keys = 2`` this is exactly the key derivation of the trainer before learners
were pluggable, which keeps TD3's numbers bitwise unchanged.) ``proposal`` is the action the
learner wants, shape ``(action_dim,)``; it need not be in [-1, 1] (a Gaussian policy's sample
is not): the shield, or the ``none`` shield's sanitiser, clips it. `StepRecord` keeps both the
proposal and the executed action; a learner stores the one its update needs (TD3 the executed
one; an on-policy learner the proposal, whose log-probability it knows: the shield is then
part of its environment).

Update phases: after every block of ``update_every`` env steps (per env) whose end is past
``warmup_steps``, the trainer calls ``update(storage, store, state, key, phase)`` once, with
``phase`` the number of update phases before this one (an *unbatched* int32, so a learner can
branch on it with a real ``cond``; TD3 derives its policy-delay schedule from it). An
on-policy learner sets ``update_every`` to its rollout length and ``warmup_steps`` to 0, so each
phase sees one full rollout. ``update`` returns ``(state, store, metrics)``; ``metrics`` maps
each name of ``metric_names`` to a `Mean` (a sum and a count), which the trainer sums over the
phases of a chunk and divides once (NaN when the count is 0), so a chunk's loss is the exact
mean over its updates.

For the shields: ``actor_fn(state)`` is ``pi(obs) -> action in [-1, 1]^d`` (the deterministic
policy: the proposal in evaluation and the planner's rollout policy) and ``critic_fn(state)``
is ``critic(obs, action) -> scalar``, the value the DMPS planner bootstraps its look-aheads
with; both are ``jax.tree_util.Partial`` (weights are leaves, so new weights do not
recompile). TD3 gives its first critic ``Q1(obs, action)``; a state-value learner (PPO) gives
``V(obs)`` and ignores the action (``docs/trainer_contract.md`` discusses the choice).

Adding a learner: a module implementing `Learner` (and, if it needs one, a `Storage`) and a
builder registered by name with `dmps_jax.register_learner` (`dmps_jax.train.registry`), in this
package or outside it (``docs/trainer_contract.md``, "Adding a part").
"""
from __future__ import annotations

import abc
from typing import Any, ClassVar

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.hyperparams import param


@dataclasses.dataclass(frozen=True)
class SharedLearnerParams:
    """The hyper-parameters every built-in learner reads (`dmps_jax.hyperparams`)."""

    TITLE: ClassVar[str] = "learner: shared"
    hidden: tuple = param((64, 64), "hidden layer sizes of actor and critics, e.g. 256,256",
                          paper=(256, 256))
    gamma: float = param(0.99, "discount factor in [0, 1)", ge=0, lt=1)


@struct.dataclass
class Mean:
    """A running mean as ``(total, count)``: ``total`` float32, ``count`` int32 (scalars)."""

    total: jax.Array
    count: jax.Array

    @staticmethod
    def zero() -> "Mean":
        return Mean(total=jnp.float32(0.0), count=jnp.int32(0))

    def __add__(self, other: "Mean") -> "Mean":
        return Mean(total=self.total + other.total, count=self.count + other.count)

    def value(self) -> jax.Array:
        """``total / count``, NaN when ``count`` is 0."""
        return jnp.where(self.count > 0, self.total / jnp.maximum(self.count, 1),
                         jnp.float32(jnp.nan))


@struct.dataclass
class StepRecord:
    """One env step as the trainer hands it to `Learner.record` (leading axis ``N`` per field
    when the learner's ``num_envs`` is an int).

    ``obs`` (obs_dim,) float32: the observation the proposal was made at.
    ``proposed`` (action_dim,): the learner's proposal, as `Learner.act` returned it.
    ``action`` (action_dim,) in [-1, 1]: the executed action (after the shield).
    ``reward`` (): the env's reward (no penalty added).
    ``cost`` () float32: the safety cost, 1.0 when the state the step enters is unsafe, else 0.
    ``next_obs`` (obs_dim,): the true successor observation (``info["final_obs"]``, before an
    auto-reset), so a time-out bootstraps from the real last state.
    ``terminated`` / ``truncated`` () bool: the episode ended (no bootstrap) / hit its time limit.
    ``triggered`` () bool: the shield rejected the proposal.
    ``episode_cost`` () float32: the cost of the episode so far, this step included.
    ``extras``: the dict `Learner.act` returned for this step (e.g. a log-probability).
    ``actor_action`` (action_dim,) / ``actor_triggered`` () bool: the deterministic actor's
    action ``actor_fn(obs)`` and whether the shield would reject it, when the trainer was given
    an ``actor_check`` (``trigger_penalty_on = "proposal+actor"``); None otherwise.
    """

    obs: jax.Array
    proposed: jax.Array
    action: jax.Array
    reward: jax.Array
    cost: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    triggered: jax.Array
    episode_cost: jax.Array
    extras: Any
    actor_action: Any = None
    actor_triggered: Any = None


class Storage(abc.ABC):
    """Where a learner keeps its experience (a pytree ``store`` inside the train state)."""

    @abc.abstractmethod
    def init(self, example: StepRecord) -> Any:
        """An empty store for records shaped like ``example`` (``jax.eval_shape`` output is
        fine: only shapes and dtypes are read)."""

    @abc.abstractmethod
    def add(self, store: Any, record: StepRecord, mask=True) -> Any:
        """``store`` with ``record`` written if ``mask`` (a traced bool is fine)."""


class Learner(abc.ABC):
    """See the module docstring. Attributes every learner has: ``obs_dim``, ``action_dim``,
    ``num_envs`` (None or int), ``update_every`` (env steps per env between update phases),
    ``warmup_steps`` (no update phase ends at or before it)."""

    #: number of PRNG keys `act` receives (a ``(num_act_keys, 2)`` array)
    num_act_keys: ClassVar[int] = 1
    #: names of the `Mean` metrics `update` returns, in the order the results files list them
    metric_names: ClassVar[tuple[str, ...]] = ()

    @abc.abstractmethod
    def init(self, key) -> Any:
        """The learner state of one seed."""

    def init_explore(self) -> Any:
        """The exploration state of one env (default: none)."""
        return ()

    @abc.abstractmethod
    def act(self, state, explore, obs, keys, step) -> tuple[jax.Array, Any, dict]:
        """``(proposal (action_dim,), explore, extras)`` for one env at global env step
        ``step`` (unbatched int32: the env steps done per env before this one)."""

    @abc.abstractmethod
    def actor_fn(self, state) -> jax.tree_util.Partial:
        """``pi(obs) -> action in [-1, 1]^d``, the deterministic policy, as a pytree."""

    @abc.abstractmethod
    def critic_fn(self, state) -> jax.tree_util.Partial:
        """``critic(obs, action) -> scalar`` for the DMPS planner, as a pytree."""

    def record(self, storage: Storage, store, record: StepRecord):
        """Put one step into ``store`` (default: the record as it is)."""
        return storage.add(store, record)

    @abc.abstractmethod
    def update(self, storage: Storage, store, state, key, phase) -> tuple[Any, Any, dict]:
        """One update phase: ``(state, store, {name: Mean})`` (see the module docstring)."""
