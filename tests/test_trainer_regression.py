"""Regression: the trainer's TD3 / MPS / DMPS numbers on fixed seeds do not change.

``tests/golden/trainer_metrics.json`` holds, for six small runs (TD3, MPS and DMPS on
double-gates-point and obstacle; 16-16 nets, 500 env steps of which 250 warm-up, one update
phase of 250 updates, two evaluations of 2 episodes, seeds 0 and 1), every chunk metric and a
SHA-256 of the final learner parameters, replay buffer, observations and keys. First recorded on
the trainer *before* it became a composition of learner, shield and storage, and reproduced bit
for bit by the composed trainer (``docs/trainer_contract.md``) until the arithmetic changed on
purpose: one rounding per operation (`dmps_jax.rounding`: no fused multiply-adds) and the
hazard angle's sum rounded before its wrap (`dmps_jax.envs.dynamics.advance_hazard`). The
values were then recorded again (``python tests/test_trainer_regression.py --write``); the
trainer just before the hazard change (commit 872b525, shields re-certifying planner actions)
still matched the first recording under FMA on all six cases. On another backend, or where XLA
contracts multiply-adds, the floating point results may differ in the last bits; there the test
is skipped. On another x86 CPU model the losses and returns may differ in their last bits (the
matrix products' blocking follows the cache sizes: seen on a second AMD EPYC, one actor loss one
unit in the last place apart): there they are compared within 1e-5 and the counts exactly.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from dmps_jax.rounding import fma_contraction
from dmps_jax.train.config import make_config
from dmps_jax.train.loop import make_train

GOLDEN = Path(__file__).parent / "golden" / "trainer_metrics.json"
TINY = dict(hidden=(16, 16), batch_size=32, buffer_size=4_000, update_every=250,
            chunk_steps=250, eval_episodes=2, planner_candidates=8, planner_iters=1,
            planner_horizon=2, total_steps=500, warmup_steps=250, eval_every=250)
CASES = [("double-gates-point", "td3", "map"), ("double-gates-point", "mps", "map"),
         ("double-gates-point", "dmps", "vmap"), ("obstacle", "td3", "vmap"),
         ("obstacle", "mps", "map"), ("obstacle", "dmps", "map")]
#: the case the default test run keeps (the others are marked slow: each compiles a trainer
#: and an evaluation, which costs more than the default run's per-test budget)
DEFAULT_CASE = ("obstacle", "mps", "map")
METRICS = ("episode_return", "episode_length", "episode_triggers", "episode_unsafe",
           "episode_mask", "episode_count", "train_triggers", "train_unsafe",
           "train_fallback_uncertified", "critic_loss", "actor_loss", "eval_ran",
           "eval_return_mean", "eval_return_std", "eval_length", "eval_triggers", "eval_unsafe",
           "step")


def _case_id(case):
    return "-".join(case)


def _get(metrics, name):
    if isinstance(metrics, dict):                      # the trainer before the refactor
        return metrics[name]
    return getattr(metrics, name) if hasattr(metrics, name) else metrics.learner[name]


def _state_digest(state) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(jax.device_get(state)):
        a = np.asarray(jax.random.key_data(leaf) if jax.dtypes.issubdtype(
            getattr(leaf, "dtype", None), jax.dtypes.prng_key) else leaf)
        h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def fingerprint(case) -> dict:
    env, method, seed_mode = case
    cfg = make_config(env, method, "quick", seed_mode=seed_mode, **TINY)
    trainer = make_train(cfg)
    from dmps_jax.train.loop import seed_keys
    state = trainer.init(seed_keys([0, 1]))
    chunks = []
    for _ in range(trainer.num_chunks):
        state, m = trainer.run_chunk(state)
        m = jax.device_get(m)
        chunks.append(_compact({k: np.asarray(_get(m, k)) for k in METRICS}))
    return {"chunks": chunks, "state_sha256": _state_digest(_state_parts(state))}


def _compact(chunk: dict) -> dict:
    """Metrics as float lists; the per-episode arrays only where ``episode_mask`` is set."""
    mask = np.asarray(chunk["episode_mask"]).astype(bool)
    out = {}
    for k, v in chunk.items():
        v = np.asarray(v)
        if k.startswith("episode_") and k not in ("episode_mask", "episode_count"):
            v = v[mask]
        out[k] = v.astype(np.float64).ravel().tolist()
    out["episode_mask"] = [float(x) for x in mask.sum(axis=-1).ravel()]
    return out


def _state_parts(state):
    """The parts of the train state that existed before the refactor, in their old order:
    learner parameters and optimiser states, replay buffer, env state, observation, exploration
    noise, key, running-episode accumulators, global step."""
    s = state.seeds
    if hasattr(s, "agent"):          # the trainer before the refactor
        return (state.step, s.agent, s.buffer, s.env_state, s.obs, s.noise, s.key,
                s.ep_return, s.ep_length, s.ep_triggers, s.ep_unsafe)
    return (state.step, s.learner, s.store, s.env_state, s.obs, s.explore, s.key,
            s.episode.ret, s.episode.length, s.episode.triggers, s.episode.unsafe)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="bitwise golden values are CPU's")
@pytest.mark.parametrize("case", [c if c == DEFAULT_CASE else pytest.param(
    c, marks=pytest.mark.slow) for c in CASES], ids=_case_id)
def test_same_seeds_give_the_same_metrics(case):
    if fma_contraction():
        pytest.skip("the golden values are one rounding per operation's (dmps_jax.rounding)")
    compare(case, json.loads(GOLDEN.read_text())[_case_id(case)])


#: metrics computed through matrix products: their last bits follow the CPU's matmul blocking
FLOAT_METRICS = ("critic_loss", "actor_loss", "episode_return", "eval_return_mean",
                 "eval_return_std")


def compare(case, want) -> None:
    """Assert that ``case`` reproduces the golden values ``want``: counts, lengths and steps
    exactly, the float metrics within 1e-5 (relative; another CPU model's matmul blocking may
    round a sum differently), and the final state's digest wherever every float metric
    matched bit for bit (the recording's CPU model)."""
    got = fingerprint(case)
    assert len(got["chunks"]) == len(want["chunks"])
    bitwise = True
    for i, (g, w) in enumerate(zip(got["chunks"], want["chunks"])):
        for k in METRICS:
            a, b = np.asarray(g[k]), np.asarray(w[k])
            if k in FLOAT_METRICS:
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7, equal_nan=True,
                                           err_msg=f"chunk {i}: {k}")
                bitwise &= np.array_equal(a, b, equal_nan=True)
            else:
                np.testing.assert_array_equal(a, b, err_msg=f"chunk {i}: {k}")
    if bitwise:
        assert got["state_sha256"] == want["state_sha256"]


if __name__ == "__main__":
    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_trainer_regression.py --write")
    assert not fma_contraction(), "record the golden values with one rounding per operation"
    out = {_case_id(c): fingerprint(c) for c in CASES}
    GOLDEN.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {GOLDEN}")
