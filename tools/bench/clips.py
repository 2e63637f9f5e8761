"""Render + encode time per clip, for a MuJoCo task and an Atari game, at the default size;
then a pacing run: a scripted labeler against a training run that renders its own clips.

* MuJoCo (``--mujoco-task``, default half-cheetah): segments of the random policy, of the
  task's own clip length (1.5 s), replayed from their render state by
  :class:`prefdist.render.frames.FrameRenderer` (headless GL, chosen by
  :func:`prefdist.render.gl.ensure_gl`), subsampled to the display rate, encoded to WebM.
* Atari (``--atari-env``, default ALE/Pong-v5, ale-py's bundled ROM): ``--atari-steps``
  (25, the paper's Atari clip) random steps with ``env.render()`` after each -- Atari clips
  are recorded frames, so ALE's render is the drawing cost -- then the same encode path.

Both paths are measured side by side, clip for clip: *before* (until issue 17: a 1024
shadow map and the floor's reflection, OpenCV's VideoWriter) and *now* (RenderSettings'
defaults, :func:`prefdist.render.encode.encode_webm`: libvpx realtime through PyAV). Each
figure is the mean over ``--clips`` clips after one warm-up clip (which makes the envs and
GL contexts), with the size and the PSNR of the decoded clip against its frames.
Everything runs on one thread, as a render worker does (Mesa's llvmpipe may add its own
threads). ``*_ms_per_clip`` is wall time and ``*_cpu_ms_per_clip`` this process's CPU
time: on a shared machine other people's work inflates the first but hardly the second,
so the load average is printed too.

* Pacing (``--pacing-preset``, default half-cheetah): ``prefdist train PRESET --feedback
  human`` in a subprocess for ``--pacing-seconds`` (300), with a labeler that answers a pair
  every ``--label-every`` (3) seconds over gRPC; how long it waited for a rendered clip
  (``wait_seconds``) and for the agent to offer anything (``agent_wait_seconds``). See
  :func:`bench_pacing`.

The last line is ``key=value`` pairs. Example::

    MUJOCO_GL=egl python tools/bench/clips.py --clips 5
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from prefdist.render.gl import ensure_gl


def _collect_mujoco(task: str, n: int, seed: int) -> tuple[Any, list[Any]]:
    from prefdist.envs.recorder import random_policy_segments
    from prefdist.envs.tasks import resolve_task

    spec = resolve_task(task)
    return spec, random_policy_segments(spec, n, seed, max_segments_per_episode=4)


def encode_opencv(frames: np.ndarray, fps: float) -> bytes:
    """The encoder clips had before PyAV, for comparison: OpenCV's VideoWriter (its bundled
    FFmpeg's libvpx in its default, "good" mode), VP8 in WebM through a temporary file."""
    import tempfile

    import cv2

    height, width = frames.shape[1:3]
    with tempfile.TemporaryDirectory(prefix="bench-clips-") as tmp:
        path = os.path.join(tmp, "clip.webm")
        writer = cv2.VideoWriter(path, cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"VP80"), fps,
                                 (width, height))
        if not writer.isOpened():
            raise RuntimeError("OpenCV cannot write VP8 WebM here")
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
        writer.release()
        with open(path, "rb") as f:
            return f.read()


def _psnr(data: bytes, frames: np.ndarray) -> float:
    from prefdist.render.encode import decode_webm

    decoded = decode_webm(data).frames
    if decoded.shape != frames.shape:
        raise RuntimeError(f"decoded {decoded.shape}, encoded {frames.shape}")
    mse = float(np.mean((decoded.astype(np.float64) - frames) ** 2))
    return 10 * np.log10(255**2 / mse) if mse else float("inf")


