"""The reward CNN ensemble's speed on Pong frames: this tree against another commit, side by side.

Both sides run the same measurement, each in its own process with its own ``prefdist`` on
``PYTHONPATH`` (the other commit's is exported with ``git archive`` into a temporary
directory), alternating ``--rounds`` times so that machine load hits both alike:

* ``fit_fps``: frames (4-frame observation stacks) through the paper's 3-member ensemble per
  second of :meth:`RewardFitter.train`, forward and backward, counting every member's
  minibatch frames (64 pairs x 2 clips x 25 steps a step) and its evaluation pass.
* ``infer_fps``: frames per second of :meth:`RewardModel.predict` on one worker's rollout
  (the paper's 16 envs x 5 steps = 80 stacks), the call each env worker makes per rollout,
  and ``infer_big_fps`` on 2,000 stacks (normalisation refreshes, query selection).

The segments are real Pong frames (random play, seed 0), ``--labels`` random pairs of them
labeled by the synthetic oracle. ``torch`` runs on ``--threads`` threads (1: what a run's
reward model and workers use), and each side sets up malloc as its runs do (this tree:
``prefdist.core.memory.reuse_freed_memory``). The last line is ``key=value`` pairs, ratios
``this / other``. Example::

    python tools/bench/reward_cnn.py --against c125c49 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
# The last commit before the reward CNN's CPU work of issue 15.
DEFAULT_AGAINST = "c125c49"


def measure(threads: int, labels: int, fit_steps: int, seed: int) -> dict[str, float]:
    """One side's figures, in this process with whatever ``prefdist`` is importable."""
    import numpy as np
    import torch

    from prefdist.envs.recorder import random_policy_segments
    from prefdist.envs.tasks import make_env, resolve_task
    from prefdist.labels.oracle import SyntheticOracle
    from prefdist.reward.fitting import FitConfig, RewardFitter
    from prefdist.reward.model import RewardModel, RewardNetSpec

    torch.set_num_threads(threads)
    try:  # as a run's reward model and workers do (absent before issue 15)
        from prefdist.core.memory import reuse_freed_memory
    except ImportError:
        pass
    else:
        reuse_freed_memory()
    task = resolve_task("pong")
    segments = random_policy_segments(task, max(80, labels // 2), seed)  # 2,000+ stacks
    env = make_env(task)
    spec = RewardNetSpec(env.observation_space, env.action_space, members=3, kind="cnn",
                         target_std=task.reward_std)
    env.close()
    model = RewardModel(spec, seed=seed)
    fitter = RewardFitter(model, FitConfig(), seed=seed)
    oracle = SyntheticOracle(seed=seed)
    rng = np.random.default_rng(seed)
    for s in segments:
        fitter.add_segment(s.id, s.obs, s.acts)
    for _ in range(labels):
        left, right = rng.choice(len(segments), 2, replace=False)
        choice = oracle.label(segments[left], segments[right])
        fitter.add_comparison(segments[left].id, segments[right].id, choice.mu)
    members, k = spec.members, task.segment_length
    bs = fitter.config.batch_size
    fitter.train(epochs=bs / labels)  # warm-up: one step
    started = time.perf_counter()
    stats = fitter.train(epochs=fit_steps * bs / labels)
    fit_seconds = time.perf_counter() - started
    fit_frames = members * 2 * k * (stats.steps * bs + labels)  # minibatches + evaluation

    obs = np.concatenate([s.obs for s in segments])
    acts = np.concatenate([s.acts for s in segments])
    small, big = obs[:80], obs[:2000]

    def rate(batch: np.ndarray, repeats: int) -> float:
        model.predict(batch, acts[: len(batch)])
        t = time.perf_counter()
        for _ in range(repeats):
            model.predict(batch, acts[: len(batch)])
        return repeats * len(batch) / (time.perf_counter() - t)

    return {"fit_fps": fit_frames / fit_seconds, "infer_fps": rate(small, 20),
            "infer_big_fps": rate(big, 2)}


def _side(tree: Path, args: argparse.Namespace) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    code = (f"import sys, json; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"import reward_cnn; print(json.dumps(reward_cnn.measure({args.threads}, "
            f"{args.labels}, {args.fit_steps}, {args.seed})))")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tempfile.gettempdir(),
                         capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"measuring {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def export(commit: str, into: Path) -> Path:
    """``prefdist/`` as of ``commit``, under ``into``."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit, "prefdist"],
                             capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"git archive {commit} failed: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--against", default=DEFAULT_AGAINST,
                   help=f"the commit to compare with (default {DEFAULT_AGAINST})")
    p.add_argument("--rounds", type=int, default=3, help="alternations of the two sides")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--labels", type=int, default=100, help="comparisons in the dataset")
    p.add_argument("--fit-steps", type=int, default=3, help="minibatch steps timed per round")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="prefdist-against-") as tmp:
        other = export(args.against, Path(tmp))
        results: dict[str, list[dict[str, float]]] = {"this": [], "other": []}
        for r in range(args.rounds):
            for name, tree in (("other", other), ("this", REPO)):
                results[name].append(_side(tree, args))
                print(f"round {r + 1} {name:5s} " + " ".join(
                    f"{k}={v:.0f}" for k, v in results[name][-1].items()), flush=True)

    def median(name: str, key: str) -> float:
        values = sorted(row[key] for row in results[name])
        return values[len(values) // 2]

    figures: dict[str, float] = {}
    for key in ("fit_fps", "infer_fps", "infer_big_fps"):
        figures[f"{key}_this"] = median("this", key)
        figures[f"{key}_other"] = median("other", key)
        figures[f"{key}_ratio"] = figures[f"{key}_this"] / figures[f"{key}_other"]
    print(" ".join(f"{k}={v:.3f}" if k.endswith("ratio") else f"{k}={v:.0f}"
                   for k, v in figures.items()))
    return figures


if __name__ == "__main__":
    main()
