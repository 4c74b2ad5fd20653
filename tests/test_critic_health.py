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


def test_a_configured_bound_replaces_the_tasks():
    """``critic_bound`` in the config is the bound (source "config"), also for a task without a
    derived one; the summary line names it."""
    from dmps_jax.train import results as R
    from dmps_jax.train.config import make_config
    from dmps_jax.train.health import critic_bound, critic_health

    assert critic_bound(make_config("obstacle2", "dmps", "quick"))["source"] == "env"
    assert critic_bound(make_config("road", "mps", "quick")) is None
    c = make_config("road", "mps", "quick", critic_bound=5.0)
    assert critic_bound(c) == {"bound": 5.0, "source": "config"}
    assert critic_bound(make_config("road", "ppo-lag", "quick", critic_bound=5.0)) is None
    with pytest.raises(ValueError, match="critic_bound: must be finite"):
        make_config("road", "mps", "quick", critic_bound=float("nan"))
    rows = [{"step": 5000, "seed": 0, "learner": {"q_max": 6.0}}]
    h = critic_health(c, rows)
    assert h["chunks_over"] == 1 and h["source"] == "config"
    assert "critic above the configured critic_bound 5.0 in 1 of 1" in R.critic_health_text(h)


def test_the_runner_flags_warns_once_counts_and_draws(tmp_path, capsys):
    """A TD3 run whose critic passes its bound (here a configured bound of -1000, which every
    Q value a trained critic logs exceeds): every row with a critic value says
    ``critic_over_bound`` true, rows before the first update (no value) false; one warning
    line in the whole run, not one per chunk; the summary counts the rows; the picture is
    drawn. The same run with the task's own bound flags nothing and warns of nothing."""
    from dmps_jax.train import results as R
    from dmps_jax.train import runner
    from dmps_jax.train.config import make_config
    from dmps_jax.train.health import critic_value

    tiny = dict(total_steps=1000, warmup_steps=250, update_every=250, chunk_steps=250,
                eval_every=500, eval_episodes=1, hidden=(8, 8), batch_size=16,
                buffer_size=1000)
    r = runner.run(make_config("single-gate-point", "td3", "quick", critic_bound=-1000.0,
                               **tiny), 1, out=tmp_path, progress=False)
    err = capsys.readouterr().err
    rows = R.read_jsonl(r.run_dir / R.TRAIN_FILE)
    valued = [row for row in rows if critic_value(row)[0] is not None]
    assert len(valued) == 3 and all(row["critic_over_bound"] for row in valued)
    assert all(not row["critic_over_bound"] for row in rows if row not in valued)
    assert err.count("is above the config bound -1000") == 1
    assert err.count("warning:") == 1               # no second line from the summary
    s = R.read_json(r.run_dir / "summary.json")["critic_health"]
    assert (s["chunks"], s["chunks_over"], s["source"]) == (4, 3, "config")
    assert (r.run_dir / "plots" / "critic_health.png").read_bytes()[:4] == b"\x89PNG"

    r2 = runner.run(make_config("single-gate-point", "td3", "quick", **tiny), 1,
                    out=tmp_path, progress=False)
    assert "bound" not in capsys.readouterr().err
    rows = R.read_jsonl(r2.run_dir / R.TRAIN_FILE)
    assert len(rows) == 4 and not any(row["critic_over_bound"] for row in rows)
    assert R.read_json(r2.run_dir / "summary.json")["critic_health"]["chunks_over"] == 0
