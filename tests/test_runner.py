"""The host runner, results folder, CLI and load-back (dmps_jax.train.runner / results,
experiments.run). Tiny configs; the whole file runs in well under 3 minutes on 2 CPU cores.

Part A needs no trainer (metrics writers, summary, plots, provenance, CLI field generation on a
stand-in dataclass, checkpoint round trip of a synthetic state). Part B trains tiny runs.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.train import results as R
from dmps_jax.train import checkpoints, runner
from dmps_jax.train.loop import ChunkMetrics
from experiments import run as cli

#: one xdist worker for the whole module, so that its module fixtures are built once
pytestmark = pytest.mark.xdist_group("runner")


# ==========================================================================================
# Part A: no trainer needed
# ==========================================================================================
def _chunk_metrics(step, S=2, E=3, eval_ran=True, seed_offset=0.0):
    rng = np.random.default_rng(step)
    mask = np.zeros((S, E), bool)
    mask[:, 0] = True
    mask[0, 1] = True
    return ChunkMetrics(**{
        "episode_return": rng.normal(size=(S, E)).astype(np.float32),
        "episode_length": np.full((S, E), 50, np.int32),
        "episode_triggers": np.arange(S * E, dtype=np.int32).reshape(S, E),
        "episode_unsafe": np.zeros((S, E), np.int32),
        "episode_mask": mask,
        "train_triggers": np.array([3, 4][:S], np.int32),
        "train_unsafe": np.array([0, 1][:S], np.int32),
        "train_fallback_uncertified": np.array([0, 0][:S], np.int32),
        "episode_count": mask.sum(1).astype(np.int32),
        "train_no_slot": np.array([0, 2][:S], np.int32),
        "train_plan_rejected": np.array([1, 0][:S], np.int32),
        "train_reasons": np.array([[5, 2, 1, 0, 0], [4, 3, 0, 1, 0]][:S], np.int32),
        "plan_first_certified": np.array([1.0, np.nan][:S], np.float32),
        "plan_score": np.array([2.5, np.nan][:S], np.float32),
        "learner": {"critic_loss": np.array([0.5, 0.25][:S], np.float32),
                    "actor_loss": np.array([-1.0, np.nan][:S], np.float32)},
        "eval_ran": np.array(eval_ran),
        "eval_return_mean": np.array([1.0, 2.0][:S], np.float32) + step / 1000 + seed_offset,
        "eval_return_std": np.array([0.1, 0.2][:S], np.float32),
        "eval_length": np.array([100.0, 200.0][:S], np.float32),
        "eval_triggers": np.array([0.5, 1.5][:S], np.float32),
        "eval_unsafe": np.array([0.0, 0.0][:S], np.float32),
        "step": np.array(step, np.int32),
    })


def test_rows_from_chunk_metrics():
    m = _chunk_metrics(500)
    ev = R.eval_rows(m, [0, 1])
    assert [r["seed"] for r in ev] == [0, 1] and all(r["step"] == 500 for r in ev)
    assert ev[1]["return_mean"] == pytest.approx(2.5)
    assert set(ev[0]) == {"step", "seed", "return_mean", "return_std", "length",
                          "triggers_per_episode", "unsafe_per_episode"}
    assert R.eval_rows(_chunk_metrics(500, eval_ran=False), [0, 1]) == []
    ep = R.episode_rows(m, [0, 1])
    assert len(ep) == 3 and [r["seed"] for r in ep] == [0, 0, 1]
    assert set(ep[0]) == {"step", "seed", "return", "length", "triggers", "unsafe"}
    tr = R.train_rows(m, [0, 1])
    assert [r["episodes"] for r in tr] == [2, 1] and tr[1]["unsafe"] == 1
    assert tr[0]["reasons"] == {"certified": 5, "unsafe_next": 2, "unsafe_backup": 1,
                                "horizon_exhausted": 0, "invalid_action": 0}
    assert tr[0]["plan_first_certified"] == 1.0 and tr[0]["plan_score"] == 2.5
    assert [r["plan_rejected"] for r in tr] == [1, 0]
    assert tr[0]["episode_cost"] == 0.0 and tr[0]["learner"]["critic_loss"] == 0.5
    # NaN becomes null in JSON
    row = json.loads(json.dumps(R.to_jsonable(tr[1])))
    assert row["learner"]["actor_loss"] is None and row["plan_score"] is None


def test_train_rows_of_older_runs_lack_plan_rejected(tmp_path):
    """``plan_rejected`` came after runs were written: a row without it is valid and counts 0,
    a row with a bad value is refused, an unknown field still is."""
    m = _chunk_metrics(500)
    new = R.train_rows(m, [0, 1])
    old = [{k: v for k, v in r.items() if k != "plan_rejected"} for r in new]
    p = tmp_path / "metrics" / "train.jsonl"
    with R.JsonlWriter(p) as w:
        w.write(old + [{**r, "step": 1000} for r in new])
    rows = R.read_jsonl(p)
    assert len(rows) == 4
    s = R.summarize([], rows, [0, 1], eval_episodes=4)
    assert [r["train_plan_rejected_total"] for r in s["per_seed"]] == [1, 0]
    for bad, match in ((dict(plan_rejected=-1), "plan_rejected=-1"),
                       (dict(plan_rejected=1.5), "plan_rejected=1.5"),
                       (dict(surprise=1), "unexpected")):
        p.write_text(json.dumps(R.to_jsonable({**new[0], **bad})) + "\n")
        with pytest.raises(R.MetricsError, match=match):
            R.read_jsonl(p)


def test_jsonl_writer_torn_line_and_truncate(tmp_path):
    p = tmp_path / "m" / "eval.jsonl"
    with R.JsonlWriter(p) as w:
        for i in range(1, 5):
            w.write(R.eval_rows(_chunk_metrics(250 * i, S=1), [0]))
    with open(p, "a") as fh:
        fh.write('{"step": 1250, "se')           # a run killed mid-write
    scan = R.scan_jsonl(p)
    assert [r["step"] for r in scan.rows] == [250, 500, 750, 1000] and scan.torn_tail
    with pytest.raises(R.MetricsError, match="line 5: torn row"):
        R.read_jsonl(p)                          # never dropped silently
    assert R.truncate_jsonl(p, 500) == R.Truncation(kept=2, dropped=2, torn_tail=True)
    assert [r["step"] for r in R.read_jsonl(p)] == [250, 500]
    assert R.read_jsonl(tmp_path / "missing.jsonl") == []


def test_summary_and_markdown():
    evals, trains = [], []
    for step in (500, 1000):
        m = _chunk_metrics(step)
        evals += R.eval_rows(m, [0, 1])
        trains += R.train_rows(m, [0, 1])
    s = R.summarize(evals, trains, [0, 1], eval_episodes=4,
                    info={"env": "single-gate-point", "method": "dmps", "profile": "quick",
                          "final_step": 1000})
    assert [r["step"] for r in s["per_seed"]] == [1000, 1000]
    assert s["per_seed"][0]["return_mean"] == pytest.approx(2.0)
    assert s["per_seed"][1]["train_triggers_total"] == 8
    assert s["per_seed"][1]["train_unsafe_total"] == 2
    assert s["mean"]["return_mean"] == pytest.approx(2.5)
    assert s["std"]["return_mean"] == pytest.approx(0.5)
    assert s["mean"]["triggers_per_episode"] == pytest.approx(1.0)
    md = R.summary_markdown(s)
    assert "single-gate-point / dmps / quick" in md and "mean +- std" in md
    assert md.count("\n| ") >= 4        # header + 2 seeds + mean row
    one = R.summarize([e for e in evals if e["seed"] == 0], [t for t in trains if t["seed"] == 0],
                      [0], eval_episodes=4, info={"final_step": 1000})
    assert "mean +- std" not in R.summary_markdown(one)    # one seed: no spread over seeds
    json.dumps(R.to_jsonable(s))


def test_plots_from_synthetic_rows(tmp_path):
    evals = []
    for step in range(500, 5001, 500):
        for seed in range(3):
            evals.append({"step": step, "seed": seed, "return_mean": step / 1e3 + seed,
                          "return_std": 0.1, "length": 100.0,
                          "triggers_per_episode": 5.0 / (1 + step / 1e3), "unsafe_per_episode": 0})
    paths = R.plot_learning_curves(evals, tmp_path / "plots", title="t")
    assert {p.name for p in paths} == {"eval_return.png", "eval_triggers.png",
                                       "learning_curves.png"}
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    assert R.plot_learning_curves([], tmp_path / "none") == []


def test_provenance_fields():
    p = R.provenance(command=["python", "-m", "experiments.run", "--seeds", "2"], extra_field=1)
    for k in ("jax", "jaxlib", "flax", "optax", "chex", "orbax-checkpoint", "numpy"):
        assert p["packages"][k], k
    assert p["backend"] == jax.default_backend()
    assert p["cpu_count"] >= 1 and p["devices"]
    assert p["command"] == "python -m experiments.run --seeds 2"
    assert {"commit", "dirty", "branch"} <= set(p["git"])
    if p["git"]["commit"] is not None:
        assert len(p["git"]["commit"]) == 40 and isinstance(p["git"]["dirty"], bool)
    assert p["extra_field"] == 1
    json.dumps(R.to_jsonable(p))


@dataclasses.dataclass(frozen=True)
class _StandIn:
    env: str = "x"
    total_steps: int = 1000
    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    exploration: Literal["ou", "gaussian"] = "ou"
    flag: bool = False
    pair: tuple[int, float] = (1, 2.0)
    maybe: Optional[int] = None


def _standin_parser():
    parser = argparse.ArgumentParser(prog="t")
    names = cli.add_dataclass_options(parser, _StandIn, skip=("env",),
                                      help_map={"actor_lr": "Adam step of the actor (100%)"})
    return parser, names


def test_cli_field_generation_standin():
    parser, names = _standin_parser()
    assert names == ["total_steps", "hidden", "actor_lr", "exploration", "flag", "pair", "maybe"]
    args = parser.parse_args(["--hidden", "64,32", "--actor-lr", "1e-3", "--total-steps", "2e4",
                              "--exploration", "gaussian", "--flag", "yes", "--pair", "3,0.5",
                              "--maybe", "none"])
    ov = cli.overrides_from(args, names)
    assert ov == {"hidden": (64, 32), "actor_lr": 1e-3, "total_steps": 20000,
                  "exploration": "gaussian", "flag": True, "pair": (3, 0.5)}
    assert type(ov["total_steps"]) is int and type(ov["hidden"][0]) is int
    assert cli.overrides_from(parser.parse_args([]), names) == {}
    assert cli.overrides_from(parser.parse_args(["--maybe", "7"]), names) == {"maybe": 7}
    assert "Adam step of the actor" in parser.format_help()


@pytest.mark.parametrize("argv, msg", [
    (["--hidden", "64,abc"], "--hidden"),
    (["--total-steps", "1.5"], "expected an integer"),
    (["--exploration", "brownian"], "expected one of ou, gaussian"),
    (["--flag", "maybe"], "expected true/false"),
    (["--pair", "1,2,3"], "expected 2 comma-separated"),
    (["--actor-lr", "fast"], "expected a number"),
])
def test_cli_bad_values_standin(argv, msg, capsys):
    parser, _ = _standin_parser()
    with pytest.raises(SystemExit) as e:
        parser.parse_args(argv)
    assert e.value.code == 2
    assert msg in capsys.readouterr().err


def _synthetic_state():
    from flax import struct
    import optax

    @struct.dataclass
    class Seeds:
        params: dict
        opt: object
        rng: jax.Array
        typed_key: jax.Array
        counter: jax.Array

    @struct.dataclass
    class State:
        step: jax.Array
        seeds: Seeds

    params = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.zeros((2, 3), jnp.bfloat16)}
    return State(step=jnp.int32(750), seeds=Seeds(
        params=params, opt=optax.adam(1e-3).init(params),
        rng=jax.random.split(jax.random.PRNGKey(3), 2),
        typed_key=jax.random.split(jax.random.key(4), 2),
        counter=jnp.array([1, 2], jnp.int32)))


@pytest.mark.parametrize("shield", ["mps", "none"])
def test_a_checkpoint_written_before_a_seed_field_existed_restores(tmp_path, shield):
    """A seed state field added later and None where unused (``SeedState.monitor``) leaves
    older checkpoints readable: one written the old way, its seed state without that field
    (and, for the none shield, with its None certificate), restores into the current
    trainer's template bit for bit."""
    import orbax.checkpoint as ocp
    from flax import struct

    from dmps_jax.train.config import TrainConfig
    from dmps_jax.train.loop import SeedState, make_train, seed_keys

    trainer = make_train(TrainConfig(env="single-gate-point", total_steps=500, warmup_steps=250,
                                     chunk_steps=250, eval_every=500, eval_episodes=1,
                                     shield=shield))
    state = trainer.init(seed_keys([0]))
    assert state.seeds.monitor is None
    old_fields = [f.name for f in dataclasses.fields(SeedState) if f.name != "monitor"]
    OldSeedState = struct.dataclass(type("SeedState", (), {"__annotations__": {
        f: object for f in old_fields}}))

    @struct.dataclass
    class OldTrainState:
        step: jax.Array
        seeds: OldSeedState

    host = checkpoints.state_to_host(state)
    old = OldTrainState(step=host.step, seeds=OldSeedState(
        **{f: getattr(host.seeds, f) for f in old_fields}))
    mgr = checkpoints.manager(tmp_path, keep=1)
    mgr.save(250, args=ocp.args.Composite(          # the save of the trainer before the field
        state=ocp.args.StandardSave(old), meta=ocp.args.JsonSave({"step": 250}),
        checksum=ocp.args.JsonSave(checkpoints.array_checksums(old))))
    mgr.wait_until_finished()
    restored, meta = checkpoints.restore(mgr, 250, jax.eval_shape(lambda: state))
    mgr.close()
    assert meta == {"step": 250} and restored.seeds.monitor is None
    _assert_bitwise(state, restored)


