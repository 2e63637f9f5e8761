"""The query queue: selected pairs wait here until labelers lease and answer them.

This is the whole label-source contract, kept apart from any transport: the in-process oracle
calls it directly, and the gRPC LabelingService wraps the same object, so both follow the
same rules:

- A query is leased to one labeler at a time. A lease only reserves the query: while it is
  live, labels from other labelers are refused (:class:`LeasedToOther`). It ends when it runs
  out, is released or its holder's label is stored, and the query goes back to the pool.
  Without a live lease held by someone else anyone's label is taken, so the label of a
  labeler whose lease ran out is still taken unless another labeler holds a live lease at
  that moment (others may have leased and released it meanwhile). A lease is not required.
- A query collects ``labels_per_query`` labels from different labelers (1 unless a run asks
  for overlapping labels, for agreement statistics); a further label is refused.
- A label is committed durably before its submission completes. Submissions are group
  committed: one writer thread takes every submission waiting and stores them in one SQLite
  transaction (one fsync), so many concurrent labelers cost one disk flush, not one each.
- A submission is idempotent by request id: a request id already stored gets the stored
  label back, marked duplicate, and nothing changes — whatever the rest of the request says,
  and also after a restart, since the check is the store's.

- A query is durable from the moment it is offered: it is written to the label store with
  its segments (many offers in one transaction) before it can be leased, so an answer can
  always be trained on. A queue opened over a store offers again, under their ids, every
  stored query that still lacks labels (with the labels it has), so an answer to any query
  ever offered is accepted after a crash and restart. Leases do not survive a restart; so
  that a labeler who held one can still answer, restored queries may be withheld from new
  leases for a while (``hold_restored_seconds``, normally one lease period). A queue that
  is closed records in the store the queries under a live lease at that moment (and those
  still withheld), each with the time left to it; the next queue over the store withholds
  only those, for that time, so after a clean stop the other queries can be leased at once.
  Without that record (a crash), or with one the store has moved on from, every restored
  query is withheld for the whole period: every lease granted before the crash has ended by
  then.
- A run may offer queries ahead of its label schedule, so that their clips are drawn before
  anyone asks, and still hand them out only when the schedule owes them: with a lease limit
  (:meth:`QueryQueue.set_lease_limit`) only the first ``limit`` queries offered (answered
  ones included, in offer order) may be leased. The queries after them are *ahead*: stored,
  and rendered (the renderer draws what labelers cannot lease yet), but neither leasable nor
  counted as waiting for labels until the limit rises; labels for them are still taken.
  Counted, not tracked by id: the newest ``offered - limit`` pending queries are ahead, so a
  label taken for one of them (a lease granted before a restart) holds back an older one
  instead, and no more than ``limit`` queries are ever answered or leasable.
- A run may replace queries nobody has leased or answered with better ones
  (:meth:`QueryQueue.replace`: fresh queries, chosen by a newer reward model). The queries
  replaced are *withdrawn*: no longer pending, leased, rendered or offered again after a
  restart (the withdrawal is stored, in the transaction that stores their replacements),
  but a label for one is still taken and stored, after a restart too: a labeler whose lease
  had run out, or who answers without one, loses nothing. A replacement takes its
  withdrawn query's place in ``offered``, so the schedule's count is unchanged.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import math
import queue as queue_module
import sqlite3
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

from prefdist.core.types import Choice, Segment
from prefdist.labels.store import (
    ComparisonRecord,
    EncodedSegment,
    LabelStore,
    OpenQuery,
    QueryRecord,
)

# The meta key of the record a closing queue leaves for the next one (see the docstring).
LEASES_AT_CLOSE = "leases_at_close"
_log = logging.getLogger(__name__)

# A submission batch is capped so that one huge burst cannot hold the store's lock for long.
_MAX_BATCH = 512
# Labels per second are counted in one-second buckets over this many seconds.
_RATE_WINDOW_S = 60


class QueueError(Exception):
    """A submission or release the queue refuses; nothing was changed."""


class QueryNotFound(QueueError, KeyError):
    """No such query was ever offered (or it was offered by another run)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class AlreadyLabeled(QueueError):
    """The query has all its labels, or this labeler already answered it."""


class LeasedToOther(QueueError):
    """Another labeler holds a live lease on the query."""


@dataclass(frozen=True)
class Query:
    id: str
    left_id: str
    right_id: str
    created_at: float
    disagreement: float
    # Kept for oracle-role labelers only (never shown to people): the segments' true
    # returns and length, known when the query is offered.
    left_return: float | None = None
    right_return: float | None = None
    steps: int = 0


def _query_of(record: QueryRecord) -> Query:
    return Query(record.id, record.left_id, record.right_id, record.created_at,
                 record.disagreement, record.left_return, record.right_return, record.steps)


def _record_of(query: Query) -> QueryRecord:
    return QueryRecord(id=query.id, left_id=query.left_id, right_id=query.right_id,
                       created_at=query.created_at, disagreement=query.disagreement,
                       left_return=query.left_return, right_return=query.right_return,
                       steps=query.steps)


@dataclass(frozen=True)
class Lease:
    query: Query
    labeler: str
    expires_at: float  # on the queue's clock
    expires_wall: float  # the same moment as a Unix time, for clients


