"""The query queue: leases, overlap, group commit, idempotency and refusals."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import pytest
from fakes import fake_segment

from prefdist.core.types import Choice
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import (
    LEASES_AT_CLOSE,
    AlreadyLabeled,
    LeasedToOther,
    Query,
    QueryNotFound,
    QueryQueue,
    QueueCounts,
)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def store(tmp_path: Path):
    with LabelStore(tmp_path / "l.sqlite") as s:
        yield s


def make_queue(store: LabelStore, **kwargs) -> QueryQueue:
    return QueryQueue(store, **kwargs)


def test_queue_leases_to_one_labeler_and_reoffers_after_expiry(store: LabelStore) -> None:
    clock = Clock()
    got = []
    queue = make_queue(store, lease_seconds=10, on_label=got.append, clock=clock)
    q = queue.offer(fake_segment("a"), fake_segment("b"))
    assert store.has_segment("a") and store.has_segment("b")  # durable before labeling
    lease = queue.lease("alice")
    assert lease is not None and lease.query == q and lease.expires_at == 10
    assert queue.lease("bob") is None  # leased to alice
    assert queue.counts("bob") == QueueCounts(1, 1, 0)
    clock.now = 11
    assert queue.counts("bob").available == 1  # the expired lease is back in the pool
    assert queue.lease("bob").query == q
    with pytest.raises(LeasedToOther):
        queue.submit(q.id, Choice.LEFT, "alice", "r1", "human")
    rec = queue.submit(q.id, Choice.RIGHT, "bob", "r2", "human")
    assert rec.mu == (0.0, 1.0) and queue.pending() == 0 and got == [rec]
    again = queue.submit_async(q.id, Choice.LEFT, "bob", "r2", "human").result()
    assert again.record == rec and again.duplicate
    assert store.comparison_count() == 1 and len(got) == 1
    with pytest.raises(AlreadyLabeled):  # answered, under another request id
        queue.submit(q.id, Choice.LEFT, "carol", "r3", "human")
    with pytest.raises(QueryNotFound, match="never offered"):
        queue.submit("nope", Choice.LEFT, "bob", "r4", "human")
    assert store.comparison_count() == 1
    queue.close()


def test_expired_but_not_reassigned_lease_still_accepts_the_label(store: LabelStore) -> None:
    clock = Clock()
    queue = make_queue(store, lease_seconds=5, clock=clock)
    q = queue.offer(fake_segment("a"), fake_segment("b"))
    queue.lease("alice")
    clock.now = 100
    assert queue.submit(q.id, Choice.TIE, "alice", "r1", "human").mu == (0.5, 0.5)
    queue.close()


def test_an_old_holders_label_is_refused_only_while_another_holds_a_live_lease(
        store: LabelStore) -> None:
    # The documented lease rule (labeling.proto's file comment): not "nobody leased it
    # since", but "nobody else holds a live lease now".
    clock = Clock()
    queue = make_queue(store, lease_seconds=5, clock=clock)
    q = queue.offer(fake_segment("a"), fake_segment("b"))
    queue.lease("alice")
    clock.now = 6  # alice's lease ran out
    assert queue.lease("bob").query == q
    with pytest.raises(LeasedToOther):
        queue.submit(q.id, Choice.LEFT, "alice", "r1", "human")
    assert queue.release(q.id, "bob")  # bob leased it since, and gave it back
    assert queue.submit(q.id, Choice.LEFT, "alice", "r1", "human").labeler == "alice"
    queue.close()


def test_seconds_until_a_lease_ends_bounds_the_wait_only_when_all_pending_are_leased(
        store: LabelStore) -> None:
    clock = Clock()
    queue = make_queue(store, lease_seconds=10, clock=clock)
    assert queue.seconds_until_a_lease_ends() is None  # nothing pending
    q1 = queue.offer(fake_segment("a"), fake_segment("b"))
    assert queue.seconds_until_a_lease_ends() is None  # one is free
    queue.lease("alice")
    clock.now = 3
    q2 = queue.offer(fake_segment("c"), fake_segment("d"))
    queue.lease("bob")
    clock.now = 4
    assert queue.seconds_until_a_lease_ends() == 6  # alice's, at 10
    queue.submit(q1.id, Choice.LEFT, "alice", "r1", "human")
    assert queue.seconds_until_a_lease_ends() == 9  # bob's, at 13
    clock.now = 13
    assert queue.seconds_until_a_lease_ends() is None  # it ran out: q2 is free again
    assert queue.lease("carol").query == q2
    queue.close()


def test_statistics_count_incomparable_answers_and_keep_them_after_a_restart(
        tmp_path: Path) -> None:
    with LabelStore(tmp_path / "l.sqlite") as store:
        queue = make_queue(store)
        for i, choice in enumerate([Choice.LEFT, Choice.INCOMPARABLE, Choice.INCOMPARABLE]):
            q = queue.offer(fake_segment(f"a{i}"), fake_segment(f"b{i}"))
            queue.submit(q.id, choice, "alice", f"r{i}", "human")
        stats = queue.statistics()
        assert (stats.labeled, stats.incomparable) == (3, 2)
        queue.close()
        again = make_queue(store)
        assert (again.statistics().labeled, again.statistics().incomparable) == (3, 2)
        again.close()


def test_a_labeler_holds_several_leases_and_release_returns_one(store: LabelStore) -> None:
    queue = make_queue(store)
    q1 = queue.offer(fake_segment("a"), fake_segment("b"))
    q2 = queue.offer(fake_segment("c"), fake_segment("d"))
    assert queue.lease("alice").query == q1
    assert queue.lease("alice").query == q2
    assert queue.lease("alice") is None
    with pytest.raises(LeasedToOther):
        queue.release(q1.id, "bob")
    assert queue.release(q1.id, "alice") and not queue.release(q1.id, "alice")
    assert queue.lease("bob").query == q1  # released queries go to the front
    with pytest.raises(QueryNotFound):
        queue.release("nope", "alice")
    queue.close()


def test_ready_only_leases_skip_queries_without_clips(store: LabelStore) -> None:
    queue = make_queue(store)
    q1 = queue.offer(fake_segment("a"), fake_segment("b"))
    q2 = queue.offer(fake_segment("c"), fake_segment("d"))
    queue.mark_ready(q2.id)
    assert queue.counts("x", ready_only=True).available == 1
    assert queue.lease("human", ready_only=True).query == q2
    assert queue.lease("human", ready_only=True) is None
    assert queue.lease("oracle").query == q1
    queue.close()


def test_a_query_made_unready_is_withheld_from_clip_labelers_until_ready_again(
        store: LabelStore) -> None:
    queue = make_queue(store)
    q = queue.offer(fake_segment("a"), fake_segment("b"))
    queue.mark_ready(q.id)
    assert queue.mark_unready(q.id) and not queue.mark_unready(q.id)
    assert queue.lease("human", ready_only=True) is None
    queue.mark_ready(q.id)
    assert queue.lease("human", ready_only=True).query == q
    queue.close()


def test_overlapping_labels_come_from_different_labelers(store: LabelStore) -> None:
    queue = make_queue(store, labels_per_query=2)
    q = queue.offer(fake_segment("a"), fake_segment("b"))
    assert queue.lease("alice").query == q
    assert queue.lease("bob") is None  # one labeler at a time
    queue.submit(q.id, Choice.LEFT, "alice", "r1", "human")
    assert queue.lease("alice") is None  # alice answered it already
    with pytest.raises(AlreadyLabeled):
        queue.submit(q.id, Choice.RIGHT, "alice", "r2", "human")
    assert queue.lease("bob").query == q
    queue.submit(q.id, Choice.LEFT, "bob", "r3", "human")
    assert queue.pending() == 0
    with pytest.raises(AlreadyLabeled):
        queue.submit(q.id, Choice.LEFT, "carol", "r4", "human")
    stats = queue.statistics()
    assert stats.labeled == 2 and stats.agreement == 1.0
    assert stats.by_labeler == {"alice": 1, "bob": 1}
    queue.close()


def test_concurrent_submissions_are_group_committed_exactly_once(store: LabelStore) -> None:
    got = []
    queue = make_queue(store, on_label=got.append)
    queries = [queue.offer(fake_segment(f"l{i}"), fake_segment(f"r{i}")) for i in range(200)]
    barrier = threading.Barrier(8)
    results: dict[str, list] = {}

    def client(k: int) -> None:
        barrier.wait()
        mine = queries[k::8]
        # Every label twice, under the same request id: the second must change nothing.
        futures = [queue.submit_async(q.id, Choice.LEFT, f"c{k}", f"req-{q.id}", "human")
                   for q in mine for _ in range(2)]
        results[str(k)] = [f.result() for f in futures]

    threads = [threading.Thread(target=client, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert store.comparison_count() == 200 and len(got) == 200 and queue.pending() == 0
    flat = [r for rs in results.values() for r in rs]
    assert sum(not r.duplicate for r in flat) == 200
    for first, second in zip(flat[::2], flat[1::2], strict=True):
        assert first.record == second.record
    assert queue.statistics().labeled == 200
    queue.close()


def test_a_retry_after_restart_returns_the_original(tmp_path: Path) -> None:
    path = tmp_path / "l.sqlite"
    with LabelStore(path) as store:
        queue = make_queue(store)
        q = queue.offer(fake_segment("a"), fake_segment("b"))
        original = queue.submit(q.id, Choice.RIGHT, "alice", "req", "human")
        queue.close()
    with LabelStore(path) as store:
        queue = make_queue(store)  # a new process knows nothing of q
        again = queue.submit_async(q.id, Choice.LEFT, "alice", "req", "human").result()
        assert again.duplicate and again.record == original
        assert store.comparison_count() == 1
        assert queue.statistics().by_labeler == {"alice": 1}
        queue.close()


def test_malformed_submissions_raise_at_once(store: LabelStore) -> None:
    queue = make_queue(store)
    q = queue.offer(fake_segment("a"), fake_segment("b"))
    with pytest.raises(ValueError, match="choice"):
        queue.submit_async(q.id, 0, "alice", "r", "human")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="request_id"):
        queue.submit_async(q.id, Choice.LEFT, "alice", "", "human")
    assert queue.pending() == 1 and store.comparison_count() == 0
    queue.close()
    with pytest.raises(RuntimeError, match="closed"):
        queue.submit_async(q.id, Choice.LEFT, "alice", "r", "human")


def test_statistics_rate_and_empty_agreement(store: LabelStore) -> None:
    queue = make_queue(store)
    for i in range(5):
        q = queue.offer(fake_segment(f"a{i}"), fake_segment(f"b{i}"))
        queue.submit(q.id, Choice.TIE, "alice", f"r{i}", "human")
    stats = queue.statistics()
    assert stats.labeled == 5 and stats.offered == 5 and stats.labels_per_second > 0
    assert math.isnan(stats.agreement)
    queue.close()


# -- durable offers: a restart offers again what is unanswered, under the same ids -------------
def test_an_offer_is_durable_before_it_can_be_leased(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "l.sqlite"
    with LabelStore(path) as store:
        queue = make_queue(store)
        transactions = []
        real = LabelStore._transaction
        monkeypatch.setattr(LabelStore, "_transaction",
                            lambda self: transactions.append(1) or real(self))
        queries = queue.offer_many([(fake_segment(f"l{i}"), fake_segment(f"r{i}"))
                                    for i in range(5)], [0.1 * i for i in range(5)])
        assert len(transactions) == 1  # segments and queries: one transaction, one fsync
        monkeypatch.undo()
        # Another connection (another process) sees them before anyone leased one.
        with LabelStore(path) as other:
            assert [(q.id, q.left_id, q.right_id, q.disagreement) for q in other.queries()] == [
                (q.id, q.left_id, q.right_id, q.disagreement) for q in queries]
            assert other.segment_count() == 10
        assert queue.lease("alice").query == queries[0]
        queue.close()


def test_a_restart_takes_the_answer_to_a_query_leased_before_it_exactly_once(
        tmp_path: Path) -> None:
    path = tmp_path / "l.sqlite"
    with LabelStore(path) as store:
        before = make_queue(store, lease_seconds=10)
        q1 = before.offer(fake_segment("a"), fake_segment("b"), 0.5)
        q2 = before.offer(fake_segment("c"), fake_segment("d"))
        q3 = before.offer(fake_segment("e"), fake_segment("f"))
        assert before.lease("alice").query == q1 and before.lease("bob").query == q2
        before.submit(q3.id, Choice.LEFT, "carol", "r3", "human")
        # The process dies with both leases held (nothing is closed or released).

    clock = Clock()
    got = []
    with LabelStore(path) as store:
        after = make_queue(store, lease_seconds=10, clock=clock, on_label=got.append,
                           hold_restored_seconds=10)
        assert after.restored == [q1, q2] == after.pending_queries()  # same ids, q3 answered
        # Withheld from new leases while the old holders may still be answering...
        assert after.lease("dave") is None
        assert after.counts("dave") == QueueCounts(2, 0, 0, held=2)
        assert after.seconds_until_a_lease_ends() == 10
        # ...whose answers are taken at once (their leases are void, not needed).
        record = after.submit(q1.id, Choice.RIGHT, "alice", "r1", "human")
        assert (record.query_id, record.left_id, record.right_id) == (q1.id, "a", "b")
        again = after.submit_async(q1.id, Choice.LEFT, "alice", "r1", "human").result()
        assert again.duplicate and again.record == record
        with pytest.raises(AlreadyLabeled):
            after.submit(q1.id, Choice.LEFT, "erin", "r1b", "human")
        assert got == [record] and store.comparison_count() == 2
        clock.now = 10  # a lease period later, bob's query is offered again, as before
        assert after.lease("dave").query == q2 and after.counts("x").held == 0
        after.close()


def test_after_a_clean_stop_only_the_queries_under_a_live_lease_are_held(
        tmp_path: Path) -> None:
    """A queue that closes records its live leases: the next one holds back only those,
    for what was left of them, and leases the rest at once."""
    path = tmp_path / "l.sqlite"
    clock = Clock()
    with LabelStore(path) as store:
        before = make_queue(store, lease_seconds=10, clock=clock)
        q1 = before.offer(fake_segment("a"), fake_segment("b"))
        q2 = before.offer(fake_segment("c"), fake_segment("d"))
        q3 = before.offer(fake_segment("e"), fake_segment("f"))
        assert before.lease("alice").query == q1 and before.lease("bob").query == q2
        clock.now = 6  # alice's lease has 4 s left; bob's lease was given back
        before.release(q2.id, "bob")
        before.close()
    clock.now = 100  # another process: its own clock
    with LabelStore(path) as store:
        after = make_queue(store, lease_seconds=10, clock=clock, hold_restored_seconds=10)
        assert after.restored == [q1, q2, q3]
        assert after.counts("dave") == QueueCounts(3, 0, 2, held=1)
        assert after.lease("dave").query == q2 and after.lease("dave").query == q3
        assert after.lease("dave") is None  # alice may still be answering q1
        assert 3 < after.seconds_until_a_lease_ends() <= 4  # ... for 4 s more
        after.submit(q1.id, Choice.LEFT, "alice", "r1", "human")  # ... and it is taken
        after.close()


def test_a_crash_after_a_clean_start_holds_every_restored_query(tmp_path: Path) -> None:
    """The record is taken as it is read, so a process that then dies is not mistaken
    for one that closed; a store changed since the record was written holds every query."""
    path = tmp_path / "l.sqlite"
    with LabelStore(path) as store:
        first = make_queue(store, lease_seconds=10)
        q1 = first.offer(fake_segment("a"), fake_segment("b"))
        first.close()
    with LabelStore(path) as store:
        second = make_queue(store, lease_seconds=10, hold_restored_seconds=10)
        assert second.lease("alice").query == q1  # nothing was leased at the close
        assert store.get_meta(LEASES_AT_CLOSE) is None  # taken: a crash leaves no record
        # (the process dies here: its queue is never closed)
    with LabelStore(path) as store:
        third = make_queue(store, lease_seconds=10, hold_restored_seconds=10)
        assert third.counts("bob").held == 1 and third.lease("bob") is None
        third.close()
    with LabelStore(path) as store:
        store.put_segments([fake_segment("g"), fake_segment("h")])
        store.add_comparison(left_id="g", right_id="h", choice=Choice.LEFT, labeler="x",
                             source="human", request_id="other-program")  # another program
        fourth = make_queue(store, lease_seconds=10, hold_restored_seconds=10)
        assert fourth.counts("bob").held == 1  # the record no longer describes the store
        fourth.close()
    second.close()


def test_a_restored_query_still_held_at_a_second_stop_stays_held(tmp_path: Path) -> None:
    """Crash, restart, a clean stop within the hold, restart: the old holder's time left is
    carried over the second restart instead of being lost or starting again."""
    path = tmp_path / "l.sqlite"
    with LabelStore(path) as store:
        before = make_queue(store, lease_seconds=10)
        q1 = before.offer(fake_segment("a"), fake_segment("b"))
        assert before.lease("alice").query == q1
        # dies: no record
    clock = Clock()
    with LabelStore(path) as store:
        middle = make_queue(store, lease_seconds=10, clock=clock, hold_restored_seconds=10)
        assert middle.counts("bob").held == 1
        clock.now = 7
        middle.close()
    with LabelStore(path) as store:
        after = make_queue(store, lease_seconds=10, clock=clock, hold_restored_seconds=10)
        assert after.counts("bob").held == 1 and 2 < after.seconds_until_a_lease_ends() <= 3
        clock.now = 10
        assert after.lease("bob").query == q1
        after.close()
    before.close()


def test_an_unreadable_close_record_holds_every_restored_query(tmp_path: Path) -> None:
    path = tmp_path / "l.sqlite"
    with LabelStore(path) as store:
        first = make_queue(store, lease_seconds=10)
        first.offer(fake_segment("a"), fake_segment("b"))
        first.close()
        store.set_meta(LEASES_AT_CLOSE, '{"held": [1, 2]')
        second = make_queue(store, lease_seconds=10, hold_restored_seconds=10)
        assert second.counts("bob").held == 1
        second.close()


def test_a_restart_keeps_the_labels_a_query_has(tmp_path: Path) -> None:
    path = tmp_path / "l.sqlite"
    with LabelStore(path) as store:
        before = make_queue(store, labels_per_query=2)
        q = before.offer(fake_segment("a"), fake_segment("b"))
        before.submit(q.id, Choice.LEFT, "alice", "r1", "human")
    with LabelStore(path) as store:
        after = make_queue(store, labels_per_query=2)
        assert after.pending_queries() == [q]
        assert after.lease("alice") is None  # alice answered it before the restart
        with pytest.raises(AlreadyLabeled):
            after.submit(q.id, Choice.RIGHT, "alice", "r2", "human")
        after.submit(q.id, Choice.LEFT, "bob", "r3", "human")
        assert after.pending() == 0 and after.statistics().agreement == 1.0
        after.close()
    with LabelStore(path) as store:
        assert make_queue(store, labels_per_query=2).restored == []


def test_queries_restored_from_an_old_checkpoint_are_stored_and_go_first(
        store: LabelStore) -> None:
    queue = make_queue(store)
    new = queue.offer(fake_segment("c"), fake_segment("d"))
    store.put_segments([fake_segment("a"), fake_segment("b")])
    old = Query("old", "a", "b", 1.0, float("nan"), 3.0, 3.0, 3)  # stored by no queue
    queue.restore([old, new])
    assert [q.id for q in queue.pending_queries()] == ["old", new.id] and queue.offered == 1
    assert [q.id for q in store.queries()] == [new.id, "old"]
    assert queue.offer_position() == (1, 2, 0)
    queue.submit("old", Choice.TIE, "alice", "r", "human")
    assert store.comparisons()[0].query_id == "old"
    with pytest.raises(KeyError, match="segment 'x'"):
        queue.restore([Query("bad", "x", "a", 1.0, 0.0)])
    queue.close()


def test_offers_share_the_labels_group_commit_and_a_bad_one_fails_alone(
        store: LabelStore, monkeypatch: pytest.MonkeyPatch) -> None:
    queue = make_queue(store)
    q1, q2 = queue.offer_many([(fake_segment("a"), fake_segment("b")),
                               (fake_segment("c"), fake_segment("d"))])
    writes = []
    real = store.write
    monkeypatch.setattr(store, "write", lambda **kw: writes.append(kw) or real(**kw))
    with store._lock:  # the writer thread blocks on its first label, the rest queue up
        first = queue.submit_async(q1.id, Choice.LEFT, "alice", "r1", "human")
        while queue._inbox.qsize():  # taken, alone
            time.sleep(0.001)
        second = queue.submit_async(q2.id, Choice.LEFT, "alice", "r2", "human")
        good = threading.Thread(target=lambda: queue.offer(fake_segment("e"),
                                                           fake_segment("f")))
        bad: list[BaseException] = []

        def offer_unstored() -> None:
            try:  # segments said to be stored, and they are not
                queue.offer_many([(fake_segment("x"), fake_segment("y"))],
                                 segments_stored=True)
            except KeyError as e:
                bad.append(e)

        threads = [good, threading.Thread(target=offer_unstored)]
        for t in threads:
            t.start()
        while queue._inbox.qsize() < 3:
            time.sleep(0.001)
    for t in threads:
        t.join()
    assert first.result().record.query_id == q1.id
    assert second.result().record.query_id == q2.id and not second.result().duplicate
    assert len(bad) == 1 and "segment 'x'" in str(bad[0])
    # One transaction for the second label and both offers; it failed on the bad offer,
    # then the good offer and the label were written on their own.
    shared = [w for w in writes if w.get("comparisons") and w.get("queries")]
    assert len(shared) == 1 and len(shared[0]["queries"]) == 2
    assert store.comparison_count() == 2 and queue.pending() == 1
    assert [q.left_id for q in store.queries()] == ["a", "c", "e"]
    queue.close()
    with pytest.raises(RuntimeError, match="closed"):
        queue.offer(fake_segment("g"), fake_segment("h"))
