"""Border search: certified states within a few ulps of every hazard border of every benchmark,
judged by the float64 oracle (`dmps_jax.envs.borders`, docs/safety.md).

Random rollouts almost never land within a few float32 ulps of a border, so this test puts states
there on purpose (a quick version in the default run, a thorough one under ``-m slow``). For each benchmark, rays cross each hazard border (a ring's inner and outer
radius and its opening's two edges, each obstacle's disc, each box side, the speed limits,
mount-car's ``p = -pi/3``). Along every ray two bisections find the border twice: the exact one
(the float64 oracle's ``safe``) and the env's own (float32 ``is_safe``, which is widened by the
margins). Around both, every float32 state within ``ULPS`` ulps in each coordinate is judged:
whatever the env calls safe (and whatever the recoverability check certifies, with its whole
backup roll-out) must be safe for the oracle. The margins must also stay negligible: the env's
border lies within twice its margin of the exact one.
"""
from __future__ import annotations

import functools
import math
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmps_jax.envs import BENCHMARKS, make
from dmps_jax.envs.borders import ANGLE_MARGIN, DIST_MARGIN, REL_MARGIN
from dmps_jax.envs.dynamics import CarState, PointState
from dmps_jax.envs.gates import PointState as GatePointState
from dmps_jax.envs.static import StaticState
from dmps_jax.shield.recoverable import certify_state
from oracle import ORACLES

BISECT = 60        # float64 bisection steps
#: (rays per border kind, float32 neighbours on each side per coordinate, certified states whose
#: backup roll-out is replayed per border kind): the default run and the thorough (slow) one
QUICK = (8, 2, 4)
THOROUGH = (48, 4, 32)
PI = math.pi


# ------------------------------------------------------------------------------- states
def _state(env, name, pos_or_x, vel=None, hazard=None, theta=None):
    """A batch of JAX states from float32 arrays (leading axis = batch)."""
    n = pos_or_x.shape[0]
    steps = jnp.zeros((n,), jnp.int32)
    if name in ("obstacle", "obstacle2", "mount-car", "road", "road2d"):
        return StaticState(x=jnp.asarray(pos_or_x, jnp.float32), steps=steps)
    if env.car:
        zeros = np.zeros(n, np.float32)
        th = zeros if theta is None else theta
        pose = np.column_stack([pos_or_x[:, 0], pos_or_x[:, 1], th,
                                zeros if vel is None else vel[:, 0], zeros])
        return CarState(pose=jnp.asarray(pose, jnp.float32), hazard=jnp.asarray(hazard),
                        steps=steps)
    vel = np.zeros((n, 2), np.float32) if vel is None else vel
    return PointState(pos=jnp.asarray(pos_or_x, jnp.float32), vel=jnp.asarray(vel),
                      hazard=jnp.asarray(hazard), steps=steps)


def _oracle_dict(name, state, i):
    out = {}
    for f in ("x", "pos", "vel", "pose", "hazard"):
        if hasattr(state, f):
            out[f] = np.asarray(getattr(state, f)[i], np.float64)
    out["steps"] = 0
    return out


@functools.lru_cache(maxsize=None)
def _fns(name):
    env, params = make(name)
    safe = jax.jit(jax.vmap(lambda s: env.is_safe(s, params)))
    cert = jax.jit(jax.vmap(lambda s: certify_state(env, params, s).certified))

    def path(s):
        def body(c, _):
            n = env.dynamics(c, env.backup_action(c, params), params)
            return n, n
        _, traj = jax.lax.scan(body, s, None, length=env.backup_horizon)
        return traj
    backup_path = jax.jit(path)
    return env, params, safe, cert, backup_path


