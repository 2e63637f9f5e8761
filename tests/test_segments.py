"""Segments keep the hidden truth apart; the buffer is bounded and evicts the oldest."""

from __future__ import annotations

import numpy as np
import pytest

from prefdist.core.types import Segment, SegmentTruth
from prefdist.queries.segments import SegmentBuffer


def seg(value: float, k: int = 4, sid: str | None = None) -> Segment:
    truth = SegmentTruth(np.full(k, value, np.float32), {"qpos": np.full((k, 3), value)})
    kwargs = {"id": sid} if sid else {}
    return Segment(np.full((k, 2), value, np.float32), np.full((k, 1), value, np.float32), truth,
                   **kwargs)


def test_segment_checks_lengths() -> None:
    with pytest.raises(ValueError, match="3 observations but 2 actions"):
        Segment(np.zeros((3, 2)), np.zeros((2, 1)), SegmentTruth(np.zeros(3)))
    with pytest.raises(ValueError, match="true rewards must have shape"):
        Segment(np.zeros((3, 2)), np.zeros((3, 1)), SegmentTruth(np.zeros(4)))
    with pytest.raises(ValueError, match="render state 'qpos' has 2 steps"):
        truth = SegmentTruth(np.zeros(3), {"qpos": np.zeros((2, 1))})
        Segment(np.zeros((3, 2)), np.zeros((3, 1)), truth)
    assert seg(2.0).truth.ret == pytest.approx(8.0)


def test_buffer_is_bounded_and_evicts_oldest_first() -> None:
    buf = SegmentBuffer(capacity=5)
    for i in range(12):
        buf.add(seg(float(i), sid=f"s{i}"))
    assert len(buf) == 5 and buf.added == 12
    assert set(buf.ids()) == {f"s{i}" for i in range(7, 12)}
    assert "s6" not in buf and "s7" in buf
    with pytest.raises(KeyError, match="s3 is not in the buffer"):
        buf.get("s3")
    # Storage is preallocated: adding more never grows it.
    nbytes = buf._obs.nbytes  # type: ignore[union-attr]
    for i in range(12, 100):
        buf.add(seg(float(i)))
    assert buf._obs.nbytes == nbytes  # type: ignore[union-attr]


def test_buffer_round_trips_segments_and_batches_arrays() -> None:
    buf = SegmentBuffer(capacity=10)
    for i in range(4):
        buf.add(seg(float(i), sid=f"s{i}"))
    got = buf.get("s2")
    assert np.array_equal(got.obs, seg(2.0).obs)
    assert np.array_equal(got.truth.rewards, np.full(4, 2.0))
    assert np.array_equal(got.truth.render_state["qpos"], np.full((4, 3), 2.0))
    obs, acts = buf.arrays(["s3", "s1"])
    assert obs.shape == (2, 4, 2) and acts.shape == (2, 4, 1)
    assert obs[0, 0, 0] == 3.0 and obs[1, 0, 0] == 1.0


def test_buffer_refuses_mismatched_shapes_and_duplicate_ids() -> None:
    buf = SegmentBuffer(capacity=10)
    buf.add(seg(1.0, sid="a"))
    with pytest.raises(ValueError, match="differ from this buffer"):
        buf.add(seg(1.0, k=5))
    with pytest.raises(ValueError, match="already in the buffer"):
        buf.add(seg(2.0, sid="a"))
    assert len(buf) == 1


def test_sampled_pairs_are_of_two_different_segments() -> None:
    buf = SegmentBuffer(capacity=10)
    for i in range(3):
        buf.add(seg(float(i)))
    pairs = buf.sample_pairs(500, np.random.default_rng(0))
    assert all(a != b for a, b in pairs)
    assert len({frozenset(p) for p in pairs}) == 3
    with pytest.raises(ValueError, match="at least 2 segments"):
        SegmentBuffer(capacity=4).sample_pairs(1, np.random.default_rng(0))
