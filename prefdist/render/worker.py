"""The render role: draws and encodes clips from segments' render states, nothing else.

In a Ray run each :class:`RenderWorker` is an actor of its own (a CPU each, and a share of a
GPU where the run asks for one: MuJoCo's EGL then draws on the card), and the clip renderer
in the reward model's process hands it the render state of each clip it needs; the clips of
one query are drawn on different workers at once. In one process the render workers are
objects of the reward model's process, called on the clip renderer's thread.

There they share the GIL with env stepping, the policy update and the reward fitter, which
run Python for long stretches. Drawing a frame is a handful of MuJoCo and GL calls that
each let go of the GIL and then wait to take it back, by default up to 5 ms each time
(``sys.getswitchinterval``) while another thread holds it. So while a worker draws, the
interpreter's switch interval is 1 ms (:func:`gil_priority`): beside one busy torch thread
a HalfCheetah clip took 818 ms at 5 ms and 671 ms at 1 ms (mean of 9, 520 ms alone; load
~5). In a Ray actor, alone in its process, it changes nothing.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import threading
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from prefdist.render.encode import WEBM_FOURCCS, EncodedClip, encode_webm, side_by_side
from prefdist.render.frames import DEFAULT_RENDER_SETTINGS, FrameRenderer, RenderSettings

if TYPE_CHECKING:
    from prefdist.envs.tasks import TaskSpec

# The switch interval while clips are drawn (see the module docstring).
DRAWING_SWITCH_INTERVAL = 0.001
_drawing_lock = threading.Lock()
_drawing = 0  # calls inside gil_priority, any thread
_saved_interval = 0.0


@contextlib.contextmanager
def gil_priority() -> Iterator[None]:
    """The interpreter's switch interval at DRAWING_SWITCH_INTERVAL for the block (nested
    and concurrent blocks too), and what it was afterwards."""
    global _drawing, _saved_interval
    with _drawing_lock:
        if _drawing == 0:
            _saved_interval = sys.getswitchinterval()
            sys.setswitchinterval(min(_saved_interval, DRAWING_SWITCH_INTERVAL))
        _drawing += 1
    try:
        yield
    finally:
        with _drawing_lock:
            _drawing -= 1
            if _drawing == 0:
                sys.setswitchinterval(_saved_interval)


def draw_clip(renderer: FrameRenderer, render_state: Mapping[str, np.ndarray],
              steps: Sequence[int], fps: float, codecs: Sequence[str]) -> EncodedClip:
    """The WebM clip of ``steps`` of one segment, shown at ``fps``."""
    return encode_webm(renderer.frames(render_state, steps), fps, codecs=codecs)


def draw_pair(renderer: FrameRenderer, left: Mapping[str, np.ndarray],
              right: Mapping[str, np.ndarray], steps: tuple[Sequence[int], Sequence[int]],
              fps: float, codecs: Sequence[str]) -> tuple[EncodedClip, EncodedClip, EncodedClip]:
    """The left clip, the right clip and both side by side in one video, from one drawing
    of each segment's frames."""
    a, b = renderer.frames(left, steps[0]), renderer.frames(right, steps[1])
    return (encode_webm(a, fps, codecs=codecs), encode_webm(b, fps, codecs=codecs),
            encode_webm(side_by_side(a, b), fps, codecs=codecs))


class RenderWorker:
    """Draws clips for the clip renderer (see the module docstring).

    A GL context belongs to the thread that made it: Ray runs an actor's calls on one
    thread; in one process each calling thread draws with a renderer of its own, and a lock
    keeps callers to one call at a time.
    """

    def __init__(self, spec: TaskSpec | None,
                 settings: RenderSettings = DEFAULT_RENDER_SETTINGS) -> None:
        self.spec = spec
        self.settings = settings
        self._local = threading.local()  # .renderer: this thread's FrameRenderer
        self._lock = threading.Lock()

    def check(self) -> dict[str, object]:
        """Where this worker draws: its process (``pid``, ``host``) and the GL backend for
        MuJoCo tasks (``gl``, None for recorded frames). Raises
        :class:`prefdist.render.gl.GLUnavailable` naming what is missing."""
        from prefdist.render.frames import is_mujoco_task
        from prefdist.render.gl import ensure_gl

        gl = None
        if self.spec is not None and is_mujoco_task(self.spec):
            gl = ensure_gl().describe()
        return {"gl": gl, "pid": os.getpid(), "host": socket.gethostname()}

    def render(self, render_state: Mapping[str, np.ndarray], steps: Sequence[int],
               fps: float, codecs: Sequence[str] = WEBM_FOURCCS) -> EncodedClip:
        with self._lock, gil_priority():
            return draw_clip(self._frame_renderer(), render_state, steps, fps, codecs)

    def render_pair(self, left: Mapping[str, np.ndarray], right: Mapping[str, np.ndarray],
                    steps: tuple[Sequence[int], Sequence[int]], fps: float,
                    codecs: Sequence[str] = WEBM_FOURCCS
                    ) -> tuple[EncodedClip, EncodedClip, EncodedClip]:
        with self._lock, gil_priority():
            return draw_pair(self._frame_renderer(), left, right, steps, fps, codecs)

    def _frame_renderer(self) -> FrameRenderer:
        renderer: FrameRenderer | None = getattr(self._local, "renderer", None)
        if renderer is None:
            self.check()  # MUJOCO_GL chosen before the renderer imports mujoco
            renderer = self._local.renderer = FrameRenderer(self.spec, self.settings)
        return renderer

    def close(self) -> None:
        """Free the calling thread's renderer (its GL context is current there only)."""
        with self._lock:
            renderer = getattr(self._local, "renderer", None)
            if renderer is not None:
                self._local.renderer = None
                renderer.close()
