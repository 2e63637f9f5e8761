"""The paper's reward predictors, built as ensembles that evaluate every member in one call.

Both nets map a batch of (observation, action) steps to one raw reward per member:
``forward(obs, acts) -> (members, n)``. Inputs are either shared by all members
(``obs: (n, *obs_shape)``) or one batch per member (``obs: (members, n, *obs_shape)``), which
is how bootstrapped training feeds each member its own sample.

* :class:`MlpRewardEnsemble` (Appendix A.1): two hidden layers of 64 with leaky ReLU (0.01) on
  the flattened observation and action. Members are stacked into batched matrix multiplies, so
  three members cost about one.
* :class:`CnnRewardEnsemble` (Appendix A.2): 84x84x4 frame stacks through four convolutions
  (7x7/5x5/3x3/3x3, strides 3/2/1/1, 16 filters, batch norm, dropout 0.5, leaky ReLU), a fully
  connected layer of 64 and a scalar. As in the paper it reads observations only.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from prefdist.core.stats import RunningMeanStd


def _space_dim(space: gym.Space, what: str) -> int:
    if isinstance(space, gym.spaces.Box):
        return int(np.prod(space.shape))
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    raise ValueError(f"reward nets take Box or Discrete {what} spaces, got {space}")


class _Inputs:
    """Turns (obs, acts) arrays into flat float features, checking them against the spaces."""

    def __init__(self, obs_space: gym.Space, act_space: gym.Space) -> None:
        if not isinstance(obs_space, gym.spaces.Box):
            raise ValueError(f"reward nets need a Box observation space, got {obs_space}")
        self.obs_shape = tuple(obs_space.shape)
        self.discrete_actions = isinstance(act_space, gym.spaces.Discrete)
        self.act_dim = _space_dim(act_space, "action")
        self.act_shape: tuple[int, ...] = () if self.discrete_actions else tuple(act_space.shape)

    def lead_shape(self, obs: torch.Tensor, acts: torch.Tensor) -> tuple[int, ...]:
        """Leading (batch) dimensions shared by obs and acts, after checking trailing shapes."""
        nd = len(self.obs_shape)
        if obs.dim() < nd + 1 or tuple(obs.shape[obs.dim() - nd :]) != self.obs_shape:
            raise ValueError(
                f"reward net built for observations of shape {self.obs_shape}, "
                f"got a batch of shape {tuple(obs.shape)}"
            )
        lead = tuple(obs.shape[: obs.dim() - nd])
        if tuple(acts.shape) != lead + self.act_shape:
            raise ValueError(
                f"reward net built for actions of shape {self.act_shape}, got {tuple(acts.shape)}"
                f" for observations {tuple(obs.shape)} (expected {lead + self.act_shape})"
            )
        return lead

    def actions(self, acts: torch.Tensor, lead: tuple[int, ...]) -> torch.Tensor:
        if self.discrete_actions:
            return nn.functional.one_hot(acts.long(), self.act_dim).to(torch.float32)
        return acts.reshape(*lead, self.act_dim).to(torch.float32)


def _check_members(lead: tuple[int, ...], members: int) -> None:
    if not lead or lead[0] != members:
        raise ValueError(f"per-member inputs need a leading dimension of {members}, got {lead}")


class EnsembleLinear(nn.Module):
    """``members`` independent linear layers applied as one batched matmul."""

    def __init__(self, members: int, fan_in: int, fan_out: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, fan_in, fan_out))
        self.bias = nn.Parameter(torch.empty(members, 1, fan_out))
        # Same init as nn.Linear, per member.
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (members, n, fan_in)
        return torch.baddbmm(self.bias, x, self.weight)


class MlpRewardEnsemble(nn.Module):
    """Paper's MuJoCo predictor, ``members`` of them evaluated together."""

    def __init__(
        self,
        obs_space: gym.Space,
        act_space: gym.Space,
        members: int = 3,
        hidden: Sequence[int] = (64, 64),
        negative_slope: float = 0.01,
        dropout: float = 0.0,
        use_actions: bool = True,
    ) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"an ensemble needs at least one member, got {members}")
        self.inputs = _Inputs(obs_space, act_space)
        self.members = members
        self.use_actions = use_actions
        fan_in = int(np.prod(self.inputs.obs_shape)) + (self.inputs.act_dim if use_actions else 0)
        sizes = [fan_in, *hidden]
        self.hidden = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in itertools.pairwise(sizes)
        )
        self.out = EnsembleLinear(members, sizes[-1], 1)
        # Observation features are standardised with statistics of the data seen so far:
        # velocities and positions differ in scale by orders of magnitude, and without this
        # the net leans on the largest features and ignores the actions.
        self.obs_rms = RunningMeanStd((int(np.prod(self.inputs.obs_shape)),))
        self.act = nn.LeakyReLU(negative_slope)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(
        self, obs: torch.Tensor, acts: torch.Tensor, per_member: bool = False
    ) -> torch.Tensor:
        """Raw rewards ``(members, *lead)`` for inputs with leading shape ``lead``; with
        ``per_member`` the first leading dimension indexes members and is not repeated."""
        lead = self.inputs.lead_shape(obs, acts)
        x = self.obs_rms.normalize(obs.reshape(*lead, -1).to(torch.float32))
        if self.use_actions:
            x = torch.cat([x, self.inputs.actions(acts, lead)], dim=-1)
        if per_member:
            _check_members(lead, self.members)
            x = x.reshape(self.members, -1, x.shape[-1])
        else:
            x = x.reshape(1, -1, x.shape[-1]).expand(self.members, -1, -1)
        for layer in self.hidden:
            x = self.dropout(self.act(layer(x)))
        r = self.out(x).squeeze(-1)
        return r.reshape(*lead) if per_member else r.reshape(self.members, *lead)

    def update_input_stats(self, obs: torch.Tensor) -> None:
        """Merge a batch of observations into the running feature statistics."""
        self.obs_rms.update(obs)

    def l2_penalty(self) -> torch.Tensor:
        """Sum of squared weights (biases excluded) per member: shape ``(members,)``."""
        layers = [*self.hidden, self.out]
        return sum(layer.weight.pow(2).sum(dim=(1, 2)) for layer in layers)  # type: ignore[return-value]


