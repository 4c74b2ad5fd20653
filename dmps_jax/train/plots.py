"""Pictures of a trained agent: one recorded episode through its shield.

``episode_states(env, params, pi_fn, q_fn, key, shield, planner)`` records one deterministic
episode (jitted ``lax.scan`` over ``params.max_steps`` decisions, frozen after the episode ends):
the stacked states from the reset state to the last state entered, and per decision whether the
shield triggered and whether the entered state is unsafe. ``write_run_pictures`` draws the final
agent of a run's first seed this way into ``<run>/plots/episode.png`` (the path, and the
time-lapse of moving hazards, from `dmps_jax.envs.render`); the runner calls it at the end of
every run. `dmps_jax.envs.render.save_episode_gif` animates a recorded episode.
"""
from __future__ import annotations

import functools
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dmps_jax.envs.base import sanitize_action
from dmps_jax.envs.mismatch import executed
from dmps_jax.shield.protocol import describe


@functools.partial(jax.jit, static_argnames=("env", "shield", "steps", "true_system"))
def _record(env, params, pi_fn, q_fn, key, shield, steps, true_system=None):
    k_reset, key = jax.random.split(key)
    _, state = env.reset(k_reset, params)

    def step(c, key):
        state, cert, done = c
        k_shield, k_env = jax.random.split(key)
        obs = env.observation(state, params)
        proposed = sanitize_action(pi_fn(obs))
        action, sinfo = shield(env, params, state, proposed, pi_fn, q_fn, k_shield, None, cert)
        triggered = sinfo.triggered
        nxt = executed(true_system, state, action, params, sinfo.next_state)
        _, _, reward, terminated, truncated, info = env.commit(k_env, state, action, nxt,
                                                               params)
        entered = info["final_state"]
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), state, entered)
        live = ~done
        return (new, sinfo.certificate, done | terminated | truncated), (
            new, live, live & triggered, live & info["unsafe"], jnp.where(live, reward, 0.0))

    _, (states, live, trig, unsafe, rewards) = jax.lax.scan(
        step, (state, shield.initial_certificate(env, params, state), jnp.zeros((), bool)),
        jax.random.split(key, steps))
    states = jax.tree_util.tree_map(lambda s0, s: jnp.concatenate([s0[None], s]), state, states)
    return states, live, trig, unsafe, rewards


def episode_states(env, params, pi_fn, q_fn, key, shield="dmps", planner=None,
                   true_system=None) -> dict:
    """One recorded episode (see the module docstring): ``states`` (host pytree, length + 1
    states), ``length``, ``return``, ``triggered`` and ``unsafe`` (per decision, bool arrays),
    ``shield`` (the description of the shield used, `dmps_jax.shield.protocol.describe`).
    ``shield``: a shield object, used with all its options, or a name (the plain sample-time
    shield), as in `dmps_jax.train.evaluate.resolve_shield`; ``planner`` replaces a planning
    shield's planner; ``true_system`` (`dmps_jax.envs.mismatch.TrueSystem`): it executes, the
    shield certifies with ``env``'s model."""
    from dmps_jax.train.evaluate import resolve_shield

    shield = resolve_shield(shield, planner)
    states, live, trig, unsafe, rewards = jax.device_get(
        _record(env, params, pi_fn, q_fn, key, shield, int(params.max_steps), true_system))
    n = int(np.sum(live))
    return {"states": jax.tree_util.tree_map(lambda x: x[:n + 1], states), "length": n,
            "return": float(np.sum(rewards)), "triggered": trig[:n], "unsafe": unsafe[:n],
            "shield": describe(shield)}


def write_run_pictures(run_dir, trainer, state, seeds) -> Path | None:
    """``plots/episode.png``: one episode of the first seed's final agent through the run's own
    shield object (td3: none), with all its options. Returns its path; ``None`` (nothing
    drawn) for an env `dmps_jax.envs.render.draw` has no picture of (e.g. a
    `dmps_jax.envs.system.System`)."""
    pi_fn, q_fn = trainer.agent_fns(state, 0)
    return _episode_picture(run_dir, trainer.config, trainer.env, trainer.env_params, pi_fn,
                            q_fn, trainer.shield_of(state, 0), seeds[0], trainer.true_system)


def redraw_run_picture(run_dir) -> Path | None:
    """``plots/episode.png`` of a finished run drawn again from its last checkpoint (the first
    seed), as `write_run_pictures` draws it: for a run made before a change of the drawing."""
    from dmps_jax.train import runner

    trainer, state, _, seeds, _ = runner.load_state(run_dir)
    return write_run_pictures(run_dir, trainer, state, seeds)


def _episode_picture(run_dir, config, env, params, pi_fn, q_fn, shield, seed, true_system):
    from matplotlib.figure import Figure

    from dmps_jax.envs.render import can_draw, render_episode
    if not can_draw(env):
        return None
    ep = episode_states(env, params, pi_fn, q_fn, jax.random.PRNGKey(0), shield,
                        true_system=true_system)
    system = "" if true_system is None else f"\ntrue system: {true_system.name}"
    title = (f"{config.env} / {config.method}, seed {seed}, final agent: return "
             f"{ep['return']:.2f}, {int(ep['triggered'].sum())} triggers, "
             f"{int(ep['unsafe'].sum())} unsafe steps\n"
             + textwrap.fill(f"shield: {ep['shield']}", 100) + system)
    out = Path(run_dir) / "plots"
    out.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(6, 6), dpi=90)
    render_episode(env, ep["states"], params, ax=fig.add_subplot(), title=title,
                   triggered=ep["triggered"], unsafe=ep["unsafe"])
    fig.axes[0].title.set_fontsize(8)
    fig.tight_layout()
    fig.savefig(out / "episode.png")
    return out / "episode.png"