@dataclass(frozen=True)
class Submitted:
    record: ComparisonRecord
    duplicate: bool  # the request id was already stored; nothing new was written


@dataclass(frozen=True)
class QueueCounts:
    pending: int  # waiting for labels, leased or not (not those ahead of the lease limit)
    leased: int  # under a live lease
    available: int  # leasable now by the caller the counts were asked for
    held: int = 0  # restored after a restart and not leasable yet (see the module docstring)
    ahead: int = 0  # offered ahead of the lease limit (not in ``pending``; see the docstring)


@dataclass(frozen=True)
class LabelStatistics:
    labeled: int
    offered: int
    labels_per_second: float  # over the last minute
    by_labeler: dict[str, int]
    agreement: float  # among label pairs on the same query; nan with no such pairs
    incomparable: int = 0  # of ``labeled``, the INCOMPARABLE answers (never trained on)


@dataclass
class _LeaseEntry:
    labeler: str
    expires_at: float
    expires_wall: float
    token: int


@dataclass
class _Submission:
    query_id: str
    choice: Choice
    labeler: str
    request_id: str
    source: str
    future: Future[Submitted]
    refusal: QueueError | None = None  # refused unless its request id is already stored
    accepted: bool = False
    followers: list[Future[Submitted]] = field(default_factory=list)


@dataclass
class _Offer:
    queries: list[Query]
    records: list[QueryRecord]
    segments: list[EncodedSegment]
    future: Future[list[Query]] = field(default_factory=Future)
    withdrawn: list[Query] = field(default_factory=list)  # replace(): withdrawn with these


