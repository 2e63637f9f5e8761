"""Policies with a value function: Gaussian for continuous control, categorical for discrete.

* :class:`GaussianMlpPolicy` (MuJoCo, PPO/TRPO): separate policy and value MLPs and a
  built-in observation normaliser.
* :class:`CategoricalMlpPolicy` (vector observations, ``Discrete`` actions, e.g. CartPole):
  the same two MLPs with a softmax over the actions.
* :class:`CategoricalCnnPolicy` (Atari, A2C): the Nature-DQN torso shared by a policy and a
  value head, on uint8 frame stacks laid out as the reward CNN reads them.

All share the interface the collector and learners use: ``act`` (numpy in, numpy out, for env
workers), ``evaluate`` / ``value`` (torch, for learners), ``predict_values``,
``clip_actions``, ``update_obs_stats`` and the weight broadcast ``get_weights`` /
``set_weights``. Pick one for a pair of spaces with :func:`make_policy`.

The observation normaliser lives inside the module (its statistics are buffers), so
``get_weights()`` ships it with the network weights and an env-worker replica computes
exactly the actions the learner's policy would. Gaussian actions are sampled unbounded and
clipped to the action space only when they are sent to an env
(:meth:`GaussianMlpPolicy.clip_actions`): log-probabilities always refer to the unclipped
sample, which keeps the likelihood-ratio gradient of PPO and TRPO unbiased. Discrete actions
are int64 indices of shape ``(n,)`` and need no clipping.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical, Normal

from prefdist.core.devices import to_device
from prefdist.core.stats import RunningMeanStd

__all__ = [
    "CategoricalCnnPolicy",
    "CategoricalMlpPolicy",
    "GaussianMlpPolicy",
    "Policy",
    "Weights",
    "make_policy",
]

# ``{"version": int, "state": {name: np.ndarray}}``: plain Python and numpy, so Ray (or
# pickle) can ship it without importing torch on the receiving side's hot path.
Weights = dict[str, Any]


def _orthogonal(layer: nn.Linear | nn.Conv2d, gain: float) -> nn.Linear | nn.Conv2d:
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


def _mlp(in_dim: int, hidden_sizes: Sequence[int], out_dim: int, out_gain: float) -> nn.Sequential:
    """Tanh MLP with orthogonal init (as in the PPO/TRPO reference code): sqrt(2) gains on
    hidden layers, a chosen gain on the output so the initial policy mean is ~0 and the
    initial value ~0."""
    layers: list[nn.Module] = []
    last = in_dim
    for size in hidden_sizes:
        layers += [_orthogonal(nn.Linear(last, size), float(np.sqrt(2))), nn.Tanh()]
        last = size
    layers.append(_orthogonal(nn.Linear(last, out_dim), out_gain))
    return nn.Sequential(*layers)


def _check_batch(obs: torch.Tensor, obs_shape: tuple[int, ...]) -> None:
    if obs.ndim != len(obs_shape) + 1 or tuple(obs.shape[1:]) != obs_shape:
        raise ValueError(
            f"act() takes a batch of observations of shape (n, *{obs_shape}), "
            f"got {tuple(obs.shape)}"
        )


def _as_tensor(obs: np.ndarray, device: torch.device) -> torch.Tensor:
    """Observations as a tensor of their own dtype on ``device``: uint8 frames are converted
    to float only inside the network, after batching, which keeps them 4x smaller until
    then (across to a GPU too)."""
    return to_device(obs, device)


class _WeightBroadcast(nn.Module):
    """Versioned weight export and import, shared by every policy.

    ``version`` is the weight sequence number: learners increment it on every update and
    :meth:`set_weights` ignores broadcasts older than what it holds.
    """

    version: int

    @property
    def device(self) -> torch.device:
        """Where this policy computes (``policy.to(device)`` moves it). ``act`` and
        ``predict_values`` take and return numpy whatever it is; learners move their batches
        here."""
        return next(self.parameters()).device

    def get_weights(self) -> Weights:
        """All weights (networks and any normaliser statistics) as numpy, with version."""
        return {
            "version": int(self.version),
            "state": {k: v.detach().cpu().numpy().copy() for k, v in self.state_dict().items()},
        }

    def set_weights(self, weights: Mapping[str, Any]) -> bool:
        """Load a broadcast from :meth:`get_weights`; returns False (and changes nothing) if
        its version is older than the one held, since broadcasts may arrive out of order.
        The numpy arrays are copied to wherever this policy's tensors are."""
        version = int(weights["version"])
        if version < self.version:
            return False
        state = {k: torch.as_tensor(np.asarray(v)) for k, v in weights["state"].items()}
        self.load_state_dict(state, strict=True)
        self.version = version
        return True


