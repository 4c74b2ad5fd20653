"""Shielding a system whose model is wrong (issue 29): the nominal shield against the robust
shield with a box calibrated from data, on mismatched true systems (`dmps_jax.envs.mismatch`).

    python benchmarks/bench_model_error.py                       # the point and car presets
    python benchmarks/bench_model_error.py --policy single-gate-point/slight=runs/<run> ...
    python benchmarks/bench_model_error.py --reacher             # the MJX reacher (slow compile)
    python benchmarks/bench_model_error.py --drift               # the monitor under a drift
    python benchmarks/bench_model_error.py --cost                # what the monitor costs

Per preset: calibration data are ``batch x steps`` transitions of the true system under random
proposals through the nominal shield (key 1); `calibrate(method="max", factor=1.5)` gives ``W``
(the conformal box at ``alpha = 0.01`` is printed beside it). Held-out rollouts (keys 100+):
random proposals, full force into the nearest hazard, the border lander, and a trained policy
where one is given (``--policy preset=run-folder``: its seed 0 actor); the nominal shield and
the robust shield with the calibrated ``W`` and the runtime monitor (mode ``backup``). Unsafe
states are judged by the float64 oracle (`tests/oracle.py`).

``--drift``: the true point follows the model until step 60 of each episode, then its gain
halves (`tests/test_model_error.py`'s ``drift_rollouts``, 16 rollouts x 200 steps, key 7); robust
MPS with ``W = (0, 0, W_v, W_v)`` watched by a ``"report"`` monitor (the plain robust shield)
and by a ``"backup"`` one.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

DYN = ("single-gate-point/slight", "single-gate-point/weak", "single-gate-point/delay",
       "single-gate-car/slight", "single-gate-car/weak")
MODES = {0: "random", 1: "into hazard", 2: "border lander", 3: "trained policy"}


def summarise(out, name):
    """Counts of one rollout batch (numpy)."""
    from robust_harness import oracle_unsafe
    unsafe = np.asarray(out["unsafe"])
    firsts = [int(np.argmax(r)) for r in unsafe if r.any()]
    return {
        "unsafe": int(unsafe.sum()), "oracle": oracle_unsafe(name, out),
        "rollouts_unsafe": len(firsts), "first": (min(firsts) if firsts else None),
        "triggers": float(np.asarray(out["triggered"]).mean()),
        "fallback_uncertified": int((~np.asarray(out["fallback"])).sum()),
        "outside": int(np.asarray(out["outside"]).sum()),
        "return": float(np.asarray(out["reward"]).sum(1).mean()),
    }


def run_dyn(preset, steps, batch, policy_dir):
    from dmps_jax.envs.mismatch import make_true
    from dmps_jax.shield.calibrate import calibrate, residuals
    from dmps_jax.shield.monitor import Monitor
    from model_error_harness import HashableParams, make_true_rollout, transitions, zero_policy

    true, env, params = make_true(preset)
    hp = HashableParams(params)
    policy, modes = zero_policy(env), [0, 1, 2]
    if policy_dir:
        from dmps_jax.train.runner import load_agent
        penv, _, policy, _, config = load_agent(policy_dir, seed=0)
        assert penv.name == env.name, (penv.name, env.name)
        modes.append(3)
    W0 = jnp.zeros(env.disturbance_dim, jnp.float32)
    nominal = make_true_rollout(true, hp, "nominal", steps, batch)
    t0 = time.time()
    cal_out, _ = nominal(jax.random.PRNGKey(1), jnp.zeros(batch, jnp.int32), W0, policy)
    res = residuals(env, params, *transitions(cal_out))
    cal = calibrate(res, "max", 1.5)
    conf = calibrate(res, "conformal", 1.0, alpha=0.01)
    print(f"\n### {true.name}\n")
    print(f"calibration: {cal.n} transitions (random proposals, nominal shield); worst "
          f"|residual| {np.array2string(cal.worst, precision=4)}; W = 1.5 x worst = "
          f"{np.array2string(cal.W, precision=4)}; conformal (alpha 0.01, Bonferroni) "
          f"{np.array2string(conf.W, precision=4)}\n")
    try:
        Monitor(env).init(cal.W, params)
        refused = None
    except ValueError as e:
        refused = str(e)
    print("| proposals | shield | unsafe (oracle) | rollouts with one | first unsafe step | "
          "triggers / step | uncertified fallbacks | monitor flags | return / rollout |")
    print("|---|---|---|---|---|---|---|---|---|")
    robust = None if refused else make_true_rollout(true, hp, "robust", steps, batch)
    for mode in modes:
        key = jax.random.PRNGKey(100 + mode)
        m = jnp.full(batch, mode, jnp.int32)
        rows = [("nominal", nominal(key, m, W0, policy)[0])]
        if robust is not None:
            rows.append(("robust, calibrated W", robust(key, m, jnp.asarray(cal.W), policy)[0]))
        for label, out in rows:
            s = summarise(out, env.name)
            print(f"| {MODES[mode]} | {label} | {s['oracle']} ({s['unsafe']} float32) | "
                  f"{s['rollouts_unsafe']} / {batch} | "
                  f"{s['first'] if s['first'] is not None else '-'} | "
                  f"{s['triggers']:.3f} | {s['fallback_uncertified']} | {s['outside']} | "
                  f"{s['return']:.2f} |")
    if refused:
        print(f"\nrobust shield with the calibrated W: refused: {refused}")
    print(f"\n({batch} rollouts x {steps} steps per cell; {time.time() - t0:.0f} s)")


def run_drift():
    """The drift table of ``docs/model_error.md``."""
    from robust_harness import oracle_unsafe
    from model_error_harness import zero_policy
    from test_model_error import BATCH, DRIFT_AT, drift_rollouts

    env, params, plain, guarded = drift_rollouts()
    print(f"\n### gain halves at step {DRIFT_AT} ({2 * BATCH} rollouts x 200 steps per row)\n")
    print("| W_v | proposals | unsafe, plain robust (rollouts) | unsafe, backup mode (rollouts) "
          "| steps from the drift to the first flag | flags, plain | triggers / step, backup |")
    print("|---|---|---|---|---|---|---|")
    for w in (0.004, 0.001, 0.0):
        for mode in (1, 0, 2):
            modes = jnp.full(2 * BATCH, mode, jnp.int32)
            W = jnp.asarray([0, 0, w, w], jnp.float32)
            (op, mp), (og, mg) = (f(jax.random.PRNGKey(7), modes, W, zero_policy(env))
                                  for f in (plain, guarded))
            lag = np.asarray(mg.first) - DRIFT_AT
            cells = [f"{oracle_unsafe(env.name, o)} "
                     f"({int(np.asarray(o['unsafe']).any(1).sum())}/{2 * BATCH})"
                     for o in (op, og)]
            print(f"| {w:g} | {MODES[mode]} | {cells[0]} | {cells[1]} | {lag.min()}-{lag.max()} "
                  f"(median {np.median(lag):g}) | {int(np.asarray(mp.violations).sum())} | "
                  f"{np.asarray(og['triggered']).mean():.3f} |", flush=True)


def run_cost(batch=256, repeats=20):
    """One robust MPS step plus the true step over a vmapped batch, with and without the
    monitor's `observe` (and `act`), on the slight point; medians over ``repeats`` calls,
    measured alternately in one process."""
    from bench_recoverable import median_time
    from dmps_jax.envs.mismatch import make_true
    from dmps_jax.shield import mps_shield
    from dmps_jax.shield.monitor import Monitor

    true, env, params = make_true("single-gate-point/slight")
    monitor = Monitor(env)
    W = jnp.asarray([0.0, 0.0, 0.0094, 0.0101], jnp.float32)

    def step(state, proposal, mon, watched):
        action, _ = mps_shield(env, params, state, proposal, disturbance=mon.W)
        if watched:
            action = monitor.act(params, state, action, mon)
        nxt, _ = true.dynamics(state, action, params, true.init_memory())
        if watched:
            mon = monitor.observe(params, state, action, nxt, mon)[0]
        return nxt, mon

    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    states = jax.vmap(lambda k: env.initial_state(k, params))(keys)
    props = jax.random.uniform(jax.random.PRNGKey(1), (batch, 2), minval=-1.0, maxval=1.0)
    mons = jax.vmap(lambda _: monitor.init(W))(jnp.arange(batch))
    fns = {w: jax.jit(jax.vmap(lambda s, a, m, w=w: step(s, a, m, w))) for w in (False, True)}
    for f in fns.values():
        jax.block_until_ready(f(states, props, mons))
    times = {False: [], True: []}
    for _ in range(5):
        for w, f in fns.items():
            times[w].append(median_time(lambda f=f: f(states, props, mons), repeats // 5 or 1))
    plain, watched = (float(np.median(times[w])) for w in (False, True))
    print(f"\n### the monitor's cost (robust MPS + true step, vmapped over {batch} states)\n")
    print(f"without the monitor {plain * 1e6 / batch:.2f} us per state, with it "
          f"{watched * 1e6 / batch:.2f} us ({watched / plain:.2f}x)")


def run_reacher(steps, batch, preset):
    """The nominal MPS shield on the true MJX reacher; residuals of (q0, q1, qd0, qd1)."""
    from dmps_jax.envs import mjx_reacher as mr
    from dmps_jax.envs.mismatch import make_true, residual
    from dmps_jax.shield import mps_shield

    true, env, params = make_true(preset)
    c1 = (0.17**2 - 0.1**2 - 0.11**2) / (2 * 0.1 * 0.11)
    q_star = jnp.array([np.pi / 2 - np.arctan2(0.11 * np.sqrt(1 - c1**2), 0.1 + 0.11 * c1),
                        np.arccos(c1)], jnp.float32)

    def one(key, adversarial):
        k0, key = jax.random.split(key)
        s = env.initial_state(k0, params)

        def body(carry, _):
            s, key = carry
            key, k = jax.random.split(key)
            q, qd = s.pipeline.q[:2], s.pipeline.qd[:2]
            adv = jnp.clip(5.0 * (q_star - q) - 0.2 * qd, -1.0, 1.0)
            prop = jnp.where(adversarial, adv, jax.random.uniform(k, (2,), minval=-1, maxval=1))
            action, info = mps_shield(env, params, s, prop)
            nxt, _ = true.dynamics(s, action, params, true.init_memory())
            w = residual(env, params, s, action, nxt)
            return (nxt, key), (nxt.pipeline.q, nxt.pipeline.qd, info.triggered, w)

        return jax.lax.scan(body, (s, key), None, length=steps)[1]

    run = jax.jit(jax.vmap(one))
    t0 = time.time()
    print(f"\n### {true.name} (nominal MPS; {batch} rollouts x {steps} steps per row)\n")
    print("| proposals | unsafe (float64) | rollouts with one | first unsafe step | "
          "triggers / step | worst residual (q0, q1, qd0, qd1) |")
    print("|---|---|---|---|---|---|")
    for adversarial in (False, True):
        keys = jax.random.split(jax.random.PRNGKey(200 + adversarial), batch)
        q, qd, trig, w = jax.device_get(run(keys, jnp.full(batch, adversarial)))
        q, qd = np.asarray(q, np.float64), np.asarray(qd, np.float64)
        q0, q01 = q[..., 0], q[..., 0] + q[..., 1]
        tip = np.stack([0.1 * np.cos(q0) + 0.11 * np.cos(q01),
                        0.1 * np.sin(q0) + 0.11 * np.sin(q01)], -1)
        clear = np.linalg.norm(tip - np.asarray(mr.HAZARD_CENTRE), axis=-1) - mr.HAZARD_RADIUS
        unsafe = (clear <= 0) | (np.abs(qd[..., :2]) > mr.QD_MAX).any(-1)
        firsts = [int(np.argmax(r)) for r in unsafe if r.any()]
        worst = np.abs(np.asarray(w, np.float64)).reshape(-1, 4).max(0)
        print(f"| {'adversary (PD to the disc)' if adversarial else 'random'} | "
              f"{int(unsafe.sum())} | {len(firsts)} / {batch} | "
              f"{min(firsts) if firsts else '-'} | {float(np.mean(trig)):.3f} | "
              f"{np.array2string(worst, precision=4)} |")
    print(f"\n({time.time() - t0:.0f} s, compile included)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default=",".join(DYN))
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--policy", action="append", default=[],
                    help="preset=run-folder: also evaluate that run's seed-0 actor")
    ap.add_argument("--reacher", action="store_true", help="only the MJX reacher")
    ap.add_argument("--drift", action="store_true", help="only the monitor under a drift")
    ap.add_argument("--cost", action="store_true", help="only the monitor's cost")
    args = ap.parse_args()
    print(f"# bench_model_error ({platform.machine()}, {os.cpu_count()} CPUs, jax "
          f"{jax.__version__} {jax.default_backend()}, load {os.getloadavg()[0]:.1f})")
    if args.cost:
        run_cost()
    elif args.drift:
        run_drift()
    elif args.reacher:
        for preset in ("mjx-reacher/weak", "mjx-reacher/light"):
            run_reacher(args.steps, args.batch, preset)
    else:
        policies = dict(p.split("=", 1) for p in args.policy)
        for preset in args.presets.split(","):
            run_dyn(preset, args.steps, args.batch, policies.get(preset))
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    from dmps_jax import configure_cpu_rounding
    configure_cpu_rounding()   # before the first JAX computation
    main()
