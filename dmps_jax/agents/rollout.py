"""Fixed-shape on-policy rollout storage and GAE(lambda), as pytrees and pure functions.

A `Rollout` holds ``T`` steps of ``N`` parallel envs (one seed; vmap it over seeds). The trainer
writes one step of all ``N`` envs with `add` (at the write pointer ``t``), runs the learner's
update once `is_full`, then calls `clear`. Fields, leading axes ``(T, N)``:

- ``obs``        the observation the action was taken from (raw, un-normalised);
- ``action``     the policy's sample (the learner's log-probability refers to it; the env clips it);
- ``logp``       log pi_old(action | obs) at collection time;
- ``reward``     the env reward (no penalty);
- ``cost``       the safety cost: 1.0 when the state the step enters is unsafe, else 0.0;
- ``terminated`` task success: no bootstrap past this step;
- ``truncated``  time limit: bootstrap from ``next_obs``;
- ``next_obs``   the TRUE next observation of the step (``info["final_obs"]``, before any reset).

``next_obs`` is all that bootstrapping needs: a truncated episode bootstraps from
``V(next_obs)`` at its last step, and the rollout's end from ``V(next_obs[T-1])`` (the recursion
of `gae` simply stops at ``T``). Values are not stored at collection time: the learner evaluates
``V(obs)`` and ``V(next_obs)`` in one batched call at the start of its update, with the same
critic that collection would have used (the critic changes only in the update), so the result is
identical and collection saves a critic call per step.

Episode costs for the Lagrange multiplier / CPO's constraint value: `add` receives, per env,
the cost of the episode so far (this step included; the trainer's episode bookkeeping keeps it)
and sums it over the episodes that END inside this rollout (``done_cost``, ``done_count``); see
`mean_episode_cost`.

`RolloutStorage` is this storage behind the trainer's `dmps_jax.agents.learner.Storage`
contract: it stores the learner's proposal (the Gaussian sample whose log-probability it knows),
not the shield's replacement, so a shield is part of the on-policy learner's environment.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from dmps_jax.agents.learner import StepRecord, Storage


@struct.dataclass
class Rollout:
    obs: jax.Array          # (T, N, obs_dim) float32
    action: jax.Array       # (T, N, action_dim) float32
    logp: jax.Array         # (T, N) float32
    reward: jax.Array       # (T, N) float32
    cost: jax.Array         # (T, N) float32
    terminated: jax.Array   # (T, N) bool
    truncated: jax.Array    # (T, N) bool
    next_obs: jax.Array     # (T, N, obs_dim) float32
    t: jax.Array            # () int32: next row to write
    done_cost: jax.Array    # () float32: summed cost of the episodes that ended in this rollout
    done_count: jax.Array   # () int32: number of episodes that ended in this rollout

    @property
    def num_steps(self) -> int:
        return self.reward.shape[-2]

    @property
    def num_envs(self) -> int:
        return self.reward.shape[-1]


def init_rollout(num_steps: int, num_envs: int, obs_dim: int, action_dim: int) -> Rollout:
    """An empty rollout of ``num_steps`` x ``num_envs``; ``ValueError`` for sizes < 1."""
    for name, v in (("num_steps", num_steps), ("num_envs", num_envs), ("obs_dim", obs_dim),
                    ("action_dim", action_dim)):
        if int(v) < 1:
            raise ValueError(f"init_rollout: {name} must be >= 1, got {v}")
    T, N = int(num_steps), int(num_envs)
    f = lambda *s: jnp.zeros((T, N) + s, jnp.float32)
    b = jnp.zeros((T, N), bool)
    return Rollout(obs=f(obs_dim), action=f(action_dim), logp=f(), reward=f(), cost=f(),
                   terminated=b, truncated=b, next_obs=f(obs_dim), t=jnp.int32(0),
                   done_cost=jnp.float32(0.0), done_count=jnp.int32(0))


def add(r: Rollout, obs, action, logp, reward, cost, terminated, truncated, next_obs,
        episode_cost, mask=True) -> Rollout:
    """Write one step of all ``N`` envs at row ``t`` (each argument has leading axis ``N``) and
    advance ``t``. ``episode_cost``: the cost of each env's episode so far, this step included
    (counted into the finished-episode sums where the step ends the episode). Writing into a
    full rollout is a caller error: the row index is clamped to ``T - 1`` (JAX's out-of-bounds
    rule), so call `clear` after each update. ``mask=False`` (a traced bool is fine) leaves
    the rollout unchanged."""
    i = r.t
    mask = jnp.asarray(mask, bool)
    put = lambda store, v: store.at[i].set(jnp.where(mask, jnp.asarray(v, store.dtype), store[i]))
    done = mask & (jnp.asarray(terminated, bool) | jnp.asarray(truncated, bool))
    ep = jnp.asarray(episode_cost, jnp.float32)
    return r.replace(
        obs=put(r.obs, obs), action=put(r.action, action), logp=put(r.logp, logp),
        reward=put(r.reward, reward), cost=put(r.cost, cost),
        terminated=put(r.terminated, terminated), truncated=put(r.truncated, truncated),
        next_obs=put(r.next_obs, next_obs), t=r.t + mask.astype(jnp.int32),
        done_cost=r.done_cost + jnp.sum(jnp.where(done, ep, 0.0)),
        done_count=r.done_count + jnp.sum(done).astype(jnp.int32),
    )


def is_full(r: Rollout) -> jax.Array:
    return r.t >= r.num_steps


def clear(r: Rollout) -> Rollout:
    """Ready for the next rollout: ``t`` and the finished-episode sums reset. Old rows are
    overwritten by the next `add`s."""
    return r.replace(t=jnp.int32(0), done_cost=jnp.float32(0.0), done_count=jnp.int32(0))


def mean_episode_cost(r: Rollout):
    """``(mean cost of the episodes that ended in this rollout, whether any ended)``; the mean is
    0 when none ended (the learners then keep their previous estimate)."""
    any_done = r.done_count > 0
    return r.done_cost / jnp.maximum(r.done_count, 1).astype(jnp.float32), any_done


def gae(reward, value, next_value, terminated, truncated, gamma: float, lam: float):
    """GAE(lambda) (Schulman et al. 2016) over the time axis 0 (any trailing batch axes).

    ``delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)`` with ``s'_t`` the true next
    state (``next_value``), and ``A_t = delta_t + gamma lam (1 - done_t) A_{t+1}``,
    ``done = terminated | truncated``, ``A_T = 0``: a truncated episode and the rollout's end are
    bootstrapped from ``V(s')``; a terminated one is not. Returns ``(advantage, value target)``
    with the target ``A_t + V(s_t)`` (the lambda-return, OmniSafe's ``gae`` estimator)."""
    reward, value, next_value = (jnp.asarray(x, jnp.float32) for x in (reward, value, next_value))
    term = jnp.asarray(terminated, bool)
    done = term | jnp.asarray(truncated, bool)
    delta = reward + gamma * jnp.where(term, 0.0, next_value) - value
    carry_mask = jnp.where(done, 0.0, gamma * lam)

    def back(a_next, x):
        d, m = x
        a = d + m * a_next
        return a, a

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, carry_mask), reverse=True)
    return adv, adv + value


