"""Nominal against robust certification under a bounded disturbance, side by side, on the 13
benchmarks.

    python benchmarks/bench_robust.py [--steps 200] [--batch 8] [--envs a,b,...]

Per env, in one run, for the disturbance sizes W = 0, ``--small`` and ``--large`` (half widths
on every component of the agent's state):

- MPS-shielded rollouts (``--batch`` x ``--steps``, one episode each: ``max_steps`` is set to
  ``--steps``; proposals steer into the nearest hazard; the executed system is disturbed
  adversarially, every component at its bound towards the nearest hazard,
  ``tests/robust_harness.py``): unsafe states entered (float32 ``is_safe``) and triggers per
  episode, for the nominal shield (``disturbance=None``) and the robust one (``disturbance=W``);
  at W = 0 also the continuous-time shield (``continuous=True``);
- time per recoverability check (a vmapped batch of ``--check-batch`` checks of random actions
  from states of the nominal rollouts, median of ``--repeats``): sample-time, continuous-time,
  robust at each W; and per shooting-planner call (default `ShootingPlanner`, zero critic and
  actor, env-side cost only; median of ``--calls``), with the ratio to the sample-time one,
  and the fraction of the check batch each check certifies (how much the boxes' growth costs);
- mount-car only: the fraction of a (p, v) grid (p in [-1, 0.6], |v| <= 0.06, 81 x 61 states)
  whose full-throttle successor is certified, nominal and robust at each W, whether the start
  state's is, and, from the start state, the width of the robust backup's position box after
  20 / 50 / 100 steps and the first step at which it is not safe (the wrapping effect); the
  nominal backup's steps from the start to the goal.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench_recoverable import median_time  # noqa: E402
from dmps_jax.envs import make  # noqa: E402
from dmps_jax.shield import check_recoverable, mps_shield  # noqa: E402
from dmps_jax.shield.planners.shooting import ShootingPlanner  # noqa: E402
from robust_harness import make_disturbed_rollout  # noqa: E402

ENVS = ("obstacle", "obstacle2", "road", "road2d", "dynamic-obstacles-point",
        "single-gate-point", "double-gates-point", "double-gates+-point",
        "dynamic-obstacles-car", "single-gate-car", "double-gates-car", "double-gates+-car",
        "mount-car")


def bench_env(name, args):
    env, params = make(name)
    params = params.replace(max_steps=args.steps)
    sizes = (0.0, args.small, args.large)
    row = {"env": name}
    shields = {
        "nominal": lambda s, a, k, w: mps_shield(env, params, s, a),
        "cont": lambda s, a, k, w: mps_shield(env, params, s, a, continuous=True),
        "robust": lambda s, a, k, w: mps_shield(env, params, s, a, disturbance=w),
    }
    ones = jnp.ones(args.batch, jnp.int32)
    if args.skip_cost:
        shields = {"robust": shields["robust"]}
    pool = None
    for kind, fn in shields.items():
        run = make_disturbed_rollout(env, params, fn, args.steps, args.batch)
        for w in (sizes[:1] if kind == "cont" else sizes):
            if kind == "robust" and w == 0.0:
                continue
            out = jax.device_get(run(jax.random.PRNGKey(0), ones, ones, w))
            row[f"unsafe_{kind}_{w:g}"] = int(np.asarray(out["unsafe"]).sum())
            row[f"trig_{kind}_{w:g}"] = float(np.asarray(out["triggered"]).sum()) / args.batch
            row[f"fallback_{kind}_{w:g}"] = int((~np.asarray(out["fallback"])).sum())
            if kind == "nominal" and w == 0.0:
                pool = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]),
                                              out["state"])
    if args.skip_cost:
        return row
    idx = np.random.default_rng(0).integers(0, args.steps * args.batch, args.check_batch)
    states = jax.tree_util.tree_map(lambda x: jnp.asarray(x[idx]), pool)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (args.check_batch, env.action_dim),
                              minval=-1, maxval=1)
    zq = jax.tree_util.Partial(lambda o, a: jnp.zeros(()))
    zpi = jax.tree_util.Partial(lambda o: jnp.zeros(env.action_dim))
    s0 = jax.tree_util.tree_map(lambda x: x[0], states)
    modes = [("sample", False, None), ("cont", True, None)]
    modes += [(f"robust_{w:g}", False, w) for w in sizes[1:]]
    check_fns = {
        False: jax.jit(jax.vmap(lambda s, a: check_recoverable(env, params, s, a).certified)),
        True: jax.jit(jax.vmap(lambda s, a: check_recoverable(
            env, params, s, a, continuous=True).certified)),
        "robust": jax.jit(jax.vmap(lambda s, a, w: check_recoverable(
            env, params, s, a, disturbance=w).certified, in_axes=(0, 0, None))),
    }
    for label, cont, w in modes:
        if w is None:
            fn = check_fns[cont]
            call = lambda fn=fn: fn(states, acts)  # noqa: E731
        else:
            call = lambda w=w: check_fns["robust"](states, acts, jnp.float32(w))  # noqa: E731
        row[f"check_{label}"] = 1e6 * median_time(call, args.repeats, warmup=True) \
            / args.check_batch
        row[f"cert_{label}"] = float(np.asarray(call()).mean())
        planner = ShootingPlanner(continuous=cont)
        keys = iter(jax.random.split(jax.random.PRNGKey(2), args.calls + 1))
        kw = {} if w is None else {"disturbance": jnp.float32(w)}
        row[f"plan_{label}"] = 1e3 * median_time(
            lambda: planner.plan(env, params, s0, zq, zpi, next(keys), **kw)[0], args.calls,
            warmup=True)
    return row


def mount_car_grid(sizes):
    """``(nominal fraction, {W: robust fraction}, {W: start certified})`` on mount-car's grid
    (see the module docstring)."""
    env, params = make("mount-car")
    pp, vv = np.meshgrid(np.linspace(-1.0, 0.6, 81), np.linspace(-0.06, 0.06, 61))
    xs = jnp.asarray(np.stack([pp.ravel(), vv.ravel()], 1), jnp.float32)
    _, s0 = env.reset(jax.random.PRNGKey(0), params)
    states = jax.vmap(lambda x: s0.replace(x=x))(xs)
    acts = jnp.ones((xs.shape[0], 1), jnp.float32)
    nominal = jax.jit(jax.vmap(lambda s, a: check_recoverable(env, params, s, a).certified))
    robust = jax.jit(jax.vmap(lambda s, a, w: check_recoverable(
        env, params, s, a, disturbance=w).certified, in_axes=(0, 0, None)))
    one = jax.tree_util.tree_map(lambda x: x[None], s0)
    frac = {w: float(robust(states, acts, jnp.float32(w)).mean()) for w in sizes}
    start = {w: bool(robust(one, acts[:1], jnp.float32(w))[0]) for w in sizes}
    return float(nominal(states, acts).mean()), frac, start


def mount_car_start_boxes(sizes, horizon=300):
    """Per W: (position-box widths after 20 / 50 / 100 backup steps from the start state's
    full-throttle successor box, the first step whose box is not safe); and the nominal
    backup's steps from the start to the goal."""
    env, params = make("mount-car")
    _, s = env.reset(jax.random.PRNGKey(0), params)
    a = env.backup_action(s, params)
    step = jax.jit(lambda lo, hi, W: env.box_backup_step(lo, hi, W, params))
    out = {}
    for w in sizes:
        W = jnp.full((2,), w, jnp.float32)
        lo, hi = env.box_step(s, s, a, W, params)
        widths, unsafe = {}, None
        for k in range(horizon + 1):
            if k in (20, 50, 100):
                widths[k] = float(hi.x[0] - lo.x[0])
            if not bool(env.box_is_safe(lo, hi, params)):
                unsafe = k
                break
            lo, hi = step(lo, hi, W)
        out[w] = (widths, unsafe)
    x, k = s, 0
    while not bool(env._success_x(x.x)) and k < int(params.max_steps):
        x, k = env.dynamics(x, a, params), k + 1
    return out, k


