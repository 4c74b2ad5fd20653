"""Robust certification of the 8 dynamic benchmarks' agents (point and car), `DynamicRobust`.

The agent vector, the box images of one model step and of the backup's closed loop, and the
robust stable set, for the point's double integrator and the car's differential drive of
`dmps_jax.envs.dynamics`; the hazards' part (which boxes a ring or an obstacle's orbit can
reach, which branch the backup takes) comes from the family's own mixin
(`dmps_jax.envs.robust.gates`, `dmps_jax.envs.robust.obstacles`). Derivation:
``docs/robust.md``.
"""
from __future__ import annotations


import jax
import jax.numpy as jnp

from dmps_jax.envs.dynamics import f32
from dmps_jax.envs.robust import RobustEnv

Array = jax.Array


class DynamicRobust(RobustEnv):
    """`RobustEnv` for a `dmps_jax.envs.dynamics.DynamicEnv`: what the point and the car share
    (the brake relation, a fixed action's box, the robust stable set). The agent gives the
    vector and the box images (`PointRobust`, `CarRobust`, by the env's ``kinematics``), the
    family the hazards (`_box_backup_modes`, `_box_region_clear`, `box_is_safe`)."""

    def disturbance_relations(self, W, params) -> list[str]:
        """The speed disturbance must not outrun the brake: ``W_v <= max_act dt / 2`` (a
        braked agent then stays within one brake step of rest)."""
        out = super().disturbance_relations(W, params)
        stop = float(params.max_act) * float(params.dt)
        w_v = float(max(self._speeds(W)))
        if w_v > stop / 2:
            out.append(f"velocity disturbance {w_v:g} > max_act*dt/2={stop / 2:g}")
        return out

    def box_step(self, lo, hi, action, W, params):
        """A fixed action: the point's step is monotone in the state (``p + v dt``, a clip of
        ``v + a dt``), the car's in all but its heading (`_image`); padded, plus the
        disturbance."""
        return self._box_out(*self._image(lo, hi, lambda s: action, params), W)

    def _box_backup_modes(self, lo, hi, params) -> tuple[Array, Array]:
        """``(surely_out, surely_brake)``: every state of the box takes the backup's move-out
        branch / its brake branch, with a float32 tolerance (gate and obstacle envs)."""
        raise NotImplementedError

    def _box_region_clear(self, plo, phi, scale, params, factor: float = 1.0) -> Array:
        """True iff the position box ``[plo, phi]`` lies outside every region a hazard can
        reach, with ``factor`` times the float32 tolerance (gate and obstacle envs)."""
        raise NotImplementedError

    def box_is_stable(self, lo, hi, W, params) -> Array:
        """Robust stable set (`RobustEnv.box_is_stable`): every speed component within one brake
        step of rest (``|v| <= max_act dt``), and the position box, grown by the farthest the
        braked agent can drift until the time limit, outside every hazard region (so the
        backup brakes throughout). The brake zeroes the nominal speed each step, so after the
        first step the speed stays within ``vb = W_v + pad``; a point's coordinate moves by at
        most ``|v_i| dt`` per step, a car's by ``|v cos theta| dt <= |v| dt`` whatever its
        heading and turn rate. Over the ``n = max_steps - steps`` steps left the position moves
        at most ``R = |v| dt + W_p + (n - 1)(vb dt + W_p)`` plus ``3e-6 scale`` per step for the
        rounding. One backup step later ``|v| <= vb`` and ``n`` is one smaller, so the grown
        box only shrinks: robustly invariant until the time limit."""
        dt, m = f32(params.dt), f32(params.max_act)
        stop = m * dt
        xl, xh = self.agent_vector(lo), self.agent_vector(hi)
        vmax = jnp.maximum(jnp.max(jnp.abs(self._speeds(xl))), jnp.max(jnp.abs(self._speeds(xh))))
        w_p, w_v = jnp.max(W[:2]), jnp.max(self._speeds(W))
        vb = w_v + f32(3e-6) * stop + f32(1e-6) * w_v
        n = jnp.maximum(jnp.asarray(params.max_steps, jnp.int32) - lo.steps, 0).astype(jnp.float32)
        first = jnp.minimum(n, 1.0) * (vmax * dt + w_p)
        later = jnp.maximum(n - 1.0, 0.0) * (vb * dt + w_p)
        scale = jnp.maximum(jnp.max(jnp.abs(xl[:2])), jnp.max(jnp.abs(xh[:2]))) + first + later
        reach = (first + later + n * f32(3e-6) * scale) * f32(1.0 + 1e-6)
        clear = self._box_region_clear(xl[:2] - reach, xh[:2] + reach, scale, params, 2.0)
        return (vmax <= stop * f32(1.0 - 1e-6)) & clear & self._finite(lo) & self._finite(hi)


