"""The reward-model role: query source, continuous fitter and serving, over one label store.

- :class:`~prefdist.runtime.query_source.QuerySource`: the segment buffer, the label
  schedule, selection by ensemble disagreement and the query queue (the paper's process 2).
- :class:`~prefdist.runtime.continuous_fitter.ContinuousFitter`: fits the ensemble on labels
  as they arrive and publishes normalised weights (process 3), on a thread of its own.
- :class:`~prefdist.runtime.serving.Serving`: the public gRPC services and clip rendering.
- :class:`OracleLabeler`: the in-process synthetic oracle, leasing from the same queue a gRPC
  labeler would.

The role only wires the parts together and orders the driver's calls; each part owns its
state. A label reaches the fitter by the queue's ``on_label`` callback, once it is durable.
"""

from __future__ import annotations

import contextlib
import os
import time
import uuid
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from prefdist.core.calls import Handle
from prefdist.core.devices import to_cpu
from prefdist.core.memory import reuse_freed_memory
from prefdist.core.types import Segment
from prefdist.labels.oracle import SyntheticOracle
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.queries.schedule import LabelSchedule
from prefdist.render.worker import RenderWorker
from prefdist.reward.fitting import FitStats
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.runtime.continuous_fitter import ContinuousFitter
from prefdist.runtime.query_source import QuerySource, RewardRoleConfig
from prefdist.runtime.roles import RoleIdentity
from prefdist.runtime.serving import ServeSettings, Serving
from prefdist.runtime.transfer import import_into
from prefdist.services.auth import TokenChanges, TokenTable

__all__ = ["OracleLabeler", "RewardModelRole", "RewardRoleConfig"]


