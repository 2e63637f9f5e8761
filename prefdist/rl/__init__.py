"""Learners and policies: PPO and TRPO on Gaussian MLP policies, A2C on categorical MLP and
CNN policies (Atari), each a :class:`prefdist.rl.registry.Learner`, fed by a rollout
collector whose rewards come only from a reward source (the reward model, or the true reward
for the baseline)."""

from prefdist.rl.buffers import RolloutBatch, compute_gae
from prefdist.rl.normalization import ReturnScaler
from prefdist.rl.policies import GaussianMlpPolicy
from prefdist.rl.ppo import PPO, PPOConfig
from prefdist.rl.rollout import (
    EpisodeStats,
    ModelReward,
    RewardSource,
    RolloutCollector,
    TrueReward,
)
from prefdist.rl.trpo import TRPO, TRPOConfig, conjugate_gradient

__all__ = [
    "PPO",
    "TRPO",
    "EpisodeStats",
    "GaussianMlpPolicy",
    "ModelReward",
    "PPOConfig",
    "ReturnScaler",
    "RewardSource",
    "RolloutBatch",
    "RolloutCollector",
    "TRPOConfig",
    "TrueReward",
    "compute_gae",
    "conjugate_gradient",
]
