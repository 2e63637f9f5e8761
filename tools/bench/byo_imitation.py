"""Arm (a) of ``byo.py``: imitation 1.x preference comparisons with SB3 PPO as its agent.

Runs under imitation's own venv (see ``byo.py``'s docstring for how to make it), never
under this project's: it imports only imitation, SB3, gymnasium and ``byo_common``. Prints
one JSON line: ``return`` (mean true return of the final policy over the eval episodes),
``wall_s`` (from the start of training to its end, eval excluded), ``cpu_s`` (CPU seconds
meanwhile), ``steps`` (PPO's env steps), ``labels`` (comparisons gathered) and the settings
it ran with.

The preference machinery is imitation's documented defaults for preference comparisons
(``imitation.scripts.config.train_preference_comparisons``), except where the bench fixes
the task's budget:

* reward net: ``BasicRewardNet`` (obs + action, 32x32, RunningNorm on its inputs) wrapped
  in ``NormalizedRewardNet`` (RunningNorm on its output), as ``make_reward_net`` builds it;
* ``RandomFragmenter``; ``SyntheticGatherer`` with ``temperature=0``: the better fragment
  by true return, the paper's (and prefdist's default oracle's) deterministic labels, not
  imitation's default Boltzmann draws at temperature 1;
* ``BasicRewardTrainer``: cross-entropy loss, 3 epochs per iteration, batch 32, lr 1e-3;
  ``initial_epoch_multiplier`` 200, ``initial_comparison_frac`` 0.1, ``transition_oversampling``
  1, ``query_schedule`` "hyperbolic", ``exploration_frac`` 0;
* ``fragment_length`` = prefdist's segment length for the task (30 steps, 1.5 s);
  ``total_comparisons`` = the label budget; ``num_iterations`` = the task's (Pendulum: 24, one
  PPO update for each of its 25 training rounds; HalfCheetah: 50).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from byo_common import TASKS, evaluate, make_ppo


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=sorted(TASKS), default="pendulum")
    p.add_argument("--steps", type=int, required=True,
                   help="the step budget (rounded up as BenchTask.rl_steps does)")
    p.add_argument("--labels", type=int, required=True)
    p.add_argument("--iterations", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--eval-seed", type=int, default=10_000)
    args = p.parse_args(argv)

    import torch
    from imitation.algorithms import preference_comparisons as pc
    from imitation.data.wrappers import RolloutInfoWrapper
    from imitation.rewards.reward_nets import BasicRewardNet, NormalizedRewardNet
    from imitation.util import logger as imit_logger
    from imitation.util.networks import RunningNorm
    from imitation.util.util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    task = TASKS[args.task]
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    venv = make_vec_env(task.legacy_env_id, rng=rng, n_envs=task.n_envs,
                        post_wrappers=[lambda env, _: RolloutInfoWrapper(env)])
    obs_norm = None
    if task.normalize:
        # Observations only: the gatherer must see true rewards, and imitation normalizes
        # its learned reward itself (NormalizedRewardNet).
        venv = obs_norm = VecNormalize(venv, norm_obs=True, norm_reward=False)

    tmp = tempfile.mkdtemp(prefix="byo-imitation-")
    started, cpu = time.perf_counter(), time.process_time()
    reward_net = NormalizedRewardNet(
        BasicRewardNet(venv.observation_space, venv.action_space,
                       normalize_input_layer=RunningNorm),
        RunningNorm,
    )
    agent = make_ppo(venv, task, args.seed)
    trainer = pc.AgentTrainer(algorithm=agent, reward_fn=reward_net, venv=venv,
                              exploration_frac=0.0, rng=rng)
    comparisons = pc.PreferenceComparisons(
        trainer,
        reward_net,
        num_iterations=args.iterations,
        fragmenter=pc.RandomFragmenter(warning_threshold=0, rng=rng),
        preference_gatherer=pc.SyntheticGatherer(temperature=0, rng=rng),
        reward_trainer=pc.BasicRewardTrainer(pc.PreferenceModel(reward_net),
                                             loss=pc.CrossEntropyRewardLoss(), epochs=3,
                                             rng=rng),
        fragment_length=task.segment_length,
        transition_oversampling=1,
        initial_comparison_frac=0.1,
        initial_epoch_multiplier=200.0,
        allow_variable_horizon=False,
        query_schedule="hyperbolic",
        custom_logger=imit_logger.configure(folder=tmp, format_strs=[]),
    )
    comparisons.train(total_timesteps=task.imitation_timesteps(args.steps, args.iterations),
                      total_comparisons=args.labels)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    shutil.rmtree(tmp, ignore_errors=True)
    if obs_norm is not None:
        obs_norm.training = False
    result = {
        "arm": "imitation",
        "return": evaluate(agent, task.legacy_env_id, args.eval_episodes, args.eval_seed,
                           obs_norm),
        "wall_s": wall,
        "cpu_s": cpu,
        "steps": int(agent.num_timesteps),
        "labels": len(comparisons.dataset),
        "env_id": task.legacy_env_id,
        "iterations": args.iterations,
        "fragment_length": task.segment_length,
    }
    print(json.dumps(result), flush=True)
    return result


if __name__ == "__main__":
    main()
