"""The continuous fitter: the paper's third process, inside the reward-model role.

Labels arrive on the label queue's writer thread and are only queued here (their submitter
waits for its acknowledgement); each fit round takes them in, trains the ensemble, renormalises
r̂ on recent steps and takes a new snapshot of the weights, which env workers read at once
(even while the next round runs) and listeners (the RewardModelService) are handed.
:meth:`ContinuousFitter.start` fits on a thread of its own, paced by RL's progress (the paper,
Appendix A.2: "trained asynchronously from the RL agent, [...] typically processes 1 label per
10 RL timesteps"): each env step reported (:meth:`ContinuousFitter.progress`) grants
``fit_ratio`` comparisons of credit, which rounds spend; with none the thread waits. Fitting thus
keeps pace with RL whatever the machine's load, and a slower RL fits less, not the reverse.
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
# Unspent credit is capped at this many passes over the labels trained on (and at least one
# minibatch): see ContinuousFitter.progress.
BANK_EPOCHS = 1.0
# Between rounds the thread rests this long at least, so that callers waiting on the lock
# (query selection, label counts, checkpoints) get it: a lock is not fair, and a thread
# releasing it may take it straight back.
REST_SECONDS = 0.005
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
        # Pacing (see start and progress): comparisons per env step, the env steps credited
        # so far (None: not started), and the credit not yet spent.
        self._credit_cv = threading.Condition()
        self._ratio = 0.0
        self._steps: int | None = None
        self._credit = 0.0
        self.fitted = 0  # comparisons fitted per member, every round (pretraining's too)

    # -- labels -----------------------------------------------------------------------------
    def on_label(self, record: ComparisonRecord) -> None:
        """A durable label (called on the queue's writer thread): queued, taken in by the next
        round, since the fitting thread may hold the lock for a whole round."""
        self._incoming.append(record)
        with self._credit_cv:  # a thread waiting for its first labels may fit now
            self._credit_cv.notify_all()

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

    def fit_round(self, epochs: float = 1.0, minibatches: int | None = None) -> FitStats | None:
        """One round of fitting over the current labels (``epochs`` passes, or
        ``minibatches`` minibatches where given), then new normalised weights."""
        with self._lock:
            self._absorb()
            if len(self.fitter.data) == 0:
                return None
            stats = self.fitter.train(epochs, minibatches)
            self.fitted += stats.steps * self.fitter.config.batch_size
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
                "fit_comparisons": self.fitted,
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

    def progress(self, env_steps: int) -> None:
        """RL has taken ``env_steps`` env steps in all (its learner's, or those agents
        streamed to ``prefdist serve``): once :meth:`start` has run, each step since the last
        report grants ``fit_ratio`` comparisons of credit.

        Unspent credit banks only up to BANK_EPOCHS passes over the labels trained on (and at
        least a minibatch): credit earned while there was little to fit (labels late, a
        human labeling slower than the schedule, a fitter slower than RL) is not owed later.
        A backlog would then fit the same labels many times over at once, starving RL of
        the CPU for as long, and add nothing that one pass over them does not."""
        with self._credit_cv:
            if self._steps is None:
                return
            if env_steps > self._steps:
                bank = max(BANK_EPOCHS * self._trainable(), self.fitter.config.batch_size)
                self._credit = min(self._credit + (env_steps - self._steps) * self._ratio,
                                   max(bank, self._credit))
                self._steps = env_steps
                self._credit_cv.notify_all()

    def _trainable(self) -> int:
        """Labels a round trains on, those queued included (read without the lock: it is
        held through rounds, and an estimate does)."""
        n = len(self.fitter.data) + len(self._incoming)
        cap = self.fitter.config.max_labels
        return n if cap is None else min(n, cap)

    @property
    def credit(self) -> float:
        """Comparisons (per member) the fitter may still fit before RL earns it more."""
        with self._credit_cv:
            return self._credit

    def start(self, fit_ratio: float, env_steps: int = 0) -> None:
        """Fit on a background thread, ``fit_ratio`` comparisons per env step that
        :meth:`progress` reports beyond ``env_steps`` (RL's steps now). A round starts once
        the credit covers a minibatch and there are labels, and spends what it can of the
        credit in about MAX_ROUND_SECONDS (a round holds the lock that queries, labels and
        status wait on); before each round it yields to :meth:`yield_while`'s work. A
        resumed run starts afresh with no credit: what a checkpoint would carry is at most
        BANK_EPOCHS of fitting."""
        if not (math.isfinite(fit_ratio) and fit_ratio > 0):
            raise ValueError(f"fit_ratio must be a finite number > 0, got {fit_ratio}")
        if self._thread is not None:
            return
        with self._credit_cv:
            self._ratio, self._steps, self._credit = fit_ratio, env_steps, 0.0
        batch = self.fitter.config.batch_size

        def ready() -> bool:
            return self._stop.is_set() or (self._credit >= batch and self._trainable() > 0)

        def loop() -> None:
            # Minibatches a round may train: one at first, then as many as the latest
            # round's pace fits in MAX_ROUND_SECONDS (a fraction of an epoch for the
            # Atari CNN on a CPU, whole epochs for the MLPs).
            limit = 1
            while True:
                with self._credit_cv:
                    self._credit_cv.wait_for(ready)
                    if self._stop.is_set():
                        return
                    minibatches = min(int(self._credit // batch), limit)
                self._yield()
                started = time.perf_counter()
                stats = self.fit_round(minibatches=minibatches)
                if stats is None:  # the labels were incomparable answers: wait for more
                    self._stop.wait(0.05)
                    continue
                busy = time.perf_counter() - started
                with self._credit_cv:
                    self._credit -= stats.steps * batch
                limit = max(1, int(stats.steps * MAX_ROUND_SECONDS / max(busy, 1e-3)))
                self._stop.wait(REST_SECONDS)

        self._thread = threading.Thread(target=loop, daemon=True, name="reward-fit")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._credit_cv:
            self._credit_cv.notify_all()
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
