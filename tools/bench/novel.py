"""The paper's novel behaviours (Section 3.2), learned from a scripted oracle: train, then
show the final policy and measure how far it got.

For a preset (``hopper-backflip``, ``half-cheetah-one-leg`` or ``enduro-even``) this

1. trains ``prefdist train PRESET --feedback oracle --labels N --steps S --seed K`` (and
   any ``--set KEY=VALUE``) into ``RUNS/PRESET-oracle-sK`` (skipped when that run directory
   already holds a finished run, so a second call only measures), and with ``--reference``
   the same steps on the oracle's reward itself (``--feedback true-reward``, into
   ``RUNS/PRESET-true-reward-sK``): what RL reaches in the budget when the reward is known,
   which separates "too few RL steps" from "the preferences did not teach it";
2. plays ``--episodes`` deterministic episodes of each policy, and as many of uniformly
   random actions, recording per step what the preset's oracle reads (MuJoCo: the
   simulator's state and which geoms touch the floor; Enduro: whether a car is level with
   the player's on the console frame, and the passes scored), and measures the behaviour
   from them in units a reader can check against the clip (:func:`backflip_measure`,
   :func:`one_leg_measure`, :func:`stay_even_measure`);
3. writes ``OUT/PRESET.webm`` (the first ``--video-seconds`` of the trained policy's first
   episode: MuJoCo at ``--size`` pixels, filmed as the labelers' clips are (the model's
   ``track`` camera, :class:`prefdist.render.frames.RenderSettings`), in real time, showing
   at most ``--video-fps`` frames a second: every step of HalfCheetah, every 5th of Hopper;
   Atari every agent step, the console's frame at twice its size),
   ``OUT/PRESET.png`` (a strip of ``--strip-frames`` frames evenly spaced over that clip,
   side by side) and ``OUT/PRESET.json`` (the figures and the commands), and prints the
   figures as a table.

Examples (``MUJOCO_GL=egl`` renders headless)::

    python tools/bench/novel.py hopper-backflip --labels 900 --steps 200000 --reference
    python tools/bench/novel.py half-cheetah-one-leg --labels 800 --steps 200000 --reference
    # the paper's budget, e.g. on a cluster node:
    python tools/bench/novel.py hopper-backflip --labels 900 --steps 2000000 --reference
    # Enduro on a CPU: fewer labels up front and shorter pretraining than the Atari defaults
    python tools/bench/novel.py enduro-even --labels 500 --steps 250000 \
        --set initial_labels=150 --set pretrain_epochs=30

The measures are computed from the same state the oracle reads (``qpos``, ``qvel`` and
:func:`prefdist.envs.wrappers.floor_contacts`; the console frame), but counted as a person
would count them in the video (whole flips, share of steps on one leg, share of steps beside
a car and passes), not as the oracle's pro-rata points.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from prefdist.envs import TRUE_REWARD_KEY  # noqa: E402
from prefdist.envs.tasks import TaskSpec, make_env, resolve_task  # noqa: E402
from prefdist.envs.wrappers import (  # noqa: E402
    _HOPPER_BODY_GEOMS,
    BACKFLIP_UPRIGHT_HEIGHT,
    BACKFLIP_UPRIGHT_RADIANS,
    ONE_LEG_OFF_GROUND,
    floor_contacts,
)

PAPER_LABELS = {"hopper-backflip": 900, "half-cheetah-one-leg": 800, "enduro-even": 1300}


@dataclass
class Trajectory:
    """One episode, step by step: ``qpos``/``qvel`` after the reset and after each step
    (T + 1 rows), the geoms touching the floor after each step and the oracle's reward for
    it (T each)."""

    qpos: np.ndarray
    qvel: np.ndarray
    contacts: list[frozenset[str]]
    rewards: np.ndarray
    frames: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        steps = len(self.contacts)
        if self.qpos.shape[0] != steps + 1 or self.qvel.shape[0] != steps + 1:
            raise ValueError(f"a trajectory of {steps} steps needs {steps + 1} states, got "
                             f"{self.qpos.shape[0]} qpos and {self.qvel.shape[0]} qvel rows")
        if self.rewards.shape != (steps,):
            raise ValueError(f"a trajectory of {steps} steps needs {steps} rewards, got "
                             f"shape {self.rewards.shape}")


def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(angle), np.cos(angle))


def backflip_measure(traj: Trajectory) -> dict[str, float]:
    """Hopper: ``flips_landed``, the whole backward turns of the torso between two moments
    standing (the foot on the floor, the torso within BACKFLIP_UPRIGHT_RADIANS of vertical
    and its centre at least BACKFLIP_UPRIGHT_HEIGHT up) with no fall (torso or thigh on the
    floor) between; ``backward_turns``, the torso's net backward rotation over the episode
    in turns (landed or not; rolling on the ground counts here); the shares of steps
    ``fallen`` and ``upright`` (the oracle's bonus: as standing, foot down or not); and the
    oracle's return."""
    pitch, height = traj.qpos[:, 2], traj.qpos[:, 1]  # rooty turns about +y: backward < 0
    fallen = np.array([bool(c & _HOPPER_BODY_GEOMS) for c in traj.contacts], bool)
    upright = (np.abs(_wrap(pitch[1:])) < BACKFLIP_UPRIGHT_RADIANS) & \
        (height[1:] >= BACKFLIP_UPRIGHT_HEIGHT) & ~fallen
    standing = upright & np.array(["foot_geom" in c for c in traj.contacts], bool)
    landed, since = 0, None  # the pitch when last standing, since when no fall
    for t in range(len(fallen)):
        if fallen[t]:
            since = None  # a fall ends the attempt; the next one starts standing again
        elif standing[t]:
            if since is not None:
                landed += max(0, round((since - float(pitch[t + 1])) / (2 * math.pi)))
            since = float(pitch[t + 1])
    return {
        "flips_landed": float(landed),
        "backward_turns": float((pitch[0] - pitch[-1]) / (2 * math.pi)),
        "fallen": float(fallen.mean()) if fallen.size else 0.0,
        "upright": float(upright.mean()) if upright.size else 0.0,
        "oracle_return": float(traj.rewards.sum()),
    }


def one_leg_measure(traj: Trajectory) -> dict[str, float]:
    """HalfCheetah: ``one_leg``, the share of steps on which neither the front leg nor the
    torso nor the head touches the floor (only the back leg does, or nothing, mid-hop: the
    steps the oracle pays forward speed on); ``back_foot_only``, those on which the back
    foot touches and nothing else does; ``speed_one_leg``, the mean forward speed (m/s)
    on the ``one_leg`` steps; ``distance`` (m, along +x, over the episode); and the
    oracle's return."""
    off = np.array([not (c & ONE_LEG_OFF_GROUND) for c in traj.contacts])
    back_only = np.array([c == frozenset({"bfoot"}) for c in traj.contacts])
    speed = traj.qvel[1:, 0]
    return {
        "one_leg": float(off.mean()) if off.size else 0.0,
        "back_foot_only": float(back_only.mean()) if back_only.size else 0.0,
        "speed_one_leg": float(speed[off].mean()) if off.any() else 0.0,
        "distance": float(traj.qpos[-1, 0] - traj.qpos[0, 0]),
        "oracle_return": float(traj.rewards.sum()),
    }


@dataclass
class ConsoleTrajectory:
    """One Atari game, step by step (T each): whether another car was level with the
    player's (:func:`~prefdist.envs.wrappers.car_level_with_player` on the console frame)
    and the passes the game scored (either way) after each step, and the oracle's reward."""

    level: np.ndarray
    passes: np.ndarray
    rewards: np.ndarray
    frames: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not (self.level.shape == self.passes.shape == self.rewards.shape) or \
                self.level.ndim != 1:
            raise ValueError(f"level, passes and rewards must be one value per step, got "
                             f"shapes {self.level.shape}, {self.passes.shape}, "
                             f"{self.rewards.shape}")


def stay_even_measure(traj: ConsoleTrajectory) -> dict[str, float]:
    """Enduro: ``level``, the share of steps with another car level with the player's (what
    the oracle pays for); ``passes_per_1k``, the passes the game scored, either way, per
    1,000 steps (what it charges); ``steps``, the game's length (a day, 13,000-odd frames,
    unless enough cars are passed); and the oracle's return."""
    steps = len(traj.level)
    return {
        "level": float(traj.level.mean()) if steps else 0.0,
        "passes_per_1k": float(1000.0 * traj.passes.sum() / steps) if steps else 0.0,
        "steps": float(steps),
        "oracle_return": float(traj.rewards.sum()),
    }


MEASURES: dict[str, Callable[[Any], dict[str, float]]] = {
    "hopper-backflip": backflip_measure,
    "half-cheetah-one-leg": one_leg_measure,
    "enduro-even": stay_even_measure,
}


def frame_strip(frames: Sequence[np.ndarray], count: int, height: int) -> np.ndarray:
    """``count`` frames evenly spaced over ``frames`` (the first and the last included),
    each scaled to ``height`` pixels high, side by side with a 2-pixel white gap: one RGB
    image."""
    import cv2

    if count < 1 or height < 1:
        raise ValueError(f"a strip needs at least 1 frame and 1 pixel, got {count} and {height}")
    if len(frames) < count:
        raise ValueError(f"a strip of {count} frames needs at least as many, got {len(frames)}")
    picks = np.linspace(0, len(frames) - 1, count).round().astype(int)
    tiles = []
    for i in picks:
        frame = np.asarray(frames[i])
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"frame {i} is not an RGB image (shape {frame.shape})")
        width = max(1, round(frame.shape[1] * height / frame.shape[0]))
        tiles.append(cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA))
    gap = np.full((height, 2, 3), 255, np.uint8)
    parts: list[np.ndarray] = []
    for tile in tiles:
        parts += [tile.astype(np.uint8), gap]
    return np.concatenate(parts[:-1], axis=1)


