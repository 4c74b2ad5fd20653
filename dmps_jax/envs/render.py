"""Matplotlib pictures of env states and episodes (host-side, not jittable).

``render_state(env, state, params)`` draws one state: the agent, the hazards (obstacles, gate
walls, unsafe box), the goal. ``render_episode(env, states, params)`` draws an episode from a
stacked pytree of states (leading time axis, e.g. a scan's output): the agent's path over the
last state, and for benchmarks whose hazards move a time-lapse, so a path never seems to cross a
hazard it did not meet: for dynamic-obstacles the obstacles and the agent at the same instants
(the closest approaches) in the same colour; for the gate tasks, whose walls rotate, each ring's
opening and the agent at the steps where the path crosses that ring, in the same colour. ``save_episode_gif(env, states, params, path)`` writes the episode as an
animated GIF, one frame per sampled step.

``render_state`` and ``render_episode`` return the matplotlib ``Figure`` (pass ``ax`` to draw
into an existing axes). A new figure is made with ``pyplot``, so it shows in a notebook or a
window as any matplotlib figure does; this module never changes matplotlib's backend.
"""
from __future__ import annotations

import jax
import numpy as np

#: how many instants a time-lapse of moving hazards shows
TIMELAPSE_FRAMES = 6


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(5, 5))
        return fig, ax
    return ax.figure, ax


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _at(states, t):
    return jax.tree_util.tree_map(lambda x: x[t], states)


def render_state(env, state, params, ax=None, title: str | None = None):
    """Draw one (unbatched) state of ``env`` with a legend in words of what the env drew
    (agent, hazards, goal); returns the figure."""
    fig, ax = _axes(ax)
    env.draw(ax, _host(state), _host(params))
    ax.set_title(title or f"{env.name}  step {int(np.asarray(state.steps))}")
    if ax.get_legend() is None and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=7)
    return fig


def agent_xy(state) -> np.ndarray:
    """The agent's plotted position(s): ``pos`` / ``pose[..., :2]`` for dynamic envs, the first
    two entries of ``x`` for static envs ((p, v) phase-plane point for the 1-D tasks)."""
    for field, sl in (("pos", slice(0, 2)), ("pose", slice(0, 2)), ("x", slice(0, 2))):
        if hasattr(state, field):
            return np.asarray(getattr(state, field))[..., sl]
    raise TypeError(f"cannot find an agent position in {type(state).__name__}")


def moving_hazards(env, states, params) -> np.ndarray | None:
    """``(T, n, 2)`` hazard centres along a stacked state pytree for envs whose hazards move
    (those with an ``obstacles(state, params)`` method), else ``None``."""
    if not hasattr(env, "obstacles"):
        return None
    return np.asarray(jax.vmap(lambda s: env.obstacles(s, params))(states))


def _timelapse(env, states, params, ax, path) -> None:
    """Obstacles and agent together at ``TIMELAPSE_FRAMES`` instants, each instant one colour:
    the episode is cut into that many equal segments and each shows its closest approach (the
    step where the agent is nearest to an obstacle), the moments where a path could seem to cross
    an obstacle it did not meet."""
    import matplotlib.cm as cm
    from matplotlib.patches import Circle

    centres = moving_hazards(env, states, params)
    dist = np.min(np.linalg.norm(centres - path[:, None, :], axis=-1), axis=-1)
    segments = np.array_split(np.arange(len(path)), min(TIMELAPSE_FRAMES, len(path)))
    times = [int(seg[np.argmin(dist[seg])]) for seg in segments]
    colors = cm.viridis(np.linspace(0.0, 0.9, len(times)))
    radius = float(np.asarray(params.obstacle_radius))
    for t, color in zip(times, colors):
        for c in centres[t]:
            ax.add_patch(Circle((float(c[0]), float(c[1])), radius, facecolor=color, alpha=0.5,
                                zorder=6, edgecolor="k", lw=0.5))
        ax.plot([path[t, 0]], [path[t, 1]], "o", ms=7, color=color, mec="k", zorder=8,
                label=f"step {int(np.asarray(_at(states, t).steps))}: gap "
                      f"{dist[t] - radius:.2f}")
    ax.legend(loc="lower left", fontsize=7, title="closest approaches: the obstacles then\n"
              "(discs) and the agent (dot), one colour per instant", title_fontsize=7)


def ring_crossings(states, params, path) -> list[tuple[int, int]]:
    """``(step index, ring)`` for every step whose motion crosses a gate ring's mid radius (the
    path's radius passes ``(inner + outer) / 2`` between this step and the next), in time order;
    empty for envs without rings."""
    if not hasattr(params, "inner_radii") or not hasattr(states, "hazard"):
        return []
    r = np.linalg.norm(path, axis=-1)
    mids = 0.5 * (np.asarray(params.inner_radii) + np.asarray(params.outer_radii))
    side = np.sign(r[:, None] - mids[None, :])
    t, k = np.nonzero(side[:-1] != side[1:])
    order = np.argsort(t, kind="stable")
    return [(int(t[i]), int(k[i])) for i in order]