@dataclass
class Sample:
    """Per-clip figures of one path (before or after), averaged over the measured clips."""

    render_ms: list[float] = field(default_factory=list)
    encode_ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    kb: list[float] = field(default_factory=list)
    psnr: list[float] = field(default_factory=list)

    def add(self, render: tuple[float, float], encode: tuple[float, float], data: bytes,
            frames: np.ndarray) -> None:
        """``render``, ``encode``: (wall, CPU) seconds."""
        self.render_ms.append(render[0] * 1000)
        self.encode_ms.append(encode[0] * 1000)
        self.cpu_ms.append((render[1] + encode[1]) * 1000)
        self.kb.append(len(data) / 1000)
        self.psnr.append(_psnr(data, frames))

    def figures(self, prefix: str) -> dict[str, float]:
        render, encode = statistics.mean(self.render_ms), statistics.mean(self.encode_ms)
        return {f"{prefix}_render_ms": round(render, 1), f"{prefix}_encode_ms": round(encode, 1),
                f"{prefix}_ms_per_clip": round(render + encode, 1),
                f"{prefix}_cpu_ms_per_clip": round(statistics.mean(self.cpu_ms), 1),
                f"{prefix}_kb_per_clip": round(statistics.mean(self.kb), 1),
                f"{prefix}_psnr_db": round(statistics.mean(self.psnr), 1)}

    def line(self, name: str) -> str:
        f = self.figures("x")
        return (f"  {name}: render {f['x_render_ms']:.0f} ms + encode {f['x_encode_ms']:.0f} ms "
                f"= {f['x_ms_per_clip']:.0f} ms/clip (CPU {f['x_cpu_ms_per_clip']:.0f} ms), "
                f"{f['x_kb_per_clip']:.0f} kB, "
                f"{f['x_psnr_db']:.1f} dB PSNR")


def _timed(fn: Any, *args: Any) -> tuple[Any, tuple[float, float]]:
    """``fn(*args)`` and the (wall, CPU) seconds it took."""
    c, t = time.process_time(), time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - t, time.process_time() - c)


def bench_mujoco(args: argparse.Namespace) -> dict[str, Any]:
    """Each segment drawn and encoded both ways, in turn: before (the render settings and
    OpenCV writer clips had until issue 17: a 1024 shadow map and the floor's reflection)
    and now (RenderSettings' defaults, :func:`encode_webm`)."""
    from prefdist.render.encode import encode_webm, plan_steps
    from prefdist.render.frames import FrameRenderer, RenderSettings

    spec, segments = _collect_mujoco(args.mujoco_task, args.clips + 1, args.seed)
    now = RenderSettings(width=args.width, height=args.height)
    before = RenderSettings(width=args.width, height=args.height, shadow_size=1024,
                            reflection=True)
    steps, fps = plan_steps(spec.segment_length, 1.0 / spec.dt, args.display_fps)
    old, new = Sample(), Sample()
    with FrameRenderer(spec, before) as r_old, FrameRenderer(spec, now) as r_new:
        for i, seg in enumerate(segments):
            state = seg.truth.render_state
            old_frames, old_render = _timed(r_old.frames, state, steps)
            old_data, old_encode = _timed(encode_opencv, old_frames, fps)
            new_frames, new_render = _timed(r_new.frames, state, steps)
            clip, new_encode = _timed(encode_webm, new_frames, fps)
            if i == 0:  # makes the envs and GL contexts
                continue
            old.add(old_render, old_encode, old_data, old_frames)
            new.add(new_render, new_encode, clip.data, new_frames)
    print(f"mujoco {spec.name}: {spec.segment_length} steps (dt {spec.dt:g} s) -> "
          f"{len(steps)} frames at {fps:g} fps, {clip.width}x{clip.height}, mean of "
          f"{args.clips} clips")
    print(old.line("before (shadow 1024 + reflection, OpenCV VP8)"))
    print(new.line(f"now    (shadow {now.shadow_size}, no reflection, PyAV {clip.codec} "
                   "realtime)"))
    return {"mujoco_task": spec.name, "mujoco_frames": len(steps), "mujoco_fps": round(fps, 3),
            **old.figures("mujoco_before"), **new.figures("mujoco")}


