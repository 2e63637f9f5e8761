"""Browser-playable WebM clips from RGB frames, with the FFmpeg that PyAV's wheels bundle.

Every current browser plays VP8 and VP9 in WebM (Safari since 14.1), so clips are VP8 by
default, encoded by libvpx in its realtime mode (see :class:`WebmWriter`); OpenCV's writer,
used before, has no speed setting and took ~9x longer. (H.264 in MP4, libx264 ``ultrafast``,
is ~2x faster again but a new media type for every client, for ~30 ms of a ~400 ms clip.)
A simulator often steps faster than a display needs (Hopper: 125 steps/s), so a clip shows
every n-th step at ``step_rate / n`` frames per second and still plays in real time.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import BinaryIO

import av
import cv2
import numpy as np

from prefdist.core.types import WEBM_MEDIA_TYPES

# The bare type; a clip's media_type also names its codec (WEBM_MEDIA_TYPES[codec]).
WEBM_MEDIA_TYPE = "video/webm"
# In order of preference: VP8 encodes ~2.5x faster than VP9 at the same settings.
WEBM_FOURCCS = ("VP80", "VP90")
# libvpx's realtime mode at speed 8: "good" or "best" spend 10-20x longer for ~0.2 dB at
# this bitrate; VP8's faster steps (up to 16) lose 3 dB for a few ms.
_ENCODERS: dict[str, tuple[str, dict[str, str]]] = {
    "VP80": ("libvpx", {"deadline": "realtime", "cpu-used": "8"}),
    "VP90": ("libvpx-vp9", {"deadline": "realtime", "cpu-used": "8"}),
}
# The default bitrate, per pixel shown: 320x240 at 20 fps gets 600 kbit/s, ~38 dB PSNR on
# MuJoCo clips (what OpenCV's writer gave at twice the bytes); at least MIN_BITRATE, which
# small clips (Atari's 160x210 at 15 fps) get, and which costs nothing to speak of.
DEFAULT_BITS_PER_PIXEL = 0.4
MIN_BITRATE = 200_000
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
    codec: str  # the codec that wrote it: "VP80" or "VP90" (a key of WEBM_MEDIA_TYPES)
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


class WebmWriter:
    """Frames to a WebM file or file object, one at a time, with the first of ``codecs``
    (``"VP80"``, ``"VP90"``) that this FFmpeg has (PyAV's wheels bundle both). ``size`` is
    the frames' (width, height); an odd one is padded to even (see :func:`_even`).

    libvpx encodes in its realtime mode at its fastest setting (``cpu-used``): a 1.5 s
    HalfCheetah clip in ~60 ms of one core instead of ~550 ms in its default mode, at the
    same quality for the bitrate. The bitrate is ``bitrate`` (bits/s), or by default
    DEFAULT_BITS_PER_PIXEL of every pixel shown, at least MIN_BITRATE (~38 dB PSNR on
    MuJoCo clips).
    """

    def __init__(self, path: str | os.PathLike[str] | BinaryIO, fps: float,
                 size: tuple[int, int], codecs: Sequence[str] = WEBM_FOURCCS,
                 bitrate: int | None = None) -> None:
        if not fps > 0 or not math.isfinite(fps):
            raise ValueError(f"fps must be positive, got {fps}")
        width, height = size
        if width < 1 or height < 1:
            raise ValueError(f"a clip's frames must be at least 1x1, got {width}x{height}")
        if bitrate is not None and bitrate < 1:
            raise ValueError(f"bitrate must be positive bits/s, got {bitrate}")
        unknown = [c for c in codecs if c not in _ENCODERS]
        if unknown or not codecs:
            raise ValueError(f"codecs must be some of {sorted(_ENCODERS)}, got {list(codecs)}")
        self.size = (width, height)  # the frames'; the video's is even (see _even)
        width, height = width + width % 2, height + height % 2
        self.fps = float(fps)
        self.frames = 0
        self.codec = next((c for c in codecs if _has_encoder(_ENCODERS[c][0])), "")
        if not self.codec:
            raise RuntimeError(f"this FFmpeg (PyAV {av.__version__}) has no encoder for "
                               f"{'/'.join(codecs)}: it lacks libvpx")
        if not isinstance(path, (str, os.PathLike)):
            target: str | BinaryIO = path
        else:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            target = os.fspath(path)
        if bitrate is None:
            bitrate = max(MIN_BITRATE, round(DEFAULT_BITS_PER_PIXEL * width * height * self.fps))
        encoder, options = _ENCODERS[self.codec]
        self._container: av.container.OutputContainer | None = av.open(target, "w",
                                                                       format="webm")
        try:
            # WebM's time base is a millisecond; the frame rate is stored as it is.
            rate = Fraction(self.fps).limit_denominator(1001)
            self._stream = self._container.add_stream(encoder, rate=rate,
                                                      options=dict(options))
            self._stream.width, self._stream.height = width, height
            self._stream.pix_fmt = "yuv420p"
            self._stream.bit_rate = int(bitrate)
            # One thread: clips are small, and a renderer's budget is one core.
            self._stream.thread_count = 1
        except BaseException:
            self._container.close()
            raise

    def write(self, rgb: np.ndarray) -> None:
        frame = np.ascontiguousarray(rgb[..., :3])
        if frame.dtype != np.uint8 or frame.ndim != 3:
            raise ValueError(f"a frame must be (height, width, 3) uint8 RGB, got "
                             f"{frame.shape} {frame.dtype}")
        if (frame.shape[1], frame.shape[0]) != self.size:
            raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]}, this clip is "
                             f"{self.size[0]}x{self.size[1]}")
        if self._container is None:
            raise ValueError(f"{self!r} is closed")
        video = av.VideoFrame.from_ndarray(_even(frame[None])[0], format="rgb24")
        video.pts = self.frames
        self._container.mux(self._stream.encode(video))
        self.frames += 1

    def close(self, flush: bool = True) -> None:
        """Finish the file (``flush``: with the frames the encoder still holds)."""
        if self._container is None:
            return
        try:
            if flush:
                self._container.mux(self._stream.encode(None))
        finally:
            self._container.close()
            self._container = None

    def __enter__(self) -> WebmWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        self.close(flush=exc_type is None)


def _has_encoder(name: str) -> bool:
    try:
        av.codec.Codec(name, "w")
    except av.codec.codec.UnknownCodecError:
        return False
    return True


def encode_webm(frames: np.ndarray | Sequence[np.ndarray], fps: float, *,
                size: tuple[int, int] | None = None,
                codecs: Sequence[str] = WEBM_FOURCCS, bitrate: int | None = None) -> EncodedClip:
    """WebM bytes of ``frames`` (RGB uint8) at ``fps``; ``size`` (width, height) resizes;
    ``bitrate`` (bits/s) overrides the default (see :class:`WebmWriter`)."""
    arr = _as_frames(frames)
    if size is not None:
        arr = resize_frames(arr, *size)
    arr = _even(arr)
    height, width = arr.shape[1:3]
    buf = io.BytesIO()
    with WebmWriter(buf, fps, (width, height), codecs, bitrate) as writer:
        for frame in arr:
            writer.write(frame)
    data = buf.getvalue()
    if not data:
        raise RuntimeError("FFmpeg wrote an empty WebM file")
    return EncodedClip(data, width, height, float(fps), len(arr), writer.codec,
                       WEBM_MEDIA_TYPES[writer.codec])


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
    try:
        container = av.open(io.BytesIO(data), "r")
    except av.error.FFmpegError as e:
        raise ValueError(f"FFmpeg cannot open these bytes as a video: {e}") from None
    with container:
        if not container.streams.video:
            raise ValueError("these bytes hold no video stream")
        stream = container.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        rate = stream.average_rate or stream.guessed_rate
        width, height = stream.codec_context.width, stream.codec_context.height
    stacked = (np.stack(frames) if frames
               else np.zeros((0, height, width, 3), dtype=np.uint8))
    return DecodedClip(stacked, float(rate) if rate else 0.0, width, height)
