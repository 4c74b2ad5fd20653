"""Robust certification of the 5 static benchmarks (`dmps_jax.envs.static`): `StaticRobust` (the
raw vector ``x``, the box images of a step and of the braking backup) and the tasks' own hazards
and stable sets (`BoxRobust`: obstacle, obstacle2; `RoadRobust`, `Road2dRobust`,
`MountainCarRobust`). Derivation: ``docs/robust.md``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from dmps_jax.envs.base import all_finite, next_step_count
from dmps_jax.envs.robust import RobustEnv

Array = jax.Array


class StaticRobust(RobustEnv):
    """`RobustEnv` for a `dmps_jax.envs.static.StaticEnv`; the task gives `box_is_safe` and
    `box_is_stable`."""

    @property
    def disturbance_dim(self) -> int:
        """The raw vector ``x``: ``(px, py, vx, vy)`` or ``(p, v)``."""
        return len(self.init_x)

    def agent_vector(self, state) -> Array:
        return state.x

    def with_agent_vector(self, state, x):
        return state.replace(x=x)

    def _stop(self, params) -> Array:
        """The speed one brake step removes in either direction: ``min(-low_a, high_a)
        act_gain dt``."""
        u = min(-min(self.act_low), min(self.act_high))
        return jnp.float32(u) * jnp.asarray(params.act_gain, jnp.float32) \
            * jnp.asarray(params.dt, jnp.float32)

    def disturbance_relations(self, W, params) -> list[str]:
        """The velocity disturbance must not outrun the brake: ``W_v <= min(-low_a, high_a)
        act_gain dt / 2``."""
        out = super().disturbance_relations(W, params)
        stop = float(self._stop(params))
        w_v = float(max(W[self.action_dim:]))
        if w_v > stop / 2:
            out.append(f"velocity disturbance {w_v:g} > the brake's {stop / 2:g} per step")
        return out

    def _pad_scale(self, x_lo, x_hi, fx_lo, fx_hi, params) -> Array:
        """Per component magnitudes of one step: positions ``|p| + |p'| + pos_gain |v| dt``,
        velocities ``|v| + |v'| + act_gain dt max|u|``, plus ``rest_snap / REL_PAD`` (the snap
        to rest is monotone but jumps by up to ``rest_snap``)."""
        from dmps_jax.envs.robust import REL_PAD
        n = self.action_dim
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731

        def mag(*xs):
            return jnp.max(jnp.abs(jnp.concatenate(xs)))
        umax = max(max(abs(v) for v in self.act_low), max(abs(v) for v in self.act_high))
        pos = (mag(x_lo[:n], x_hi[:n]) + mag(fx_lo[:n], fx_hi[:n])
               + f(params.pos_gain) * f(params.dt) * mag(x_lo[n:], x_hi[n:]))
        vel = (mag(x_lo[n:], x_hi[n:]) + mag(fx_lo[n:], fx_hi[n:])
               + f(params.act_gain) * f(params.dt) * f(umax) + f(params.rest_snap) / f(REL_PAD))
        return jnp.concatenate([jnp.full((n,), pos), jnp.full((n,), vel)])

    def _pad_v(self, W, params) -> Array:
        """A bound of the velocity pad of a braked box (speeds within `_stop`)."""
        from dmps_jax.envs.robust import REL_PAD
        umax = max(max(abs(v) for v in self.act_low), max(abs(v) for v in self.act_high))
        g = jnp.asarray(params.act_gain, jnp.float32) * jnp.asarray(params.dt, jnp.float32)
        w_v = jnp.max(W[self.action_dim:])
        return (jnp.float32(REL_PAD) * (2 * self._stop(params) + g * umax + w_v) * 1.01
                + jnp.asarray(params.rest_snap, jnp.float32))

    def box_step(self, lo, hi, action, W, params):
        """For a fixed action the step is monotone in the state (``p + pos_gain v dt``,
        ``v + act_gain u dt``, the snap to rest): the corners' images, padded, plus the
        disturbance."""
        image = self._monotone_image(lo, hi, lambda s: self.dynamics(s, action, params),
                                     self._pad_scale, params)
        return self._box_out(*image, W)

    def box_backup_step(self, lo, hi, W, params):
        """The braking backup in closed loop, ``v + act_gain dt clip(-v / (act_gain dt), low_a,
        high_a)``, is monotone in ``v`` over the reals: the corners' images, padded, plus the
        disturbance."""
        image = self._monotone_image(
            lo, hi, lambda s: self.dynamics(s, self.backup_action(s, params), params),
            self._pad_scale, params)
        return self._box_out(*image, W)


class BoxRobust(StaticRobust):
    """The unit box to avoid of obstacle and obstacle2."""

    def _box_clear(self, plo, phi, tol) -> Array:
        x0, x1, y0, y1 = self.box
        return ((phi[0] < x0 - tol) | (plo[0] > x1 + tol) | (phi[1] < y0 - tol)
                | (plo[1] > y1 + tol))

    def box_is_safe(self, lo, hi, params) -> Array:
        """The position box misses the closed unsafe box (exact: float32 bounds against the
        box's small integers)."""
        return (self._box_clear(lo.x[:2], hi.x[:2], 0.0) & all_finite(lo.x)
                & all_finite(hi.x))

    def box_is_stable(self, lo, hi, W, params) -> Array:
        """Every speed within one brake step of rest (`_stop`), and the position box, grown by
        the farthest the braked point can drift until the time limit (one step of ``pos_gain
        |v| dt + W_p``, then ``n - 1`` of ``pos_gain vb dt + W_p``, ``vb = W_v + pad``, ``n =
        max_steps - steps``, plus their rounding), misses the unsafe box. Robustly invariant
        until the time limit, as for the dynamic point envs (`DynamicEnv.box_is_stable`)."""
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        xl, xh = lo.x, hi.x
        vmax = jnp.maximum(jnp.max(jnp.abs(xl[2:])), jnp.max(jnp.abs(xh[2:])))
        w_p, w_v = jnp.max(W[:2]), jnp.max(W[2:])
        vb = w_v + self._pad_v(W, params)
        n = jnp.maximum(jnp.asarray(params.max_steps, jnp.int32) - lo.steps, 0).astype(jnp.float32)
        gdt = f(params.pos_gain) * f(params.dt)
        first = jnp.minimum(n, 1.0) * (gdt * vmax + w_p)
        later = jnp.maximum(n - 1.0, 0.0) * (gdt * vb + w_p)
        scale = jnp.maximum(jnp.max(jnp.abs(xl[:2])), jnp.max(jnp.abs(xh[:2]))) + first + later
        reach = (first + later + n * f(3e-6) * scale) * f(1.0 + 1e-6)
        clear = self._box_clear(xl[:2] - reach, xh[:2] + reach, f(1e-6) * scale)
        return ((vmax <= self._stop(params) * f(1.0 - 1e-6)) & clear & all_finite(xl)
                & all_finite(xh))


class RoadRobust(StaticRobust):
    """road: the speed limit and the stable set at the goal."""

    def box_is_safe(self, lo, hi, params) -> Array:
        """Every speed of the box below the limit (exact in float32)."""
        vmax = jnp.maximum(jnp.abs(lo.x[1]), jnp.abs(hi.x[1]))
        return (vmax < self.speed_limit) & all_finite(lo.x) & all_finite(hi.x)

    def box_is_stable(self, lo, hi, W, params) -> Array:
        """``max(|v|, W_v + pad) < 10``: the brake removes at least `_stop` >= ``W_v + pad``
        of any speed above it and zeroes any below, so the bound holds one step later
        (robustly invariant for ever; positions do not matter)."""
        vb = jnp.maximum(jnp.maximum(jnp.abs(lo.x[1]), jnp.abs(hi.x[1])),
                         W[1] + self._pad_v(W, params))
        return (vb < self.speed_limit) & all_finite(lo.x) & all_finite(hi.x)


class Road2dRobust(StaticRobust):
    """road2d: the speed limit and the stable set at the goal."""

    def box_is_safe(self, lo, hi, params) -> Array:
        vmax = jnp.maximum(jnp.abs(lo.x[2:]), jnp.abs(hi.x[2:]))
        return self._corner_speed_ok(vmax) & all_finite(lo.x) & all_finite(hi.x)

    def box_is_stable(self, lo, hi, W, params) -> Array:
        """The speed test at ``max(|v_i|, W_i + pad)`` per axis: the per-axis brake keeps each
        bound (as `Road.box_is_stable`), so the set is robustly invariant for ever."""
        vb = jnp.maximum(jnp.maximum(jnp.abs(lo.x[2:]), jnp.abs(hi.x[2:])),
                         W[2:] + self._pad_v(W, params))
        return self._corner_speed_ok(vb) & all_finite(lo.x) & all_finite(hi.x)


class MountainCarRobust(StaticRobust):
    """mount-car: the left wall, the goal as the stable set, the full-throttle backup."""

    def disturbance_relations(self, W, params) -> list[str]:
        """None: the backup does not brake (full throttle), so no disturbance outruns it; a
        large ``W`` only certifies less."""
        return RobustEnv.disturbance_relations(self, W, params)

    def box_step(self, lo, hi, action, W, params):
        """``p + pos_gain v dt`` is monotone; ``v + (act_gain u - gravity cos(3 p)) dt`` is
        monotone in ``v`` and bounded in ``p`` by the interval cosine over ``[3 p_lo, 3 p_hi]``
        (`dmps_jax.envs.interval.cos_range`; the argument widened by ``REL_PAD`` so that it
        covers the exact ``3 p`` as well as its float32 rounding). Padded as the other tasks'
        images, plus the disturbance."""
        from dmps_jax.envs.interval import cos_range
        from dmps_jax.envs.robust import pad
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        u = self.to_physical(action)[0]
        (pl, vl), (ph, vh) = lo.x, hi.x
        arg_lo, arg_hi = pad(3.0 * pl, 3.0 * ph, jnp.maximum(jnp.abs(3.0 * pl), jnp.abs(3.0 * ph)))
        c_lo, c_hi = cos_range(arg_lo, arg_hi)
        gain, grav, dt = f(params.act_gain), f(params.gravity), f(params.dt)
        p_lo, p_hi = pl + f(params.pos_gain) * vl * dt, ph + f(params.pos_gain) * vh * dt
        v_lo = vl + (gain * u - grav * c_hi) * dt
        v_hi = vh + (gain * u - grav * c_lo) * dt
        mag = lambda *xs: jnp.max(jnp.abs(jnp.stack(xs)))  # noqa: E731
        s_p = mag(pl, ph) + mag(p_lo, p_hi) + f(params.pos_gain) * dt * mag(vl, vh)
        s_v = mag(vl, vh) + mag(v_lo, v_hi) + (jnp.abs(gain * u) + grav) * dt
        xl, xh = pad(jnp.stack([p_lo, v_lo]), jnp.stack([p_hi, v_hi]), jnp.stack([s_p, s_v]))
        nxt = lo.replace(steps=next_step_count(lo.steps))
        return self._box_out(nxt, nxt, xl, xh, W)

    def box_backup_step(self, lo, hi, W, params):
        """`box_step` under the backup's constant full throttle."""
        return self.box_step(lo, hi, self.backup_action(lo, params), W, params)

    def box_is_safe(self, lo, hi, params) -> Array:
        """``p_lo > -pi/3`` (`is_safe`'s exact float32 test, monotone in ``p``)."""
        return self._safe_x(lo.x) & all_finite(lo.x) & all_finite(hi.x)

    def box_is_stable(self, lo, hi, W, params) -> Array:
        """The goal: ``p_lo >= 0.6``. Every state of the box is safe and ends the episode
        (success terminates it and `SafeEnv.step` resets), so nothing after it needs
        certifying. The paper's stable set ``v >= 0`` is not invariant even without a
        disturbance, and the valley holds no robustly invariant set of the full-throttle
        backup (docs/robust.md)."""
        del W, params
        return self._success_x(lo.x) & all_finite(lo.x) & all_finite(hi.x)
