"""The host loop around ``Trainer.run_chunk``: progress, metrics, checkpoints, resume, results.

``run(config, seeds=5)`` trains every seed at once (the trainer vmaps or maps over them) and
writes a results folder (layout in `dmps_jax.train.results`) under ``runs/`` by default:
``runs/<env>_<method>_<profile>_<timestamp>``. The loop calls the jitted, state-donating
``run_chunk`` once per ``config.chunk_steps`` env steps, writes the chunk's metrics rows as they
arrive, and saves an orbax checkpoint of the full ``TrainState`` (agents, optimisers, replay
buffers, env states, noise states, rngs, step) every ``checkpoint_every`` steps and at the end,
keeping the last ``keep_checkpoints``.

Resume: ``run(..., run_dir=RUN, resume=True)`` (or ``resume(RUN)``) restores the latest
checkpoint, cuts the metrics files back to its step (rows a killed run wrote after it are
dropped) and continues. The config and seeds must equal the stored ones (``ValueError``
otherwise). The restored state is the bit-exact state at that step and the same compiled chunk
body runs on it, so a resumed run ends in exactly the state (and writes exactly the metrics) of an
uninterrupted run with the same seeds - bitwise on CPU. A killed run loses at most the work since
its last checkpoint.

``load_agent(run_dir, seed)`` gives back ``(env, params, pi_fn, q_fn, config)`` for evaluation
through either shield with `dmps_jax.train.evaluate.evaluate` (see `evaluate_agent`).
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.train import results as R

DEFAULT_OUT = "runs"
CHECKPOINT_DIR = "checkpoints"
CONFIG_FILE = "config.json"
RUN_FILE = "run.json"
SUMMARY_JSON = "summary.json"
SUMMARY_MD = "summary.md"
PROVENANCE_FILE = "provenance.json"
PLOTS_DIR = "plots"
TB_DIR = "tb"


# ------------------------------------------------------------------------------------------
# small helpers
# ------------------------------------------------------------------------------------------
def seed_list(seeds: int | Sequence[int]) -> list[int]:
    """``5 -> [0, 1, 2, 3, 4]``; a sequence of ints is taken as is (distinct, >= 0)."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {seeds}")
        return list(range(int(seeds)))
    out = [int(s) for s in seeds]
    if not out or len(set(out)) != len(out) or min(out) < 0:
        raise ValueError(f"seeds must be distinct non-negative ints, got {list(seeds)}")
    return out


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    """The (S, 2) uint32 keys ``Trainer.init`` takes: ``PRNGKey(seed)`` per seed."""
    return jnp.stack([jax.random.PRNGKey(s) for s in seeds])


def _config_dict(config) -> dict:
    return json.loads(json.dumps(R.to_jsonable(config.to_dict())))


def _config_class():
    from dmps_jax.train.config import TrainConfig
    return TrainConfig


def config_from_run(run_dir: str | os.PathLike):
    """The `TrainConfig` stored in ``run_dir/config.json``."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    return _config_class().from_dict(R.read_json(path))


def default_run_dir(config, out: str | os.PathLike = DEFAULT_OUT) -> Path:
    """``<out>/<env>_<method>_<profile>_<YYYYmmdd-HHMMSS>`` (a ``-N`` suffix if taken)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(out) / f"{config.env}_{config.method}_{config.profile}_{stamp}"
    path, n = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{n}")
        n += 1
    return path


def validate_checkpoint_every(config, checkpoint_every: int | None) -> int:
    """``checkpoint_every`` (default: ``config.eval_every``), checked to be a positive multiple
    of ``config.chunk_steps``."""
    if checkpoint_every is None:
        checkpoint_every = config.eval_every
    if (not isinstance(checkpoint_every, (int, np.integer)) or isinstance(checkpoint_every, bool)
            or checkpoint_every <= 0 or checkpoint_every % config.chunk_steps):
        raise ValueError(
            f"checkpoint_every must be a positive multiple of chunk_steps={config.chunk_steps}, "
            f"got {checkpoint_every!r}")
    return int(checkpoint_every)


