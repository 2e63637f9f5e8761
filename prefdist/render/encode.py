"""Browser-playable WebM clips from RGB frames, with OpenCV's bundled FFmpeg.

OpenCV's wheels ship FFmpeg with libvpx but not an H.264 encoder, and every current browser
plays VP9 and VP8 in WebM, so clips are VP9, or VP8 where the VP9 writer cannot be opened.
A simulator often steps faster than a display needs (Hopper: 125 steps/s), so a clip shows
every n-th step at ``step_rate / n`` frames per second and still plays in real time.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from prefdist.core.types import WEBM_MEDIA_TYPES

# The bare type; a clip's media_type also names its codec (WEBM_MEDIA_TYPES[codec]).
WEBM_MEDIA_TYPE = "video/webm"
# In order of preference; OpenCV's FFmpeg build may lack VP9.
WEBM_FOURCCS = ("VP90", "VP80")
DEFAULT_DISPLAY_FPS = 30.0
# Between the two clips of a side-by-side composite, so the eye sees two scenes.
SIDE_BY_SIDE_GAP = 8


@dataclass(frozen=True)
class EncodedClip:
    data: bytes
    width: int
    height: int
    fps: float
    frames: int
    codec: str  # the fourcc that wrote it: "VP90" or "VP80"
    media_type: str = WEBM_MEDIA_TYPE  # with its codec, e.g. 'video/webm; codecs="vp8"'


@dataclass(frozen=True)
class DecodedClip:
    frames: np.ndarray  # (n, height, width, 3) uint8 RGB
    fps: float
    width: int
    height: int


def plan_steps(steps: int, step_rate: float | None,
               display_fps: float = DEFAULT_DISPLAY_FPS) -> tuple[list[int], float]:
    """Which of a segment's ``steps`` to show, and the frame rate that plays them in real time.

    ``step_rate`` is env steps per simulated second (``1 / dt``); None shows every step at
    ``display_fps``. With a faster simulator every n-th step is kept, n = round(step_rate /
    display_fps), so the clip plays at ``step_rate / n`` fps (Hopper: every 4th step, 31.25
    fps); a slower one shows every step at its own rate (HalfCheetah: 20 fps).
    """
    if steps < 1:
        raise ValueError(f"a clip needs at least one step, got {steps}")
    if not display_fps > 0 or not math.isfinite(display_fps):
        raise ValueError(f"display_fps must be positive, got {display_fps}")
    if step_rate is None:
        return list(range(steps)), float(display_fps)
    if not step_rate > 0 or not math.isfinite(step_rate):
        raise ValueError(f"step_rate must be positive, got {step_rate}")
    stride = max(1, round(step_rate / display_fps))
    return list(range(0, steps, stride)), step_rate / stride


def _as_frames(frames: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] not in (3, 4) or len(arr) == 0:
        raise ValueError(f"frames must be (n, height, width, 3) RGB with n >= 1, got "
                         f"{arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {arr.dtype}")
    return arr[..., :3]


def resize_frames(frames: np.ndarray, width: int, height: int) -> np.ndarray:
    """``frames`` at ``width`` x ``height``: area averaging to shrink, nearest to enlarge
    (keeps pixel art such as Atari frames sharp)."""
    frames = _as_frames(frames)
    h, w = frames.shape[1:3]
    if (w, h) == (width, height):
        return frames
    shrink = width * height < w * h
    interp = cv2.INTER_AREA if shrink else cv2.INTER_NEAREST
    return np.stack([cv2.resize(f, (width, height), interpolation=interp) for f in frames])


def _even(frames: np.ndarray) -> np.ndarray:
    # 4:2:0 chroma covers 2x2 pixel blocks; an odd edge is padded by repeating it, so every
    # decoder shows the size we report.
    h, w = frames.shape[1:3]
    ph, pw = h % 2, w % 2
    if ph or pw:
        frames = np.pad(frames, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
    return frames


_stderr_lock = threading.Lock()


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Opening a VP8/VP9 WebM writer prints "tag ... is not supported with codec id ..." and
    then encodes fine; a renderer would print it once per clip. OpenCV writes it with a bare
    fprintf (its log level does not apply), so fd 2 points at /dev/null while the writer
    opens: a few milliseconds in which other threads' stderr is dropped too."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    with _stderr_lock:
        saved = None
        try:
            sys.stderr.flush()
            saved = os.dup(2)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
        except OSError:  # no fd 2 to redirect (embedded interpreters): just be noisy
            pass
        try:
            yield
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
            cv2.utils.logging.setLogLevel(level)


class WebmWriter:
    """Frames to a WebM file, one at a time (VP9, else VP8)."""

    def __init__(self, path: str | os.PathLike[str], fps: float, size: tuple[int, int],
                 codecs: Sequence[str] = WEBM_FOURCCS, bitrate: int | None = None) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.size = size
        self.fps = float(fps)
        self.frames = 0
        self.codec = ""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        params: list[int] = []
        if bitrate is not None:
            prop = getattr(cv2, "VIDEOWRITER_PROP_BITRATE", None)  # OpenCV >= 4.11
            if prop is None:
                raise ValueError("this OpenCV cannot set a WebM bitrate; leave bitrate unset")
            params = [prop, int(bitrate)]
        with _quiet_opencv():
            for code in codecs:
                writer = cv2.VideoWriter(str(self.path), cv2.CAP_FFMPEG,
                                         cv2.VideoWriter_fourcc(*code), self.fps, size, params)
                if writer.isOpened():
                    self._writer, self.codec = writer, code
                    break
                writer.release()
            else:
                raise RuntimeError(f"OpenCV cannot write WebM ({'/'.join(codecs)}) here; its "
                                   "FFmpeg build lacks libvpx")

    def write(self, rgb: np.ndarray) -> None:
        frame = np.ascontiguousarray(rgb[..., :3][..., ::-1])  # RGB -> OpenCV's BGR
        if (frame.shape[1], frame.shape[0]) != self.size:
            raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]}, this clip is "
                             f"{self.size[0]}x{self.size[1]}")
        self._writer.write(frame)
        self.frames += 1

    def close(self) -> None:
        self._writer.release()

    def __enter__(self) -> WebmWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def encode_webm(frames: np.ndarray | Sequence[np.ndarray], fps: float, *,
                size: tuple[int, int] | None = None,
                codecs: Sequence[str] = WEBM_FOURCCS, bitrate: int | None = None) -> EncodedClip:
    """WebM bytes of ``frames`` (RGB uint8) at ``fps``; ``size`` (width, height) resizes.

    ``bitrate`` (bits/s) caps the size; FFmpeg's default gives ~38 dB PSNR on MuJoCo clips
    (~160 kB for 1.5 s of HalfCheetah at 320x240 in VP9), 600_000 ~36 dB at 40% of it.
    """
    arr = _as_frames(frames)
    if size is not None:
        arr = resize_frames(arr, *size)
    arr = _even(arr)
    height, width = arr.shape[1:3]
    # VideoWriter only writes files: a private temporary one, read back and removed.
    fd, name = tempfile.mkstemp(suffix=".webm", prefix="prefdist-clip-")
    os.close(fd)
    try:
        with WebmWriter(name, fps, (width, height), codecs, bitrate) as writer:
            for frame in arr:
                writer.write(frame)
        data = Path(name).read_bytes()
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(name)
    if not data:
        raise RuntimeError("OpenCV wrote an empty WebM file")
    return EncodedClip(data, width, height, float(fps), len(arr), writer.codec,
                       WEBM_MEDIA_TYPES.get(writer.codec, WEBM_MEDIA_TYPE))


def side_by_side(left: np.ndarray, right: np.ndarray, gap: int = SIDE_BY_SIDE_GAP,
                 background: int = 255) -> np.ndarray:
    """One frame sequence showing ``left`` and ``right`` next to each other, frame by frame.

    The shorter clip holds its last frame, so both play in lockstep for the longer one's
    length; a shorter frame is centred vertically on ``background``.
    """
    left, right = _as_frames(left), _as_frames(right)
    n = max(len(left), len(right))
    height = max(left.shape[1], right.shape[1])

    def fit(clip: np.ndarray) -> np.ndarray:
        if len(clip) < n:
            clip = np.concatenate([clip, np.repeat(clip[-1:], n - len(clip), axis=0)])
        top = (height - clip.shape[1]) // 2
        bottom = height - clip.shape[1] - top
        if top or bottom:
            clip = np.pad(clip, ((0, 0), (top, bottom), (0, 0), (0, 0)),
                          constant_values=background)
        return clip

    spacer = np.full((n, height, gap, 3), background, dtype=np.uint8)
    return np.concatenate([fit(left), spacer, fit(right)], axis=2)


def encode_side_by_side(left: np.ndarray, right: np.ndarray, fps: float, *,
                        gap: int = SIDE_BY_SIDE_GAP, codecs: Sequence[str] = WEBM_FOURCCS,
                        bitrate: int | None = None) -> EncodedClip:
    """One WebM of both clips of a query, so they cannot drift apart in the player."""
    return encode_webm(side_by_side(left, right, gap), fps, codecs=codecs, bitrate=bitrate)


def decode_webm(data: bytes) -> DecodedClip:
    """Every frame of a WebM clip (RGB), its frame rate and size: for tests and benchmarks."""
    fd, name = tempfile.mkstemp(suffix=".webm", prefix="prefdist-clip-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        cap = cv2.VideoCapture(name)
        try:
            if not cap.isOpened():
                raise ValueError("OpenCV cannot open these bytes as a video")
            fps = float(cap.get(cv2.CAP_PROP_FPS))
            width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            frames = []
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                frames.append(frame[..., ::-1])
        finally:
            cap.release()
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(name)
    stacked = (np.stack(frames) if frames
               else np.zeros((0, height, width, 3), dtype=np.uint8))
    return DecodedClip(stacked, fps, width, height)
