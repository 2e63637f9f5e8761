"""Return-based reward scaling for the learners.

The scaler is a ``torch.nn.Module`` so that its running statistics travel inside
``state_dict()``, as part of the learner's checkpoint. (The observation normaliser, a
:class:`prefdist.core.stats.RunningMeanStd` inside the policy's weights, is on the ground
floor: the reward nets use it too.)
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
import torch
from torch import nn

from prefdist.core.stats import RunningMeanStd

# Learner-side reward scaling (PPOConfig / TRPOConfig.reward_scale).
RewardScale = Literal["none", "return_std"]
REWARD_SCALES: tuple[str, ...] = get_args(RewardScale)


class ReturnScaler(nn.Module):
    """Divides rewards by a running std of the discounted return (as SB3's VecNormalize).

    Value targets then have a roughly constant scale whatever the task's reward units,
    which keeps the value loss and the learning rate meaningful. This is a learner-side
    choice and separate from the reward model's own normalisation of r̂ (paper, Sec. 2.2.1).
    Rewards are only scaled, never shifted: a shift would change which policies are optimal
    in tasks with episodes of varying length.
    """

    def __init__(self, gamma: float, epsilon: float = 1e-8):
        super().__init__()
        self.gamma = gamma
        self.epsilon = epsilon
        self.return_rms = RunningMeanStd(shape=())
        # Per-env discounted return so far; carried across batches because rollouts cut
        # episodes at arbitrary points.
        self.register_buffer("returns", torch.zeros(0, dtype=torch.float64))

    @torch.no_grad()
    def scale(self, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """Scale ``rewards`` of shape ``(T, n_envs)``; ``dones`` marks episode ends."""
        n_envs = rewards.shape[1]
        returns = self.returns.numpy().copy()
        if returns.shape != (n_envs,):
            returns = np.zeros(n_envs, dtype=np.float64)
        history = np.empty(rewards.shape, dtype=np.float64)
        for t in range(rewards.shape[0]):
            returns = returns * self.gamma + rewards[t]
            history[t] = returns
            returns = returns * (1.0 - dones[t])
        self.returns = torch.from_numpy(returns)
        self.return_rms.update(history.reshape(-1))
        std = float(np.sqrt(self.return_rms.var.item() + self.epsilon))
        return (rewards / std).astype(np.float32)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        # The per-env return buffer's shape depends on the number of envs; resize before
        # the default loader insists the shapes match.
        key = prefix + "returns"
        if key in state_dict:
            self.returns = torch.zeros_like(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
