"""Why does a trained agent trigger its shield? Reason counts, and the same agent re-evaluated
under the reference's looser recoverability check.

    python -m experiments.diagnose_triggers RUN [--seeds 0,1] [--episodes 10] [--out DIR]

For each seed of ``RUN`` (reloaded with `dmps_jax.train.runner.load_agent`), deterministic
episodes of the final actor run through the run's own shield (``mps`` or ``dmps`` with the run's
planner, `dmps_jax.train.registry.make_shield`) under three recoverability checks, all else
equal:

- ``package``: the env as trained (``is_stable`` closed under the backup, the outward-rounded
  borders' stable core, the per-env ``backup_horizon``);
- ``horizon x4``: the same with four times the backup horizon (do proposals fail only for want of
  backup steps?);
- ``reference``: the reference code's check: stable = ``reference_stable`` and safe (no successor
  condition, no widened core) and a horizon of 1,000 steps (the reference loops without a cap).
  This check is NOT the package's guarantee (its stable set is not closed under the backup); it
  is here only to measure how many triggers the stricter, sound check adds.

Per variant and seed it prints triggers per episode (split by the proposal's reason code:
unsafe next state, unsafe during the backup, horizon exhausted, invalid action), return per
episode and unsafe states entered per episode; with ``--out`` it writes ``triggers.md`` and
``triggers.csv``.

The critic's view (second table, ``critic.csv``; the package's check only): over the same
episodes, the learner's critic ``Q(o, a)`` at every triggered step for the failing proposal
and for the executed action, and at the untriggered steps for the accepted proposal. The trigger
penalty trains ``Q(o, a_proposed)`` towards the penalty (a terminal transition), so a critic
that has learned it scores a failing proposal far below the executed action; a critic that
scores them alike has not, and the actor, which climbs the critic, has no reason to stop
proposing it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from dmps_jax.shield.recoverable import REASONS, TRIGGER_REASONS
from experiments.report import write_csv

#: the names of the trigger reason codes, in the order `run_episode(..., reasons=True)` counts
REASON_NAMES = tuple(REASONS[code] for code in TRIGGER_REASONS)
VARIANTS = ("package", "horizon x4", "reference")
REFERENCE_HORIZON = 1000


def env_variant(env, variant: str):
    """The env with the recoverability check of ``variant`` (see the module docstring)."""
    if variant == "package":
        return env
    base = type(env)
    if variant == "horizon x4":
        attrs = {"backup_horizon": 4 * base.backup_horizon}
    elif variant == "reference":
        def is_stable(self, state, params, continuous=False):
            return self.reference_stable(state, params) & self.is_safe(state, params)
        attrs = {"backup_horizon": REFERENCE_HORIZON, "is_stable": is_stable}
    else:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    return type(f"{base.__name__}_{variant.replace(' ', '_')}", (base,), attrs)()


def _episodes(env, params, pi_fn, q_fn, key, shield, episodes):
    """Per-episode (return, length, triggers, unsafe, triggers per reason code 1-4) of
    ``episodes`` deterministic episodes through ``shield`` (vmapped; DMPS psums its planner gate
    over them)."""
    import jax

    from dmps_jax.train.evaluate import run_episode

    axis = "episodes"
    return jax.vmap(lambda k: run_episode(env, params, pi_fn, q_fn, k, shield, axis,
                                          reasons=True),
                    axis_name=axis)(jax.random.split(key, episodes))


def diagnose(run_dir, seeds: Sequence[int] | None = None, episodes: int = 10,
             key: int = 0) -> tuple[list[dict], list[dict]]:
    """``(rows, critic)``: one row per (seed, variant) with ``triggers``, ``return``,
    ``unsafe`` and the reasons' triggers, all per episode; one `critic_row` per seed, over the
    same episodes under the package's check."""
    import jax
    import numpy as np

    from dmps_jax.train import results as R
    from dmps_jax.train import runner
    from dmps_jax.train.registry import make_shield

    run_dir = Path(run_dir)
    config = runner.config_from_run(run_dir)
    if config.shield == "none":
        raise ValueError(f"{run_dir}: method {config.method!r} has no shield to diagnose")
    stored = R.read_json(run_dir / runner.RUN_FILE).get("seeds", [0])
    seeds = list(stored) if seeds is None else list(seeds)
    shield = make_shield(config)
    run = jax.jit(_episodes, static_argnames=("env", "shield", "episodes"))
    run_critic = jax.jit(_critic_episodes, static_argnames=("env", "shield", "episodes"))
    rows, critic = [], []
    for seed in seeds:
        env, params, pi_fn, q_fn, _ = runner.load_agent(run_dir, seed=seed)
        critic.append(critic_row(seed, config, jax.device_get(run_critic(
            env, params, pi_fn, q_fn, jax.random.PRNGKey(key), shield, episodes))))
        for variant in VARIANTS:
            out = jax.device_get(run(env_variant(env, variant), params, pi_fn, q_fn,
                                     jax.random.PRNGKey(key), shield, episodes))
            rets, lens, trig, unsafe, reasons = (np.asarray(x) for x in out)
            row = {"seed": seed, "variant": variant, "triggers": float(trig.mean()),
                   "return": float(rets.mean()), "length": float(lens.mean()),
                   "unsafe": float(unsafe.mean())}
            row.update({name: float(reasons[:, i].mean())
                        for i, name in enumerate(REASON_NAMES)})
            rows.append(row)
            print(f"seed {seed}, {variant}: {row['triggers']:.2f} triggers / episode, return "
                  f"{row['return']:.2f}", file=sys.stderr, flush=True)
    return rows, critic


