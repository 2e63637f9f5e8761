"""Fresh queries (beyond the paper): after an r̂ update the queries waiting unleased are
scored again, and those a fresh draw beats are withdrawn and replaced. A withdrawn query is
not leased or offered again (after a restart too), but an answer to it is still stored;
leased queries are never touched, and with the switch off nothing changes."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.queries.schedule import LabelSchedule
from prefdist.reward.model import RewardNetSpec
from prefdist.runtime.config import RunConfig, override
from prefdist.runtime.query_source import QuerySource, RewardRoleConfig
from prefdist.runtime.reward_role import RewardModelRole

# Every label due at once: request_labels offers nothing beyond the 6 queries given.
SCHEDULE = LabelSchedule(budget=6, total_steps=1000, initial_fraction=1.0)


class FakeEnsemble:
    """Three members whose segment returns are (w, -w, 0), w looked up by the segment's
    index (its first observation): a pair's disagreement grows with |w_left - w_right|."""

    members = 3

    def __init__(self, weights: dict[int, float], version: int) -> None:
        self.weights, self.version = weights, version

    def segment_returns(self, obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
        w = np.array([self.weights.get(int(o[0, 0]), 0.0) for o in obs])
        return np.stack([w, -w, np.zeros_like(w)])


def _holding(model: FakeEnsemble) -> Callable[[], AbstractContextManager[Any]]:
    @contextlib.contextmanager
    def hold() -> Iterator[FakeEnsemble]:
        yield model
    return hold


def _segment(i: int) -> Segment:
    return Segment(np.full((4, 3), i, np.float32), np.zeros((4, 1), np.float32),
                   SegmentTruth(np.full(4, float(i), np.float32)), id=f"seg-{i}")


def _source(path: Path, fresh: bool, labels: list[ComparisonRecord]) -> QuerySource:
    source = QuerySource(RewardRoleConfig(fresh_queries=fresh), SCHEDULE, LabelStore(path),
                         seed=0, on_label=labels.append, hold_restored=False)
    source.add_segments([_segment(i) for i in range(40)])
    return source


def _close(source: QuerySource) -> None:
    source.queue.close()
    source.queue.store.close()


def _offer_six(source: QuerySource) -> list[str]:
    """Queries on segments (0,1), (2,3), ... (10,11), as if selected by an older model."""
    queries = source.queue.offer_many([(_segment(2 * i), _segment(2 * i + 1))
                                       for i in range(6)], 0.1)
    source._asked.update(frozenset((q.left_id, q.right_id)) for q in queries)
    return [q.id for q in queries]


def _newer_model() -> FakeEnsemble:
    """Queries 0 to 2 uninformative (their two segments alike), 3 to 5 as informative as a
    pair can be; the other segments' pairs in between."""
    weights = {i: 0.0 for i in range(6)}
    weights.update({i: (100.0 if i % 2 == 0 else -100.0) for i in range(6, 12)})
    weights.update({i: (i - 26) / 14 for i in range(12, 40)})
    return FakeEnsemble(weights, version=2)


def test_a_query_the_new_model_finds_uninformative_is_withdrawn_and_replaced(
        tmp_path: Path) -> None:
    labels: list[ComparisonRecord] = []
    source = _source(tmp_path / "l.sqlite", fresh=True, labels=labels)
    try:
        ids = _offer_six(source)
        state_before = source.state_dict()
        leased = source.queue.lease("alice")
        assert leased is not None and leased.query.id == ids[0]  # uninformative, but leased
        assert source.request_labels(0, _holding(_newer_model())) == 0
        pending = source.queue.pending_queries()
        kept = [q.id for q in pending[:4]]
        new = pending[4:]
        # Queries 1 and 2 replaced; the leased one and the informative ones stay.
        assert kept == [ids[0], *ids[3:]] and len(new) == 2
        assert all(q.disagreement > 0.0 for q in new)
        assert {q.left_id for q in new} | {q.right_id for q in new} <= {
            f"seg-{i}" for i in range(2, 40)}
        assert source.queue.offered == 6 and source.status()["queries_replaced"] == 2
        assert source.queue.withdrawn == source.queue.store.withdrawal_count() == 2
        # The replacements are offered like any query: stored, and leasable.
        assert {q.id for q in new} <= {q.id for q in source.queue.store.queries()}
        got = []
        while (lease := source.queue.lease("bob")) is not None:
            got.append(lease.query.id)
        assert ids[1] not in got and ids[2] not in got and {q.id for q in new} <= set(got)
        # An answer to a withdrawn query is still stored and handed to the fitter.
        record = source.queue.submit(ids[1], Choice.LEFT, "carol", "r1", "human")
        assert record.query_id == ids[1] and labels == [record]
        assert source.queue.store.has_labels_for_query(ids[1])
        # The same r̂ version again: nothing is scored or replaced.
        assert source.request_labels(0, _holding(_newer_model())) == 0
        assert source.queue.withdrawn == 2
        state_after = source.state_dict()
    finally:
        _close(source)

    # A restart offers neither withdrawn query again, but still takes an answer to one.
    for state in (state_after, state_before):  # checkpoints after and before the swap
        again: list[ComparisonRecord] = []
        source = _source(tmp_path / "l.sqlite", fresh=True, labels=again)
        try:
            source.load_asked(state)
            source.resume_queue(state, [])
            pending = {q.id for q in source.queue.pending_queries()}
            assert ids[1] not in pending and ids[2] not in pending and len(pending) == 6
            assert source.queue.offered == 6 and source.queue.withdrawn == 2
            assert source.queue.lease("bob") is not None and source.queue.lease("bob").query \
                .id not in ids[1:3]
            if state is state_after:
                source.queue.submit(ids[2], Choice.RIGHT, "dave", "r2", "human")
                assert [r.query_id for r in again] == [ids[2]]
            for answered in ids[1:3]:
                with pytest.raises(Exception, match="already labeled"):
                    source.queue.submit(answered, Choice.LEFT, "erin", "r3", "human")
        finally:
            _close(source)


def test_with_the_switch_off_waiting_queries_stay(tmp_path: Path) -> None:
    source = _source(tmp_path / "l.sqlite", fresh=False, labels=[])
    try:
        ids = _offer_six(source)
        rng = source.rng.bit_generator.state
        assert source.request_labels(0, _holding(_newer_model())) == 0
        assert [q.id for q in source.queue.pending_queries()] == ids
        assert source.rng.bit_generator.state == rng and "queries_replaced" not in \
            source.status()
        assert source.queue.store.withdrawal_count() == 0
    finally:
        _close(source)


def test_fresh_queries_with_the_real_ensemble_keep_the_schedule(tmp_path: Path) -> None:
    """Through the role (its fitter's lock, the real ensemble): an r̂ update re-scores the
    waiting queries; whatever is replaced, the offer count, the queue's size and the leased
    query stay."""
    spec = RewardNetSpec(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-2, 2, (1,)), members=3)
    schedule = LabelSchedule(budget=10, total_steps=1000, initial_fraction=0.2)
    role = RewardModelRole(spec, RewardRoleConfig(reserve=4, fresh_queries=True), schedule,
                           str(tmp_path / "l.sqlite"), seed=0)
    try:
        rng = np.random.default_rng(0)
        role.add_segments([Segment(rng.normal(size=(5, 3)).astype(np.float32),
                                   rng.normal(size=(5, 1)).astype(np.float32),
                                   SegmentTruth(rng.normal(size=5).astype(np.float32)))
                           for _ in range(30)])
        assert role.request_labels(0) == 6
        leased = role.queue.lease("alice")
        assert leased is not None
        with role.fitting.holding_model() as model:
            model.new_version()  # as a fit round does
        role.request_labels(0)
        status = role.status()
        assert status["queries_offered"] == 6 and status["queries_pending"] == 6
        assert leased.query.id in {q.id for q in role.queue.pending_queries()}
        assert status["queries_replaced"] == role.store.withdrawal_count()
    finally:
        role.close()


