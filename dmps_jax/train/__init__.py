"""Training: configs and profiles, the scanned trainer, evaluation (runner and results live in
``dmps_jax.train.runner`` / ``dmps_jax.train.results``)."""
from dmps_jax.train.config import TrainConfig, make_config, make_custom_config
from dmps_jax.train.evaluate import evaluate
from dmps_jax.train.loop import ChunkMetrics, SeedState, Trainer, TrainState, make_train, seed_keys

__all__ = [
    "ChunkMetrics", "SeedState", "TrainConfig", "TrainState", "Trainer", "evaluate", "make_config",
    "make_custom_config", "make_train", "seed_keys",
]