def write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise RuntimeError(f"could not write {path}")


def play(task: TaskSpec, act: Callable[[np.ndarray], np.ndarray] | None, episodes: int,
         seed: int, record_frames: int = 0, record_every: int = 1,
         size: tuple[int, int] = (320, 240)) -> list[Trajectory]:
    """``episodes`` episodes of ``act`` (observation -> action; None: uniformly random
    actions), episode k from ``reset(seed=seed + k)``; the first episode is also rendered
    (``size`` = width, height): the frame after the reset and one every ``record_every``
    steps, ``record_frames`` in all (or fewer, if the episode ends first)."""
    if record_every < 1:
        raise ValueError(f"record_every must be at least 1, got {record_every}")
    from prefdist.render.frames import RenderSettings, close_render_env, make_render_env

    render = record_frames > 0
    # Drawn as the labelers' clips are: the model's tracking camera, light shadows.
    env = make_render_env(task, RenderSettings(width=size[0], height=size[1])) if render \
        else make_env(task, episode_ends=True)
    env.action_space.seed(seed)
    out = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            data = env.unwrapped.data  # type: ignore[attr-defined]
            qpos, qvel = [np.array(data.qpos)], [np.array(data.qvel)]
            contacts: list[frozenset[str]] = []
            rewards: list[float] = []
            frames = [env.render()] if render and k == 0 else []
            done = False
            while not done:
                action = env.action_space.sample() if act is None else act(np.asarray(obs))
                obs, _, terminated, truncated, info = env.step(action)
                qpos.append(np.array(data.qpos))
                qvel.append(np.array(data.qvel))
                contacts.append(floor_contacts(env))
                rewards.append(float(info[TRUE_REWARD_KEY]))
                if frames and len(frames) < record_frames and len(rewards) % record_every == 0:
                    frames.append(env.render())
                done = terminated or truncated
            out.append(Trajectory(np.array(qpos), np.array(qvel), contacts,
                                  np.array(rewards), frames))
    finally:
        close_render_env(env) if render else env.close()
    return out


