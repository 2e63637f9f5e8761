"""TrainerService: the run's progress, as the driver last reported it, with live counts.

The driver (or whichever role owns the figures) writes into a :class:`RunStatusBoard` after
each policy update; the servicer only reads it. Field names are those of
``GetRunStatusResponse``, so a misspelt one is an error at the ``update`` call rather than a
figure that silently never changes. Figures that change between updates (label and query
counts) come from the board's ``live`` callable, read on every GetRunStatus.
"""

from __future__ import annotations

import logging
import math
import operator
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import grpc

from prefdist.services.auth import TokenTable, requires
from prefdist.services.convert import timestamp
from prefdist.services.handlers import add_servicer
from prefdist.v1 import trainer_pb2 as pb
from prefdist.v1 import trainer_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

PHASES: dict[str, int] = {
    "pretraining": pb.RUN_PHASE_PRETRAINING,
    "training": pb.RUN_PHASE_TRAINING,
    "finished": pb.RUN_PHASE_FINISHED,
}

_STRINGS = ("task", "feedback")
_COUNTS = ("env_steps", "total_steps", "labels", "label_budget", "reward_model_version",
           "policy_version", "queries_pending", "initial_labels", "labels_answered",
           "next_label_target")
# NaN until first reported: "no figure yet" must not read as a measured 0.
_FIGURES_NAN = ("true_return", "predicted_reward_mean", "reward_pearson", "heldout_accuracy")
_FIGURES_ZERO = ("steps_per_second", "labels_per_second")
_TIMES = ("start_time", "update_time")
FIELDS = frozenset((*_STRINGS, *_COUNTS, *_FIGURES_NAN, *_FIGURES_ZERO, *_TIMES, "phase"))
# GetRunHistory's points: these fields at each update, at most MAX_HISTORY of them.
HISTORY_FIELDS = tuple(pb.RunHistoryPoint.DESCRIPTOR.fields_by_name)
MAX_HISTORY = 1000


def _check(name: str, value: Any) -> Any:
    if name == "phase":
        if value is not None and value not in PHASES:
            raise ValueError(f"phase must be one of {', '.join(PHASES)} (or None), got "
                             f"{value!r}")
        return value
    if name in _STRINGS:
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r}")
        return value
    if name in _COUNTS:
        if isinstance(value, bool):
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        try:
            count = operator.index(value)  # numpy integers too, but not 3.7
        except TypeError:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}") from None
        if count < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {count}")
        return count
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if name in _TIMES and not math.isfinite(number):
        raise ValueError(f"{name} must be a finite Unix time in seconds, got {value!r}")
    return number


LiveFigures = Callable[[], Mapping[str, Any]]


class RunStatusBoard:
    """Thread-safe run status. Times are Unix seconds; ``update_time`` is stamped on each
    :meth:`update` unless given.

    ``live``, if given, returns fields read at every :meth:`snapshot` instead of the reported
    ones (e.g. label counts straight from the query queue). It must be quick and must not
    block: it runs on the server's event loop. Should it fail or return bad values, the
    reported figures are used."""

    def __init__(self, live: LiveFigures | None = None, **fields: Any) -> None:
        now = time.time()
        self._lock = threading.Lock()
        self._live = live
        self._fields: dict[str, Any] = {
            **dict.fromkeys(_STRINGS, ""), **dict.fromkeys(_COUNTS, 0),
            **dict.fromkeys(_FIGURES_NAN, math.nan), **dict.fromkeys(_FIGURES_ZERO, 0.0),
            "phase": None, "start_time": now, "update_time": now,
        }
        self._history: list[dict[str, Any]] = []
        self._stride = 1  # keep every _stride-th update once the history has filled
        self._updates = 0
        if fields:
            self.update(**fields)

    def update(self, **fields: Any) -> None:
        """Set the given fields (all or none: a bad one raises ValueError, changing nothing)."""
        unknown = sorted(set(fields) - FIELDS)
        if unknown:
            raise ValueError(f"unknown run status field(s) {', '.join(unknown)}; known: "
                             f"{', '.join(sorted(FIELDS))}")
        checked = {name: _check(name, value) for name, value in fields.items()}
        checked.setdefault("update_time", time.time())
        live = self._read_live()
        with self._lock:
            self._fields.update(checked)
            self._record({**self._fields, **live})

    def _record(self, fields: dict[str, Any]) -> None:
        """Add an update to the history; past MAX_HISTORY points, thin it to every other
        one (and keep only every other later update), so it always spans the whole run."""
        self._updates += 1
        if (self._updates - 1) % self._stride:
            return
        self._history.append({name: fields[name] for name in HISTORY_FIELDS})
        if len(self._history) > MAX_HISTORY:
            self._history = self._history[::2]
            self._stride *= 2

    def history(self) -> list[dict[str, Any]]:
        """The recorded updates, oldest first (see GetRunHistory)."""
        with self._lock:
            return [dict(point) for point in self._history]

    def snapshot(self) -> dict[str, Any]:
        """All fields, as one consistent copy, with the live ones read now."""
        live = self._read_live()
        with self._lock:
            return {**self._fields, **live}

    def _read_live(self) -> dict[str, Any]:
        if self._live is None:
            return {}
        try:
            figures = dict(self._live())
            bad = sorted((set(figures) - FIELDS) | (set(figures) & {"phase", *_TIMES}))
            if bad:
                raise ValueError(f"live run status fields must be known figures, got "
                                 f"{', '.join(bad)}")
            return {name: _check(name, value) for name, value in figures.items()}
        except Exception:  # never fail GetRunStatus: the reported figures stand
            log.exception("live run status figures failed; reporting the last update's")
            return {}

    def to_proto(self) -> pb.GetRunStatusResponse:
        fields = self.snapshot()
        phase = fields.pop("phase")
        times = {name: timestamp(fields.pop(name)) for name in _TIMES}
        return pb.GetRunStatusResponse(
            phase=pb.RUN_PHASE_UNSPECIFIED if phase is None else PHASES[phase],
            **fields, **times)


class TrainerServicer(pb_grpc.TrainerServiceServicer):
    name = pb.DESCRIPTOR.services_by_name["TrainerService"].full_name

    def __init__(self, board: RunStatusBoard, tokens: TokenTable) -> None:
        self.board = board
        self.tokens = tokens

    def add_to(self, server: grpc.aio.Server) -> None:
        add_servicer(server, self, pb.DESCRIPTOR.services_by_name["TrainerService"])

    async def close(self) -> None:
        """No long-lived calls to end."""

    @requires()
    async def GetRunStatus(self, request: pb.GetRunStatusRequest,
                           context: grpc.aio.ServicerContext) -> pb.GetRunStatusResponse:
        return self.board.to_proto()

    @requires()
    async def GetRunHistory(self, request: pb.GetRunHistoryRequest,
                            context: grpc.aio.ServicerContext) -> pb.GetRunHistoryResponse:
        fields = self.board.snapshot()
        points = [pb.RunHistoryPoint(update_time=timestamp(p.pop("update_time")), **p)
                  for p in self.board.history()]
        return pb.GetRunHistoryResponse(points=points, task=fields["task"],
                                        feedback=fields["feedback"])
