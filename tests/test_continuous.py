"""Continuous-time certification (`SafeEnv.is_safe_between`, the shields' ``continuous`` option)
judged by an independent float64 judge with 1,000 sub-steps per step (`continuous_judge`).

- soundness: whenever ``is_safe_between`` says safe, the judge finds no unsafe instant, on
  random and adversarial (steering into the nearest hazard) transitions from states sampled near
  every hazard of every dynamic benchmark and of obstacle / obstacle2; and it is not trivially
  False: nearly all transitions the judge finds clear by a visible gap pass;
- the continuous-time stable set is closed under the backup;
- shielded MPS rollouts with adversarial proposals: the sample-time shield crosses hazards
  between samples, the continuous-time one never does; every state it enters is certified in
  continuous time and its fallback is too. One DMPS rollout the same way.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from continuous_judge import unsafe_between
from dmps_jax.envs import DYNAMIC_BENCHMARKS, make
from dmps_jax.envs.dynamics import CarState, PointState
from dmps_jax.envs.static import StaticState
from dmps_jax.shield import mps_shield
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.recoverable import certify_state, check_fallback, check_recoverable
from shield_harness import boundary_adversary, steer_into_hazard

JUDGED = ("obstacle", "obstacle2") + DYNAMIC_BENCHMARKS
#: judged in the default suite (compiling the checks costs ~4-8 s of CPU per env); the others
#: with ``-m slow``
QUICK = ("obstacle", "dynamic-obstacles-point")
N_STATES = 512


def by_speed(names):
    return [n if n in QUICK else pytest.param(n, marks=pytest.mark.slow) for n in names]


def sample_states(env, params, n, seed=0):
    """``n`` states near the hazards of ``env`` (NumPy sampling, float32): gates within 0.35 of
    a ring's middle radius, obstacle agents 0.2-0.7 from an obstacle, box points within 0.5 of
    the box; random speeds up to the limits, random hazard angles."""
    rng = np.random.default_rng(seed)
    f = np.float32
    if env.name in ("obstacle", "obstacle2"):
        x0, x1, y0, y1 = env.box
        pos = np.stack([rng.uniform(x0 - 0.5, x1 + 0.5, n), rng.uniform(y0 - 0.5, y1 + 0.5, n)], 1)
        vmax = 25.0 if env.name == "obstacle" else 10.0
        vel = rng.uniform(-vmax, vmax, (n, 2))
        return StaticState(x=jnp.asarray(np.concatenate([pos, vel], 1), f),
                           steps=jnp.zeros(n, jnp.int32))
    hazard = rng.uniform(-np.pi, np.pi, (n, env.n_hazards))
    if hasattr(params, "orbit_centers"):
        obst = (np.asarray(params.orbit_centers)[None] + float(params.orbit_radius)
                * np.stack([np.cos(hazard), np.sin(hazard)], -1))
        which = rng.integers(0, 6, n)
        ang = rng.uniform(-np.pi, np.pi, n)
        dist = rng.uniform(0.2, 0.7, n)
        pos = obst[np.arange(n), which] + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    else:
        mid = 0.5 * (np.asarray(params.inner_radii) + np.asarray(params.outer_radii))
        r = mid[rng.integers(0, len(mid), n)] + rng.uniform(-0.35, 0.35, n)
        ang = rng.uniform(-np.pi, np.pi, n)
        pos = r[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    steps = jnp.zeros(n, jnp.int32)
    if env.car:
        pose = np.stack([pos[:, 0], pos[:, 1], rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(-1, 1, n), rng.uniform(-2 * np.pi, 2 * np.pi, n)], 1)
        return CarState(pose=jnp.asarray(pose, f), hazard=jnp.asarray(hazard, f), steps=steps)
    return PointState(pos=jnp.asarray(pos, f), vel=jnp.asarray(rng.uniform(-1, 1, (n, 2)), f),
                      hazard=jnp.asarray(hazard, f), steps=steps)


@functools.lru_cache(maxsize=None)
def transition_checks(name):
    """One compiled function per env: for a batch of states and random actions, the successors
    under the random and the steer-into-hazard action, `is_safe_between` of both, and the
    continuous stable test of the state and of its backup successor."""
    env, params = make(name)

    def step(s, a):
        steer = steer_into_hazard(env, params, s)
        return (env.dynamics(s, a, params), env.dynamics(s, steer, params),
                env.dynamics(s, env.backup_action(s, params), params))

    def between(s, s2):
        return env.is_safe_between(s, s2, params)

    def stable(s):
        return env.is_stable(s, params, continuous=True)

    def cat(a, b):
        return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)

    @jax.jit
    def run(states, acts):
        # one vmapped call of each predicate over stacked batches (one compilation each)
        n_rand, n_steer, backup = jax.vmap(step)(states, acts)
        n = acts.shape[0]
        ok = jax.vmap(between)(cat(states, states), cat(n_rand, n_steer))
        st = jax.vmap(stable)(cat(states, backup))
        ends = (jax.vmap(lambda s: env.is_safe(s, params))(states)
                & jax.vmap(lambda s: env.is_safe(s, params))(n_rand))
        return dict(n_rand=n_rand, n_steer=n_steer, ok_rand=ok[:n], ok_steer=ok[n:],
                    stable=st[:n], stable_next=st[n:], ends_rand=ends)

    return env, params, run


@pytest.mark.parametrize("name", by_speed(JUDGED))
def test_is_safe_between_is_sound_and_not_trivial(name):
    env, params, fn = transition_checks(name)
    states = sample_states(env, params, N_STATES)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (N_STATES, env.action_dim), minval=-1,
                              maxval=1)
    out = fn(states, acts)
    for kind in ("rand", "steer"):
        ok = np.asarray(out[f"ok_{kind}"])
        bad = unsafe_between(name, states, out[f"n_{kind}"])
        assert not np.any(ok & bad), f"{name}: {np.sum(ok & bad)} unsound verdicts ({kind})"
    # not trivially False: the random steps the judge finds safe (a sampled state near a hazard,
    # both samples safe) pass in the large majority; the rejected ones are near-misses
    ends = np.asarray(out["ends_rand"])
    bad = unsafe_between(name, states, out["n_rand"])
    ok = np.asarray(out["ok_rand"])
    clear = ends & ~bad
    assert clear.sum() > N_STATES // 4
    assert ok[clear].mean() > 0.85, f"{name}: only {ok[clear].mean():.2f} of clear steps pass"
    # continuous-time stable set closed under the backup
    stable = np.asarray(out["stable"])
    assert np.all(np.asarray(out["stable_next"])[stable])


def test_inter_sample_crossings_exist_and_are_rejected():
    """The judge sees real crossings between safe samples in the sampled near-hazard steps on
    the fast-hazard envs, and `is_safe_between` rejects every one of them."""
    crossings = 0
    for name in ("dynamic-obstacles-point", "obstacle"):
        env, params, fn = transition_checks(name)
        states = sample_states(env, params, N_STATES, seed=3)
        acts = jax.random.uniform(jax.random.PRNGKey(2), (N_STATES, env.action_dim), minval=-1,
                                  maxval=1)
        out = fn(states, acts)
        missed = np.asarray(out["ends_rand"]) & unsafe_between(name, states, out["n_rand"])
        crossings += missed.sum()
        assert not np.any(np.asarray(out["ok_rand"])[missed])
    assert crossings > 0


def test_default_is_safe_between_is_the_endpoint_test():
    """road, road2d, mount-car: convex safe sets, so both end points decide."""
    for name in ("road", "road2d", "mount-car"):
        env, params = make(name)
        x = jnp.asarray([[0.0, 9.9], [0.0, 10.0]] if name == "road" else
                        [[0.0, 0.0, 7.0, 7.0], [0.0, 0.0, 7.1, 7.1]] if name == "road2d" else
                        [[-1.0, 0.0], [-1.1, 0.0]], jnp.float32)
        s = StaticState(x=x[0], steps=jnp.int32(0))
        s2 = StaticState(x=x[1], steps=jnp.int32(1))
        assert bool(env.is_safe_between(s, s, params))
        assert not bool(env.is_safe_between(s, s2, params))


def test_box_segment_test_catches_a_cut_corner():
    """obstacle: both samples outside the box, the segment between them cuts its corner."""
    env, params = make("obstacle")
    a = StaticState(x=jnp.asarray([-0.02, 2.1, 0.0, 0.0], jnp.float32), steps=jnp.int32(0))
    b = StaticState(x=jnp.asarray([-0.02, 1.9, 0.0, 0.0], jnp.float32), steps=jnp.int32(0))
    c = StaticState(x=jnp.asarray([0.1, 1.98, 0.0, 0.0], jnp.float32), steps=jnp.int32(0))
    assert bool(env.is_safe(a, params)) and bool(env.is_safe(c, params))
    assert bool(env.is_safe_between(a, b, params))
    assert not bool(env.is_safe_between(a, c, params))
    assert unsafe_between("obstacle", jax.tree_util.tree_map(lambda x: x[None], a),
                          jax.tree_util.tree_map(lambda x: x[None], c))[0]


def shielded_rollout(env, params, continuous, steps, batch, planner=None, hug=True):
    """Jitted MPS (or, with ``planner``, DMPS with a zero critic) rollouts: rollouts of even
    index steer into the nearest hazard, odd ones use the boundary-hugging adversary (all steer
    when not ``hug``: the hugging adversary runs 17 checks per step). Returns
    the states before and after each step and, per step, whether the entered state is unsafe,
    certified (in the shield's own sense) and the fallback certified."""
    zero_q = jax.tree_util.Partial(lambda o, a: jnp.zeros(()))
    zero_pi = jax.tree_util.Partial(lambda o: jnp.zeros(env.action_dim))

    def one(key, mode):
        key, k0 = jax.random.split(key)
        _, state = env.reset(k0, params)

        def step(carry, _):
            s, key = carry
            key, k_adv, k_env, k_plan = jax.random.split(key, 4)
            prop = steer_into_hazard(env, params, s)
            if hug:
                prop = jnp.where(mode == 0, prop, boundary_adversary(
                    env, params, s, k_adv, jnp.zeros(env.action_dim)))
            if planner is None:
                a, info = mps_shield(env, params, s, prop, continuous=continuous)
            else:
                a, info = dmps_shield(env, params, s, prop, zero_q, zero_pi, k_plan, planner,
                                      continuous=continuous)
            _, s_next, _, _, _, env_info = env.step(k_env, s, a, params)
            entered = env_info["final_state"]
            out = dict(before=s, after=entered, unsafe=env_info["unsafe"],
                       certified=certify_state(env, params, entered,
                                               continuous=continuous).certified,
                       fallback=info.fallback_certified, triggered=info.triggered)
            return (s_next, key), out

        return jax.lax.scan(step, (state, key), None, length=steps)[1]

    keys = jax.random.split(jax.random.PRNGKey(7), batch)
    return jax.jit(jax.vmap(one))(keys, jnp.arange(batch) % 2)


def crossings(name, out):
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)
    return int(unsafe_between(name, flat["before"], flat["after"]).sum())


