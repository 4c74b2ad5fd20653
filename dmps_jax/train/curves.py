"""Learning-curve pictures of a run's evaluation rows (``plots/*.png``)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np


def _steps_label(x, _pos=None) -> str:
    """An env-step tick: 25k, 1.5M (full numbers crowd each other past 100,000)."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"


def steps_axis(ax) -> None:
    """Label ``ax``'s x axis as env steps, ticks as `_steps_label`."""
    from matplotlib.ticker import FuncFormatter

    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(FuncFormatter(_steps_label))


def seed_curves(evals: Sequence[Mapping], key: str):
    """(steps, values[S, T], seeds) for the evaluation steps every seed has."""
    seeds = sorted({r["seed"] for r in evals})
    by = {(r["seed"], r["step"]): r.get(key) for r in evals}
    steps = sorted({r["step"] for r in evals})
    steps = [t for t in steps if all((s, t) in by for s in seeds)]
    vals = np.array([[np.nan if by[(s, t)] is None else by[(s, t)] for t in steps]
                     for s in seeds], dtype=float)
    return np.asarray(steps), vals, seeds


def plot_learning_curves(evals: Sequence[Mapping], out_dir: str | os.PathLike,
                         title: str = "") -> list[Path]:
    """Write ``eval_return.png``, ``eval_triggers.png`` and ``learning_curves.png`` (those two
    panels and the unsafe steps per episode beside them) under ``out_dir``: mean over seeds, a
    min-max band and the per-seed curves.
    Returns the paths written (none if there are no evaluation rows)."""
    if not evals:
        return []
    from matplotlib.figure import Figure   # no pyplot: never touches the global backend

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    panels = (("return_mean", "evaluation return", "eval_return.png"),
              ("triggers_per_episode", "shield triggers per episode", "eval_triggers.png"))
    unsafe_panel = ("unsafe_per_episode", "unsafe steps per episode", None)

    def draw(ax, key, label):
        steps, vals, seeds = seed_curves(evals, key)
        if len(steps) == 0:
            return
        with np.errstate(all="ignore"):
            mean = np.nanmean(vals, axis=0)
            lo, hi = np.nanmin(vals, axis=0), np.nanmax(vals, axis=0)
        if len(seeds) > 1:
            for v in vals:
                ax.plot(steps, v, color="C0", alpha=0.25, lw=0.8)
            ax.fill_between(steps, lo, hi, color="C0", alpha=0.2, label="min-max over seeds")
        ax.plot(steps, mean, color="C0", lw=2, marker="o" if len(steps) < 30 else None,
                ms=3, label=f"mean over {len(seeds)} seed(s)")
        steps_axis(ax)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)

    written = []
    for key, label, name in panels:
        fig = Figure(figsize=(6, 4), dpi=100)
        ax = fig.add_subplot()
        draw(ax, key, label)
        if title:
            ax.set_title(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(out_dir / name)
        written.append(out_dir / name)
    fig = Figure(figsize=(16, 4), dpi=100)
    axes = fig.subplots(1, 3)
    for ax, (key, label, _) in zip(axes, panels + (unsafe_panel,)):
        draw(ax, key, label)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "learning_curves.png")
    written.append(out_dir / "learning_curves.png")
    return written


def plot_critic_health(trains: Sequence[Mapping], health: Mapping, out_dir: str | os.PathLike,
                       title: str = "") -> Path | None:
    """``critic_health.png`` under ``out_dir``: each seed's critic value per chunk
    (`dmps_jax.train.health.critic_value` of its train rows: ``q_max``, else the mean
    Q1(s, pi(s))) against ``health["bound"]`` (`dmps_jax.train.health.critic_health`), the
    chunks above it marked; a log value axis when the values span more than 100x. Returns
    its path (None if no row has a critic value)."""
    from matplotlib.figure import Figure

    from dmps_jax.train.health import bound_name, critic_value

    series: dict[int, list[tuple[int, float]]] = {}
    name = ""
    for row in trains:
        value, n = critic_value(row)
        if value is not None and np.isfinite(value):
            series.setdefault(row["seed"], []).append((row["step"], value))
            name = name or n
    if not series:
        return None
    bound = float(health["bound"])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(7, 4), dpi=100)
    ax = fig.add_subplot()
    for i, (seed, pts) in enumerate(sorted(series.items())):
        steps, vals = np.array(pts, dtype=float).T
        ax.plot(steps, vals, color=f"C{i % 10}", lw=1.2, label=f"seed {seed}")
        over = vals > bound
        if over.any():
            ax.plot(steps[over], vals[over], "x", color=f"C{i % 10}", ms=5)
    ax.axhline(bound, color="red", ls="--", lw=1.5, label=f"{bound_name(health)} {bound:.1f}")
    allv = np.concatenate([np.array(p, dtype=float)[:, 1] for p in series.values()])
    pos = allv[allv > 0]
    if pos.size and bound > 0 and max(pos.max(), bound) > 100 * max(min(pos.min(), bound),
                                                                    1e-3):
        ax.set_yscale("symlog", linthresh=1.0)
    steps_axis(ax)
    ax.set_ylabel("largest Q of the training batches" if name == "q_max"
                  else "mean Q1(s, pi(s)) of the training batches")
    over_n = int(health.get("chunks_over", 0))
    ax.set_title((title + "\n" if title else "") + f"critic health: {over_n} of "
                 f"{health.get('chunks', 0)} chunk rows above the bound (x)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "critic_health.png")
    return out_dir / "critic_health.png"
