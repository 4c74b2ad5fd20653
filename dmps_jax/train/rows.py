"""`dmps_jax.train.loop.ChunkMetrics` (host numpy) as the rows of the metrics files
(`dmps_jax.train.results` lists their fields)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from dmps_jax.shield.recoverable import REASONS


def _f(x) -> float:
    return float(np.asarray(x))


def eval_rows(metrics, seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/eval.jsonl`` from one chunk's `ChunkMetrics` (empty unless
    ``eval_ran``)."""
    if not bool(np.asarray(metrics.eval_ran)):
        return []
    step = int(np.asarray(metrics.step))
    rows = []
    for i, seed in enumerate(seeds):
        rows.append({
            "step": step, "seed": int(seed),
            "return_mean": _f(metrics.eval_return_mean[i]),
            "return_std": _f(metrics.eval_return_std[i]),
            "length": _f(metrics.eval_length[i]),
            "triggers_per_episode": _f(metrics.eval_triggers[i]),
            "unsafe_per_episode": _f(metrics.eval_unsafe[i]),
        })
    return rows


def episode_rows(metrics, seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/episodes.jsonl``: the training episodes that ended in the chunk."""
    step = int(np.asarray(metrics.step))
    mask = np.asarray(metrics.episode_mask).astype(bool)
    ret = np.asarray(metrics.episode_return)
    length = np.asarray(metrics.episode_length)
    trig = np.asarray(metrics.episode_triggers)
    unsafe = np.asarray(metrics.episode_unsafe)
    rows = []
    for i, seed in enumerate(seeds):
        for j in np.flatnonzero(mask[i]):
            rows.append({
                "step": step, "seed": int(seed), "return": float(ret[i, j]),
                "length": int(length[i, j]), "triggers": int(trig[i, j]),
                "unsafe": int(unsafe[i, j]),
            })
    return rows


def train_rows(metrics, seeds: Sequence[int]) -> list[dict]:
    """Rows for ``metrics/train.jsonl``: per-chunk counts and losses per seed."""
    step = int(np.asarray(metrics.step))
    mask = np.asarray(metrics.episode_mask).astype(bool)
    cost = np.asarray(metrics.episode_unsafe).astype(np.float64)
    reasons = np.asarray(metrics.train_reasons)
    rows = []
    for i, seed in enumerate(seeds):
        rows.append({
            "step": step, "seed": int(seed),
            "triggers": int(np.asarray(metrics.train_triggers[i])),
            "unsafe": int(np.asarray(metrics.train_unsafe[i])),
            "fallback_uncertified": int(np.asarray(metrics.train_fallback_uncertified[i])),
            "no_slot": int(np.asarray(metrics.train_no_slot[i])),
            "plan_rejected": int(np.asarray(metrics.train_plan_rejected[i])),
            **({} if getattr(metrics, "train_fallback_time_limited", None) is None else
               {"fallback_time_limited":
                int(np.asarray(metrics.train_fallback_time_limited[i]))}),
            **({} if getattr(metrics, "train_model_outside", None) is None else
               {"model_outside": int(np.asarray(metrics.train_model_outside[i]))}),
            **({} if getattr(metrics, "model_W", None) is None else
               {"model_W": [float(w) for w in np.asarray(metrics.model_W[i])],
                "model_backup": int(np.asarray(metrics.train_model_backup[i]))}),
            "episodes": int(mask[i].sum()),
            "episode_cost": (float(np.mean(cost[i][mask[i]])) if mask[i].any() else None),
            "reasons": {name: int(reasons[i, j]) for j, name in enumerate(REASONS)},
            "plan_first_certified": _f(metrics.plan_first_certified[i]),
            "plan_score": _f(metrics.plan_score[i]),
            "learner": {k: _f(v[i]) for k, v in metrics.learner.items()},
            **({"shield": {k: _f(v[i]) for k, v in metrics.shield.items()}}
               if getattr(metrics, "shield", None) else {}),
        })
    return rows