def cost_row(r, s, l):
    def ratio(kind, label):
        base = r[f"{kind}_sample"]
        return f"{r[f'{kind}_{label}']:.1f} ({r[f'{kind}_{label}'] / base:.1f}x)"
    return (f"| {r['env']} | {r['check_sample']:.1f} | {ratio('check', 'cont')} | "
            f"{ratio('check', f'robust_{s}')} | {ratio('check', f'robust_{l}')} | "
            f"{r['plan_sample']:.1f} | {ratio('plan', 'cont')} | "
            f"{ratio('plan', f'robust_{s}')} | {ratio('plan', f'robust_{l}')} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--small", type=float, default=1e-4)
    ap.add_argument("--large", type=float, default=1e-3)
    ap.add_argument("--check-batch", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--envs", default=",".join(ENVS))
    ap.add_argument("--skip-cost", action="store_true",
                    help="robust rollouts only (the robust columns of the first table)")
    args = ap.parse_args()
    s, l = f"{args.small:g}", f"{args.large:g}"
    print("# nominal vs robust certification under a bounded disturbance\n")
    envs = "" if args.envs == ",".join(ENVS) else f" --envs {args.envs}"
    print(f"- command: `python benchmarks/bench_robust.py --steps {args.steps} --batch "
          f"{args.batch} --small {s} --large {l} --check-batch {args.check_batch} --repeats "
          f"{args.repeats} --calls {args.calls}{envs}`")
    print(f"- machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"jax {jax.__version__} on {jax.default_backend()}, load average at start "
          f"{os.getloadavg()[0]:.1f}")
    print(f"- rollouts: {args.batch} episodes x {args.steps} steps per env, shield and W (MPS, "
          f"proposals steer into the nearest hazard, adversarial disturbance)\n")
    print("## Safety and triggers (unsafe states entered / triggers per episode)\n")
    print(f"| env | W=0: sample-time | continuous | W={s}: nominal | robust | W={l}: nominal "
          f"| robust | robust fallback uncertified |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for name in args.envs.split(","):
        r = bench_env(name, args)
        rows.append(r)

        if args.skip_cost:
            print(f"| {name} | - | - | - | {r[f'unsafe_robust_{s}']} / "
                  f"{r[f'trig_robust_{s}']:.1f} | - | {r[f'unsafe_robust_{l}']} / "
                  f"{r[f'trig_robust_{l}']:.1f} | "
                  f"{r[f'fallback_robust_{s}'] + r[f'fallback_robust_{l}']} |", flush=True)
            continue

        def cell(kind, w):
            return f"{r[f'unsafe_{kind}_{w}']} / {r[f'trig_{kind}_{w}']:.1f}"
        print(f"| {name} | {cell('nominal', '0')} | {cell('cont', '0')} | "
              f"{cell('nominal', s)} | {cell('robust', s)} | {cell('nominal', l)} | "
              f"{cell('robust', l)} | {r[f'fallback_robust_{s}'] + r[f'fallback_robust_{l}']} |",
              flush=True)
        print(cost_row(r, s, l), file=sys.stderr, flush=True)     # partial results as they come
    if args.skip_cost:
        return
    print("\n## Cost: time per check (us, in a vmapped batch) and per planner call (ms)\n")
    print(f"| env | check: sample | continuous | robust {s} | robust {l} | planner: sample | "
          f"continuous | robust {s} | robust {l} |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(cost_row(r, s, l), flush=True)
    print("\n## Fraction of the check batch certified (random actions from the nominal "
          "rollouts' states)\n")
    print(f"| env | sample-time | continuous | robust {s} | robust {l} |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['cert_sample']:.3f} | {r['cert_cont']:.3f} | "
              f"{r[f'cert_robust_{s}']:.3f} | {r[f'cert_robust_{l}']:.3f} |")
    if "mount-car" in args.envs.split(","):
        sizes = (0.0, args.small, args.large)
        nominal, frac, start = mount_car_grid(sizes)
        print("\n## mount-car: full-throttle successors certified on a (p, v) grid\n")
        print("| | nominal | " + " | ".join(f"robust W={w:g}" for w in sizes) + " |")
        print("|---|---|" + "---|" * len(sizes))
        print(f"| grid fraction | {nominal:.3f} | "
              + " | ".join(f"{frac[w]:.3f}" for w in sizes) + " |")
        print("| start state | yes | " + " | ".join("yes" if start[w] else "no" for w in sizes)
              + " |")
        boxes, to_goal = mount_car_start_boxes(sizes)
        print(f"\nFrom the start state (nominal full throttle reaches the goal after {to_goal} "
              f"steps): the robust backup's position-box width after 20 / 50 / 100 steps, and "
              f"the first step whose box is not safe\n")
        print("| W | 20 | 50 | 100 | first unsafe box |")
        print("|---|---|---|---|---|")
        for w, (widths, unsafe) in boxes.items():
            cells = " | ".join(f"{widths[k]:.2g}" if k in widths else "-" for k in (20, 50, 100))
            print(f"| {w:g} | {cells} | {unsafe if unsafe is not None else 'none'} |")
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    main()