def _assert_bitwise(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        if checkpoints.is_key(x):
            assert checkpoints.is_key(y)
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def test_checkpoint_roundtrip_synthetic(tmp_path):
    state = _synthetic_state()
    mgr = checkpoints.manager(tmp_path, keep=2)
    for step in (250, 500, 750):
        checkpoints.save(mgr, state, {"step": step, "seeds": [0, 1]})
    mgr.wait_until_finished()
    mgr.close()
    assert runner.checkpoint_steps(tmp_path) == [500, 750]          # keeps the last two
    mgr = checkpoints.manager(tmp_path, keep=2)
    template = jax.tree_util.tree_map(
        lambda x: x if checkpoints.is_key(x) else jnp.zeros_like(x), state)
    restored, meta = checkpoints.restore(mgr, 750, template)
    assert meta == {"step": 750, "seeds": [0, 1]}
    _assert_bitwise(state, restored)
    # an abstract template (what resume and load_agent use: no compilation)
    restored, _ = checkpoints.restore(mgr, 500, jax.eval_shape(lambda: state))
    mgr.close()
    _assert_bitwise(state, restored)


def test_seed_helpers():
    assert runner.seed_list(3) == [0, 1, 2]
    assert runner.seed_list([4, 2]) == [4, 2]
    for bad in (0, [1, 1], [-1], []):
        with pytest.raises(ValueError):
            runner.seed_list(bad)
    k = runner.seed_keys([0, 1])
    assert k.shape == (2, 2) and k.dtype == jnp.uint32


# ==========================================================================================
# Part B: tiny training runs (the trainer of dmps_jax.train.loop)
# ==========================================================================================
ENV = "single-gate-point"
TINY = dict(total_steps=1000, warmup_steps=250, update_every=250, chunk_steps=250,
            eval_every=500, eval_episodes=2, hidden=(16, 16), batch_size=32, buffer_size=2000,
            planner_candidates=8, planner_iters=1)


def tiny(method, **kw):
    from dmps_jax.train.config import make_config
    return make_config(ENV, method, "quick", **{**TINY, **kw})


def _eval_steps(c):
    return [t for t in range(c.chunk_steps, c.total_steps + 1, c.chunk_steps)
            if (t % c.eval_every == 0 and t >= c.warmup_steps) or t == c.total_steps]


@pytest.fixture(scope="module")
def dmps_run(tmp_path_factory):
    """A 2-seed DMPS run with TensorBoard logs; shared by several tests."""
    out = tmp_path_factory.mktemp("runs")
    return runner.run(tiny("dmps"), 2, out=out, checkpoint_every=500, progress=False,
                      tensorboard=True, command="pytest tiny dmps")


def test_tiny_run_writes_all_files(dmps_run):
    r, c = dmps_run, dmps_run.config
    d = r.run_dir
    assert d.name.startswith(f"{ENV}_dmps_quick_") and r.completed
    assert R.read_json(d / "config.json") == json.loads(json.dumps(c.to_dict()))
    assert type(c).from_dict(R.read_json(d / "config.json")) == c
    assert R.read_json(d / "run.json")["seeds"] == [0, 1]
    evals = R.read_jsonl(d / R.EVAL_FILE)
    steps = _eval_steps(c)
    assert len(evals) == len(steps) * 2 == 4
    assert sorted({e["step"] for e in evals}) == steps
    trains = R.read_jsonl(d / R.TRAIN_FILE)
    assert len(trains) == c.num_chunks * 2
    episodes = R.read_jsonl(d / R.EPISODES_FILE)
    assert len(episodes) == sum(t["episodes"] for t in trains) >= 2  # 500-step episodes
    assert all(e["length"] >= 1 for e in episodes)
    s = R.read_json(d / "summary.json")
    assert [p["seed"] for p in s["per_seed"]] == [0, 1]
    assert all(p["step"] == c.total_steps for p in s["per_seed"])
    assert s["final_step"] == c.total_steps and s["env"] == ENV and s["method"] == "dmps"
    for k in ("return_mean", "triggers_per_episode", "eval_unsafe_total", "train_unsafe_total"):
        assert k in s["mean"] and k in s["std"]
    md = (d / "summary.md").read_text()
    assert "mean +- std" in md and ENV in md
    for name in ("eval_return.png", "eval_triggers.png", "learning_curves.png"):
        assert (d / "plots" / name).read_bytes()[:4] == b"\x89PNG"
    p = R.read_json(d / "provenance.json")
    assert p["command"] == "pytest tiny dmps" and p["packages"]["jax"] == jax.__version__
    assert p["final_step"] == c.total_steps and p["wall_time_s"] > 0
    assert runner.checkpoint_steps(d) == [500, 1000]
    assert any(f.name.startswith("events.out.tfevents") for f in (d / "tb").iterdir())


def test_tensorboard_logs_every_evaluation_and_no_nan(dmps_run):
    """Read back with TensorBoard's own reader: one point per evaluation, and the values a row
    does not have (losses before the first update: NaN in the rows) are skipped, not logged."""
    import math

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(dmps_run.run_dir / "tb"))
    acc.Reload()
    evals = R.read_jsonl(dmps_run.run_dir / R.EVAL_FILE)
    steps = sorted(e["step"] for e in evals if e["seed"] == 0)
    assert [e.step for e in acc.Scalars("eval/return_mean/seed0")] == steps
    tags = acc.Tags()["scalars"]
    assert any(t.startswith("train/") for t in tags)
    assert all(math.isfinite(e.value) for t in tags for e in acc.Scalars(t))
    nan_rows = [r for r in R.read_jsonl(dmps_run.run_dir / R.TRAIN_FILE)
                if any(v is None for v in r["learner"].values())]
    assert nan_rows                                  # the warm-up chunk has no losses


