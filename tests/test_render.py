"""Pictures: no backend switch, moving hazards drawn over time, GIF frames, run-folder episode."""
import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.legend
import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from dmps_jax.envs import make
from dmps_jax.envs.render import (TIMELAPSE_FRAMES, render_episode, render_state,
                                  ring_crossings, save_episode_gif)
from dmps_jax.train.plots import episode_states


def test_timelapse_of_moving_obstacles_and_gif(tmp_path):
    backend = matplotlib.get_backend()
    env, params = make("dynamic-obstacles-point")
    pi = jax.tree_util.Partial(lambda o: -jnp.sign(o[:2]))
    ep = episode_states(env, params, pi, None, jax.random.PRNGKey(3), "mps")
    assert ep["length"] >= 2 * TIMELAPSE_FRAMES and not ep["unsafe"].any()
    assert len(ep["triggered"]) == ep["length"]
    fig = Figure()
    render_episode(env, ep["states"], params, ax=fig.add_subplot())
    ax = fig.axes[0]
    # the obstacles at each closest approach, each instant its own colour, beside the final ones
    n_obs = np.asarray(env.obstacles(jax.tree_util.tree_map(lambda x: x[0], ep["states"]),
                                     params)).shape[0]
    faces = {tuple(np.round(p.get_facecolor(), 3)) for p in ax.patches
             if getattr(p, "get_radius", None) and p.get_zorder() == 6}
    assert len(faces) == TIMELAPSE_FRAMES
    assert sum(p.get_zorder() == 6 for p in ax.patches) == TIMELAPSE_FRAMES * n_obs
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert sum(t.startswith("step ") for t in labels) == TIMELAPSE_FRAMES
    gif = save_episode_gif(env, ep["states"], params, tmp_path / "ep.gif", max_frames=5)
    assert Image.open(gif).n_frames == 5
    assert matplotlib.get_backend() == backend      # the library never switches it


def test_gate_crossings_draw_the_opening_where_the_path_passed():
    """Gate tasks: at each ring crossing the ring's opening is drawn at that step, and the path
    crosses inside it (the wall at the last step would hide that)."""
    env, params = make("single-gate-point")
    pi = jax.tree_util.Partial(lambda o: -jnp.sign(o[:2]))
    ep = episode_states(env, params, pi, None, jax.random.PRNGKey(0), "mps")
    assert not ep["unsafe"].any()
    path = np.asarray(ep["states"].pos)
    crossings = ring_crossings(ep["states"], params, path)
    assert crossings and all(k == 0 for _, k in crossings)
    opening = float(params.opening)
    for t, k in crossings:                      # the crossing happens through the opening
        mid = np.mean(path[t:t + 2], axis=0)
        gap = np.angle(np.exp(1j * (np.arctan2(mid[1], mid[0])
                                    - float(ep["states"].hazard[t, k]))))
        assert abs(gap) <= opening + 0.2
    fig = Figure()
    render_episode(env, ep["states"], params, ax=fig.add_subplot())
    ax = fig.axes[0]
    wedges = [p for p in ax.patches if p.get_zorder() == 6]
    assert len(wedges) == min(TIMELAPSE_FRAMES, len(crossings))
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert sum(t.startswith("step ") and t.endswith("ring 1") for t in labels) == len(wedges)
    assert ring_crossings(ep["states"], params.replace(inner_radii=params.inner_radii + 5,
                                                       outer_radii=params.outer_radii + 5),
                          path) == []


def test_episode_picture_marks_the_shield_and_unsafe_steps_and_fits_the_path():
    """The shield's replacements (orange triangles) and unsafe steps (red crosses) are drawn
    where they happened, with a legend in words, and the axes hold the whole path."""
    env, params = make("single-gate-point")
    pi = jax.tree_util.Partial(lambda o: -jnp.sign(o[:2]))
    shielded = episode_states(env, params, pi, None, jax.random.PRNGKey(0), "mps")
    bare = episode_states(env, params, pi, None, jax.random.PRNGKey(0), "none")
    assert shielded["triggered"].any() and bare["unsafe"].any()
    for ep, marker, words in ((shielded, "^", "the shield replaced the proposal"),
                              (bare, "x", "entered an unsafe state")):
        fig = Figure()
        render_episode(env, ep["states"], params, ax=fig.add_subplot(),
                       triggered=ep["triggered"], unsafe=ep["unsafe"])
        ax = fig.axes[0]
        marks = [ln for ln in ax.lines if ln.get_marker() == marker]
        assert len(marks) == 1
        n = int((ep["triggered"] if marker == "^" else ep["unsafe"]).sum())
        assert len(marks[0].get_xdata()) == n
        texts = [t.get_text() for leg in ax.findobj(matplotlib.legend.Legend)
                 for t in leg.get_texts()]
        assert f"{words} ({n} steps)" in texts
        path = np.asarray(ep["states"].pos)
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert x0 <= path[:, 0].min() and path[:, 0].max() <= x1
        assert y0 <= path[:, 1].min() and path[:, 1].max() <= y1


def test_the_envs_legend_stays_beside_the_shield_marks():
    """A static benchmark draws no time-lapse after the marks: its own legend must survive the
    marks' legend (an obstacle2 picture once showed only the shield's)."""
    env, params = make("obstacle2")
    pi = jax.tree_util.Partial(lambda o: jnp.zeros((2,), jnp.float32))
    ep = episode_states(env, params, pi, None, jax.random.PRNGKey(0), "mps")
    fig = Figure()
    render_episode(env, ep["states"], params, ax=fig.add_subplot(),
                   triggered=np.ones(ep["length"], bool))
    ax = fig.axes[0]
    own = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "unsafe" in own and "agent" in own
    texts = [t.get_text() for leg in ax.findobj(matplotlib.legend.Legend)
             for t in leg.get_texts()]
    assert f"the shield replaced the proposal ({ep['length']} steps)" in texts


def test_render_state_has_a_legend_in_words():
    for name, words in (("double-gates-point", ("gate wall", "agent", "goal")),
                        ("dynamic-obstacles-car", ("obstacle", "car", "goal"))):
        env, params = make(name)
        _, state = env.reset(jax.random.PRNGKey(0), params)
        fig = Figure()
        render_state(env, state, params, ax=fig.add_subplot())
        texts = " | ".join(t.get_text() for t in fig.axes[0].get_legend().get_texts())
        assert all(w in texts for w in words), texts