class GaussianMlpPolicy(_WeightBroadcast):
    """obs → N(mean(obs), diag(exp(log_std))) with a state-independent ``log_std``, plus V(obs).

    Policy and value function are separate MLPs (no shared trunk), so TRPO's trust region
    constrains exactly the policy's parameters and fitting the value function cannot move
    the policy.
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
        obs_t = to_device(np.asarray(obs), self.device, torch.float32)
        _check_batch(obs_t, self.obs_shape)
        dist = self.distribution(obs_t)
        if deterministic:
            actions = dist.mean
        else:
            # Drawn on the CPU from the collector's generator whatever the device, so a
            # seeded rollout samples the same noise on every device.
            noise = torch.randn(dist.mean.shape, generator=generator)
            actions = dist.mean + dist.stddev * noise.to(obs_t.device)
        log_probs = dist.log_prob(actions).sum(-1)
        values = self.value(obs_t)
        return actions.cpu().numpy(), log_probs.cpu().numpy(), values.cpu().numpy()

    @torch.no_grad()
    def predict_values(self, obs: np.ndarray) -> np.ndarray:
        """V(obs) as numpy, for bootstrapping from final observations."""
        return self.value(to_device(np.asarray(obs), self.device, torch.float32)).cpu().numpy()

    def clip_actions(self, actions: np.ndarray) -> np.ndarray:
        """Actions as the env should receive them: clipped to the bounds, in the space's shape."""
        clipped = np.clip(actions, self.action_low, self.action_high)
        return clipped.reshape(clipped.shape[0], *self.action_shape)

    def update_obs_stats(self, obs: np.ndarray) -> None:
        """Merge a batch of observations into the normaliser (learners call this after a
        step, so the step itself used the normalisation the batch was collected with)."""
        if self.normalize_obs:
            self.obs_rms.update(np.asarray(obs).reshape(-1, self.obs_dim))


