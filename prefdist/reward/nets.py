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
from typing import Any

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


# The memory layout the reward CNN computes in (see CnnRewardEnsemble).
MEMORY_FORMAT = torch.channels_last


def _conv_out(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


class _MaskedScale(torch.autograd.Function):
    """``x * mask`` whose backward is ``grad * mask``: dropout's product, with the mask made
    outside (no autograd graph of its own) and kept for the backward."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(mask)
        return x * mask

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        (mask,) = ctx.saved_tensors
        return grad * mask, None


class ByteDropout(nn.Dropout):
    """:class:`torch.nn.Dropout` whose mask comes from random bytes when ``p`` is a multiple
    of 1/256 (the paper's 0.5 is): a byte per element compared with ``256 p``, instead of
    ``bernoulli_``'s double-precision draw per element, which on CPU took a fifth of a reward
    CNN fit step. The same distribution (each element kept with probability exactly
    ``1 - p``, scaled by ``1 / (1 - p)``); other ``p`` fall back to ``nn.Dropout``. The mask
    has the input's memory format (channels-last here), so the products stay fast."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        threshold = self.p * 256
        if not self.training or self.p == 0:
            return x
        if self.p >= 1 or threshold != int(threshold):
            return super().forward(x)
        draws = torch.empty_like(x, dtype=torch.uint8).random_(0, 256)
        mask = (draws >= int(threshold)).to(x.dtype).mul_(1.0 / (1.0 - self.p))
        return _MaskedScale.apply(x, mask)


class CnnRewardNet(nn.Module):
    """One member of the paper's Atari predictor.

    ``input_scale`` multiplies the input (1/255 for uint8 frames); it is folded into the first
    convolution's weights rather than applied to the (large) input. In eval mode each batch
    norm is folded into the convolution before it, and activations are applied in place.
    """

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
        input_scale: float = 1.0,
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
                layers.append(ByteDropout(dropout))
            channels, h, w = filters, _conv_out(h, k, s), _conv_out(w, k, s)
            if h < 1 or w < 1:
                raise ValueError(f"images of {height}x{width} are too small for the reward CNN")
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Sequential(
            nn.Flatten(), nn.Linear(channels * h * w, fc), nn.LeakyReLU(negative_slope)
        )
        self.out = nn.Linear(fc, 1)
        self.negative_slope = negative_slope
        self.input_scale = input_scale

    def blocks(self) -> list[tuple[nn.Conv2d, nn.BatchNorm2d | None, list[nn.Module]]]:
        """Each convolution with its batch norm (if any) and the layers after them."""
        out: list[tuple[nn.Conv2d, nn.BatchNorm2d | None, list[nn.Module]]] = []
        for layer in self.conv:
            if isinstance(layer, nn.Conv2d):
                out.append((layer, None, []))
            elif isinstance(layer, nn.BatchNorm2d) and out[-1][1] is None and not out[-1][2]:
                out[-1] = (out[-1][0], layer, [])
            else:
                out[-1][2].append(layer)
        return out

    def folded(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Convolution ``index``'s weight and bias with its eval-mode batch norm (and, for the
        first, the input scale) folded in: ``bn(conv(s x)) == conv'(x)``."""
        conv, bn, _ = self.blocks()[index]
        weight = conv.weight * self.input_scale if index == 0 else conv.weight
        bias = conv.bias if conv.bias is not None else torch.zeros_like(weight[:, 0, 0, 0])
        if bn is not None:
            assert bn.running_mean is not None and bn.running_var is not None
            gain = torch.rsqrt(bn.running_var + bn.eps)
            if bn.weight is not None:
                gain = gain * bn.weight
            shift = bn.bias if bn.bias is not None else torch.zeros_like(gain)
            weight = weight * gain.reshape(-1, 1, 1, 1)
            bias = (bias - bn.running_mean) * gain + shift
        # The input's layout: a weight in another one costs oneDNN a reorder per call.
        return weight.contiguous(memory_format=MEMORY_FORMAT), bias

    def forward(self, x: torch.Tensor, first: torch.Tensor | None = None,
                folds: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> torch.Tensor:
        """``x``: (n, C, H, W) float, unscaled. ``first``: the first convolution's output
        (batch norm included, eval mode), when the caller computed it (shared inputs).
        ``folds``: every convolution's :meth:`folded` weights (eval mode), when the caller
        already made them for a batch it feeds in chunks."""
        blocks = self.blocks()
        if self.training:
            for i, (conv, bn, rest) in enumerate(blocks):
                weight = conv.weight * self.input_scale if i == 0 else conv.weight
                x = nn.functional.conv2d(x, weight, conv.bias, conv.stride)
                if bn is not None:
                    x = bn(x)
                for layer in rest:
                    x = layer(x)
        else:
            for i, (conv, _, rest) in enumerate(blocks):
                if i == 0 and first is not None:
                    x = first
                else:
                    weight, bias = folds[i] if folds is not None else self.folded(i)
                    x = nn.functional.conv2d(x, weight, bias, conv.stride)
                for layer in rest:  # eval: leaky ReLUs (in place), dropout is the identity
                    if isinstance(layer, nn.LeakyReLU):
                        x = nn.functional.leaky_relu(x, layer.negative_slope, inplace=True)
        return self.out(self.fc(x)).squeeze(-1)


class CnnRewardEnsemble(nn.Module):
    """Paper's Atari predictor, ``members`` of them; observations are uint8 frame stacks
    laid out (H, W, C) or (C, H, W) with C the smallest dimension (4 for the paper).

    How it is made fast on CPU (``tools/bench/reward_cnn.py``; docs/benchmarks.md): the nets
    compute channels-last; dropout masks come from random bytes (:class:`ByteDropout`); the
    input's 1/255 is folded into the first convolution. In eval mode (predictions, the fit's
    evaluation pass) batch norms are folded into their convolutions, the members' first
    convolutions run as one on the shared input, and batches go through in chunks of
    ``EVAL_CHUNK`` stacks on a CPU, whose activations stay in cache (per stack, 2,000 at once ran at
    half the speed of 64).
    """

    EVAL_CHUNK = 64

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
        self.hwc_input = shape[-1] < shape[0]
        c, h, w = (shape[2], shape[0], shape[1]) if self.hwc_input else shape
        high = np.asarray(obs_space.high).max() if isinstance(obs_space, gym.spaces.Box) else 1
        self.scale = 1.0 / 255.0 if high > 1 else 1.0
        self.members = members
        # Convolutions run on channels-last (NHWC) tensors: oneDNN's kernels for them are
        # ~1.5x (inference) to ~1.8x (training) faster on CPU than for NCHW here, and cuDNN
        # prefers them too. Parameters keep their shapes (checkpoints are unchanged).
        self.nets = nn.ModuleList(
            CnnRewardNet(c, h, w, dropout=dropout, negative_slope=negative_slope,
                         batch_norm=batch_norm, input_scale=self.scale)
            for _ in range(members)
        ).to(memory_format=MEMORY_FORMAT)

    def _images(self, obs: torch.Tensor) -> torch.Tensor:
        """Unscaled float images (n, C, H, W) laid out channels-last (the nets scale)."""
        x = obs.reshape(-1, *self.inputs.obs_shape)
        if self.hwc_input:
            x = x.permute(0, 3, 1, 2)
        # Converting first and then reordering is twice as fast as both in one call.
        return x.to(torch.float32).contiguous(memory_format=MEMORY_FORMAT)

    def _shared_first(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
                      ) -> list[torch.Tensor]:
        """Eval mode, one input for all members: every member's first convolution (its batch
        norm folded in; ``weight``/``bias`` all members' concatenated) as one convolution
        with all their filters, split back per member. One pass over the input instead of
        one per member (the first layer is two thirds of the net's arithmetic)."""
        conv = self.nets[0].conv[0]  # type: ignore[index]
        out = nn.functional.conv2d(x, weight, bias, conv.stride)
        return [part.contiguous(memory_format=MEMORY_FORMAT)
                for part in out.split(weight.shape[0] // self.members, dim=1)]

    def forward(
        self, obs: torch.Tensor, acts: torch.Tensor, per_member: bool = False
    ) -> torch.Tensor:
        lead = self.inputs.lead_shape(obs, acts)
        if per_member:
            _check_members(lead, self.members)
            return torch.stack([net(self._images(obs[m])) for m, net in enumerate(self.nets)])\
                .reshape(*lead)
        if self.training:
            x = self._images(obs)
            return torch.stack([net(x) for net in self.nets]).reshape(self.members, *lead)
        flat = obs.reshape(-1, *self.inputs.obs_shape)
        # Chunks keep a CPU's caches warm; a GPU wants the whole batch.
        chunk = self.EVAL_CHUNK if flat.device.type == "cpu" else max(1, len(flat))
        # Batch norms folded into their convolutions once for the whole batch.
        folds = [[net.folded(i) for i in range(len(net.blocks()))]  # type: ignore[operator]
                 for net in self.nets]
        first_weight = torch.cat([f[0][0] for f in folds]).contiguous(memory_format=MEMORY_FORMAT)
        first_bias = torch.cat([f[0][1] for f in folds])
        outs = []
        for i in range(0, len(flat), chunk):
            x = self._images(flat[i : i + chunk])
            firsts = self._shared_first(x, first_weight, first_bias)
            outs.append(torch.stack([net(x, first, f) for net, first, f
                                     in zip(self.nets, firsts, folds, strict=True)]))
        if not outs:
            return torch.zeros((self.members, *lead))
        return torch.cat(outs, dim=1).reshape(self.members, *lead)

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
