"""PPO on the true reward actually learns Pendulum (the baseline every comparison uses)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from prefdist.envs.wrappers import HideReward
from prefdist.rl.loop import mean_true_return as evaluate
from prefdist.rl.loop import train
from prefdist.rl.registry import PENDULUM_PPO

# A random (initial) policy scores about -1200..-1400 on Pendulum-v1, a swing-up policy
# about -150. With this budget (~14 s on one core) seeds 0-5 reach -190..-500 on their last
# training episodes and -130..-410 greedy, so the thresholds leave a margin for platform
# differences in floating point.
BUDGET_STEPS = 25_600


def _env() -> gym.Env:
    return HideReward(gym.make("Pendulum-v1"))


def test_ppo_true_reward_learns_pendulum() -> None:
    torch.set_num_threads(1)
    result = train(_env, PENDULUM_PPO, BUDGET_STEPS, seed=0)
    first = np.mean([r for steps, r in result.episodes if steps <= 2048])
    last = np.mean([r for steps, r in result.episodes if steps > BUDGET_STEPS - 4096])
    assert first < -900, f"the initial policy should be about random, got {first:.0f}"
    assert last > -700, f"training returns did not improve enough: {first:.0f} -> {last:.0f}"
    assert evaluate(result.policy, _env, n_episodes=5) > -600
