"""The continuous fitter: the paper's third process, inside the reward-model role.

Labels arrive on the label queue's writer thread and are only queued here (their submitter
waits for its acknowledgement); each fit round takes them in, trains the ensemble, renormalises
r̂ on recent steps and takes a new snapshot of the weights, which env workers read at once
(even while the next round runs) and listeners (the RewardModelService) are handed.
:meth:`ContinuousFitter.start` fits round after round on a thread of its own.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.reward.fitting import FitConfig, FitStats, RewardFitter
from prefdist.reward.model import RewardModel

# The continuous fitter's rounds aim at this length (see ContinuousFitter.start).
MAX_ROUND_SECONDS = 0.5
# The longest a round waits for work it yields to (see ContinuousFitter.yield_while), so
# the fitter keeps fitting however busy the others are.
MAX_YIELD_SECONDS = 2.0

# (weights, labels trained on, held-out accuracy) after each round.
Publisher = Callable[[dict[str, Any], int, float], None]
# The latest n steps' (observations, actions) to renormalise r̂ on, or None.
RecentSteps = Callable[[int], "tuple[np.ndarray, np.ndarray] | None"]


def _mean(xs: list[float]) -> float:
    xs = [x for x in xs if not math.isnan(x)]
    return float(np.mean(xs)) if xs else math.nan


class ContinuousFitter:
    """Fits ``model`` on the labels in ``store`` as they arrive (see the module docstring)."""

    def __init__(self, model: RewardModel, config: FitConfig, store: LabelStore, seed: int,
                 recent_steps: RecentSteps, norm_steps: int, amp: str = "off") -> None:
        self.model = model
        self.fitter = RewardFitter(model, config, seed=seed, amp=amp)
        self.store = store
        self.recent_steps = recent_steps
        self.norm_steps = norm_steps
        self.last_fit: FitStats | None = None
        self._lock = threading.Lock()  # fitting vs selection vs new labels
        self._incoming: deque[ComparisonRecord] = deque()
        # Store seqs of the labels taken in (incomparable ones too), so a resume can tell
        # which stored labels arrived after its checkpoint.
        self._label_seqs: set[int] = set()
        self._publishers: list[Publisher] = []
        self._yield_to: list[Callable[[], bool]] = []
        # The latest weights, readable without waiting for a fit round (which holds _lock
        # and, for the Atari CNN, may take seconds): env workers must not stall on it.
        self._snapshot_lock = threading.Lock()
        self._snapshot = model.get_weights()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- labels -----------------------------------------------------------------------------
    def on_label(self, record: ComparisonRecord) -> None:
        """A durable label (called on the queue's writer thread): queued, taken in by the next
        round, since the fitting thread may hold the lock for a whole round."""
        self._incoming.append(record)

    def _absorb(self) -> None:
        """Take queued labels into the fitter (the caller holds ``self._lock``)."""
        while self._incoming:
            record = self._incoming.popleft()
            self._label_seqs.add(record.seq)
            if record.mu is not None:  # incomparable: kept in the store, never trained on
                for sid in (record.left_id, record.right_id):
                    if not self.fitter.data.has_segment(sid):
                        seg = self.store.get_segment(sid)
                        self.fitter.add_segment(sid, seg.obs, seg.acts, seg.truth.ret)
            self.fitter.add_comparison(record.left_id, record.right_id, record.mu)

    @property
    def labels(self) -> int:
        """Comparisons trained on (incomparable answers are not)."""
        with self._lock:
            self._absorb()
            return self.fitter.data.total

    @contextlib.contextmanager
    def holding_model(self) -> Iterator[RewardModel]:
        """The model, held still (no fit round runs) for the ``with`` block."""
        with self._lock:
            yield self.model

    # -- fitting and publishing -------------------------------------------------------------
    def add_publisher(self, publish: Publisher) -> None:
        """``publish`` gets every new snapshot from now on, and the current one if fitted."""
        with self._lock:
            self._publishers.append(publish)
            if self.model.version > 0:
                self._publish(publish)

    def _publish(self, publish: Publisher) -> None:
        fit = self.last_fit
        accuracy = float(np.mean(fit.val_accuracy)) if fit and fit.val_accuracy else math.nan
        publish(self.weights(), self.fitter.data.total, accuracy)

    def fit_round(self, epochs: float = 1.0) -> FitStats | None:
        """One round of fitting over the current labels, then new normalised weights."""
        with self._lock:
            self._absorb()
            if len(self.fitter.data) == 0:
                return None
            stats = self.fitter.train(epochs)
            recent = self.recent_steps(self.norm_steps)
            if recent is not None:
                self.model.update_normalisation(*recent, reset=True)
            self.model.new_version()
            self.last_fit = stats
            self._take_snapshot()
            for publish in self._publishers:
                self._publish(publish)
            return stats

    def _take_snapshot(self) -> None:
        snapshot = self.model.get_weights()
        with self._snapshot_lock:
            self._snapshot = snapshot

    def weights(self) -> dict[str, Any]:
        """The latest weights (at once, even while a fit round runs)."""
        with self._snapshot_lock:
            return self._snapshot

    def figures(self) -> dict[str, Any]:
        """The latest fit's figures, for the metrics."""
        fit = self.last_fit
        return {"reward_version": self.model.version,
                "fit_rounds": self.fitter.rounds,
                "heldout_accuracy": _mean(fit.val_accuracy) if fit else math.nan,
                "val_train_loss_ratio": _mean(fit.loss_ratio) if fit else math.nan,
                "l2": _mean(fit.l2) if fit else math.nan}

    def yield_while(self, busy: Callable[[], bool]) -> None:
        """Rounds on :meth:`start`'s thread wait to begin while ``busy()`` is true (the clip
        renderer drawing clips that labelers wait for), for at most MAX_YIELD_SECONDS each."""
        self._yield_to.append(busy)

    def _yield(self) -> None:
        deadline = time.monotonic() + MAX_YIELD_SECONDS
        while (any(busy() for busy in self._yield_to) and time.monotonic() < deadline
               and not self._stop.is_set()):
            self._stop.wait(0.02)

    def start(self, duty_cycle: float = 0.5) -> None:
        """Fit round after round on a background thread, resting between rounds so that
        fitting takes at most ``duty_cycle`` of the wall clock: Python-side work holds the
        GIL, and on two cores an unthrottled fitter would starve env stepping. Before each
        round it yields to :meth:`yield_while`'s work."""
        if self._thread is not None:
            return

        def loop() -> None:
            epochs = 1.0
            while not self._stop.is_set():
                self._yield()
                started = time.perf_counter()
                if self.fit_round(epochs) is None:
                    self._stop.wait(0.05)
                    continue
                busy = time.perf_counter() - started
                # A round holds the lock (queries, labels, status wait on it): keep it near
                # MAX_ROUND_SECONDS by fitting a fraction of an epoch per round where an
                # epoch is slow (the Atari CNN), whole epochs where it is not.
                epochs = float(np.clip(epochs * MAX_ROUND_SECONDS / max(busy, 1e-3),
                                       0.02, 1.0))
                self._stop.wait(busy * (1.0 - duty_cycle) / duty_cycle)

        self._thread = threading.Thread(target=loop, daemon=True, name="reward-fit")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """r̂ weights (with normalisation and version), the fitter's state (L2 coefficients,
        optimiser, RNGs, rounds, each member's bootstrap counts), which stored labels are in
        and the latest fit's figures."""
        with self._lock:
            self._absorb()
            return {"model": self.model.get_weights(),
                    "fitter": self.fitter.state_dict(),
                    "label_seqs": sorted(self._label_seqs),
                    "last_fit": asdict(self.last_fit) if self.last_fit is not None else None}

    def load_state_dict(self, state: Mapping[str, Any],
                        records: list[ComparisonRecord]) -> list[ComparisonRecord]:
        """Restore :meth:`state_dict` on a fresh fitter over the same label store
        (``records``: every stored label). Returns the stored labels the checkpoint lacks
        (committed after it was written), in store order, for the caller to take in."""
        missing = set(state["label_seqs"]) - {r.seq for r in records}
        if missing:
            raise ValueError(
                f"label store {self.store.path} lacks {len(missing)} of the checkpoint's labels "
                f"(seq {min(missing)}...): it is not this run's store, or was replaced")

        def segment(sid: str) -> tuple[np.ndarray, np.ndarray, float | None]:
            seg = self.store.get_segment(sid)
            return seg.obs, seg.acts, seg.truth.ret

        with self._lock:
            if len(self.fitter.data) or self._label_seqs:
                raise ValueError("load_state_dict needs a fresh reward-model role")
            self.model.set_weights(state["model"])
            self.fitter.load_state_dict(state["fitter"], segment)
            self._label_seqs = set(state["label_seqs"])
            fit = state.get("last_fit")
            self.last_fit = FitStats(**fit) if fit is not None else None
            self._take_snapshot()
        return [r for r in records if r.seq not in self._label_seqs]

    def take_in(self, records: list[ComparisonRecord]) -> None:
        """Take ``records`` in now (labels stored after a checkpoint)."""
        for record in records:
            self.on_label(record)
        with self._lock:
            self._absorb()
