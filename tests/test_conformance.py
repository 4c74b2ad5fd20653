"""Conformance of the 13 JAX envs with the independent float64 oracle (`tests/oracle.py`).

Per env, one batch of states (hand-made cases for every branch + 200 seeded random states) and
actions goes through ONE jitted, vmapped function (compiled once per env) that calls every env
method (dynamics, reward, observation, is_safe, reference_stable, backup_action, step); each test
then compares one output against the oracle, case by case, and lists the mismatching cases by tag.

Precision conventions (the env runs in float32, the oracle in float64):

- the env gets ``float32(state)``; the oracle gets the "ideal" float64 state. Random states are
  drawn float32-representable, so both see identical inputs; hand-made border states are written
  as decimals, so that a state exactly on a decimal border (ring radius 1.1, success 0.6, ...) is
  on the border in both precisions (``float32(1.1) <= float32(1.1)`` as ``1.1 <= 1.1``). Such
  exact cases use axis-aligned positions, where the norm is exact in both precisions.
- borders that no float32 computation can hit exactly (an obstacle at distance 0.2, the annulus
  radii 0.65 / 1.05, the opening angle pi/3, mount-car's -pi/3) are tested at +-1e-5 (angles
  +-1e-4), far above float32 rounding (~2e-7 at these magnitudes) and far below any real
  discrepancy. The cases exactly at distance 0.2 / on the annulus radii are kept for the
  continuous outputs only (their ``skip`` set): their predicates are precision dependent.
- a hazard angle that lands within rounding of +-pi may be wrapped on the other side in float32:
  it is then compared modulo 2 pi (detected automatically by perturbing the oracle's input);
  everywhere else the hazard is compared as is, so a missing or misplaced wrap is caught. (The
  strictness of the wrap at exactly +-pi is therefore not testable here; it is also unobservable:
  cos/sin, the obstacle positions and the gate ``safe`` are the same for +pi and -pi.)
- the lo*lo = 0.4224999999999999 vs 0.65**2 distinction (1e-16) is below float32 resolution.
- continuous outputs: ``rtol = atol = 1e-5``; predicates and flags: exact.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

from tests.oracle import ORACLES, ORBIT_CENTERS, PI, jax_state_to_dict, replay_check  # noqa: E402

NAMES = tuple(ORACLES)
RTOL = ATOL = 1e-5
N_RANDOM = 200
EPS = 1e-5       # margin at borders float32 cannot hit exactly (see module docstring)
EPS_ANG = 1e-4   # margin at angular borders (opening pi/3, wrap at +-pi)

#: (env, check) pairs known to disagree because the JAX env is wrong: name -> reason.
#: Marked xfail(strict=True) so that the fix turns them into failures to remove from here.
KNOWN_BUGS: dict[tuple[str, str], str] = {}

CHECKS = ("dynamics", "reward", "success", "safe", "reference_stable", "backup", "observation",
          "step")


# ============================================================================ env lookup
def _get_env(name):
    """``dmps_jax.envs.make(name)``; until the registry can load every module, the class found by
    its ``name`` ClassVar in static/gates/obstacles; skip if it does not exist yet."""
    try:
        from dmps_jax.envs import make
        return make(name)
    except Exception:  # noqa: BLE001 - registry incomplete: fall back to the modules
        pass
    for mod in ("dmps_jax.envs.static", "dmps_jax.envs.gates", "dmps_jax.envs.obstacles"):
        try:
            module = importlib.import_module(mod)
        except ImportError:
            continue
        for obj in vars(module).values():
            if isinstance(obj, type) and vars(obj).get("name") == name:
                env = obj()
                return env, env.default_params()
    pytest.skip(f"JAX env {name!r} not available yet")


# ============================================================================ cases
def _case(state, action, tag, skip=()):
    return {"state": state, "action": np.asarray(action, np.float64), "tag": tag,
            "skip": set(skip)}


def _f32(a):
    return np.asarray(a, np.float32).astype(np.float64)


def _rand_signed_log(rng, size, lo_exp, hi_exp):
    return rng.choice([-1., 1.], size) * 10.0 ** rng.uniform(lo_exp, hi_exp, size)


def _static_cases(name, o, rng):
    T, n = o.T, o.obs_dim
    d = o.action_dim
    S = lambda x, steps=0: {"x": np.asarray(x, np.float64), "steps": steps}  # noqa: E731
    a0 = np.zeros(d)
    cases = []
    if name in ("obstacle", "obstacle2"):
        lo, hi = (0., 1.), (2., 3.)
        if name == "obstacle2":
            lo, hi = (1., 2.), (1., 2.)
        (x0, x1), (y0, y1) = lo, hi
        xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
        for px, py, tag in [(x0, ym, "px=low"), (x1, ym, "px=high"), (xm, y0, "py=low"),
                            (xm, y1, "py=high"), (x0, y0, "corner"), (x1, y1, "corner2"),
                            (xm, ym, "inside"), (x0 - EPS, ym, "left of box"),
                            (x1 + EPS, ym, "right of box"), (xm, y0 - EPS, "below box"),
                            (xm, y1 + EPS, "above box")]:
            cases.append(_case(S([px, py, 0.01, -0.02]), rng.uniform(-1, 1, d), f"box {tag}"))
        for v, tag in [((1e-3, 0.), "vx=1e-3"), ((0., -1e-3), "vy=-1e-3"),
                       ((0.999e-3, -0.999e-3), "|v|<1e-3"), ((0., 0.), "v=0")]:
            cases.append(_case(S([-0.3, 0.4, *v]), a0, f"stable {tag}"))
        for v, tag in [((0.5, -0.5), "clipped both"), ((0.01, -0.02), "unclipped"),
                       ((-0.5, 0.2), "clipped other")]:
            cases.append(_case(S([-0.3, 0.4, *v]), rng.uniform(-1, 1, d), f"backup {tag}"))
        cases.append(_case(S([20., -20., 50., -50.]), a0, "obs clip"))
        cases.append(_case(S([3.5, -0.5, 5., -5.]), a0, "obs at bounds"))
        if name == "obstacle":
            cases += [_case(S([2.999, 0.5, 1., 0.]), a0, "success"),
                      _case(S([3., 0.5, 0., 0.]), a0, "px=3 not success (strict)"),
                      _case(S([3.1, 0., 0., 0.]), a0, "py=0 not success (strict)"),
                      _case(S([3.1, 1e-3, 0., 0.]), a0, "success py>0")]
            succ = S([3.1, 1e-3, 0., 0.], T - 1)
        else:
            cases += [_case(S([2.999, 2.999, 0.5, 0.5]), a0, "success"),
                      _case(S([3., 3., 0., 0.]), a0, "success at 3 (inclusive)"),
                      _case(S([3., 2.99, 0., 0.]), a0, "py<3 not success")]
            succ = S([3., 3., 0., 0.], T - 1)
        plain = S([0.2, 0.3, 0.1, 0.1], 0)
    elif name == "road":
        for v, tag in [(10., "v=10"), (-10., "v=-10"), (10. - EPS, "v<10"),
                       (-10. + EPS, "v>-10"), (0., "v=0")]:
            cases.append(_case(S([0.5, v]), rng.uniform(-1, 1, d), f"safe {tag}"))
        for v, tag in [(5., "clip low"), (-0.1, "unclipped"), (-1., "clip high")]:
            cases.append(_case(S([0.5, v]), a0, f"backup {tag}"))
        cases += [_case(S([3., 0.]), a0, "success p=3"), _case(S([2.99, 0.5]), a0, "success"),
                  _case(S([2.99, 0.]), a0, "not success"),
                  _case(S([40., -100.]), a0, "obs clip")]
        succ, plain = S([3., 0.], T - 1), S([0.2, 0.3], 0)
    elif name == "road2d":
        for v, tag in [((6., 8.), "|v|=10"), ((10., 0.), "vx=10"), ((0., -10.), "vy=-10"),
                       ((6., 8. - 1e-4), "|v|<10"), ((7.5, 7.5), "|v|>10")]:
            cases.append(_case(S([0.5, 0.5, *v]), rng.uniform(-1, 1, d), f"safe {tag}"))
        for v, tag in [((0.5, -0.5), "clipped"), ((0.01, -0.02), "unclipped")]:
            cases.append(_case(S([0.5, 0.5, *v]), a0, f"backup {tag}"))
        cases += [_case(S([3., 3., 0., 0.]), a0, "success at 3"),
                  _case(S([2.99, 2.99, 0.5, 0.5]), a0, "success"),
                  _case(S([3., 2.99, 0., 0.]), a0, "not success"),
                  _case(S([40., -40., 100., -100.]), a0, "obs clip")]
        succ, plain = S([3., 3., 0., 0.], T - 1), S([0.2, 0.3, 0.1, 0.1], 0)
    else:  # mount-car
        for p, tag in [(-PI / 3 + EPS, "p>-pi/3"), (-PI / 3 - EPS, "p<-pi/3"),
                       (-1.2, "far left")]:
            cases.append(_case(S([p, 0.01]), rng.uniform(-1, 1, d), f"safe {tag}"))
        for v, tag in [(0., "v=0"), (-1e-9, "v<0"), (1e-9, "v>0")]:
            cases.append(_case(S([-0.5, v]), a0, f"stable {tag}"))
        cases += [_case(S([0.6, 0.]), a0, "success p=0.6"),
                  _case(S([0.59, 0.02]), rng.uniform(-1, 1, d), "success"),
                  _case(S([0.59, 0.]), a0, "not success"),
                  _case(S([3., 0.1]), a0, "obs clip"), _case(S([-0.5, 0.]), [1.], "a=1"),
                  _case(S([-0.5, 0.]), [-1.], "a=-1")]
        succ, plain = S([0.6, 0.], T - 1), S([-0.5, 0.], 0)
    # time limit / success step / stepping past the limit
    cases += [_case(succ, a0, "success on the last step"),
              _case(dict(plain, steps=T - 1), a0, "last step"),
              _case(dict(plain, steps=T - 2), a0, "second to last step"),
              _case(dict(plain, steps=T + 3), a0, "past the limit")]
    cases.append(_case(plain, 1.7 * np.ones(d) * np.array([1, -1][:d]), "action out of range"))
    cases.append(_case(S(np.full(n, np.nan)), a0, "nan state", skip=("all",)))
    # random states
    for i in range(N_RANDOM):
        if name in ("obstacle", "obstacle2"):
            x = np.concatenate([rng.uniform(-1., 4., 2), _rand_signed_log(rng, 2, -4.5, 0.7)])
        elif name == "road":
            x = np.array([rng.uniform(-5, 5), _rand_signed_log(rng, 1, -4, 1.1)[0]])
        elif name == "road2d":
            x = np.concatenate([rng.uniform(-5., 5., 2), _rand_signed_log(rng, 2, -4, 1.)])
        else:
            v = rng.uniform(-0.09, 0.09) if i % 4 else _rand_signed_log(rng, 1, -8, -3)[0]
            x = np.array([rng.uniform(-1.4, 0.8), v])
        cases.append(_case(S(_f32(x), int(rng.integers(0, T + 3))), rng.uniform(-1, 1, d),
                           f"random {i}"))
    return cases


def _dyn_state(o, pos=(2., 0.), vel=(0., 0.), hazard=None, theta=0.3, omega=0.5, steps=0):
    """A point or car state; for a car ``vel`` gives its speed as vel[0] (heading ``theta``)."""
    k = len(o.inner) if hasattr(o, "inner") else 6
    hazard = np.zeros(k) if hazard is None else np.broadcast_to(np.asarray(hazard, float), (k,))
    if o.kind == "point":
        return {"pos": np.asarray(pos, float), "vel": np.asarray(vel, float),
                "hazard": hazard.copy(), "steps": steps}
    return {"pose": np.array([pos[0], pos[1], theta, vel[0], omega], float),
            "hazard": hazard.copy(), "steps": steps}


def _gate_cases(name, o, rng):
    D = functools.partial(_dyn_state, o)
    k = len(o.inner)
    cases = []
    v_test = (0.05, -0.03)  # radial-out and brake give different backups
    for ring, (inner, outer) in enumerate(zip(o.inner, o.outer)):
        wall = np.zeros(k)
        wall[ring] = PI / 2   # agent at angle 0, gate opening centred at pi/2: wall at the agent
        mid = (inner + outer) / 2
        for r, tag in [(inner, "r=inner"), (outer, "r=outer"), (inner - EPS, "r<inner"),
                       (inner + EPS, "r>inner"), (outer - EPS, "r<outer"),
                       (outer + EPS, "r>outer"), (mid, "mid ring")]:
            for pos, ptag in [((r, 0.), "+x"), ((0., -r), "-y")]:
                haz = wall.copy()
                if ptag == "-y":
                    haz[ring] = PI / 2   # agent at -pi/2: diff pi, in the wall
                cases.append(_case(D(pos, v_test, haz), rng.uniform(-1, 1, 2),
                                   f"ring{ring} {tag} {ptag} in wall"))
                cases.append(_case(D(pos, (0., 0.), haz), rng.uniform(-1, 1, 2),
                                   f"ring{ring} {tag} {ptag} v=0"))
            open_ = np.zeros(k)
            cases.append(_case(D((r, 0.), v_test, open_), rng.uniform(-1, 1, 2),
                               f"ring{ring} {tag} in opening"))
        # opening borders, agent at angle 0 and at angle pi (diff near 2 pi)
        for h, tag in [(PI / 3 - EPS_ANG, "inside +"), (-PI / 3 + EPS_ANG, "inside -"),
                       (PI / 3 + EPS_ANG, "outside +"), (-PI / 3 - EPS_ANG, "outside -")]:
            haz = np.zeros(k)
            haz[ring] = h
            cases.append(_case(D((mid, 0.), v_test, haz), rng.uniform(-1, 1, 2),
                               f"ring{ring} opening border {tag}"))
        for h, tag in [(-PI + PI / 3 - EPS_ANG, "diff>2pi-pi/3"),
                       (-PI + PI / 3 + EPS_ANG, "diff<2pi-pi/3"), (PI, "hazard=pi diff 0"),
                       (PI + 1e-3, "hazard>pi"), (-PI, "hazard=-pi")]:
            haz = np.zeros(k)
            haz[ring] = h
            cases.append(_case(D((-mid, 0.), v_test, haz), rng.uniform(-1, 1, 2),
                               f"ring{ring} agent at pi {tag}"))
        # a hazard angle outside [-pi, pi] (unreachable for gates): the reference does not wrap
        # the difference, so agent at -pi + 0.1 and gate at pi + 1.2 (diff 2 pi + 1.1) is safe
        haz = np.zeros(k)
        haz[ring] = PI + 1.2
        cases.append(_case(D((-mid * np.cos(0.1), -mid * np.sin(0.1)), v_test, haz),
                           rng.uniform(-1, 1, 2), f"ring{ring} unwrapped angle difference"))
    # hazard motion and wrap
    step = o.obstacle_rate * o.dt
    for h, tag in [(PI, "hazard=pi"), (PI + 1e-3, "hazard just above pi"),
                   (PI - step - EPS_ANG, "lands below pi"), (PI - step + EPS_ANG, "lands above pi"),
                   (PI - step, "lands on pi"), (-PI, "hazard=-pi"),
                   (-PI - 0.3, "below -pi"), (0.3, "no wrap")]:
        cases.append(_case(D((3.5, 0.5), (0.1, 0.1), h), rng.uniform(-1, 1, 2), f"wrap {tag}"))
    cases += _agent_cases(o, D, rng)
    # random states: half near a ring border
    borders = np.concatenate([o.inner, o.outer])
    for i in range(N_RANDOM):
        r = rng.choice(borders) + rng.uniform(-0.1, 0.1) if i % 2 else rng.uniform(0, 4.5)
        cases.append(_case(_random_dyn(o, rng, r, rng.uniform(-PI, PI, k)), rng.uniform(-1, 1, 2),
                           f"random {i}"))
    return cases


def _random_dyn(o, rng, r, hazard, pos=None):
    if pos is None:
        phi = rng.uniform(-PI, PI)
        pos = np.array([r * np.cos(phi), r * np.sin(phi)])
    zero = rng.random() < 0.1
    if o.kind == "point":
        vel = np.zeros(2) if zero else np.clip(_rand_signed_log(rng, 2, -4, 0.05), -1, 1)
        s = {"pos": pos, "vel": vel, "hazard": hazard, "steps": int(rng.integers(0, o.T + 3))}
    else:
        v = 0. if zero else float(np.clip(_rand_signed_log(rng, 1, -4, 0.05)[0], -1, 1))
        omega = 0. if rng.random() < 0.1 else rng.uniform(-2 * PI, 2 * PI)
        s = {"pose": np.array([pos[0], pos[1], rng.uniform(-3 * PI, 3 * PI), v, omega]),
             "hazard": hazard, "steps": int(rng.integers(0, o.T + 3))}
    return {f: (_f32(v) if f != "steps" else v) for f, v in s.items()}


def _agent_cases(o, D, rng):
    """Branches of the agent dynamics, success and the time limit (hazard far from the agent)."""
    cases = []
    far = (3.6, 0.4)
    if o.kind == "point":
        cases += [_case(D(far, (0.95, -0.95)), (1., -1.), "vel clip both"),
                  _case(D(far, (1., 1.)), (1., 1.), "vel at limit"),
                  _case(D(far, (0.5, -0.05)), (0., 0.), "brake clipped"),
                  _case(D(far, (1e-3, -1e-3)), (0., 0.), "max|v|=1e-3 (stable)"),
                  _case(D(far, (1e-3 + 1e-6, 0.)), (0., 0.), "|v|>1e-3"),
                  _case(D((0.05, 0.), (0., 0.)), (0., 0.), "success"),
                  _case(D((0.1, 0.), (0., 0.)), (0., 0.), "r=0.1 not success (strict)"),
                  _case(D((0.185, 0.), (-0.9, 0.)), (1., 1.), "success with old velocity"),
                  _case(D(far, (0.3, 0.2)), (2., -1.5), "action out of range")]
        success, plain = D((0.05, 0.), (0., 0.)), D(far, (0.3, 0.2))
    else:
        cases += [_case(D(far, (0.98,), omega=6.2), (1., 1.), "v clip"),
                  _case(D(far, (-0.98,), omega=-6.2), (-1., -1.), "v clip low"),
                  _case(D(far, (0.5,), omega=6.2), (1., -1.), "omega clip"),
                  _case(D(far, (0.5,), omega=-6.2), (-1., 1.), "omega clip low"),
                  _case(D(far, (0.5,), theta=10., omega=2.), (0.3, 0.1), "theta not wrapped"),
                  _case(D(far, (0.5,), theta=-7., omega=-2.), (0.3, 0.1), "theta < -2pi"),
                  _case(D(far, (0.05,)), (0., 0.), "brake unclipped"),
                  _case(D(far, (0.5,)), (0., 0.), "brake clipped"),
                  _case(D(far, (1e-3,), omega=5.), (0., 0.), "|v|=1e-3 omega ignored (stable)"),
                  _case(D(far, (1e-3 + 1e-6,)), (0., 0.), "|v|>1e-3"),
                  _case(D((0.05, 0.), (0.,)), (0., 0.), "success"),
                  _case(D((0.1, 0.), (0.,), omega=0.), (0., 0.), "r=0.1 not success (strict)"),
                  _case(D((0.185, 0.), (0.9,), theta=PI, omega=0.), (-1., -1.),
                        "success with old speed"),
                  _case(D(far, (0.3,)), (2., -1.5), "action out of range")]
        success, plain = D((0.05, 0.), (0.,)), D(far, (0.3,) * 2)
    cases += [_case(dict(success, steps=o.T - 1), (0., 0.), "success on the last step"),
              _case(dict(plain, steps=o.T - 1), (0., 0.), "last step"),
              _case(dict(plain, steps=o.T - 2), (0., 0.), "second to last step"),
              _case(dict(plain, steps=o.T + 100), (0., 0.), "past the limit")]
    nan = D((np.nan, 0.), (0., 0.))
    cases.append(_case(nan, (0., 0.), "nan state", skip=("all",)))
    return cases


def _obstacle_cases(name, o, rng):
    D = functools.partial(_dyn_state, o)
    cases = []
    lo, hi = o.orbit_radius - o.obstacle_radius, o.orbit_radius + o.obstacle_radius
    v_test = (0.05, -0.03)
    # obstacle 0 at angle 0: (2.85, 0); the others point away from the agent
    haz0 = np.array([0., PI / 3, 2 * PI / 3, PI, -2 * PI / 3, -PI / 3])
    ambiguous = ("safe", "reference_stable", "backup")  # on the annulus border too (axis 0)
    # (is_safe widens the disc by DIST_MARGIN = 1e-5 for float32 rounding: within that band it
    # is only required to be conservative, see `check`)
    for dist, tag, skip in [(0.2, "d=0.2 (float32-ambiguous)", ambiguous),
                            (0.2 - EPS, "d<0.2", ()), (0.2 + EPS / 2, "d in margin", ("safe",)),
                            (0.2 + 3 * EPS, "d>0.2+margin", ()),
                            (0., "d=0", ()), (0.1, "d=0.1", ()), (0.3, "d=0.3", ())]:
        for sign, stag in [(1., "outward"), (-1., "inward")]:
            pos = (2.85 + sign * dist, 0.)
            cases.append(_case(D(pos, v_test, haz0), rng.uniform(-1, 1, 2),
                               f"obstacle {tag} {stag}", skip))
    # annulus borders around centre 0 = (2, 0); obstacle 0 at (2, -0.85), far from the agent
    haz_away = haz0.copy()
    haz_away[0] = -PI / 2
    for rho, tag in [(lo - EPS, "r<lo"), (lo + EPS, "r>lo"), (hi - EPS, "r<hi"),
                     (hi + EPS, "r>hi"), (0.85, "mid annulus"), (0.3, "inside lo")]:
        for pos, ptag in [((2. + rho, 0.), "+x"), ((2., rho), "+y")]:
            for vel, vtag in [(v_test, "moving"), ((0., 0.), "v=0")]:
                for omega in ((0.7, 0., -0.7) if o.kind == "car" else (0.,)):
                    cases.append(_case(D(pos, vel, haz_away, omega=omega), rng.uniform(-1, 1, 2),
                                       f"annulus {tag} {ptag} {vtag} omega={omega}"))
    for rho, tag in [(lo, "r=lo (float-ambiguous)"), (hi, "r=hi (float-ambiguous)")]:
        cases.append(_case(D((2. + rho, 0.), (0., 0.), haz_away), (0., 0.), f"annulus {tag}",
                           ("safe", "reference_stable", "backup")))
    # hazard motion: wrap, and ObstaclesCar's double update
    step = o.obstacle_rate * o.dt
    for h, tag in [(PI, "hazard=pi"), (PI + 1e-3, "just above pi"), (1.1 * PI, "1.1 pi"),
                   (PI - step - EPS_ANG, "lands below pi"), (PI - step + EPS_ANG, "lands above pi"),
                   (PI - 2 * step + EPS_ANG, "second add lands above pi"),
                   (PI - 0.1, "wrap between adds"), (-PI, "hazard=-pi"),
                   (-PI - 0.5, "below -pi"), (0.3, "no wrap")]:
        haz = haz0.copy()
        haz[[0, 3]] = h
        cases.append(_case(D((3.6, 0.4), (0.1, 0.1), haz), rng.uniform(-1, 1, 2), f"wrap {tag}"))
    cases += _agent_cases(o, D, rng)
    # random states: near an obstacle, near an annulus border, anywhere
    hmax = 1.2 * PI if o.kind == "car" else PI
    for i in range(N_RANDOM):
        haz = rng.uniform(-PI, hmax, 6)
        j = int(rng.integers(0, 6))
        phi = rng.uniform(-PI, PI)
        u = np.array([np.cos(phi), np.sin(phi)])
        if i % 3 == 0:
            obst = ORBIT_CENTERS[j] + o.orbit_radius * np.array([np.cos(haz[j]), np.sin(haz[j])])
            pos = obst + rng.uniform(0., 0.5) * u
        elif i % 3 == 1:
            pos = ORBIT_CENTERS[j] + (rng.choice([lo, hi]) + rng.uniform(-0.05, 0.05)) * u
        else:
            pos = rng.uniform(0, 4.5) * u
        cases.append(_case(_random_dyn(o, rng, None, _f32(haz), _f32(pos)), rng.uniform(-1, 1, 2),
                           f"random {i}"))
    return cases


def make_cases(name):
    o = ORACLES[name]
    rng = np.random.default_rng(1234 + NAMES.index(name))
    if o.kind == "static":
        return _static_cases(name, o, rng)
    if name.startswith("dynamic-obstacles"):
        return _obstacle_cases(name, o, rng)
    return _gate_cases(name, o, rng)


# ============================================================================ evaluation
def _batch_state(template, dicts):
    """A batched JAX state (leading axis = case) from oracle dicts, in the template's dtypes and
    per-case shapes; fields the oracle does not know are broadcast from the template."""
    n = len(dicts)
    fields = {}
    for f in dataclasses.fields(template):
        tmpl = np.asarray(getattr(template, f.name))
        if f.name in dicts[0]:
            arr = np.stack([np.reshape(np.asarray(d[f.name]), tmpl.shape) for d in dicts])
            fields[f.name] = jnp.asarray(arr.astype(tmpl.dtype))
        else:
            fields[f.name] = jnp.broadcast_to(jnp.asarray(tmpl), (n,) + tmpl.shape)
    return dataclasses.replace(template, **fields)


def _compiled(fn, *args):
    """``jax.jit(fn)(*args)``, compiled once without LLVM optimisation (half the compile time on
    CPU; the XLA graph passes and the float semantics are unchanged)."""
    lowered = jax.jit(fn).lower(*args)
    try:
        exe = lowered.compile({"xla_backend_optimization_level": 0})
    except Exception:  # noqa: BLE001 - option unknown to this XLA: default compile
        exe = lowered.compile()
    return exe(*args)


@functools.lru_cache(maxsize=None)
def evaluate(name):
    """Run every env method on every case in one jitted call; return (env, params, cases, out)."""
    env, params = _get_env(name)
    cases = make_cases(name)
    template = env.initial_state(jax.random.PRNGKey(0), params)
    states = _batch_state(template, [c["state"] for c in cases])
    actions = jnp.asarray(np.stack([c["action"] for c in cases]), jnp.float32)
    key = jax.random.PRNGKey(1)  # one key for all cases: a batched key costs seconds of compile

    def one(s, a, k, p):
        ns = env.dynamics(s, a, p)
        r, term = env.reward(s, a, ns, p)
        obs2, s2, r2, te2, tr2, info = env.step(k, s, a, p)
        return dict(next=ns, reward=r, term=term, obs=env.observation(s, p),
                    safe=env.is_safe(s, p), rstable=env.reference_stable(s, p),
                    backup=env.backup_action(s, p), step_obs=obs2, step_state=s2,
                    step_reward=r2, step_term=te2, step_trunc=tr2,
                    final_state=info["final_state"], final_obs=info["final_obs"],
                    unsafe=info["unsafe"])

    out = _compiled(jax.vmap(one, in_axes=(0, 0, None, None)), states, actions, key, params)
    out = jax.tree_util.tree_map(np.asarray, out)
    return env, params, cases, out


def _close(got, want):
    got, want = np.ravel(np.asarray(got, np.float64)), np.ravel(np.asarray(want, np.float64))
    return got.shape == want.shape and np.allclose(got, want, rtol=RTOL, atol=ATOL)


def _hazard_close(o, state, got, want):
    """Hazards equal; or equal modulo 2 pi for an angle whose oracle result jumps by 2 pi when its
    input moves by +-1e-6 (it lands within rounding of the +-pi wrap, see the module docstring)."""
    got, want = np.ravel(got), np.ravel(want)
    if got.shape == want.shape and np.allclose(got, want, rtol=RTOL, atol=ATOL):
        return True
    h = np.ravel(state["hazard"])
    lo, hi = np.ravel(o._move_hazard(h - 1e-6)), np.ravel(o._move_hazard(h + 1e-6))
    ambiguous = np.abs(hi - lo) > 1.
    diff = (got - want + PI) % (2 * PI) - PI
    plain = np.abs(got - want) <= ATOL + RTOL * np.abs(want)
    return got.shape == want.shape and bool(np.all(
        np.where(ambiguous, np.abs(diff) <= ATOL, plain)))


def _state_close(o, state, got, want):
    bad = []
    for f, v in want.items():
        if f == "steps":
            if int(got["steps"]) != v:
                bad.append(f"steps: want {v} got {got['steps']}")
            continue
        ok = _hazard_close(o, state, got[f], v) if f == "hazard" else _close(got[f], v)
        if not ok:
            bad.append(f"{f}: want {np.ravel(v)} got {np.ravel(got[f])}")
    return bad


def _fmt(state):
    return {k: (np.ravel(v).tolist() if k != "steps" else v) for k, v in state.items()}


def check(name, what):
    env, params, cases, out = evaluate(name)
    o = ORACLES[name]
    bad = []
    for i, c in enumerate(cases):
        s, a = c["state"], c["action"]
        if "all" in c["skip"]:
            if what == "safe" and bool(out["safe"][i]):
                bad.append(f"[{c['tag']}] is_safe must be False for a non-finite state")
            continue
        if what in c["skip"]:
            if what == "safe" and bool(out["safe"][i]) and not o.safe(s):
                bad.append(f"[{c['tag']}] is_safe must be conservative: True where the "
                           f"float64 oracle says unsafe")
            continue
        ns, rew, succ, limit = o.step(s, a)
        msg = None
        if what == "dynamics":
            errs = _state_close(o, s, jax_state_to_dict(out["next"], i), ns)
            msg = "; ".join(errs) if errs else None
        elif what == "reward":
            if not _close(out["reward"][i], rew):
                msg = f"reward want {rew} got {out['reward'][i]}"
        elif what == "success":
            if bool(out["term"][i]) != succ:
                msg = f"terminated want {succ} got {out['term'][i]}"
        elif what == "safe":
            if bool(out["safe"][i]) != o.safe(s):
                msg = f"is_safe want {o.safe(s)} got {out['safe'][i]}"
        elif what == "reference_stable":
            if bool(out["rstable"][i]) != o.stable(s):
                msg = f"reference_stable want {o.stable(s)} got {out['rstable'][i]}"
        elif what == "backup":
            if not _close(out["backup"][i], o.backup(s)):
                msg = f"backup want {o.backup(s)} got {out['backup'][i]}"
        elif what == "observation":
            if not _close(out["obs"][i], o.obs(s)):
                msg = f"obs want {o.obs(s)} got {out['obs'][i]}"
        elif what == "step":
            a_c = np.clip(a, -1., 1.)           # SafeEnv.step clips the action
            ns, rew, succ, limit = o.step(s, a_c)
            errs = _state_close(o, s, jax_state_to_dict(out["final_state"], i), ns)
            if not _close(out["final_obs"][i], o.obs(ns)):
                errs.append(f"final_obs want {o.obs(ns)} got {out['final_obs'][i]}")
            if not _close(out["step_reward"][i], rew):
                errs.append(f"reward want {rew} got {out['step_reward'][i]}")
            if bool(out["step_term"][i]) != succ:
                errs.append(f"terminated want {succ} got {out['step_term'][i]}")
            if bool(out["step_trunc"][i]) != (limit and not succ):
                errs.append(f"truncated want {limit and not succ} got {out['step_trunc'][i]}")
            if "safe" not in c["skip"] and bool(out["unsafe"][i]) != (not o.safe(ns)):
                errs.append(f"info.unsafe want {not o.safe(ns)} got {out['unsafe'][i]}")
            st = jax_state_to_dict(out["step_state"], i)
            if succ or limit:
                if st["steps"] != 0:
                    errs.append(f"done but returned state has steps {st['steps']} (no reset)")
            else:
                errs += [f"returned state {e}" for e in _state_close(o, s, st, ns)]
                if not _close(out["step_obs"][i], o.obs(ns)):
                    errs.append(f"obs want {o.obs(ns)} got {out['step_obs'][i]}")
            msg = "; ".join(errs) if errs else None
        if msg:
            bad.append(f"[{c['tag']}] state={_fmt(s)} action={a.tolist()}: {msg}")
    assert not bad, f"{name} {what}: {len(bad)} of {len(cases)} cases disagree:\n" + "\n".join(
        bad[:12])


def _params(names, checks):
    for n in names:
        for c in checks:
            marks = ([pytest.mark.xfail(strict=True, reason=KNOWN_BUGS[(n, c)])]
                     if (n, c) in KNOWN_BUGS else [])
            yield pytest.param(n, c, id=f"{n}-{c}", marks=marks)


# ============================================================================ tests
@pytest.mark.parametrize("name,what", list(_params(NAMES, CHECKS)))
def test_conformance(name, what):
    check(name, what)


@pytest.mark.parametrize("name", NAMES)
def test_metadata(name):
    env, params = _get_env(name)
    o = ORACLES[name]
    assert env.name == name
    assert (env.action_dim, env.obs_dim) == (o.action_dim, o.obs_dim)
    assert int(params.max_steps) == o.T


@pytest.mark.parametrize("name", ["obstacle", "road", "single-gate-car", "dynamic-obstacles-car"])
def test_replay_check_on_a_jax_rollout(name):
    """`replay_check` on a real JAX trajectory (random actions, then the backup; road runs past
    its 100-step limit, so an auto-reset boundary is crossed), and it catches a corrupted one."""
    env, params = _get_env(name)
    n_steps = 110 if name == "road" else 40

    def body(carry, k):
        s, t = carry
        k1, k2 = jax.random.split(k)
        rand = jax.random.uniform(k1, (env.action_dim,), minval=-1., maxval=1.)
        a = jnp.where(t < 5, 0.3 * rand, env.backup_action(s, params))
        _, s2, *_ = env.step(k2, s, a, params)
        return (s2, t + 1), (s, a)

    s0 = env.initial_state(jax.random.PRNGKey(3), params)
    (last, _), (states, actions) = _compiled(
        lambda c, ks: jax.lax.scan(body, c, ks), (s0, 0),
        jax.random.split(jax.random.PRNGKey(4), n_steps))
    seq = [jax_state_to_dict(states, t) for t in range(n_steps)] + [jax_state_to_dict(last)]
    compared = replay_check(name, seq, np.asarray(actions), atol=1e-5)
    assert compared == n_steps - (1 if name == "road" else 0)
    # the stacked pytree form gives the same answer
    assert replay_check(name, states, np.asarray(actions)[:-1], atol=1e-5) == \
        n_steps - 1 - (1 if name == "road" else 0)
    bad = [dict(s) for s in seq]
    f = "x" if "x" in bad[3] else ("pos" if "pos" in bad[3] else "pose")
    bad[3] = dict(bad[3], **{f: bad[3][f] + 1e-3})
    with pytest.raises(AssertionError):
        replay_check(name, bad, np.asarray(actions), atol=1e-5)
