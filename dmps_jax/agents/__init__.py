"""Learners (`learner.Learner` contract): TD3 (networks, pure updates, replay buffer, exploration
noise), PPO / PPO-Lagrangian and CPO (on-policy rollouts)."""
from dmps_jax.agents.buffer import ReplayBuffer, add, init_buffer, sample
from dmps_jax.agents.networks import Actor, ActorApply, Critic, CriticApply, first_critic, twin_q
from dmps_jax.agents.noise import ExplorationNoise
from dmps_jax.agents.td3 import TD3, TD3State

__all__ = [
    "TD3", "TD3State", "Actor", "ActorApply", "Critic", "CriticApply", "ExplorationNoise",
    "ReplayBuffer", "add", "first_critic", "init_buffer", "sample", "twin_q",
]
