"""What the three arms of ``byo.py`` share: the tasks, SB3 PPO's settings, the step budget
and the evaluation of a final policy.

Imported both by ``byo.py`` (this project's venv: gymnasium 1.x, SB3 2.x) and by
``byo_imitation.py`` (imitation's venv: gymnasium 0.29, SB3 2.2), so it needs only
gymnasium, numpy, torch and Stable-Baselines3, and nothing from prefdist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from torch import nn


@dataclass(frozen=True)
class BenchTask:
    """One task of the bench: its env, preset, budget defaults and rl-zoo's PPO settings."""

    preset: str  # what `prefdist serve` is given
    env_id: str  # gymnasium 1.x id (this project's venv)
    legacy_env_id: str  # gymnasium 0.29 id (imitation's venv): the same model and reward
    segment_length: int  # prefdist's clip length for the task = imitation's fragment_length
    labels: int
    steps: int
    iterations: int  # imitation's num_iterations (PPO updates are spread evenly over them)
    n_envs: int
    normalize: bool  # rl-zoo's `normalize: true`: VecNormalize on observations and reward
    ppo: dict[str, Any] = field(default_factory=dict)

    @property
    def rollout(self) -> int:
        """Env steps per PPO update (n_envs x n_steps)."""
        return self.n_envs * int(self.ppo["n_steps"])

    def rl_steps(self, steps: int, iterations: int) -> int:
        """``steps`` rounded up to whole PPO updates spread evenly over imitation's loop.

        SB3 stops only at the end of a rollout, and imitation 1.0.1 trains its agent once
        per entry of its query schedule, which has ``iterations + 1`` entries (the initial
        comparisons, then one per iteration), each for ``total_timesteps // iterations``
        steps. Every arm is given this same exact multiple of the rollout;
        :meth:`imitation_timesteps` is what to pass imitation to get it.
        """
        updates = math.ceil(steps / self.rollout)
        per_round = math.ceil(updates / (iterations + 1))
        return per_round * (iterations + 1) * self.rollout

    def imitation_timesteps(self, steps: int, iterations: int) -> int:
        """imitation's ``total_timesteps`` that makes it run ``rl_steps(steps, iterations)``."""
        return self.rl_steps(steps, iterations) // (iterations + 1) * iterations


# rl-baselines3-zoo's hyperparams/ppo.yml: Pendulum-v1 (tuned) and HalfCheetah-v3 (tuned;
# the same settings serve v4/v5, whose model and reward are v3's).
TASKS: dict[str, BenchTask] = {
    "pendulum": BenchTask(
        preset="pendulum", env_id="Pendulum-v1", legacy_env_id="Pendulum-v1",
        segment_length=30, labels=200, steps=100_000, iterations=24, n_envs=4,
        normalize=False,
        ppo=dict(n_steps=1024, gae_lambda=0.95, gamma=0.9, n_epochs=10, ent_coef=0.0,
                 learning_rate=1e-3, clip_range=0.2, use_sde=True, sde_sample_freq=4),
    ),
    "half-cheetah": BenchTask(
        preset="HalfCheetah-v5", env_id="HalfCheetah-v5", legacy_env_id="HalfCheetah-v4",
        segment_length=30, labels=700, steps=200_000, iterations=50, n_envs=1,
        normalize=True,
        ppo=dict(batch_size=64, n_steps=512, gamma=0.98, learning_rate=2.0633e-05,
                 ent_coef=0.000401762, clip_range=0.1, n_epochs=20, gae_lambda=0.92,
                 max_grad_norm=0.8, vf_coef=0.58096,
                 policy_kwargs=dict(log_std_init=-2, ortho_init=False,
                                    activation_fn=nn.ReLU,
                                    net_arch=dict(pi=[256, 256], vf=[256, 256]))),
    ),
}


def make_ppo(venv: Any, task: BenchTask, seed: int) -> Any:
    """SB3 PPO with the task's rl-zoo settings on ``venv``, on the CPU, one torch thread
    (the same in every arm; small MLPs run no faster on more)."""
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)

    return PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **task.ppo)


def evaluate(model: Any, env_id: str, episodes: int, seed: int,
             obs_norm: Any | None = None) -> float:
    """Mean true return of ``model`` acting deterministically over ``episodes`` episodes,
    reset seeds ``seed``, ``seed + 1``, ...; ``obs_norm`` (a VecNormalize) normalizes the
    observations as in training, with its statistics frozen."""
    env = gym.make(env_id)
    returns = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            total, done = 0.0, False
            while not done:
                x = obs_norm.normalize_obs(obs) if obs_norm is not None else obs
                action, _ = model.predict(x, deterministic=True)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return float(np.mean(returns))