@contextlib.contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``threads`` (None: unchanged) for the block."""
    import torch

    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class RewardModelRole(RoleIdentity):
    """Fits the ensemble on labels as they arrive, selects queries, publishes r̂; with an
    ``oracle``, also the run's in-process label source. The ensemble computes on
    ``config.device``; its published weights and checkpointed state are device-free."""

    def __init__(self, spec: RewardNetSpec, config: RewardRoleConfig, schedule: LabelSchedule,
                 store_path: str, seed: int, oracle: SyntheticOracle | None = None,
                 init_labels: str | None = None,
                 init_weights: Mapping[str, Any] | None = None) -> None:
        """A new run's role may start from an earlier run's (see
        :mod:`prefdist.runtime.transfer`, which checks both first): ``init_labels``, a label
        export imported into the store and taken in by the fitter before anything else (its
        labels count toward the schedule as offered), and ``init_weights``, the ensemble's
        weights and normalisation. A resumed run passes neither: its store and checkpoint
        hold them."""
        import torch

        torch.set_num_threads(1)
        reuse_freed_memory()
        self.spec = spec
        self.store = LabelStore(store_path)
        model = RewardModel(spec, seed=seed, device=config.device)
        if init_weights is not None:
            model.set_weights(init_weights)
        self.device = model.device
        self.fitting = ContinuousFitter(model, config.fit, self.store, seed,
                                        recent_steps=self._recent_steps,
                                        norm_steps=config.norm_steps, amp=config.amp)
        # Before the queue opens the store, so that its label counts include them.
        imported = import_into(self.store, init_labels) if init_labels is not None else []
        self.fitting.take_in(imported)
        # Labels come from outside this process unless the oracle is in it: queries the
        # process offered before a crash are kept for the labelers who may hold them.
        self.queries = QuerySource(config, schedule, self.store, seed,
                                   on_label=self.fitting.on_label,
                                   hold_restored=oracle is None)
        self.queries.count_imported(imported)
        self.oracle = (OracleLabeler(self.queries.queue, oracle, self.store,
                                     lag=config.oracle_lag) if oracle else None)
        self.serving: Serving | None = None

    def _recent_steps(self, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        # The fitter renormalises on the query source's buffer, which is built after it
        # (its queue hands each label to the fitter).
        return self.queries.recent_steps(n)

    @property
    def queue(self) -> QueryQueue:
        return self.queries.queue

    @property
    def labels(self) -> int:
        return self.fitting.labels

    # -- the driver's calls -----------------------------------------------------------------
    def serve(self, settings: ServeSettings, run_status: Mapping[str, Any],
              render_workers: Sequence[Handle[RenderWorker]] = ()) -> str:
        """Start the public services (and, with clip settings, the clip renderer) in this
        process; returns the address bound."""
        if self.serving is None:
            self.serving = Serving(settings, self.spec, self.queue, self.store, run_status,
                                   render_workers, live=self.live_status,
                                   add_segments=self.add_segments)
            self.report(run_status)  # this role's figures too, before anyone can ask
            self.fitting.add_publisher(self.serving.publish)
            self.fitting.yield_while(self.serving.clips_owed)  # clips first: people wait
        return self.serving.start()

    def update_tokens(self, tokens: TokenTable) -> TokenChanges:
        """The driver reread its token file (SIGHUP): the services take ``tokens`` now."""
        if self.serving is None:
            raise RuntimeError("this run's services have not started")
        return self.serving.update_tokens(tokens)

    def report(self, run_status: Mapping[str, Any]) -> None:
        """The driver's view of the run, with this role's figures, for TrainerService."""
        if self.serving is None:
            return
        own = self.status()
        steps = run_status.get("env_steps", 0)
        self.serving.report({**run_status, "labels": own["labels"],
                             "reward_model_version": own["reward_version"],
                             "heldout_accuracy": own["heldout_accuracy"],
                             "labels_per_second": own["labels_per_second"],
                             "queries_pending": own["queries_pending"],
                             "labels_answered": own["labels_answered"],
                             "next_label_target": self.queries.schedule.due(steps)})

    def live_status(self) -> dict[str, Any]:
        """TrainerService's label and query counts, read from the queue when asked (quick:
        the fitter's lock, held for a whole fit round, is not taken). ``labels`` counts the
        stored labels the fitter trains on: all but the incomparable ones."""
        stats = self.queue.statistics()
        return {"labels": stats.labeled - stats.incomparable, "labels_answered": stats.labeled,
                "queries_pending": self.queue.pending(),
                "labels_per_second": round(stats.labels_per_second, 3)}

    def add_segments(self, segments: list[Segment]) -> None:
        self.queries.add_segments(segments)

    def request_labels(self, env_steps: int) -> int:
        """Offer as many new queries as the schedule owes; returns how many."""
        return self.queries.request_labels(env_steps, self.fitting.holding_model)

    def fit_round(self, epochs: float = 1.0) -> FitStats | None:
        return self.fitting.fit_round(epochs)

    def ingest(self, segments: list[Segment], env_steps: int, fit_rounds: int = 0,
               epochs: float = 1.0, run_status: Mapping[str, Any] | None = None,
               await_labels: bool = False, all_cores: bool = False) -> dict[str, Any]:
        """After a rollout, in order: take the driver's run status (for TrainerService),
        keep the rollout's segments, offer the queries now owed, let the in-process oracle
        answer them, optionally fit ``fit_rounds`` rounds here, and last credit the
        continuous fitter with RL's progress (``env_steps`` in all), so that the round it
        starts overlaps the next rollout rather than this call, which waits on its lock;
        returns :meth:`status`. One call, so a remote reward model sees the steps in this
        order (actor calls may interleave). ``all_cores``: the fit rounds use every core
        this process may run on, not the one thread a role keeps while RL runs beside it
        (pretraining, which RL waits for)."""
        if run_status is not None:
            self.report(run_status)
        self.add_segments(segments)
        self.request_labels(env_steps)
        if self.oracle is not None:
            self.oracle.drain(env_steps)
        while await_labels and self.queue.counts().pending:  # answered by labelers elsewhere
            time.sleep(0.01)
        with _torch_threads(len(os.sched_getaffinity(0)) if all_cores else None):
            for _ in range(fit_rounds):
                self.fitting.fit_round(epochs)
        status = self.status()
        self.fitting.progress(env_steps)
        return status

    def weights(self) -> dict[str, Any]:
        """The latest published weights (at once, even while a fit round runs)."""
        return self.fitting.weights()

    def status(self) -> dict[str, Any]:
        """What the driver logs: labels, queries, r̂ version and the latest fit's figures."""
        return {"labels": self.labels, **self.queries.status(), **self.fitting.figures(),
                **(self.serving.renderer_status() if self.serving is not None else {})}

    def start_fitting(self, fit_ratio: float, env_steps: int = 0) -> None:
        """Fit continuously on a thread of this role's, ``fit_ratio`` comparisons per env
        step that :meth:`ingest` reports beyond ``env_steps`` (see ContinuousFitter.start)."""
        self.fitting.start(fit_ratio, env_steps)

    def finish(self, stopping: bool = False) -> None:
        """The run has finished (or, ``stopping``, stops to be resumed): no more fitting,
        no new leases and no more experience (the services stay up; agents streaming
        experience are told to come back after a stop, and that a finished run is done)."""
        if self.serving is not None:
            self.serving.finish_experience(stopping)
        self.fitting.stop()
        self.queue.stop_leasing()

    def experience_status(self) -> dict[str, Any]:
        """ExperienceService's figures: ``external_env_steps`` (summed over every accepted
        chunk, durable), ``external_chunks``, ``external_segments``, and ``segments_buffered``;
        empty while nothing serves."""
        if self.serving is None:
            return {}
        return {**self.serving.experience_status(), "segments_buffered": len(self.queries.buffer)}

    def reward_pearson(self, segments: int = 100) -> float:
        """Pearson correlation of r̂ (the newest published version) with the true rewards
        of the buffer's latest ``segments`` segments; NaN where either is constant (no true
        rewards sent) or nothing is published yet. Reads the published replica: no fit
        round is waited for."""
        published = self.serving.published.latest() if self.serving is not None else None
        ids = self.queries.buffer.ids()[-segments:]
        if published is None or not ids:
            return float("nan")
        held = []
        for segment_id in ids:
            with contextlib.suppress(KeyError):  # evicted meanwhile by new experience
                held.append(self.queries.buffer.get(segment_id))
        if not held:
            return float("nan")
        obs = np.concatenate([s.obs for s in held])
        acts = np.concatenate([s.acts for s in held])
        true = np.concatenate([s.truth.rewards for s in held])
        pred = published.model.predict(obs, acts)
        if pred.std() == 0 or true.std() == 0:
            return float("nan")
        return float(np.corrcoef(pred, true)[0, 1])

    def close(self) -> None:
        if self.serving is not None:
            self.serving.close()
            self.serving = None
        self.fitting.stop()
        self.queue.close()
        self.store.close()

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """For a checkpoint: the fitter's state (model, fitter, label seqs, last fit), the
        query source's (offered, the latest query's store seq, asked, selection RNG) and the
        oracle's RNG. Neither segments nor queries are copied: every offered query and its
        segments are durable in the store.
        Tensors are on the CPU whatever the device, so the state loads anywhere."""
        fitting = to_cpu(self.fitting.state_dict())
        queries = self.queries.state_dict()
        return {"model": fitting["model"], "fitter": fitting["fitter"],
                "label_seqs": fitting["label_seqs"], "env_steps": queries["env_steps"],
                "offered": queries["offered"],
                "queries_seq": queries["queries_seq"], "withdrawn": queries["withdrawn"],
                "asked": queries["asked"],
                "rng": queries["rng"],
                "oracle_rng": self.oracle.oracle.rng_state() if self.oracle else None,
                "last_fit": fitting["last_fit"]}

    def load_state_dict(self, state: Mapping[str, Any]) -> int:
        """Restore :meth:`state_dict` on a freshly built role over the same label store, then
        take in every stored label the checkpoint lacks (committed after it was written), in
        store order, with fresh bootstrap draws. Returns how many such labels there were.
        Every stored query still unanswered is on offer again (the queue restored them when
        the role was built), so a label for any of them, whenever it was offered, counts."""
        records = self.store.comparisons()
        later = self.fitting.load_state_dict(state, records)
        self.queries.load_asked(dict(state))
        if self.oracle is not None and state.get("oracle_rng") is not None:
            self.oracle.oracle.set_rng_state(state["oracle_rng"])
        self.queries.resume_queue(dict(state), later)
        self.fitting.take_in(later)
        return len(later)


