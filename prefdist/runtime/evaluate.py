"""``prefdist eval``: a trained policy's true return, and optionally a video of it.

The task comes from the run directory's ``config.json`` and the policy from its
``checkpoint.pt`` (``torch.load(...)["policy"]`` is :meth:`GaussianMlpPolicy.get_weights`
output). Episodes are :func:`prefdist.rl.evaluate.evaluate_policy`'s: the deterministic
policy (the action mean), scored with the oracle's reward, ``info[TRUE_REWARD_KEY]`` -- the
number the paper's plots report, which the agent itself never saw.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from prefdist.envs import TRUE_REWARD_KEY
from prefdist.envs.tasks import TaskSpec, make_env, resolve_task
from prefdist.render.encode import WebmWriter
from prefdist.rl.evaluate import evaluate_policy
from prefdist.runtime.checkpoint import numpy_globals
from prefdist.runtime.run_dir import CHECKPOINT_FILE, CONFIG_FILE


@dataclass
class EvalResult:
    task: str
    episodes: int
    seed: int
    returns: list[float]
    lengths: list[int]
    policy_version: int
    video: str | None = None
    video_frames: int = 0

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "mean_return": self.mean_return, "std_return": self.std_return}

    def line(self) -> str:
        """One ``key=value`` line for logs and shell scripts."""
        parts = [f"task={self.task}", f"episodes={self.episodes}",
                 f"mean_return={self.mean_return:.3f}", f"std_return={self.std_return:.3f}",
                 f"min_return={min(self.returns):.3f}", f"max_return={max(self.returns):.3f}",
                 f"policy_version={self.policy_version}"]
        if self.video is not None:
            parts.append(f"video={self.video}")
        return " ".join(parts)


def load_task(run_dir: Path | str) -> TaskSpec:
    """The run's task: the resolved spec it recorded, so a preset changed since the run was
    trained does not change what is evaluated; else its preset name and overrides."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory {run_dir} does not exist")
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no {CONFIG_FILE}; is it a prefdist run directory?")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None
    recorded = config.get("task")
    if isinstance(recorded, dict):
        known = {f.name for f in fields(TaskSpec)}
        return TaskSpec(**{k: v for k, v in recorded.items() if k in known})
    run = config.get("run")
    if not isinstance(run, dict) or not isinstance(run.get("task"), str):
        raise ValueError(f"{path} names no task (expected a \"run\" object with a \"task\")")
    return resolve_task(run["task"], **(run.get("task_overrides") or {}))


def load_policy_weights(run_dir: Path | str) -> dict[str, Any]:
    import torch

    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{Path(run_dir)} has no {CHECKPOINT_FILE}; a run writes it as "
                                "it trains -- has this run completed a policy update?")
    # weights_only with numpy allowed (as the driver's own resume loads it): opening a run
    # directory someone sent you never runs code from it.
    try:
        with torch.serialization.safe_globals(numpy_globals()):
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a torn or foreign file: say which, not a pickle traceback
        reason = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise ValueError(f"{path} cannot be read as a checkpoint ({reason})") from None
    if not isinstance(checkpoint, dict) or "policy" not in checkpoint:
        raise ValueError(f"{path} holds no policy weights (no \"policy\" entry)")
    return checkpoint["policy"]


def _hidden_sizes(state: dict[str, Any]) -> tuple[int, ...]:
    """The policy MLP's hidden widths, read off its weight shapes, so evaluation needs no
    knowledge of which preset built the network."""
    layers = sorted((int(k.split(".")[1]), np.shape(v)) for k, v in state.items()
                    if k.startswith("pi_net.") and k.endswith(".weight"))
    return tuple(int(shape[0]) for _, shape in layers[:-1])


def build_policy(task: TaskSpec, weights: dict[str, Any]) -> Any:
    from prefdist.rl.policies import make_policy

    env = make_env(task)
    try:
        # The CNN policy has no pi_net: its layout is fixed, whatever the widths say.
        policy = make_policy(env.observation_space, env.action_space,
                             hidden_sizes=_hidden_sizes(weights["state"]) or (64, 64))
    finally:
        env.close()
    expected = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    got = {k: tuple(np.shape(v)) for k, v in weights["state"].items()}
    problems = [f"{k} is {got.get(k)} in the checkpoint, {shape} here"
                for k, shape in expected.items() if got.get(k) != shape]
    problems += [f"unexpected {k}" for k in got if k not in expected]
    if problems:
        raise ValueError(f"checkpoint does not fit task {task.name!r}'s policy (trained on "
                         f"another task?): {'; '.join(problems[:3])}")
    policy.set_weights(weights)
    return policy.eval()