def test_the_switch_is_a_run_setting_checked_against_selection() -> None:
    assert override(RunConfig(), ["fresh_queries=true"]).fresh_queries is True
    assert RunConfig().fresh_queries is False
    with pytest.raises(ValueError, match="fresh_queries ranks"):
        RunConfig(fresh_queries=True, selection="random")
    with pytest.raises(ValueError, match="fresh_queries ranks"):
        RunConfig(fresh_queries=True, ablation="no-ensemble")
    with pytest.raises(ValueError, match="true-reward"):
        RunConfig(fresh_queries=True, feedback="true-reward")
    with pytest.raises(ValueError, match="takes a bool"):
        override(RunConfig(), ["fresh_queries=maybe"])


def test_a_query_leased_meanwhile_is_not_withdrawn(tmp_path: Path) -> None:
    with LabelStore(tmp_path / "l.sqlite") as store:
        queue = QueryQueue(store)
        try:
            a, b = queue.offer_many([(_segment(0), _segment(1)), (_segment(2), _segment(3))])
            assert queue.replaceable() == [a, b]
            lease = queue.lease("alice")  # between the scoring and the swap
            assert lease is not None and lease.query == a
            withdrawn, offered = queue.replace(
                [a.id, b.id], [(_segment(4), _segment(5)), (_segment(6), _segment(7))],
                [0.2, 0.1])
            assert withdrawn == [b] and [q.left_id for q in offered] == ["seg-4"]
            assert queue.offered == 2 and [q.id for q in queue.pending_queries()] == [
                a.id, offered[0].id]
            assert [o.query.id for o in store.open_queries(1) if o.withdrawn] == [b.id]
            with pytest.raises(KeyError, match="not stored"):
                store.write(withdrawals=["nope"])
        finally:
            queue.close()


