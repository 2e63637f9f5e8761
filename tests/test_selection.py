"""Query selection: the most disagreed-upon pairs out of 10x candidates, batched."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.types import Segment, SegmentTruth
from prefdist.queries.segments import SegmentBuffer
from prefdist.queries.selection import disagreement, select_queries
from prefdist.reward.model import RewardModel, RewardNetSpec

OBS = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
ACT = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


class ScriptedModel:
    """Members whose summed reward for a segment is a known function of its first feature."""

    def __init__(self, member_scales: list[float]) -> None:
        self.scales = np.asarray(member_scales)
        self.members = len(member_scales)
        self.calls = 0

    def segment_returns(self, obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
        self.calls += 1
        return self.scales[:, None] * obs[:, :, 0].sum(axis=1)[None, :]


def buffer_of(values: list[float], k: int = 3) -> SegmentBuffer:
    buf = SegmentBuffer(capacity=100)
    for i, v in enumerate(values):
        obs = np.full((k, 2), v, np.float32)
        buf.add(Segment(obs, np.zeros((k, 1), np.float32), SegmentTruth(np.zeros(k)), id=f"s{i}"))
    return buf


def test_disagreement_is_the_variance_of_member_probabilities() -> None:
    model = ScriptedModel([1.0, -1.0])
    left = np.full((1, 3, 2), 1.0 / 3, np.float32)  # summed feature 1
    right = np.zeros((1, 3, 2), np.float32)
    var = disagreement(model, left, np.zeros((1, 3, 1)), right, np.zeros((1, 3, 1)))  # type: ignore[arg-type]
    p = 1 / (1 + np.exp(-1.0))
    assert var[0] == pytest.approx(np.var([p, 1 - p]))


def test_selection_returns_the_max_variance_pairs() -> None:
    # Members agree on segments near 0 and disagree more the larger |feature| differences get,
    # so the pairs that differ most in the feature are the most disputed.
    values = [0.0, 0.01, 0.02, 0.03, 5.0, -5.0]
    model = ScriptedModel([1.0, 0.0, -1.0])
    buf = buffer_of(values)
    rng = np.random.default_rng(0)
    chosen = select_queries(model, buf, n=1, rng=rng, oversample=200)  # type: ignore[arg-type]
    assert {chosen[0].left_id, chosen[0].right_id} == {"s4", "s5"}
    # Exhaustively: the chosen pair has the highest disagreement of all candidate pairs.
    all_pairs = select_queries(model, buf, n=15, rng=rng, oversample=100)  # type: ignore[arg-type]
    scores = [p.disagreement for p in all_pairs]
    assert scores == sorted(scores, reverse=True)
    assert chosen[0].disagreement == pytest.approx(scores[0])
    assert model.calls == 2  # one batched forward per selection, not one per pair


def test_candidates_are_oversampled_and_asked_pairs_excluded() -> None:
    buf = buffer_of([float(i) for i in range(30)])
    model = ScriptedModel([1.0, 0.5, -0.2])
    first = select_queries(model, buf, n=5, rng=np.random.default_rng(1))  # type: ignore[arg-type]
    assert len(first) == 5
    asked = {frozenset((p.left_id, p.right_id)) for p in first}
    again = select_queries(model, buf, n=5, rng=np.random.default_rng(1), exclude=asked)  # type: ignore[arg-type]
    assert asked.isdisjoint({frozenset((p.left_id, p.right_id)) for p in again})
    assert all(p.left_id != p.right_id for p in first + again)


def test_random_queries_and_single_member_skip_the_ensemble() -> None:
    buf = buffer_of([float(i) for i in range(10)])
    model = ScriptedModel([1.0, -1.0])
    pairs = select_queries(model, buf, 4, np.random.default_rng(0), method="random")  # type: ignore[arg-type]
    assert len(pairs) == 4 and model.calls == 0 and all(np.isnan(p.disagreement) for p in pairs)
    single = ScriptedModel([1.0])
    assert len(select_queries(single, buf, 4, np.random.default_rng(0))) == 4  # type: ignore[arg-type]
    assert single.calls == 0
    with pytest.raises(ValueError, match="method"):
        select_queries(model, buf, 1, np.random.default_rng(0), method="uncertainty")  # type: ignore[arg-type]


def test_selection_with_a_real_ensemble_is_batched_and_fast() -> None:
    import time

    model = RewardModel(RewardNetSpec(OBS, ACT, members=3), seed=0)
    buf = SegmentBuffer(capacity=2000)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        buf.add(Segment(rng.normal(size=(50, 2)).astype(np.float32),
                        rng.uniform(-1, 1, (50, 1)).astype(np.float32), SegmentTruth(np.zeros(50))))
    start = time.perf_counter()
    pairs = select_queries(model, buf, n=50, rng=rng)
    elapsed = time.perf_counter() - start
    assert len(pairs) == 50
    # 500 candidates x 2 segments x 50 steps go through the nets at once; a per-pair loop
    # would take seconds. Generous bound for a loaded 2-core machine.
    assert elapsed < 2.0
