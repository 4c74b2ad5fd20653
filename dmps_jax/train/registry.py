"""Where a `TrainConfig` becomes parts: the learner with its storage, the shield, the planner.

``LEARNERS[name](config, env) -> (learner, storage)`` builds a `dmps_jax.agents.learner.Learner`
and the `Storage` it keeps its experience in (the trainer receives both; it never builds a
buffer itself). Adding a learner is one line here (plus its module and its config section).
``make_shield(config)`` / ``make_planner(config)`` build the `dmps_jax.shield.protocol` shield
and, for DMPS, its planner; ``make_actor_check(config)`` the check of the actor's own action
that ``trigger_penalty_on = "proposal+actor"`` asks for.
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
        unsafe_penalty=config.td3_unsafe_penalty if config.shield == "none" else None,
        bootstrap_timeouts=config.bootstrap_timeouts)
    return learner, ReplayStorage(config.buffer_size)


def build_on_policy(config, env):
    """PPO (``ppo``), PPO-Lagrangian (``ppo-lag``) or CPO (``cpo``) on ``num_envs`` envs per
    seed with a rollout of ``update_every`` steps; hyper-parameters the config leaves at None
    are the learner's own defaults. PPO's actor learning rate decays linearly to 0 over the
    run's updates (OmniSafe's ``linear_lr_decay``)."""
    import dataclasses

    from dmps_jax.agents.cpo import CPO
    from dmps_jax.agents.ppo import PPO, OnPolicyLearner
    from dmps_jax.train.config import ON_POLICY_FIELDS

    cls = CPO if config.learner == "cpo" else PPO
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for field, name in ON_POLICY_FIELDS.items():
        value = getattr(config, field)
        if value is None:
            continue
        if name not in names:
            raise ValueError(f"{field}: {config.learner} has no {name}")
        kwargs[name] = value
    if cls is PPO:
        kwargs.update(lagrangian=config.learner == "ppo-lag",
                      total_updates=config.total_steps // config.update_every)
    algo = cls(obs_dim=env.obs_dim, action_dim=env.action_dim, hidden=tuple(config.hidden),
               gamma=config.gamma, **kwargs)
    learner = OnPolicyLearner(algo=algo, num_envs=config.num_envs,
                              num_steps=config.update_every, warmup_steps=config.warmup_steps)
    return learner, learner.storage()


LEARNERS = {
    "td3": build_td3,
    "ppo": build_on_policy,
    "ppo-lag": build_on_policy,
    "cpo": build_on_policy,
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
    return _planner_of(config)


def _planner_of(config):
    """The planner of ``config``'s planner fields, whatever its shield."""
    if config.planner == "shooting":
        from dmps_jax.shield.planners.shooting import ShootingPlanner
        return ShootingPlanner(horizon=config.planner_horizon,
                               num_candidates=config.planner_candidates,
                               num_iters=config.planner_iters, gamma=config.gamma)
    from dmps_jax.shield.planners.mcts import MCTSPlanner
    return MCTSPlanner(branch_factor=config.planner_candidates, num_iters=config.planner_iters,
                       path_len=config.planner_horizon, gamma=config.gamma)


def make_actor_check(config):
    """The check the trainer also runs on the deterministic actor's action when
    ``config.trigger_penalty_on == "proposal+actor"`` (the MPS shield with the config's
    continuous-time and disturbance settings, whose trigger flag is all that is read); None
    otherwise."""
    if config.trigger_penalty_on != "proposal+actor":
        return None
    return protocol.make_shield("mps", None, None, config.continuous,
                                config.disturbance or None)


def make_shield(config, shield: str | None = None, planner=None):
    """The training and evaluation shield of ``config`` with all its options: its planner for
    dmps, the planner slots, continuous time and the disturbance. ``shield`` (a name) replaces
    ``config.shield`` and nothing else: the certification options stay (the ``none`` shield
    has none), a dmps shield gets the config's planner (and its slots only if the config's own
    shield is dmps). ``planner`` replaces the dmps planner. E.g. a robust dmps run evaluated
    with ``shield="mps"`` gets the robust MPS shield, not the plain one."""
    name = config.shield if shield is None else shield
    if name == "dmps" and planner is None:
        planner = _planner_of(config)
    slots = (config.planner_slots or None) if config.shield == "dmps" else None
    return protocol.make_shield(name, planner, slots, config.continuous,
                                config.disturbance or None)
