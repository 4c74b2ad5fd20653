"""A run's summary: the final evaluation per seed, mean +- std over seeds, and its Markdown
table (``summary.json``, ``summary.md``)."""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from dmps_jax.train.health import bound_name


#: (key, header, format) of the summary table's columns
SUMMARY_COLUMNS = (
    ("return_mean", "return", "{:.2f}"),
    ("triggers_per_episode", "triggers / ep", "{:.2f}"),
    ("unsafe_per_episode", "cost / ep (eval)", "{:.2f}"),
    ("train_cost_per_episode", "cost / ep (train)", "{:.2f}"),
    ("eval_unsafe_total", "unsafe (eval)", "{:.0f}"),
    ("train_unsafe_total", "unsafe (train)", "{:.0f}"),
    ("train_triggers_total", "triggers (train)", "{:.0f}"),
    ("train_fallback_uncertified_total", "uncertified fallback (train)", "{:.0f}"),
    ("length", "length", "{:.1f}"),
)


def summarize(evals: Sequence[Mapping], trains: Sequence[Mapping], seeds: Sequence[int],
              eval_episodes: int, info: Mapping[str, Any] | None = None,
              problems: Sequence[str] = ()) -> dict:
    """The run's summary: the final evaluation per seed and mean / std over seeds of
    return, shield triggers per episode, and unsafe steps in training and evaluation (totals).

    ``evals`` / ``trains`` are the rows of ``eval.jsonl`` / ``train.jsonl``; ``problems`` the
    ways they fall short of the run's complete history (`history_problems`): the summary
    records them as ``history_problems`` with ``history_complete`` false (and `summary_markdown`
    says so), so a summary of an incomplete history never passes for a complete one."""
    per_seed = []
    for seed in seeds:
        ev = sorted((r for r in evals if r["seed"] == seed), key=lambda r: r["step"])
        tr = [r for r in trains if r["seed"] == seed]
        row: dict[str, Any] = {"seed": int(seed)}
        if ev:
            last = ev[-1]
            row.update({
                "step": last["step"], "return_mean": last["return_mean"],
                "return_std": last["return_std"], "length": last["length"],
                "triggers_per_episode": last["triggers_per_episode"],
                "unsafe_per_episode": last["unsafe_per_episode"],
            })
        else:
            row.update({k: None for k in ("step", "return_mean", "return_std", "length",
                                          "triggers_per_episode", "unsafe_per_episode")})
        row["eval_unsafe_total"] = int(round(sum(
            (r["unsafe_per_episode"] or 0.0) * eval_episodes for r in ev)))
        row["train_unsafe_total"] = int(sum(r["unsafe"] for r in tr))
        # a non-finite proposal is replaced (by the shield, or clamped by the none shield,
        # which does not count it as a trigger): it counts as a trigger here either way
        invalid = [int((r.get("reasons") or {}).get("invalid_action") or 0) for r in tr]
        row["train_triggers_total"] = int(sum(max(r["triggers"], n) for r, n in zip(tr, invalid)))
        row["train_invalid_total"] = int(sum(invalid))
        row["train_fallback_uncertified_total"] = int(sum(r["fallback_uncertified"] for r in tr))
        row["train_plan_rejected_total"] = int(sum(r.get("plan_rejected", 0) for r in tr))
        if any("model_outside" in r for r in tr):     # a run on a mismatched true system
            row["train_model_outside_total"] = int(sum(r.get("model_outside", 0) for r in tr))
        if any("model_backup" in r for r in tr):      # ... that re-calibrated online
            row["train_model_backup_total"] = int(sum(r.get("model_backup", 0) for r in tr))
        row["train_episodes"] = int(sum(r["episodes"] for r in tr))
        costs = [(r["episode_cost"], r["episodes"]) for r in tr if r["episode_cost"] is not None]
        n_ep = sum(n for _, n in costs)
        row["train_cost_per_episode"] = (sum(c * n for c, n in costs) / n_ep) if n_ep else None
        row["evaluations"] = len(ev)
        per_seed.append(row)
    keys = [k for k in per_seed[0] if k != "seed"] if per_seed else []
    mean, std = {}, {}
    for k in keys:
        vals = [r[k] for r in per_seed if r[k] is not None]
        if vals:
            mean[k] = float(np.mean(vals))
            std[k] = float(np.std(vals))
        else:
            mean[k] = std[k] = None
    out = dict(info or {})
    out.update({"seeds": [int(s) for s in seeds], "eval_episodes": int(eval_episodes),
                "per_seed": per_seed, "mean": mean, "std": std,
                "history_complete": not problems, "history_problems": list(problems)})
    return out


