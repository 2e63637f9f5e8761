"""Reproducibility and checkpointing of PPO and TRPO."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefdist.envs.wrappers import HideReward
from prefdist.rl.policies import GaussianMlpPolicy
from prefdist.rl.ppo import PPO, PPOConfig
from prefdist.rl.rollout import RolloutCollector, TrueReward
from prefdist.rl.trpo import TRPO, TRPOConfig

CONFIGS = {
    "ppo": PPOConfig(n_epochs=2, reward_scale="return_std", seed=5),
    "trpo": TRPOConfig(vf_epochs=2, reward_scale="return_std", seed=5),
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _setup(algo: str, seed: int = 5) -> tuple[PPO | TRPO, RolloutCollector]:
    envs = [HideReward(gym.make("Pendulum-v1")) for _ in range(2)]
    policy = GaussianMlpPolicy(envs[0].observation_space, envs[0].action_space, seed=seed)
    learner = PPO(policy, CONFIGS[algo]) if algo == "ppo" else TRPO(policy, CONFIGS[algo])
    return learner, RolloutCollector(envs, policy, 128, TrueReward(), seed=seed)


def _run(algo: str) -> tuple[list[dict[str, float]], dict[str, np.ndarray]]:
    learner, collector = _setup(algo)
    stats = [learner.update(collector.collect()[0]) for _ in range(3)]
    return stats, learner.policy.get_weights()["state"]


@pytest.mark.parametrize("algo", ["ppo", "trpo"])
def test_same_seed_gives_identical_updates(algo: str) -> None:
    # Disturb the global RNG in between: the run must not depend on it.
    stats_a, weights_a = _run(algo)
    torch.rand(100)
    np.random.rand(100)
    stats_b, weights_b = _run(algo)
    assert stats_a == stats_b
    assert all(np.array_equal(weights_a[k], weights_b[k]) for k in weights_a)
    assert stats_a[0] != stats_a[1]  # updates actually did something


@pytest.mark.parametrize("algo", ["ppo", "trpo"])
def test_state_dict_resume_reproduces_the_next_update(algo: str) -> None:
    learner, collector = _setup(algo)
    batches = [collector.collect()[0] for _ in range(3)]
    learner.update(batches[0])
    learner.update(batches[1])
    checkpoint = copy.deepcopy(learner.state_dict())
    expected = learner.update(batches[2])

    resumed, _ = _setup(algo, seed=99)  # different initial weights, all overwritten
    resumed.load_state_dict(checkpoint)
    assert resumed.policy.version == 2
    assert resumed.update(batches[2]) == expected
    for k, v in learner.policy.state_dict().items():
        assert torch.equal(v, resumed.policy.state_dict()[k]), k
    assert resumed.policy.version == learner.policy.version == 3


def test_update_advances_version_and_normaliser() -> None:
    learner, collector = _setup("ppo")
    batch, _ = collector.collect()
    learner.update(batch)
    policy = learner.policy
    assert policy.version == 1
    np.testing.assert_allclose(
        policy.obs_rms.mean.numpy(), batch.obs.reshape(-1, 3).mean(0), rtol=1e-3, atol=1e-4
    )


def test_ppo_target_kl_stops_the_epoch_loop_early() -> None:
    learner, collector = _setup("ppo")
    learner = PPO(learner.policy, PPOConfig(n_epochs=10, target_kl=1e-6))
    stats = learner.update(collector.collect()[0])
    assert stats["epochs"] < 10
    assert stats["approx_kl"] > 1.5e-6


def test_configs_reject_unknown_reward_scale() -> None:
    with pytest.raises(ValueError, match="reward_scale"):
        PPOConfig(reward_scale="vecnormalize")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="reward_scale"):
        TRPOConfig(reward_scale="std")  # type: ignore[arg-type]