def bench_atari(args: argparse.Namespace) -> dict[str, Any]:
    """Atari clips are recorded frames (ALE's render is the drawing cost), shown as they
    are; encoded both ways, OpenCV's writer before and :func:`encode_webm` now."""
    import ale_py
    import gymnasium as gym

    from prefdist.render.encode import encode_webm
    from prefdist.render.frames import FrameRenderer, RenderSettings
    from prefdist.render.renderer import DEFAULT_STEP_RATE

    gym.register_envs(ale_py)
    env = gym.make(args.atari_env, render_mode="rgb_array")
    env.action_space.seed(args.seed)
    env.reset(seed=args.seed)
    renderer = FrameRenderer(None, RenderSettings(width=args.width, height=args.height))
    old, new = Sample(), Sample()
    for i in range(args.clips + 1):
        frames, drawing = [], np.zeros(2)
        for _ in range(args.atari_steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            frame, took = _timed(env.render)
            frames.append(frame)
            drawing += took
            if terminated or truncated:
                env.reset()
        shown, prepare = _timed(renderer.frames, {"frames": np.stack(frames)})
        old_data, old_encode = _timed(encode_opencv, shown, DEFAULT_STEP_RATE)
        clip, new_encode = _timed(encode_webm, shown, DEFAULT_STEP_RATE)
        if i == 0:
            continue
        render = (drawing[0] + prepare[0], drawing[1] + prepare[1])
        old.add(render, old_encode, old_data, shown)
        new.add(render, new_encode, clip.data, shown)
    env.close()
    print(f"atari {args.atari_env}: {args.atari_steps} frames at {DEFAULT_STEP_RATE:g} fps, "
          f"{clip.width}x{clip.height}, mean of {args.clips} clips (render: ALE's, as recorded)")
    print(old.line("before (OpenCV VP8)"))
    print(new.line(f"now    (PyAV {clip.codec} realtime)"))
    return {"atari_env": args.atari_env, "atari_frames": args.atari_steps,
            **old.figures("atari_before"), **new.figures("atari")}


def _labeler_token(path: str) -> str:
    import json
    import secrets

    token = secrets.token_hex(16)
    with open(path, "w") as f:
        json.dump({"tokens": [{"token": token, "labeler": "pacer", "role": "labeler"}]}, f)
    return token


@dataclass
class Pace:
    """What the scripted labeler saw, kept up to date as it goes (a run that ends first
    leaves what it had)."""

    labels: int = 0
    first_wait: float = 0.0  # run start and renderer warm-up, until the first pair
    clip_wait: float = 0.0  # a query offered, its clips not rendered yet
    agent_wait: float = 0.0  # no query offered that the labeler could have
    fetch: float = 0.0  # GetClip of both clips
    waits: list[float] = field(default_factory=list)  # per pair after the first, for clips
    # Whether, when the labeler asked for that pair, a query was already on offer and
    # unleased (a backlog: render-ahead should have it ready), or none was (the labeler
    # then waits for the agent to offer one, and for that query's clips to be drawn).
    backlog: list[bool] = field(default_factory=list)

    def split(self, backlog: bool) -> list[float]:
        return [w for w, b in zip(self.waits, self.backlog, strict=True) if b == backlog]


def _label_at_pace(stub: Any, md: Any, proc: Any, args: argparse.Namespace, began: float,
                   pace: Pace) -> None:
    """The scripted labeler's loop (see :func:`bench_pacing`)."""
    import random

    from google.protobuf import duration_pb2

    from prefdist.v1 import labeling_pb2 as pb

    rng = random.Random(args.seed)
    poll = duration_pb2.Duration(nanos=100_000_000)
    while time.monotonic() - began < args.pacing_seconds and proc.poll() is None:
        asked = time.monotonic()
        stats = stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md, timeout=10)
        backlog = stats.pending > stats.leased
        for_clip = for_agent = 0.0
        while True:
            # Each short poll is charged to what the labeler was waiting for when it began:
            # a released query not leased yet is one whose clips are being drawn (a clip
            # wait); none is the schedule owing nothing (an agent wait).
            rendering = stats.pending > stats.leased
            t = time.monotonic()
            r = stub.LeaseQuery(pb.LeaseQueryRequest(wait=poll), metadata=md, timeout=10)
            if rendering:
                for_clip += time.monotonic() - t
            else:
                for_agent += time.monotonic() - t
            if r.HasField("query"):
                break
            stats = stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md, timeout=10)
        t = time.monotonic()
        for clip in (r.query.left, r.query.right):
            size = sum(len(c.data) for c in stub.GetClip(
                pb.GetClipRequest(clip_id=clip.clip_id), metadata=md, timeout=30))
            if size != clip.size_bytes:
                raise RuntimeError(f"clip {clip.clip_id} came back short")
        fetch = time.monotonic() - t
        if pace.labels == 0:
            pace.first_wait = time.monotonic() - asked
            print(f"pacing: first query after {pace.first_wait:.1f} s", flush=True)
        else:
            pace.clip_wait += for_clip
            pace.agent_wait += for_agent
            pace.fetch += fetch
            pace.waits.append(for_clip)
            pace.backlog.append(backlog)
        time.sleep(args.label_every)
        choice = rng.choice((pb.CHOICE_LEFT, pb.CHOICE_RIGHT))
        stub.SubmitLabel(pb.SubmitLabelRequest(query_id=r.query.query_id, choice=choice,
                                               request_id=f"pacer-{pace.labels}"),
                         metadata=md, timeout=30)
        pace.labels += 1
        if pace.labels % 10 == 0:
            print(f"pacing: {pace.labels} labels, {time.monotonic() - began:.0f} s, waited "
                  f"{pace.clip_wait:.1f} s for clips, {pace.agent_wait:.1f} s for the agent",
                  flush=True)