class PointRobust(DynamicRobust):
    """The point agent's part (`dmps_jax.envs.dynamics.POINT`)."""

    @property
    def disturbance_dim(self) -> int:
        """4: ``pos``, ``vel``."""
        return 4

    def agent_vector(self, state) -> Array:
        """``(px, py, vx, vy)``."""
        return jnp.concatenate([state.pos, state.vel])

    def with_agent_vector(self, state, x):
        return state.replace(pos=x[:2], vel=x[2:])

    def _speeds(self, x: Array) -> Array:
        """The speed components of an agent vector: ``(vx, vy)``."""
        return x[2:]

    def _pad_scale(self, x_lo, x_hi, fx_lo, fx_hi, params) -> Array:
        """Per component magnitudes of one point step: positions ``|p| + |p'| + |v| dt``,
        velocities ``|v| + |v'| + max_act dt``."""
        def mag(*xs):
            return jnp.max(jnp.abs(jnp.concatenate(xs)))
        dt, m = f32(params.dt), f32(params.max_act)
        pos = mag(x_lo[:2], x_hi[:2]) + mag(fx_lo[:2], fx_hi[:2]) + mag(x_lo[2:], x_hi[2:]) * dt
        vel = mag(x_lo[2:], x_hi[2:]) + mag(fx_lo[2:], fx_hi[2:]) + m * dt
        return jnp.stack([pos, pos, vel, vel])

    def _image(self, lo, hi, action_fn, params):
        """``(flo, fhi, xl, xh)`` (`RobustEnv._monotone_image`) enclosing ``dynamics(s,
        action_fn(s))`` over the box, for a fixed action or the brake: the corners (the closed
        loop is monotone)."""
        return self._monotone_image(lo, hi, lambda s: self.dynamics(s, action_fn(s), params),
                                    self._pad_scale, params)

    def box_backup_step(self, lo, hi, W, params):
        """Both branches of the backup (move out, brake) in closed loop, both monotone maps
        (`_image`): the image of the branch every state of the box takes, or the hull of both
        where the box straddles the switch."""
        from dmps_jax.envs.robust import hull
        surely_out, surely_brake = self._box_backup_modes(lo, hi, params)
        brake = self._image(lo, hi, lambda s: self._brake(s, params), params)
        move = self._image(lo, hi, lambda s: self.kinematics.move_out(s, params, None), params)
        xl, xh = hull(move[2:], brake[2:], ~surely_brake, ~surely_out)
        return self._box_out(brake[0], brake[1], xl, xh, W)


