"""The true-reward baseline: the same learners, rewarded by the env's hidden reward.

Every preference-learning result is compared against this run (paper Fig. 1-3, orange
curves), so it goes through exactly the same envs (wrapped in ``HideReward``), collector
and learner; only the reward source differs (:class:`~prefdist.rl.rollout.TrueReward`).

``python -m prefdist.rl.train --algo ppo --env Pendulum-v1 --total-steps 100000``
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np
import torch

from prefdist.envs import TRUE_REWARD_KEY
from prefdist.envs.wrappers import HideReward
from prefdist.rl.policies import GaussianMlpPolicy
from prefdist.rl.ppo import PPO, PPOConfig
from prefdist.rl.rollout import RewardSource, RolloutCollector, TrueReward
from prefdist.rl.trpo import TRPO, TRPOConfig

Learner = PPO | TRPO


@dataclass(frozen=True)
class RLPreset:
    """Learner hyperparameters plus the collection shape they were tuned with."""

    n_envs: int
    n_steps: int  # per env and update; the batch is n_envs * n_steps
    learner: PPOConfig | TRPOConfig
    hidden_sizes: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0


# Tuned on Pendulum-v1 with the true reward over 100k steps (3 seeds each). Pendulum is
# short-horizon and its returns are large (-1500..0): a small γ and return scaling learn much
# faster than the MuJoCo defaults (with γ 0.995 and entropy 0.01 TRPO is still near random
# at 60k steps).
PENDULUM_PPO = RLPreset(
    n_envs=8,
    n_steps=128,
    learner=PPOConfig(
        gamma=0.95, gae_lambda=0.95, learning_rate=1e-3, n_epochs=10, minibatch_size=64,
        ent_coef=0.0, reward_scale="return_std",
    ),
)  # fmt: skip
PENDULUM_TRPO = RLPreset(
    n_envs=4,
    n_steps=256,
    learner=TRPOConfig(
        gamma=0.95, gae_lambda=0.95, max_kl=0.01, ent_coef=0.0, vf_learning_rate=1e-3,
        vf_epochs=5, reward_scale="return_std",
    ),
)  # fmt: skip
PRESETS: dict[tuple[str, str], RLPreset] = {
    ("Pendulum-v1", "ppo"): PENDULUM_PPO,
    ("Pendulum-v1", "trpo"): PENDULUM_TRPO,
}


def default_preset(env_id: str, algo: str) -> RLPreset:
    """A tuned preset where there is one, else the paper's TRPO / standard PPO settings."""
    if (env_id, algo) in PRESETS:
        return PRESETS[(env_id, algo)]
    if algo == "trpo":
        return RLPreset(n_envs=1, n_steps=1024, learner=TRPOConfig())
    if algo == "ppo":
        return RLPreset(n_envs=1, n_steps=2048, learner=PPOConfig())
    raise ValueError(f"unknown algo {algo!r}; expected 'ppo' or 'trpo'")


def make_learner(policy: GaussianMlpPolicy, config: PPOConfig | TRPOConfig) -> Learner:
    if isinstance(config, PPOConfig):
        return PPO(policy, config)
    if isinstance(config, TRPOConfig):
        return TRPO(policy, config)
    raise TypeError(f"expected PPOConfig or TRPOConfig, got {type(config).__name__}")


@dataclass
class TrainResult:
    policy: GaussianMlpPolicy
    learner: Learner
    # (env steps so far, mean true return of the episodes finished in that update)
    curve: list[tuple[int, float]] = field(default_factory=list)
    # (env steps when the collect that finished it ended, true return) of every episode
    episodes: list[tuple[int, float]] = field(default_factory=list)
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
    policy = GaussianMlpPolicy(
        envs[0].observation_space, envs[0].action_space,
        hidden_sizes=preset.hidden_sizes, log_std_init=preset.log_std_init, seed=seed,
    )  # fmt: skip
    learner = make_learner(policy, replace(preset.learner, seed=seed))
    collector = RolloutCollector(
        envs, policy, preset.n_steps, reward_source or TrueReward(), seed=seed
    )
    result = TrainResult(policy=policy, learner=learner)
    start = time.perf_counter()
    while collector.total_steps < total_steps:
        batch, episodes = collector.collect()
        stats = learner.update(batch)
        mean_return = (
            float(np.mean([e.true_return for e in episodes])) if episodes else float("nan")
        )
        result.curve.append((collector.total_steps, mean_return))
        result.episodes += [(collector.total_steps, e.true_return) for e in episodes]
        result.update_stats.append(stats)
        if log is not None:
            log({"env_steps": float(collector.total_steps), "true_return": mean_return, **stats})
    result.steps_per_second = collector.total_steps / (time.perf_counter() - start)
    for env in envs:
        env.close()
    return result


def evaluate(
    policy: GaussianMlpPolicy,
    env_fn: Callable[[], gym.Env],
    n_episodes: int = 10,
    seed: int = 10_000,
) -> float:
    """Mean true return of the deterministic (mean-action) policy."""
    returns = []
    for k in range(n_episodes):
        env = env_fn()
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action, _, _ = policy.act(np.asarray(obs, dtype=np.float32)[None], deterministic=True)
            obs, _, terminated, truncated, info = env.step(policy.clip_actions(action)[0])
            total += float(info[TRUE_REWARD_KEY])
            done = terminated or truncated
        returns.append(total)
        env.close()
    return float(np.mean(returns))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--algo", choices=("ppo", "trpo"), default="ppo")
    parser.add_argument("--total-steps", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    def env_fn() -> gym.Env:
        return HideReward(gym.make(args.env))

    def log(row: dict[str, float]) -> None:
        if not args.quiet:
            print(json.dumps({k: round(v, 4) for k, v in row.items()}), flush=True)

    result = train(
        env_fn, default_preset(args.env, args.algo), args.total_steps, args.seed, log=log
    )
    # Training episodes (stochastic policy) of the last 10% of the budget.
    last = [r for s, r in result.episodes if s > 0.9 * args.total_steps]
    summary = {
        "env": args.env,
        "algo": args.algo,
        "seed": args.seed,
        "env_steps": result.curve[-1][0],
        "train_return_last10pct": round(float(np.mean(last)), 1) if last else float("nan"),
        "train_episodes_last10pct": len(last),
        "eval_return": round(evaluate(result.policy, env_fn), 1),
        "steps_per_second": round(result.steps_per_second, 1),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
