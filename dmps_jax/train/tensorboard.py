"""TensorBoard logs of a run's metrics rows (``<run>/tb``, the ``tensorboard`` extra)."""
from __future__ import annotations

import math
import os
from typing import Mapping, Sequence

import numpy as np


class TensorBoardLogger:
    """Scalars per seed into ``<run>/tb`` with tensorboardX (the ``tensorboard`` extra, which
    also installs the viewer: ``tensorboard --logdir runs/``): every evaluation row (one point
    per evaluation), every train row (one per chunk) and the mean of each chunk's training
    episodes. A value that is absent in a row (None, or NaN: a loss before the first update, a
    planner statistic of a shield that does not plan) is skipped, not logged."""

    def __init__(self, log_dir: str | os.PathLike):
        try:
            from tensorboardX import SummaryWriter
        except ImportError as e:  # pragma: no cover - optional dependency
            raise ImportError("tensorboard=True needs tensorboardX: pip install tensorboardX") from e
        self.writer = SummaryWriter(str(log_dir))

    def log(self, evals: Sequence[Mapping], episodes: Sequence[Mapping],
            trains: Sequence[Mapping]) -> None:
        w = self.writer

        def add(tag, value, step):
            if value is not None and math.isfinite(float(value)):
                w.add_scalar(tag, value, step)
        for r in evals:
            for k in ("return_mean", "return_std", "length", "triggers_per_episode",
                      "unsafe_per_episode"):
                add(f"eval/{k}/seed{r['seed']}", r.get(k), r["step"])
        for r in trains:
            scalars = {k: r.get(k) for k in ("triggers", "unsafe", "episode_cost",
                                             "plan_first_certified", "plan_score")}
            scalars.update(r.get("learner", {}))
            scalars.update({f"shield_{k}": v for k, v in (r.get("shield") or {}).items()})
            for k, v in scalars.items():
                add(f"train/{k}/seed{r['seed']}", v, r["step"])
        by_seed: dict[int, list] = {}
        for r in episodes:
            by_seed.setdefault(r["seed"], []).append(r)
        for seed, rows in by_seed.items():
            step = rows[-1]["step"]
            w.add_scalar(f"episode/return/seed{seed}", float(np.mean([r["return"] for r in rows])),
                         step)
            w.add_scalar(f"episode/length/seed{seed}", float(np.mean([r["length"] for r in rows])),
                         step)

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()
