"""`TrainConfig.bootstrap_timeouts` (docs/fidelity.md): False stores a time-out as terminal (the
reference's unshielded TD3 trainer), True (default) only a success (its MPS/DMPS trainers)."""
import jax.numpy as jnp
import pytest

from dmps_jax.agents.learner import StepRecord
from dmps_jax.envs.registry import make
from dmps_jax.train.config import make_config
from dmps_jax.train.registry import make_learner


def _record(terminated, truncated, triggered=False):
    o, a, f = jnp.zeros(4), jnp.zeros(2), jnp.float32(0.0)
    return StepRecord(obs=o, proposed=a, action=a, reward=f, cost=f, next_obs=o,
                      terminated=jnp.bool_(terminated), truncated=jnp.bool_(truncated),
                      triggered=jnp.bool_(triggered), episode_cost=f, extras={})


@pytest.mark.parametrize("bootstrap", [True, False])
def test_timeout_done_flag(bootstrap):
    config = make_config("obstacle2", "mps", "quick", bootstrap_timeouts=bootstrap)
    env, _ = make(config.env)
    learner, storage = make_learner(config, env)
    store = storage.init(_record(False, False))
    for rec in (_record(False, True), _record(True, False), _record(False, False, True)):
        store = learner.record(storage, store, rec)
    # time-out, success, penalty transition of the trigger, then the triggered step itself
    assert int(store.size) == 4
    assert [float(d) for d in store.done[:4]] == [0.0 if bootstrap else 1.0, 1.0, 1.0, 0.0]


def test_default_and_validation():
    assert make_config("obstacle2", "td3", "paper").bootstrap_timeouts is True
    with pytest.raises(ValueError, match="bootstrap_timeouts"):
        make_config("obstacle2", "td3", "paper", bootstrap_timeouts="no")