def _config_diff(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    return [f"{k}: stored {a.get(k)!r}, given {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


# ------------------------------------------------------------------------------------------
# TrainState <-> host trees (what orbax writes)
# ------------------------------------------------------------------------------------------
def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_data_shape(x):
    return jax.eval_shape(jax.random.key_data, x)


def state_to_host(state):
    """A host copy of ``state`` (numpy arrays, typed PRNG keys as their key data). A real copy:
    the device buffers may be donated to the next chunk while orbax writes in the background.
    Abstract leaves (``jax.ShapeDtypeStruct``) become zero arrays of their shape (a restore
    template that costs no compilation)."""
    def leaf(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            if _is_key(x):
                x = _key_data_shape(x)
            return np.zeros(x.shape, x.dtype)
        if _is_key(x):
            x = jax.random.key_data(x)
        return np.array(x, copy=True)
    return jax.tree_util.tree_map(leaf, state)


def state_from_host(host, template):
    """Device arrays with ``template``'s dtypes (and key types) from a restored host tree;
    ``template`` may be concrete or abstract (``jax.eval_shape(trainer.init, keys)``)."""
    def leaf(h, t):
        if _is_key(t):
            impl = (jax.random.key_impl(t) if isinstance(t, jax.Array)
                    else t.dtype._impl)  # abstract: the dtype carries the impl
            return jax.random.wrap_key_data(jnp.asarray(h), impl=impl)
        return jnp.asarray(h, dtype=getattr(t, "dtype", None))
    return jax.tree_util.tree_map(leaf, host, template)


def abstract_state(trainer, seeds: Sequence[int]):
    """The ``TrainState`` shapes and dtypes, traced but not compiled or run."""
    return jax.eval_shape(trainer.init, seed_keys(seeds))


def _manager(run_dir: Path, keep: int | None = 3, read_only: bool = False):
    import orbax.checkpoint as ocp
    # read_only=True makes orbax log warnings on every open; a manager that never saves and has
    # max_to_keep=None deletes nothing, which is all a reader needs
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if read_only else keep, create=not read_only,
        enable_async_checkpointing=True)
    return ocp.CheckpointManager((run_dir / CHECKPOINT_DIR).resolve(), options=options)


def checkpoint_steps(run_dir: str | os.PathLike) -> list[int]:
    """The steps that have a (complete) checkpoint in ``run_dir``."""
    path = Path(run_dir) / CHECKPOINT_DIR
    if not path.exists():
        return []
    mgr = _manager(Path(run_dir), keep=None, read_only=True)
    try:
        return sorted(mgr.all_steps())
    finally:
        mgr.close()


def _saved_steps(mgr) -> list[int]:
    try:
        return list(mgr.all_steps())
    except Exception:
        return []


def _save(mgr, state, meta: dict) -> None:
    import orbax.checkpoint as ocp
    step = int(meta["step"])
    mgr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state_to_host(state)),
        meta=ocp.args.JsonSave(R.to_jsonable(meta))), force=True)


def _restore(mgr, step: int, template):
    import orbax.checkpoint as ocp
    restored = mgr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(state_to_host(template)),
        meta=ocp.args.JsonRestore()))
    return state_from_host(restored["state"], template), dict(restored["meta"])


# ------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------
@dataclasses.dataclass
class RunResult:
    """What `run` returns: the folder, the final ``TrainState`` (device arrays), the summary
    dict (also in ``summary.json``), the config, the seeds and the trainer."""

    run_dir: Path
    state: Any
    summary: dict
    config: Any
    seeds: list[int]
    trainer: Any
    completed: bool

    @property
    def summary_markdown(self) -> str:
        return R.summary_markdown(self.summary)