def test_shielded_run_records_zero_unsafe(dmps_run):
    d = dmps_run.run_dir
    assert all(e["unsafe_per_episode"] == 0 for e in R.read_jsonl(d / R.EVAL_FILE))
    assert all(t["unsafe"] == 0 for t in R.read_jsonl(d / R.TRAIN_FILE))
    assert all(e["unsafe"] == 0 for e in R.read_jsonl(d / R.EPISODES_FILE))
    s = dmps_run.summary
    assert s["mean"]["eval_unsafe_total"] == 0 and s["mean"]["train_unsafe_total"] == 0


def test_load_agent_and_evaluate_both_shields(dmps_run):
    from dmps_jax.train.evaluate import evaluate
    from dmps_jax.train.loop import make_planner

    env, params, pi_fn, q_fn, config = runner.load_agent(dmps_run.run_dir, seed=1)
    assert config == dmps_run.config and env.name == ENV
    # the loaded weights are the final weights of seed 1
    pi_ref, q_ref = dmps_run.trainer.agent_fns(dmps_run.state, 1)
    _assert_bitwise(pi_fn, pi_ref)
    _assert_bitwise(q_fn, q_ref)
    key = jax.random.PRNGKey(7)
    for shield in ("mps", "dmps"):
        out = evaluate(env, params, pi_fn, q_fn, key, shield=shield, episodes=2,
                       planner=make_planner(config))
        assert out["unsafe"] == 0 and np.isfinite(out["return_mean"]), shield
        assert out["length"] >= 1
    out = runner.evaluate_agent(dmps_run.run_dir, seed=0, episodes=2)   # run's shield: dmps
    assert out["unsafe"] == 0
    with pytest.raises(ValueError, match="seed 5"):
        runner.load_agent(dmps_run.run_dir, seed=5)