class CarRobust(DynamicRobust):
    """The car agent's part (`dmps_jax.envs.dynamics.CAR`)."""

    @property
    def disturbance_dim(self) -> int:
        """5: ``pose``."""
        return 5

    def agent_vector(self, state) -> Array:
        """``(x, y, theta, v, omega)``."""
        return state.pose

    def with_agent_vector(self, state, x):
        return state.replace(pose=x)

    def _speeds(self, x: Array) -> Array:
        """The speed components of an agent vector: ``(v,)``."""
        return x[3:4]

    def _car_position_range(self, lo, hi, params) -> tuple[Array, Array]:
        """Bounds of the car's new ``(x, y)`` over the box: ``x + dt [v] [cos theta]``, ``y +
        dt [v] [sin theta]`` by interval arithmetic (`dmps_jax.envs.interval`; the update uses
        the old heading and speed only, so it is the same for every action), padded by
        ``REL_PAD (|p| + |p'| + |v| dt)`` for the float32 roundings."""
        from dmps_jax.envs.interval import cos_range, mul_range, sin_range
        from dmps_jax.envs.robust import pad
        pl, ph = lo.pose, hi.pose
        dt = f32(params.dt)
        cl, ch = cos_range(pl[2], ph[2])
        sl, sh = sin_range(pl[2], ph[2])
        dxl, dxh = mul_range(pl[3], ph[3], cl, ch)
        dyl, dyh = mul_range(pl[3], ph[3], sl, sh)
        pos_lo = pl[:2] + jnp.stack([dxl, dyl]) * dt
        pos_hi = ph[:2] + jnp.stack([dxh, dyh]) * dt
        mag = lambda *xs: jnp.max(jnp.abs(jnp.concatenate(xs)))  # noqa: E731
        scale = mag(pl[:2], ph[:2]) + mag(pos_lo, pos_hi) + mag(pl[3:4], ph[3:4]) * dt
        return pad(pos_lo, pos_hi, scale)

    def _car_motion_range(self, lo, hi, action_fn, params) -> tuple[Array, Array]:
        """Bounds of the car's new ``(theta, v, omega)`` over the box under ``action_fn`` (a
        fixed action, or the brake): ``theta + omega dt`` and the clipped speed updates are
        monotone, so the env's `dynamics` at the two corners, padded by ``REL_PAD`` of ``|x| +
        |x'|`` (which bounds each increment) plus ``|omega| dt`` (heading) or ``max_act dt``."""
        from dmps_jax.envs.robust import pad
        a = self.dynamics(lo, action_fn(lo), params).pose[2:]
        b = self.dynamics(hi, action_fn(hi), params).pose[2:]
        x = jnp.abs(jnp.stack([lo.pose[2:], hi.pose[2:]])).max(0)
        fx = jnp.maximum(jnp.abs(a), jnp.abs(b))
        dt, m = f32(params.dt), f32(params.max_act)
        scale = x + fx + jnp.stack([x[2] * dt, m * dt, m * dt])
        return pad(jnp.minimum(a, b), jnp.maximum(a, b), scale)

    def _image(self, lo, hi, action_fn, params):
        """``(flo, fhi, xl, xh)`` (`RobustEnv._monotone_image`) enclosing ``dynamics(s,
        action_fn(s))`` over the box, for a fixed action or the brake: `_car_position_range`
        and `_car_motion_range` (monotone in all but the heading)."""
        nxt = self.dynamics(lo, action_fn(lo), params)      # its pose is replaced
        pos = self._car_position_range(lo, hi, params)
        mot = self._car_motion_range(lo, hi, action_fn, params)
        return nxt, nxt, jnp.concatenate([pos[0], mot[0]]), jnp.concatenate([pos[1], mot[1]])

    def _car_out_range(self, lo, hi, params) -> tuple[Array, Array]:
        """`_car_motion_range` of the car's move-out branch: the two sub-boxes ``omega >= 0``
        and ``omega <= 0`` (those that meet the box) under their fixed actions
        (`car_out_actions`), hull of the two. Splitting at ``omega = 0`` keeps the turn rate's
        interval from growing by both turn steps at once."""
        from dmps_jax.envs.robust import hull
        pos_a, neg_a = (jnp.asarray(a, jnp.float32) for a in self.car_out_actions)
        w_lo, w_hi = lo.pose[4], hi.pose[4]
        up = self._car_motion_range(lo.replace(pose=lo.pose.at[4].set(jnp.maximum(w_lo, 0.0))),
                                    hi, lambda s: pos_a, params)
        down = self._car_motion_range(
            lo, hi.replace(pose=hi.pose.at[4].set(jnp.minimum(w_hi, 0.0))),
            lambda s: neg_a, params)
        return hull(up, down, w_hi > 0, w_lo <= 0)

    def box_backup_step(self, lo, hi, W, params):
        """Both branches of the backup (move out, brake) in closed loop: one position range for
        both (it does not depend on the action), the motion ranges of the brake and of the
        move-out (`_car_out_range`), the branch every state of the box takes, or the hull of
        both where the box straddles the switch."""
        from dmps_jax.envs.robust import hull
        surely_out, surely_brake = self._box_backup_modes(lo, hi, params)
        nxt = self.dynamics(lo, self._brake(lo, params), params)   # its pose is replaced
        pos = self._car_position_range(lo, hi, params)
        brake = self._car_motion_range(lo, hi, lambda s: self._brake(s, params), params)
        ml, mh = hull(self._car_out_range(lo, hi, params), brake, ~surely_brake, ~surely_out)
        return self._box_out(nxt, nxt, jnp.concatenate([pos[0], ml]),
                             jnp.concatenate([pos[1], mh]), W)


#: the agent's robust mixin for each `dmps_jax.envs.dynamics.Kinematics` name
AGENT_ROBUST = {"point": PointRobust, "car": CarRobust}
