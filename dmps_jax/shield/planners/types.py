"""The contract every DMPS planner shares.

A planner is a frozen (hashable, static) dataclass with a method

    plan(env, params, state, q_fn, pi_fn, key) -> (action, PlanInfo)

``q_fn(obs, action) -> scalar`` and ``pi_fn(obs) -> action`` are the agent's first critic and its
deterministic actor, passed as pytrees (``jax.tree_util.Partial(apply_fn, weights)``) so that new
weights do not recompile. The returned ``action`` is in [-1, 1]^d and its successor is certified
recoverable whenever ``state`` was reached through a shield (the backup plan is always a candidate,
so a planner never fails). Planning never changes ``state``: envs are pure.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
from flax import struct

from dmps_jax.hyperparams import param


@dataclasses.dataclass(frozen=True)
class PlannerParams:
    """The DMPS planner's hyper-parameters in a `dmps_jax.train.config.TrainConfig`
    (`dmps_jax.hyperparams`; the profiles set ``planner_candidates`` and ``planner_iters`` per
    planner, `dmps_jax.train.config.profile_defaults`)."""

    TITLE: ClassVar[str] = "planner"
    planner: str = param("shooting", "dmps planner: shooting (batched shooting + CEM) or mcts "
                         "(UCT after the reference)")
    planner_horizon: int = param(5, "planner horizon (shooting: plan length H; mcts: path_len)",
                                 ge=1)
    planner_candidates: int = param(64, "shooting: candidates per iteration; mcts: branch "
                                    "factor", ge=0)
    planner_iters: int = param(2, "shooting: CEM iterations; mcts: search iterations", ge=0)
    planner_slots: int = param(0, "dmps with num_envs > 1: plan only for the first K triggered "
                               "envs of a step, the others execute the backup (0: plan for "
                               "all when any triggers)", ge=0)


@struct.dataclass
class PlanInfo:
    """A planner's diagnostics for one call.

    ``plan`` (H, d): the chosen action sequence (entries past ``plan_len`` are padding: backup).
    ``plan_len``: length of its certified prefix (>= 1 when the first action is certified).
    ``score``: the chosen plan's value: for the shooting planner its objective
    sum_{i<L} gamma^i r_i + gamma^L Q(s_L, pi(s_L)); for MCTS the tree's value estimate of the
    returned path (the reference bootstraps with the critic at sampled actions).
    ``num_certified``: candidates whose first action was certified.
    ``num_candidates``: candidate look-ahead states evaluated (each checked for recoverability).
    ``first_certified``: whether the returned first action is certified (False only if even the
    backup from ``state`` failed, i.e. ``state`` was not reached through a shield).
    """

    plan: jax.Array
    plan_len: jax.Array
    score: jax.Array
    num_certified: jax.Array
    num_candidates: jax.Array
    first_certified: jax.Array