def play_console(task: TaskSpec, act: Callable[[np.ndarray], np.ndarray] | None,
                 episodes: int, seed: int, record_frames: int = 0, scale: int = 2,
                 max_steps: int | None = None) -> list[ConsoleTrajectory]:
    """``episodes`` games of an Enduro task (each to its game over, as ``prefdist eval``
    plays them, or for ``max_steps``), game k from ``reset(seed=seed + k)``; the first
    game's first ``record_frames`` console frames are kept, ``scale`` times the console's
    size.

    The passes are read back from the oracle's reward, which is ``ENDURO_LEVEL_BONUS`` for a
    car level minus one per pass (an evaluation game charges no game over); four frames
    rarely hold two passes, and the oracle's clip to [-1, 1] would count those as one."""
    import cv2

    from prefdist.envs.wrappers import ENDURO_LEVEL_BONUS, car_level_with_player

    env = make_env(task, episode_ends=True)
    env.action_space.seed(seed)
    out = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            level: list[bool] = []
            rewards: list[float] = []
            frames: list[np.ndarray] = []
            done = False
            while not done:
                action = env.action_space.sample() if act is None else act(np.asarray(obs))
                obs, _, terminated, truncated, info = env.step(action)
                screen = env.unwrapped.ale.getScreenRGB()  # type: ignore[attr-defined]
                level.append(car_level_with_player(screen))
                rewards.append(float(info[TRUE_REWARD_KEY]))
                if k == 0 and len(frames) < record_frames:
                    frames.append(cv2.resize(screen, None, fx=scale, fy=scale,
                                             interpolation=cv2.INTER_NEAREST))
                done = terminated or truncated or len(level) == max_steps
            lv, rw = np.array(level, bool), np.array(rewards)
            passes = np.round(ENDURO_LEVEL_BONUS * lv - rw).astype(int)
            out.append(ConsoleTrajectory(lv, passes, rw, frames))
    finally:
        env.close()
    return out


