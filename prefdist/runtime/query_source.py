"""The query source: the paper's second process, inside the reward-model role.

Segments from the env workers go into a bounded buffer; as the label schedule owes labels,
the pairs the ensemble disagrees on most (of ``oversample`` times as many candidates) are
offered on the query queue, which human labelers, the gRPC oracle and the in-process oracle
all lease from. A pair is never asked twice.

Where labels come from outside the process (people, or the gRPC oracle, without
``await_labels``) a labeler must not wait while a query's clips are drawn, so the source
renders ahead and leases when due: it offers up to ``due + reserve`` queries (due: what the
schedule owes by now, :meth:`LabelSchedule.due`; ``RewardRoleConfig.reserve``: the run's
``render_depth``, see :func:`prefdist.runtime.builder.query_reserve`), never beyond the
budget, and sets the queue's lease limit to ``due``: labelers may lease only the first
``due`` queries offered. The others are stored and their clips drawn, but held until the
schedule owes them (:meth:`QueryQueue.set_lease_limit`), so the labels keep the paper's
schedule however fast the labelers are, before RL too (pretraining waits for the initial
queries alone, not for those offered ahead of them). A resume sets the limit from the
schedule at the checkpoint's env steps: restored queries beyond it stay held. With the
in-process oracle (``reserve`` 0) nothing is offered ahead and there is no limit.

Every offered query is in the label store (see :mod:`prefdist.queries.queue`), so a
checkpoint keeps only the schedule's position: how many queries were offered and the store
seq of the latest. A resume counts the queries stored after that seq as offered too, and the
queue offers again every stored query that is not answered, whenever it was offered.

Fresh queries (``RewardRoleConfig.fresh_queries``, beyond the paper): the queries waiting
were chosen by the model of their time. At the first request after each new r̂ version, the
unleased ones (:meth:`QueryQueue.replaceable`: nobody holds, answers or answered them) are
scored again with the current ensemble, by the disagreement selection uses, and
``n = len(waiting)`` new candidates are selected as a new batch would be (the best ``n`` of
``oversample * n`` pairs drawn now). Of the waiting and the new together, the ``n`` with
the highest disagreement are kept (ties keep a waiting one): each waiting query outside
them is withdrawn and replaced by a new one inside them (:meth:`QueryQueue.replace`, one
transaction), whose clips the renderer then draws as for any query offered. A withdrawn
query is neither leased nor offered again after a restart, but an answer to it is stored
and trained on. ``offered`` does not change: a replacement takes its query's place in the
schedule.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from prefdist.core.types import Segment
from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.queries.queue import Query, QueryQueue
from prefdist.queries.schedule import LabelSchedule
from prefdist.queries.segments import SegmentBuffer
from prefdist.queries.selection import disagreement, select_queries
from prefdist.reward.fitting import FitConfig
from prefdist.reward.model import RewardModel


@dataclass
class RewardRoleConfig:
    """The reward-model role's settings (the builder takes the task's from its TaskSpec)."""

    fit: FitConfig = field(default_factory=FitConfig)
    buffer_capacity: int = 2000
    oversample: int = 10
    selection: str = "disagreement"
    # r̂ normalisation is refreshed on this many of the buffer's most recent steps.
    norm_steps: int = 20_000
    # How long a labeler holds a leased query, and how many labelers answer each query
    # (more than 1 for agreement statistics).
    lease_seconds: float = 60.0
    labels_per_query: int = 1
    # Where the ensemble fits, selects and predicts (a device setting, resolved in the
    # role's process), and mixed precision for the fit there ("off", "bf16", "fp16").
    device: str = "cpu"
    amp: str = "off"
    # Queries offered (and rendered) ahead of the schedule, leased only once it owes them
    # (see the module docstring), where labels come from outside the process; 0: none.
    reserve: int = 0
    # Re-score waiting queries after each model update and replace those no longer among
    # the most informative (see the module docstring); beyond the paper.
    fresh_queries: bool = False
    # Env steps the in-process oracle's answers lag the offers by (see
    # prefdist.runtime.reward_role.OracleLabeler); 0: at once.
    oracle_lag: int = 0

    def __post_init__(self) -> None:
        if self.reserve < 0:
            raise ValueError(f"reserve must be >= 0, got {self.reserve}")
        if self.oracle_lag < 0:
            raise ValueError(f"oracle_lag must be >= 0, got {self.oracle_lag}")


class QuerySource:
    """Buffer, schedule, selection and queue (see the module docstring).

    ``on_label`` is called on the queue's writer thread once a label is durable.
    """

    def __init__(self, config: RewardRoleConfig, schedule: LabelSchedule, store: LabelStore,
                 seed: int, on_label: Callable[[ComparisonRecord], None],
                 hold_restored: bool = True) -> None:
        """``hold_restored``: queries that an earlier process offered and nobody answered
        are withheld from new leases while their labelers may still answer: those leased
        at a graceful stop for what was left of the lease, every one for a lease period
        after a crash (False where no labeler outlives the process: the in-process
        oracle)."""
        self.config = config
        self.schedule = schedule
        self.buffer = SegmentBuffer(config.buffer_capacity)
        self.queue = QueryQueue(store, lease_seconds=config.lease_seconds, on_label=on_label,
                                labels_per_query=config.labels_per_query,
                                hold_restored_seconds=config.lease_seconds if hold_restored
                                else 0.0)
        self.rng = np.random.default_rng(seed)
        self._asked: set[frozenset[str]] = set()
        self.env_steps = 0  # of the latest request_labels: the schedule's position
        self._scored_version = -1  # the r̂ version the waiting queries were last scored by
        if config.reserve:  # nothing leasable until the schedule (or a resume) says
            self.queue.set_lease_limit(0)

    def add_segments(self, segments: list[Segment]) -> None:
        self.buffer.extend(segments)

    def count_imported(self, records: list[ComparisonRecord]) -> None:
        """Labels imported from another run's export count as queries this run offered:
        one per query answered (its labels share a query id), one per label without a query
        id. The schedule then owes only what they leave of its initial labels (and later
        targets), and their pairs are never asked again."""
        self.queue.offered += len({r.query_id or f"request:{r.request_id}" for r in records})
        self._asked.update(frozenset((r.left_id, r.right_id)) for r in records)

    def request_labels(self, env_steps: int,
                       model: Callable[[], AbstractContextManager[RewardModel]]) -> int:
        """Offer new queries up to what the schedule owes plus ``config.reserve``, within
        the budget, leasable up to what it owes (see the module docstring); returns how
        many were offered. ``model()`` holds the reward model still while the candidates
        are scored."""
        self.env_steps = env_steps
        if self.config.fresh_queries:
            self.refresh(model)
        due = self.schedule.due(env_steps)
        if self.config.reserve:  # before offering: the due ones are leasable at once
            self.queue.set_lease_limit(due)
        owed = min(due + self.config.reserve, self.schedule.budget) - self.queue.offered
        if owed <= 0 or len(self.buffer) < 2:
            return 0
        with model() as scorer:
            pairs = select_queries(scorer, self.buffer, owed, self.rng,
                                   oversample=self.config.oversample,
                                   method=self.config.selection, exclude=self._asked)
            self._scored_version = scorer.version
        # One transaction for all of them: the store's writes are on the labels' path too.
        self.queue.offer_many([(self.buffer.get(p.left_id), self.buffer.get(p.right_id))
                               for p in pairs], [p.disagreement for p in pairs])
        for pair in pairs:
            self._asked.add(frozenset((pair.left_id, pair.right_id)))
        return len(pairs)

    def refresh(self, model: Callable[[], AbstractContextManager[RewardModel]]) -> int:
        """Fresh queries (see the module docstring), once per r̂ version: returns how many
        waiting queries were replaced. ``model()`` holds the model still while the waiting
        queries and the candidates are scored (one batched forward pass each); segments
        are read and queries stored outside it."""
        waiting = self.queue.replaceable()
        if not waiting or len(self.buffer) < 2:
            return 0
        segments = {sid: self._segment(sid) for q in waiting for sid in (q.left_id, q.right_id)}
        with model() as scorer:
            if scorer.version == self._scored_version:
                return 0
            self._scored_version = scorer.version
            if scorer.members < 2 or self.config.selection != "disagreement":
                return 0  # nothing to rank by
            lo, la, ro, ra = (np.stack([getattr(segments[getattr(q, side)], part)
                                        for q in waiting])
                              for side, part in (("left_id", "obs"), ("left_id", "acts"),
                                                 ("right_id", "obs"), ("right_id", "acts")))
            old = disagreement(scorer, lo, la, ro, ra)
            new = select_queries(scorer, self.buffer, len(waiting), self.rng,
                                 oversample=self.config.oversample, exclude=self._asked)
        # The n best of both, ties to the waiting: the i-th best new query replaces the
        # i-th least informative waiting one while it beats it.
        worst_first = np.argsort(old, kind="stable")
        swaps = 0
        while (swaps < min(len(new), len(waiting))
               and new[swaps].disagreement > old[worst_first[swaps]]):
            swaps += 1
        if not swaps:
            return 0
        better = new[:swaps]
        withdrawn, offered = self.queue.replace(
            [waiting[i].id for i in worst_first[:swaps]],
            [(self.buffer.get(p.left_id), self.buffer.get(p.right_id)) for p in better],
            [p.disagreement for p in better])
        for query in offered:
            self._asked.add(frozenset((query.left_id, query.right_id)))
        return len(withdrawn)

    def _segment(self, segment_id: str) -> Segment:
        """A waiting query's segment: from the buffer, or the store once evicted."""
        if segment_id in self.buffer:
            return self.buffer.get(segment_id)
        return self.queue.store.get_segment(segment_id)

    def recent_steps(self, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Observations and actions of the buffer's latest ``n`` steps (None when empty)."""
        k = max(1, self.buffer.segment_length)
        ids = self.buffer.ids()[-math.ceil(n / k):]
        if not ids:
            return None
        obs, acts = self.buffer.arrays(ids)
        return (obs.reshape(-1, *obs.shape[2:])[-n:], acts.reshape(-1, *acts.shape[2:])[-n:])

    def status(self) -> dict[str, Any]:
        """``queries_pending``: offered and unanswered, ``queries_ahead`` of them offered
        ahead of the schedule (not leasable yet); with fresh queries, ``queries_replaced``."""
        answered = self.queue.statistics()
        counts = self.queue.counts()
        return {"queries_pending": counts.pending + counts.ahead,
                "queries_ahead": counts.ahead,
                "queries_offered": self.queue.offered,
                "labels_answered": answered.labeled,  # incomparable answers too
                "labels_per_second": round(answered.labels_per_second, 3),
                # Fresh queries: waiting queries withdrawn and replaced, in the run so far.
                **({"queries_replaced": self.queue.withdrawn} if self.config.fresh_queries
                   else {})}

    def state_dict(self) -> dict[str, Any]:
        """The schedule's position (env steps, queries offered, and the store seq of the
        latest), the pairs already asked and the selection RNG. The queries themselves are
        in the store."""
        offered, seq, withdrawn = self.queue.offer_position()
        return {"env_steps": self.env_steps, "offered": offered, "queries_seq": seq,
                "withdrawn": withdrawn,
                "asked": sorted(sorted(pair) for pair in self._asked),
                "rng": copy.deepcopy(self.rng.bit_generator.state)}

    def load_asked(self, state: dict[str, Any]) -> None:
        self._asked = {frozenset(pair) for pair in state["asked"]}
        self.rng.bit_generator.state = state["rng"]

    def resume_queue(self, state: dict[str, Any], later: list[ComparisonRecord]) -> None:
        """Restore the schedule's position from the checkpoint ``state``, counting what was
        offered after it: the queries stored after its ``queries_seq``, and (labels of an
        earlier prefdist, which stored no queries) every query answered by a label the
        checkpoint lacks (``later``). The queue offered again every unanswered stored query
        when it was opened; a checkpoint of an earlier prefdist also lists its unanswered
        queries (``pending``), which are stored and offered again here."""
        legacy = [Query(**q) for q in state.get("pending", [])]
        legacy_ids = {q.id for q in legacy}
        stored = self.queue.store.queries()
        stored_ids = {q.id for q in stored}
        after = [q for q in stored if q.seq > int(state.get("queries_seq", 0))
                 and q.id not in legacy_ids]
        unstored: set[str] = set()
        loose = 0  # labels stored with no query (not through a queue)
        for record in later:
            if record.query_id is None:
                loose += 1
            elif record.query_id not in legacy_ids and record.query_id not in stored_ids:
                unstored.add(record.query_id)
        # Each query withdrawn since the checkpoint had its place taken by one stored since.
        withdrawn = self.queue.withdrawn - int(state.get("withdrawn", 0))
        self.queue.offered = (int(state["offered"]) + len(after) + len(unstored) + loose
                              - withdrawn)
        steps = state.get("env_steps")
        self.env_steps = int(steps) if steps is not None else 0
        if self.config.reserve:
            # The schedule's limit at the checkpoint (a checkpoint without its steps, of an
            # earlier prefdist, offered only what was due); the next request raises it.
            self.queue.set_lease_limit(self.schedule.due(self.env_steps) if steps is not None
                                       else int(state["offered"]))
        if legacy:
            self.queue.restore([q for q in legacy if q.id not in stored_ids])
        for pair in [*((q.left_id, q.right_id) for q in after),
                     *((r.left_id, r.right_id) for r in later)]:
            self._asked.add(frozenset(pair))