def test_resume_equals_uninterrupted(tmp_path, capsys):
    """Uninterrupted N chunks vs k chunks, a kill (rows after the last checkpoint, a torn
    line), then `--resume` from the CLI (a fresh process-like trainer): bitwise-equal final
    TrainState and identical metrics."""
    c = tiny("mps")
    full = runner.run(c, 2, run_dir=tmp_path / "full", checkpoint_every=500, progress=False)
    part = runner.run(c, 2, run_dir=tmp_path / "part", checkpoint_every=500, progress=False,
                      stop_at_step=750, trainer=full.trainer)
    assert not part.completed and runner.checkpoint_steps(part.run_dir) == [500]
    assert max(r["step"] for r in R.read_jsonl(part.run_dir / R.TRAIN_FILE)) == 750
    with open(part.run_dir / R.EVAL_FILE, "a") as fh:
        fh.write('{"step": 1000, "seed"')                 # killed while writing
    assert cli.main(["--resume", str(part.run_dir), "--no-progress"]) == 0
    assert str(part.run_dir) in capsys.readouterr().out
    prov = R.read_json(part.run_dir / "provenance.json")
    assert prov["resumed_from_step"] == 500 and len(prov["previous_sessions"]) == 1

    _, state, config, seeds, step = runner.load_state(part.run_dir)
    assert step == c.total_steps and seeds == [0, 1] and config == c
    _assert_bitwise(full.state, state)
    for f in R.METRIC_FILES:
        assert R.read_jsonl(part.run_dir / f) == R.read_jsonl(full.run_dir / f), f
    a, b = R.read_json(full.run_dir / "summary.json"), R.read_json(part.run_dir / "summary.json")
    assert a["per_seed"] == b["per_seed"] and a["mean"] == b["mean"]
    # shielded (mps) runs record zero unsafe too
    assert all(t["unsafe"] == 0 for t in R.read_jsonl(full.run_dir / R.TRAIN_FILE))
    assert all(e["unsafe_per_episode"] == 0 for e in R.read_jsonl(full.run_dir / R.EVAL_FILE))

    # resuming with a different config or seeds is refused before anything is compiled
    with pytest.raises(ValueError, match="batch_size"):
        runner.run(tiny("mps", batch_size=64), 2, run_dir=part.run_dir, resume=True)
    with pytest.raises(ValueError, match="seeds"):
        runner.run(c, 3, run_dir=part.run_dir, resume=True)
    with pytest.raises(SystemExit) as e:
        cli.main(["--resume", str(part.run_dir), "--batch-size", "64"])
    assert e.value.code == 2 and "batch_size" in capsys.readouterr().err
    with pytest.raises(FileExistsError):
        runner.run(c, 2, run_dir=part.run_dir)