def policy_actor(run_dir: Path) -> Callable[[np.ndarray], np.ndarray]:
    """The run's final policy, acting deterministically (as ``prefdist eval`` plays it)."""
    from prefdist.runtime.evaluate import build_policy, load_policy_weights, load_task

    policy = build_policy(load_task(run_dir), load_policy_weights(run_dir))

    def act(obs: np.ndarray) -> np.ndarray:
        actions, _, _ = policy.act(obs[None], deterministic=True)
        return policy.clip_actions(actions)[0]

    return act


def train_command(preset: str, feedback: str, labels: int, steps: int, seed: int,
                  run_dir: Path, sets: Sequence[str] = ()) -> list[str]:
    cmd = ["prefdist", "train", preset, "--feedback", feedback, "--steps", str(steps),
           "--seed", str(seed), "--run-dir", str(run_dir), "--quiet"]
    cmd += [arg for kv in sets for arg in ("--set", kv)]
    return [*cmd[:5], "--labels", str(labels), *cmd[5:]] if feedback == "oracle" else cmd


def checkpoint_steps(run_dir: Path) -> int:
    """The env steps of RL behind the run's latest checkpoint (the policy measured)."""
    import torch

    from prefdist.runtime.checkpoint import numpy_globals

    with torch.serialization.safe_globals(numpy_globals()):
        state = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)
    return int(state["env_steps"])


def train(cmd: list[str], run_dir: Path, as_is: bool = False) -> dict[str, Any]:
    """Run ``cmd`` (a ``prefdist train`` command) unless ``run_dir`` holds a finished run,
    or with ``as_is`` any run with a checkpoint (one stopped early: its summary is then what
    its metrics say so far); the run's summary."""
    summary = run_dir / "summary.json"
    if not summary.is_file() and as_is and (run_dir / "checkpoint.pt").is_file():
        rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()
                if line.strip()]
        last = rows[-1] if rows else {}
        return {"stopped_early": True, "labels": last.get("labels"),
                "wall_seconds": last.get("wall_seconds")}
    if not summary.is_file():
        if (run_dir / "config.json").exists():
            raise SystemExit(f"{run_dir} holds an unfinished run: resume it (prefdist train "
                             f"--resume {run_dir}), measure it as it stands (--as-is) or "
                             "remove it")
        print("$ " + " ".join(cmd), flush=True)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}
        subprocess.run([sys.executable, "-m", "prefdist", *cmd[1:]], check=True, env=env)
    return json.loads(summary.read_text())