def _gate_timelapse(states, params, ax, path, crossings) -> None:
    """Each ring crossing (at most ``TIMELAPSE_FRAMES``, evenly chosen): the crossed ring's
    opening at that step and the agent there, in one colour."""
    import matplotlib.cm as cm
    from matplotlib.patches import Wedge

    pick = np.unique(np.linspace(0, len(crossings) - 1, min(TIMELAPSE_FRAMES, len(crossings)))
                     .round().astype(int))
    colors = cm.viridis(np.linspace(0.0, 0.9, len(pick)))
    hazard = np.asarray(states.hazard)
    inner, outer = np.asarray(params.inner_radii), np.asarray(params.outer_radii)
    opening = float(np.asarray(params.opening))
    for (t, k), color in zip((crossings[i] for i in pick), colors):
        a = float(hazard[t, k])
        ax.add_patch(Wedge((0.0, 0.0), float(outer[k]), np.degrees(a - opening),
                           np.degrees(a + opening), width=float(outer[k] - inner[k]),
                           facecolor=color, alpha=0.6, zorder=6, edgecolor="k", lw=0.5))
        ax.plot([path[t, 0]], [path[t, 1]], "o", ms=7, color=color, mec="k", zorder=8,
                label=f"step {int(np.asarray(_at(states, t).steps))}: ring {k + 1}")
    ax.legend(loc="lower left", fontsize=7, title="where the path crosses a ring: the ring's\n"
              "opening then (wedge) and the agent (dot)", title_fontsize=7)


def fit_axes(ax, path, margin: float = 0.05) -> None:
    """Widen ``ax``'s limits (those the env's ``draw`` set: its hazards and goal) so that the
    whole ``path`` ((T, 2) points) is inside, with ``margin`` of the span around it."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    lo, hi = np.nanmin(path, axis=0), np.nanmax(path, axis=0)
    if lo[0] >= min(x0, x1) and hi[0] <= max(x0, x1) and lo[1] >= min(y0, y1) \
            and hi[1] <= max(y0, y1):
        return
    xs = (min(x0, x1, lo[0]), max(x0, x1, hi[0]))
    ys = (min(y0, y1, lo[1]), max(y0, y1, hi[1]))
    dx, dy = margin * (xs[1] - xs[0]), margin * (ys[1] - ys[0])
    ax.set_xlim(xs[0] - dx, xs[1] + dx)
    ax.set_ylim(ys[0] - dy, ys[1] + dy)


def mark_shield_steps(ax, path, triggered=None, unsafe=None) -> None:
    """Mark on the path (``(T + 1, 2)``: the reset state, then the state after each decision)
    the decisions where the shield replaced the proposal (``triggered``, ``(T,)`` bool: an
    orange triangle where the agent was when it decided) and those that entered an unsafe state
    (``unsafe``, ``(T,)``: a red cross where it arrived), with a legend in words."""
    handles, labels = [], []
    # the markers' own labels start with "_" so that a later legend of the axes leaves them out
    if triggered is not None and np.any(triggered):
        t = np.nonzero(np.asarray(triggered))[0]
        handles += ax.plot(path[t, 0], path[t, 1], "^", ms=5, color="tab:orange", mec="k",
                           mew=0.3, zorder=9, ls="none", label="_shield")
        labels.append(f"the shield replaced the proposal ({len(t)} steps)")
    if unsafe is not None and np.any(unsafe):
        t = np.nonzero(np.asarray(unsafe))[0] + 1
        handles += ax.plot(path[t, 0], path[t, 1], "x", ms=7, mew=1.5, color="red", zorder=10,
                           ls="none", label="_unsafe")
        labels.append(f"entered an unsafe state ({len(t)} steps)")
    if handles:
        # a second legend beside the env's own (``ax.legend`` would replace that one)
        from matplotlib.legend import Legend
        ax.add_artist(Legend(ax, handles, labels, loc="upper right", fontsize=7))


def render_episode(env, states, params, ax=None, title: str | None = None, triggered=None,
                   unsafe=None):
    """Draw an episode from a stacked state pytree: the last state, the agent's path (the axes
    widened to hold all of it), for moving hazards the time-lapse described in the module
    docstring, and, when given, the shield's replacements and the unsafe steps
    (`mark_shield_steps`; ``triggered`` / ``unsafe`` per decision as `episode_states` records
    them); returns the figure."""
    states, params = _host(states), _host(params)
    last = _at(states, -1)
    fig = render_state(env, last, params, ax=ax, title=title)
    ax = fig.axes[0] if ax is None else ax
    path = agent_xy(states)
    ax.plot(path[:, 0], path[:, 1], "-", color="tab:blue", lw=1, alpha=0.8, zorder=7)
    fit_axes(ax, path)
    mark_shield_steps(ax, path, triggered, unsafe)
    if moving_hazards(env, states, params) is not None:
        _timelapse(env, states, params, ax, path)
    elif crossings := ring_crossings(states, params, path):
        _gate_timelapse(states, params, ax, path, crossings)
    return fig


def save_episode_gif(env, states, params, path, max_frames: int = 30, fps: int = 6,
                     title: str | None = None):
    """Write the episode as an animated GIF (at most ``max_frames`` evenly spaced steps; each
    frame shows the state at that step and the path so far). Returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from PIL import Image

    states, params = _host(states), _host(params)
    xy = agent_xy(states)
    n = len(xy)
    frames = []
    fig = Figure(figsize=(4, 4), dpi=64)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for t in np.unique(np.linspace(0, n - 1, min(max_frames, n)).round().astype(int)):
        ax.clear()
        env.draw(ax, _at(states, t), params)
        ax.plot(xy[:t + 1, 0], xy[:t + 1, 1], "-", color="tab:blue", lw=1, alpha=0.8)
        ax.set_xticks([])     # tick layout is most of a frame's drawing time
        ax.set_yticks([])
        ax.set_title(f"{title or env.name}  step {int(np.asarray(_at(states, t).steps))}",
                     fontsize=9)
        canvas.draw()
        frames.append(Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3].copy()))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps),
                   loop=0)
    return path