def _render(env: gym.Env, task: TaskSpec) -> np.ndarray:
    try:
        frame = env.render()
    except gym.error.DependencyNotInstalled as e:
        raise RuntimeError(f"rendering {task.env_id} needs a package that is not installed: "
                           f"{e}") from None
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        raise RuntimeError(f"{task.env_id} rendered no RGB frame (got {type(frame).__name__})")
    return frame


def _fps(env: gym.Env, task: TaskSpec) -> float:
    fps = env.unwrapped.metadata.get("render_fps")
    if fps:
        return float(fps)
    return 1.0 / task.dt if task.dt else 30.0


def evaluate(run_dir: Path | str, episodes: int = 10, seed: int = 0,
             video: Path | str | None = None) -> EvalResult:
    """Run ``episodes`` deterministic episodes of the run's latest checkpoint.

    ``video`` (a ``.webm`` path) records the first episode: the frame after reset and one
    after every step, so an episode of T steps gives T + 1 frames.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    video_path = Path(video) if video is not None else None
    if video_path is not None and video_path.suffix.lower() != ".webm":
        raise ValueError(f"--video writes WebM; give a path ending in .webm, not {video_path}")
    task = load_task(run_dir)
    weights = load_policy_weights(run_dir)
    policy = build_policy(task, weights)
    if video_path is not None:
        from prefdist.render.gl import GLUnavailable, ensure_gl

        try:
            ensure_gl()  # EGL, else OSMesa (a MUJOCO_GL you set wins)
        except GLUnavailable as e:
            raise RuntimeError(str(e)) from None
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame (classic control)
    # Atari: a game is an episode here (in training the agent plays one endless game).
    if video_path is not None:  # filmed as clips are: MuJoCo's tracking camera, clip size
        from prefdist.render.frames import make_render_env

        env = make_render_env(task, seed=seed, episode_ends=True, reset=False)
    else:
        env = make_env(task, seed=seed, episode_ends=True)
    writer: WebmWriter | None = None
    video_frames = 0

    def record(episode: int) -> None:  # the first episode: the frame after reset and each step
        nonlocal writer, video_frames
        if episode > 0:  # the first episode is over
            if writer is not None:
                writer.close()
                writer = None
            return
        assert video_path is not None  # record is only passed with a video to write
        frame = _render(env, task)
        if writer is None:
            writer = WebmWriter(video_path, _fps(env, task), (frame.shape[1], frame.shape[0]))
        writer.write(frame)
        video_frames += 1

    try:
        played = evaluate_policy(policy, env, episodes,
                                 on_step=record if video_path is not None else None)
    finally:
        if writer is not None:
            writer.close()
        if video_path is not None:
            from prefdist.render.frames import close_render_env

            close_render_env(env)
        else:
            env.close()
    returns, lengths = played.returns, played.lengths
    return EvalResult(task=task.name, episodes=episodes, seed=seed, returns=returns,
                      lengths=lengths, policy_version=int(weights.get("version", 0)),
                      video=str(video_path) if video_path is not None else None,
                      video_frames=video_frames)


def random_policy_reward_per_step(task: TaskSpec, steps: int, seed: int = 12345,
                                  envs: int = 16) -> float:
    """The oracle's reward per env step of uniformly random actions in ``envs`` training
    envs (seeded as a worker seeds them; for Atari one endless game each, life losses
    penalised), ``steps`` steps in all: the floor of a run's true reward per step."""
    if steps < 1 or envs < 1:
        raise ValueError(f"steps and envs must be positive, got {steps} and {envs}")
    made = [make_env(task, seed=seed + i) for i in range(envs)]
    total, taken = 0.0, 0
    try:
        for i, env in enumerate(made):
            env.reset()
            env.action_space.seed(seed + i)
        while taken < steps:
            for env in made:
                _, _, terminated, truncated, info = env.step(env.action_space.sample())
                total += float(info[TRUE_REWARD_KEY])
                taken += 1
                if terminated or truncated:
                    env.reset()
    finally:
        for env in made:
            env.close()
    return total / taken


def random_policy_return(task: TaskSpec, episodes: int = 10, seed: int = 12345) -> float:
    """Mean true return of uniformly random actions: the floor every learning figure is
    compared with."""
    env = make_env(task, seed=seed, episode_ends=True)
    env.action_space.seed(seed)
    total = 0.0
    try:
        for _ in range(episodes):
            env.reset()
            done = False
            while not done:
                _, _, terminated, truncated, info = env.step(env.action_space.sample())
                total += float(info[TRUE_REWARD_KEY])
                done = terminated or truncated
    finally:
        env.close()
    return total / episodes
