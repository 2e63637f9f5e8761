"""On-policy rollout batches and generalised advantage estimation.

A batch is time-major, ``(n_steps, n_envs, ...)``, numpy only (so it ships over Ray as is),
and carries no true reward: ``rewards`` are whatever the collector's reward source said.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from prefdist.core.devices import to_device
from prefdist.rl.normalization import REWARD_SCALES, ReturnScaler


class RolloutBatch(NamedTuple):
    """``n_steps`` consecutive steps of ``n_envs`` envs.

    ``dones[t, i]`` is 1 where env ``i``'s episode ended at step ``t``, for any reason
    (terminal state or time limit); ``obs[t + 1, i]`` is then the first observation of the
    next episode. ``truncation_values[t, i]`` is V(final observation) where a time limit,
    not a terminal state, ended the episode, and 0 elsewhere: a time limit is not part of
    the task, so the return after it is estimated instead of taken to be 0.
    ``last_values`` is V of the observation after the last step, to bootstrap the
    unfinished episodes.
    """

    obs: np.ndarray  # (T, N, *obs_shape) float32; uint8 for uint8 spaces (image frames)
    # (T, N, act_dim) float32 unclipped samples for Box actions; (T, N) int64 indices for
    # Discrete ones (the shape the reward nets take for a Discrete action space)
    actions: np.ndarray
    log_probs: np.ndarray  # (T, N) float32, of the (unclipped) actions
    values: np.ndarray  # (T, N) float32
    rewards: np.ndarray  # (T, N) float32, from the reward source only
    dones: np.ndarray  # (T, N) float32
    truncation_values: np.ndarray  # (T, N) float32
    last_values: np.ndarray  # (N,) float32

    @property
    def n_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def n_envs(self) -> int:
        return int(self.rewards.shape[1])


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    truncation_values: np.ndarray,
    last_values: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE(γ, λ) advantages and λ-returns (value targets), both ``(T, N)`` float32.

    δ_t = r_t + γ V_next - V(s_t), where V_next is V(s_{t+1}) inside an episode, V(final
    obs) after a time-limit truncation and 0 after a terminal state; A_t = δ_t + γλ A_{t+1}
    with the recursion cut at every episode end. Loops over time, vectorised over envs.
    With λ = 1 the returns are A2C's n-step returns: the discounted rewards to the end of the
    batch plus γ^k times the value bootstrapped there (``last_values``, or a truncation's).
    """
    n_steps = rewards.shape[0]
    rewards = rewards.astype(np.float64)
    values = values.astype(np.float64)
    advantages = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1], dtype=np.float64)
    for t in reversed(range(n_steps)):
        next_values = last_values if t == n_steps - 1 else values[t + 1]
        not_done = 1.0 - dones[t]
        next_values = not_done * next_values + truncation_values[t]
        delta = rewards[t] + gamma * next_values - values[t]
        running = delta + gamma * gae_lambda * not_done * running
        advantages[t] = running
    returns = advantages + values
    return advantages.astype(np.float32), returns.astype(np.float32)


def explained_variance(predictions: np.ndarray, targets: np.ndarray) -> float:
    """1 - Var[targets - predictions] / Var[targets]: 1 is perfect, <= 0 is no better than
    predicting the mean. NaN when the targets are constant."""
    var = float(np.var(targets))
    if var == 0.0:
        return float("nan")
    return 1.0 - float(np.var(targets - predictions)) / var


def flatten_steps(x: np.ndarray) -> np.ndarray:
    """``(T, N, ...)`` → ``(T * N, ...)``, the sample axis learners shuffle over."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def prepare_batch(
    batch: RolloutBatch, gamma: float, gae_lambda: float, scaler: ReturnScaler | None,
    device: torch.device | None = None,
) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor, torch.Tensor]:
    """What every policy-gradient update starts from: GAE advantages and value targets
    ``(T, N)`` (on rewards divided by the running return std when ``scaler`` is given), and
    the flattened observations, actions and old log-probabilities as tensors on ``device``
    (default the CPU; discrete actions stay int64 indices, continuous ones are float32)."""
    rewards = batch.rewards if scaler is None else scaler.scale(batch.rewards, batch.dones)
    advantages, returns = compute_gae(
        rewards, batch.values, batch.dones, batch.truncation_values, batch.last_values,
        gamma, gae_lambda,
    )  # fmt: skip
    device = device or torch.device("cpu")
    obs = to_device(flatten_steps(batch.obs), device, torch.float32)
    actions = torch.from_numpy(flatten_steps(batch.actions))
    actions = to_device(actions, device,
                        torch.int64 if not actions.is_floating_point() else torch.float32)
    old_log_probs = to_device(flatten_steps(batch.log_probs), device, torch.float32)
    return advantages, returns, obs, actions, old_log_probs


def check_return_settings(reward_scale: str, gamma: float, gae_lambda: float) -> None:
    """Validate the settings every GAE-based learner config shares."""
    if reward_scale not in REWARD_SCALES:
        raise ValueError(f"reward_scale must be one of {REWARD_SCALES}, got {reward_scale!r}")
    if not 0.0 < gamma <= 1.0 or not 0.0 <= gae_lambda <= 1.0:
        raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {gamma}, {gae_lambda}")


def concat_batches(batches: list[RolloutBatch]) -> RolloutBatch:
    """Join batches of the same length from several workers along the env axis."""
    if len(batches) == 1:
        return batches[0]
    lengths = {b.n_steps for b in batches}
    if len(lengths) != 1:
        raise ValueError(f"batches to join must have the same n_steps, got {sorted(lengths)}")
    return RolloutBatch(*(np.concatenate(parts, axis=1 if parts[0].ndim > 1 else 0)
                          for parts in zip(*batches, strict=True)))