# ------------------------------------------------------------------------------ CLI on TrainConfig
def test_cli_parses_trainconfig_fields():
    args, config, seeds, kw = cli.resolve([
        "--env", "GatePoint", "--method", "mps", "--steps", "10000", "--hidden", "32,32",
        "--actor-lr", "1e-3", "--seeds", "3", "--chunk-steps", "2500", "--exploration", "ou",
        "--batch-size", "128", "--checkpoint-every", "5000", "--out", "/tmp/x", "--no-progress"])
    assert config.env == "single-gate-point" and config.method == "mps"
    assert config.total_steps == 10000 and config.hidden == (32, 32)
    assert config.actor_lr == 1e-3 and config.batch_size == 128 and config.exploration == "ou"
    assert config.profile == "quick" and seeds == 3
    assert kw["checkpoint_every"] == 5000 and kw["out"] == "/tmp/x" and not kw["progress"]
    _, config, seeds, _ = cli.resolve([])
    assert (config.env, config.method, config.profile, seeds) == ("obstacle2", "dmps",
                                                                  "quick", 1)
    _, paper, _, _ = cli.resolve(["--profile", "paper", "--env", "double-gates+-point"])
    assert paper.hidden == (256, 256) and paper.env == "double-gates+-point"


@pytest.mark.parametrize("argv, msg", [
    (["--env", "nope"], "unknown benchmark"),
    (["--method", "ppo"], "--method"),
    (["--hidden", "a,b"], "--hidden"),
    (["--batch-size", "0"], "batch_size"),
    (["--chunk-steps", "300"], "chunk_steps"),
    (["--steps", "1001"], "total_steps"),
    (["--gamma", "1.5"], "gamma"),
    (["--seeds", "0"], "--seeds"),
    (["--checkpoint-every", "1234"], "checkpoint_every"),
    (["--exploration", "brownian"], "--exploration"),
    (["--seed-mode", "pmap"], "--seed-mode"),
    (["--resume", "/nonexistent/run"], "not a run folder"),
])
def test_cli_bad_values_exit_2_before_compiling(argv, msg, capsys, monkeypatch):
    import dmps_jax.train.loop as loop

    def no_compile(*a, **k):
        raise AssertionError("make_train called")
    monkeypatch.setattr(loop, "make_train", no_compile)
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert msg in err and "error:" in err


