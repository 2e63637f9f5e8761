"""Render ahead, lease when due: for labelers outside the process the query source offers
``reserve`` queries ahead of the label schedule (so their clips are drawn before anyone
asks), but labelers may lease only the queries the schedule owes; never beyond the budget,
before RL too, across a resume, and nothing of it for the in-process oracle."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.labels.oracle import SyntheticOracle
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import Query, QueryQueue
from prefdist.queries.schedule import LabelSchedule
from prefdist.reward.model import RewardNetSpec
from prefdist.runtime.builder import query_reserve
from prefdist.runtime.query_source import RewardRoleConfig
from prefdist.runtime.reward_role import RewardModelRole
from prefdist.runtime.run import RunConfig

# 2 labels up front, the other 8 spread over 1000 steps.
SCHEDULE = LabelSchedule(budget=10, total_steps=1000, initial_fraction=0.2)


def _segments(n: int = 12) -> list[Segment]:
    rng = np.random.default_rng(0)
    return [Segment(rng.normal(size=(5, 3)).astype(np.float32),
                    rng.normal(size=(5, 1)).astype(np.float32),
                    SegmentTruth(rng.normal(size=5).astype(np.float32))) for _ in range(n)]


def _role(path: Path, reserve: int, oracle: SyntheticOracle | None = None) -> RewardModelRole:
    spec = RewardNetSpec(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-2, 2, (1,)), members=3)
    role = RewardModelRole(spec, RewardRoleConfig(reserve=reserve), SCHEDULE, str(path),
                           seed=0, oracle=oracle)
    role.add_segments(_segments())
    return role


def _lease_all(role: RewardModelRole, labeler: str = "alice") -> list[Query]:
    leased = []
    while (lease := role.queue.lease(labeler)) is not None:
        leased.append(lease.query)
    return leased


def _answer(role: RewardModelRole, queries: list[Query], tag: str,
            labeler: str = "alice") -> None:
    for i, query in enumerate(queries):
        role.queue.submit(query.id, Choice.LEFT, labeler, f"{tag}{i}", "human")


def test_the_run_keeps_a_reserve_only_for_labels_from_outside_the_process() -> None:
    assert query_reserve(RunConfig(feedback="human")) == RunConfig().render_depth > 0
    assert query_reserve(RunConfig(feedback="human", render_depth=7)) == 7
    assert query_reserve(RunConfig(feedback="oracle")) == 0
    assert query_reserve(RunConfig(feedback="human", await_labels=True)) == 0
    with pytest.raises(ValueError, match="reserve"):
        RewardRoleConfig(reserve=-1)
    with LabelStore(":memory:") as store:
        queue = QueryQueue(store)
        try:
            with pytest.raises(ValueError, match="lease limit"):
                queue.set_lease_limit(-1)
        finally:
            queue.close()


def test_queries_offered_ahead_are_leased_only_when_due(tmp_path: Path) -> None:
    role = _role(tmp_path / "l.sqlite", reserve=4)
    try:
        # Pretraining: the 2 initial queries are due, 4 more are offered ahead of them.
        assert role.request_labels(0) == 6 and role.request_labels(0) == 0
        counts = role.queue.counts("alice")
        assert (counts.pending, counts.ahead, counts.available) == (2, 4, 2)
        assert role.status()["queries_pending"] == 6 and role.status()["queries_ahead"] == 4
        first = _lease_all(role)
        assert len(first) == 2 and role.queue.lease("bob") is None
        assert [q.id for q in first] == [q.id for q in role.queue.pending_queries()[:2]]
        _answer(role, first, "a")
        # However fast the labelers: nothing more until the schedule owes it.
        assert role.request_labels(0) == 0 and role.queue.lease("alice") is None
        counts = role.queue.counts("alice")
        assert (counts.pending, counts.ahead, counts.available) == (0, 4, 0)
        leased, steps = 2, 0
        while steps < 1000:
            steps += 50
            role.request_labels(steps)
            due = SCHEDULE.due(steps)
            assert role.queue.offered == min(due + 4, SCHEDULE.budget)  # never beyond it
            now = _lease_all(role)
            leased += len(now)
            assert leased == due  # the total leased never exceeds what is due
            _answer(role, now, f"b{steps}-")
        assert role.queue.offered == SCHEDULE.budget and role.queue.counts().ahead == 0
        assert role.request_labels(2000) == 0 and role.queue.pending() == 0
    finally:
        role.close()


def test_a_label_for_a_query_ahead_holds_back_an_older_one(tmp_path: Path) -> None:
    """Labels are taken for any offered query (a lease granted before a restart): the
    queries answered or leasable never number more than the limit."""
    role = _role(tmp_path / "l.sqlite", reserve=4)
    try:
        role.request_labels(0)
        newest = role.queue.pending_queries()[-1]
        _answer(role, [newest], "x")
        counts = role.queue.counts()
        assert (counts.pending, counts.ahead) == (1, 4) and len(_lease_all(role)) == 1
    finally:
        role.close()


def test_the_queries_ahead_are_rendered(tmp_path: Path) -> None:
    """The renderer draws ``depth`` queries ahead of what labelers may lease, so the ones
    offered ahead of the schedule are drawn before the schedule releases them."""
    from prefdist.render.clip_store import ClipStore
    from prefdist.render.renderer import ClipRenderer
    from tests.test_render import TINY, _frames_segment

    with LabelStore(tmp_path / "l.sqlite") as labels:
        queue = QueryQueue(labels)
        clips = ClipStore(tmp_path / "clips")
        try:
            segments = [_frames_segment(i) for i in range(6)]
            queue.set_lease_limit(1)
            queries = queue.offer_many([(segments[2 * i], segments[2 * i + 1])
                                        for i in range(3)])
            renderer = ClipRenderer(labels, clips, None, queue, depth=2, settings=TINY)
            while renderer.render_pending():
                pass
            assert renderer.status().queries_ready == 3  # the two ahead too
            assert queue.counts(ready_only=True).available == 1
            queue.set_lease_limit(3)
            assert queue.counts(ready_only=True).available == 3
            assert [queue.lease("a", ready_only=True).query.id  # type: ignore[union-attr]
                    for _ in range(3)] == [q.id for q in queries]
            renderer.close()
        finally:
            queue.close()
            clips.close()


def test_the_in_process_oracle_gets_the_schedule_exactly(tmp_path: Path) -> None:
    role = _role(tmp_path / "l.sqlite", reserve=0, oracle=SyntheticOracle(seed=0))
    try:
        offered = []
        for steps in (0, 0, 100, 100, 500, 999, 1000):
            role.ingest([], steps)  # offers, and the oracle answers at once
            offered.append(role.queue.offered)
            assert role.queue.pending() == 0 and role.queue.counts().ahead == 0
        assert offered == [SCHEDULE.due(s) for s in (0, 0, 100, 100, 500, 999, 1000)]
    finally:
        role.close()


def test_a_resume_holds_the_restored_queries_beyond_the_schedule(tmp_path: Path) -> None:
    """The lease limit comes from the schedule at the checkpoint's env steps: restored
    queries beyond it stay held (also the ones offered after the checkpoint), and the
    queries offered then are counted as offered."""
    before = _role(tmp_path / "l.sqlite", reserve=4)
    before.request_labels(0)
    _answer(before, _lease_all(before), "a")
    assert before.request_labels(150) == 1  # due(150) = 3: 7 offered
    state = before.state_dict()
    assert (state["env_steps"], state["offered"]) == (150, 7)
    assert before.request_labels(300) == 1  # after the checkpoint: due(300) = 4, 8 offered
    before.close()  # the process stops here, holding no lease

    after = _role(tmp_path / "l.sqlite", reserve=4)
    try:
        assert after.queue.lease("alice") is None  # nothing until the resume sets the limit
        assert after.load_state_dict(state) == 0
        assert after.queue.offered == 8 and after.queue.pending() == 6
        counts = after.queue.counts("alice")
        assert (counts.pending, counts.ahead) == (1, 5)  # due(150) - 2 answered
        # Nobody held a lease at the stop, so none is withheld: the one query due can be
        # leased at once (after a crash it would wait a lease period), none ahead of it.
        assert (counts.held, counts.available) == (0, 1)
        oldest = after.queue.pending_queries()[0]
        assert after.queue.lease("alice").query == oldest and after.queue.lease("bob") is None
        _answer(after, [oldest], "b")
        assert after.request_labels(300) == 0 and after.queue.counts().pending == 1
        assert after.request_labels(1000) == 2 and after.queue.counts().ahead == 0
    finally:
        after.close()


def test_a_run_resumed_in_pretraining_waits_for_the_initial_queries_alone(
        tmp_path: Path) -> None:
    before = _role(tmp_path / "l.sqlite", reserve=4)
    assert before.request_labels(0) == 6
    state = before.state_dict()
    before.close()

    after = _role(tmp_path / "l.sqlite", reserve=4)
    try:
        after.load_state_dict(state)
        status = after.status()
        assert (status["queries_pending"], status["queries_ahead"]) == (6, 4)
        _answer(after, after.queue.pending_queries()[:2], "a")  # pre-crash leases
        status = after.status()
        assert status["queries_pending"] == status["queries_ahead"] == 4  # no wait left
        assert after.request_labels(0) == 0
    finally:
        after.close()
