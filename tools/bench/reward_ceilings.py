"""What predictors that are *not* learned from preferences reach on the reward-fit bench's data.

Takes exactly the segments and held-out pairs of ``tools/bench/reward_fit.py`` (same task,
segment length, label count and seed) and prints, for each predictor, held-out preference
accuracy and per-step Pearson r with the true reward, so the bench's figures can be read
against what the data allows:

* ``feature``: one observation feature alone, no learning (``--feature``; for HalfCheetah
  index 8 is the root's x-velocity);
* ``linear_steps``: least squares on (o, a, a², 1) fitted to every step's true reward;
* ``linear_returns``: the same linear model fitted to the exact returns of the segments;
* ``mlp_steps``: the paper's reward MLP (one member) regressed on every step's true reward.

Example::

    python tools/bench/reward_ceilings.py --task HalfCheetah-v5 --labels 700 \
        --segment-steps 15 --seed 0
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reward_fit import collect

from prefdist.core.types import Segment
from prefdist.envs.tasks import make_env, resolve_task
from prefdist.reward.model import RewardModel, RewardNetSpec


def _steps(segments: list[Segment]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obs = np.concatenate([s.obs for s in segments]).reshape(-1, segments[0].obs[0].size)
    acts = np.concatenate([s.acts for s in segments]).reshape(len(obs), -1)
    return obs.astype(np.float64), acts.astype(np.float64), np.concatenate(
        [s.truth.rewards for s in segments])


def _linear_features(obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
    return np.concatenate([obs, acts, acts**2, np.ones((len(obs), 1))], axis=1)


def score(predict: Callable[[np.ndarray, np.ndarray], np.ndarray], test: list[Segment],
          k: int) -> tuple[float, float]:
    """Held-out accuracy on the pairs (2i, 2i+1), as the bench pairs them, and per-step r."""
    obs, acts, true = _steps(test)
    pred = predict(obs, acts)
    left_pred, right_pred = pred.reshape(-1, 2, k).sum(-1).T
    left_true, right_true = true.reshape(-1, 2, k).sum(-1).T
    decided = left_true != right_true
    accuracy = np.mean(((left_pred > right_pred) == (left_true > right_true))[decided])
    return float(accuracy), float(np.corrcoef(pred, true)[0, 1])


def main(argv: list[str] | None = None) -> dict[str, tuple[float, float]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="HalfCheetah-v5")
    p.add_argument("--labels", type=int, default=700)
    p.add_argument("--segment-steps", type=int, default=15)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--heldout-pairs", type=int, default=1000)
    p.add_argument("--feature", type=int, default=8, help="observation index for 'feature'")
    p.add_argument("--epochs", type=int, default=200, help="passes for mlp_steps")
    args = p.parse_args(argv)
    k = args.segment_steps
    train = collect(args.task, k, 2 * args.labels, args.seed)
    test = collect(args.task, k, 2 * args.heldout_pairs, args.seed + 10_000)
    obs, acts, rewards = _steps(train)

    results: dict[str, tuple[float, float]] = {}
    results["feature"] = score(lambda o, a: o[:, args.feature], test, k)
    w = np.linalg.lstsq(_linear_features(obs, acts), rewards, rcond=None)[0]
    results["linear_steps"] = score(lambda o, a: _linear_features(o, a) @ w, test, k)
    sums = _linear_features(obs, acts).reshape(-1, k, len(w)).sum(axis=1)
    w_ret = np.linalg.lstsq(sums, rewards.reshape(-1, k).sum(axis=1), rcond=None)[0]
    results["linear_returns"] = score(lambda o, a: _linear_features(o, a) @ w_ret, test, k)

    env = make_env(resolve_task(args.task, segment_steps=k))
    model = RewardModel(RewardNetSpec(env.observation_space, env.action_space, members=1,
                                      normalise=False), seed=args.seed)
    env.close()
    nets = model.nets
    o_t = torch.as_tensor(obs, dtype=torch.float32).reshape(-1, *env.observation_space.shape)
    a_t = torch.as_tensor(acts, dtype=torch.float32).reshape(-1, *env.action_space.shape)
    r_t = torch.as_tensor(rewards, dtype=torch.float32)
    nets.update_input_stats(o_t)
    optimiser = torch.optim.Adam(nets.parameters(), lr=1e-3)
    nets.train()
    for _ in range(args.epochs):
        for idx in torch.randperm(len(r_t)).split(256):
            loss = (nets(o_t[idx], a_t[idx])[0] - r_t[idx]).pow(2).mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
    nets.eval()
    results["mlp_steps"] = score(
        lambda o, a: model.raw_rewards(o.astype(np.float32), a.astype(np.float32))[0], test, k)

    for name, (accuracy, pearson) in results.items():
        print(f"predictor={name} heldout_accuracy={accuracy:.3f} reward_pearson={pearson:.3f}")
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
