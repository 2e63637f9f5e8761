"""Stable-Baselines3 PPO learning Pendulum-v1 from synthetic-oracle preferences through
``prefdist serve`` (``pip install -e '.[sb3]'``)::

    python examples/sb3_ppo.py                      # starts `prefdist serve pendulum` itself
    python examples/sb3_ppo.py --run-dir runs/s     # ... or joins the one serving there

Without ``--run-dir`` of a serving run it starts ``prefdist serve pendulum --steps STEPS
--labels LABELS`` in a subprocess (its run directory: ``runs/sb3-ppo-s{SEED}``), reads the
address and the oracle token from ``RUN_DIR/services.json`` and ``tokens.json``, trains PPO
on r̂ through :class:`prefdist.integrations.PreferenceVecEnv` (the run's oracle judges the
clips by the true reward, which the wrapper computes and sends with the oracle's token),
then prints the true return of the trained policy against a random policy's. A few
minutes on 2 cores (40k steps took 190-230 s on a 2-core machine shared with other jobs).

The hyperparameters are rl-zoo's for Pendulum-v1 PPO (n_envs 4, n_steps 1024, gae_lambda
0.95, gamma 0.9, n_epochs 10, ent_coef 0, learning rate 1e-3, clip 0.2, gSDE resampled
every 4 steps).
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from prefdist.integrations.runs import SERVICES_FILE, join_run, labels_in, serve_run

ENV_ID = "Pendulum-v1"
PPO_SETTINGS: dict[str, Any] = {
    "n_steps": 1024, "gae_lambda": 0.95, "gamma": 0.9, "n_epochs": 10, "ent_coef": 0.0,
    "learning_rate": 1e-3, "clip_range": 0.2, "use_sde": True, "sde_sample_freq": 4,
}
N_ENVS = 4


@dataclass(frozen=True)
class Result:
    trained_return: float  # mean true return of the trained (deterministic) policy
    random_return: float  # ... of the uniformly random policy, on the same episode seeds
    steps: int
    reward_model_version: int
    seconds: float


def true_return(policy: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int) -> float:
    """Mean return of ``policy`` on the env's own (true) reward."""
    env = gym.make(ENV_ID)
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def train(target: str, token: str, steps: int, seed: int = 0, eval_episodes: int = 10,
          verbose: int = 0, **ppo: Any) -> Result:
    """PPO through PreferenceVecEnv for ``steps`` env steps, then the true returns.
    ``ppo``: settings that replace PPO_SETTINGS'."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from prefdist.integrations import PreferenceVecEnv

    started = time.monotonic()
    settings = {**PPO_SETTINGS, **ppo}
    # reward_hold: each rollout of n_steps is scored by one version of r̂.
    venv = PreferenceVecEnv(make_vec_env(ENV_ID, n_envs=N_ENVS, seed=seed), target=target,
                            token=token, reward_hold=settings["n_steps"])
    try:
        model = PPO("MlpPolicy", venv, seed=seed, verbose=verbose, device="cpu", **settings)
        model.learn(total_timesteps=steps)
        version = venv.reward_model_version
    finally:
        venv.close()
    seconds = time.monotonic() - started
    space = gym.make(ENV_ID).action_space
    space.seed(seed)
    eval_seed = 10_000 + seed
    trained = true_return(lambda o: model.predict(o, deterministic=True)[0], eval_episodes,
                          eval_seed)
    random = true_return(lambda o: space.sample(), eval_episodes, eval_seed)
    return Result(trained, random, steps, version, seconds)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--labels", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", type=Path, help="a serving run's directory to join, or "
                        "where the one this starts goes (default runs/sb3-ppo-s{SEED})")
    parser.add_argument("--serve-arg", action="append", default=[], metavar="ARG",
                        help="an extra argument for `prefdist serve`, e.g. "
                        "--serve-arg=--set --serve-arg=pretrain_epochs=10")
    args = parser.parse_args(argv)
    # Small MLPs: one torch thread is the fastest on a CPU and leaves the other cores to
    # prefdist serve's reward fitting.
    torch.set_num_threads(1)
    run_dir = args.run_dir or Path("runs") / f"sb3-ppo-s{args.seed}"
    if args.run_dir is not None and (run_dir / SERVICES_FILE).exists():
        run = join_run(run_dir)
        result = train(run.address, run.token, args.steps, args.seed, verbose=1)
    else:
        serve_args = ["--steps", str(args.steps), "--labels", str(args.labels),
                      "--seed", str(args.seed), *args.serve_arg]
        with serve_run("pendulum", run_dir, *serve_args) as run:
            result = train(run.address, run.token, args.steps, args.seed, verbose=1)
            with contextlib.suppress(subprocess.TimeoutExpired):
                run.process.wait(timeout=60)  # it finishes at --steps, with a checkpoint
    print(f"true return: trained {result.trained_return:.1f}, random "
          f"{result.random_return:.1f} ({result.steps} steps, {labels_in(run_dir)} labels, "
          f"reward model v{result.reward_model_version}, {result.seconds:.0f} s; run "
          f"directory {run_dir})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