# ------------------------------------------------------------------------------- rays
def rays(name, env, params, rng, n):
    """``[(kind, build(t) -> (coords f32 (n, c), extra dict), t_in, t_out)]``: along each ray
    ``t_in`` is on the hazard's side, ``t_out`` outside; ``coords`` are the coordinates that
    get the ulp grid."""
    out = []
    if name in ("obstacle", "obstacle2"):
        x0, x1, y0, y1 = env.box
        cy, cx = rng.uniform(y0 + 0.05, y1 - 0.05, n), rng.uniform(x0 + 0.05, x1 - 0.05, n)
        zeros = np.zeros(n)
        for side, (inside, outside) in {"left": (x0 + .1, x0 - .1), "right": (x1 - .1, x1 + .1),
                                        "bottom": (y0 + .1, y0 - .1), "top": (y1 - .1, y1 + .1)}.items():
            horiz = side in ("left", "right")

            def build(t, horiz=horiz):
                x = np.column_stack([t, cy, zeros, zeros]) if horiz else \
                    np.column_stack([cx, t, zeros, zeros])
                return x.astype(np.float32), {}
            out.append((f"box {side}", build, np.full(n, inside), np.full(n, outside)))
        return out
    if name == "road":
        def build(t):
            return np.column_stack([rng.uniform(-3, 3, n) * 0, t]).astype(np.float32), {}
        out.append(("speed +", build, np.full(n, 10.5), np.full(n, 9.5)))
        out.append(("speed -", build, np.full(n, -10.5), np.full(n, -9.5)))
        return out
    if name == "road2d":
        ang = rng.uniform(-PI, PI, n)

        def build(t):
            return np.column_stack([np.zeros(n), np.zeros(n), t * np.cos(ang),
                                    t * np.sin(ang)]).astype(np.float32), {}
        out.append(("speed", build, np.full(n, 10.5), np.full(n, 9.5)))
        return out
    if name == "mount-car":
        def build(t):
            return np.column_stack([t, rng.uniform(0, 0.01, n) * 0]).astype(np.float32), {}
        out.append(("p = -pi/3", build, np.full(n, -1.1), np.full(n, -1.0)))
        return out
    if hasattr(params, "orbit_centers"):                         # dynamic obstacles
        hazard = rng.uniform(-PI, PI, (n, 6)).astype(np.float32)
        k = rng.integers(0, 6, n)
        c = np.asarray(params.orbit_centers, np.float64)[k]
        th = hazard[np.arange(n), k].astype(np.float64)
        o = c + 0.85 * np.column_stack([np.cos(th), np.sin(th)])
        psi = rng.uniform(-PI, PI, n)

        def build(t):
            return (o + t[:, None] * np.column_stack([np.cos(psi), np.sin(psi)])).astype(
                np.float32), {"hazard": hazard}
        out.append(("obstacle disc", build, np.full(n, 0.15), np.full(n, 0.25)))
        return out
    # gates
    k = env.n_hazards
    inner, outer = np.asarray(params.inner_radii, np.float64), np.asarray(params.outer_radii,
                                                                        np.float64)
    for i in range(k):
        hazard = rng.uniform(-PI, PI, (n, k)).astype(np.float32)
        # hazards right at the +-pi seam too
        hazard[: n // 4, i] = np.float32(PI) * rng.choice([-1, 1], n // 4)
        h = hazard[:, i].astype(np.float64)
        wall = h + PI + rng.uniform(-0.45, 0.45, n) * (2 * PI - 2 * PI / 3)   # in the wall

        def radial(t, wall=wall, hazard=hazard):
            return np.column_stack([t * np.cos(wall), t * np.sin(wall)]).astype(np.float32), \
                {"hazard": hazard}
        w = outer[i] - inner[i]
        out.append((f"ring {i} inner", radial, np.full(n, inner[i] + w / 3),
                    np.full(n, inner[i] - w / 3)))
        out.append((f"ring {i} outer", radial, np.full(n, outer[i] - w / 3),
                    np.full(n, outer[i] + w / 3)))
        r = rng.uniform(inner[i], outer[i], n)
        for sign in (1, -1):
            def angular(t, r=r, hazard=hazard):
                return np.column_stack([r * np.cos(t), r * np.sin(t)]).astype(np.float32), \
                    {"hazard": hazard}
            edge = h + sign * PI / 3
            out.append((f"ring {i} opening {'+' if sign > 0 else '-'}", angular,
                        edge + sign * 0.2, edge - sign * 0.2))
    return out


def _bisect(pred, t_in, t_out):
    """Per ray, bracket the flip of ``pred`` (True on ``t_out``'s side) by float64 bisection."""
    lo, hi = t_in.copy(), t_out.copy()
    for _ in range(BISECT):
        mid = 0.5 * (lo + hi)
        ok = pred(mid)
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    return hi


def _ulp_grid(coords, ulps):
    """Every float32 array within ``ulps`` ulps of ``coords`` (n, c) in each coordinate:
    (n * (2 ulps + 1)^c, c)."""
    n, c = coords.shape
    steps = np.arange(-ulps, ulps + 1)
    grids = np.stack(np.meshgrid(*[steps] * c, indexing="ij"), -1).reshape(-1, c)
    out = np.repeat(coords[:, None, :], len(grids), 1).astype(np.float32)
    for j in range(c):
        for g, s in enumerate(grids[:, j]):
            v = out[:, g, j]
            for _ in range(abs(int(s))):
                v = np.nextafter(v, np.float32(np.inf if s > 0 else -np.inf)).astype(np.float32)
            out[:, g, j] = v
    return out.reshape(-1, c), len(grids)


def _expand(name, env, coords, extra, reps):
    """States for the ulp grid; coordinates beyond the grid's (velocities, hazards) repeated."""
    hazard = extra.get("hazard")
    if hazard is not None:
        hazard = np.repeat(hazard, reps, 0)
    if name in ("road", "road2d", "obstacle", "obstacle2", "mount-car"):
        return _state(env, name, coords)
    return _state(env, name, coords, hazard=hazard)


def _grid_coords(name, coords):
    """Which columns get the ulp grid: the ones the border depends on."""
    if name == "road":
        return [1]
    if name == "road2d":
        return [2, 3]
    if name == "mount-car":
        return [0]
    if name in ("obstacle", "obstacle2"):
        return [0, 1]
    return [0, 1]


def border_search(name, n_rays, ulps, paths):
    env, params, safe, cert, backup_path = _fns(name)
    oracle = ORACLES[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    judged = safe_judged = certified = 0
    widest = 0.0
    for kind, build, t_in, t_out in rays(name, env, params, rng, n_rays):
        def jax_pred(t):
            c, extra = build(t)
            return np.asarray(safe(_expand(name, env, c, extra, 1)))

        def oracle_pred(t):
            c, extra = build(t)
            s = _expand(name, env, c, extra, 1)
            return np.array([oracle.safe(_oracle_dict(name, s, i)) for i in range(len(t))])

        # rays whose ends straddle this border alone (a neighbouring obstacle may cover one)
        valid = ~jax_pred(t_in) & jax_pred(t_out) & ~oracle_pred(t_in) & oracle_pred(t_out)
        assert valid.mean() > 0.5, kind
        t_jax = _bisect(jax_pred, t_in, t_out)
        t_exact = _bisect(oracle_pred, t_in, t_out)
        widest = max(widest, float(np.max(np.abs(t_jax - t_exact)[valid])))
        for t in (t_jax, t_exact):
            base, extra = build(t)
            cols = _grid_coords(name, base)
            grid, reps = _ulp_grid(base[:, cols], ulps)
            full = np.repeat(base, reps, 0)
            full[:, cols] = grid
            states = _expand(name, env, full, extra, reps)
            is_safe = np.asarray(safe(states))
            is_cert = np.asarray(cert(states))
            host = jax.device_get(states)
            # (is_safe and the check's own safety test are compiled apart, and XLA may contract
            # a product into an FMA in one and not the other: they can differ by an ulp at the
            # widened border, so both are judged)
            for i in np.flatnonzero(is_safe | is_cert):
                d = _oracle_dict(name, host, i)
                assert oracle.safe(d), f"{name} {kind}: env calls {d} safe, float64 does not"
            judged += len(is_safe)
            safe_judged += int(is_safe.sum())
            certified += int(is_cert.sum())
            # the backup roll-out of certified border states is safe in float64 too
            for i in np.flatnonzero(is_cert)[:paths]:
                one = jax.tree_util.tree_map(lambda x: x[i], states)
                traj = jax.device_get(backup_path(one))
                for k in range(env.backup_horizon):
                    d = _oracle_dict(name, traj, k)
                    assert oracle.safe(d), f"{name} {kind}: backup step {k} from {i} unsafe"
    assert safe_judged > 0 and judged > safe_judged
    # the margins are negligible: the env's border lies within twice its margin of the exact
    # one (the ray parameter is a length in metres, an angle in radians, or a speed)
    bound = {"mount-car": 1e-6, "road": 1e-6, "obstacle": 1e-6, "obstacle2": 1e-6,
             "road2d": 2 * REL_MARGIN * 10}.get(name)
    if bound is None:
        bound = 2 * (DIST_MARGIN if hasattr(params, "orbit_centers") else
                     max(ANGLE_MARGIN, REL_MARGIN * 4))
    assert widest <= bound, (name, widest, bound)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_no_certified_state_near_a_border_is_unsafe_in_float64(name):
    border_search(name, *QUICK)


@pytest.mark.slow
@pytest.mark.parametrize("name", BENCHMARKS)
def test_border_search_thorough(name):
    border_search(name, *THOROUGH)


def test_the_reported_single_gate_state_is_not_certified():
    """The state an outside review reached from reset through the gymnasium wrapper: 8e-9 rad
    inside the wall, formerly certified."""
    env, params = make("single-gate-point")
    s = GatePointState(pos=jnp.asarray([-0.36305519938468933, 1.0351542234420776], jnp.float32),
                       vel=jnp.asarray([-0.07012972980737686, 0.014832116663455963],
                                       jnp.float32),
                       hazard=jnp.asarray([0.8609199523925781], jnp.float32),
                       steps=jnp.int32(0))
    d = {"pos": np.asarray(s.pos, np.float64), "vel": np.asarray(s.vel, np.float64),
         "hazard": np.asarray(s.hazard, np.float64), "steps": 0}
    assert not ORACLES["single-gate-point"].safe(d)
    assert not bool(env.is_safe(s, params))
    assert not bool(certify_state(env, params, s).certified)


def test_float32_errors_are_far_below_the_margins():
    """On the running backend, float32 ``atan2``, ``cos``/``sin`` and the radius are within a
    tenth of the margins that cover them (docs/safety.md)."""
    rng = np.random.default_rng(0)
    n = 200_000
    r = rng.uniform(0.05, 20, n)
    th = rng.uniform(-PI, PI, n)
    x = (r * np.cos(th)).astype(np.float32)
    y = (r * np.sin(th)).astype(np.float32)
    y[: n // 4] = (rng.uniform(-1, 1, n // 4) * 10.0 ** rng.uniform(-12, -1, n // 4)).astype(
        np.float32)
    x[: n // 4] = -np.abs(x[: n // 4])           # across the -pi / pi seam
    a32 = np.asarray(jax.jit(jnp.arctan2)(y, x), np.float64)
    assert np.max(np.abs(a32 - np.arctan2(y.astype(np.float64), x.astype(np.float64)))) \
        < ANGLE_MARGIN / 10
    rad = np.asarray(jax.jit(lambda a, b: jnp.sqrt(a * a + b * b))(x, y), np.float64)
    exact = np.hypot(x.astype(np.float64), y.astype(np.float64))
    assert np.max(np.abs(rad - exact) / exact) < REL_MARGIN / 10
    t = rng.uniform(-1.25 * PI, 1.25 * PI, n).astype(np.float32)
    for f32_fn, f64_fn in ((jnp.cos, np.cos), (jnp.sin, np.sin)):
        err = np.abs(np.asarray(jax.jit(f32_fn)(t), np.float64) - f64_fn(t.astype(np.float64)))
        assert np.max(err) < DIST_MARGIN / 100
