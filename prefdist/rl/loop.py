"""The true-reward loop: the same learners and collector as a run, rewarded by the env's
hidden reward, in one process and without a run directory.

Tests use it to check that a learner learns a task at all (``reward_source`` swaps in
another reward). ``prefdist train PRESET --feedback true-reward`` is the product's
true-reward baseline (a run like any other: checkpoints, metrics, resume); this loop is not.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np

from prefdist.rl.evaluate import evaluate_policy
from prefdist.rl.policies import Policy, make_policy
from prefdist.rl.registry import Learner, RLPreset, make_learner
from prefdist.rl.rollout import RewardSource, RolloutCollector, TrueReward


@dataclass
class TrainResult:
    policy: Policy
    learner: Learner
    # (env steps so far, mean true return of the episodes finished in that update)
    curve: list[tuple[int, float]] = field(default_factory=list)
    # (env steps when the collect that finished it ended, true return) of every episode
    episodes: list[tuple[int, float]] = field(default_factory=list)
    # (env steps so far, mean true reward per env step in that update): the measure for
    # envs whose episodes never end (the Atari stack), where ``curve`` stays NaN
    reward_rate: list[tuple[int, float]] = field(default_factory=list)
    update_stats: list[dict[str, float]] = field(default_factory=list)
    steps_per_second: float = 0.0


def train(
    env_fn: Callable[[], gym.Env],
    preset: RLPreset,
    total_steps: int,
    seed: int = 0,
    reward_source: RewardSource | None = None,
    log: Callable[[dict[str, float]], None] | None = None,
) -> TrainResult:
    """Collect and update until ``total_steps`` env steps; ``reward_source`` defaults to
    the true reward (the baseline). ``env_fn`` must build agent-facing (HideReward) envs."""
    envs = [env_fn() for _ in range(preset.n_envs)]
    policy = make_policy(
        envs[0].observation_space, envs[0].action_space,
        hidden_sizes=preset.hidden_sizes, log_std_init=preset.log_std_init, seed=seed,
    )  # fmt: skip
    learner = make_learner(policy, replace(preset.learner, seed=seed))
    step_rewards: list[float] = []  # the true reward of every step in the current update
    collector = RolloutCollector(
        envs, policy, preset.n_steps, reward_source or TrueReward(), seed=seed,
        on_step=lambda i, obs, act, true_reward, state: step_rewards.append(true_reward),
    )  # fmt: skip
    result = TrainResult(policy=policy, learner=learner)
    start = time.perf_counter()
    while collector.total_steps < total_steps:
        batch, episodes = collector.collect()
        stats = learner.update(batch)
        mean_return = (
            float(np.mean([e.true_return for e in episodes])) if episodes else float("nan")
        )
        reward_rate = float(np.mean(step_rewards))
        step_rewards.clear()
        result.curve.append((collector.total_steps, mean_return))
        result.reward_rate.append((collector.total_steps, reward_rate))
        result.episodes += [(collector.total_steps, e.true_return) for e in episodes]
        result.update_stats.append(stats)
        if log is not None:
            log({
                "env_steps": float(collector.total_steps), "true_return": mean_return,
                "true_reward_per_step": reward_rate, **stats,
            })  # fmt: skip
    result.steps_per_second = collector.total_steps / (time.perf_counter() - start)
    for env in envs:
        env.close()
    return result


def mean_true_return(
    policy: Policy,
    env_fn: Callable[[], gym.Env],
    n_episodes: int = 10,
    seed: int = 10_000,
) -> float:
    """Mean true return of :func:`~prefdist.rl.evaluate.evaluate_policy`'s deterministic
    episodes on an env from ``env_fn`` (episode ``k`` reset with ``seed + k``)."""
    env = env_fn()
    try:
        return evaluate_policy(policy, env, n_episodes, seed=seed).mean_return
    finally:
        env.close()