def normalize_advantage(adv, center_only: bool = False, eps: float = 1e-8):
    """``(adv - mean) / (std + eps)`` over all elements, or only ``adv - mean`` with
    ``center_only`` (OmniSafe standardises the reward advantage and only centres the cost
    advantage, ``omnisafe/common/buffer/onpolicy_buffer.py``)."""
    centred = adv - jnp.mean(adv)
    return centred if center_only else centred / (jnp.std(adv) + eps)


@dataclasses.dataclass(frozen=True)
class RolloutStorage(Storage):
    """A `Rollout` of ``num_steps`` x ``num_envs`` as the trainer's injected `Storage`. `add`
    takes a `StepRecord` with leading axis ``num_envs`` whose ``extras["logp"]`` is the
    proposal's log-probability; ``mask=False`` leaves the store unchanged."""

    num_steps: int
    num_envs: int

    def init(self, example: StepRecord) -> Rollout:
        return init_rollout(self.num_steps, self.num_envs, example.obs.shape[-1],
                            example.proposed.shape[-1])

    def add(self, store: Rollout, record: StepRecord, mask=True) -> Rollout:
        return add(store, record.obs, record.proposed, record.extras["logp"], record.reward,
                   record.cost, record.terminated, record.truncated, record.next_obs,
                   record.episode_cost, mask=mask)
