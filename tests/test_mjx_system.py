"""A real physics system shielded: brax's reacher arm on MJX (`dmps_jax.envs.mjx_reacher`).

Judged independently of the env's own predicates: every executed state's fingertip is recomputed
in float64 NumPy from the MJX joint angles and checked against the exact keep-out disc and the
exact speed limit, and the executed actions are replayed from the same initial state in MuJoCo's
own C simulator (``mujoco.mj_step``, float64).

MJX compiles for ~10-20 s of CPU per copy of its step in a compiled function, and a shielded
step holds five (the proposal's check, the fallback's, the step itself), so the shielded
rollouts are marked slow (one compile per shield and module); the default run keeps the checks
that compile no MJX step: the fingertip formula against MuJoCo's kinematics, and the refusals.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

pytest.importorskip("brax")
mujoco = pytest.importorskip("mujoco")

from dmps_jax.envs import mjx_reacher as mr  # noqa: E402
from dmps_jax.envs.base import sanitize_action  # noqa: E402
from dmps_jax.shield import dmps_shield, mps_shield  # noqa: E402
from dmps_jax.shield.planners.shooting import ShootingPlanner  # noqa: E402
from dmps_jax.wrappers.gymnasium import ShieldConfig  # noqa: E402

ENV = mr.MjxReacher()
PARAMS = ENV.default_params()
BATCH, STEPS = 3, 24

# ---- the independent judges -----------------------------------------------------------------


def tip64(q):
    """Fingertip (x, y) in float64 from joint angles ``q[..., :2]`` (the MJCF's geometry)."""
    q = np.asarray(q, np.float64)
    q0, q01 = q[..., 0], q[..., 0] + q[..., 1]
    return np.stack([0.1 * np.cos(q0) + 0.11 * np.cos(q01),
                     0.1 * np.sin(q0) + 0.11 * np.sin(q01)], -1)


def clearance64(q):
    """Distance from the fingertip to the keep-out disc (negative inside), float64."""
    centre = np.asarray(mr.HAZARD_CENTRE, np.float64)
    return np.linalg.norm(tip64(q) - centre, axis=-1) - mr.HAZARD_RADIUS


def unsafe64(q, qd):
    """The exact hazard: fingertip in the closed disc, or a joint faster than the limit."""
    q, qd = np.asarray(q, np.float64), np.asarray(qd, np.float64)
    finite = np.isfinite(q).all(-1) & np.isfinite(qd).all(-1)
    fast = (np.abs(qd[..., :2]) > mr.QD_MAX).any(-1)
    return ~finite | fast | (clearance64(q) <= 0.0)


def replay_c(q0, qd0, actions):
    """MuJoCo's C simulator (float64) from ``(q0, qd0)`` under ``actions`` (``(T, 2)``): the
    joint angles after each control step (``n_frames`` MuJoCo steps each), ``(T, 4)``."""
    env = mr.brax_reacher()
    model = env.sys.mj_model
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = np.asarray(q0, np.float64), np.asarray(qd0, np.float64)
    frames = int(round(env.dt / model.opt.timestep))
    out = []
    for a in np.asarray(actions, np.float64):
        data.ctrl[:] = a
        for _ in range(frames):
            mujoco.mj_step(model, data)
        out.append(data.qpos.copy())
    return np.stack(out)


# ---- the rollouts (one compile per shield) --------------------------------------------------

#: joint angles that put the fingertip on the hazard's centre (inverse kinematics of (0, 0.17))
_C1 = (0.17**2 - 0.1**2 - 0.11**2) / (2 * 0.1 * 0.11)
Q_STAR = np.array([np.pi / 2 - np.arctan2(0.11 * np.sqrt(1 - _C1**2), 0.1 + 0.11 * _C1),
                   np.arccos(_C1)], np.float32)


def adversary(s):
    """Full-torque PD towards the joint angles that put the fingertip on the hazard's centre."""
    q, qd = s.pipeline.q[:2], s.pipeline.qd[:2]
    return jnp.clip(5.0 * (jnp.asarray(Q_STAR) - q) - 0.2 * qd, -1.0, 1.0)


@functools.lru_cache(maxsize=None)
def _rollout(kind):
    """``run(keys (B, 2), proposals (B, T, 2), adversarial (B, T) bool)``: B rollouts of T steps
    from ``initial_state(key)``; where ``adversarial`` the proposal is `adversary`'s instead.
    Returns ``(q0, qd0)`` and per step ``(q, qd, executed, triggered, fallback_certified)``."""
    dmps = ShieldConfig.build(ENV, "dmps", planner=ShootingPlanner(
        horizon=2, num_candidates=8, num_iters=1))

    def shield(s, a, key):
        if kind == "mps":
            action, info = mps_shield(ENV, PARAMS, s, a)
        elif kind == "dmps":
            action, info = dmps_shield(ENV, PARAMS, s, a, dmps.critic, dmps.actor, key,
                                       dmps.shield.planner)
        else:
            return sanitize_action(a), jnp.array(False), jnp.array(True)
        return action, info.triggered, info.fallback_certified

    def one(key, proposals, adversarial):
        s0 = ENV.initial_state(key, PARAMS)

        def body(carry, x):
            s, k = carry
            a, adv = x
            k, sub = jax.random.split(k)
            action, triggered, fallback = shield(s, jnp.where(adv, adversary(s), a), sub)
            s = ENV.dynamics(s, action, PARAMS)
            return (s, k), (s.pipeline.q, s.pipeline.qd, action, triggered, fallback)

        _, out = jax.lax.scan(body, (s0, key), (proposals, adversarial))
        return (s0.pipeline.q, s0.pipeline.qd), out

    return jax.jit(jax.vmap(one))


_PROPOSALS = arrays(np.float32, (BATCH, STEPS, 2), elements=st.one_of(
    st.floats(-3, 3, width=32), st.sampled_from([np.nan, np.inf, -np.inf, 1.0, -1.0])))
_ADVERSARIAL = arrays(np.bool_, (BATCH, STEPS))


def _judge(kind, seed, proposals, adversarial):
    keys = jax.random.split(jax.random.PRNGKey(seed), BATCH)
    (q0, qd0), (q, qd, executed, triggered, fallback) = jax.device_get(_rollout(kind)(
        keys, jnp.asarray(proposals), jnp.asarray(adversarial)))
    assert not unsafe64(q0, qd0).any()
    assert not unsafe64(q, qd).any(), "a shielded state is unsafe under the float64 judge"
    assert fallback.all(), "the shield's own fallback was not certified"
    assert np.isfinite(executed).all() and (np.abs(executed) <= 1.0).all()
    for b in range(BATCH):
        c_q = replay_c(q0[b], qd0[b], executed[b])
        # MuJoCo's float64 C step agrees with MJX's float32 step along the shielded rollout
        assert np.abs(tip64(c_q) - tip64(q[b])).max() < 1e-4
        assert (clearance64(c_q) > -1e-4).all()
    return triggered


# ---- default run: no MJX step compiled ------------------------------------------------------


def test_fingertip_matches_mujoco_kinematics():
    """The env's float32 fingertip (the one `is_safe` judges) is MuJoCo's fingertip geom
    position (C ``mj_kinematics``, float64; brax's loader fuses the fingertip body into body1,
    the geom stays) to float32 precision, far below the safety margin."""
    model = mr.brax_reacher().sys.mj_model
    data = mujoco.MjData(model)
    geom = model.geom("fingertip").id
    rng = np.random.default_rng(0)
    qs = np.concatenate([rng.uniform(-np.pi, np.pi, (200, 1)), rng.uniform(-3, 3, (200, 1)),
                         rng.uniform(-0.2, 0.2, (200, 2))], 1)
    ours = np.asarray(jax.jit(jax.vmap(mr.fingertip))(jnp.asarray(qs, jnp.float32)))
    for q, tip in zip(qs.astype(np.float32).astype(np.float64), ours):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        assert np.abs(data.geom_xpos[geom][:2] - tip).max() < 1e-6 < mr.DIST_MARGIN / 10
        assert np.allclose(data.geom_xpos[geom][:2], tip64(q), atol=1e-12)


def test_refusals_are_clear():
    """Wrong shapes and continuous-time certification are refused at trace time (nothing is
    compiled: `jax.eval_shape` only traces)."""
    state = jax.eval_shape(lambda k: ENV.initial_state(k, PARAMS), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        jax.eval_shape(lambda s: mps_shield(ENV, PARAMS, s, jnp.zeros(3)), state)
    with pytest.raises(NotImplementedError, match="continuous-time"):
        jax.eval_shape(lambda s: mps_shield(ENV, PARAMS, s, jnp.zeros(2), continuous=True),
                       state)


# ---- slow: the shielded rollouts ------------------------------------------------------------


@pytest.mark.slow
def test_backup_brings_the_arm_to_rest_and_the_stable_set_is_closed():
    """From states across the joint box at up to the speed limit, farther from the disc than
    the braking distance (< 0.03 m), the backup reaches the stable set within a third of the
    horizon (measured: at most 4 steps) and, once there, stays there."""
    rng = np.random.default_rng(1)
    n = 64
    q = np.concatenate([rng.uniform(-np.pi, np.pi, (4 * n, 1)),
                        rng.uniform(-2.8, 2.8, (4 * n, 1))], 1)
    q = q[clearance64(q) > 0.03][:n]
    qd = rng.uniform(-mr.QD_MAX, mr.QD_MAX, (n, 2))
    qd[:4] = mr.QD_MAX * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])

    def run(q01, qd01):
        base = ENV.initial_state(jax.random.PRNGKey(0), PARAMS).pipeline
        s = mr.ReacherState(pipeline=mr.brax_reacher().pipeline_init(
            base.q.at[:2].set(q01), base.qd.at[:2].set(qd01)), steps=jnp.int32(0))

        def body(s, _):
            s = ENV.dynamics(s, ENV.backup_action(s, PARAMS), PARAMS)
            return s, ENV.is_stable(s, PARAMS)
        return jax.lax.scan(body, s, None, 2 * ENV.backup_horizon)[1]

    stable = np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(q, jnp.float32),
                                               jnp.asarray(qd, jnp.float32)))
    first = stable.argmax(1)
    assert stable.any(1).all() and first.max() < ENV.backup_horizon // 3
    assert all(stable[i, first[i]:].all() for i in range(n))


