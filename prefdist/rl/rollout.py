"""Stepping envs with a policy and turning the steps into a :class:`RolloutBatch`.

What is stored depends only on the spaces. Observations: uint8 if the observation space is
uint8 (Atari frame stacks, kept compact), float32 otherwise. Actions: for a Box action space
``batch.actions`` is ``(T, N, act_dim)`` float32 (the unclipped samples the log-probs refer
to) and the reward source gets ``(T, N, *action_shape)`` float32 clipped to the bounds; for a
Discrete space both are ``(T, N)`` int64 indices, the layout the reward nets one-hot.

Invariant 1 lives here: the reward in the batch comes *only* from the collector's
``reward_source``. The env's own reward return value is discarded unread (agent-facing envs
return 0 anyway, see :class:`prefdist.envs.wrappers.HideReward`); the oracle's reward in
``info[TRUE_REWARD_KEY]`` goes only to the ``on_step`` callback (the segment recorder) and
to per-episode metrics, never into the batch, unless the reward source is
:class:`TrueReward`, which exists for the true-reward baseline.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, Protocol

import gymnasium as gym
import numpy as np
import torch

from prefdist.core.stats import RunningMeanStd
from prefdist.envs import RENDER_STATE_KEY, TRAIN_REWARD_KEY, TRUE_REWARD_KEY
from prefdist.rl.buffers import RolloutBatch
from prefdist.rl.policies import Policy

Info = Mapping[str, Any]


class RewardSource(Protocol):
    """What the learner is rewarded by, one batched call per env step.

    ``obs`` ``(n_envs, *obs_shape)`` are the observations the actions were taken in,
    ``actions`` ``(n_envs, *act_shape)`` the actions as the envs executed them (clipped;
    ``(n_envs,)`` int64 for Discrete actions),
    ``next_obs`` the observations the steps led to (the final observation where an episode
    ended, not the next episode's first) and ``infos`` the step infos. Returns ``(n_envs,)``.
    """

    def rewards(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, infos: Sequence[Info]
    ) -> np.ndarray: ...


class TrueReward:
    """The env's hidden reward, for the true-reward baseline only: the one place where
    the oracle's reward is allowed to reach a learner, and only when asked for by name.
    Where the env reports a separate baseline reward (``TRAIN_REWARD_KEY``: Atari's clipped
    score, its episodes ending at life losses instead of being penalised) that one."""

    def rewards(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, infos: Sequence[Info]
    ) -> np.ndarray:
        return np.array(
            [info[TRAIN_REWARD_KEY] if TRAIN_REWARD_KEY in info else _true_reward(info)
             for info in infos], dtype=np.float32)


class ModelReward:
    """Rewards from a learned model r̂(o, a); ``predict(obs, actions) -> (n,)``.

    The reward model normally publishes weights whose output is already normalised (each
    ensemble member to zero mean and std 1 on MuJoCo, then averaged; paper Sec. 2.2.1), and
    then this class only adapts ``predict`` to the :class:`RewardSource` shape. For a
    ``predict`` that is not normalised (an external model behind the gRPC API, say),
    ``normalize=True`` shifts and scales its output to zero mean and ``target_std`` by
    running statistics of everything it has predicted; the position of r̂ is
    underdetermined by preferences anyway, so only its scale carries meaning.
    """

    def __init__(
        self,
        predict: Callable[[np.ndarray, np.ndarray], np.ndarray],
        normalize: bool = False,
        target_std: float = 1.0,
    ):
        self.predict = predict
        self.normalize = normalize
        self.target_std = target_std
        self.reward_rms = RunningMeanStd(shape=(), clip=float("inf"))

    def rewards(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, infos: Sequence[Info]
    ) -> np.ndarray:
        return self._scaled(np.asarray(self.predict(obs, actions), dtype=np.float32))

    def batch_rewards(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """r̂ for a whole rollout ``(T, N, ...)`` in one call: a model call costs ~100 µs of
        overhead whatever its size, which per step would dominate a one-env worker."""
        lead = obs.shape[:2]
        flat = self.predict(
            obs.reshape(-1, *obs.shape[2:]), actions.reshape(-1, *actions.shape[2:])
        )
        return self._scaled(np.asarray(flat, dtype=np.float32)).reshape(lead)

    def _scaled(self, r: np.ndarray) -> np.ndarray:
        if not self.normalize:
            return r
        self.reward_rms.update(r)
        normalized = self.reward_rms.normalize(torch.from_numpy(r)).numpy()
        return (normalized * self.target_std).astype(np.float32)


class EpisodeStats(NamedTuple):
    """A finished episode, for metrics: its true (oracle) return and length."""

    env_index: int
    true_return: float
    length: int


# (env_index, obs, executed action, true reward of the step, render state of ``obs``)
StepCallback = Callable[[int, np.ndarray, np.ndarray, float, Any], None]


def _obs_dtype(space: gym.Space) -> type[np.generic]:
    """uint8 stays uint8 (frames: a quarter of the memory and what the reward CNN and the
    recorder keep); everything else is float32, as the MLPs take it."""
    return np.uint8 if getattr(space, "dtype", None) == np.uint8 else np.float32


def _true_reward(info: Info) -> float:
    try:
        return float(info[TRUE_REWARD_KEY])
    except KeyError:
        raise KeyError(
            f"step info has no {TRUE_REWARD_KEY!r}: wrap agent-facing envs in "
            "prefdist.envs.wrappers.HideReward so the true reward is hidden from the agent "
            "and kept for the oracle and metrics"
        ) from None


class RolloutCollector:
    """Steps ``envs`` (a plain loop, one batched policy forward per step) for ``n_steps``.

    The collector owns the envs' episode bookkeeping: it resets an env as soon as its
    episode terminates or is truncated, keeps the final observation for bootstrapping a
    truncation, and tracks per-episode true returns. Sampling noise comes from the
    collector's own generator (seeded by ``seed``) and env ``i`` is first reset with seed
    ``seed + i``, so a seeded run is reproducible. It takes any of the policies in
    :mod:`prefdist.rl.policies`; see the module docstring for what it stores per space.

    ``on_step`` receives, per env and step, the observation, the executed action, the
    step's true reward and the render state the observation was taken in (the segment
    recorder plugs in here); ``on_episode_end(env_index)`` is called when an episode ends.
    """

    def __init__(
        self,
        envs: Sequence[gym.Env],
        policy: Policy,
        n_steps: int,
        reward_source: RewardSource,
        on_step: StepCallback | None = None,
        on_episode_end: Callable[[int], None] | None = None,
        seed: int | None = None,
    ):
        if not envs:
            raise ValueError("RolloutCollector needs at least one env")
        if n_steps < 1:
            raise ValueError(f"n_steps must be positive, got {n_steps}")
        self.envs = list(envs)
        self.policy = policy
        self.n_steps = n_steps
        self.reward_source = reward_source
        self.on_step = on_step
        self.on_episode_end = on_episode_end
        self.generator = torch.Generator()
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(seed)
        self.total_steps = 0

        n = len(self.envs)
        self.obs_dtype = _obs_dtype(self.envs[0].observation_space)
        first = [
            env.reset(seed=None if seed is None else seed + i) for i, env in enumerate(self.envs)
        ]
        self._obs = np.stack([np.asarray(o, dtype=self.obs_dtype) for o, _ in first])
        self._render_states: list[Any] = [info.get(RENDER_STATE_KEY) for _, info in first]
        self._episode_returns = np.zeros(n, dtype=np.float64)
        self._episode_lengths = np.zeros(n, dtype=np.int64)

    @property
    def n_envs(self) -> int:
        return len(self.envs)

    def collect(self) -> tuple[RolloutBatch, list[EpisodeStats]]:
        """Run ``n_steps`` steps in every env; returns the batch and the episodes that
        finished during it."""
        n_envs, n_steps = self.n_envs, self.n_steps
        obs_buf = np.empty((n_steps, *self._obs.shape), dtype=self.obs_dtype)
        # The action buffers take their shape and dtype from the first step's actions (see
        # the module docstring): float vectors for Box spaces, int64 indices for Discrete.
        act_buf: np.ndarray | None = None
        env_act_buf: np.ndarray | None = None
        logp_buf = np.empty((n_steps, n_envs), dtype=np.float32)
        value_buf = np.empty((n_steps, n_envs), dtype=np.float32)
        reward_buf = np.empty((n_steps, n_envs), dtype=np.float32)
        # Sources that can score a whole rollout at once (the reward model) do so after it.
        batched = hasattr(self.reward_source, "batch_rewards")
        done_buf = np.zeros((n_steps, n_envs), dtype=np.float32)
        trunc_value_buf = np.zeros((n_steps, n_envs), dtype=np.float32)
        episodes: list[EpisodeStats] = []

        for t in range(n_steps):
            obs = self._obs
            actions, log_probs, values = self.policy.act(obs, generator=self.generator)
            env_actions = self.policy.clip_actions(actions)
            if act_buf is None or env_act_buf is None:
                act_buf = np.empty((n_steps, *actions.shape), dtype=actions.dtype)
                env_act_buf = np.empty((n_steps, *env_actions.shape), dtype=env_actions.dtype)
            next_obs = np.empty_like(obs)  # what each step led to (final obs at episode end)
            reset_obs = np.empty_like(obs)  # what the next step starts from
            infos: list[Info] = []
            truncated_envs: list[int] = []
            for i, env in enumerate(self.envs):
                # The env's reward is discarded unread: the learner's reward comes only
                # from the reward source below.
                o, _, terminated, truncated, info = env.step(env_actions[i])
                o = np.asarray(o, dtype=self.obs_dtype)
                infos.append(info)
                true_reward = _true_reward(info)
                if self.on_step is not None:
                    self.on_step(i, obs[i], env_actions[i], true_reward, self._render_states[i])
                self._episode_returns[i] += true_reward
                self._episode_lengths[i] += 1
                next_obs[i] = o
                if terminated or truncated:
                    done_buf[t, i] = 1.0
                    if truncated and not terminated:
                        truncated_envs.append(i)
                    episodes.append(
                        EpisodeStats(
                            i, float(self._episode_returns[i]), int(self._episode_lengths[i])
                        )
                    )
                    self._episode_returns[i] = 0.0
                    self._episode_lengths[i] = 0
                    if self.on_episode_end is not None:
                        self.on_episode_end(i)
                    o, info = env.reset()
                    o = np.asarray(o, dtype=self.obs_dtype)
                reset_obs[i] = o
                self._render_states[i] = info.get(RENDER_STATE_KEY)

            if not batched:
                rewards = np.asarray(
                    self.reward_source.rewards(obs, env_actions, next_obs, infos))
                if rewards.shape != (n_envs,):
                    raise ValueError(
                        f"reward source returned shape {rewards.shape}, expected ({n_envs},): "
                        "one reward per env"
                    )
                reward_buf[t] = rewards
            if truncated_envs:
                trunc_value_buf[t, truncated_envs] = self.policy.predict_values(
                    next_obs[truncated_envs]
                )

            obs_buf[t] = obs
            act_buf[t] = actions
            logp_buf[t] = log_probs
            value_buf[t] = values
            env_act_buf[t] = env_actions
            self._obs = reset_obs

        assert act_buf is not None and env_act_buf is not None  # n_steps >= 1
        if batched:
            source: Any = self.reward_source
            reward_buf[:] = source.batch_rewards(obs_buf, env_act_buf)

        self.total_steps += n_steps * n_envs
        batch = RolloutBatch(
            obs=obs_buf,
            actions=act_buf,
            log_probs=logp_buf,
            values=value_buf,
            rewards=reward_buf,
            dones=done_buf,
            truncation_values=trunc_value_buf,
            last_values=self.policy.predict_values(self._obs).astype(np.float32),
        )
        return batch, episodes
