"""DMPS planners: the shared contract (`PlanInfo`) and the batched shooting planner.

``plan(env, params, state, q_fn, pi_fn, key) -> (action, PlanInfo)`` is the method every planner
shares (see `dmps_jax.shield.planners.types`); the JAX MCTS planner lives in
`dmps_jax.shield.planners.mcts` (import it from there).
"""
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.planners.types import PlanInfo

__all__ = ["PlanInfo", "ShootingPlanner"]