def divergence_text(div: Mapping[str, Any]) -> str:
    """One line for a run's ``divergence`` record (`dmps_jax.train.runner`): where and what."""
    what = ", ".join(div.get("what") or ["non-finite values"])
    return (f"non-finite {what} from step {div.get('step')} (seed(s) "
            f"{', '.join(map(str, div.get('seeds') or []))})")


def _fmt(fmt: str, v) -> str:
    return "-" if v is None else fmt.format(v)


def critic_health_text(health: Mapping[str, Any]) -> str:
    """One line for a `dmps_jax.train.health.critic_health` record that found chunks above the
    bound."""
    f, m = health["first"], health["largest"]
    return (f"critic above {bound_name(health)} {health['bound']:.1f} in "
            f"{health['chunks_over']} of {health['chunks']} chunk rows, from step {f['step']} "
            f"(seed {f['seed']}, {f['name']} {f['value']:.4g}; largest {m['value']:.4g}): its "
            "values cannot be true returns (docs/fidelity.md)")


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """The summary as a Markdown table: one row per seed, then (several seeds) mean +- std
    over seeds."""
    title = " / ".join(str(summary[k]) for k in ("env", "method", "profile") if k in summary)
    lines = []
    if title:
        lines.append(f"### {title}")
        lines.append("")
    bits = []
    if summary.get("final_step") is not None:
        bits.append(f"{summary['final_step']:,} env steps")
    bits.append(f"{len(summary['seeds'])} seed(s)")
    bits.append(f"final evaluation over {summary['eval_episodes']} episodes")
    if summary.get("wall_time_s") is not None:
        bits.append(f"wall time {summary['wall_time_s']:.1f} s")
    if summary.get("env_steps_per_s") is not None:
        bits.append(f"{summary['env_steps_per_s']:.0f} env-steps/s")
    lines.append(", ".join(bits))
    lines.append("")
    if summary.get("status") not in (None, "completed"):
        lines.append(f"**run {summary['status']}** at step {summary.get('final_step')}")
        lines.append("")
    div = summary.get("divergence")
    if div:
        lines.append(f"**diverged**: {divergence_text(div)}; the numbers below come from a "
                     "diverged run")
        lines.append("")
    if summary.get("true_system"):
        outside = (summary.get("mean") or {}).get("train_model_outside_total")
        lines.append(f"**true system**: {summary['true_system']} executed; the shield "
                     f"certified with the model: {summary.get('shield')}"
                     + ("" if outside is None else
                        f"; {outside:.0f} training steps per seed left the certified box")
                     + " (docs/model_error.md)")
        lines.append("")
    recal = summary.get("recalibration")
    if recal:
        boxes = "; ".join(f"seed {s}: [{', '.join(f'{w:.3g}' for w in r['W'])}]"
                          + (", backup only (past w_max)" if r["backup_only"] else "")
                          for s, r in recal["seeds"].items())
        lines.append(f"**re-calibrated online** (factor {recal['factor']:g} x the worst "
                     f"residual seen): the boxes at the end, {boxes}")
        lines.append("")
    invalid = (summary.get("mean") or {}).get("train_invalid_total")
    if invalid:
        lines.append(f"**invalid proposals**: the learner proposed non-finite actions "
                     f"({invalid:.0f} per seed on average in training), each replaced and "
                     "counted as a trigger")
        lines.append("")
    health = summary.get("critic_health")
    if health and health.get("chunks_over"):
        lines.append(f"**{critic_health_text(health)}**")
        lines.append("")
    if summary.get("history_problems"):
        n = len(summary["history_problems"])
        lines.append(f"**incomplete metrics history** ({n} problem(s)), first: "
                     f"{summary['history_problems'][0]}")
        lines.append("")
    header = ["seed"] + [h for _, h, _ in SUMMARY_COLUMNS]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for r in summary["per_seed"]:
        cells = [str(r["seed"])]
        for key, _, fmt in SUMMARY_COLUMNS:
            v = r.get(key)
            if key == "return_mean" and v is not None and r.get("return_std") is not None:
                cells.append(f"{fmt.format(v)} +- {fmt.format(r['return_std'])}")
            else:
                cells.append(_fmt(fmt, v))
        lines.append("| " + " | ".join(cells) + " |")
    if len(summary["per_seed"]) > 1:        # one seed has no spread over seeds
        cells = ["mean +- std"]
        for key, _, fmt in SUMMARY_COLUMNS:
            m, s = summary["mean"].get(key), summary["std"].get(key)
            cells.append("-" if m is None else f"{fmt.format(m)} +- {fmt.format(s)}")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("return: final evaluation's mean return (per seed +- std over its episodes); "
                 "triggers / ep: shield triggers per evaluation episode; unsafe (eval): unsafe "
                 "steps summed over all evaluations; unsafe / triggers (train): totals over all "
                 "training steps.")
    return "\n".join(lines) + "\n"