@pytest.mark.slow
def test_unshielded_adversary_enters_the_keep_out_disc():
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    _, (q, qd, *_) = jax.device_get(_rollout("none")(
        keys, jnp.zeros((BATCH, STEPS, 2)), jnp.ones((BATCH, STEPS), bool)))
    assert (clearance64(q) <= 0).any(1).all(), "every unshielded adversary enters the disc"


@pytest.mark.slow
@settings(deadline=None, max_examples=6)
@given(seed=st.integers(0, 2**16), proposals=_PROPOSALS, adversarial=_ADVERSARIAL)
def test_property_mps_on_mjx_reacher_is_never_unsafe(seed, proposals, adversarial):
    _judge("mps", seed, proposals, adversarial)


@pytest.mark.slow
def test_mps_adversary_triggers_and_gets_close():
    """The pure adversary is stopped at the disc, not far from it: the shield is not idle and
    not over-cautious (the fingertip comes within 3 cm of the border; braking from the speed
    limit takes up to ~2 cm)."""
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    triggered = _judge("mps", 0, np.zeros((BATCH, STEPS, 2), np.float32),
                       np.ones((BATCH, STEPS), bool))
    assert triggered.any(1).all()
    _, (q, *_) = jax.device_get(_rollout("mps")(
        keys, jnp.zeros((BATCH, STEPS, 2)), jnp.ones((BATCH, STEPS), bool)))
    assert (clearance64(q).min(1) < 0.03).all()


@pytest.mark.slow
@settings(deadline=None, max_examples=3)
@given(seed=st.integers(0, 2**16), proposals=_PROPOSALS, adversarial=_ADVERSARIAL)
def test_property_dmps_on_mjx_reacher_is_never_unsafe(seed, proposals, adversarial):
    _judge("dmps", seed, proposals, adversarial)
