"""How well and how fast the reward ensemble fits synthetic preferences on a Gymnasium task.

Collects segments from the random policy, labels random pairs with the synthetic oracle (true
return, exact ties as ties), fits the paper's ensemble with every default trick, and measures
on *held-out* segments (collected with another seed, never trained on):

* ``heldout_accuracy``: how often r̂ summed over a segment prefers the segment the oracle did;
* ``reward_pearson``: correlation of r̂ with the oracle's per-step reward;
* ``fit_seconds`` and ``fit_throughput`` (comparisons x epochs per second);
* ``infer_us_per_step``: r̂ cost per env step, batched (1,024 steps) and single-step.

The last line is ``key=value`` pairs. Example::

    python tools/bench/reward_fit.py --task HalfCheetah-v5 --labels 700 --segment-steps 15 --seed 0
"""

from __future__ import annotations

import argparse
import ast
import sys
import time
from importlib.metadata import version

import numpy as np
import torch

from prefdist.core.types import Segment
from prefdist.envs.recorder import random_policy_segments
from prefdist.envs.tasks import make_env, resolve_task
from prefdist.labels.oracle import SyntheticOracle
from prefdist.reward.fitting import FitConfig, RewardFitter, preference_accuracy
from prefdist.reward.model import RewardModel, RewardNetSpec


def collect(task: str, segment_steps: int, n_segments: int, seed: int) -> list[Segment]:
    """``n_segments`` segments of the uniformly random policy, one env, consecutive episodes,
    in a random order: consecutive segments of one trajectory are alike, and pairing
    neighbours would ask only near-ties, which no query pool does."""
    segments = random_policy_segments(resolve_task(task, segment_steps=segment_steps),
                                      n_segments, seed)
    order = np.random.default_rng(seed).permutation(len(segments))
    return [segments[i] for i in order]


def _literal(text: str) -> object:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def oracle_mu(oracle: SyntheticOracle, left: list[Segment], right: list[Segment]) -> np.ndarray:
    return np.array([c.mu for c in oracle.label_batch(left, right)], dtype=np.float64)


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="Pendulum-v1", help="a preset name or Gymnasium env id")
    p.add_argument("--labels", type=int, default=700, help="labeled comparisons to fit")
    p.add_argument("--segment-steps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=100, help="passes over the labels")
    p.add_argument("--heldout-pairs", type=int, default=1000)
    p.add_argument("--members", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 per process here)")
    p.add_argument("--fit", action="append", default=[], metavar="KEY=VALUE",
                   help="FitConfig override, e.g. --fit random_response=0 (an ablation)")
    args = p.parse_args(argv)
    fit_config = FitConfig(**{k: _literal(v) for k, v in (kv.split("=", 1) for kv in args.fit)})
    torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    train = collect(args.task, args.segment_steps, 2 * args.labels, args.seed)
    test = collect(args.task, args.segment_steps, 2 * args.heldout_pairs, args.seed + 10_000)
    collect_seconds = time.perf_counter() - t0

    probe = resolve_task(args.task, segment_steps=args.segment_steps)
    env = make_env(probe)
    spec = RewardNetSpec(env.observation_space, env.action_space, members=args.members,
                         target_std=probe.reward_std)
    env.close()
    model = RewardModel(spec, seed=args.seed)
    fitter = RewardFitter(model, fit_config, seed=args.seed)
    oracle = SyntheticOracle(seed=args.seed)
    for seg in train:
        fitter.add_segment(seg.id, seg.obs, seg.acts, seg.truth.ret)
    mu = oracle_mu(oracle, train[0::2], train[1::2])
    for left, right, m in zip(train[0::2], train[1::2], mu, strict=True):
        fitter.add_comparison(left.id, right.id, m)

    t0 = time.perf_counter()
    for _ in range(args.epochs):  # one epoch per round: L2 adapts after each, as when online
        stats = fitter.train(epochs=1)
    fit_seconds = time.perf_counter() - t0
    train_obs = np.concatenate([s.obs for s in train])
    train_acts = np.concatenate([s.acts for s in train])
    model.update_normalisation(train_obs, train_acts, reset=True)

    lo, la = np.stack([s.obs for s in test[0::2]]), np.stack([s.acts for s in test[0::2]])
    ro, ra = np.stack([s.obs for s in test[1::2]]), np.stack([s.acts for s in test[1::2]])
    acc = preference_accuracy(model, lo, la, ro, ra, oracle_mu(oracle, test[0::2], test[1::2]))
    test_obs = np.concatenate([s.obs for s in test])
    test_acts = np.concatenate([s.acts for s in test])
    true_r = np.concatenate([s.truth.rewards for s in test])
    pearson = float(np.corrcoef(model.predict(test_obs, test_acts), true_r)[0, 1])

    batch_obs, batch_acts = test_obs[:1024], test_acts[:1024]
    reps = 50
    t0 = time.perf_counter()
    for _ in range(reps):
        model.predict(batch_obs, batch_acts)
    batched_us = (time.perf_counter() - t0) / (reps * len(batch_obs)) * 1e6
    t0 = time.perf_counter()
    for i in range(500):
        model.predict(test_obs[i : i + 1], test_acts[i : i + 1])
    single_us = (time.perf_counter() - t0) / 500 * 1e6

    result = {
        "task": args.task,
        "labels": len(fitter.data),
        "segment_steps": args.segment_steps,
        "seed": args.seed,
        "epochs": args.epochs,
        "fit": ",".join(args.fit) or "defaults",
        "heldout_accuracy": round(acc, 4),
        "reward_pearson": round(pearson, 4),
        "val_train_loss_ratio": round(float(np.nanmean(stats.loss_ratio)), 3),
        "l2_mean": float(f"{np.mean(stats.l2):.3g}"),
        "fit_seconds": round(fit_seconds, 2),
        "fit_throughput": round(len(fitter.data) * args.epochs / fit_seconds, 1),
        "infer_us_per_step_batched": round(batched_us, 2),
        "infer_us_per_step_single": round(single_us, 1),
        "collect_seconds": round(collect_seconds, 2),
        # A seed's figures move by a few hundredths between MuJoCo releases (the simulated
        # trajectories differ), so they are only comparable under the same versions.
        **{f"{name}_version": version(name) for name in ("mujoco", "gymnasium", "torch")},
    }
    print(" ".join(f"{k}={v}" for k, v in result.items()))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
