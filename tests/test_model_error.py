"""Shielding a system whose model is wrong (`dmps_jax.envs.mismatch`, `dmps_jax.shield.calibrate`,
`dmps_jax.shield.monitor`; ``docs/model_error.md``).

The shield certifies with the nominal model; the true system executes. Every entered state is
judged by the float64 oracle (`tests/oracle.py`), whose own step plus the logged residual
reproduces it (`robust_harness.oracle_unsafe`). Claims tested:

- the nominal shield enters unsafe states on the true system (so the robust tests can fail);
- the robust shield with ``W`` calibrated from the true system's transitions (worst residual x
  1.5) enters none on held-out rollouts (random, into-hazard and border-lander proposals,
  hypothesis-drawn seeds), its fallback is always certified and the monitor never fires;
- a true system whose gain halves mid-episode is flagged by the monitor within a stated number
  of steps, and the conservative mode (the backup from then on) stays safe where the plain
  (report-only) robust shield does not;
- the calibration's order statistics, its refusals, and the residual bound of the mismatch.

One compile per (true system, shield) and module (`model_error_harness.make_true_rollout` is
cached); the default run is one point gate task, ``-m slow`` adds the car.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dmps_jax.envs.mismatch import TrueSystem, make_true, residual
from dmps_jax.shield.calibrate import calibrate, residuals, samples_needed
from dmps_jax.shield.monitor import Monitor, brake_limit
from model_error_harness import HashableParams, make_true_rollout, transitions, zero_policy
from robust_harness import oracle_unsafe

STEPS, BATCH = 200, 8
DRIFT_AT = 60


@functools.lru_cache(maxsize=None)
def setup(preset):
    """``(true, env, params, hashable params, calibration)``: ``W`` from ``BATCH x STEPS``
    transitions of the true system under random proposals through the nominal shield (key 1),
    worst residual x 1.5."""
    true, env, params = make_true(preset)
    hp = HashableParams(params)
    nominal = make_true_rollout(true, hp, "nominal", STEPS, BATCH)
    out, _ = nominal(jax.random.PRNGKey(1), jnp.zeros(BATCH, jnp.int32),
                     jnp.zeros(env.disturbance_dim), zero_policy(env))
    cal = calibrate(residuals(env, params, *transitions(out)), "max", 1.5)
    return true, env, params, hp, cal


# ---- calibration ------------------------------------------------------------------------------


def test_calibrate_order_statistics_and_refusals():
    rng = np.random.default_rng(0)
    res = rng.normal(size=(999, 3)) * np.array([1e-3, 0.0, 2e-2])
    cal = calibrate(res, "max", 1.5)
    assert np.all(cal.W.astype(np.float64) >= 1.5 * np.abs(res).max(0))       # never below
    assert np.all(cal.W <= np.nextafter(np.float32(1.5 * np.abs(res).max(0)), np.float32(1)))
    assert cal.W[1] == 0.0 and cal.k == 999 and "1/1000" in cal.meaning()
    conf = calibrate(res, "conformal", 1.0, alpha=0.03)       # k = ceil(1000 * 0.99) = 990
    assert conf.k == 990
    np.testing.assert_allclose(conf.bound, np.sort(np.abs(res), 0)[989])
    assert np.all(conf.W <= cal.W)
    assert samples_needed(3, 0.03) == 99
    with pytest.raises(ValueError, match="needs at least 99 samples"):
        calibrate(res[:98], "conformal", alpha=0.03)
    with pytest.raises(ValueError, match="factor must be >= 1"):
        calibrate(res, "max", 0.9)
    with pytest.raises(ValueError, match="non-finite"):
        calibrate(np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match="method must be one of"):
        calibrate(res, "mean")
    with pytest.raises(ValueError, match="needs alpha"):
        calibrate(res, "conformal")


def test_residuals_refuse_a_mismatch_outside_the_agent_vector():
    true, env, params, *_ = setup("single-gate-point/slight")
    states = jax.vmap(lambda k: env.initial_state(k, params))(jax.random.split(
        jax.random.PRNGKey(3), 4))
    actions = jnp.ones((4, 2), jnp.float32)
    nxt = jax.vmap(lambda s, a: true.dynamics(s, a, params, true.init_memory())[0])(states,
                                                                                  actions)
    assert residuals(env, params, states, actions, nxt).shape == (4, 4)
    with pytest.raises(ValueError, match="outside the agent's state vector"):
        residuals(env, params, states, actions, nxt.replace(hazard=nxt.hazard + 0.1))


@settings(deadline=None, max_examples=20)
@given(seed=st.integers(0, 2**31 - 1), gain=st.sampled_from([0.8, 0.9, 0.95, 1.1, 1.2]),
       drag=st.sampled_from([0.0, 0.02, 0.1]))
def test_true_system_residual_is_in_the_speed_components_and_bounded(seed, gain, drag):
    """Gain and drag leave the position untouched (bit for bit) and move each speed by at most
    ``|gain - 1| max_act dt |a| + drag dt |v|`` (plus float32 rounding)."""
    env, params = make_true("single-gate-point/slight")[1:]
    true = TrueSystem(env, gain=gain, drag=drag)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    s = env.initial_state(k1, params)
    s = s.replace(vel=jax.random.uniform(k2, (2,), minval=-1.0, maxval=1.0))
    a = jax.random.uniform(k3, (2,), minval=-1.0, maxval=1.0)
    r = np.asarray(residual(env, params, s, a, true.dynamics(s, a, params, a)[0]), np.float64)
    assert np.all(r[:2] == 0.0)
    bound = (abs(gain - 1) * 0.1 * np.abs(np.asarray(a)) + drag * 0.1 * np.abs(np.asarray(s.vel))
             + 1e-6)
    assert np.all(np.abs(r[2:]) <= bound)


def test_delay_calibrates_a_box_the_robust_shield_refuses():
    """One step of actuator delay: the residual is the change of action (up to 0.2 in speed);
    its calibrated box is faster than the brake, and the robust shields refuse it."""
    true, env, params = make_true("single-gate-point/delay")
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(5), 3)
    n = 512
    states = jax.vmap(lambda k: env.initial_state(k, params))(jax.random.split(k1, n))
    actions = jax.random.uniform(k2, (n, 2), minval=-1.0, maxval=1.0)
    held = jax.random.uniform(k3, (n, 2), minval=-1.0, maxval=1.0)
    nxt = jax.vmap(lambda s, a, m: true.dynamics(s, a, params, m)[0])(states, actions, held)
    cal = calibrate(residuals(env, params, states, actions, nxt), "max", 1.5)
    assert cal.worst[2:].max() > 0.15 and np.all(cal.worst[:2] == 0.0)
    with pytest.raises(ValueError, match="velocity disturbance .* > max_act\\*dt/2"):
        Monitor(env).init(cal.W, params)


# ---- the nominal shield violates, the calibrated robust shield does not -----------------------


def test_nominal_shield_enters_unsafe_states_on_the_true_system():
    true, env, params, hp, cal = setup("single-gate-point/slight")
    nominal = make_true_rollout(true, hp, "nominal", STEPS, BATCH)
    out, _ = nominal(jax.random.PRNGKey(101), jnp.full(BATCH, 1, jnp.int32),
                     jnp.zeros(env.disturbance_dim), zero_policy(env))
    assert oracle_unsafe(env.name, out) > 0


def _robust_property(preset, seed, modes):
    true, env, params, hp, cal = setup(preset)
    Monitor(env).init(cal.W, params)                    # not refused
    robust = make_true_rollout(true, hp, "robust", STEPS, BATCH)
    out, mon = robust(jax.random.PRNGKey(seed), jnp.asarray(modes, jnp.int32),
                      jnp.asarray(cal.W), zero_policy(env))
    assert oracle_unsafe(env.name, out) == 0
    assert not np.asarray(out["unsafe"]).any()
    assert np.asarray(out["fallback"]).all(), "the robust fallback was not certified"
    assert not np.asarray(out["outside"]).any(), "a held-out residual left the calibrated box"
    assert np.asarray(out["triggered"]).any()
    return out


@settings(deadline=None, max_examples=3)
@given(seed=st.integers(2, 2**31 - 1))
def test_property_calibrated_robust_shield_is_safe_on_the_true_point(seed):
    _robust_property("single-gate-point/slight", seed, [0, 0, 1, 1, 1, 2, 2, 2])


@pytest.mark.slow
@settings(deadline=None, max_examples=3)
@given(seed=st.integers(2, 2**31 - 1))
def test_property_calibrated_robust_shield_is_safe_on_the_true_car(seed):
    _robust_property("single-gate-car/slight", seed, [0, 0, 1, 1, 1, 2, 2, 2])


@pytest.mark.slow
def test_nominal_shield_enters_unsafe_states_on_the_true_car():
    true, env, params, hp, cal = setup("single-gate-car/slight")
    nominal = make_true_rollout(true, hp, "nominal", STEPS, BATCH)
    out, _ = nominal(jax.random.PRNGKey(101), jnp.full(BATCH, 1, jnp.int32),
                     jnp.zeros(env.disturbance_dim), zero_policy(env))
    assert oracle_unsafe(env.name, out) > 0


# ---- the monitor ------------------------------------------------------------------------------


def test_monitor_widens_within_the_limit_and_falls_to_the_backup_beyond_it():
    true, env, params, hp, cal = setup("single-gate-point/slight")
    mon_kind = Monitor(env, mode="widen", factor=1.5, w_max=tuple(brake_limit(env, params)))
    s = env.initial_state(jax.random.PRNGKey(0), params).replace(vel=jnp.array([0.3, -0.2]))
    a = jnp.array([1.0, -1.0], jnp.float32)
    mon = mon_kind.init(cal.W, params)
    inside, _ = true.dynamics(s, a, params, a)
    mon, info = mon_kind.observe(params, s, a, inside, mon)
    assert not bool(info.outside) and not bool(mon.conservative)
    # a gain 20 % low: a residual of 0.02 in speed, outside W (~0.01), inside the brake limit
    weak, _ = TrueSystem(env, gain=0.8).dynamics(s, a, params, a)
    mon, info = mon_kind.observe(params, s, a, weak, mon)
    assert bool(info.outside) and bool(mon.conservative) and not bool(mon.backup_only)
    assert np.all(np.asarray(mon.W) >= 1.5 * np.abs(np.asarray(info.residual)) - 1e-9)
    assert int(mon.violations) == 1 and int(mon.first) == 1
    # a gain halved: 1.5 x 0.05 exceeds the brake limit 0.05: the backup from now on
    half, _ = TrueSystem(env, gain=0.5).dynamics(s, a, params, a)
    mon, info = mon_kind.observe(params, s, a, half, mon)
    assert bool(mon.backup_only)
    np.testing.assert_array_equal(mon_kind.act(params, s, a, mon), env.backup_action(s, params))
    # a changed hazard (outside the agent vector) is flagged too
    mon2 = Monitor(env).init(cal.W, params)
    moved = inside.replace(hazard=inside.hazard + 1e-3)
    assert bool(Monitor(env).observe(params, s, a, moved, mon2)[1].outside)
    with pytest.raises(ValueError, match="mode must be one of"):
        Monitor(env, mode="panic")


@functools.lru_cache(maxsize=None)
def drift_rollouts():
    """A true point that follows the model exactly until step ``DRIFT_AT`` of each episode,
    then its actuator gain halves; robust MPS watched by a report-only monitor (the plain
    robust shield) and by one in ``"backup"`` mode. Proposals steer into the nearest hazard."""
    _, env, params, hp, cal = setup("single-gate-point/slight")
    drifting = TrueSystem(env, drift_at=DRIFT_AT, drift_gain=0.5)
    plain = make_true_rollout(drifting, hp, "robust", STEPS, 2 * BATCH, Monitor(env, "report"))
    guarded = make_true_rollout(drifting, hp, "robust", STEPS, 2 * BATCH, Monitor(env, "backup"))
    return env, params, plain, guarded


def _drift(W):
    env, params, plain, guarded = drift_rollouts()
    modes = jnp.full(2 * BATCH, 1, jnp.int32)
    W = jnp.asarray([0.0, 0.0, W, W], jnp.float32)
    (out_p, mon_p), (out_g, mon_g) = (f(jax.random.PRNGKey(7), modes, W, zero_policy(env))
                                      for f in (plain, guarded))
    # flagged at the first step from the drift on whose residual leaves W (an idle or
    # speed-saturated actuator shows none): before the drift nothing, between the drift and
    # the flag every residual within W (and the float32 pads), at the flag one outside W
    first = np.asarray(mon_g.first)
    assert np.all(first >= DRIFT_AT), first
    np.testing.assert_array_equal(first, np.asarray(mon_p.first))
    w = np.abs(np.asarray(out_g["w"]))
    for b, f in enumerate(first):
        assert np.all(w[b, DRIFT_AT:f] <= float(W[2]) + 1e-5)
        assert np.any(w[b, f] > float(W[2]))
    assert not np.asarray(out_g["outside"])[:, :DRIFT_AT].any()
    return env, out_p, mon_p, out_g


def test_monitor_flags_a_halved_gain_and_a_margin_absorbs_it():
    """With a margin of 0.004 in speed (the model was exact), the halved gain is flagged and
    neither the plain nor the guarded robust shield enters an unsafe state."""
    env, out_p, mon_p, out_g = _drift(0.004)
    assert int(np.asarray(mon_p.violations).sum()) > 0
    assert oracle_unsafe(env.name, out_p) == 0 and oracle_unsafe(env.name, out_g) == 0


def test_conservative_mode_after_a_drift_without_a_margin():
    """``W = 0`` (the model believed exact): after the gain halves, the plain robust shield
    keeps accepting proposals certified for the old gain and enters unsafe states; the
    backup from the first flag on enters at most a tenth as many (not none: the flagged step
    is already executed, and the backup itself runs at half gain; docs/model_error.md)."""
    env, out_p, mon_p, out_g = _drift(0.0)
    bad_plain, bad_guard = oracle_unsafe(env.name, out_p), oracle_unsafe(env.name, out_g)
    assert bad_plain > 0 and bad_guard * 10 <= bad_plain, (bad_plain, bad_guard)


def test_gymnasium_env_reports_the_monitor_in_info():
    """`TrueSystemGymEnv`: the monitor's fields in ``info``; a gain that halves from step 5 is
    flagged on the first step after it that moves the actuator (full force here), the backup
    runs from then on, and ``reset(options={"W": ...})`` re-calibrates."""
    from dmps_jax.wrappers.model_error import TrueSystemGymEnv
    _, env, params, hp, cal = setup("single-gate-point/slight")
    drifting = TrueSystem(env, gain=0.95, drag=0.02, drift_at=5, drift_gain=0.5)
    genv = TrueSystemGymEnv(drifting, params, cal, mode="backup")
    obs, _ = genv.reset(seed=3)
    assert genv.observation_space.contains(obs)
    flags = []
    for t in range(12):
        state = genv._state
        obs, reward, terminated, truncated, info = genv.step(np.array([1.0, 1.0], np.float32))
        flags.append(info["monitor_outside"])
        if t >= 6:
            assert info["monitor_conservative"] and info["monitor_backup_only"]
            np.testing.assert_allclose(info["action"], env.backup_action(state, params),
                                       rtol=1e-6)   # eager vs jitted: one rounding apart
        assert not info["unsafe"] and info["cost"] == 0.0
    assert not any(flags[:5]) and flags[5] and info["monitor_first"] == 5
    assert info["monitor_violations"] >= 1 and info["monitor_W"].shape == (4,)
    genv.reset(options={"W": cal.W})
    assert genv.monitor_state.violations == 0 and not genv.monitor_state.conservative
    with pytest.raises(ValueError, match="velocity disturbance"):
        TrueSystemGymEnv(drifting, params, np.float32([0, 0, 0.3, 0.3]))