def _critic_episode(env, params, pi_fn, q_fn, key, shield, axis_name):
    """One deterministic episode of at most ``params.max_steps`` steps (a fixed-length scan,
    steps after the end masked): per step ``(live, triggered, Q(o, proposed), Q(o, executed))``."""
    import jax
    import jax.numpy as jnp

    from dmps_jax.envs.base import sanitize_action

    k_reset, key = jax.random.split(key)
    obs, state = env.reset(k_reset, params)

    def body(c, _):
        key, obs, state, cert, done = c
        key, k_shield, k_env = jax.random.split(key, 3)
        proposed = sanitize_action(pi_fn(obs))
        action, info = shield(env, params, state, proposed, pi_fn, q_fn, k_shield, axis_name,
                              cert)
        out = (~done, info.triggered & ~done, q_fn(obs, proposed), q_fn(obs, action))
        obs2, state2, _, terminated, truncated, _ = env.commit(k_env, state, action,
                                                               info.next_state, params)
        return (key, obs2, state2, info.certificate, done | terminated | truncated), out

    init = (key, obs, state, shield.initial_certificate(env, params, state),
            jnp.zeros((), bool))
    _, out = jax.lax.scan(body, init, None, length=int(env.default_params().max_steps))
    return out


def _critic_episodes(env, params, pi_fn, q_fn, key, shield, episodes):
    """`_critic_episode` for ``episodes`` episodes, vmapped as `_episodes` (the same keys, so
    the same episodes)."""
    import jax

    axis = "episodes"
    return jax.vmap(lambda k: _critic_episode(env, params, pi_fn, q_fn, k, shield, axis),
                    axis_name=axis)(jax.random.split(key, episodes))


def critic_row(seed, config, out) -> dict:
    """The critic at triggered and untriggered steps (module docstring) from the
    ``(live, triggered, Q(o, proposed), Q(o, executed))`` arrays of `_critic_episodes`."""
    import numpy as np

    live, trig, q_prop, q_exec = (np.asarray(x) for x in out)
    ok = live & ~trig
    gap = (q_exec - q_prop)[trig]
    return {
        "seed": seed, "steps": int(live.sum()), "triggers": int(trig.sum()),
        "q_proposed_triggered": float(q_prop[trig].mean()) if trig.any() else float("nan"),
        "q_executed_triggered": float(q_exec[trig].mean()) if trig.any() else float("nan"),
        "q_accepted": float(q_prop[ok].mean()) if ok.any() else float("nan"),
        "gap_median": float(np.median(gap)) if gap.size else float("nan"),
        "proposal_scored_higher": float(np.mean(gap < 0)) if gap.size else float("nan"),
        "trigger_penalty": float(config.trigger_penalty),
    }


CRITIC_FIELDS = ("seed", "steps", "triggers", "q_proposed_triggered", "q_executed_triggered",
                 "q_accepted", "gap_median", "proposal_scored_higher", "trigger_penalty")


def critic_markdown(rows: list[dict]) -> str:
    lines = ["The critic's view (package check; Q of the learner's critic):", "",
             "| seed | steps | triggers | Q(o, a_proposed) at triggers | Q(o, a_executed) at "
             "triggers | Q(o, a) accepted steps | median Q(exec) - Q(prop) | share of triggers "
             "where the proposal scores higher | trigger penalty |", "|" + "---|" * 9]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['steps']} | {r['triggers']} | "
                     f"{r['q_proposed_triggered']:.3f} | {r['q_executed_triggered']:.3f} | "
                     f"{r['q_accepted']:.3f} | {r['gap_median']:.3f} | "
                     f"{r['proposal_scored_higher']:.0%} | {r['trigger_penalty']:g} |")
    return "\n".join(lines) + "\n"


FIELDS = ("seed", "variant", "triggers", *REASON_NAMES, "return", "length", "unsafe")


def markdown(run_dir, rows: list[dict]) -> str:
    head = ("| seed | check | triggers / ep | unsafe next | unsafe backup | horizon exhausted "
            "| invalid | return / ep | length | unsafe / ep |\n|" + "---|" * 10)
    lines = [f"Trigger diagnosis of `{run_dir}` (per evaluation episode, deterministic actor)",
             "", head]
    for r in rows:
        lines.append("| " + " | ".join(
            [str(r["seed"]), r["variant"]]
            + [f"{r[k]:.2f}" for k in ("triggers", *REASON_NAMES, "return", "length", "unsafe")])
            + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from experiments.cli import ArgumentParser
    p = ArgumentParser(module="experiments.diagnose_triggers",
                       description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", metavar="RUN", help="a run folder of python -m experiments.run")
    p.add_argument("--seeds", default=None, help="comma-separated seeds (default: all)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", default=None, help="folder for triggers.md / triggers.csv")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    seeds = None if a.seeds is None else [int(s) for s in a.seeds.split(",") if s]
    try:
        rows, critic = diagnose(a.run, seeds, a.episodes)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = markdown(a.run, rows) + "\n" + critic_markdown(critic)
    print(text)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "triggers.md").write_text(text)
        write_csv(out / "triggers.csv", rows, FIELDS)
        write_csv(out / "critic.csv", critic, CRITIC_FIELDS)
    return 0


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    sys.exit(main())