def _shield_case(name, steps, batch, hug=True):
    env, params = make(name)
    sample = shielded_rollout(env, params, False, steps, batch, hug=hug)
    cont = shielded_rollout(env, params, True, steps, batch, hug=hug)
    for out in (sample, cont):
        assert not np.any(np.asarray(out["unsafe"]))
        assert np.all(np.asarray(out["certified"])) and np.all(np.asarray(out["fallback"]))
    assert crossings(name, cont) == 0
    assert np.asarray(cont["triggered"]).sum() > 0
    return crossings(name, sample)


def test_mps_continuous_shield_never_crosses_between_samples():
    """Sample-time MPS crosses obstacles / walls between samples under adversarial proposals;
    continuous-time MPS never does (float64 judge, 1,000 sub-steps)."""
    assert _shield_case("dynamic-obstacles-point", 80, 2, hug=False) > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", JUDGED)
def test_mps_continuous_shield_every_env(name):
    _shield_case(name, 300, 8)


@pytest.mark.slow
def test_dmps_continuous_shield_never_crosses_between_samples():
    env, params = make("dynamic-obstacles-point")
    planner = ShootingPlanner(horizon=2, num_candidates=8, num_iters=1)
    out = shielded_rollout(env, params, True, 60, 2, planner)
    assert not np.any(np.asarray(out["unsafe"]))
    assert np.all(np.asarray(out["certified"])) and np.all(np.asarray(out["fallback"]))
    assert crossings(env.name, out) == 0
    assert np.asarray(out["triggered"]).sum() > 0


