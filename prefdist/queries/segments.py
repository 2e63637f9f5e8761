"""The bounded buffer trajectory segments wait in until a query picks them.

Segments themselves (:class:`prefdist.core.types.Segment`, with their hidden truth kept
apart) are a ground-floor type: env workers record them, the oracle and the label store read
them.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from prefdist.core.types import Segment, SegmentTruth


class SegmentBuffer:
    """The most recent ``capacity`` segments, in preallocated ring storage.

    Memory is fixed once the first segment arrives (its shapes and dtypes set the layout), so
    the buffer never grows however long a run lasts: adding to a full buffer evicts the oldest.
    Batched reads (:meth:`arrays`) are one fancy index, cheap enough for continuous query
    selection. Thread-safe: env workers add while the reward model samples.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 2:
            raise ValueError(f"segment buffer capacity must be at least 2, got {capacity}")
        self.capacity = capacity
        self._lock = threading.Lock()
        self._obs: np.ndarray | None = None
        self._acts: np.ndarray | None = None
        self._rewards: np.ndarray | None = None
        self._render: list[Mapping[str, np.ndarray]] = [{}] * capacity
        self._info: list[Mapping[str, float | int | str]] = [{}] * capacity
        self._ids: list[str | None] = [None] * capacity
        self._slot: dict[str, int] = {}
        self._next = 0
        self.added = 0  # total ever added, evicted included

    def __len__(self) -> int:
        return len(self._slot)

    @property
    def segment_length(self) -> int:
        """Steps per segment (0 before the first segment arrives)."""
        return 0 if self._obs is None else int(self._obs.shape[1])

    def __contains__(self, segment_id: object) -> bool:
        return segment_id in self._slot

    def _allocate(self, seg: Segment) -> None:
        self._obs = np.zeros((self.capacity, *np.shape(seg.obs)), dtype=np.asarray(seg.obs).dtype)
        self._acts = np.zeros(
            (self.capacity, *np.shape(seg.acts)), dtype=np.asarray(seg.acts).dtype
        )
        self._rewards = np.zeros((self.capacity, len(seg)), dtype=np.float32)

    def add(self, seg: Segment) -> None:
        with self._lock:
            if self._obs is None:
                self._allocate(seg)
            assert self._obs is not None and self._acts is not None and self._rewards is not None
            obs_shape, acts_shape = np.shape(seg.obs), np.shape(seg.acts)
            if obs_shape != self._obs.shape[1:] or acts_shape != self._acts.shape[1:]:
                raise ValueError(
                    f"segment {seg.id}: shapes obs {obs_shape} / acts {acts_shape}"
                    f" differ from this buffer's {self._obs.shape[1:]} / {self._acts.shape[1:]}"
                )
            if seg.id in self._slot:
                raise ValueError(f"segment {seg.id} is already in the buffer")
            slot = self._next
            old = self._ids[slot]
            if old is not None:
                del self._slot[old]
            self._obs[slot] = seg.obs
            self._acts[slot] = seg.acts
            self._rewards[slot] = seg.truth.rewards
            self._render[slot] = seg.truth.render_state
            self._info[slot] = seg.info
            self._ids[slot] = seg.id
            self._slot[seg.id] = slot
            self._next = (slot + 1) % self.capacity
            self.added += 1

    def extend(self, segments: Iterable[Segment]) -> None:
        for seg in segments:
            self.add(seg)

    def ids(self) -> list[str]:
        with self._lock:
            return list(self._slot)

    def _slots(self, ids: Sequence[str]) -> np.ndarray:
        try:
            return np.fromiter((self._slot[i] for i in ids), dtype=np.int64, count=len(ids))
        except KeyError as e:
            raise KeyError(
                f"segment {e.args[0]} is not in the buffer (never added, or evicted)"
            ) from None

    def arrays(self, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Observations ``(n, k, *obs_shape)`` and actions ``(n, k, *act_shape)`` for ``ids``."""
        with self._lock:
            if self._obs is None or self._acts is None:
                raise KeyError("the segment buffer is empty")
            slots = self._slots(ids)
            return self._obs[slots], self._acts[slots]

    def get(self, segment_id: str) -> Segment:
        with self._lock:
            if self._obs is None or self._acts is None or self._rewards is None:
                raise KeyError(f"segment {segment_id} is not in the buffer (it is empty)")
            (slot,) = self._slots([segment_id])
            return Segment(
                obs=self._obs[slot].copy(),
                acts=self._acts[slot].copy(),
                truth=SegmentTruth(self._rewards[slot].copy(), self._render[slot]),
                id=segment_id,
                info=self._info[slot],
            )

    def sample_pairs(self, n: int, rng: np.random.Generator) -> list[tuple[str, str]]:
        """``n`` random pairs of two different segments (pairs may repeat across draws)."""
        with self._lock:
            ids = list(self._slot)
        if len(ids) < 2:
            raise ValueError(f"need at least 2 segments in the buffer to pair, have {len(ids)}")
        a = rng.integers(0, len(ids), size=n)
        # Offset by 1..len-1 so the second segment always differs from the first.
        b = (a + rng.integers(1, len(ids), size=n)) % len(ids)
        return [(ids[i], ids[j]) for i, j in zip(a.tolist(), b.tolist(), strict=True)]
