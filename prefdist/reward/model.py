"""The learned reward r̂: an ensemble of predictors, each normalised independently, averaged.

This is what env workers evaluate on every step and what the reward-model service publishes.
It holds no training state (that is :class:`prefdist.reward.fitting.RewardFitter`'s), so a
worker replica is just this object with weights loaded from a broadcast.

The nets compute on ``device``; everything in and out is numpy (weights too), so a snapshot
taken on a GPU loads into a replica on a CPU and the reverse.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from prefdist.core.devices import resolve_device, to_device
from prefdist.reward.nets import RewardEnsembleNet, build_reward_nets


@dataclass(frozen=True)
class RewardNetSpec:
    """Everything needed to rebuild the nets on another process (a worker, a resume)."""

    obs_space: gym.Space
    act_space: gym.Space
    members: int = 3
    kind: str = "auto"
    dropout: float | None = None
    use_actions: bool = True
    target_std: float = 1.0  # paper: 1 for MuJoCo, 0.05 for Atari
    normalise: bool = True
    # Running normalisation statistics forget old data at this many samples, so they track
    # members whose outputs drift as they train.
    norm_horizon: int = 100_000


class RewardModel:
    """r̂(o, a) = mean over members of ``target_std * (raw_m - mean_m) / std_m``, computed
    on ``device`` (a device setting such as "cuda", or a ``torch.device``)."""

    def __init__(self, spec: RewardNetSpec, seed: int | None = None,
                 device: str | torch.device = "cpu") -> None:
        if spec.target_std <= 0:
            raise ValueError(f"target_std must be positive, got {spec.target_std}")
        self.spec = spec
        self.device = resolve_device(device, "reward_device")
        if seed is not None:
            torch.manual_seed(seed)
        # Initialised on the CPU from the seed, then moved: the same nets on every device.
        self.nets: RewardEnsembleNet = build_reward_nets(
            spec.obs_space, spec.act_space, spec.kind, spec.members, spec.dropout,
            spec.use_actions,
        )
        if self.device.type != "cpu":
            self.nets.to(self.device)
        self.nets.eval()
        self.norm_mean = np.zeros(spec.members)
        self.norm_var = np.ones(spec.members)
        self.norm_count = 0.0
        # Bumped by whoever publishes new weights; receivers ignore anything not newer.
        self.version = 0

    @property
    def members(self) -> int:
        return self.spec.members

    # -- evaluation ---------------------------------------------------------------------------
    @torch.no_grad()
    def raw_rewards(self, obs: np.ndarray, acts: np.ndarray, chunk: int = 65_536) -> np.ndarray:
        """Un-normalised per-member rewards ``(members, *lead)`` in eval mode (numpy, on the
        CPU, wherever the nets compute: chunks of the inputs cross to the device in turn)."""
        obs_t, acts_t = torch.as_tensor(np.asarray(obs)), torch.as_tensor(np.asarray(acts))
        lead = self.nets.inputs.lead_shape(obs_t, acts_t)
        flat_obs = obs_t.reshape(-1, *obs_t.shape[len(lead) :])
        flat_acts = acts_t.reshape(-1, *acts_t.shape[len(lead) :])
        device = self.device
        outs = [
            self.nets(to_device(flat_obs[i : i + chunk], device),
                      to_device(flat_acts[i : i + chunk], device)).cpu()
            for i in range(0, len(flat_obs), chunk)
        ]
        return torch.cat(outs, dim=1).reshape(self.members, *lead).numpy()

    def _normalise(self, raw: np.ndarray) -> np.ndarray:
        if not self.spec.normalise:
            return raw
        shape = (self.members,) + (1,) * (raw.ndim - 1)
        std = np.sqrt(self.norm_var + 1e-8).reshape(shape)
        return self.spec.target_std * (raw - self.norm_mean.reshape(shape)) / std

    def member_rewards(self, obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
        """Normalised per-member rewards ``(members, *lead)``."""
        return self._normalise(self.raw_rewards(obs, acts))

    def predict(self, obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
        """r̂ for a batch of steps: shape ``lead`` (float32)."""
        return self.member_rewards(obs, acts).mean(axis=0).astype(np.float32)

    def segment_returns(self, obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
        """Raw per-member summed rewards of segments ``(n, k, ...)``: shape ``(members, n)``."""
        return self.raw_rewards(obs, acts).sum(axis=-1)

    # -- normalisation ------------------------------------------------------------------------
    def update_normalisation(self, obs: np.ndarray, acts: np.ndarray, reset: bool = False) -> None:
        """Merge each member's output statistics on a batch of steps into its running ones
        (Chan et al.'s parallel update). ``reset`` starts afresh, e.g. after a fit round."""
        raw = self.raw_rewards(obs, acts).reshape(self.members, -1).astype(np.float64)
        n = raw.shape[1]
        if n == 0:
            raise ValueError("cannot update reward normalisation from an empty batch")
        mean, var = raw.mean(axis=1), raw.var(axis=1)
        if reset or self.norm_count == 0:
            self.norm_mean, self.norm_var, self.norm_count = mean, var, float(n)
        else:
            total = self.norm_count + n
            delta = mean - self.norm_mean
            m2 = self.norm_var * self.norm_count + var * n + delta**2 * self.norm_count * n / total
            self.norm_mean = self.norm_mean + delta * n / total
            self.norm_var = m2 / total
            self.norm_count = min(total, float(self.spec.norm_horizon))

    def new_version(self) -> int:
        """Mark the weights as changed (after a fit round); receivers of the next snapshot
        take it over the one they hold. Returns the new version."""
        self.version += 1
        return self.version

    # -- weights ------------------------------------------------------------------------------
    def get_weights(self) -> dict[str, Any]:
        """A picklable snapshot (numpy arrays) for broadcasts and checkpoints."""
        return {
            "version": self.version,
            "nets": {k: v.detach().cpu().numpy().copy() for k, v in self.nets.state_dict().items()},
            "norm_mean": self.norm_mean.copy(),
            "norm_var": self.norm_var.copy(),
            "norm_count": self.norm_count,
        }

    def set_weights(self, weights: Mapping[str, Any]) -> bool:
        """Load a snapshot unless it is older than what we have; returns whether it loaded.
        Its numpy arrays are copied to this model's device."""
        if int(weights["version"]) < self.version:
            return False
        state = {k: torch.as_tensor(v) for k, v in weights["nets"].items()}
        self.nets.load_state_dict(state)
        self.norm_mean = np.asarray(weights["norm_mean"], dtype=np.float64).copy()
        self.norm_var = np.asarray(weights["norm_var"], dtype=np.float64).copy()
        self.norm_count = float(weights["norm_count"])
        self.version = int(weights["version"])
        return True
