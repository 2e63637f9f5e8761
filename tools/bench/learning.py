"""Learning from preferences against learning from the true reward, side by side.

For each seed, runs the preset with the synthetic oracle's preferences and then with the
true reward (same learner, steps, seed and placement), one run at a time so each has the
machine to itself, each in a fresh process through the real CLI. Prints a final line of
``key=value`` pairs:

* ``pref_return`` / ``true_return``: mean over seeds of the true return of the last 16
  training episodes, the measure of the paper's learning curves;
* ``pref_eval_return`` / ``true_eval_return`` / ``eval_return_ratio``: the same for the
  final policy acting deterministically (``prefdist eval``, 10 episodes, reset seeds
  10,000+);
* ``return_ratio``: (pref − random) / (true − random), with ``random`` the uniformly random
  policy's mean episode return, so it reads the same for positive and negative rewards;
* ``pref_sps`` / ``true_sps`` / ``sps_ratio``: RL env steps per second after pretraining;
* ``labels``: labels used per preference run.

Example::

    python tools/bench/learning.py --preset pendulum --labels 200 --steps 100000 --seeds 3
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from prefdist.envs.tasks import resolve_task
from prefdist.runtime.evaluate import evaluate, random_policy_return


def train(preset: str, feedback: str, seed: int, args: argparse.Namespace,
          workdir: Path) -> dict:
    run_dir = workdir / f"{feedback}-s{seed}"
    cmd = [sys.executable, "-m", "prefdist.cli", "train", preset, "--feedback", feedback,
           "--seed", str(seed), "--steps", str(args.steps), "--labels", str(args.labels),
           "--run-dir", str(run_dir), "--quiet", "--set", f"placement={args.placement}"]
    for kv in args.set:
        cmd += ["--set", kv]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    summary = json.loads((run_dir / "summary.json").read_text())
    summary["eval_return"] = evaluate(run_dir, episodes=10, seed=10_000).mean_return
    print(f"{feedback:>11} seed {seed}: eval {summary['eval_return']:9.1f}  "
          f"train {summary['true_return_final']:9.1f}  "
          f"{summary['steps_per_second']:7.0f} steps/s  labels {summary['labels']}", flush=True)
    return summary


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="pendulum")
    p.add_argument("--labels", type=int, default=200)
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--placement", default="ray", choices=("ray", "local"))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra run settings for both runs")
    p.add_argument("--keep", help="keep run directories here instead of a temp dir")
    args = p.parse_args(argv)

    base = random_policy_return(resolve_task(args.preset))
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(args.keep or tmp)
        pref, true = [], []
        for seed in range(args.seeds):
            pref.append(train(args.preset, "oracle", seed, args, workdir))
            true.append(train(args.preset, "true-reward", seed, args, workdir))

    def mean(rows: list[dict], key: str) -> float:
        return float(np.mean([r[key] for r in rows]))

    pref_return, true_return = mean(pref, "true_return_final"), mean(true, "true_return_final")
    pref_eval, true_eval = mean(pref, "eval_return"), mean(true, "eval_return")
    pref_sps, true_sps = mean(pref, "steps_per_second"), mean(true, "steps_per_second")
    result = {
        "preset": args.preset,
        "seeds": args.seeds,
        "steps": args.steps,
        "placement": args.placement,
        "random_return": round(base, 1),
        "pref_return": round(pref_return, 1),
        "true_return": round(true_return, 1),
        "return_ratio": round((pref_return - base) / (true_return - base), 3),
        "pref_eval_return": round(pref_eval, 1),
        "true_eval_return": round(true_eval, 1),
        "eval_return_ratio": round((pref_eval - base) / (true_eval - base), 3),
        "pref_sps": round(pref_sps, 1),
        "true_sps": round(true_sps, 1),
        "sps_ratio": round(pref_sps / true_sps, 3),
        "labels": int(mean(pref, "labels")),
        "pref_returns": ",".join(f"{r['true_return_final']:.1f}" for r in pref),
        "true_returns": ",".join(f"{r['true_return_final']:.1f}" for r in true),
    }
    print(" ".join(f"{k}={v}" for k, v in result.items()))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