class OracleLabeler:
    """The in-process synthetic oracle: leases from the same queue a gRPC client would.

    ``lag``: its answers lag ``lag`` env steps behind the offers, as a labeler working
    through a backlog does: the k-th answer is given once the k-th query offered during RL
    has waited ``lag`` env steps, to the oldest query waiting then (one that fresh queries
    put in place of a withdrawn one takes the withdrawn one's turn, since a replacement does
    not count as an offer). Counted in RL progress, so that a seeded run stays
    reproducible. The initial queries, which RL waits for, are answered at once; on a
    resume the queries waiting then start their wait again."""

    def __init__(self, queue: QueryQueue, oracle: SyntheticOracle, store: LabelStore,
                 labeler: str = "oracle", lag: int = 0) -> None:
        self.queue, self.oracle, self.store, self.labeler = queue, oracle, store, labeler
        self.lag = lag
        self._turns: deque[int] = deque()  # env steps of each unanswered offer, oldest first
        self._offered: int | None = None  # the queue's offer count at the last drain

    def _count_offers(self, env_steps: int) -> None:
        offered = self.queue.offered
        if self._offered is None:
            self._turns.extend([env_steps] * self.queue.pending())
        else:
            self._turns.extend([env_steps] * max(0, offered - self._offered))
        self._offered = offered

    def _due(self, env_steps: int) -> bool:
        if self.lag == 0 or env_steps == 0:
            return True
        return bool(self._turns) and env_steps - self._turns[0] >= self.lag

    def drain(self, env_steps: int = 0) -> int:
        """Answer every pending query that is due (all of them without a ``lag``); returns
        how many were answered. All the answers are submitted before any is awaited, so
        they share one group commit."""
        if self.lag:
            self._count_offers(env_steps)
        futures = []
        while (lease := self.queue.lease(self.labeler)) is not None:
            query = lease.query
            if not self._due(env_steps):
                self.queue.release(query.id, self.labeler)
                break
            if self._turns:
                self._turns.popleft()
            left = self.store.get_segment(query.left_id)
            right = self.store.get_segment(query.right_id)
            choice = self.oracle.label(left, right)
            futures.append(self.queue.submit_async(query.id, choice, self.labeler,
                                                   uuid.uuid4().hex, "oracle"))
        for future in futures:
            future.result()
        return len(futures)