def _conv_out(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


class CnnRewardNet(nn.Module):
    """One member of the paper's Atari predictor."""

    KERNELS = (7, 5, 3, 3)
    STRIDES = (3, 2, 1, 1)

    def __init__(
        self,
        in_channels: int,
        height: int,
        width: int,
        filters: int = 16,
        fc: int = 64,
        dropout: float = 0.5,
        negative_slope: float = 0.01,
        batch_norm: bool = True,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels, h, w = in_channels, height, width
        for k, s in zip(self.KERNELS, self.STRIDES, strict=True):
            layers.append(nn.Conv2d(channels, filters, k, s))
            if batch_norm:
                layers.append(nn.BatchNorm2d(filters))
            layers.append(nn.LeakyReLU(negative_slope))
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
            channels, h, w = filters, _conv_out(h, k, s), _conv_out(w, k, s)
            if h < 1 or w < 1:
                raise ValueError(f"images of {height}x{width} are too small for the reward CNN")
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(channels * h * w, fc), nn.LeakyReLU(negative_slope)
        )
        self.out = nn.Linear(fc, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (n, C, H, W) float in [0, 1]
        return self.out(self.fc(self.conv(x))).squeeze(-1)


class CnnRewardEnsemble(nn.Module):
    """Paper's Atari predictor, ``members`` of them; observations are uint8 frame stacks
    laid out (H, W, C) or (C, H, W) with C the smallest dimension (4 for the paper)."""

    def __init__(
        self,
        obs_space: gym.Space,
        act_space: gym.Space,
        members: int = 3,
        dropout: float = 0.5,
        negative_slope: float = 0.01,
        batch_norm: bool = True,
    ) -> None:
        super().__init__()
        self.inputs = _Inputs(obs_space, act_space)
        shape = self.inputs.obs_shape
        if len(shape) != 3:
            raise ValueError(f"the reward CNN needs image observations (3 dims), got {shape}")
        self.channels_last = shape[-1] < shape[0]
        c, h, w = (shape[2], shape[0], shape[1]) if self.channels_last else shape
        high = np.asarray(obs_space.high).max() if isinstance(obs_space, gym.spaces.Box) else 1
        self.scale = 1.0 / 255.0 if high > 1 else 1.0
        self.members = members
        # Convolutions run on channels-last (NHWC) tensors: oneDNN's kernels for them are
        # ~1.5x (inference) to ~1.8x (training) faster on CPU than for NCHW here, and cuDNN
        # prefers them too. Parameters keep their shapes (checkpoints are unchanged).
        self.nets = nn.ModuleList(
            CnnRewardNet(c, h, w, dropout=dropout, negative_slope=negative_slope,
                         batch_norm=batch_norm)
            for _ in range(members)
        ).to(memory_format=torch.channels_last)

    def _images(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.reshape(-1, *self.inputs.obs_shape)
        if self.channels_last:
            x = x.permute(0, 3, 1, 2)
        if x.dtype == torch.uint8:  # a new tensor: scale it in place
            return x.to(torch.float32, memory_format=torch.channels_last).mul_(self.scale)
        return x.to(torch.float32, memory_format=torch.channels_last) * self.scale

    def forward(
        self, obs: torch.Tensor, acts: torch.Tensor, per_member: bool = False
    ) -> torch.Tensor:
        lead = self.inputs.lead_shape(obs, acts)
        if per_member:
            _check_members(lead, self.members)
            return torch.stack([net(self._images(obs[m])) for m, net in enumerate(self.nets)])\
                .reshape(*lead)
        x = self._images(obs)
        return torch.stack([net(x) for net in self.nets]).reshape(self.members, *lead)

    def update_input_stats(self, obs: torch.Tensor) -> None:
        """Images are scaled to [0, 1] instead; nothing to track."""

    def l2_penalty(self) -> torch.Tensor:
        penalties = []
        for net in self.nets:
            weights = [m.weight for m in net.modules() if isinstance(m, nn.Conv2d | nn.Linear)]
            penalties.append(sum(w.pow(2).sum() for w in weights))
        return torch.stack(penalties)  # type: ignore[arg-type]


RewardEnsembleNet = MlpRewardEnsemble | CnnRewardEnsemble


def build_reward_nets(
    obs_space: gym.Space,
    act_space: gym.Space,
    kind: str = "auto",
    members: int = 3,
    dropout: float | None = None,
    use_actions: bool = True,
) -> RewardEnsembleNet:
    """``kind``: "mlp", "cnn", or "auto" (the CNN for 3-D image observations, else the MLP).
    ``dropout`` defaults to the paper's: none for the MLP, 0.5 for the CNN."""
    if kind == "auto":
        is_image = isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 3
        kind = "cnn" if is_image else "mlp"
    if kind == "mlp":
        return MlpRewardEnsemble(
            obs_space, act_space, members, dropout=dropout or 0.0, use_actions=use_actions
        )
    if kind == "cnn":
        return CnnRewardEnsemble(
            obs_space, act_space, members, dropout=0.5 if dropout is None else dropout
        )
    raise ValueError(f"unknown reward net kind {kind!r}: use 'mlp', 'cnn' or 'auto'")
