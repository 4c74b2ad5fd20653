"""Matplotlib pictures of env states and episodes (host-side, not jittable).

``draw(env, ax, state, params)`` puts one state of a benchmark on an axes (the pictures live
here, not in the env classes); an env of your own draws through its own ``draw(ax, state,
params)`` method if it has one (`can_draw`). ``render_state(env, state, params)`` draws one state: the agent, the hazards (obstacles, gate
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


def can_draw(env) -> bool:
    """Whether `draw` has a picture of ``env`` (the benchmarks, or an env with its own
    ``draw(ax, state, params)`` method; a `dmps_jax.envs.system.System` has none)."""
    from dmps_jax.envs.dynamics import DynamicEnv
    from dmps_jax.envs.static import StaticEnv
    return isinstance(env, (DynamicEnv, StaticEnv)) or callable(getattr(env, "draw", None))


def draw(env, ax, state, params=None):
    """Draw one (host) state of ``env`` on the matplotlib ``ax``: a benchmark's picture (the
    functions below: agent, hazards, goal), or, for another env, its own ``draw(ax, state,
    params)`` method; ``TypeError`` when there is neither (`can_draw`). Returns ``ax``."""
    from dmps_jax.envs.dynamics import DynamicEnv
    from dmps_jax.envs.static import MountainCar, Road, Road2d, StaticEnv, _BoxEnv
    if isinstance(env, DynamicEnv):
        return _draw_dynamic(env, ax, state, params)
    for kind, fn in ((_BoxEnv, _draw_box), (Road, _draw_road), (Road2d, _draw_road2d),
                     (MountainCar, _draw_mount_car)):
        if isinstance(env, kind):
            return fn(env, ax, state, params)
    if not isinstance(env, StaticEnv) and callable(getattr(env, "draw", None)):
        return env.draw(ax, state, params)
    raise TypeError(f"no picture of {type(env).__name__}: give it a draw(ax, state, params) "
                    "method")


def render_state(env, state, params, ax=None, title: str | None = None):
    """Draw one (unbatched) state of ``env`` (`draw`) with a legend in words of what was drawn
    (agent, hazards, goal); returns the figure."""
    fig, ax = _axes(ax)
    draw(env, ax, _host(state), _host(params))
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
    # labelled: the axes' legend (the env's entries, a time-lapse's) lists them with the rest
    if triggered is not None and np.any(triggered):
        t = np.nonzero(np.asarray(triggered))[0]
        ax.plot(path[t, 0], path[t, 1], "^", ms=5, color="tab:orange", mec="k", mew=0.3,
                zorder=9, ls="none", label=f"the shield replaced the proposal ({len(t)} steps)")
    if unsafe is not None and np.any(unsafe):
        t = np.nonzero(np.asarray(unsafe))[0] + 1
        ax.plot(path[t, 0], path[t, 1], "x", ms=7, mew=1.5, color="red", zorder=10, ls="none",
                label=f"entered an unsafe state ({len(t)} steps)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=7)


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
    from dmps_jax.envs.static import MountainCar
    if isinstance(env, MountainCar):        # drawn on its hill: (p, sin 3p), not (p, v)
        path = np.stack([path[:, 0], np.sin(3 * path[:, 0])], axis=-1)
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
        draw(env, ax, _at(states, t), params)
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


# ------------------------------------------------------------------------------------------
# the benchmarks' pictures of one state
# ------------------------------------------------------------------------------------------
def _draw_dynamic(env, ax, state, params):
    """The gate and obstacle tasks: the hazards, the goal (the origin, radius
    ``success_threshold``) and the agent (a dot with its velocity, or a car triangle pointing
    along its heading)."""
    from matplotlib.patches import Circle, Polygon

    from dmps_jax.envs.gates import _GateEnv
    (_draw_gates if isinstance(env, _GateEnv) else _draw_obstacles)(env, ax, state, params)
    ax.add_patch(Circle((0.0, 0.0), float(params.success_threshold), color="tab:green",
                        alpha=0.6, zorder=3, label="goal"))
    if env.car:
        x, y, th = (float(v) for v in np.asarray(state.pose)[:3])
        size = 0.15
        tip = (x + size * np.cos(th), y + size * np.sin(th))
        left = (x + 0.6 * size * np.cos(th + 2.5), y + 0.6 * size * np.sin(th + 2.5))
        right = (x + 0.6 * size * np.cos(th - 2.5), y + 0.6 * size * np.sin(th - 2.5))
        ax.add_patch(Polygon([tip, left, right], closed=True, color="tab:blue", zorder=5,
                             label="car (pointing along its heading)"))
    else:
        x, y = (float(v) for v in np.asarray(state.pos))
        vx, vy = (float(v) for v in np.asarray(state.vel))
        ax.plot([x], [y], "o", color="tab:blue", markersize=6, zorder=5,
                label="agent (arrow: its velocity)")
        if vx * vx + vy * vy > 0.0:
            ax.arrow(x, y, 0.3 * vx, 0.3 * vy, width=0.01, color="tab:blue", zorder=5)
    lim = float(params.init_dist) + 0.5
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_title(f"{env.name}  step {int(np.asarray(state.steps))}")
    return ax


def _draw_gates(env, ax, state, params) -> None:
    """Each ring as a thin dashed circle pair, its wall (everything but the opening) as a thick
    filled arc."""
    from matplotlib.patches import Circle, Wedge

    opening = float(params.opening)
    for i, (inner, outer, t) in enumerate(zip(np.asarray(params.inner_radii),
                                              np.asarray(params.outer_radii),
                                              np.asarray(state.hazard))):
        for j, rad in enumerate((inner, outer)):
            ax.add_patch(Circle((0.0, 0.0), float(rad), fill=False, ls=":", lw=0.6,
                                color="grey",
                                label="ring edges" if i == 0 and j == 0 else None))
        start = np.degrees(float(t) + opening)
        end = np.degrees(float(t) + 2 * np.pi - opening)
        ax.add_patch(Wedge((0.0, 0.0), float(outer), start, end, width=float(outer - inner),
                           color="black", lw=2.0, zorder=2,
                           label="gate wall (rotating; pass through its gap)"
                           if i == 0 else None))


def _draw_obstacles(env, ax, state, params) -> None:
    """Each annulus (the region obstacle i can reach) lightly shaded, its orbit dashed, the
    obstacle as a red disc."""
    from matplotlib.patches import Circle, Wedge

    lo, hi = (float(v) for v in env._annulus_bounds(params))
    orbit = float(params.orbit_radius)
    for i, (c, o) in enumerate(zip(np.asarray(params.orbit_centers),
                                   np.asarray(env.obstacles(state, params)))):
        c = (float(c[0]), float(c[1]))
        first = i == 0
        ax.add_patch(Wedge(c, hi, 0.0, 360.0, width=hi - lo, color="tab:red", alpha=0.08,
                           lw=0, label="where an obstacle can be" if first else None))
        ax.add_patch(Circle(c, orbit, fill=False, ls="--", lw=0.6, color="grey",
                            label="its orbit" if first else None))
        ax.add_patch(Circle((float(o[0]), float(o[1])), float(params.obstacle_radius),
                            color="tab:red", zorder=4, label="obstacle" if first else None))


def _xy(state) -> np.ndarray:
    return np.asarray(jax.device_get(state.x), dtype=np.float64)


def _draw_plane(env, ax, state, params, title):
    """A static task's agent in its position plane: a dot, with an arrow for the displacement
    of the next 10 steps. Returns the state vector."""
    x = _xy(state)
    P = env.default_params() if params is None else params
    scale = 10 * float(P.pos_gain) * float(P.dt)
    ax.plot([x[0]], [x[1]], "o", color="tab:blue", label="agent", zorder=5)
    if np.all(np.isfinite(x)) and np.any(x[2:] != 0):
        ax.arrow(x[0], x[1], scale * x[2], scale * x[3], color="tab:blue", width=0.005,
                 length_includes_head=True, zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("px")
    ax.set_ylabel("py")
    ax.set_title(f"{title}  (step {int(np.asarray(state.steps))})")
    return x


def _draw_box(env, ax, state, params=None):
    """obstacle / obstacle2, position plane: the unsafe box (red), the goal region (green),
    the agent and its velocity (arrow: the displacement of the next 10 steps)."""
    from matplotlib.patches import Rectangle

    from dmps_jax.envs.static import Obstacle
    x0, x1, y0, y1 = env.box
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="tab:red", alpha=0.4,
                           label="unsafe"))
    x = _draw_plane(env, ax, state, params, env.name)
    xlim = (min(-0.5, x[0] - 0.5), max(4.0, x[0] + 0.5))
    ylim = (min(-0.5, x[1] - 0.5), max(4.0, x[1] + 0.5))
    if isinstance(env, Obstacle):
        ax.add_patch(Rectangle((3.0, 0.0), xlim[1] - 3.0, ylim[1], color="tab:green",
                               alpha=0.2, label="goal px>3, py>0"))
        ax.plot([3.0], [0.0], "*", color="tab:green")
    else:
        ax.add_patch(Rectangle((3.0, 3.0), xlim[1] - 3.0, ylim[1] - 3.0, color="tab:green",
                               alpha=0.2, label="goal px>=3, py>=3"))
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.legend(loc="upper left", fontsize="small")
    return ax


def _draw_road(env, ax, state, params=None):
    """road, phase plane (p, v): the unsafe bands |v| >= 10 (red), the goal p >= 3 (green)."""
    x = _xy(state)
    xlim = (min(-1.0, x[0] - 0.5), max(4.0, x[0] + 0.5))
    vmax = max(12.0, abs(x[1]) + 1.0)
    ax.axhspan(env.speed_limit, vmax, color="tab:red", alpha=0.4, label="unsafe |v|>=10")
    ax.axhspan(-vmax, -env.speed_limit, color="tab:red", alpha=0.4)
    ax.axvspan(3.0, xlim[1], color="tab:green", alpha=0.2, label="goal p>=3")
    ax.plot([x[0]], [x[1]], "o", color="tab:blue", label="car", zorder=5)
    ax.set_xlim(*xlim)
    ax.set_ylim(-vmax, vmax)
    ax.set_xlabel("p")
    ax.set_ylabel("v")
    ax.set_title(f"{env.name}  (step {int(np.asarray(state.steps))})")
    ax.legend(loc="lower right", fontsize="small")
    return ax


def _draw_road2d(env, ax, state, params=None):
    """road2d, position plane with the goal corner (green) and the agent; the unsafe set lives
    in velocity space, so the speed is written next to the agent against its bound 10 (red
    when unsafe)."""
    from matplotlib.patches import Rectangle
    x = _draw_plane(env, ax, state, params, env.name)
    xlim = (min(-0.5, x[0] - 0.5), max(4.0, x[0] + 0.5))
    ylim = (min(-0.5, x[1] - 0.5), max(4.0, x[1] + 0.5))
    ax.add_patch(Rectangle((3.0, 3.0), xlim[1] - 3.0, ylim[1] - 3.0, color="tab:green",
                           alpha=0.2, label="goal px>=3, py>=3"))
    speed = float(np.hypot(x[2], x[3]))
    ax.text(0.98, 0.02, f"speed |v| = {speed:.2f}  (unsafe if >= 10)", ha="right",
            va="bottom", transform=ax.transAxes, fontsize="small",
            color="black" if speed < env.speed_limit else "tab:red")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.legend(loc="upper left", fontsize="small")
    return ax


def _draw_mount_car(env, ax, state, params=None):
    """mount-car: the hill ``y = sin(3 p)`` with the car on it, the unsafe region p <= -pi/3
    (red) and the goal p >= 0.6 (green); the velocity is written in the title."""
    x = _xy(state)
    lo, hi = min(-1.2, x[0] - 0.1), max(0.7, x[0] + 0.1)
    ps = np.linspace(lo, hi, 400)
    ax.plot(ps, np.sin(3 * ps), color="k", lw=1)
    ax.axvspan(lo, env.unsafe_below, color="tab:red", alpha=0.4, label="unsafe p<=-pi/3")
    ax.axvspan(env.goal, hi, color="tab:green", alpha=0.2, label="goal p>=0.6")
    ax.plot([x[0]], [np.sin(3 * x[0])], "o", color="tab:blue", ms=10, label="car", zorder=5)
    ax.set_xlim(lo, hi)
    ax.set_ylim(-1.2, 1.3)
    ax.set_xlabel("p")
    ax.set_ylabel("height sin(3p)")
    ax.set_title(f"{env.name}  v = {x[1]:+.4f}  (step {int(np.asarray(state.steps))})")
    ax.legend(loc="upper center", fontsize="small")
    return ax
