"""The critic health check (issue 24): the critic's values against the task's largest return.

``return_bound(env, params)`` is an upper bound on any discounted return the task can pay from
any state, so on any true action value (``None`` where no bound is derived: road, mount-car):

- distance-reward tasks (obstacle, obstacle2, road2d: ``norm(p - goal) - norm(p' - goal)`` per
  step, ``success_bonus`` alone on success): the distance terms telescope and, discounted,
  sum to at most the start distance ``d0`` (``sum_t g^t (d_t - d_{t+1}) = d_0 - sum_{t>=1}
  (g^{t-1} - g^t) d_t <= d_0``), and the bonus is paid once: ``bonus + D``, ``D`` the largest
  goal distance an episode can reach: the start's plus ``sqrt(n)`` times the farthest one
  component can move in ``max_steps`` steps from the start velocity at full acceleration
  (obstacle2: 4.24 + 1.41 x 20.1, bound 62.7);
- the dynamic tasks (gates, obstacles: ``rew_factor (norm p - norm p') - step_cost``, the bonus
  on success): ``bonus + rew_factor (init_dist + sqrt(2) max_vel dt max_steps)``, the farthest
  an episode can take the agent from the goal at the origin. Loose (84.7 on the point gates),
  but sound.

``critic_bound(config, env, params)`` is the bound a TD3-family run is checked against: the
config's ``critic_bound`` where the user set one, else ``return_bound``. ``exceedances(rows,
bound)`` lists the chunks of a run's ``metrics/train.jsonl`` whose critic value is above it:
``learner.q_max`` (TD3's largest Q1 / Q2 of the update phases' batches) where the run logged
it, else ``-learner.actor_loss`` (the mean Q1(s, pi(s)) of the batch, a lower estimate of the
largest value). The runner marks each new row (``critic_over_bound``), warns at the first
such chunk of a session, counts them in the summary and draws ``plots/critic_health.png``
(`dmps_jax.train.curves.plot_critic_health`); ``python -m experiments.critic_health RUN``
prints them for any run folder, older ones included.
"""
from __future__ import annotations

import math
from typing import Any, Iterable


def return_bound(env: Any, params: Any) -> float | None:
    """An upper bound on the discounted return from any state (see the module docstring), or
    None where this module derives none."""
    from dmps_jax.envs.dynamics import DynamicEnv
    from dmps_jax.envs.static import Obstacle, Obstacle2, Road2d
    if isinstance(env, (Obstacle, Obstacle2, Road2d)):
        n, T, dt = len(env.target), int(params.max_steps), float(params.dt)
        p0, v0 = env.init_x[:n], env.init_x[n:]
        u_max = max(abs(float(u)) for u in tuple(env.act_low) + tuple(env.act_high))
        dv = float(params.act_gain) * u_max * dt                  # speed gained per step
        move = float(params.pos_gain) * dt * (max(abs(float(v)) for v in v0) * T
                                              + dv * T * (T + 1) / 2)
        start = math.hypot(*(float(t) - float(p) for t, p in zip(env.target, p0)))
        return float(params.success_bonus) + start + math.sqrt(n) * move
    if isinstance(env, DynamicEnv):
        reach = float(params.init_dist) + math.sqrt(2.0) * float(params.max_vel) \
            * float(params.dt) * int(params.max_steps)
        return float(params.success_bonus) + float(params.rew_factor) * reach
    return None


def critic_value(row: dict) -> tuple[float | None, str]:
    """``(value, name)`` of a train.jsonl row: ``q_max`` if logged, else ``-actor_loss``."""
    learner = row.get("learner") or {}
    if learner.get("q_max") is not None:
        return float(learner["q_max"]), "q_max"
    if learner.get("actor_loss") is not None:
        return -float(learner["actor_loss"]), "mean_q_pi"
    return None, ""


def exceedances(rows: Iterable[dict], bound: float | None) -> list[dict]:
    """``[{"step", "seed", "value", "name"}]`` for the rows whose critic value exceeds
    ``bound`` (none when ``bound`` is None)."""
    out = []
    if bound is None:
        return out
    for row in rows:
        if over_bound(row, bound):
            value, name = critic_value(row)
            out.append(dict(step=row.get("step"), seed=row.get("seed"), value=value, name=name))
    return out


def critic_bound(config, env: Any = None, params: Any = None) -> dict | None:
    """``{"bound", "source"}`` for a TD3-family run (``config.learner == "td3"``: its critic
    values are Q values): ``config.critic_bound`` (source ``"config"``) where set, else the
    task's `return_bound` (source ``"env"``); None for another learner or a task without a
    bound. ``env`` / ``params``: the run's (default: the registry's benchmark ``config.env``;
    no bound for an env outside the registry unless the config sets one)."""
    if config.learner != "td3":
        return None
    if getattr(config, "critic_bound", None) is not None:
        return dict(bound=float(config.critic_bound), source="config")
    if env is None:
        from dmps_jax.envs.registry import make
        try:
            env, params = make(config.env)
        except ValueError:
            return None
    bound = return_bound(env, params)
    return None if bound is None else dict(bound=float(bound), source="env")


def bound_name(health: dict) -> str:
    """What a `critic_bound` / `critic_health` record's bound is, for a line or a legend."""
    return ("the configured critic_bound" if health.get("source") == "config"
            else "the task's return bound")


def over_bound(row: dict, bound: float) -> bool:
    """Whether a train.jsonl row's critic value (`critic_value`) is above ``bound``."""
    value, _ = critic_value(row)
    return value is not None and value > bound


def critic_health(config, rows: Iterable[dict], env: Any = None, params: Any = None
                  ) -> dict | None:
    """The check for a run's summary: ``{"bound", "source", "chunks", "chunks_over", "first",
    "largest"}`` with the bound of `critic_bound` (None where it gives none)."""
    found = critic_bound(config, env, params)
    if found is None:
        return None
    rows = list(rows)
    over = exceedances(rows, found["bound"])
    return dict(**found, chunks=len(rows), chunks_over=len(over),
                first=over[0] if over else None,
                largest=max(over, key=lambda r: r["value"]) if over else None)