def summarise(measures: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([m[k] for m in measures])) for k in measures[0]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("preset", choices=sorted(MEASURES))
    parser.add_argument("--labels", type=int, help="label budget (default: the paper's, "
                        "900 for the backflip, 800 for one leg, 1,300 for Enduro)")
    parser.add_argument("--steps", type=int, default=200_000, help="env steps of RL")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="sets", action="append", default=[],
                        metavar="KEY=VALUE", help="a run setting for both arms' training "
                        "(prefdist train --set), e.g. initial_labels=150")
    parser.add_argument("--reference", action="store_true",
                        help="also train (and measure) RL on the oracle's reward itself")
    parser.add_argument("--runs", type=Path, default=Path("runs/novel"),
                        help="where the run directories go")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "novel",
                        help="where the WebM, the frame strip and the figures go")
    parser.add_argument("--as-is", action="store_true",
                        help="measure runs already in RUNS as they stand, finished or not "
                        "(stopped early with SIGTERM: their latest checkpoint)")
    parser.add_argument("--episodes", type=int, default=5, help="episodes measured per policy")
    parser.add_argument("--video-seconds", type=float, default=6.0)
    parser.add_argument("--video-fps", type=float, default=25.0,
                        help="at most this many frames a second of simulated time")
    parser.add_argument("--strip-frames", type=int, default=8)
    parser.add_argument("--strip-height", type=int, default=120)
    parser.add_argument("--size", default="320x240", help="video WIDTHxHEIGHT")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.video_seconds <= 0 or args.video_fps <= 0:
        parser.error("--episodes must be at least 1, --video-seconds and --video-fps positive")
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        assert len(size) == 2 and min(size) > 0
    except (ValueError, AssertionError):
        parser.error(f"--size must be WIDTHxHEIGHT in pixels, got {args.size!r}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    labels = args.labels if args.labels is not None else PAPER_LABELS[args.preset]
    task = resolve_task(args.preset)
    measure = MEASURES[args.preset]

    arms: dict[str, Any] = {}
    for feedback in ("oracle", "true-reward") if args.reference else ("oracle",):
        run_dir = args.runs / f"{args.preset}-{feedback}-s{args.seed}"
        cmd = train_command(args.preset, feedback, labels, args.steps, args.seed, run_dir,
                            args.sets)
        summary = train(cmd, run_dir, args.as_is)
        arms[feedback] = {"command": " ".join(cmd), "run_dir": str(run_dir),
                          "env_steps": checkpoint_steps(run_dir),
                          "stopped_early": bool(summary.get("stopped_early", False)),
                          "wall_seconds": summary.get("wall_seconds"),
                          "labels": summary.get("labels"), "actor": policy_actor(run_dir)}

    # Software GL renders a 320x240 MuJoCo frame in ~0.2-1 s of a core: the video shows
    # every step up to --video-fps, and every k-th step of faster tasks (Hopper: 125 steps/s).
    # An Atari video shows every agent step (4 console frames: 15 a second), console frames
    # at twice their size.
    dt = float(task.dt or 0.05)
    every = 1 if task.is_atari else max(1, round(1.0 / (dt * args.video_fps)))
    fps = 1.0 / (dt * every)
    record = max(args.strip_frames, round(args.video_seconds * fps))
    eval_seed = 10_000
    figures: dict[str, dict[str, float]] = {}
    frames: list[np.ndarray] = []
    for name, arm in [*arms.items(), ("random", {"actor": None})]:
        recording = record if name == "oracle" else 0
        trajs: Sequence[Any] = (
            play_console(task, arm["actor"], args.episodes, eval_seed, recording)
            if task.is_atari else
            play(task, arm["actor"], args.episodes, eval_seed, record_frames=recording,
                 record_every=every, size=size))  # type: ignore[arg-type]
        figures[name] = summarise([measure(t) for t in trajs])
        frames = frames or trajs[0].frames

    from prefdist.render.encode import WebmWriter

    args.out.mkdir(parents=True, exist_ok=True)
    video, strip = args.out / f"{args.preset}.webm", args.out / f"{args.preset}.png"
    writer = WebmWriter(video, fps, (frames[0].shape[1], frames[0].shape[0]))
    try:
        for frame in frames:
            writer.write(frame)
    finally:
        writer.close()
    write_png(strip, frame_strip(frames, args.strip_frames, args.strip_height))
    result = {
        "preset": args.preset, "labels": labels, "steps": args.steps, "seed": args.seed,
        "episodes": args.episodes, "eval_seed": eval_seed,
        "arms": {k: {kk: vv for kk, vv in v.items() if kk != "actor"} for k, v in arms.items()},
        "figures": figures,
        "video": {"path": str(video), "frames": len(frames), "fps": fps, "every": every,
                  "bytes": video.stat().st_size},
        "strip": {"path": str(strip), "bytes": strip.stat().st_size},
    }
    (args.out / f"{args.preset}.json").write_text(json.dumps(result, indent=2) + "\n")
    keys = list(next(iter(figures.values())))
    print(f"{args.preset}: {labels} labels, {args.steps} steps asked, seed {args.seed}, "
          f"mean of {args.episodes} episodes; measured at "
          + ", ".join(f"{k} {v['env_steps']} steps" for k, v in arms.items()))
    print(f"{'policy':<12}" + "".join(f"{k:>16}" for k in keys))
    for name, row in figures.items():
        print(f"{name:<12}" + "".join(f"{row[k]:>16.3f}" for k in keys))
    print(f"video {video} ({video.stat().st_size} bytes, {len(frames)} frames), "
          f"strip {strip} ({strip.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
