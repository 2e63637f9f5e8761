"""Data types shared across floors.

- Segments: k consecutive (observation, action) steps of one trajectory. What a learner or
  reward model may read (``obs``, ``acts``) is kept apart from what only the synthetic oracle,
  evaluation and the clip renderer may read (``truth``: the oracle's per-step rewards and the
  state needed to render the clip later), so that the true reward cannot leak by accident.
- A labeler's answer to a query (:class:`Choice`), and the preference distribution μ it
  stands for.
- Rendered clips (:class:`ClipMeta`) and the key a pair's side-by-side clip is kept under.
"""

from __future__ import annotations

import enum
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

# --- segments ---------------------------------------------------------------------------


def new_segment_id() -> str:
    """A fresh, globally unique segment id."""
    return uuid.uuid4().hex


@dataclass(frozen=True)
class SegmentTruth:
    """The hidden side of a segment: never given to a learner or to the reward model.

    ``rewards`` are the oracle's per-step rewards (for MuJoCo tasks: without control costs).
    ``render_state`` holds per-step arrays a renderer replays: ``qpos``/``qvel`` for MuJoCo,
    ``frames`` for Atari. Every array in it has the segment's length as its first dimension.
    """

    rewards: np.ndarray
    render_state: Mapping[str, np.ndarray] = field(default_factory=dict)

    @property
    def ret(self) -> float:
        """Undiscounted true return over the segment."""
        return float(np.sum(self.rewards, dtype=np.float64))


@dataclass(frozen=True)
class Segment:
    """k consecutive steps of one trajectory, with its hidden truth kept apart."""

    obs: np.ndarray
    acts: np.ndarray
    truth: SegmentTruth
    id: str = field(default_factory=new_segment_id)
    # Free-form provenance (env steps when recorded, policy version, worker id, ...).
    info: Mapping[str, float | int | str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"segment id must be a non-empty string, got {self.id!r}")
        obs, acts = np.asarray(self.obs), np.asarray(self.acts)
        if obs.ndim < 1 or len(obs) == 0:
            raise ValueError(f"segment {self.id}: needs at least one step, got obs {obs.shape}")
        k = len(obs)
        if len(acts) != k:
            raise ValueError(f"segment {self.id}: {k} observations but {len(acts)} actions")
        rewards = np.asarray(self.truth.rewards)
        if rewards.shape != (k,):
            raise ValueError(
                f"segment {self.id}: true rewards must have shape ({k},), got {rewards.shape}"
            )
        for key, value in self.truth.render_state.items():
            if len(np.asarray(value)) != k:
                raise ValueError(
                    f"segment {self.id}: render state {key!r} has {len(value)} steps, expected {k}"
                )

    def __len__(self) -> int:
        return len(self.obs)


# --- labels ------------------------------------------------------------------------------


class Choice(enum.IntEnum):
    """Values match ``prefdist.v1.Choice`` in the public protocol (0 is UNSPECIFIED there)."""

    LEFT = 1
    RIGHT = 2
    TIE = 3
    INCOMPARABLE = 4

    @property
    def mu(self) -> tuple[float, float] | None:
        """μ over (left, right) as in Section 2.2.2; ``None`` for incomparable pairs, which
        are kept in the store but never trained on."""
        return _MU[self]


_MU: dict[Choice, tuple[float, float] | None] = {
    Choice.LEFT: (1.0, 0.0),
    Choice.RIGHT: (0.0, 1.0),
    Choice.TIE: (0.5, 0.5),
    Choice.INCOMPARABLE: None,
}


def validate_mu(mu: tuple[float, float] | list[float]) -> tuple[float, float]:
    """Check that ``mu`` is a distribution over two outcomes; return it as floats."""
    try:
        left, right = (float(x) for x in mu)
    except (TypeError, ValueError):
        raise ValueError(f"μ must be two numbers (left, right), got {mu!r}") from None
    if not (0.0 <= left <= 1.0 and 0.0 <= right <= 1.0) or abs(left + right - 1.0) > 1e-6:
        raise ValueError(f"μ must lie on the simplex (both in [0, 1], summing to 1), got {mu!r}")
    return left, right


# --- clips -------------------------------------------------------------------------------

# A clip's media type names its codec (RFC 6381), by the key of the codec that encoded it, so
# that a player can ask whether it plays it (MediaSource.isTypeSupported, canPlayType).
WEBM_MEDIA_TYPES: dict[str, str] = {
    "VP80": 'video/webm; codecs="vp8"',
    "VP90": 'video/webm; codecs="vp9"',
}


def base_media_type(media_type: str) -> str:
    """``media_type`` without its parameters: ``video/webm`` for each of WEBM_MEDIA_TYPES
    (and for the bare ``video/webm`` clip stores held before the codec was named)."""
    return media_type.split(";", 1)[0].strip().lower()


@dataclass(frozen=True)
class ClipMeta:
    """A rendered clip of one segment."""

    clip_id: str
    segment_id: str
    media_type: str
    width: int
    height: int
    fps: float
    frames: int
    size_bytes: int
    sha256: str


def pair_key(left_id: str, right_id: str) -> str:
    """What a ClipSource keeps the side-by-side composite of two segments' clips under, in
    place of a segment id (the clip store needs, labels and prunes it as one)."""
    return f"{left_id}+{right_id}"
