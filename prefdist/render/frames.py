"""A stored segment's frames, redrawn from its render state.

Segments carry what is needed to redraw them (:func:`prefdist.envs.wrappers.render_state`),
not pixels, so clips are drawn only for the few segments that are actually offered to people.

* MuJoCo (``qpos``/``qvel``): ``set_state`` on an env of the task, then Gymnasium's
  offscreen renderer. ``set_state`` runs ``mj_forward``, so the picture depends on the state
  alone: the same state gives the same pixels. (A live env's ``render()`` after ``step`` draws
  the body poses ``mj_step`` computed *before* its last integration, a sub-step behind
  ``qpos``; a replay draws ``qpos`` itself, which is what the observation describes.)
* Classic control (``state``, e.g. Pendulum): the env's ``state`` is set and its own
  ``render`` draws it. Pendulum's torque arrow is not drawn: it shows the previous action,
  which the render state does not hold.
* Recorded frames (``frames``, uint8 ``(T, H, W, 3)``; Atari): used as they are, with an
  optional mask over the top rows (the score, which tells a labeler the reward).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from prefdist.envs.tasks import TaskSpec, make_env
from prefdist.render.encode import resize_frames
from prefdist.render.gl import ensure_gl

FRAMES_KEY = "frames"
QPOS_KEY = "qpos"
QVEL_KEY = "qvel"
STATE_KEY = "state"
# A reset before the first frame gives the renderer's free camera (tasks without a tracking
# camera: Reacher, the inverted pendulums) the same initial placement in every process.
_RESET_SEED = 0


@dataclass(frozen=True)
class RenderSettings:
    """How clips look.

    ``width`` x ``height`` is a MuJoCo frame's size, and the box other frames are fitted into
    (keeping their aspect; recorded frames are only enlarged by whole factors, so Atari's
    160x210 stays 160x210 in the default box). 320x240 keeps two clips side by side within
    a laptop screen and costs ~10 ms per frame (HalfCheetah) with software GL on one core.

    ``camera`` names a model camera to film with when the model has one: MuJoCo's locomotion
    models define a ``track`` camera that follows the body, whereas Gymnasium's default free
    camera stays where the body started (a running cheetah leaves it within a clip).

    ``shadow_size``, ``multisamples`` and ``reflection`` set MuJoCo's shadow map resolution,
    MSAA and the floor's mirror image: the model defaults (4096, 4x, reflective floors) make
    a software-rendered frame ~6x slower than 512, none and no reflection, which look much
    the same at this size (the shadows that show contact with the ground stay, a little
    softer; the floor's faint mirror image of the body, a second drawing of the scene, goes).
    Raise them when rendering on a GPU.

    ``mask_top_rows`` blanks the top rows of recorded frames with ``mask_value`` (Atari
    scores; the row count is per game and set with the Atari tasks).
    """

    width: int = 320
    height: int = 240
    camera: str | None = "track"
    shadow_size: int = 512
    multisamples: int = 0
    reflection: bool = False
    mask_top_rows: int = 0
    mask_value: int = 0

    def __post_init__(self) -> None:
        problems = []
        if self.width < 2 or self.height < 2:
            problems.append(f"width and height must be >= 2, got {self.width}x{self.height}")
        if self.shadow_size < 1:
            problems.append(f"shadow_size must be >= 1, got {self.shadow_size}")
        if self.multisamples < 0:
            problems.append(f"multisamples must be >= 0, got {self.multisamples}")
        if self.mask_top_rows < 0:
            problems.append(f"mask_top_rows must be >= 0, got {self.mask_top_rows}")
        if not 0 <= self.mask_value <= 255:
            problems.append(f"mask_value must be in [0, 255], got {self.mask_value}")
        if problems:
            raise ValueError("render settings: " + "; ".join(problems))


DEFAULT_RENDER_SETTINGS = RenderSettings()


def render_kind(render_state: Mapping[str, Any]) -> str:
    """``"frames"``, ``"mujoco"`` or ``"state"``: how a segment with this render state is drawn."""
    if FRAMES_KEY in render_state:
        return "frames"
    if QPOS_KEY in render_state and QVEL_KEY in render_state:
        return "mujoco"
    if STATE_KEY in render_state:
        return "state"
    raise ValueError(
        f"render state with keys {sorted(render_state)} cannot be drawn: expected "
        f"{FRAMES_KEY!r} (recorded frames), {QPOS_KEY!r}+{QVEL_KEY!r} (MuJoCo) or "
        f"{STATE_KEY!r} (classic control)")


def is_mujoco_task(spec: TaskSpec) -> bool:
    """Whether ``spec``'s env is a MuJoCo env (so drawing it needs headless GL)."""
    try:
        entry = gym.spec(spec.env_id).entry_point
    except gym.error.Error:
        return False
    name = entry if isinstance(entry, str) else getattr(entry, "__module__", "")
    return "mujoco" in name.lower()


def fit_frames(frames: np.ndarray, width: int, height: int) -> np.ndarray:
    """``frames`` fitted into a ``width`` x ``height`` box, aspect kept: shrunk smoothly if
    too large, else enlarged by the largest whole factor that fits (pixel art stays sharp)."""
    h, w = frames.shape[1:3]
    scale = min(width / w, height / h)
    if scale < 1:
        size = (max(2, round(w * scale)), max(2, round(h * scale)))
    else:
        factor = int(scale)
        size = (w * factor, h * factor)
    return resize_frames(frames, *size)


def make_render_env(spec: TaskSpec, settings: RenderSettings = DEFAULT_RENDER_SETTINGS, *,
                    seed: int | None = None, episode_ends: bool = False,
                    reset: bool = True) -> gym.Env:
    """An ``rgb_array`` env of ``spec`` that draws frames as clips show them (MuJoCo: the
    model's tracking camera, the clip size and quality).

    The same construction serves the clip renderer, ``prefdist eval --video`` and anyone who
    wants live frames that match replayed ones (tests). ``seed`` and ``episode_ends`` are
    :func:`~prefdist.envs.tasks.make_env`'s; ``reset=False`` leaves the first reset (and
    its seed) to the caller. Close it with :func:`close_render_env`.
    """
    # Classic-control tasks draw with pygame, whose SDL would look for a display (and print
    # an error without one); offscreen drawing needs none. SDL would also install its own
    # SIGINT/SIGTERM handlers, and a run that draws clips would then ignore SIGTERM.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")
    mujoco = is_mujoco_task(spec)
    if mujoco:
        ensure_gl()  # before gym.make imports mujoco
        kwargs = {**spec.env_kwargs, "width": settings.width, "height": settings.height}
        if settings.camera and "camera_id" not in kwargs and "camera_name" not in kwargs:
            # A name the model lacks resolves to -1, Gymnasium's default free camera.
            kwargs["camera_name"] = settings.camera
        spec = replace(spec, env_kwargs=kwargs)
    env = make_env(spec, seed=seed, render_mode="rgb_array", episode_ends=episode_ends)
    if mujoco:
        quality = env.unwrapped.model.vis.quality  # type: ignore[attr-defined]
        # Read when the GL context is made, on the first render: set them before it.
        quality.shadowsize = settings.shadow_size
        quality.offsamples = settings.multisamples
        if not settings.reflection:
            env.unwrapped.model.mat_reflectance[:] = 0  # type: ignore[attr-defined]
    if reset:
        env.reset(seed=_RESET_SEED)
    return env


def _viewer(env: gym.Env) -> Any:
    renderer = getattr(env.unwrapped, "mujoco_renderer", None)
    return getattr(renderer, "viewer", None) if renderer is not None else None


def close_render_env(env: gym.Env) -> None:
    """Close ``env`` and free its GL resources with its own context current.

    MuJoCo's render context frees its GL objects when it is garbage collected, in whatever
    context is current then; GL object names repeat across contexts, so a stray collection
    can delete another live renderer's framebuffer (it then draws black). Freeing here, with
    the right context current, leaves nothing for the collector to do.
    """
    viewer = _viewer(env)
    if viewer is not None:
        viewer.make_context_current()
        viewer.con.free()
    env.close()


class FrameRenderer:
    """Draws segments' frames from their render state (see the module docstring).

    ``spec`` may be None when only recorded frames are drawn. The env (and, for MuJoCo, its
    GL context) is made on first use and belongs to the thread that made it: a GL context is
    current in one thread at a time, so use one FrameRenderer per thread. Not thread-safe.
    """

    def __init__(self, spec: TaskSpec | None,
                 settings: RenderSettings = DEFAULT_RENDER_SETTINGS) -> None:
        self.spec = spec
        self.settings = settings
        self._env: gym.Env | None = None
        self._thread: int | None = None

    def _ensure_env(self) -> gym.Env:
        if self._env is None:
            if self.spec is None:
                raise ValueError("this FrameRenderer has no task, so it can only show "
                                 f"recorded frames (render state {FRAMES_KEY!r})")
            self._env = make_render_env(self.spec, self.settings)
            self._thread = threading.get_ident()
        elif self._thread != threading.get_ident():
            raise RuntimeError("a FrameRenderer draws on the thread that made its env "
                               "(its GL context is current there); make one per thread")
        return self._env

    def frames(self, render_state: Mapping[str, np.ndarray],
               steps: Sequence[int] | None = None) -> np.ndarray:
        """RGB frames ``(n, H, W, 3)`` uint8 of the given steps (default: every step)."""
        kind = render_kind(render_state)
        length = len(next(iter(render_state.values())))
        index = list(range(length)) if steps is None else list(steps)
        if not index:
            raise ValueError("no steps to draw")
        if min(index) < 0 or max(index) >= length:
            raise ValueError(f"steps must be in [0, {length}), got {min(index)}..{max(index)}")
        if kind == "frames":
            return self._recorded(np.asarray(render_state[FRAMES_KEY]), index)
        env = self._ensure_env()
        if kind == "mujoco":
            return self._mujoco(env, render_state, index)
        return self._classic(env, np.asarray(render_state[STATE_KEY]), index)

    def _recorded(self, frames: np.ndarray, index: list[int]) -> np.ndarray:
        if frames.dtype != np.uint8:
            raise ValueError(f"recorded frames must be uint8, got {frames.dtype}")
        if frames.ndim == 3:  # grayscale
            frames = np.repeat(frames[..., None], 3, axis=-1)
        if frames.ndim != 4 or frames.shape[-1] not in (3, 4):
            raise ValueError(f"recorded frames must be (T, H, W, 3), got {frames.shape}")
        out = frames[index, ..., :3]  # fancy indexing copies: masking leaves the segment be
        rows = self.settings.mask_top_rows
        if rows:
            out[:, :rows] = self.settings.mask_value
        return fit_frames(out, self.settings.width, self.settings.height)

    def _mujoco(self, env: gym.Env, render_state: Mapping[str, np.ndarray],
                index: list[int]) -> np.ndarray:
        base: Any = env.unwrapped
        qpos = np.asarray(render_state[QPOS_KEY], dtype=np.float64)
        qvel = np.asarray(render_state[QVEL_KEY], dtype=np.float64)
        if qpos.shape[1:] != (base.model.nq,) or qvel.shape[1:] != (base.model.nv,):
            raise ValueError(
                f"render state has qpos {qpos.shape[1:]} / qvel {qvel.shape[1:]} per step; "
                f"{self.spec.env_id if self.spec else 'this env'} has nq={base.model.nq}, "
                f"nv={base.model.nv} (was the segment recorded on another task?)")
        out = []
        for t in index:
            base.set_state(qpos[t], qvel[t])
            viewer = _viewer(env)
            if viewer is not None:
                # Another context may have been made current since (a second renderer).
                viewer.make_context_current()
            out.append(np.asarray(env.render(), dtype=np.uint8))
        return np.stack(out)

    def _classic(self, env: gym.Env, state: np.ndarray, index: list[int]) -> np.ndarray:
        base: Any = env.unwrapped
        out = []
        for t in index:
            base.state = np.array(state[t])
            if hasattr(base, "last_u"):
                base.last_u = None  # Pendulum's torque arrow: see the module docstring
            out.append(np.asarray(env.render(), dtype=np.uint8))
        return fit_frames(np.stack(out), self.settings.width, self.settings.height)

    def close(self) -> None:
        if self._env is not None:
            close_render_env(self._env)
            self._env = None

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