def _progress(total: int, initial: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm
    return tqdm(total=total, initial=initial, unit="step", unit_scale=True, desc=desc,
                dynamic_ncols=True, disable=not enabled, smoothing=0.3, mininterval=0.5)


def run(config, seeds: int | Sequence[int] | None = None, *, out: str | os.PathLike = DEFAULT_OUT,
        run_dir: str | os.PathLike | None = None, resume: bool = False,
        checkpoint_every: int | None = None, keep_checkpoints: int = 3,
        tensorboard: bool = False, progress: bool = True, stop_at_step: int | None = None,
        command: Sequence[str] | str | None = None, trainer=None) -> RunResult:
    """Train ``config`` for ``seeds`` (a count, meaning 0..N-1, or a list; default 1, or the
    stored seeds on resume) and write the results folder; returns a `RunResult`.

    ``run_dir``: the folder (default `default_run_dir` under ``out``). ``resume=True``: continue
    the run in ``run_dir`` from its latest checkpoint (``config`` may be ``None`` to take the
    stored one; otherwise it must equal it). ``checkpoint_every``: env steps between checkpoints
    (a multiple of ``config.chunk_steps``; default ``config.eval_every``); a checkpoint is also
    written after the last step. ``stop_at_step``: stop after the chunk that reaches this step
    (as if killed there; rows after the last checkpoint are dropped on resume).
    ``tensorboard``: also log scalars to ``<run>/tb``. ``trainer``: reuse a `Trainer` made for
    this same config (its compiled chunk function is reused; e.g. several runs in one process).
    """
    from dmps_jax.train.loop import make_train

    t_start = time.time()
    if resume:
        if run_dir is None:
            raise ValueError("resume=True needs run_dir")
        run_dir = Path(run_dir)
        stored_cfg = config_from_run(run_dir)
        stored_run = R.read_json(run_dir / RUN_FILE) if (run_dir / RUN_FILE).exists() else {}
        if config is None:
            config = stored_cfg
        else:
            diff = _config_diff(_config_dict(stored_cfg), _config_dict(config))
            if diff:
                raise ValueError(f"cannot resume {run_dir}: the config differs from the stored "
                                 "one:\n  " + "\n  ".join(diff))
        stored_seeds = stored_run.get("seeds")
        if seeds is None:
            seeds = stored_seeds if stored_seeds is not None else 1
        elif stored_seeds is not None and seed_list(seeds) != list(stored_seeds):
            raise ValueError(f"cannot resume {run_dir}: seeds {seed_list(seeds)} differ from "
                             f"the stored seeds {stored_seeds}")
        if checkpoint_every is None:
            checkpoint_every = stored_run.get("checkpoint_every")
    else:
        if config is None:
            raise ValueError("config is required unless resume=True")
        seeds = 1 if seeds is None else seeds
        run_dir = Path(run_dir) if run_dir is not None else default_run_dir(config, out)
        if (run_dir / CONFIG_FILE).exists():
            raise FileExistsError(f"{run_dir} already holds a run; pass resume=True to continue "
                                  "it or choose another folder")
    seeds = seed_list(seeds)
    checkpoint_every = validate_checkpoint_every(config, checkpoint_every)
    if stop_at_step is not None and stop_at_step % config.chunk_steps:
        raise ValueError(f"stop_at_step must be a multiple of chunk_steps={config.chunk_steps}")

    run_dir.mkdir(parents=True, exist_ok=True)
    if trainer is None:
        trainer = make_train(config)
    elif _config_dict(trainer.config) != _config_dict(config):
        raise ValueError("trainer.config differs from config")
    keys = seed_keys(seeds)

    mgr = _manager(run_dir, keep=keep_checkpoints)
    start_step = 0
    prev_sessions: list = []
    latest = mgr.latest_step() if resume else None
    if latest is None:
        state = trainer.init(keys)
    if resume:
        if latest is not None:
            state, meta = _restore(mgr, latest, abstract_state(trainer, seeds))
            start_step = int(np.asarray(state.step))
            if start_step != latest or meta.get("seeds", seeds) != seeds:
                raise RuntimeError(f"checkpoint {latest} in {run_dir} is inconsistent "
                                   f"(state step {start_step}, seeds {meta.get('seeds')})")
        for f in R.METRIC_FILES:
            R.truncate_jsonl(run_dir / f, start_step)
        if (run_dir / PROVENANCE_FILE).exists():
            old = R.read_json(run_dir / PROVENANCE_FILE)
            prev_sessions = old.pop("previous_sessions", []) + [old]
    else:
        for f in R.METRIC_FILES:
            (run_dir / f).parent.mkdir(parents=True, exist_ok=True)
            (run_dir / f).write_text("")
    R.write_json(run_dir / CONFIG_FILE, _config_dict(config))
    run_info = {"seeds": seeds, "checkpoint_every": checkpoint_every,
                "keep_checkpoints": keep_checkpoints, "status": "running",
                "step": start_step, "total_steps": config.total_steps}
    R.write_json(run_dir / RUN_FILE, run_info)
    prov = R.provenance(command=command, run_dir=str(run_dir), resumed_from_step=(
        start_step if resume else None))
    R.write_json(run_dir / PROVENANCE_FILE, {**prov, "previous_sessions": prev_sessions})

    writers = {f: R.JsonlWriter(run_dir / f) for f in R.METRIC_FILES}
    tb = R.TensorBoardLogger(run_dir / TB_DIR) if tensorboard else None
    total = int(config.total_steps)
    chunk = int(config.chunk_steps)
    step = start_step
    last_eval: list[dict] = []
    t_loop = time.time()
    first_chunk_s = None
    t_after_first = None
    steps_after_first = 0
    bar = _progress(total, start_step, progress,
                    f"{config.env} {config.method} x{len(seeds)}")
    try:
        while step < total:
            t0 = time.time()
            state, metrics = trainer.run_chunk(state)
            metrics = jax.device_get(metrics)
            new_step = int(np.asarray(metrics["step"]))
            if new_step != step + chunk:
                raise RuntimeError(f"run_chunk advanced {step} -> {new_step}, expected +{chunk}")
            step = new_step
            if first_chunk_s is None:
                first_chunk_s = time.time() - t0
                t_after_first = time.time()
            else:
                steps_after_first += chunk
            evs = R.eval_rows(metrics, seeds)
            eps = R.episode_rows(metrics, seeds)
            trs = R.train_rows(metrics, seeds)
            writers[R.EVAL_FILE].write(evs)
            writers[R.EPISODES_FILE].write(eps)
            writers[R.TRAIN_FILE].write(trs)
            if tb is not None:
                tb.log(evs, eps, trs)
            if evs:
                last_eval = evs
            post = {}
            if last_eval:
                post["eval_ret"] = f"{np.mean([r['return_mean'] for r in last_eval]):.2f}"
                post["eval_trig"] = f"{np.mean([r['triggers_per_episode'] for r in last_eval]):.2f}"
            if eps:
                post["ep_ret"] = f"{np.mean([r['return'] for r in eps]):.2f}"
            post["unsafe"] = sum(r["unsafe"] for r in trs)
            bar.set_postfix(post, refresh=False)
            bar.update(chunk)
            if step % checkpoint_every == 0 or step == total:
                _save(mgr, state, {"step": step, "seeds": seeds,
                                   "config": _config_dict(config)})
                run_info["step"] = step
                R.write_json(run_dir / RUN_FILE, run_info)
            if stop_at_step is not None and step >= stop_at_step:
                break
    except KeyboardInterrupt:
        bar.close()
        last = max([s for s in [start_step if resume else None, *_saved_steps(mgr)]
                    if s is not None], default=None)
        print(f"\ninterrupted at step {step}; last checkpoint: "
              f"{'none' if last is None else f'step {last}'}; resume with:\n"
              f"  python -m experiments.run --resume {run_dir}", file=sys.stderr)
        raise
    finally:
        bar.close()
        for w in writers.values():
            w.close()
        if tb is not None:
            tb.close()
        mgr.wait_until_finished()
        mgr.close()

    completed = step >= total
    wall = time.time() - t_start
    loop_s = time.time() - t_loop
    rate = (steps_after_first / (time.time() - t_after_first)
            if steps_after_first and t_after_first else None)
    sessions_wall = sum(s.get("wall_time_s") or 0.0 for s in prev_sessions) + wall
    info = {
        "env": config.env, "method": config.method, "profile": config.profile,
        "total_steps": total, "final_step": step, "completed": completed,
        "wall_time_s": sessions_wall, "session_wall_time_s": wall, "loop_time_s": loop_s,
        "first_chunk_s": first_chunk_s, "env_steps_per_s": rate,
        "env_steps_per_s_note": "all seeds' steps count once (steps of one seed); updates and "
                                "evaluations included; the first (compiling) chunk excluded",
        "run_dir": str(run_dir),
    }
    summary = write_results(run_dir, config, seeds, info)
    from dmps_jax.train.plots import write_run_pictures
    write_run_pictures(run_dir, trainer, state, seeds)   # plots/episode.png
    run_info.update(status="completed" if completed else "stopped", step=step)
    R.write_json(run_dir / RUN_FILE, run_info)
    R.write_json(run_dir / PROVENANCE_FILE, {
        **prov, "wall_time_s": wall, "final_step": step, "completed": completed,
        "env_steps_per_s": rate, "first_chunk_s": first_chunk_s,
        "peak_rss_mb": R.peak_rss_mb(), "previous_sessions": prev_sessions})
    return RunResult(run_dir=run_dir, state=state, summary=summary, config=config, seeds=seeds,
                     trainer=trainer, completed=completed)


def write_results(run_dir: str | os.PathLike, config, seeds: Sequence[int],
                  info: dict | None = None) -> dict:
    """(Re)write summary.json, summary.md and the plots from the metrics files."""
    run_dir = Path(run_dir)
    evals = R.read_jsonl(run_dir / R.EVAL_FILE)
    trains = R.read_jsonl(run_dir / R.TRAIN_FILE)
    summary = R.summarize(evals, trains, seeds, config.eval_episodes, info)
    R.write_json(run_dir / SUMMARY_JSON, summary)
    (run_dir / SUMMARY_MD).write_text(R.summary_markdown(summary))
    R.plot_learning_curves(evals, run_dir / PLOTS_DIR,
                           title=f"{config.env} / {config.method} / {config.profile}")
    return summary


def resume(run_dir: str | os.PathLike, **kwargs) -> RunResult:
    """Continue the run in ``run_dir`` from its latest checkpoint with its stored config."""
    return run(kwargs.pop("config", None), run_dir=run_dir, resume=True, **kwargs)


# ------------------------------------------------------------------------------------------
# loading a trained agent back
# ------------------------------------------------------------------------------------------
def load_state(run_dir: str | os.PathLike, step: int | None = None):
    """``(trainer, state, config, seeds, step)`` from a run's checkpoint (latest by default)."""
    from dmps_jax.train.loop import make_train

    run_dir = Path(run_dir)
    config = config_from_run(run_dir)
    run_info = R.read_json(run_dir / RUN_FILE) if (run_dir / RUN_FILE).exists() else {}
    seeds = run_info.get("seeds", [0])
    mgr = _manager(run_dir, keep=None, read_only=True)
    try:
        steps = sorted(mgr.all_steps())
        if not steps:
            raise FileNotFoundError(f"{run_dir} has no checkpoint")
        if step is None:
            step = steps[-1]
        elif step not in steps:
            raise ValueError(f"no checkpoint at step {step} in {run_dir}; have {steps}")
        trainer = make_train(config)
        state, _ = _restore(mgr, step, abstract_state(trainer, seeds))
    finally:
        mgr.close()
    return trainer, state, config, seeds, step


def load_agent(run_dir: str | os.PathLike, seed: int = 0, step: int | None = None):
    """``(env, params, pi_fn, q_fn, config)`` of one seed of a trained run (latest checkpoint by
    default): the benchmark env and its default params, the deterministic actor and the first
    critic as ``jax.tree_util.Partial`` pytrees (``pi_fn(obs) -> action``, ``q_fn(obs, action)``),
    ready for `dmps_jax.train.evaluate.evaluate` through either shield."""
    from dmps_jax.envs.registry import make

    trainer, state, config, seeds, _ = load_state(run_dir, step)
    if seed not in seeds:
        raise ValueError(f"seed {seed} is not in this run (seeds {seeds})")
    pi_fn, q_fn = trainer.agent_fns(state, seeds.index(seed))
    env, params = make(config.env)
    return env, params, pi_fn, q_fn, config


def evaluate_agent(run_dir: str | os.PathLike, seed: int = 0, shield: str | None = None,
                   episodes: int = 10, key: int | jax.Array = 0, planner=None,
                   step: int | None = None) -> dict:
    """Evaluate a trained seed through ``shield`` ("dmps", "mps" or "none"; default: the run's
    method, "none" for td3) with `dmps_jax.train.evaluate.evaluate`. ``planner``: default the
    run's own planner for a dmps run, else evaluate's default (``ShootingPlanner()``)."""
    from dmps_jax.train.evaluate import evaluate

    env, params, pi_fn, q_fn, config = load_agent(run_dir, seed, step)
    if shield is None:
        shield = {"td3": "none"}.get(config.method, config.method)
    if planner is None and shield == "dmps" and config.method == "dmps":
        from dmps_jax.train.loop import make_planner
        planner = make_planner(config)        # the planner the agent was trained with
    if isinstance(key, (int, np.integer)):
        key = jax.random.PRNGKey(int(key))
    return evaluate(env, params, pi_fn, q_fn, key, shield=shield, episodes=episodes,
                    planner=planner)
