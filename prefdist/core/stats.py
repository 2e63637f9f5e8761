"""Running statistics: the mean and variance of a stream, kept as ``torch.nn.Module`` buffers
so that they travel inside ``state_dict()`` (a policy's observation normaliser, the reward
nets' input normaliser, the learner's return scaler).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class RunningMeanStd(nn.Module):
    """Mean and variance of a stream of vectors, merged batch by batch.

    Uses Chan et al.'s parallel update, which combines a batch's moments with the running
    ones exactly, so the result does not depend on how the stream was split into batches
    (up to floating point) and stays stable over millions of samples. Statistics are kept
    in float64; ``count`` starts at a tiny epsilon so the first merge is well defined and
    the initial state (mean 0, var 1) is the identity transform.
    """

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4,
                 clip: float = 10.0) -> None:
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(epsilon, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: np.ndarray | torch.Tensor) -> None:
        """Merge a batch ``x`` of shape ``(batch, *shape)`` into the running moments."""
        # On the statistics' device, wherever the batch was: a normaliser inside a policy or
        # a reward net on a GPU takes numpy batches from the CPU.
        x = torch.as_tensor(x, dtype=torch.float64, device=self.mean.device).reshape(
            -1, *self.mean.shape)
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
