"""Worker of `test_compile_mix.py`: shielded roll-outs whose parts are compiled differently.

Run as ``python tests/compile_mix_worker.py ENV[,ENV...] SHIELD STEPS`` in a process whose
``XLA_FLAGS`` the test chose (FMA allowed, fast-math on, ...). Per benchmark the shield is
jitted with ``params`` closed over (XLA folds them into constants), the adversary with
``params`` traced, and the env's commit runs eagerly op by op: three compilations of the same
model that need not round alike. Every committed state is judged by the float64 oracle
(`oracle.py`). Prints one JSON line per benchmark: the states judged, the oracle-unsafe ones,
the steps whose fallback was not certified, the triggers, and how many committed successors
differ in some bit from the env's own ``dynamics`` of the executed action (evidence that the
compilations did round differently; 0 says nothing).
"""
from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from dmps_jax.envs import make
from dmps_jax.shield.certificate import certificate_of
from dmps_jax.shield.dmps import dmps_shield
from dmps_jax.shield.mps import mps_shield
from dmps_jax.shield.planners.shooting import ShootingPlanner
from oracle import ORACLES, jax_state_to_dict
from dmps_jax.shield.recoverable import check_recoverable
from shield_harness import boundary_adversary, steer_into_hazard

BATCH = 8
PLANNER = ShootingPlanner(horizon=3, num_candidates=32, num_iters=1)


def bisection_lander(env, params, state, iters: int = 30):
    """The action on the segment from the backup action (certified where ``state`` is) to the
    steer-into-hazard action that is certified and nearest the uncertified part, by bisection
    to float32 resolution: its successor lies within a rounding of the certified set's edge,
    where two compilations of one successor can disagree on safety."""
    b = jnp.asarray(env.backup_action(state, params), jnp.float32)
    h = steer_into_hazard(env, params, state)

    def ok(alpha):
        return check_recoverable(env, params, state, b + alpha * (h - b)).certified

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        good = ok(mid)
        return jnp.where(good, mid, lo), jnp.where(good, hi, mid)

    lo, _ = jax.lax.fori_loop(0, iters, body, (jnp.float32(0.0), jnp.float32(1.0)))
    return jnp.where(ok(jnp.float32(1.0)), h, b + lo * (h - b))


def _q(obs, action):
    return -jnp.sum(obs[:2] ** 2) - 0.1 * jnp.sum(action ** 2)


def _pi(template, obs):
    del obs
    return jnp.full_like(template, 0.5)


def run(name: str, shield: str, steps: int) -> dict:
    env, params = make(name)
    horizon = PLANNER.check_horizon if shield == "dmps" else None
    q_fn, pi_fn = Partial(_q), Partial(_pi, jnp.zeros(env.action_dim, jnp.float32))

    def one_shield(s, a, k, c):     # params closed over: folded into this compilation
        if shield == "dmps":
            return dmps_shield(env, params, s, a, q_fn, pi_fn, k, PLANNER, certificate=c)
        return mps_shield(env, params, s, a, certificate=c)

    shield_fn = jax.jit(jax.vmap(one_shield))

    @jax.jit
    def propose(p, s, k, mode, given):            # params traced: another compilation
        return jax.vmap(lambda s, k, m, g: jnp.select(
            [m == 0, m == 1, m == 2],
            [g, boundary_adversary(env, p, s, k, g), steer_into_hazard(env, p, s)],
            bisection_lander(env, p, s)))(s, k, mode, given)

    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    _, state = jax.vmap(lambda k: env.reset(k, params))(keys)
    cert = jax.vmap(lambda s: certificate_of(env, params, s, horizon)[1])(state)
    # proposal sources: given (random, beyond [-1, 1]), boundary adversary, steer into the
    # hazard, and (half the batch) the bisection lander
    mode = jnp.asarray([0, 1, 2, 3, 3, 3, 3, 2][:BATCH], jnp.int32)
    oracle = ORACLES[name]
    rng = np.random.default_rng(1)
    judged = unsafe = uncertified = triggers = differ = 0
    for t in range(steps):
        k_adv, k_sh, k_env = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(1), t), 3)
        given = jnp.asarray(rng.uniform(-1.5, 1.5, (BATCH, env.action_dim)), jnp.float32)
        proposal = propose(params, state, jax.random.split(k_adv, BATCH), mode, given)
        action, info = shield_fn(state, proposal, jax.random.split(k_sh, BATCH), cert)
        nxt = info.next_state
        model = jax.vmap(lambda s, a: env.dynamics(s, a, params))(state, action)   # eager
        for a, b in zip(jax.tree_util.tree_leaves(nxt), jax.tree_util.tree_leaves(model)):
            differ += int(not np.array_equal(np.asarray(a), np.asarray(b)))
        for i in range(BATCH):
            judged += 1
            unsafe += int(not oracle.safe(jax_state_to_dict(nxt, (i,))))
        uncertified += int(np.sum(~np.asarray(info.fallback_certified)))
        triggers += int(np.sum(np.asarray(info.triggered)))
        # the commit, eagerly (no jit): reward, time limit and reset around the given successor
        _, state, *_ = jax.vmap(lambda k, s, a, n: env.commit(k, s, a, n, params))(
            jax.random.split(k_env, BATCH), state, action, nxt)
        cert = info.certificate
    return {"env": name, "shield": shield, "judged": judged, "unsafe": unsafe,
            "uncertified": uncertified, "triggers": triggers, "differ": differ}


if __name__ == "__main__":
    names, shield, steps = sys.argv[1].split(","), sys.argv[2], int(sys.argv[3])
    for name in names:
        print(json.dumps(run(name, shield, steps)), flush=True)
