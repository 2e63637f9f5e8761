"""Per-labeler figures for a labelling team: when each labeler labels, how fast, and how
often they agree with others on the queries several of them answered.

:class:`TeamTally` reads the label store incrementally (only the labels committed since its
last read), so GetStatistics can report it on every call without rescanning the store.
Agreement needs queries answered by several labelers, which a run collects when its
``labels_per_query`` is above 1; with one label per query every ``compared`` count stays 0.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

from prefdist.core.types import Choice
from prefdist.labels.store import LabelStore

RATE_WINDOW_S = 3600.0  # labels/hour counts the hour before a labeler's latest label
MIN_SPAN_S = 60.0  # ... over at least a minute, so that two quick labels are not 7,200/h
_READ_BATCH = 5000


@dataclass
class LabelerTally:
    """One labeler's figures (see ``LabelerStatistics`` in labeling.proto)."""

    labels: int = 0
    first_time: float | None = None
    last_time: float | None = None
    compared: int = 0  # label pairs on one query, this labeler's and another's
    agreed: int = 0  # of those, with the same choice
    recent: deque[float] = field(default_factory=deque)  # label times in the rate window

    @property
    def labels_per_hour(self) -> float:
        if not self.recent or self.last_time is None:
            return 0.0
        span = max(MIN_SPAN_S, self.last_time - self.recent[0])
        return len(self.recent) * 3600.0 / span

    @property
    def agreement(self) -> float | None:
        return self.agreed / self.compared if self.compared else None


class TeamTally:
    """Per-labeler tallies over ``store``'s labels, brought up to date by :meth:`refresh`.
    Thread-safe; a refresh reads only what was committed since the previous one."""

    def __init__(self, store: LabelStore) -> None:
        self.store = store
        self._lock = threading.Lock()
        self._seq = 0
        self._by_labeler: dict[str, LabelerTally] = {}
        # Every answered query's answers so far, (labeler, choice), for agreement.
        self._answers: dict[str, list[tuple[str, Choice]]] = {}

    def refresh(self) -> dict[str, LabelerTally]:
        """Read the labels committed since the last refresh; a copy of every tally."""
        with self._lock:
            while True:
                records = self.store.comparisons(since_seq=self._seq, limit=_READ_BATCH)
                for r in records:
                    self._add(r.labeler, r.query_id, r.choice, r.created_at)
                    self._seq = r.seq
                if len(records) < _READ_BATCH:
                    break
            return {name: LabelerTally(t.labels, t.first_time, t.last_time, t.compared,
                                       t.agreed, deque(t.recent))
                    for name, t in self._by_labeler.items()}

    def _add(self, labeler: str, query_id: str | None, choice: Choice, when: float) -> None:
        tally = self._by_labeler.setdefault(labeler, LabelerTally())
        tally.labels += 1
        tally.first_time = when if tally.first_time is None else min(tally.first_time, when)
        tally.last_time = when if tally.last_time is None else max(tally.last_time, when)
        tally.recent.append(when)
        while tally.recent and tally.recent[0] < tally.last_time - RATE_WINDOW_S:
            tally.recent.popleft()
        if query_id is None:
            return
        answers = self._answers.setdefault(query_id, [])
        for other, other_choice in answers:
            if other == labeler:
                continue
            same = int(other_choice == choice)
            for name in (labeler, other):
                t = self._by_labeler[name]
                t.compared += 1
                t.agreed += same
        answers.append((labeler, choice))
