"""Running statistics for observation normalisation and return-based reward scaling.

Both are ``torch.nn.Module`` buffers so that they travel inside ``state_dict()``: the
observation normaliser is part of the policy's weights (a worker replica must normalise
exactly as the learner does, or its actions come from a different policy), and the return
scaler is part of the learner's checkpoint.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
import torch
from torch import nn

# Learner-side reward scaling (PPOConfig / TRPOConfig.reward_scale).
RewardScale = Literal["none", "return_std"]
REWARD_SCALES: tuple[str, ...] = get_args(RewardScale)


class RunningMeanStd(nn.Module):
    """Mean and variance of a stream of vectors, merged batch by batch.

    Uses Chan et al.'s parallel update, which combines a batch's moments with the running
    ones exactly, so the result does not depend on how the stream was split into batches
    (up to floating point) and stays stable over millions of samples. Statistics are kept
    in float64; ``count`` starts at a tiny epsilon so the first merge is well defined and
    the initial state (mean 0, var 1) is the identity transform.
    """

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4, clip: float = 10.0):
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(epsilon, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: np.ndarray | torch.Tensor) -> None:
        """Merge a batch ``x`` of shape ``(batch, *shape)`` into the running moments."""
        x = torch.as_tensor(x, dtype=torch.float64).reshape(-1, *self.mean.shape)
        if x.shape[0] == 0:
            return
        batch_mean = x.mean(dim=0)
        batch_var = x.var(dim=0, unbiased=False)
        batch_count = x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + batch_count
        new_mean = self.mean + delta * batch_count / total
        m2 = (
            self.var * self.count
            + batch_var * batch_count
            + delta**2 * self.count * batch_count / total
        )
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / std``, clipped to ``±clip`` so one outlier cannot saturate a layer."""
        mean = self.mean.to(x.dtype)
        std = torch.sqrt(self.var + 1e-8).to(x.dtype)
        return torch.clamp((x - mean) / std, -self.clip, self.clip)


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