class _CategoricalPolicy(_WeightBroadcast):
    """What the two categorical policies share: a softmax over ``n_actions`` from the logits
    and value that a subclass's :meth:`forward` computes in one pass.

    Actions are int64 indices: ``act`` returns them as ``(n,)``, ``evaluate`` takes ``(n,)``
    (any integer or integral float dtype), and ``clip_actions`` only fixes the dtype.
    """

    obs_shape: tuple[int, ...]
    n_actions: int
    # A discrete action is a scalar index: the collector stores (T, N) actions, which is
    # also what the reward nets take for a Discrete action space (they one-hot it).
    action_shape: tuple[int, ...] = ()

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits ``(batch, n_actions)``, V ``(batch,)``) for raw observations."""
        raise NotImplementedError

    # --- torch side (learners) -------------------------------------------------------

    def distribution(self, obs: torch.Tensor) -> Categorical:
        return Categorical(logits=self(obs)[0])

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """V(obs) for a batch of raw observations, shape ``(batch,)``."""
        return self(obs)[1]

    def evaluate(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log_prob, entropy, value) of ``actions`` ``(batch,)``, each of shape ``(batch,)``."""
        logits, values = self(obs)
        dist = Categorical(logits=logits)
        return dist.log_prob(actions.reshape(-1).long()), dist.entropy(), values

    # --- numpy side (env workers) ----------------------------------------------------

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched actions for ``obs`` of shape ``(n, *obs_shape)``: int64 ``actions``
        ``(n,)``, their ``log_probs`` ``(n,)`` and ``values`` ``(n,)``. ``deterministic``
        takes the most likely action; sampling draws from ``generator`` when given."""
        obs_t = _as_tensor(obs, self.device)
        _check_batch(obs_t, self.obs_shape)
        logits, values = self(obs_t)
        dist = Categorical(logits=logits)
        if deterministic:
            actions = logits.argmax(-1)
        else:
            # Categorical.sample() cannot take a generator; multinomial on the same
            # probabilities draws the same distribution from the collector's own RNG (on
            # the CPU, where that generator is, whatever the device).
            actions = torch.multinomial(dist.probs.cpu(), 1, generator=generator).squeeze(-1)
            actions = actions.to(obs_t.device)
        return (actions.cpu().numpy(), dist.log_prob(actions).cpu().numpy(),
                values.cpu().numpy())

    @torch.no_grad()
    def predict_values(self, obs: np.ndarray) -> np.ndarray:
        """V(obs) as numpy, for bootstrapping from final observations."""
        return self.value(_as_tensor(obs, self.device)).cpu().numpy()

    def clip_actions(self, actions: np.ndarray) -> np.ndarray:
        """Discrete actions need no clipping: the indices as int64, shape ``(n,)``."""
        return np.asarray(actions, dtype=np.int64).reshape(-1)


def _discrete_n(action_space: gym.Space, cls: str) -> int:
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError(f"{cls} needs a gymnasium Discrete action space, got {action_space!r}")
    if int(action_space.start) != 0:
        # Indices are sent to the env as sampled; a shifted space would need an offset.
        raise ValueError(f"{cls} needs a Discrete space starting at 0, got {action_space!r}")
    return int(action_space.n)


class CategoricalMlpPolicy(_CategoricalPolicy):
    """Vector obs → softmax(logits(obs)) over ``Discrete(n)`` actions, plus V(obs).

    As :class:`GaussianMlpPolicy`: separate tanh MLPs for the policy and the value
    (``pi_net`` / ``vf_net``), orthogonal init with gain 0.01 on the logits (a near-uniform
    initial policy) and 1 on the value, and an optional observation normaliser.
    """

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        hidden_sizes: Sequence[int] = (64, 64),
        normalize_obs: bool = True,
        seed: int | None = None,
    ):
        super().__init__()
        if not isinstance(observation_space, gym.spaces.Box):
            raise ValueError(
                f"CategoricalMlpPolicy needs a gymnasium Box observation space, got "
                f"{observation_space!r}"
            )
        self.n_actions = _discrete_n(action_space, "CategoricalMlpPolicy")
        self.obs_shape = tuple(observation_space.shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.normalize_obs = normalize_obs
        self.version = 0
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.obs_rms = RunningMeanStd(shape=(self.obs_dim,))
            self.pi_net = _mlp(self.obs_dim, hidden_sizes, self.n_actions, out_gain=0.01)
            self.vf_net = _mlp(self.obs_dim, hidden_sizes, 1, out_gain=1.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs.reshape(obs.shape[0], self.obs_dim).to(torch.float32)
        if self.normalize_obs:
            x = self.obs_rms.normalize(x)
        return self.pi_net(x), self.vf_net(x).squeeze(-1)

    def update_obs_stats(self, obs: np.ndarray) -> None:
        """Merge a batch of observations into the normaliser (after the learner's step)."""
        if self.normalize_obs:
            self.obs_rms.update(np.asarray(obs).reshape(-1, self.obs_dim))


class CategoricalCnnPolicy(_CategoricalPolicy):
    """Frame stacks → the Nature-DQN torso (Mnih et al. 2015) → policy logits and V.

    Conv 32 8x8 stride 4, conv 64 4x4 stride 2, conv 64 3x3 stride 1, FC 512, ReLU after
    each, then two linear heads on the shared 512 features: the A2C network of the paper's
    Atari experiments (OpenAI baselines' ``cnn``). Observations are read exactly as
    :class:`prefdist.reward.nets.CnnRewardEnsemble` reads them, so one uint8 array feeds
    policy and reward model: (H, W, C) or (C, H, W) with C the smallest dimension
    (84x84x4 for the paper), scaled by 1/255 when the space's values go above 1.
    There is no running normaliser: the fixed scaling is all images need.
    """

    normalize_obs = False

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        seed: int | None = None,
    ):
        super().__init__()
        if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 3:
            raise ValueError(
                f"CategoricalCnnPolicy needs image observations (a 3-D Box, e.g. 84x84x4 "
                f"frame stacks), got {observation_space!r}"
            )
        self.n_actions = _discrete_n(action_space, "CategoricalCnnPolicy")
        self.obs_shape = tuple(observation_space.shape)
        # Same rule as the reward CNN, so the two can never disagree about the layout.
        self.channels_last = self.obs_shape[-1] < self.obs_shape[0]
        c, h, w = (
            (self.obs_shape[2], self.obs_shape[0], self.obs_shape[1])
            if self.channels_last
            else self.obs_shape
        )
        self.scale = 1.0 / 255.0 if float(np.asarray(observation_space.high).max()) > 1 else 1.0
        self.version = 0
        relu_gain = float(np.sqrt(2))
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.conv = nn.Sequential(
                _orthogonal(nn.Conv2d(c, 32, 8, stride=4), relu_gain), nn.ReLU(),
                _orthogonal(nn.Conv2d(32, 64, 4, stride=2), relu_gain), nn.ReLU(),
                _orthogonal(nn.Conv2d(64, 64, 3, stride=1), relu_gain), nn.ReLU(),
                nn.Flatten(),
            )  # fmt: skip
            with torch.no_grad():  # 7x7x64 = 3136 for 84x84; computed so other sizes work
                n_flat = int(self.conv(torch.zeros(1, c, h, w)).shape[1])
            self.fc = nn.Sequential(_orthogonal(nn.Linear(n_flat, 512), relu_gain), nn.ReLU())
            self.pi_head = _orthogonal(nn.Linear(512, self.n_actions), 0.01)
            self.vf_head = _orthogonal(nn.Linear(512, 1), 1.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs.reshape(-1, *self.obs_shape).to(torch.float32) * self.scale
        if self.channels_last:
            x = x.permute(0, 3, 1, 2)
        features = self.fc(self.conv(x))
        return self.pi_head(features), self.vf_head(features).squeeze(-1)

    def update_obs_stats(self, obs: np.ndarray) -> None:
        """Nothing to track: images are scaled by a constant."""


Policy = GaussianMlpPolicy | CategoricalMlpPolicy | CategoricalCnnPolicy


def make_policy(
    observation_space: gym.Space,
    action_space: gym.Space,
    hidden_sizes: Sequence[int] = (64, 64),
    log_std_init: float = 0.0,
    seed: int | None = None,
) -> Policy:
    """The policy for a pair of spaces: Gaussian MLP for Box actions, the CNN for Discrete
    actions on images (3-D observations), the categorical MLP for other Discrete tasks.
    ``hidden_sizes`` applies to the MLPs, ``log_std_init`` to the Gaussian."""
    if isinstance(action_space, gym.spaces.Box):
        return GaussianMlpPolicy(
            observation_space, action_space, hidden_sizes, log_std_init, seed=seed
        )
    if isinstance(action_space, gym.spaces.Discrete):
        shape = getattr(observation_space, "shape", None) or ()
        if len(shape) == 3:
            return CategoricalCnnPolicy(observation_space, action_space, seed=seed)
        return CategoricalMlpPolicy(observation_space, action_space, hidden_sizes, seed=seed)
    raise ValueError(f"no policy for action space {action_space!r}: need Box or Discrete")
