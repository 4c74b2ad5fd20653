"""Matplotlib pictures of env states and episodes (host-side, not jittable).

``render_state(env, state, params)`` draws one state: the agent, the hazards (obstacles, gate
walls, unsafe box), the goal. ``render_episode(env, states, params)`` draws the last state and the
agent's path through a stacked pytree of states (leading time axis, e.g. a scan's output).
Both return the matplotlib ``Figure``; pass ``ax`` to draw into an existing axes.
"""
from __future__ import annotations

import jax
import numpy as np


def _axes(ax):
    import matplotlib
    if ax is None:
        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(5, 5))
        return fig, ax
    return ax.figure, ax


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def render_state(env, state, params, ax=None, title: str | None = None):
    """Draw one (unbatched) state of ``env``; returns the figure."""
    fig, ax = _axes(ax)
    env.draw(ax, _host(state), _host(params))
    ax.set_title(title or f"{env.name}  step {int(np.asarray(state.steps))}")
    return fig


def agent_xy(state) -> np.ndarray:
    """The agent's plotted position(s): ``pos`` / ``pose[..., :2]`` for dynamic envs, the first
    two entries of ``x`` for static envs ((p, v) phase-plane point for the 1-D tasks)."""
    for field, sl in (("pos", slice(0, 2)), ("pose", slice(0, 2)), ("x", slice(0, 2))):
        if hasattr(state, field):
            return np.asarray(getattr(state, field))[..., sl]
    raise TypeError(f"cannot find an agent position in {type(state).__name__}")


def render_episode(env, states, params, ax=None, title: str | None = None):
    """Draw the final state of a stacked state pytree and the agent's path; returns the figure."""
    states = _host(states)
    last = jax.tree_util.tree_map(lambda x: x[-1], states)
    fig = render_state(env, last, params, ax=ax, title=title)
    path = agent_xy(states)
    fig.axes[0].plot(path[:, 0], path[:, 1], "-", color="tab:blue", lw=1, alpha=0.8)
    return fig