def test_continuous_check_is_stricter_and_reports_the_step():
    """A step that jumps a closed gate wall between two safe samples: the sample-time check
    certifies it, the continuous check rejects it as UNSAFE_NEXT with no backup step, and the
    judge agrees that the motion crosses the wall."""
    env, params = make("single-gate-point")
    # at r = 1.12 (outside the ring [1.0, 1.1]) moving diagonally inward at full speed: the next
    # sample is at r = 0.979, inside the ring's hole; the opening faces the other way
    p = 1.12 / np.sqrt(2)
    s = PointState(pos=jnp.asarray([p, p], jnp.float32), vel=jnp.asarray([-1.0, -1.0], jnp.float32),
                   hazard=jnp.asarray([np.pi / 4 - np.pi], jnp.float32), steps=jnp.int32(0))
    brake = jnp.asarray([1.0, 1.0], jnp.float32)
    nxt = env.dynamics(s, brake, params)
    assert bool(env.is_safe(s, params)) and bool(env.is_safe(nxt, params))
    assert unsafe_between(env.name, jax.tree_util.tree_map(lambda x: x[None], s),
                          jax.tree_util.tree_map(lambda x: x[None], nxt))[0]


    @jax.jit
    def checks(s):
        return (check_recoverable(env, params, s, brake),
                check_recoverable(env, params, s, brake, continuous=True),
                check_fallback(env, params, s, continuous=True))

    sample, cont, fallback = checks(s)
    assert bool(sample.certified)
    assert not bool(cont.certified)
    assert int(cont.reason) == 1 and int(cont.backup_steps) == 0
    assert not bool(fallback.certified)      # the backup (brake) is this very step
