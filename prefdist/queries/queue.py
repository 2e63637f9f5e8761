"""The query queue: selected pairs wait here until a labeller leases and answers them.

This is the whole label-source contract, kept apart from any transport: the in-process oracle
calls it directly, and the gRPC LabelingService wraps the same object. A query's segments are
written to the label store when it is offered, so an answer can always be trained on (and a
restarted run can re-offer it). Labels go through the store's idempotent insert, so a
resubmission with the same request id changes nothing and gets the same answer.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from prefdist.labels.choice import Choice
from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.queries.segments import Segment


@dataclass(frozen=True)
class Query:
    id: str
    left_id: str
    right_id: str
    created_at: float
    disagreement: float


@dataclass
class _Lease:
    labeller: str
    expires_at: float


class QueryQueue:
    """Pending queries, leased to one labeller at a time; an expired lease is re-offered."""

    def __init__(self, store: LabelStore, lease_seconds: float = 60.0,
                 on_label: Callable[[ComparisonRecord], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if lease_seconds <= 0:
            raise ValueError(f"lease_seconds must be positive, got {lease_seconds}")
        self.store = store
        self.lease_seconds = lease_seconds
        self.on_label = on_label
        self.clock = clock
        self._lock = threading.Lock()
        self._pending: OrderedDict[str, Query] = OrderedDict()
        self._leases: dict[str, _Lease] = {}
        self.offered = 0

    def offer(self, left: Segment, right: Segment, disagreement: float = float("nan")) -> Query:
        """Store both segments durably and queue the pair for labelling."""
        self.store.put_segments([left, right])
        query = Query(uuid.uuid4().hex, left.id, right.id, time.time(), disagreement)
        with self._lock:
            self._pending[query.id] = query
            self.offered += 1
        return query

    def restore(self, queries: list[Query]) -> None:
        """Queue again, under their old ids, queries a previous process offered and nobody
        answered, so a labeller's late answer still matches. Their segments are already in
        the store, and they are not counted in ``offered`` again (the caller restores it)."""
        with self._lock:
            for query in queries:
                self._pending.setdefault(query.id, query)

    def pending_queries(self) -> list[Query]:
        """The queries waiting for an answer, oldest first (what a checkpoint keeps)."""
        with self._lock:
            return list(self._pending.values())

    def lease(self, labeller: str) -> Query | None:
        """The oldest query nobody holds a live lease on, or None when there is none."""
        now = self.clock()
        with self._lock:
            for qid, query in self._pending.items():
                lease = self._leases.get(qid)
                if lease is None or lease.expires_at <= now or lease.labeller == labeller:
                    self._leases[qid] = _Lease(labeller, now + self.lease_seconds)
                    return query
        return None

    def release(self, query_id: str, labeller: str) -> None:
        with self._lock:
            lease = self._leases.get(query_id)
            if lease is not None and lease.labeller == labeller:
                del self._leases[query_id]

    def submit(self, query_id: str, choice: Choice, labeller: str, request_id: str,
               source: str) -> ComparisonRecord:
        """Commit a label durably, then drop the query. A repeat of ``request_id`` returns
        the original record; a query that was never offered or is already answered by
        someone else raises KeyError."""
        earlier = self.store.get_comparison_by_request(request_id)
        if earlier is not None:
            return earlier
        with self._lock:
            query = self._pending.get(query_id)
            if query is None:
                raise KeyError(f"query {query_id!r} is not pending (unknown or already labelled)")
            lease = self._leases.get(query_id)
            if lease is not None and lease.labeller != labeller and lease.expires_at > self.clock():
                raise PermissionError(f"query {query_id!r} is leased to another labeller")
        record, created = self.store.add_comparison(
            left_id=query.left_id, right_id=query.right_id, choice=choice, labeller=labeller,
            source=source, request_id=request_id, query_id=query_id,
        )
        with self._lock:
            self._pending.pop(query_id, None)
            self._leases.pop(query_id, None)
        if created and self.on_label is not None:
            self.on_label(record)
        return record

    def pending(self) -> int:
        with self._lock:
            return len(self._pending)
