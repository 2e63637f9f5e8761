"""Deterministic episodes of a policy on an env, scored with the oracle's reward.

The policy acts greedily (the action mean, or the most likely action) and each step is scored
with ``info[TRUE_REWARD_KEY]``, the reward the agent never sees: the number the paper's plots
report. ``prefdist eval`` (:mod:`prefdist.runtime.evaluate`) runs it on a run directory's
policy; the true-reward loop's tests on a freshly trained one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from prefdist.envs import TRUE_REWARD_KEY
from prefdist.rl.policies import Policy


@dataclass(frozen=True)
class Episodes:
    """True return and length (steps) of each episode, in order."""

    returns: list[float]
    lengths: list[int]

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))


def evaluate_policy(
    policy: Policy,
    env: gym.Env,
    episodes: int = 10,
    seed: int | None = None,
    on_step: Callable[[int], None] | None = None,
) -> Episodes:
    """Play ``episodes`` deterministic episodes of ``policy`` on ``env`` (agent-facing: its
    reward hidden, the true one in ``info``), one after another on the same env.

    With ``seed``, episode ``k`` starts from ``env.reset(seed=seed + k)``; without, from
    ``env.reset()`` (an env seeded when it was made). ``on_step(k)`` is called after episode
    ``k``'s reset and after each of its steps (to record a video: T + 1 frames for T steps).
    The env is left open.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    returns: list[float] = []
    lengths: list[int] = []
    for k in range(episodes):
        obs, _ = env.reset() if seed is None else env.reset(seed=seed + k)
        if on_step is not None:
            on_step(k)
        total, steps, done = 0.0, 0, False
        while not done:
            actions, _, _ = policy.act(np.asarray(obs)[None], deterministic=True)
            obs, _, terminated, truncated, info = env.step(policy.clip_actions(actions)[0])
            total += float(info[TRUE_REWARD_KEY])
            steps += 1
            done = terminated or truncated
            if on_step is not None:
                on_step(k)
        returns.append(total)
        lengths.append(steps)
    return Episodes(returns, lengths)
