"""Render + encode time per clip, for a MuJoCo task and an Atari game, at the default size.

* MuJoCo (``--mujoco-task``, default half-cheetah): segments of the random policy, of the
  task's own clip length (1.5 s), replayed from their render state by
  :class:`prefdist.render.frames.FrameRenderer` (headless GL, chosen by
  :func:`prefdist.render.gl.ensure_gl`), subsampled to the display rate, encoded to WebM.
* Atari (``--atari-env``, default ALE/Pong-v5, ale-py's bundled ROM): ``--atari-steps``
  (25, the paper's Atari clip) random steps with ``env.render()`` after each -- Atari clips
  are recorded frames, so ALE's render is the drawing cost -- then the same encode path.

Each figure is the mean over ``--clips`` clips after one warm-up clip (which makes the env
and GL context; reported as ``*_first_clip_ms``). Everything runs on one thread, as the clip
renderer does (Mesa's llvmpipe may add its own threads). ``*_ms_per_clip`` is wall time and
``*_cpu_ms_per_clip`` this process's CPU time: on a shared machine other people's work
inflates the first but hardly the second, so the load average is printed too.

The last line is ``key=value`` pairs. Example::

    python tools/bench/clips.py --clips 5
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from typing import Any

import numpy as np

from prefdist.render.gl import ensure_gl


def _collect_mujoco(task: str, n: int, seed: int) -> tuple[Any, list[Any]]:
    from prefdist.envs.recorder import random_policy_segments
    from prefdist.envs.tasks import resolve_task

    spec = resolve_task(task)
    return spec, random_policy_segments(spec, n, seed, max_segments_per_episode=4)


def bench_mujoco(args: argparse.Namespace) -> dict[str, Any]:
    from prefdist.render.encode import encode_webm, plan_steps
    from prefdist.render.frames import FrameRenderer, RenderSettings

    spec, segments = _collect_mujoco(args.mujoco_task, args.clips + 1, args.seed)
    settings = RenderSettings(width=args.width, height=args.height)
    steps, fps = plan_steps(spec.segment_length, 1.0 / spec.dt, args.display_fps)
    render_ms, encode_ms, cpu_ms, sizes = [], [], [], []
    first = 0.0
    with FrameRenderer(spec, settings) as renderer:
        for i, seg in enumerate(segments):
            c0, t0 = time.process_time(), time.perf_counter()
            frames = renderer.frames(seg.truth.render_state, steps)
            t1 = time.perf_counter()
            clip = encode_webm(frames, fps, codecs=(args.codec,))
            t2, c2 = time.perf_counter(), time.process_time()
            if i == 0:
                first = (t2 - t0) * 1000
                continue
            render_ms.append((t1 - t0) * 1000)
            encode_ms.append((t2 - t1) * 1000)
            cpu_ms.append((c2 - c0) * 1000)
            sizes.append(len(clip.data))
    render, encode = statistics.mean(render_ms), statistics.mean(encode_ms)
    print(f"mujoco {spec.name}: {spec.segment_length} steps (dt {spec.dt:g} s) -> "
          f"{len(steps)} frames at {fps:g} fps, {clip.width}x{clip.height} {clip.codec}; "
          f"render {render:.0f} ms ({render / len(steps):.1f} ms/frame), encode {encode:.0f} ms"
          f" ({encode / len(steps):.1f} ms/frame), {statistics.mean(sizes) / 1000:.0f} kB/clip;"
          f" CPU {statistics.mean(cpu_ms):.0f} ms/clip; first clip {first:.0f} ms")
    return {"mujoco_task": spec.name, "mujoco_steps": spec.segment_length,
            "mujoco_frames": len(steps), "mujoco_fps": round(fps, 3),
            "mujoco_render_ms": round(render, 1), "mujoco_encode_ms": round(encode, 1),
            "mujoco_ms_per_clip": round(render + encode, 1),
            "mujoco_cpu_ms_per_clip": round(statistics.mean(cpu_ms), 1),
            "mujoco_first_clip_ms": round(first, 1),
            "mujoco_kb_per_clip": round(statistics.mean(sizes) / 1000, 1)}


def bench_atari(args: argparse.Namespace) -> dict[str, Any]:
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
    record_ms, prepare_ms, encode_ms, cpu_ms, sizes = [], [], [], [], []
    first = 0.0
    for i in range(args.clips + 1):
        frames, drawing, drawing_cpu = [], 0.0, 0.0
        for _ in range(args.atari_steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            c, t = time.process_time(), time.perf_counter()
            frames.append(env.render())
            drawing += time.perf_counter() - t
            drawing_cpu += time.process_time() - c
            if terminated or truncated:
                env.reset()
        c0, t0 = time.process_time(), time.perf_counter()
        shown = renderer.frames({"frames": np.stack(frames)})
        t1 = time.perf_counter()
        clip = encode_webm(shown, DEFAULT_STEP_RATE, codecs=(args.codec,))
        t2, c2 = time.perf_counter(), time.process_time()
        if i == 0:
            first = drawing * 1000 + (t2 - t0) * 1000
            continue
        record_ms.append(drawing * 1000)
        prepare_ms.append((t1 - t0) * 1000)
        encode_ms.append((t2 - t1) * 1000)
        cpu_ms.append((drawing_cpu + c2 - c0) * 1000)
        sizes.append(len(clip.data))
    env.close()
    record, prepare, encode = (statistics.mean(x) for x in (record_ms, prepare_ms, encode_ms))
    total = record + prepare + encode
    print(f"atari {args.atari_env}: {args.atari_steps} frames at {DEFAULT_STEP_RATE:g} fps, "
          f"{clip.width}x{clip.height} {clip.codec}; ALE render {record:.1f} ms, prepare "
          f"{prepare:.1f} ms, encode {encode:.0f} ms, {statistics.mean(sizes) / 1000:.0f} "
          f"kB/clip; CPU {statistics.mean(cpu_ms):.0f} ms/clip; first clip {first:.0f} ms")
    return {"atari_env": args.atari_env, "atari_frames": args.atari_steps,
            "atari_render_ms": round(record + prepare, 1), "atari_encode_ms": round(encode, 1),
            "atari_ms_per_clip": round(total, 1),
            "atari_cpu_ms_per_clip": round(statistics.mean(cpu_ms), 1),
            "atari_first_clip_ms": round(first, 1),
            "atari_kb_per_clip": round(statistics.mean(sizes) / 1000, 1)}


def bench_pacing(args: argparse.Namespace, results: dict[str, Any]) -> dict[str, Any]:
    """Hook for the pacing run (to come): a ClipRenderer feeding a simulated labeller through
    the QueryQueue, reporting how long the labeller waits for a ready query
    (``wait_seconds``) at a given render-ahead depth and labelling speed. ``results`` holds
    the per-clip figures above, to size the labeller's pace against. Returns extra
    ``key=value`` entries for the summary line; none yet."""
    return {}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mujoco-task", default="half-cheetah")
    p.add_argument("--atari-env", default="ALE/Pong-v5")
    p.add_argument("--atari-steps", type=int, default=25)
    p.add_argument("--clips", type=int, default=5, help="measured clips per task")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--display-fps", type=float, default=30.0)
    p.add_argument("--codec", default="VP90", choices=["VP90", "VP80"])
    p.add_argument("--skip", choices=["mujoco", "atari"], action="append", default=[])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.clips < 1:
        p.error("--clips must be at least 1")
    choice = ensure_gl()  # before anything imports mujoco
    load = os.getloadavg()
    print(f"GL: {choice.describe()}; {os.cpu_count()} CPUs, load average {load[0]:.2f}; "
          f"python {sys.version.split()[0]}")
    results: dict[str, Any] = {"gl": choice.backend, "codec": args.codec,
                               "size": f"{args.width}x{args.height}"}
    if "mujoco" not in args.skip:
        results.update(bench_mujoco(args))
    if "atari" not in args.skip:
        results.update(bench_atari(args))
    results.update(bench_pacing(args, results))
    results["load_avg"] = round(os.getloadavg()[0], 2)
    print(" ".join(f"{k}={v}" for k, v in results.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
