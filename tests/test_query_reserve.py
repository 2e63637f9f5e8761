"""The query source's reserve: queries offered ahead of the label schedule for labelers
outside the process (so their clips are drawn before anyone asks), never for the in-process
oracle, never beyond the budget, and counted right across a resume."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.labels.oracle import SyntheticOracle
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


def _answer(role: RewardModelRole, n: int, tag: str) -> None:
    for i, query in enumerate(role.queue.pending_queries()[:n]):
        role.queue.submit(query.id, Choice.LEFT, "alice", f"{tag}{i}", "human")


def test_the_run_keeps_a_reserve_only_for_labels_from_outside_the_process() -> None:
    assert query_reserve(RunConfig(feedback="human")) == RunConfig().render_depth > 0
    assert query_reserve(RunConfig(feedback="human", render_depth=7)) == 7
    assert query_reserve(RunConfig(feedback="oracle")) == 0
    assert query_reserve(RunConfig(feedback="human", await_labels=True)) == 0
    with pytest.raises(ValueError, match="reserve"):
        RewardRoleConfig(reserve=-1)


def test_external_labelers_are_kept_a_reserve_up_to_the_budget(tmp_path: Path) -> None:
    role = _role(tmp_path / "l.sqlite", reserve=4)
    try:
        assert role.request_labels(0) == 2  # the initial labels alone: RL waits for them
        _answer(role, 2, "a")
        assert role.request_labels(0) == 0  # still pretraining
        assert role.request_labels(1) == 4 and role.request_labels(1) == 0
        _answer(role, 2, "c")
        assert role.request_labels(1) == 2 and role.queue.pending() == 4
        assert SCHEDULE.owed(1, role.queue.offered) == 0  # ahead of the schedule
        # The schedule still decides where it owes more than the reserve.
        assert role.request_labels(999) == SCHEDULE.due(999) - 8 == 1
        answered = 0
        while role.queue.offered < SCHEDULE.budget:
            _answer(role, 3, f"d{answered}")
            answered += 3
            role.request_labels(999)
        assert role.queue.offered == SCHEDULE.budget  # never beyond it
        _answer(role, 4, "e")
        assert role.queue.pending() == 0 and role.request_labels(1000) == 0
        assert role.queue.statistics().offered == SCHEDULE.budget
    finally:
        role.close()


def test_the_in_process_oracle_gets_the_schedule_exactly(tmp_path: Path) -> None:
    role = _role(tmp_path / "l.sqlite", reserve=0, oracle=SyntheticOracle(seed=0))
    try:
        offered = []
        for steps in (0, 0, 100, 100, 500, 999, 1000):
            role.ingest([], steps)  # offers, and the oracle answers at once
            offered.append(role.queue.offered)
            assert role.queue.pending() == 0
        assert offered == [SCHEDULE.due(s) for s in (0, 0, 100, 100, 500, 999, 1000)]
    finally:
        role.close()


def test_a_resumed_run_counts_the_reserve_it_offered(tmp_path: Path) -> None:
    """Queries offered ahead of the schedule before and after the checkpoint are counted as
    offered on resume, and the restored unanswered ones count toward the reserve."""
    before = _role(tmp_path / "l.sqlite", reserve=4)
    before.request_labels(0)
    _answer(before, 2, "a")
    assert before.request_labels(1) == 4
    _answer(before, 1, "b")
    state = before.state_dict()
    assert state["offered"] == 6
    _answer(before, 2, "c")  # after the checkpoint
    assert before.request_labels(1) == 3  # so are these
    before.close()  # the process dies here

    after = _role(tmp_path / "l.sqlite", reserve=4)
    try:
        assert after.load_state_dict(state) == 2
        assert after.queue.offered == 9 and after.queue.pending() == 4
        assert after.request_labels(1) == 0  # the restored queries are the reserve
        _answer(after, 4, "d")
        assert after.request_labels(1) == 1  # the budget's last
        assert after.queue.offered == SCHEDULE.budget
        assert after.request_labels(1000) == 0
    finally:
        after.close()


def test_pretraining_waits_for_the_initial_queries_alone(tmp_path: Path) -> None:
    """RL waits for every query offered before it starts, also in a run resumed with its
    initial queries answered or not: none is offered on top of them until RL runs."""
    before = _role(tmp_path / "l.sqlite", reserve=4)
    assert before.request_labels(0) == 2
    state = before.state_dict()
    before.close()

    after = _role(tmp_path / "l.sqlite", reserve=4)
    try:
        after.load_state_dict(state)
        assert after.queue.offered == 2 and after.request_labels(0) == 0
        _answer(after, 2, "a")  # answered before pretraining's wait begins
        assert after.request_labels(0) == 0
        assert after.request_labels(1) == 4
    finally:
        after.close()
