"""The ``prefdist`` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from prefdist.envs.tasks import describe_presets


def _presets(_: argparse.Namespace) -> int:
    rows = describe_presets()
    print(f"{'preset':<26} {'env id':<28} {'clip':>10} {'learner':<8} description")
    for row in rows:
        clip = f"{row['segment_length']} steps"
        print(f"{row['name']:<26} {row['env_id']:<28} {clip:>10} {row['learner']:<8} "
              f"{row['description']}")
    return 0


def _progress(row: dict) -> None:
    parts = [f"steps {row['env_steps']:>8}", f"return {row['true_return']:>9.1f}"]
    if "labels" in row:
        parts += [f"labels {row['labels']:>5}", f"acc {row['heldout_accuracy']:.2f}",
                  f"r-corr {row['reward_pearson']:.2f}", f"r̂ v{row['reward_version']}"]
    parts.append(f"{row['steps_per_second']:>6.0f} steps/s")
    print("  ".join(parts), flush=True)


def _train(args: argparse.Namespace) -> int:
    from prefdist.runtime.run import Run, RunConfig, override

    if args.feedback == "human":
        print("prefdist: --feedback human needs the gRPC labelling service, which is not built "
              "yet; use --feedback oracle or true-reward", file=sys.stderr)
        return 2
    try:
        config = RunConfig(task=args.preset, feedback=args.feedback, seed=args.seed)
        if args.steps is not None:
            config = override(config, [f"steps={args.steps}"])
        if args.labels is not None:
            config = override(config, [f"labels={args.labels}"])
        config = override(config, args.set)
        run_dir = Path(args.run_dir or f"runs/{args.preset}-{args.feedback}-s{args.seed}")
        run = Run(config, run_dir, progress=None if args.quiet else _progress)
    except ValueError as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    if (run_dir / "config.json").exists():
        print(f"prefdist: {run_dir} already holds a run; pass another --run-dir",
              file=sys.stderr)
        return 2
    print(f"training {run.task.name} with {config.feedback} feedback for {config.steps} steps"
          f" -> {run_dir}", flush=True)
    summary = run.run()
    print(json.dumps(summary))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="prefdist",
        description="Deep reinforcement learning from human preferences.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    presets = sub.add_parser("presets", help="list the task presets and their settings")
    presets.set_defaults(func=_presets)
    train = sub.add_parser("train", help="train an agent from preferences (or the true reward)")
    train.add_argument("preset", help="a preset (see `prefdist presets`) or a Gymnasium env id")
    train.add_argument("--feedback", choices=("oracle", "human", "true-reward"),
                       default="oracle")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--steps", type=int, help="RL env steps (default 100000)")
    train.add_argument("--labels", type=int, help="label budget (default 200)")
    train.add_argument("--run-dir", help="where config, metrics and labels go")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a run setting (task.FIELD for the task)")
    train.add_argument("--quiet", action="store_true")
    train.set_defaults(func=_train)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
