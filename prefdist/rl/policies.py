"""Gaussian MLP policy with a separate value network and built-in observation normalisation.

The observation normaliser lives inside the module (its statistics are buffers), so
``get_weights()`` ships it with the network weights and an env-worker replica computes
exactly the actions the learner's policy would. Actions are sampled unbounded and clipped to
the action space only when they are sent to an env (:meth:`GaussianMlpPolicy.clip_actions`):
log-probabilities always refer to the unclipped sample, which keeps the likelihood-ratio
gradient of PPO and TRPO unbiased.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from prefdist.rl.normalization import RunningMeanStd

__all__ = ["GaussianMlpPolicy", "RunningMeanStd", "Weights"]

# ``{"version": int, "state": {name: np.ndarray}}``: plain Python and numpy, so Ray (or
# pickle) can ship it without importing torch on the receiving side's hot path.
Weights = dict[str, Any]


def _mlp(in_dim: int, hidden_sizes: Sequence[int], out_dim: int, out_gain: float) -> nn.Sequential:
    """Tanh MLP with orthogonal init (as in the PPO/TRPO reference code): sqrt(2) gains on
    hidden layers, a chosen gain on the output so the initial policy mean is ~0 and the
    initial value ~0."""
    layers: list[nn.Module] = []
    last = in_dim
    for size in hidden_sizes:
        linear = nn.Linear(last, size)
        nn.init.orthogonal_(linear.weight, gain=float(np.sqrt(2)))
        nn.init.zeros_(linear.bias)
        layers += [linear, nn.Tanh()]
        last = size
    out = nn.Linear(last, out_dim)
    nn.init.orthogonal_(out.weight, gain=out_gain)
    nn.init.zeros_(out.bias)
    layers.append(out)
    return nn.Sequential(*layers)


class GaussianMlpPolicy(nn.Module):
    """obs → N(mean(obs), diag(exp(log_std))) with a state-independent ``log_std``, plus V(obs).

    Policy and value function are separate MLPs (no shared trunk), so TRPO's trust region
    constrains exactly the policy's parameters and fitting the value function cannot move
    the policy. ``version`` is the weight sequence number: learners increment it on every
    update and :meth:`set_weights` ignores broadcasts older than what it holds.
    """

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        hidden_sizes: Sequence[int] = (64, 64),
        log_std_init: float = 0.0,
        normalize_obs: bool = True,
        seed: int | None = None,
    ):
        super().__init__()
        if not isinstance(observation_space, gym.spaces.Box):
            raise ValueError(
                f"GaussianMlpPolicy needs a gymnasium Box observation space, got "
                f"{observation_space!r}; wrap discrete/dict observations into a Box first"
            )
        if not isinstance(action_space, gym.spaces.Box):
            raise ValueError(
                f"GaussianMlpPolicy needs a gymnasium Box action space (continuous control), "
                f"got {action_space!r}"
            )
        self.obs_shape = tuple(observation_space.shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.act_dim = int(np.prod(action_space.shape))
        self.action_shape = tuple(action_space.shape)
        self.action_low = np.asarray(action_space.low, dtype=np.float32).reshape(-1)
        self.action_high = np.asarray(action_space.high, dtype=np.float32).reshape(-1)
        self.normalize_obs = normalize_obs
        self.version = 0

        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.obs_rms = RunningMeanStd(shape=(self.obs_dim,))
            self.pi_net = _mlp(self.obs_dim, hidden_sizes, self.act_dim, out_gain=0.01)
            self.log_std = nn.Parameter(torch.full((self.act_dim,), float(log_std_init)))
            self.vf_net = _mlp(self.obs_dim, hidden_sizes, 1, out_gain=1.0)

    # --- torch side (learners) -------------------------------------------------------

    def _features(self, obs: torch.Tensor) -> torch.Tensor:
        obs = obs.reshape(obs.shape[0], self.obs_dim).to(torch.float32)
        return self.obs_rms.normalize(obs) if self.normalize_obs else obs

    def distribution(self, obs: torch.Tensor) -> Normal:
        """Action distribution for a batch of raw (unnormalised) observations."""
        mean = self.pi_net(self._features(obs))
        return Normal(mean, self.log_std.exp().expand_as(mean))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """V(obs) for a batch of raw observations, shape ``(batch,)``."""
        return self.vf_net(self._features(obs)).squeeze(-1)

    def evaluate(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log_prob, entropy, value) of unclipped ``actions``, each of shape ``(batch,)``."""
        dist = self.distribution(obs)
        log_prob = dist.log_prob(actions.reshape(actions.shape[0], self.act_dim)).sum(-1)
        return log_prob, dist.entropy().sum(-1), self.value(obs)

    def policy_parameters(self) -> list[nn.Parameter]:
        """The parameters that define the action distribution (TRPO's trust region)."""
        return [*self.pi_net.parameters(), self.log_std]

    def value_parameters(self) -> list[nn.Parameter]:
        return list(self.vf_net.parameters())

    # --- numpy side (env workers) ----------------------------------------------------

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched actions for ``obs`` of shape ``(n, *obs_shape)``.

        Returns unclipped ``actions`` ``(n, act_dim)``, their ``log_probs`` ``(n,)`` and
        ``values`` ``(n,)``. ``deterministic`` returns the mean (for evaluation). Sampling
        draws from ``generator`` when given, so each collector owns its randomness and a
        seeded run does not depend on who else touched torch's global RNG.
        """
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        if obs_t.ndim != len(self.obs_shape) + 1 or tuple(obs_t.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"act() takes a batch of observations of shape (n, *{self.obs_shape}), "
                f"got {tuple(obs_t.shape)}"
            )
        dist = self.distribution(obs_t)
        if deterministic:
            actions = dist.mean
        else:
            noise = torch.randn(dist.mean.shape, generator=generator)
            actions = dist.mean + dist.stddev * noise
        log_probs = dist.log_prob(actions).sum(-1)
        values = self.value(obs_t)
        return actions.numpy(), log_probs.numpy(), values.numpy()

    @torch.no_grad()
    def predict_values(self, obs: np.ndarray) -> np.ndarray:
        """V(obs) as numpy, for bootstrapping from final observations."""
        return self.value(torch.as_tensor(np.asarray(obs), dtype=torch.float32)).numpy()

    def clip_actions(self, actions: np.ndarray) -> np.ndarray:
        """Actions as the env should receive them: clipped to the bounds, in the space's shape."""
        clipped = np.clip(actions, self.action_low, self.action_high)
        return clipped.reshape(clipped.shape[0], *self.action_shape)

    # --- weight broadcast --------------------------------------------------------------

    def get_weights(self) -> Weights:
        """All weights (networks, log-std and normaliser statistics) as numpy, with version."""
        return {
            "version": int(self.version),
            "state": {k: v.detach().cpu().numpy().copy() for k, v in self.state_dict().items()},
        }

    def set_weights(self, weights: Mapping[str, Any]) -> bool:
        """Load a broadcast from :meth:`get_weights`; returns False (and changes nothing) if
        its version is older than the one held, since broadcasts may arrive out of order."""
        version = int(weights["version"])
        if version < self.version:
            return False
        state = {k: torch.as_tensor(np.asarray(v)) for k, v in weights["state"].items()}
        self.load_state_dict(state, strict=True)
        self.version = version
        return True