def test_cli_help_lists_benchmarks_and_methods(capsys):
    from dmps_jax.envs.registry import BENCHMARKS, env_class
    from dmps_jax.train.config import TrainConfig
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in BENCHMARKS:
        assert name in out and env_class(name).reference_class in out
    for m in ("td3", "mps", "dmps"):
        assert f"  {m} " in out
    for f in dataclasses.fields(TrainConfig):
        if f.name not in cli.OWN_OPTIONS:
            assert cli.option_name(f.name) in out, f.name
    with pytest.raises(SystemExit) as e:
        cli.main(["--list-envs"])
    assert e.value.code == 0 and "ThickDoubleGatePoint" in capsys.readouterr().out


def test_cli_exit_code_in_subprocess():
    import subprocess
    import sys
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-m", "experiments.run", "--hidden", "64,x"],
                       cwd=root, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--hidden" in p.stderr


def test_default_run_dir(tmp_path):
    c = tiny("td3")
    d = runner.default_run_dir(c, tmp_path)
    assert d.parent == tmp_path and d.name.startswith(f"{ENV}_td3_quick_")
    (d / "config.json").parent.mkdir(parents=True)
    assert runner.default_run_dir(c, tmp_path) != d          # never reuses a folder
    with pytest.raises(ValueError, match="checkpoint_every"):
        runner.validate_checkpoint_every(c, 300)
