"""The ``prefdist`` command."""

from __future__ import annotations

import argparse
import sys

from prefdist.envs.tasks import describe_presets


def _presets(_: argparse.Namespace) -> int:
    rows = describe_presets()
    print(f"{'preset':<26} {'env id':<28} {'clip':>10} {'learner':<8} description")
    for row in rows:
        clip = f"{row['segment_length']} steps"
        print(f"{row['name']:<26} {row['env_id']:<28} {clip:>10} {row['learner']:<8} "
              f"{row['description']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="prefdist",
        description="Deep reinforcement learning from human preferences.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    presets = sub.add_parser("presets", help="list the task presets and their settings")
    presets.set_defaults(func=_presets)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
