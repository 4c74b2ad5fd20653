"""What a training run leaves on disk: metrics rows, the summary table, plots and provenance.

Layout of a results folder (written by `dmps_jax.train.runner.run`)::

    <run>/config.json          the TrainConfig (``TrainConfig.to_dict()``) plus the seeds
    <run>/provenance.json      package versions, backend, device, CPU count, git commit, command
    <run>/metrics/eval.jsonl   one row per evaluation per seed
    <run>/metrics/episodes.jsonl  one row per finished training episode per seed
    <run>/metrics/train.jsonl  one row per chunk per seed (shield triggers / unsafe steps / losses)
    <run>/summary.json, summary.md   final evaluation per seed, mean +- std over seeds
    <run>/plots/*.png          learning curves (mean over seeds, min-max band); TD3-family
                               runs with a critic bound: critic_health.png
    <run>/checkpoints/<step>/  orbax checkpoints of the full TrainState (never committed)
    <run>/tb/                  TensorBoard logs (``tensorboard=True``)

Row fields (all per seed; ``step`` is the global env step at the end of the chunk that produced
the row, so rows can be cut back to a checkpoint on resume):

- eval: ``step, seed, return_mean, return_std, length, triggers_per_episode,
  unsafe_per_episode`` (means over the evaluation episodes)
- episodes: ``step, seed, return, length, triggers, unsafe``
- train: ``step, seed, triggers, unsafe, fallback_uncertified, no_slot, plan_rejected, episodes,
  episode_cost, reasons, plan_first_certified, plan_score, learner`` (counts in the chunk;
  ``fallback_uncertified``: steps whose shield fallback was not certified, 0 whenever the
  guarantee holds; ``no_slot``: triggers that found no free planner slot and ran the backup;
  ``plan_rejected`` (absent in rows written before it existed, read as 0): planner first
  actions the shield's re-check rejected, the backup ran instead; ``fallback_time_limited``
  (absent in older rows): steps whose fallback is certified only until the episode's time
  limit (robust shields; ``docs/robust.md``); ``model_outside`` (only in runs on a mismatched
  true system, ``config.true_system``): steps whose true successor left the box the shield
  certified (``docs/model_error.md``); ``critic_over_bound`` (TD3-family runs on a task with a
  bound, absent in older rows): whether the chunk's critic value (``learner.q_max``) is above
  the run's critic bound (`dmps_jax.train.health.critic_bound`);
  ``episode_cost``: mean safety cost of the episodes that ended in the chunk,
  a step costing 1 when the state it enters is unsafe; ``reasons``: ``{reason name: count}``
  of the shield's checks of the proposals; ``plan_*``: the DMPS planner's statistics, see
  `dmps_jax.train.loop.ChunkMetrics`; ``learner``: ``{metric: value}``, the learner's own
  update metrics, e.g. TD3's ``critic_loss`` and ``actor_loss``; ``shield`` (only for a shield
  with ``metric_names``): ``{metric: value}``, the shield's own, `Shield.step_metrics`)

Every row a current runner writes ends with ``crc32``, the CRC-32 of the row's bytes without it
(`with_checksum`); readers check it and drop it from the rows they return (`scan_jsonl`).

This module is the front door to them: the names callers use, from the modules that hold them
(`dmps_jax.train.jsonl`: the files, rows' schema, checksums and the history audit;
`dmps_jax.train.rows`: ChunkMetrics to rows; `dmps_jax.train.summary`: the summary and its
table; `dmps_jax.train.curves`: learning curves; `dmps_jax.train.provenance`;
`dmps_jax.train.tensorboard`). Nothing here needs the trainer: the functions take host (numpy)
arrays or row dicts.
"""

from __future__ import annotations

from dmps_jax.train.curves import plot_critic_health, plot_learning_curves, seed_curves
from dmps_jax.train.jsonl import (
    EPISODES_FILE, EVAL_FILE, METRIC_FILES, ROW_FIELDS, TRAIN_FILE, history_problems, JsonlWriter,
    MetricsError, problems_line, read_json, read_jsonl, scan_jsonl, to_jsonable, truncate_jsonl,
    Truncation, unchecked_notice, write_json,
)
from dmps_jax.train.provenance import peak_rss_mb, provenance
from dmps_jax.train.rows import episode_rows, eval_rows, train_rows
from dmps_jax.train.summary import critic_health_text, divergence_text, summarize, summary_markdown
from dmps_jax.train.tensorboard import TensorBoardLogger

__all__ = [
    "critic_health_text", "divergence_text", "episode_rows", "EPISODES_FILE", "EVAL_FILE",
    "eval_rows", "history_problems", "JsonlWriter", "METRIC_FILES", "MetricsError", "peak_rss_mb",
    "plot_critic_health", "plot_learning_curves", "problems_line", "provenance", "read_json", "read_jsonl", "ROW_FIELDS",
    "scan_jsonl", "seed_curves", "summarize", "summary_markdown", "TensorBoardLogger",
    "to_jsonable", "TRAIN_FILE", "train_rows", "truncate_jsonl", "Truncation", "unchecked_notice",
    "write_json",
]
