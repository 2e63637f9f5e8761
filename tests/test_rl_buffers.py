"""GAE, running statistics and return scaling: the numbers every learner update rests on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prefdist.core.stats import RunningMeanStd
from prefdist.rl.buffers import compute_gae, explained_variance
from prefdist.rl.normalization import ReturnScaler


def test_gae_matches_hand_computation_with_truncation_and_termination() -> None:
    # gamma = lambda = 0.5. Env 0: time limit at t=1, V(final obs) = 4. Env 1: terminal at
    # t=0, so nothing is bootstrapped across it.
    rewards = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]], dtype=np.float32)
    values = np.array([[0.5, 1.0], [1.0, 2.0], [1.5, 3.0]], dtype=np.float32)
    dones = np.array([[0, 1], [1, 0], [0, 0]], dtype=np.float32)
    truncation_values = np.array([[0, 0], [4, 0], [0, 0]], dtype=np.float32)
    last_values = np.array([2.0, 10.0], dtype=np.float32)

    adv, ret = compute_gae(rewards, values, dones, truncation_values, last_values, 0.5, 0.5)

    # Env 0: A2 = 3 + .5*2 - 1.5 = 2.5; A1 = 2 + .5*4 - 1 = 3 (bootstrapped from the final
    # obs, recursion cut); A0 = (1 + .5*1 - .5) + .25*3 = 1.75.
    # Env 1: A2 = 1 + .5*10 - 3 = 3; A1 = (1 + .5*3 - 2) + .25*3 = 1.25; A0 = 1 + 0 - 1 = 0.
    expected_adv = np.array([[1.75, 0.0], [3.0, 1.25], [2.5, 3.0]], dtype=np.float32)
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-6)
    np.testing.assert_allclose(ret, expected_adv + values, rtol=1e-6)


def test_gae_with_lambda_one_is_discounted_return_minus_value() -> None:
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(6, 3)).astype(np.float32)
    values = rng.normal(size=(6, 3)).astype(np.float32)
    zeros = np.zeros_like(rewards)
    last = rng.normal(size=3).astype(np.float32)
    gamma = 0.9
    adv, _ = compute_gae(rewards, values, zeros, zeros, last, gamma, 1.0)
    mc = last.astype(np.float64)
    for t in reversed(range(6)):
        mc = rewards[t] + gamma * mc
        np.testing.assert_allclose(adv[t], mc - values[t], rtol=1e-5, atol=1e-5)


def test_running_mean_std_merges_batches_exactly() -> None:
    rng = np.random.default_rng(1)
    data = rng.normal(loc=3.0, scale=5.0, size=(1000, 4))
    rms = RunningMeanStd(shape=(4,))
    for chunk in np.array_split(data, [1, 10, 300, 301]):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean.numpy(), data.mean(0), rtol=1e-6)
    np.testing.assert_allclose(rms.var.numpy(), data.var(0), rtol=1e-5)
    normalized = rms.normalize(torch.tensor(data, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(normalized.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(normalized.std(0), 1.0, atol=1e-3)


def test_running_mean_std_clips_outliers() -> None:
    rms = RunningMeanStd(shape=(1,))
    rms.update(np.zeros((100, 1)) + np.linspace(-1, 1, 100)[:, None])
    out = rms.normalize(torch.tensor([[1e6], [-1e6]]))
    assert out.tolist() == [[10.0], [-10.0]]


def test_return_scaler_divides_by_discounted_return_std_and_keeps_sign() -> None:
    gamma = 0.9
    scaler = ReturnScaler(gamma)
    rewards = np.full((50, 2), -3.0, dtype=np.float32)
    dones = np.zeros_like(rewards)
    dones[24] = 1.0
    scaled = scaler.scale(rewards, dones)
    # Returns run -3, -5.7, ... and restart after the episode end.
    returns, history = np.zeros(2), []
    for t in range(50):
        returns = returns * gamma + rewards[t]
        history.append(returns.copy())
        returns = returns * (1 - dones[t])
    expected_std = np.std(np.concatenate(history))
    np.testing.assert_allclose(scaled, rewards / expected_std, rtol=1e-3)
    assert np.all(scaled < 0)
    # The running return survives a checkpoint round trip (shape depends on n_envs).
    restored = ReturnScaler(gamma)
    restored.load_state_dict(scaler.state_dict())
    np.testing.assert_array_equal(restored.returns.numpy(), scaler.returns.numpy())


def test_explained_variance() -> None:
    targets = np.array([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(targets, targets) == pytest.approx(1.0)
    assert explained_variance(np.full(4, targets.mean()), targets) == pytest.approx(0.0)
