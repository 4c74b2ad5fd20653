"""The critic health check's pieces (dmps_jax/train/health.py, TD3's q_max metric)."""
import json
import math

import pytest

from dmps_jax.agents.td3 import TD3Learner
from dmps_jax.envs.registry import make
from dmps_jax.train.health import critic_value, exceedances, return_bound


def test_bounds():
    env, params = make("obstacle2")
    # bonus 30 + start distance sqrt(18) + sqrt(2) x (0.01 x 0.1 x 200 x 201 / 2 = 20.1)
    assert return_bound(env, params) == pytest.approx(30 + math.sqrt(18) + math.sqrt(2) * 20.1)
    env, params = make("double-gates+-point")
    assert return_bound(env, params) == pytest.approx(10 + 4 + math.sqrt(2) * 50)
    env, params = make("mount-car")
    assert return_bound(env, params) is None


def test_exceedances_prefer_q_max():
    rows = [{"step": 5000, "seed": 0, "learner": {"actor_loss": None, "q_max": None}},
            {"step": 10000, "seed": 0, "learner": {"actor_loss": -70.0}},
            {"step": 15000, "seed": 0, "learner": {"actor_loss": -10.0, "q_max": 80.0}},
            {"step": 20000, "seed": 1, "learner": {"actor_loss": -10.0, "q_max": 20.0}}]
    assert critic_value(rows[0]) == (None, "")
    assert critic_value(rows[1]) == (70.0, "mean_q_pi")
    over = exceedances(rows, 62.7)
    assert [(r["step"], r["name"]) for r in over] == [(10000, "mean_q_pi"), (15000, "q_max")]
    assert exceedances(rows, None) == []
    json.dumps(over)


def test_td3_logs_q_max():
    assert "q_max" in TD3Learner.metric_names


def test_the_summary_says_when_the_critic_exceeds_the_bound():
    """A TD3-family run's summary carries the check; a chunk above the bound is one bold line
    in summary.md; an on-policy run (whose losses are not Q values) gets no check."""
    from dmps_jax.train import results as R
    from dmps_jax.train.config import make_config
    from dmps_jax.train.health import critic_health

    rows = [{"step": 5000 * (i + 1), "seed": 0, "learner": {"q_max": q}}
            for i, q in enumerate([10.0, 70.0, 500.0])]
    h = critic_health(make_config("obstacle2", "mps", "quick"), rows)
    assert h["bound"] == pytest.approx(62.7, abs=0.1)
    assert (h["chunks"], h["chunks_over"]) == (3, 2)
    assert h["first"]["step"] == 10000 and h["largest"]["value"] == 500.0
    assert critic_health(make_config("obstacle2", "ppo-lag", "quick"), rows) is None
    assert critic_health(make_config("road", "mps", "quick"), rows) is None    # no bound
    summary = {"seeds": [0], "eval_episodes": 10, "per_seed": [], "mean": {}, "std": {},
               "critic_health": h}
    md = R.summary_markdown(summary)
    assert ("**critic above the task's return bound 62.7 in 2 of 3 chunk rows, from step "
            "10000 (seed 0, q_max 70; largest 500)") in md