def test_the_oracle_lag_lets_queries_wait_for_env_steps(tmp_path: Path) -> None:
    """What fresh queries need to act on with the synthetic oracle: its answers lag the
    offers by env steps (the initial queries, which RL waits for, are answered at once)."""
    from prefdist.labels.oracle import SyntheticOracle
    from prefdist.runtime.reward_role import OracleLabeler

    with LabelStore(tmp_path / "l.sqlite") as store:
        queue = QueryQueue(store)
        try:
            oracle = OracleLabeler(queue, SyntheticOracle(seed=0), store, lag=100)
            pairs = [(_segment(2 * i), _segment(2 * i + 1)) for i in range(5)]
            queue.offer_many(pairs[:2])
            assert oracle.drain(0) == 2  # before RL: at once
            queue.offer_many(pairs[2:4])
            assert oracle.drain(10) == 0 and oracle.drain(60) == 0
            queue.offer_many(pairs[4:])
            assert oracle.drain(109) == 0
            assert oracle.drain(110) == 2  # waited 100 steps; the one seen at 109 has not
            assert queue.pending() == 1 and queue.leases_by_labeler() == {}
            assert oracle.drain(208) == 0
            assert oracle.drain(209) == 1 and queue.pending() == 0
            # A replacement takes the withdrawn query's turn: no later than it would have.
            (waiting,) = queue.offer_many([(_segment(20), _segment(21))])
            assert oracle.drain(300) == 0
            withdrawn, (new,) = queue.replace([waiting.id], [(_segment(22), _segment(23))],
                                              [0.5])
            assert withdrawn == [waiting] and oracle.drain(399) == 0
            assert oracle.drain(400) == 1 and store.comparisons()[-1].left_id == new.left_id
            assert OracleLabeler(queue, SyntheticOracle(seed=0), store).drain(5) == 0
        finally:
            queue.close()
    assert override(RunConfig(), ["oracle_lag=5000"]).oracle_lag == 5000
    with pytest.raises(ValueError, match="needs --feedback oracle"):
        RunConfig(oracle_lag=10, feedback="human")
    with pytest.raises(ValueError, match="oracle_lag must be >= 0"):
        RunConfig(oracle_lag=-1)
