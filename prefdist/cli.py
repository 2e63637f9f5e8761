"""The ``prefdist`` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from prefdist.envs.tasks import describe_presets

if TYPE_CHECKING:
    from prefdist.runtime.run import Run


def _presets(_: argparse.Namespace) -> int:
    rows = describe_presets()
    print(f"{'preset':<26} {'env id':<28} {'clip':>10} {'learner':<8} description")
    for row in rows:
        clip = f"{row['segment_length']} steps"
        print(f"{row['name']:<26} {row['env_id']:<28} {clip:>10} {row['learner']:<8} "
              f"{row['description']}")
    return 0


def _progress(row: dict) -> None:
    # No episode may end within an update; say so rather than print nan.
    ret = row["true_return"]
    shown = f"{ret:>9.1f}" if ret == ret else f"{'-':>9}"
    parts = [f"steps {row['env_steps']:>8}", f"return {shown}"]
    if ret != ret and "true_reward_per_step" in row:  # endless episodes (Atari)
        parts[1] = f"true r/step {row['true_reward_per_step']:>8.4f}"
    if "labels" in row:
        parts += [f"labels {row['labels']:>5}", f"acc {row['heldout_accuracy']:.2f}",
                  f"r-corr {row['reward_pearson']:.2f}", f"r̂ v{row['reward_version']}"]
    parts.append(f"{row['steps_per_second']:>6.0f} steps/s")
    print("  ".join(parts), flush=True)


def _serve_progress(row: dict) -> None:
    print(f"steps {row['env_steps']:>8}  labels {row['labels']:>5}  "
          f"acc {row['heldout_accuracy']:.2f}  r-corr {row['reward_pearson']:.2f}  "
          f"r̂ v{row['reward_version']}  chunks {row.get('external_chunks', 0):>6}  "
          f"{row['steps_per_second']:>6.0f} steps/s", flush=True)


def _address_changes(args: argparse.Namespace) -> list[str]:
    """``--address A`` is ``--set placement=ray --set address=A``; the service flags are
    ``--set listen=...`` and so on."""
    changes = ["placement=ray", f"address={args.address}"] if args.address else []
    for flag, key in (("listen", "listen"), ("tokens", "tokens_file"),
                      ("tls_cert", "tls_cert"), ("tls_key", "tls_key")):
        value = getattr(args, flag, None)
        if value is not None:
            changes.append(f"{key}={value}")
    if getattr(args, "no_reflection", False):
        changes.append("reflection=false")
    if getattr(args, "insecure", False):
        changes.append("insecure=true")
    return changes


def _notice(message: str) -> None:
    print(message, flush=True)


def _start(run: Run) -> dict[str, Any] | None:
    """``run.run()``; the errors it raises before touching the run directory (no Ray cluster
    at the address, fewer CPUs than the workers ask for, a device setting that asks for a
    GPU there is none of) become one line on stderr and None. Anything raised by training
    itself propagates with its traceback."""
    from prefdist.runtime.placement import (
        ClusterUnreachable,
        DeviceUnavailable,
        NotEnoughCapacity,
    )
    from prefdist.runtime.run import RunInterrupted, RunStopped
    from prefdist.services.server import InsecureListen, PortInUse

    if run.config.serves:  # before anything starts: plaintext beyond loopback is opt-in
        server = run.config.server_config()
        try:
            server.check_transport()
        except InsecureListen as e:
            print(f"prefdist: {e}", file=sys.stderr)
            return None
        if warning := server.insecure_warning():
            print(f"prefdist: {warning}", file=sys.stderr, flush=True)
    try:
        with run.signals:  # the first SIGTERM or SIGINT stops at the next safe point
            return run.run()
    except RunInterrupted as e:
        print(f"prefdist: {e}", file=sys.stderr)
        raise SystemExit(e.status) from None
    except (ClusterUnreachable, DeviceUnavailable, NotEnoughCapacity, PortInUse) as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return None
    except RunStopped as e:
        print(f"prefdist: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        # The roles were closed on the way out; labels are committed as they arrive.
        has = run.dir.checkpoint.exists()
        print(f"prefdist: interrupted; {run.run_dir} keeps every stored label" + (
            f" and the latest checkpoint: continue with prefdist train --resume {run.run_dir}"
            if has else " (no checkpoint yet: the run stopped before its first)"),
            file=sys.stderr)
        raise SystemExit(130) from None


def _resume(args: argparse.Namespace, cls: type[Run] | None = None) -> int:
    """``train --resume RUN_DIR`` (``serve --resume``: ``cls`` ServeRun): options given
    beside it become changes to the run's settings, which :meth:`Run.resume` checks (it
    refuses those the checkpoint fixes)."""
    from prefdist.runtime.run import Run

    cls = cls or Run
    run_dir = Path(args.resume)
    if args.run_dir is not None and Path(args.run_dir) != run_dir:
        print(f"prefdist: --resume {run_dir} and --run-dir {args.run_dir} name different "
              "directories; give the run directory once, as --resume RUN_DIR", file=sys.stderr)
        return 2
    changes = [f"{key}={value}" for key, value in (
        ("task", args.preset), ("feedback", args.feedback), ("seed", args.seed),
        ("steps", args.steps), ("labels", args.labels)) if value is not None]
    changes += _address_changes(args)
    try:
        run = cls.resume(run_dir, changes + args.set,
                         progress=None if args.quiet else _progress_of(cls), notice=_notice)
    except ValueError as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    state = run.resume_from or {}
    print(f"resuming {run.task.name} at {state.get('env_steps')} steps (update "
          f"{state.get('update')}) for {run.config.steps} steps -> {run_dir}", flush=True)
    summary = _start(run)
    if summary is None:
        return 2
    if run.labels_after_checkpoint:
        print(f"took in {run.labels_after_checkpoint} labels stored after the checkpoint",
              flush=True)
    print(json.dumps(summary))
    return 0


def _progress_of(cls: type[Run]) -> Any:
    return _serve_progress if cls.serve_only else _progress


def _serve(args: argparse.Namespace) -> int:
    """``prefdist serve``: a run whose experience comes from RL code outside."""
    from prefdist.runtime.serve import ServeRun

    return _train(args, ServeRun)


def _train(args: argparse.Namespace, cls: type[Run] | None = None) -> int:
    from prefdist.runtime.run import Run, RunConfig, override

    cls = cls or Run
    if args.resume is not None:
        return _resume(args, cls)
    if args.preset is None:
        print(f"prefdist: {cls.command} needs a PRESET (see `prefdist presets`) or a "
              "Gymnasium id, or --resume RUN_DIR to continue a run", file=sys.stderr)
        return 2
    args.feedback = args.feedback or "oracle"
    args.seed = 0 if args.seed is None else args.seed
    try:
        config = RunConfig(task=args.preset, feedback=args.feedback, seed=args.seed)
        if args.steps is not None:
            config = override(config, [f"steps={args.steps}"])
        if args.labels is not None:
            config = override(config, [f"labels={args.labels}"])
        config = override(config, _address_changes(args) + args.set)
        prefix = "serve-" if cls.serve_only else ""
        run_dir = Path(args.run_dir or
                       f"runs/{prefix}{args.preset}-{args.feedback}-s{args.seed}")
        run = cls(config, run_dir, progress=None if args.quiet else _progress_of(cls),
                  notice=_notice)
    except ValueError as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    try:
        run.dir.check_new()
    except FileExistsError as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    if cls.serve_only:
        print(f"serving {run.task.name} with {config.feedback} feedback for {config.steps} "
              f"env steps of external experience -> {run_dir}", flush=True)
    else:
        print(f"training {run.task.name} with {config.feedback} feedback for {config.steps} "
              f"steps -> {run_dir}", flush=True)
    summary = _start(run)
    if summary is None:
        return 2
    print(json.dumps(summary))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from prefdist.runtime.evaluate import evaluate

    try:
        result = evaluate(args.run_dir, episodes=args.episodes, seed=args.seed, video=args.video)
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    print(result.line())
    print(json.dumps(result.to_dict()))
    return 0


def _report(args: argparse.Namespace) -> int:
    from prefdist.runtime.report import write_comparison, write_report

    try:
        paths = write_report(args.run_dir, args.out)
        if args.compare or args.random_steps:
            out = args.out if args.out is not None else args.run_dir / "report"
            paths.append(write_comparison([args.run_dir, *args.compare], out,
                                          window_steps=args.window_steps,
                                          random_steps=args.random_steps))
    except (FileNotFoundError, ValueError) as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


def _oracle(args: argparse.Namespace) -> int:
    """``prefdist oracle``: the synthetic oracle as an external client of a running training."""
    import os
    import time

    from prefdist.labels.oracle import SyntheticOracle
    from prefdist.services.client import open_channel
    from prefdist.services.oracle_client import OracleClientError, run_oracle

    target, token = args.target, args.token or os.environ.get("PREFDIST_TOKEN")
    if args.run_dir is not None:
        from prefdist.runtime.run_dir import RunDir

        run_dir = RunDir(args.run_dir)
        try:
            services = json.loads(run_dir.services.read_text())
            target = target or services["address"]
            if token is None:
                tokens = json.loads(run_dir.tokens.read_text())["tokens"]
                token = next(t["token"] for t in tokens if t["role"] == "oracle")
        except (OSError, ValueError, KeyError, StopIteration) as e:
            print(f"prefdist: {args.run_dir} has no usable services.json / tokens.json with an "
                  f"oracle token ({type(e).__name__}: {e}); is a run with --feedback human "
                  "serving there? Otherwise pass --target and --token", file=sys.stderr)
            return 2
    if not target or not token:
        print("prefdist: oracle needs --target HOST:PORT and --token TOKEN (or $PREFDIST_TOKEN),"
              " or --run-dir of a serving run", file=sys.stderr)
        return 2
    try:
        oracle = SyntheticOracle(seed=args.seed, temperature=args.temperature,
                                 error_rate=args.error_rate, cant_tell_rate=args.cant_tell_rate,
                                 tie_tolerance=args.tie_tolerance)
        channel = open_channel(target, tls_ca=args.tls_ca)
    except (ValueError, OSError) as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    from prefdist.runtime.signals import GracefulStop

    log = (lambda line: None) if args.quiet else _notice
    started = time.monotonic()
    # The first SIGTERM or SIGINT: finish the pair in hand (leased, then answered) and stop.
    stop = GracefulStop(lambda signum: log("stopping after the pair in hand"))
    try:
        with stop:
            report = run_oracle(channel, token, oracle, max_labels=args.max_labels,
                                gone_after_s=args.gone_after, log=log,
                                stop=lambda: stop.requested)
    except OracleClientError as e:
        print(f"prefdist: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        channel.close()
    seconds = time.monotonic() - started
    print(json.dumps({"labels": report.labels, "duplicates": report.duplicates,
                      "refused": report.refused, "seconds": round(seconds, 1)}))
    return 0


def _run_arguments(parser: argparse.ArgumentParser, serve: bool) -> None:
    """The options of ``train`` and ``serve``."""
    parser.add_argument("preset", nargs="?",
                        help="a preset (see `prefdist presets`) or a Gymnasium env id; "
                        "optional with --resume")
    parser.add_argument("--feedback", choices=("oracle", "human") if serve else
                        ("oracle", "human", "true-reward"), help="default oracle")
    parser.add_argument("--seed", type=int, help="default 0")
    parser.add_argument("--steps", type=int, help="env steps (default 100000)" + (
                        ": the run finishes once the external agents have taken this many"
                        if serve else ""))
    parser.add_argument("--labels", type=int, help="label budget (default 200)")
    parser.add_argument("--run-dir", help="where config, metrics and labels go")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a run setting (task.FIELD for the task)")
    parser.add_argument("--address", metavar="auto|HOST:PORT|ray://HOST:PORT",
                        help="run the roles on a Ray cluster (sets placement=ray): auto joins "
                        "the one `ray start` began on this machine, HOST:PORT names its head "
                        "(GCS, usually port 6379), ray://HOST:10001 goes through Ray Client. "
                        "Without it, placement=ray starts a private Ray on this machine")
    parser.add_argument("--listen", metavar="HOST:PORT",
                        help="serve the labeling, reward-model and status gRPC services here "
                        + ("(default 127.0.0.1:50051" if serve else
                           "(default 127.0.0.1:50051 with --feedback human")
                        + "; port 0 picks one)")
    parser.add_argument("--tokens", metavar="FILE",
                        help="bearer tokens (JSON); default $PREFDIST_TOKENS, else fresh ones in "
                        "RUN_DIR/tokens.json")
    parser.add_argument("--tls-cert", metavar="PEM", help="serve over TLS with this certificate")
    parser.add_argument("--tls-key", metavar="PEM", help="... and this private key")
    parser.add_argument("--insecure", action="store_true",
                        help="allow serving without TLS on an address beyond loopback (refused "
                        "otherwise: tokens would travel in clear text); warns at every start")
    parser.add_argument("--no-reflection", action="store_true",
                        help="turn gRPC server reflection off")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue the run in RUN_DIR from its latest checkpoint; "
                        "--steps / --set steps=N trains a finished run further")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="prefdist",
        description="Deep reinforcement learning from human preferences.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    presets = sub.add_parser("presets", help="list the task presets and their settings")
    presets.set_defaults(func=_presets)
    train = sub.add_parser("train", help="train an agent from preferences (or the true reward)")
    _run_arguments(train, serve=False)
    train.set_defaults(func=_train)
    serve = sub.add_parser(
        "serve", help="learn a reward from preferences on experience that your own RL code "
        "streams in (ExperienceService), serving r̂, labeling and status over gRPC")
    _run_arguments(serve, serve=True)
    serve.set_defaults(func=_serve)
    evaluate = sub.add_parser("eval", help="true return of a run's policy; optionally a video")
    evaluate.add_argument("run_dir", type=Path, help="a run directory (from `prefdist train`)")
    evaluate.add_argument("--episodes", type=int, default=10)
    evaluate.add_argument("--seed", type=int, default=0, help="seeds the first episode's reset")
    evaluate.add_argument("--video", type=Path, metavar="PATH.webm",
                          help="record the first episode as a WebM video")
    evaluate.set_defaults(func=_eval)
    oracle = sub.add_parser("oracle", help="label a running training's queries over gRPC with "
                            "the synthetic oracle")
    oracle.add_argument("--target", metavar="HOST:PORT", help="the run's LabelingService")
    oracle.add_argument("--token", help="an oracle-role token (default $PREFDIST_TOKEN)")
    oracle.add_argument("--run-dir", type=Path,
                        help="take the address and oracle token from this serving run")
    oracle.add_argument("--tls-ca", metavar="PEM", help="connect with TLS, trusting this CA")
    oracle.add_argument("--seed", type=int, default=0)
    oracle.add_argument("--temperature", type=float, default=0.0,
                        help="Boltzmann-rational answers at this temperature (0: always the "
                        "higher return)")
    oracle.add_argument("--error-rate", type=float, default=0.0,
                        help="fraction of answers given at random")
    oracle.add_argument("--cant-tell-rate", type=float, default=0.0)
    oracle.add_argument("--tie-tolerance", type=float, default=0.0)
    oracle.add_argument("--max-labels", type=int, help="stop after this many labels")
    oracle.add_argument("--gone-after", type=float, default=10.0, metavar="SECONDS",
                        help="stop once the service has been unreachable this long")
    oracle.add_argument("--quiet", action="store_true")
    oracle.set_defaults(func=_oracle)
    report = sub.add_parser("report", help="plot a run's metrics as PNGs")
    report.add_argument("run_dir", type=Path, help="a run directory (from `prefdist train`)")
    report.add_argument("--out", type=Path, help="where the PNGs go (default RUN_DIR/report)")
    report.add_argument("--compare", type=Path, nargs="+", default=[], metavar="RUN_DIR",
                        help="other runs of the same task: comparison.png draws every run's "
                        "true reward per step")
    report.add_argument("--random-steps", type=int, default=0, metavar="N",
                        help="also draw the random policy's true reward per step, measured "
                        "over N steps of the task's envs")
    report.add_argument("--window-steps", type=float, default=40_000,
                        help="env steps each point of comparison.png averages (40000)")
    report.set_defaults(func=_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