def bench_pacing(args: argparse.Namespace) -> dict[str, Any]:
    """A scripted labeler against ``prefdist train PRESET --feedback human``, a subprocess
    rendering its own clips while it trains: lease a query (long poll), fetch both clips,
    look at them for ``--label-every`` seconds, answer (left or right, at random), repeat.

    The time from one answer until the next pair is leased is waiting, split by what the
    labeler waited for: *a clip* (``wait_seconds``: queries were pending but none was
    ready, i.e. rendered) or *the agent* (``agent_wait_seconds``: every pending query leased
    or none offered; the label schedule owed nothing). Clip waits are split again by
    whether a query was on offer when the labeler asked (``backlog_*``: render-ahead's
    job) or not (``dry_*``: the agent offered one afterwards, and its clips are drawn while
    the labeler waits, unless it was offered ahead of the schedule and rendered before it was
    released). Each 0.1 s poll is charged to what was waited for when it began, so a pair's
    split is off by at most one poll.
    Fetching the two clips is timed apart (``fetch_ms``, per pair); the first query's wait
    (run start, renderer warm-up) too.
    """
    import json
    import signal
    import subprocess
    import tempfile

    import grpc

    from prefdist.services.auth import metadata
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc

    workdir = tempfile.mkdtemp(prefix="pacing-")
    run_dir = os.path.join(workdir, "run")
    tokens = os.path.join(workdir, "tokens.json")
    md = metadata(_labeler_token(tokens))
    cmd = [sys.executable, "-m", "prefdist", "train", args.pacing_preset, "--feedback",
           "human", "--listen", "127.0.0.1:0", "--tokens", tokens, "--run-dir", run_dir,
           "--steps", str(args.pacing_steps), "--labels", str(args.pacing_labels),
           "--seed", str(args.seed)]
    for setting in args.pacing_set:
        cmd += ["--set", setting]
    print("pacing: " + " ".join(cmd[2:]), flush=True)
    log_path = os.path.join(workdir, "train.log")
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    pace = Pace()
    try:
        services = os.path.join(run_dir, "services.json")
        started = time.monotonic()
        while not os.path.exists(services):
            if proc.poll() is not None or time.monotonic() - started > 120:
                raise RuntimeError(f"the training run did not start serving; see {log_path}")
            time.sleep(0.2)
        with open(services) as f:
            address = json.load(f)["address"]
        channel = grpc.insecure_channel(address)
        stub = pb_grpc.LabelingServiceStub(channel)
        began = time.monotonic()
        try:
            _label_at_pace(stub, md, proc, args, began, pace)
        except grpc.RpcError as e:
            if proc.poll() is None:  # the run still going: a real failure
                raise
            print(f"pacing: the run ended first ({e.code().name})", flush=True)
        channel.close()
        ran = time.monotonic() - began
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    slow = sum(1 for w in pace.waits if w > 0.1)
    longest = max(pace.waits, default=0.0)
    fetch_ms = 1000 * pace.fetch / max(1, len(pace.waits))
    ahead, dry = pace.split(True), pace.split(False)
    print(f"pacing {args.pacing_preset}: {pace.labels} labels in {ran:.0f} s at one per "
          f"{args.label_every:g} s; first query after {pace.first_wait:.1f} s; afterwards "
          f"waited {pace.clip_wait:.1f} s for clips ({slow} of {len(pace.waits)} pairs over "
          f"0.1 s, longest {longest:.2f} s) and {pace.agent_wait:.1f} s for the agent to "
          f"offer queries; fetching a pair took {fetch_ms:.0f} ms; log {log_path}")
    print(f"  with a backlog (a query on offer when asked): {len(ahead)} pairs, "
          f"{sum(ahead):.1f} s waited for clips, longest {max(ahead, default=0):.2f} s; "
          f"without (the agent offered it afterwards): {len(dry)} pairs, {sum(dry):.1f} s "
          f"waited for their clips, longest {max(dry, default=0):.2f} s")
    return {"pacing_preset": args.pacing_preset, "pacing_labels": pace.labels,
            "pacing_seconds": round(ran, 1), "first_query_seconds": round(pace.first_wait, 1),
            "wait_seconds": round(pace.clip_wait, 1), "max_wait_seconds": round(longest, 2),
            "backlog_pairs": len(ahead), "backlog_wait_seconds": round(sum(ahead), 1),
            "backlog_max_wait_seconds": round(max(ahead, default=0.0), 2),
            "dry_pairs": len(dry), "dry_wait_seconds": round(sum(dry), 1),
            "dry_max_wait_seconds": round(max(dry, default=0.0), 2),
            "agent_wait_seconds": round(pace.agent_wait, 1), "fetch_ms": round(fetch_ms, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mujoco-task", default="half-cheetah")
    p.add_argument("--atari-env", default="ALE/Pong-v5")
    p.add_argument("--atari-steps", type=int, default=25)
    p.add_argument("--clips", type=int, default=5, help="measured clips per task")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--display-fps", type=float, default=30.0)
    p.add_argument("--skip", choices=["mujoco", "atari", "pacing"], action="append",
                   default=[])
    p.add_argument("--pacing-preset", default="half-cheetah")
    p.add_argument("--pacing-seconds", type=float, default=300.0)
    p.add_argument("--pacing-steps", type=int, default=300_000,
                   help="the training run's env steps (its label schedule spreads the "
                   "online labels over them)")
    p.add_argument("--pacing-labels", type=int, default=150)
    p.add_argument("--pacing-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a run setting for the training run (prefdist train --set), e.g. "
                   "initial_labels=38 with a larger --pacing-labels, so that the schedule "
                   "owes labels faster than the labeler answers (a backlog)")
    p.add_argument("--label-every", type=float, default=3.0,
                   help="seconds the scripted labeler looks at each pair")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.clips < 1:
        p.error("--clips must be at least 1")
    choice = ensure_gl()  # before anything imports mujoco
    load = os.getloadavg()
    print(f"GL: {choice.describe()}; {os.cpu_count()} CPUs, load average {load[0]:.2f}; "
          f"python {sys.version.split()[0]}")
    results: dict[str, Any] = {"gl": choice.backend, "size": f"{args.width}x{args.height}"}
    if "mujoco" not in args.skip:
        results.update(bench_mujoco(args))
    if "atari" not in args.skip:
        results.update(bench_atari(args))
    if "pacing" not in args.skip:
        results.update(bench_pacing(args))
    results["load_avg"] = round(os.getloadavg()[0], 2)
    print(" ".join(f"{k}={v}" for k, v in results.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
