"""The true-reward baseline: the same learners, rewarded by the env's hidden reward.

Every preference-learning result is compared against this run (paper Fig. 1-3, orange
curves), so it goes through exactly the same envs (wrapped in ``HideReward``), collector
and learner; only the reward source differs (:class:`~prefdist.rl.rollout.TrueReward`).

``python -m prefdist.rl.train --algo ppo --env Pendulum-v1 --total-steps 100000``
``python -m prefdist.rl.train --algo a2c --env CartPole-v1 --total-steps 100000``
``python -m prefdist.rl.train --algo a2c --env ALE/Pong-v5 --total-steps 10000000``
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
from prefdist.envs.tasks import is_atari_id
from prefdist.envs.wrappers import HideReward
from prefdist.rl.a2c import A2C, A2CConfig
from prefdist.rl.policies import GaussianMlpPolicy, Policy, make_policy
from prefdist.rl.ppo import PPO, PPOConfig
from prefdist.rl.rollout import RewardSource, RolloutCollector, TrueReward
from prefdist.rl.trpo import TRPO, TRPOConfig

Learner = PPO | TRPO | A2C
LearnerConfig = PPOConfig | TRPOConfig | A2CConfig


@dataclass(frozen=True)
class RLPreset:
    """Learner hyperparameters plus the collection shape they were tuned with.

    ``hidden_sizes`` is for MLP policies and ``log_std_init`` for Gaussian ones; the policy
    itself follows from the env's spaces (:func:`prefdist.rl.policies.make_policy`).
    """

    n_envs: int
    n_steps: int  # per env and update; the batch is n_envs * n_steps
    learner: LearnerConfig
    hidden_sizes: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.learner, A2CConfig) and self.learner.n_steps != self.n_steps:
            raise ValueError(
                f"A2C preset collects n_steps={self.n_steps} per env but its config says "
                f"n_steps={self.learner.n_steps}; set both to the same value"
            )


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
# The paper's Atari setting (Appendix A.2): 16 synchronous envs x 5 steps, A2C defaults.
ATARI_A2C = RLPreset(n_envs=16, n_steps=5, learner=A2CConfig())
# Toy discrete tasks (CartPole, Acrobot, ...): 8 envs for a small machine and the paper's
# settings otherwise, but a constant lr of 1e-2: TensorFlow's RMSProp starts its g² average
# at 1, so for a small MLP's small gradients its steps stay ~lr·g for hundreds of updates,
# and at 7e-4 CartPole barely moves in 30k steps. With the true reward on CartPole-v1, seeds
# 0-4 average 160-220 over the last 10k of 30k steps and seeds 0-1 300-480 over the last 10k
# of 100k (random: ~22).
TOY_A2C = RLPreset(n_envs=8, n_steps=5, learner=A2CConfig(learning_rate=1e-2, lr_decay_steps=None))
PRESETS: dict[tuple[str, str], RLPreset] = {
    ("Pendulum-v1", "ppo"): PENDULUM_PPO,
    ("Pendulum-v1", "trpo"): PENDULUM_TRPO,
}
ALGOS = ("ppo", "trpo", "a2c")


def default_preset(env_id: str, algo: str) -> RLPreset:
    """A tuned preset where there is one, else the paper's TRPO / standard PPO settings,
    and for A2C the paper's Atari setting on Atari (``ALE/...``) ids or a toy-task one
    otherwise."""
    if (env_id, algo) in PRESETS:
        return PRESETS[(env_id, algo)]
    if algo == "trpo":
        return RLPreset(n_envs=1, n_steps=1024, learner=TRPOConfig())
    if algo == "ppo":
        return RLPreset(n_envs=1, n_steps=2048, learner=PPOConfig())
    if algo == "a2c":
        return ATARI_A2C if is_atari_id(env_id) else TOY_A2C
    raise ValueError(f"unknown algo {algo!r}; expected one of {ALGOS}")


def make_learner(policy: Policy, config: LearnerConfig) -> Learner:
    if isinstance(config, A2CConfig):
        return A2C(policy, config)
    if isinstance(config, PPOConfig | TRPOConfig):
        if not isinstance(policy, GaussianMlpPolicy):
            # Their KL terms are written for Gaussians; A2C takes any policy.
            raise TypeError(
                f"{type(config).__name__} needs a GaussianMlpPolicy (Box actions), got "
                f"{type(policy).__name__}; use A2C for discrete actions"
            )
        return PPO(policy, config) if isinstance(config, PPOConfig) else TRPO(policy, config)
    raise TypeError(f"expected PPOConfig, TRPOConfig or A2CConfig, got {type(config).__name__}")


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


def evaluate(
    policy: Policy,
    env_fn: Callable[[], gym.Env],
    n_episodes: int = 10,
    seed: int = 10_000,
) -> float:
    """Mean true return of the deterministic policy (mean action, or most likely one)."""
    returns = []
    for k in range(n_episodes):
        env = env_fn()
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action, _, _ = policy.act(np.asarray(obs)[None], deterministic=True)
            obs, _, terminated, truncated, info = env.step(policy.clip_actions(action)[0])
            total += float(info[TRUE_REWARD_KEY])
            done = terminated or truncated
        returns.append(total)
        env.close()
    return float(np.mean(returns))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--algo", choices=ALGOS, default="ppo")
    parser.add_argument("--total-steps", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    # Greedy evaluation episodes at the end; 0 skips it. Never on Atari, whose one episode
    # never ends (compare train_reward_per_step_last10pct instead).
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    def env_fn() -> gym.Env:
        if is_atari_id(args.env):  # the preference runs' Atari stack, with its own HideReward
            from prefdist.envs.atari import make_atari_env

            return make_atari_env(args.env)
        return HideReward(gym.make(args.env))

    def log(row: dict[str, float]) -> None:
        if not args.quiet:
            print(json.dumps({k: round(v, 4) for k, v in row.items()}), flush=True)

    result = train(
        env_fn, default_preset(args.env, args.algo), args.total_steps, args.seed, log=log
    )
    # Training episodes (stochastic policy) of the last 10% of the budget.
    last = [r for s, r in result.episodes if s > 0.9 * args.total_steps]
    last_rates = [r for s, r in result.reward_rate if s > 0.9 * args.total_steps]
    n_eval = 0 if is_atari_id(args.env) else args.eval_episodes
    summary = {
        "env": args.env,
        "algo": args.algo,
        "seed": args.seed,
        "env_steps": result.curve[-1][0],
        "train_return_last10pct": round(float(np.mean(last)), 1) if last else float("nan"),
        "train_episodes_last10pct": len(last),
        "train_reward_per_step_last10pct": round(float(np.mean(last_rates)), 4),
        "eval_return": (
            round(evaluate(result.policy, env_fn, n_eval), 1) if n_eval > 0 else float("nan")
        ),
        "steps_per_second": round(result.steps_per_second, 1),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
