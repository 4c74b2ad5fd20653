"""Where a `TrainConfig` becomes parts: the learner with its storage, the shield, the planner.

``LEARNERS[name](config, env) -> (learner, storage)`` builds a `dmps_jax.agents.learner.Learner`
and the `Storage` it keeps its experience in (the trainer receives both; it never builds a
buffer itself). Adding a learner is one line here (plus its module and its config section).
``make_shield(config)`` / ``make_planner(config)`` build the `dmps_jax.shield.protocol` shield
and, for DMPS, its planner.
"""
from __future__ import annotations

from dmps_jax.agents.buffer import ReplayStorage
from dmps_jax.agents.noise import ExplorationNoise
from dmps_jax.agents.td3 import TD3, TD3Learner
from dmps_jax.shield import protocol


def build_td3(config, env):
    """TD3 with a replay buffer of ``buffer_size`` transitions; the unsafe-step penalty only
    when unshielded (the paper's TD3 baseline), the trigger penalty only matters when shielded."""
    td3 = TD3(obs_dim=env.obs_dim, action_dim=env.action_dim, hidden=tuple(config.hidden),
              actor_lr=config.actor_lr, critic_lr=config.critic_lr, gamma=config.gamma,
              tau=config.tau, policy_delay=config.policy_delay,
              target_noise=config.target_noise, target_noise_clip=config.target_noise_clip)
    noise = ExplorationNoise(config.exploration, config.exploration_sigma, config.ou_theta,
                             config.ou_dt)
    learner = TD3Learner(
        td3=td3, noise=noise, batch_size=config.batch_size, update_every=config.update_every,
        warmup_steps=config.warmup_steps, trigger_penalty=config.trigger_penalty,
        unsafe_penalty=config.td3_unsafe_penalty if config.shield == "none" else None)
    return learner, ReplayStorage(config.buffer_size)


LEARNERS = {
    "td3": build_td3,
}


def make_learner(config, env):
    """``(learner, storage)`` for ``config.learner``."""
    if config.learner not in LEARNERS:
        raise ValueError(f"learner must be one of {', '.join(LEARNERS)}, got {config.learner!r}")
    return LEARNERS[config.learner](config, env)


def make_planner(config):
    """The DMPS planner a config describes (None unless ``config.shield == "dmps"``)."""
    if config.shield != "dmps":
        return None
    if config.planner == "shooting":
        from dmps_jax.shield.planners.shooting import ShootingPlanner
        return ShootingPlanner(horizon=config.planner_horizon,
                               num_candidates=config.planner_candidates,
                               num_iters=config.planner_iters, gamma=config.gamma)
    from dmps_jax.shield.planners.mcts import MCTSPlanner
    return MCTSPlanner(branch_factor=config.planner_candidates, num_iters=config.planner_iters,
                       path_len=config.planner_horizon, gamma=config.gamma)


def make_shield(config):
    """The training and evaluation shield of ``config`` (with its planner for dmps)."""
    return protocol.make_shield(config.shield, make_planner(config))
