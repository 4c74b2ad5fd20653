"""Constrained Policy Optimization (Achiam et al. 2017), after OmniSafe's ``CPO``
(``omnisafe/algorithms/on_policy/second_order/cpo.py``).

One actor step per update solves, in the parameter change ``d`` (``F`` the Fisher matrix of the
policy at the old parameters, damped; ``g`` the reward surrogate's gradient; ``b`` the cost
surrogate's gradient; ``c = J_C - cost_limit`` with ``J_C`` the mean episode cost)::

    max_d  g.d   s.t.   0.5 d.F.d <= target_kl   and   c + b.d <= 0

through its dual, with ``x = F^-1 g`` and ``p = F^-1 b`` by conjugate gradient and
``q = g.x, r = g.p, s = b.p`` (`cpo_direction`). Cases (OmniSafe's numbering):

- 4: ``b ~ 0`` and ``c < 0`` - no usable constraint: the TRPO step ``sqrt(2 delta / q) x``;
- 3: ``c < 0`` and the whole trust region satisfies the linearised constraint: the TRPO step;
- 2: ``c < 0`` but the constraint cuts the trust region; 1: ``c >= 0`` and the trust region
  still reaches the feasible half-space - both solve the dual for ``(lambda*, nu*)`` and step
  ``(x - nu* p) / lambda*``;
- 0: infeasible (the trust region lies wholly outside the feasible half-space): the recovery step
  ``-sqrt(2 delta / s) p``, the steepest decrease of the cost surrogate within the trust region.

Then a backtracking line search on ``step * decay^j`` accepts the first candidate with
``KL(old || new) <= target_kl``, a surrogate cost change ``<= max(-c, 0)`` and (cases 2-4) no
loss of surrogate reward; none accepted: no step. The critics then train as in PPO.

The dual is written for the maximisation above, with ``r = g.F^-1 b`` from the REWARD gradient:
``nu* = (lambda c + r)_+ / s``, ``f_a = -(A / lambda + B lambda) / 2 + r c / s``, the intervals
split at ``lambda = -r / c``; when that is <= 0 one interval is empty and the other is taken.
The paper states the dual for a minimisation (``g`` the loss gradient, so ``r`` of the opposite
sign); OmniSafe's code pairs the minimisation's formulas with ``r`` from the reward gradient,
which disagrees with the closed-form solution (``docs/learners.md``; the tests check ours against
it). The KL is summed over action dimensions (OmniSafe averages over them; equal for 1-D).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from dmps_jax.agents.on_policy import OnPolicy, OnPolicyState, UpdateInfo, gaussian_entropy, \
    gaussian_kl, gaussian_logp
from dmps_jax.agents.rollout import Rollout

_EPS = 1e-8   # OmniSafe's guard in every division of the dual


def conjugate_gradient(fvp, b, iters: int, residual_tol: float = 1e-10):
    """Approximate ``F^-1 b`` by ``iters`` conjugate-gradient steps (``fvp(v) = F v``, ``F``
    symmetric positive definite). ``b`` is one vector ``(n,)`` or a stack ``(k, n)`` solved at
    once (``fvp`` vmapped: one Fisher-product graph for all, which halves CPO's compile time).
    Returns ``(x, F x)`` (``F x`` tracked along the iterations, no extra product). Steps after a
    residual norm falls below ``residual_tol`` leave that solution unchanged (fixed shapes;
    OmniSafe's ``conjugate_gradients`` breaks there)."""
    single = b.ndim == 1
    B = b[None] if single else b
    apply = jax.vmap(fvp)
    dot = lambda u, v: jnp.sum(u * v, axis=-1)

    def body(_, carry):
        x, fx, r, p, rr, done = carry
        z = apply(p)
        alpha = (rr / jnp.where(done, 1.0, dot(p, z)))[:, None]
        rr_n = dot(r - alpha * z, r - alpha * z)
        beta = (rr_n / jnp.where(done, 1.0, rr))[:, None]
        keep = done[:, None]
        upd = lambda new, old: jnp.where(keep, old, new)
        r_n = r - alpha * z
        return (upd(x + alpha * p, x), upd(fx + alpha * z, fx), upd(r_n, r),
                upd(r_n + beta * p, p), jnp.where(done, rr, rr_n),
                done | (jnp.sqrt(rr_n) < residual_tol))

    rr0 = dot(B, B)
    x, fx, *_ = jax.lax.fori_loop(
        0, int(iters), body,
        (jnp.zeros_like(B), jnp.zeros_like(B), B, B, rr0, jnp.sqrt(rr0) < residual_tol))
    return (x[0], fx[0]) if single else (x, fx)


@struct.dataclass
class CPOStep:
    """The dual's quantities for one CPO step (scalars)."""

    case: jax.Array
    lambda_star: jax.Array
    nu_star: jax.Array
    q: jax.Array
    r: jax.Array
    s: jax.Array
    A: jax.Array
    B: jax.Array


def cpo_direction(fvp, g, b, c, target_kl: float, cg_iters: int):
    """CPO's step ``d`` (flat, the shape of ``g``) and its `CPOStep`: the maximiser of ``g.d``
    subject to ``0.5 d.F.d <= target_kl`` and ``c + b.d <= 0`` (or the recovery step when no
    ``d`` satisfies both). See the module docstring for the cases."""
    delta = jnp.float32(target_kl)
    c = jnp.asarray(c, jnp.float32)
    (x, p), (fx, _) = conjugate_gradient(fvp, jnp.stack([g, b]), cg_iters)
    q = jnp.dot(x, fx)
    r = jnp.dot(g, p)
    s = jnp.dot(b, p)
    A = q - r ** 2 / (s + _EPS)
    B = 2.0 * delta - c ** 2 / (s + _EPS)
    no_b = (jnp.dot(b, b) <= 1e-6) & (c < 0)
    case = jnp.where(no_b, 4, jnp.where(c < 0, jnp.where(B < 0, 3, 2),
                                        jnp.where(B >= 0, 1, 0))).astype(jnp.int32)

    # cases 3, 4: the TRPO step
    alpha = jnp.sqrt(2.0 * delta / (q + _EPS))
    d_trpo = alpha * x
    # cases 1, 2: the dual max_{lambda, nu >= 0} of
    #   -(q - 2 nu r + nu^2 s) / (2 lambda) + nu c - lambda delta,
    # maximised in nu by nu* = (lambda c + r)_+ / s; what is left is f_a on
    # Lambda_a = {lambda >= 0: lambda c + r > 0} (nu* > 0) and f_b on the rest, Lambda_b
    lam_a = jnp.sqrt(jnp.maximum(A / jnp.where(B > 0, B, 1.0), 0.0))
    lam_b = jnp.sqrt(jnp.maximum(q, 0.0) / (2.0 * delta))
    mid = -r / jnp.where(c == 0, _EPS, c)   # the boundary between Lambda_a and Lambda_b
    neg = c < 0
    # c < 0: Lambda_a = [0, mid), Lambda_b = [mid, inf); c >= 0: Lambda_a = (mid, inf),
    # Lambda_b = [0, mid]. One of them is empty or all of [0, inf) when mid <= 0.
    lam_a_star = jnp.where(neg, jnp.clip(lam_a, 0.0, mid), jnp.maximum(lam_a, mid))
    lam_b_star = jnp.where(neg, jnp.maximum(lam_b, mid), jnp.clip(lam_b, 0.0, mid))
    f_a = lambda lam: -0.5 * (A / (lam + _EPS) + B * lam) + r * c / (s + _EPS)
    f_b = lambda lam: -0.5 * (q / (lam + _EPS) + 2.0 * delta * lam)
    both = jnp.where(f_a(lam_a_star) >= f_b(lam_b_star), lam_a_star, lam_b_star)
    lam_dual = jnp.where(mid > 0, both, jnp.where(neg, lam_b, lam_a))
    nu_dual = jnp.maximum(lam_dual * c + r, 0.0) / (s + _EPS)
    d_dual = (x - nu_dual * p) / (lam_dual + _EPS)
    # case 0: recovery
    nu_rec = jnp.sqrt(2.0 * delta / (s + _EPS))
    d_rec = -nu_rec * p

    trpo, dual = case >= 3, (case == 1) | (case == 2)
    d = jnp.where(trpo, d_trpo, jnp.where(dual, d_dual, d_rec))
    lambda_star = jnp.where(trpo, 1.0 / (alpha + _EPS), jnp.where(dual, lam_dual, 0.0))
    nu_star = jnp.where(trpo, 0.0, jnp.where(dual, nu_dual, nu_rec))
    return d, CPOStep(case=case, lambda_star=lambda_star, nu_star=nu_star, q=q, r=r, s=s,
                      A=A, B=B)


def cpo_line_search(evaluate, direction, c, case, target_kl: float, steps: int, decay: float):
    """Backtracking on ``direction * decay^j``, ``j = 0 .. steps-1``; all candidates are
    evaluated at once (fixed shapes). ``evaluate(step) -> (reward_improvement, cost_change,
    kl)`` of the surrogate losses at ``theta_old + step``. Accepts the first candidate with a
    finite ``kl <= target_kl``, ``cost_change <= max(-c, 0)`` and, in cases 2-4,
    ``reward_improvement >= 0``. Returns ``(step, accepted j + 1 or 0 when none, (improvement,
    cost change, kl) of the accepted candidate, zeros when none)``."""
    fracs = jnp.float32(decay) ** jnp.arange(int(steps), dtype=jnp.float32)
    improve, cost_change, kl = jax.vmap(lambda f: evaluate(f * direction))(fracs)
    ok = (jnp.isfinite(kl) & jnp.isfinite(improve) & jnp.isfinite(cost_change)
          & (kl <= target_kl) & (cost_change <= jnp.maximum(-c, 0.0))
          & ~((case > 1) & (improve < 0)))
    any_ok = jnp.any(ok)
    first = jnp.argmax(ok)
    frac = jnp.where(any_ok, fracs[first], 0.0)
    taken = tuple(jnp.where(any_ok, v[first], 0.0) for v in (improve, cost_change, kl))
    return frac * direction, jnp.where(any_ok, first + 1, 0).astype(jnp.int32), taken


@dataclasses.dataclass(frozen=True)
class CPO(OnPolicy):
    """CPO; hyper-parameters from OmniSafe ``configs/on-policy/CPO.yaml`` (critic lr 1e-3,
    10 critic epochs of minibatches of 128, target_kl 0.01, cg 15 iterations with damping 0.1)
    and its ``_update_actor`` (line search 20 steps of factor 0.8)."""

    critic_lr: float = 1e-3
    update_epochs: int = 10
    minibatch_size: int = 128
    target_kl: float = 0.01
    cg_iters: int = 15
    cg_damping: float = 0.1
    line_search_steps: int = 20
    line_search_decay: float = 0.8

    def __post_init__(self):
        super().__post_init__()
        if not float(self.target_kl) > 0.0:
            raise ValueError(f"CPO: target_kl must be > 0, got {self.target_kl}")
        if int(self.cg_iters) < 1 or int(self.line_search_steps) < 1:
            raise ValueError("CPO: cg_iters and line_search_steps must be >= 1")
        if not float(self.cg_damping) >= 0.0:
            raise ValueError(f"CPO: cg_damping must be >= 0, got {self.cg_damping}")
        if not 0.0 < float(self.line_search_decay) < 1.0:
            raise ValueError(f"CPO: line_search_decay must be in (0, 1), "
                             f"got {self.line_search_decay}")

    def _actor_opt_init(self, actor):
        return None

    def update(self, state: OnPolicyState, rollout: Rollout, key):
        """One CPO update on a full rollout: ``(state, UpdateInfo)``."""
        batch = self._prepare(state, rollout)
        ep_cost, seen = self._episode_cost(state, rollout)
        c = ep_cost - self.cost_limit      # before any episode ended: J_C taken as 0
        obs, act, logp_old = batch["obs"], batch["action"], batch["logp"]
        theta0, unravel = ravel_pytree(state.actor)
        old_mean = jax.lax.stop_gradient(self.mean_apply(state.actor, obs))
        old_log_std = state.actor["log_std"]

        def ratio(theta):
            actor = unravel(theta)
            return jnp.exp(gaussian_logp(self.mean_apply(actor, obs), actor["log_std"], act)
                           - logp_old)

        loss_r = lambda th: -jnp.mean(ratio(th) * batch["adv_r"])
        loss_c = lambda th: jnp.mean(ratio(th) * batch["adv_c"])

        def kl(theta):
            actor = unravel(theta)
            return jnp.mean(gaussian_kl(old_mean, old_log_std, self.mean_apply(actor, obs),
                                        actor["log_std"]))

        kl_grad = jax.grad(kl)

        def fvp(v):
            return jax.jvp(kl_grad, (theta0,), (v,))[1] + self.cg_damping * v

        lr0, g_neg = jax.value_and_grad(loss_r)(theta0)
        lc0, b = jax.value_and_grad(loss_c)(theta0)
        direction, step = cpo_direction(fvp, -g_neg, b, c, self.target_kl, self.cg_iters)

        def evaluate(d):
            th = theta0 + d
            return lr0 - loss_r(th), loss_c(th) - lc0, kl(th)

        d, accept, (improve, _, kl_new) = cpo_line_search(
            evaluate, direction, c, step.case, self.target_kl, self.line_search_steps,
            self.line_search_decay)
        actor = unravel(theta0 + d)
        state = state.replace(actor=actor)
        n = obs.shape[0]

        def minibatch(s, idx):
            s, vloss, closs = self._critics_step(s, jax.tree_util.tree_map(lambda x: x[idx],
                                                                           batch))
            return s, (vloss, closs)

        def epoch(s, k):
            s, losses = jax.lax.scan(minibatch, s, self._minibatches(k, n))
            return s, jax.tree_util.tree_map(jnp.mean, losses)

        state, (vloss, closs) = jax.lax.scan(epoch, state,
                                             jax.random.split(key, self.update_epochs))
        info = UpdateInfo(
            actor_loss=lr0 - improve, value_loss=jnp.mean(vloss),
            cost_value_loss=jnp.mean(closs), kl=kl_new,
            entropy=gaussian_entropy(actor["log_std"]),
            epochs=jnp.int32(self.update_epochs), multiplier=jnp.float32(jnp.nan),
            ep_cost=ep_cost, cpo_case=step.case, accept_step=accept)
        return self._finish(state, rollout, ep_cost, seen), info
