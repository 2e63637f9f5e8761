"""The query source: the paper's second process, inside the reward-model role.

Segments from the env workers go into a bounded buffer; as the label schedule owes labels,
the pairs the ensemble disagrees on most (of ``oversample`` times as many candidates) are
offered on the query queue, which human labelers, the gRPC oracle and the in-process oracle
all lease from. A pair is never asked twice.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from prefdist.core.types import Segment
from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.queries.queue import Query, QueryQueue
from prefdist.queries.schedule import LabelSchedule
from prefdist.queries.segments import SegmentBuffer
from prefdist.queries.selection import select_queries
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


class QuerySource:
    """Buffer, schedule, selection and queue (see the module docstring).

    ``on_label`` is called on the queue's writer thread once a label is durable.
    """

    def __init__(self, config: RewardRoleConfig, schedule: LabelSchedule, store: LabelStore,
                 seed: int, on_label: Callable[[ComparisonRecord], None]) -> None:
        self.config = config
        self.schedule = schedule
        self.buffer = SegmentBuffer(config.buffer_capacity)
        self.queue = QueryQueue(store, lease_seconds=config.lease_seconds, on_label=on_label,
                                labels_per_query=config.labels_per_query)
        self.rng = np.random.default_rng(seed)
        self._asked: set[frozenset[str]] = set()

    def add_segments(self, segments: list[Segment]) -> None:
        self.buffer.extend(segments)

    def request_labels(self, env_steps: int,
                       model: Callable[[], AbstractContextManager[RewardModel]]) -> int:
        """Offer as many new queries as the schedule owes; returns how many. ``model()``
        holds the reward model still while the candidates are scored."""
        owed = self.schedule.owed(env_steps, self.queue.offered)
        if owed <= 0 or len(self.buffer) < 2:
            return 0
        with model() as scorer:
            pairs = select_queries(scorer, self.buffer, owed, self.rng,
                                   oversample=self.config.oversample,
                                   method=self.config.selection, exclude=self._asked)
        for pair in pairs:
            self._asked.add(frozenset((pair.left_id, pair.right_id)))
            self.queue.offer(self.buffer.get(pair.left_id), self.buffer.get(pair.right_id),
                             pair.disagreement)
        return len(pairs)

    def recent_steps(self, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Observations and actions of the buffer's latest ``n`` steps (None when empty)."""
        k = max(1, self.buffer.segment_length)
        ids = self.buffer.ids()[-math.ceil(n / k):]
        if not ids:
            return None
        obs, acts = self.buffer.arrays(ids)
        return (obs.reshape(-1, *obs.shape[2:])[-n:], acts.reshape(-1, *acts.shape[2:])[-n:])

    def status(self) -> dict[str, Any]:
        answered = self.queue.statistics()
        return {"queries_pending": self.queue.pending(),
                "queries_offered": self.queue.offered,
                "labels_answered": answered.labeled,  # incomparable answers too
                "labels_per_second": round(answered.labels_per_second, 3)}

    def state_dict(self) -> dict[str, Any]:
        """The schedule's position (queries offered), queries still unanswered, the pairs
        already asked and the selection RNG."""
        return {"offered": self.queue.offered,
                "pending": [asdict(q) for q in self.queue.pending_queries()],
                "asked": sorted(sorted(pair) for pair in self._asked),
                "rng": copy.deepcopy(self.rng.bit_generator.state)}

    def load_asked(self, state: dict[str, Any]) -> None:
        self._asked = {frozenset(pair) for pair in state["asked"]}
        self.rng.bit_generator.state = state["rng"]

    def resume_queue(self, state: dict[str, Any], records: list[ComparisonRecord],
                     later: list[ComparisonRecord]) -> None:
        """Offer again the checkpoint's unanswered queries (``records``: every stored label;
        ``later``: those the checkpoint lacks), under their ids, and count the labels of
        queries offered after the checkpoint towards the schedule too."""
        pending = [Query(**q) for q in state["pending"]]
        pending_ids = {q.id for q in pending}
        answered = {r.query_id for r in records}
        self.queue.offered = int(state["offered"]) + sum(
            1 for r in later if r.query_id not in pending_ids)
        self.queue.restore([q for q in pending if q.id not in answered])
        for record in later:
            self._asked.add(frozenset((record.left_id, record.right_id)))