class QueryQueue:
    """Pending queries, leases on them, and group-committed labels for them."""

    def __init__(self, store: LabelStore, lease_seconds: float = 60.0,
                 on_label: Callable[[ComparisonRecord], None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 labels_per_query: int = 1, hold_restored_seconds: float = 0.0) -> None:
        """``hold_restored_seconds``: how long the queries restored from ``store`` (offered
        by an earlier process, not fully answered) are withheld from new leases, so that
        labelers who leased them before a crash can still answer; labels for them are taken
        at once. ``lease_seconds`` covers every lease the earlier process granted."""
        if lease_seconds <= 0:
            raise ValueError(f"lease_seconds must be positive, got {lease_seconds}")
        if labels_per_query < 1:
            raise ValueError(f"labels_per_query must be at least 1, got {labels_per_query}")
        if not hold_restored_seconds >= 0 or math.isinf(hold_restored_seconds):
            raise ValueError("hold_restored_seconds must be finite and >= 0, got "
                             f"{hold_restored_seconds}")
        self.store = store
        self.lease_seconds = lease_seconds
        self.labels_per_query = labels_per_query
        self.on_label = on_label
        self.clock = clock
        self._lock = threading.Lock()
        self._pending: OrderedDict[str, Query] = OrderedDict()  # offer order
        self._free: OrderedDict[str, None] = OrderedDict()  # pending, not leased, not full
        self._leases: dict[str, _LeaseEntry] = {}
        self._expiry: list[tuple[float, int, str]] = []  # heap of (expires_at, token, id)
        self._tokens = itertools.count()
        self._labeled_by: dict[str, set[str]] = {}  # pending queries' committed labelers
        self._choices: dict[str, list[Choice]] = {}  # the same, their answers (overlap)
        self._inflight: dict[str, set[str]] = {}  # labelers whose label is being committed
        self._inflight_requests: dict[str, _Submission] = {}
        self._ready: set[str] = set()  # queries whose clips are rendered
        # Withdrawn queries still short of labels (see replace()): not pending, answerable.
        self._withdrawn: dict[str, Query] = {}
        # Queries withdrawn in this store, ever (a checkpoint keeps the count).
        self.withdrawn = store.withdrawal_count()
        # Restored queries withheld from new leases until then (on the queue's clock).
        self._held: dict[str, float] = {}
        self._stored_segments: set[str] = set()  # segment ids this queue has stored
        self._last_seq = store.last_query_seq()  # the latest stored query's seq
        self._subscribers: list[Callable[[], None]] = []
        self.offered = 0
        self._by_labeler: dict[str, int] = store.counts_by_labeler()
        self._labeled = sum(self._by_labeler.values())
        self._incomparable = store.incomparable_count()
        self._rate_buckets = [0] * _RATE_WINDOW_S
        self._rate_second = int(time.monotonic())
        self._rate_started = time.monotonic()
        self._agree_pairs, self._pairs = (self._stored_agreement() if labels_per_query > 1
                                          else (0, 0))
        self._inbox: queue_module.SimpleQueue[_Submission | _Offer | None] = \
            queue_module.SimpleQueue()
        self._committer = threading.Thread(target=self._commit_loop, daemon=True,
                                           name="label-commit")
        self._committer.start()
        self._closed = False
        self._leasing_stopped = False  # stop_leasing(): the run has finished
        self._lease_limit: int | None = None  # set_lease_limit(); None: no limit
        # The queries restored from the store (see the module docstring), oldest first.
        self.restored: list[Query] = self._reopen(store.open_queries(labels_per_query),
                                                  hold_restored_seconds,
                                                  held_at_close=self._take_close_record())

    # -- offering ----------------------------------------------------------------------------
    def offer(self, left: Segment, right: Segment, disagreement: float = float("nan")) -> Query:
        """Store both segments and the query durably, then queue the pair for labeling."""
        return self.offer_many([(left, right)], disagreement)[0]

    def offer_many(self, pairs: list[tuple[Segment, Segment]],
                   disagreement: float | list[float] = float("nan"),
                   segments_stored: bool = False) -> list[Query]:
        """:meth:`offer` for many pairs, their segments and queries stored in one
        transaction (one fsync): a producer of many queries does not pay a disk flush per
        query. ``disagreement``: one for all, or one per pair. With ``segments_stored`` the
        caller has already stored every segment (segments re-paired into new queries) and
        they are not written or compared again; segments this queue stored before are not
        either."""
        if not pairs:
            return []
        scores = ([float(disagreement)] * len(pairs) if isinstance(disagreement, float | int)
                  else [float(d) for d in disagreement])
        if len(scores) != len(pairs):
            raise ValueError(f"{len(scores)} disagreements for {len(pairs)} pairs")
        # Written by the label writer thread, in the transaction of the labels waiting then
        # (if any): offering costs the labels no disk flush of their own.
        return self._put_offer(self._new_offer(pairs, scores, segments_stored))

    def _new_offer(self, pairs: list[tuple[Segment, Segment]], scores: list[float],
                   segments_stored: bool = False) -> _Offer:
        """New queries of ``pairs`` and the segments of theirs not stored yet (compressed
        here, on the offering thread), for :meth:`_put_offer`."""
        # NaN as math.nan, the store's: a query restored after a restart compares equal.
        scores = [math.nan if math.isnan(d) else d for d in scores]
        segments: dict[str, Segment] = {}
        if not segments_stored:
            with self._lock:
                known = set(self._stored_segments)
            for seg in (seg for pair in pairs for seg in pair):
                if seg.id not in known:
                    segments.setdefault(seg.id, seg)
        now = time.time()
        queries = [Query(uuid.uuid4().hex, left.id, right.id, now, score,
                         left.truth.ret, right.truth.ret, len(left))
                   for (left, right), score in zip(pairs, scores, strict=True)]
        return _Offer(queries, [_record_of(q) for q in queries],
                      self.store.encode_segments(segments.values()))

    def _put_offer(self, offer: _Offer, withdraw: list[str] | None = None) -> list[Query]:
        """Hand ``offer`` to the label writer and wait until it is durable; with
        ``withdraw``, first withdraw those of the queries that are still replaceable (see
        :meth:`replace`) and keep as many of the offer's queries as were withdrawn."""
        if threading.current_thread() is self._committer:
            raise RuntimeError("offer from the label writer thread (an on_label or "
                               "subscriber callback) would wait for itself")
        with self._lock:
            if self._closed:
                raise RuntimeError("the query queue is closed")
            if withdraw is not None:
                replaceable = {q.id for q in self._replaceable()}
                gone = [qid for qid in dict.fromkeys(withdraw) if qid in replaceable]
                offer.queries = offer.queries[:len(gone)]
                offer.records = offer.records[:len(gone)]
                keep = {sid for q in offer.queries for sid in (q.left_id, q.right_id)}
                offer.segments = [e for e in offer.segments if e.segment.id in keep]
                for qid in gone:  # at once: no lease can be granted on them from now on
                    query = self._pending.pop(qid)
                    self._free.pop(qid, None)
                    self._ready.discard(qid)
                    self._withdrawn[qid] = query
                    offer.withdrawn.append(query)
                if not gone:
                    return []
            self._inbox.put(offer)  # under the lock: close() puts its stop after it
        if offer.withdrawn:
            self._notify()
        return offer.future.result()

    def _replaceable(self) -> list[Query]:
        """Pending queries nobody holds a lease on or is answering, with no label, not
        withheld after a restart, in offer order. Under the lock."""
        now = self.clock()
        self._reclaim(now)
        return [self._pending[qid] for qid in self._free
                if qid not in self._labeled_by and qid not in self._inflight
                and not self._is_held(qid, now)]

    def replaceable(self) -> list[Query]:
        """The queries :meth:`replace` may withdraw now, in offer order."""
        with self._lock:
            return self._replaceable()

    def withdrawn_ids(self) -> set[str]:
        """The withdrawn queries still short of labels (answers to them are taken)."""
        with self._lock:
            return set(self._withdrawn)

    def replace(self, withdraw: list[str], pairs: list[tuple[Segment, Segment]],
                disagreement: list[float]) -> tuple[list[Query], list[Query]]:
        """Withdraw the queries ``withdraw`` names that are still replaceable (nobody has
        leased or answered them since :meth:`replaceable` listed them) and offer as many of
        ``pairs`` (best first) in their place, in one transaction; returns ``(withdrawn,
        offered)``, equally long. Answers to the withdrawn queries are still taken (see the
        module docstring)."""
        if len(withdraw) != len(pairs):
            raise ValueError(f"{len(pairs)} replacements for {len(withdraw)} queries")
        if not pairs:
            return [], []
        offer = self._new_offer(pairs, [float(d) for d in disagreement])
        offered = self._put_offer(offer, withdraw)
        return list(offer.withdrawn), offered

    def restore(self, queries: list[Query]) -> None:
        """Queue again, under their old ids, queries a previous process offered and nobody
        fully answered that the store may not hold (a checkpoint of an earlier prefdist kept
        them): they are stored now, and queued ahead of the other pending queries, withheld
        from new leases as the constructor's ``hold_restored_seconds`` says. Their segments
        are already in the store, and they are not counted in ``offered`` again (the caller
        restores it)."""
        stored = self.store.add_queries([_record_of(q) for q in queries])
        by_id = {q.id: q for q in queries}
        answers: dict[str, list[ComparisonRecord]] = {q.id: [] for q in queries}
        for record in self.store.comparisons():  # the labels they have (overlap)
            if record.query_id in answers:
                answers[record.query_id].append(record)
        opened = [OpenQuery(r, answers[r.id]) for r in stored
                  if len(answers[r.id]) < self.labels_per_query]
        with self._lock:
            self._last_seq = max(self._last_seq, *(r.seq for r in stored), 0)
        restored = self._reopen(opened, self._hold_seconds, front=True)
        self.restored += [q for q in restored if q.id in by_id]

    def _take_close_record(self) -> dict[str, float] | None:
        """The record the last queue over the store left as it closed: the queries it had
        under a live lease or withheld, each with the wall-clock time it was held until.
        None where there is none (the last process died) or the store has changed since
        (another program wrote to it): then every restored query is held. Deleted as it is
        read, so a crash of this process is never taken for a clean close."""
        text = self.store.take_meta(LEASES_AT_CLOSE)
        if text is None:
            return None
        try:
            record = json.loads(text)
            if record["position"] != self._store_position():
                return None
            return {str(qid): float(until) for qid, until in record["held"].items()}
        except (ValueError, TypeError, KeyError, AttributeError) as e:
            _log.warning("the label store's record of the leases at the last close cannot "
                         "be read (%s): every query offered before is held back", e)
            return None

    def _store_position(self) -> list[int]:
        """What the close record is checked against: the store's latest query seq and its
        label count (another program's writes move one of them)."""
        return [self.store.last_query_seq(), self.store.comparison_count()]

    def _record_leases_at_close(self) -> None:
        """For the next queue over the store: the pending queries under a live lease or
        still withheld now, with the wall-clock time each is held until (what is left of it
        on this queue's clock, from now)."""
        with self._lock:
            now, wall = self.clock(), time.time()
            held: dict[str, float] = {}
            ends = [(qid, entry.expires_at) for qid, entry in self._leases.items()]
            for qid, until in [*ends, *self._held.items()]:
                if until > now and qid in self._pending:
                    held[qid] = max(held.get(qid, 0.0), wall + (until - now))
        try:  # the writer thread has stopped: nothing of this queue's moves the position
            self.store.set_meta(LEASES_AT_CLOSE, json.dumps(
                {"held": held, "position": self._store_position()}))
        except (sqlite3.Error, ValueError) as e:  # e.g. the store was closed first
            _log.warning("could not record the live leases in the label store (%s): the "
                         "next start holds back every query offered before", e)

    def _reopen(self, opened: list[OpenQuery], hold_seconds: float, front: bool = False,
                held_at_close: dict[str, float] | None = None) -> list[Query]:
        """Queue stored queries again with the labels they have, withheld from new leases
        for ``hold_seconds`` (at the front of the pool with ``front``); returns them. With
        ``held_at_close`` (see :meth:`_take_close_record`) only the queries in it are
        withheld, until the wall-clock time it gives (``hold_seconds`` at most)."""
        self._hold_seconds = hold_seconds
        now, wall = self.clock(), time.time()
        until = now + hold_seconds
        restored = []
        with self._lock:
            for item in reversed(opened) if front else opened:
                query = _query_of(item.query)
                if query.id in self._pending or query.id in self._withdrawn:
                    continue
                if item.withdrawn:  # not offered again, but an answer is taken
                    self._withdrawn[query.id] = query
                    for record in item.labels:
                        self._labeled_by.setdefault(query.id, set()).add(record.labeler)
                        self._choices.setdefault(query.id, []).append(record.choice)
                    continue
                self._add(query)
                if front:
                    self._pending.move_to_end(query.id, last=False)
                    self._free.move_to_end(query.id, last=False)
                if hold_seconds > 0:
                    if held_at_close is None:
                        self._held[query.id] = until
                    elif (left := held_at_close.get(query.id, wall) - wall) > 0:
                        self._held[query.id] = now + min(hold_seconds, left)
                for record in item.labels:
                    self._labeled_by.setdefault(query.id, set()).add(record.labeler)
                    self._choices.setdefault(query.id, []).append(record.choice)
                if self._full(query.id):  # cannot happen for an open query; be safe
                    self._free.pop(query.id, None)
                restored.append(query)
        if restored:
            self._notify()
        return restored[::-1] if front else restored

    def offer_position(self) -> tuple[int, int, int]:
        """``(offered, seq, withdrawn)``, read together: the queries offered so far (less
        those withdrawn), the store seq of the latest one and the queries withdrawn, for a
        checkpoint (a resume counts the queries stored, and withdrawn, after it)."""
        with self._lock:
            return self.offered, self._last_seq, self.withdrawn

    def set_lease_limit(self, limit: int | None) -> None:
        """Let labelers lease only the first ``limit`` queries offered, counting every query
        offered (``offered``, answered ones included); the later ones are ahead (see the
        module docstring). None: no limit (the default)."""
        if limit is not None and (not isinstance(limit, int) or limit < 0):
            raise ValueError(f"the lease limit must be None or an integer >= 0, got {limit!r}")
        with self._lock:
            changed = limit != self._lease_limit
            self._lease_limit = limit
        if changed:
            self._notify()

    def _ahead(self) -> set[str]:
        """The pending queries ahead of the lease limit: the newest ``offered - limit``.
        Under the lock. Queries restored from the store are pending before the caller has
        counted them in ``offered`` (a resume does so next): until then at least every
        pending query counts as offered, so none of them is leasable past the limit."""
        if self._lease_limit is None:
            return set()
        n = min(len(self._pending),
                max(self.offered, len(self._pending)) - self._lease_limit)
        return set(itertools.islice(reversed(self._pending), n)) if n > 0 else set()

    def _add(self, query: Query) -> None:
        self._pending[query.id] = query
        self._free[query.id] = None

    def mark_ready(self, query_id: str) -> None:
        """Both of the query's clips are rendered: labelers who need clips may lease it."""
        with self._lock:
            if query_id in self._pending:
                self._ready.add(query_id)
        self._notify()

    def mark_unready(self, query_id: str) -> bool:
        """One of the query's clips is gone (found corrupt): clip-needing labelers may not
        lease it until :meth:`mark_ready` again. A lease already held stays (its holder's
        clip fetch fails and it gives the lease back). True if it was ready."""
        with self._lock:
            was = query_id in self._ready
            self._ready.discard(query_id)
        if was:
            self._notify()
        return was

    def pending_queries(self) -> list[Query]:
        """The queries waiting for labels, oldest first (what a checkpoint keeps)."""
        with self._lock:
            return list(self._pending.values())

    def get(self, query_id: str) -> Query | None:
        with self._lock:
            return self._pending.get(query_id)

    # -- leases ------------------------------------------------------------------------------
    def _reclaim(self, now: float) -> bool:
        """Return queries whose lease ran out to the pool (front: they are the oldest)."""
        changed = False
        while self._expiry and self._expiry[0][0] <= now:
            _, token, qid = heapq.heappop(self._expiry)
            entry = self._leases.get(qid)
            if entry is not None and entry.token == token:
                del self._leases[qid]
                if qid in self._pending and not self._full(qid):
                    self._free[qid] = None
                    self._free.move_to_end(qid, last=False)
                changed = True
        return changed

    def _is_held(self, qid: str, now: float) -> bool:
        until = self._held.get(qid)
        if until is None:
            return False
        if until > now:
            return True
        del self._held[qid]
        return False

    def _full(self, qid: str) -> bool:
        return (len(self._labeled_by.get(qid, ())) + len(self._inflight.get(qid, ()))
                >= self.labels_per_query)

    def _answered_by(self, qid: str, labeler: str) -> bool:
        return labeler in self._labeled_by.get(qid, ()) or labeler in self._inflight.get(
            qid, ())

    def lease(self, labeler: str, ready_only: bool = False) -> Lease | None:
        """Lease the oldest query nobody holds a live lease on and ``labeler`` has not
        answered (with ``ready_only``, only queries whose clips are rendered), within the
        lease limit; None when there is none. A labeler may hold several leases at once."""
        now = self.clock()
        with self._lock:
            reclaimed = self._reclaim(now)
            chosen = None
            ahead = self._ahead()
            for qid in (() if self._leasing_stopped else self._free):
                if (ready_only and qid not in self._ready) or self._answered_by(qid, labeler) \
                        or self._is_held(qid, now) or qid in ahead:
                    continue
                chosen = qid
                break
            if chosen is None:
                lease = None
            else:
                del self._free[chosen]
                token = next(self._tokens)
                entry = _LeaseEntry(labeler, now + self.lease_seconds,
                                    time.time() + self.lease_seconds, token)
                self._leases[chosen] = entry
                heapq.heappush(self._expiry, (entry.expires_at, token, chosen))
                if len(self._expiry) > 2 * len(self._leases) + 1024:
                    # Most entries are of leases that ended early (labeled or released):
                    # keep the live ones, so memory follows the leases held, not the lease
                    # rate times lease_seconds. Amortised O(1) per lease.
                    self._expiry = [(e.expires_at, e.token, qid)
                                    for qid, e in self._leases.items()]
                    heapq.heapify(self._expiry)
                lease = Lease(self._pending[chosen], labeler, entry.expires_at,
                              entry.expires_wall)
        if lease is not None or reclaimed:
            self._notify()
        return lease

    def release(self, query_id: str, labeler: str) -> bool:
        """Give a lease back; True if ``labeler`` held it. Raises QueryNotFound for a query
        that is not pending and LeasedToOther when someone else holds it."""
        with self._lock:
            self._reclaim(self.clock())
            if query_id in self._withdrawn:
                return False  # withdrawn: nobody holds a lease on it
            if query_id not in self._pending:
                raise QueryNotFound(f"query {query_id!r} is not pending (never offered, or "
                                    "already labeled)")
            entry = self._leases.get(query_id)
            if entry is None:
                return False
            if entry.labeler != labeler:
                raise LeasedToOther(f"query {query_id!r} is leased to another labeler")
            del self._leases[query_id]
            if not self._full(query_id):
                self._free[query_id] = None
                self._free.move_to_end(query_id, last=False)
        self._notify()
        return True

    def counts(self, labeler: str | None = None, ready_only: bool = False) -> QueueCounts:
        """Pool sizes; ``available`` is what ``labeler`` could lease now."""
        now = self.clock()
        with self._lock:
            self._reclaim(now)
            held = sum(1 for qid in list(self._held) if self._is_held(qid, now))
            ahead = self._ahead()
            available = sum(
                1 for qid in (() if self._leasing_stopped else self._free)
                if not (ready_only and qid not in self._ready)
                and not (labeler is not None and self._answered_by(qid, labeler))
                and not (held and qid in self._held) and qid not in ahead)
            return QueueCounts(len(self._pending) - len(ahead), len(self._leases), available,
                               held, len(ahead))

    def leases_by_labeler(self) -> dict[str, int]:
        with self._lock:
            self._reclaim(self.clock())
            out: dict[str, int] = {}
            for entry in self._leases.values():
                out[entry.labeler] = out.get(entry.labeler, 0) + 1
            return out

    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def held(self) -> int:
        """Pending queries restored after a restart and withheld from new leases now."""
        now = self.clock()
        with self._lock:
            return sum(1 for qid in list(self._held) if self._is_held(qid, now))

    def seconds_until_a_lease_ends(self) -> float | None:
        """When every pending query is under a live lease (or withheld after a restart), the
        seconds until the earliest of those leases (or holds) ends (a query may come back
        to the pool then); None when a pending query is neither (it waits for its clips, or
        for labelers who have not answered it) or nothing is pending."""
        now = self.clock()
        with self._lock:
            self._reclaim(now)
            held = [self._held[q] for q in list(self._held) if self._is_held(q, now)]
            if not held:
                if not self._leases or len(self._leases) < len(self._pending):
                    return None
                return max(0.0, min(e.expires_at for e in self._leases.values()) - now)
            if any(q not in self._leases and q not in self._held for q in self._pending):
                return None
            ends = [e.expires_at for e in self._leases.values()] + held
            return max(0.0, min(ends) - now)

    # -- change notification ---------------------------------------------------------------
    def subscribe(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` (from whichever thread made the change) whenever queries are
        offered, leased, released or labeled. It must be quick and must not block."""
        with self._lock:
            self._subscribers.append(callback)

    def unsubscribe(self, callback: Callable[[], None]) -> None:
        with self._lock:
            if callback in self._subscribers:
                self._subscribers.remove(callback)

    def _notify(self) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        for callback in subscribers:
            callback()

    # -- labels ------------------------------------------------------------------------------
    def submit_async(self, query_id: str, choice: Choice, labeler: str, request_id: str,
                     source: str) -> Future[Submitted]:
        """Queue a label for the next group commit; the future resolves once it is durable
        (or with the QueueError that refuses it). Arguments are checked here, so a
        malformed call raises ValueError at once."""
        if not isinstance(choice, Choice):
            raise ValueError(f"choice must be a Choice, got {choice!r}")
        for name, value in (("query_id", query_id), ("labeler", labeler),
                            ("request_id", request_id), ("source", source)):
            if not isinstance(value, str) or not value:
                raise ValueError(f"{name} must be a non-empty string, got {value!r}")
        future: Future[Submitted] = Future()
        sub = _Submission(query_id, choice, labeler, request_id, source, future)
        with self._lock:
            if self._closed:
                raise RuntimeError("the query queue is closed")
            first = self._inflight_requests.get(request_id)
            if first is not None:  # a retry racing its original: share its outcome
                first.followers.append(future)
                return future
            sub.refusal = self._check(sub)
            if sub.refusal is None:
                sub.accepted = True
                self._inflight.setdefault(query_id, set()).add(labeler)
                if self._full(query_id):
                    self._free.pop(query_id, None)
            self._inflight_requests[request_id] = sub
            self._inbox.put(sub)  # under the lock: close() puts its stop after it
        return future

    def submit(self, query_id: str, choice: Choice, labeler: str, request_id: str,
               source: str) -> ComparisonRecord:
        """:meth:`submit_async`, waiting for the commit; returns the stored record (the
        original one for a repeated request id) or raises the refusal."""
        return self.submit_async(query_id, choice, labeler, request_id, source).result().record

    def _check(self, sub: _Submission) -> QueueError | None:
        qid = sub.query_id
        if qid not in self._pending and qid not in self._withdrawn:
            return QueryNotFound(f"query {qid!r} is not pending")  # refined by the committer
        if self._answered_by(qid, sub.labeler):
            return AlreadyLabeled(f"query {qid!r} is already labeled by {sub.labeler!r}")
        entry = self._leases.get(qid)
        if entry is not None and entry.labeler != sub.labeler and \
                entry.expires_at > self.clock():
            return LeasedToOther(f"query {qid!r} is leased to another labeler")
        if self._full(qid):
            return AlreadyLabeled(f"query {qid!r} already has its "
                                   f"{self.labels_per_query} label(s)")
        return None

    def _commit_loop(self) -> None:
        while True:
            first = self._inbox.get()
            if first is None:
                return
            batch = [first]
            while len(batch) < _MAX_BATCH:
                try:
                    item = self._inbox.get_nowait()
                except queue_module.Empty:
                    break
                if item is None:
                    self._inbox.put(None)  # finish this batch, then stop
                    break
                batch.append(item)
            try:
                self._commit(batch)
            except BaseException as e:  # never leave a caller waiting forever
                for item in batch:
                    if isinstance(item, _Offer):
                        self._finish_offer(item, e)
                self._finish([(item, None, e) for item in batch
                              if isinstance(item, _Submission)])

    def _commit(self, everything: list[_Submission | _Offer]) -> None:
        offers = [item for item in everything if isinstance(item, _Offer)]
        batch = [item for item in everything if isinstance(item, _Submission)]
        # An accepted label's insert finds its original itself; a refused one may be a
        # retry of a label stored before (its query answered since): look that one up.
        refused = [s.request_id for s in batch if not s.accepted]
        originals = self.store.get_comparisons_by_request(refused) if refused else {}
        to_insert = [s for s in batch if s.accepted]
        results: dict[int, tuple[ComparisonRecord, bool] | BaseException] = {}
        stored: dict[int, list[QueryRecord] | BaseException] = {}
        if to_insert or offers:
            items = self._items(to_insert)
            try:  # offers and labels in one transaction
                written = self.store.write(
                    segments=[e for offer in offers for e in offer.segments],
                    queries=[r for offer in offers for r in offer.records], comparisons=items,
                    withdrawals=[q.id for offer in offers for q in offer.withdrawn])
                start = 0
                for offer in offers:
                    stored[id(offer)] = written.queries[start:start + len(offer.records)]
                    start += len(offer.records)
                for sub, result in zip(to_insert, written.comparisons, strict=True):
                    results[id(sub)] = result
            except Exception:  # find the bad one(s); the rest still commit
                for offer in offers:
                    try:
                        stored[id(offer)] = self.store.write(
                            segments=offer.segments, queries=offer.records,
                            withdrawals=[q.id for q in offer.withdrawn]).queries
                    except Exception as e:
                        stored[id(offer)] = e
                for sub, item in zip(to_insert, items, strict=True):
                    try:
                        results[id(sub)] = self.store.add_comparison(**item)
                    except Exception as e:
                        results[id(sub)] = e
        for offer in offers:
            self._finish_offer(offer, stored[id(offer)])
        outcomes: list[tuple[_Submission, Submitted | None, BaseException | None]] = []
        for sub in batch:
            if sub.request_id in originals:
                outcomes.append((sub, Submitted(originals[sub.request_id], True), None))
            elif id(sub) in results:
                result = results[id(sub)]
                if isinstance(result, BaseException):
                    outcomes.append((sub, None, result))
                else:
                    record, created = result
                    outcomes.append((sub, Submitted(record, not created), None))
            else:
                assert sub.refusal is not None
                outcomes.append((sub, None, self._refine(sub)))
        self._finish(outcomes)

    def _finish_offer(self, offer: _Offer, result: list[QueryRecord] | BaseException) -> None:
        """Queue an offer's queries once they are durable (or hand the offerer the error)."""
        if isinstance(result, BaseException):
            with self._lock:  # not withdrawn after all: on offer again
                for query in offer.withdrawn:
                    if self._withdrawn.pop(query.id, None) is not None:
                        self._add(query)
            offer.future.set_exception(result)
            return
        with self._lock:
            self._stored_segments.update(e.segment.id for e in offer.segments)
            for query in offer.queries:
                self._add(query)
            self.offered += len(offer.queries) - len(offer.withdrawn)
            self.withdrawn += len(offer.withdrawn)
            self._last_seq = max(self._last_seq, *(r.seq for r in result))
        offer.future.set_result(offer.queries)

    def _items(self, subs: list[_Submission]) -> list[dict[str, object]]:
        with self._lock:
            queries = [self._pending.get(sub.query_id) or self._withdrawn.get(sub.query_id)
                       for sub in subs]
        items = []
        for sub, query in zip(subs, queries, strict=True):
            assert query is not None  # accepted queries stay pending until their commit ends
            items.append({"left_id": query.left_id, "right_id": query.right_id,
                          "choice": sub.choice, "labeler": sub.labeler, "source": sub.source,
                          "request_id": sub.request_id, "query_id": sub.query_id})
        return items

    def _refine(self, sub: _Submission) -> QueueError:
        """A query that is not pending: answered already, or never offered?"""
        refusal = sub.refusal
        if isinstance(refusal, QueryNotFound) and self.store.has_labels_for_query(sub.query_id):
            return AlreadyLabeled(f"query {sub.query_id!r} is already labeled")
        if isinstance(refusal, QueryNotFound):
            return QueryNotFound(f"query {sub.query_id!r} was never offered by this run")
        assert refusal is not None
        return refusal

    def _finish(self, outcomes: list[tuple[_Submission, Submitted | None,
                                           BaseException | None]]) -> None:
        """Settle a batch of labels: each ``(submission, submitted, error)`` with one of the
        two set. The bookkeeping is done under one hold of the lock, then the callers'
        futures are resolved and subscribers notified once."""
        handed: list[tuple[list[Future[Submitted]], Submitted | None, BaseException | None]] = []
        with self._lock:
            for sub, submitted, error in outcomes:
                created = submitted is not None and not submitted.duplicate
                record = submitted.record if submitted is not None else None
                self._inflight_requests.pop(sub.request_id, None)
                if sub.accepted:
                    inflight = self._inflight.get(sub.query_id)
                    if inflight is not None:
                        inflight.discard(sub.labeler)
                        if not inflight:
                            del self._inflight[sub.query_id]
                if created and record is not None and (record.query_id in self._pending
                                                       or record.query_id in self._withdrawn):
                    self._count_label(record)
                elif sub.accepted and sub.query_id in self._pending and \
                        sub.query_id not in self._leases and not self._full(sub.query_id):
                    self._free[sub.query_id] = None  # its commit failed: leasable again
                handed.append(([sub.future, *sub.followers], submitted, error))
                # Under the lock, so that whoever sees the query answered (pending() down)
                # also finds the label handed on.
                if created and record is not None and self.on_label is not None:
                    self.on_label(record)
        for futures, submitted, error in handed:
            for i, future in enumerate(futures):
                # A caller may have cancelled its future (a gRPC handler whose call was
                # cancelled or ran past its deadline): setting a result on it would raise
                # and kill the committer thread. A future already resolved (the commit
                # loop's fallback after a failed batch) is left as it is.
                if future.done() or not future.set_running_or_notify_cancel():
                    continue
                if submitted is not None:
                    future.set_result(submitted if i == 0
                                      else Submitted(submitted.record, True))
                else:
                    assert error is not None
                    future.set_exception(error)
        self._notify()  # once per batch, not once per label

    def _count_label(self, record: ComparisonRecord) -> None:
        qid = record.query_id
        assert qid is not None
        labelers = self._labeled_by.setdefault(qid, set())
        labelers.add(record.labeler)
        choices = self._choices.setdefault(qid, [])
        self._agree_pairs += sum(1 for c in choices if c == record.choice)
        self._pairs += len(choices)
        choices.append(record.choice)
        lease = self._leases.get(qid)
        if lease is not None and lease.labeler == record.labeler:
            del self._leases[qid]
        if qid in self._withdrawn:
            if len(labelers) >= self.labels_per_query:
                del self._withdrawn[qid]
                self._labeled_by.pop(qid, None)
                self._choices.pop(qid, None)
        elif len(labelers) >= self.labels_per_query:
            self._pending.pop(qid, None)
            self._free.pop(qid, None)
            self._leases.pop(qid, None)
            self._labeled_by.pop(qid, None)
            self._choices.pop(qid, None)
            self._ready.discard(qid)
            self._held.pop(qid, None)
        elif qid not in self._leases:
            self._free[qid] = None
        self._labeled += 1
        if record.choice == Choice.INCOMPARABLE:
            self._incomparable += 1
        self._by_labeler[record.labeler] = self._by_labeler.get(record.labeler, 0) + 1
        self._tick_rate()

    def _tick_rate(self, add: int = 1) -> None:
        now = int(time.monotonic())
        if now - self._rate_second >= _RATE_WINDOW_S:
            self._rate_buckets = [0] * _RATE_WINDOW_S
        else:
            for second in range(self._rate_second + 1, now + 1):
                self._rate_buckets[second % _RATE_WINDOW_S] = 0
        self._rate_second = max(self._rate_second, now)
        self._rate_buckets[now % _RATE_WINDOW_S] += add

    def _stored_agreement(self) -> tuple[int, int]:
        by_query: dict[str, list[Choice]] = {}
        for record in self.store.comparisons():
            if record.query_id is not None:
                by_query.setdefault(record.query_id, []).append(record.choice)
        agree = pairs = 0
        for choices in by_query.values():
            for i, c in enumerate(choices):
                agree += sum(1 for d in choices[:i] if d == c)
                pairs += i
        return agree, pairs

    def statistics(self) -> LabelStatistics:
        with self._lock:
            self._tick_rate(0)
            return LabelStatistics(
                labeled=self._labeled, offered=self.offered,
                labels_per_second=sum(self._rate_buckets) / max(
                    1.0, min(_RATE_WINDOW_S, time.monotonic() - self._rate_started)),
                by_labeler=dict(self._by_labeler),
                agreement=self._agree_pairs / self._pairs if self._pairs else float("nan"),
                incomparable=self._incomparable)

    def stop_leasing(self) -> None:
        """Lease nothing from now on (the run has finished). Labels for queries leased
        before are still taken: a labeler's work in hand is not thrown away."""
        with self._lock:
            self._leasing_stopped = True
        self._notify()

    def close(self) -> None:
        """Commit what was submitted, then stop the writer thread. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._inbox.put(None)
        self._committer.join()
        self._record_leases_at_close()
