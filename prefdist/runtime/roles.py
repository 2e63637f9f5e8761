"""The roles of a run: env worker, learner, reward model and the in-process oracle labeller.

Each role is a plain class with one job. Placement (one process here; Ray actors in cluster
mode) is decided where the roles are wired together, never inside them. What crosses between
roles is numpy data and weight snapshots carrying a version, so the same objects can be
shipped by Ray unchanged; receivers ignore snapshots older than what they hold.
"""

from __future__ import annotations

import copy
import math
import os
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from prefdist.core.types import Segment
from prefdist.envs.recorder import SegmentRecorder
from prefdist.envs.tasks import TaskSpec, make_env
from prefdist.labels.oracle import SyntheticOracle
from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.queries.queue import Query, QueryQueue
from prefdist.queries.schedule import LabelSchedule
from prefdist.queries.segments import SegmentBuffer
from prefdist.queries.selection import select_queries
from prefdist.reward.fitting import FitConfig, FitStats, RewardFitter
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.rl.buffers import RolloutBatch
from prefdist.rl.policies import make_policy
from prefdist.rl.registry import Learner, RLPreset, make_learner
from prefdist.rl.rollout import (
    EpisodeStats,
    ModelReward,
    RewardSource,
    RolloutCollector,
    TrueReward,
)
from prefdist.runtime.placement import current_node


@dataclass
class Rollout:
    """What one worker rollout yields: the learner's batch (r̂ only) and, kept apart, what
    the query side and metrics need."""

    batch: RolloutBatch
    segments: list[Segment]
    episodes: list[EpisodeStats]
    true_rewards: np.ndarray  # (T, N): metrics only, never given to the learner
    policy_version: int
    reward_version: int
    # The worker's identity() when it rolled out: a new pid tells the driver that the
    # worker's process was restarted (Ray restarts one killed between calls silently).
    worker: dict[str, Any] = field(default_factory=dict)
    # Time in the worker: loading weights and rolling out, and of that r̂ inference. The
    # driver's wait for a round minus the slowest worker's time is transport.
    seconds: float = 0.0
    reward_seconds: float = 0.0


class EnvWorker:
    """Vectorised envs, a policy replica and (unless on the true reward) an r̂ replica."""

    def __init__(self, task: TaskSpec, rl: RLPreset, reward_spec: RewardNetSpec | None,
                 seed: int, worker_index: int = 0) -> None:
        import os

        import torch

        torch.set_num_threads(1)
        self.worker_index = worker_index
        self.node = current_node()
        self.host = os.uname().nodename
        self.pid = os.getpid()
        base = seed + 1000 * worker_index
        self.envs = [make_env(task, seed=base + i) for i in range(rl.n_envs)]
        space_env = self.envs[0]
        self.policy = make_policy(space_env.observation_space, space_env.action_space,
                                  rl.hidden_sizes, rl.log_std_init, seed=seed)
        self.reward = RewardModel(reward_spec, seed=seed) if reward_spec is not None else None
        self._reward_seconds = 0.0  # r̂ inference time of the current rollout
        source: RewardSource = (
            TrueReward() if self.reward is None else ModelReward(self._timed_predict)
        )
        self.recorder = SegmentRecorder(rl.n_envs, task.segment_length, hold=False)
        self._segments: list[Segment] = []
        self._true: list[tuple[int, float]] = []
        self.collector = RolloutCollector(self.envs, self.policy, rl.n_steps, source,
                                          on_step=self._on_step,
                                          on_episode_end=self.recorder.episode_end, seed=base)

    def _timed_predict(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        assert self.reward is not None
        started = time.perf_counter()
        try:
            return self.reward.predict(obs, actions)
        finally:
            self._reward_seconds += time.perf_counter() - started

    def _on_step(self, env_index: int, obs: np.ndarray, act: np.ndarray, true_reward: float,
                 render_state: Any) -> None:
        self._true.append((env_index, true_reward))
        seg = self.recorder.record(env_index, obs, act, true_reward, render_state)
        if seg is not None:
            self._segments.append(seg)

    def set_policy_weights(self, weights: Mapping[str, Any]) -> bool:
        return self.policy.set_weights(weights)

    def set_reward_weights(self, weights: Mapping[str, Any]) -> bool:
        return self.reward is not None and self.reward.set_weights(weights)

    def identity(self) -> dict[str, Any]:
        """Where this worker runs (for placement checks and logs)."""
        return {"worker": self.worker_index, "node": self.node, "host": self.host,
                "pid": self.pid}

    def sync_and_rollout(self, policy_weights: Mapping[str, Any],
                         reward_weights: Mapping[str, Any] | None) -> Rollout:
        """Load the newest weights (stale ones are ignored), then roll out: one round trip
        per update when the worker is remote."""
        started = time.perf_counter()
        self.set_policy_weights(policy_weights)
        if reward_weights is not None:
            self.set_reward_weights(reward_weights)
        rollout = self.rollout()
        rollout.seconds = time.perf_counter() - started
        return rollout

    def rollout(self) -> Rollout:
        started = time.perf_counter()
        self._reward_seconds = 0.0
        batch, episodes = self.collector.collect()
        true = np.array([r for _, r in self._true], dtype=np.float32).reshape(
            batch.n_steps, batch.n_envs)
        segments, self._segments, self._true = self._segments, [], []
        return Rollout(batch, segments, episodes, true, self.policy.version,
                       self.reward.version if self.reward is not None else -1,
                       worker=self.identity(), seconds=time.perf_counter() - started,
                       reward_seconds=self._reward_seconds)

    @property
    def total_steps(self) -> int:
        return self.collector.total_steps

    def close(self) -> None:
        for env in self.envs:
            env.close()


class _Role:
    def identity(self) -> dict[str, Any]:
        """Where this role runs: node (Ray node id, or the host name in one process), pid."""
        return {"node": current_node(), "pid": os.getpid()}


class LearnerRole(_Role):
    """Owns the policy and its optimiser; every update bumps the weights' version."""

    def __init__(self, observation_space: Any, action_space: Any, rl: RLPreset,
                 seed: int) -> None:
        from dataclasses import replace

        self.policy = make_policy(observation_space, action_space, rl.hidden_sizes,
                                  rl.log_std_init, seed=seed)
        self.learner: Learner = make_learner(self.policy, replace(rl.learner, seed=seed))

    def update(self, batch: RolloutBatch) -> dict[str, float]:
        return self.learner.update(batch)

    def weights(self) -> dict[str, Any]:
        return self.policy.get_weights()

    def state_dict(self) -> dict[str, Any]:
        """For a checkpoint: policy (with its observation normaliser and version), optimiser,
        return scaler, minibatch RNG and update count. A copy, so later updates leave it be."""
        return copy.deepcopy(self.learner.state_dict())

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.learner.load_state_dict(dict(state))


# The continuous fitter's rounds aim at this length (see RewardModelRole.start_fitting).
MAX_ROUND_SECONDS = 0.5


@dataclass
class RewardRoleConfig:
    fit: FitConfig = field(default_factory=FitConfig)
    buffer_capacity: int = 2000
    oversample: int = 10
    selection: str = "disagreement"
    # r̂ normalisation is refreshed on this many of the buffer's most recent steps.
    norm_steps: int = 20_000
    # How long a labeller holds a leased query, and how many labellers answer each query
    # (more than 1 for agreement statistics).
    lease_seconds: float = 60.0
    labels_per_query: int = 1


class RewardModelRole(_Role):
    """Fits the ensemble on labels as they arrive, selects queries, publishes r̂.

    It owns the label store and the query queue. With an ``oracle`` it is also the run's
    in-process label source (:meth:`drain_oracle`). :meth:`start_fitting` fits continuously
    on a thread of its own, the paper's third process, wherever the role is placed.
    """

    def __init__(self, spec: RewardNetSpec, config: RewardRoleConfig, schedule: LabelSchedule,
                 store_path: str, seed: int, oracle: SyntheticOracle | None = None) -> None:
        import torch

        torch.set_num_threads(1)
        self.config = config
        self.schedule = schedule
        self.model = RewardModel(spec, seed=seed)
        self.fitter = RewardFitter(self.model, config.fit, seed=seed)
        self.buffer = SegmentBuffer(config.buffer_capacity)
        store = LabelStore(store_path)
        self.queue = QueryQueue(store, lease_seconds=config.lease_seconds,
                                on_label=self._on_label,
                                labels_per_query=config.labels_per_query)
        self.store = store
        self.labeller = OracleLabeller(self.queue, oracle, store) if oracle else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rng = np.random.default_rng(seed)
        self._lock = threading.Lock()  # fitting vs publishing vs new labels
        self._asked: set[frozenset[str]] = set()
        # Store seqs of the labels taken in (incomparable ones too), so a resume can tell
        # which stored labels arrived after its checkpoint.
        self._label_seqs: set[int] = set()
        self._incoming: deque[ComparisonRecord] = deque()
        self.last_fit: FitStats | None = None
        self.spec = spec
        self._host: Any = None  # the gRPC services, once serve() started them
        self._renderer: Any = None
        self._clip_store: Any = None
        self._published: Any = None
        self._board: Any = None
        # The latest weights, readable without waiting for a fit round (which holds _lock
        # and, for the Atari CNN, may take seconds): env workers must not stall on it.
        self._snapshot_lock = threading.Lock()
        self._snapshot = self.model.get_weights()

    # -- public services ---------------------------------------------------------------------
    def serve(self, server: Any, tokens: Any, task: Any, run_status: Mapping[str, Any],
              clips: Mapping[str, Any] | None = None) -> str:
        """Serve LabelingService, RewardModelService and TrainerService from this process,
        which owns the queue and the model, so no call crosses a process boundary. Returns
        the address bound. ``server`` is a ServerConfig, ``tokens`` a TokenTable and ``task``
        a TaskDescription (:mod:`prefdist.services`). With ``clips`` (``root``: the clip
        store's directory, ``spec``: the TaskSpec, ``depth``: queries to keep rendered
        ahead, ``settings``: RenderSettings, ``fps``: display rate, ``max_bytes`` and
        ``keep_labelled``: the clip store's retention, ``side_by_side``: composites too,
        ``codecs``, ``workers``: render-worker handles to draw on) a renderer thread
        renders the offered queries' clips, so that labeller-role callers can label."""
        from prefdist.services.labeling import LabelingServicer
        from prefdist.services.reward_model import PublishedModel, RewardModelServicer
        from prefdist.services.server import ServiceHost
        from prefdist.services.trainer import RunStatusBoard, TrainerServicer

        if self._host is not None:
            return str(self._host.address)
        self._published = PublishedModel(self.spec)
        self._board = RunStatusBoard()
        self._board.update(**run_status)
        with self._lock:
            if self.model.version > 0:
                self._publish()
        clip_store, reason = None, "this run renders no clips (started without --feedback human)"
        if clips is not None:
            clip_store, reason = self._start_renderer(clips)
        self._host = ServiceHost([
            LabelingServicer(self.queue, tokens, task, clips=clip_store,
                             no_clips_reason=reason),
            RewardModelServicer(self._published, tokens),
            TrainerServicer(self._board, tokens),
        ], server)
        return str(self._host.address)

    def _start_renderer(self, clips: Mapping[str, Any]) -> tuple[Any, str]:
        """The clip store and its renderer thread; (None, why) if clips cannot be rendered
        here (then only oracle-role callers can label, and labellers are told why)."""
        from prefdist.render.clip_store import DEFAULT_MAX_BYTES, ClipStore
        from prefdist.render.encode import DEFAULT_DISPLAY_FPS
        from prefdist.render.frames import DEFAULT_RENDER_SETTINGS
        from prefdist.render.renderer import ClipRenderer

        store = ClipStore(clips["root"], max_bytes=clips.get("max_bytes", DEFAULT_MAX_BYTES),
                          keep_labelled=bool(clips.get("keep_labelled", False)))
        renderer = ClipRenderer(self.store, store, clips["spec"], self.queue,
                                depth=int(clips.get("depth", 4)),
                                settings=clips.get("settings", DEFAULT_RENDER_SETTINGS),
                                display_fps=float(clips.get("fps", DEFAULT_DISPLAY_FPS)),
                                codecs=tuple(clips.get("codecs", ("VP80", "VP90"))),
                                workers=clips.get("workers", ()),
                                side_by_side=bool(clips.get("side_by_side", False)))
        if not renderer.check():
            renderer.close()
            store.close()
            return None, str(renderer.error)
        renderer.start()
        self._renderer, self._clip_store = renderer, store
        return store, ""

    def _publish(self) -> None:
        """Hand the latest snapshot to the RewardModelService (the caller holds the lock)."""
        if self._published is None:
            return
        fit = self.last_fit
        accuracy = float(np.mean(fit.val_accuracy)) if fit and fit.val_accuracy else math.nan
        self._published.publish(self.weights(), self.fitter.data.total, accuracy)

    def report(self, run_status: Mapping[str, Any]) -> None:
        """The driver's view of the run, for TrainerService."""
        if self._board is None:
            return
        own = self.status()
        self._board.update(**run_status, labels=own["labels"],
                           reward_model_version=own["reward_version"],
                           heldout_accuracy=own["heldout_accuracy"],
                           labels_per_second=own["labels_per_second"],
                           queries_pending=own["queries_pending"])

    # -- segments and queries -------------------------------------------------------------
    def add_segments(self, segments: list[Segment]) -> None:
        self.buffer.extend(segments)

    def request_labels(self, env_steps: int) -> int:
        """Offer as many new queries as the schedule owes; returns how many."""
        owed = self.schedule.owed(env_steps, self.queue.offered)
        if owed <= 0 or len(self.buffer) < 2:
            return 0
        with self._lock:
            pairs = select_queries(self.model, self.buffer, owed, self.rng,
                                   oversample=self.config.oversample,
                                   method=self.config.selection, exclude=self._asked)
        for pair in pairs:
            self._asked.add(frozenset((pair.left_id, pair.right_id)))
            self.queue.offer(self.buffer.get(pair.left_id), self.buffer.get(pair.right_id),
                             pair.disagreement)
        return len(pairs)

    def _on_label(self, record: ComparisonRecord) -> None:
        """Called by the queue's writer thread once a label is durable. Only queued here: the
        fitting thread may hold the lock for a whole round, and the label's submitter is
        waiting for its acknowledgement."""
        self._incoming.append(record)

    def _absorb(self) -> None:
        """Take queued labels into the fitter (the caller holds ``self._lock``)."""
        while self._incoming:
            record = self._incoming.popleft()
            self._label_seqs.add(record.seq)
            if record.mu is None:  # incomparable: kept in the store, never trained on
                self.fitter.skipped_incomparable += 1
                continue
            for sid in (record.left_id, record.right_id):
                if not self.fitter.data.has_segment(sid):
                    seg = self.store.get_segment(sid)
                    self.fitter.add_segment(sid, seg.obs, seg.acts, seg.truth.ret)
            self.fitter.add_comparison(record.left_id, record.right_id, record.mu)

    @property
    def labels(self) -> int:
        with self._lock:
            self._absorb()
            return self.fitter.data.total

    # -- fitting and publishing -------------------------------------------------------------
    def fit_round(self, epochs: float = 1.0) -> FitStats | None:
        """One round of fitting over the current labels, then new normalised weights."""
        with self._lock:
            self._absorb()
            if len(self.fitter.data) == 0:
                return None
            stats = self.fitter.train(epochs)
            k = max(1, self.buffer.segment_length)
            ids = self.buffer.ids()[-math.ceil(self.config.norm_steps / k):]
            if ids:
                obs, acts = self.buffer.arrays(ids)
                flat_obs = obs.reshape(-1, *obs.shape[2:])[-self.config.norm_steps:]
                flat_acts = acts.reshape(-1, *acts.shape[2:])[-self.config.norm_steps:]
                self.model.update_normalisation(flat_obs, flat_acts, reset=True)
            self.model.version += 1
            self.last_fit = stats
            self._take_snapshot()
            self._publish()
            return stats

    def _take_snapshot(self) -> None:
        snapshot = self.model.get_weights()
        with self._snapshot_lock:
            self._snapshot = snapshot

    def weights(self) -> dict[str, Any]:
        """The latest published weights (at once, even while a fit round runs)."""
        with self._snapshot_lock:
            return self._snapshot

    def ingest(self, segments: list[Segment], env_steps: int, fit_rounds: int = 0,
               epochs: float = 1.0, run_status: Mapping[str, Any] | None = None
               ) -> dict[str, Any]:
        """After a rollout, in order: take the driver's run status (for TrainerService),
        keep the rollout's segments, offer the queries now owed, let the in-process oracle
        answer them, optionally fit; returns :meth:`status`. One call, so a remote reward
        model sees the steps in this order (actor calls may interleave)."""
        if run_status is not None:
            self.report(run_status)
        self.add_segments(segments)
        self.request_labels(env_steps)
        self.drain_oracle()
        for _ in range(fit_rounds):
            self.fit_round(epochs)
        return self.status()

    def drain_oracle(self) -> int:
        return self.labeller.drain() if self.labeller is not None else 0

    def status(self) -> dict[str, Any]:
        """What the driver logs: labels, r̂ version and the latest fit's figures."""
        fit = self.last_fit

        def mean(xs: list[float]) -> float:
            xs = [x for x in xs if not math.isnan(x)]
            return float(np.mean(xs)) if xs else math.nan

        answered = self.queue.statistics()
        return {
            "labels": self.labels,
            "queries_pending": self.queue.pending(),
            "queries_offered": self.queue.offered,
            "labels_answered": answered.labelled,  # incomparable answers too
            "labels_per_second": round(answered.labels_per_second, 3),
            "reward_version": self.model.version,
            "fit_rounds": self.fitter.rounds,
            "heldout_accuracy": mean(fit.val_accuracy) if fit else math.nan,
            "val_train_loss_ratio": mean(fit.loss_ratio) if fit else math.nan,
            "l2": mean(fit.l2) if fit else math.nan,
            **self._renderer_status(),
        }

    def _renderer_status(self) -> dict[str, Any]:
        if self._renderer is None:
            return {}
        s = self._renderer.status()
        return {"clips_rendered": s.clips_rendered, "clip_ms": round(s.mean_ms_per_clip, 1),
                "queries_ready": s.queries_ready, "render_workers": len(set(s.workers))}

    def start_fitting(self, duty_cycle: float = 0.5) -> None:
        """Fit round after round on a background thread, resting between rounds so that
        fitting takes at most ``duty_cycle`` of the wall clock: Python-side work holds the
        GIL, and on two cores an unthrottled fitter would starve env stepping."""
        if self._thread is not None:
            return

        def loop() -> None:
            epochs = 1.0
            while not self._stop.is_set():
                started = time.perf_counter()
                if self.fit_round(epochs) is None:
                    self._stop.wait(0.05)
                    continue
                busy = time.perf_counter() - started
                # A round holds the role's lock (queries, labels, status wait on it): keep
                # it near MAX_ROUND_SECONDS by fitting a fraction of an epoch per round where
                # an epoch is slow (the Atari CNN), whole epochs where it is not.
                epochs = float(np.clip(epochs * MAX_ROUND_SECONDS / max(busy, 1e-3),
                                       0.02, 1.0))
                self._stop.wait(busy * (1.0 - duty_cycle) / duty_cycle)

        self._thread = threading.Thread(target=loop, daemon=True, name="reward-fit")
        self._thread.start()

    def close(self) -> None:
        if self._host is not None:
            self._host.stop()
            self._host = None
        if self._renderer is not None:
            self._renderer.close()
            self._clip_store.close()
            self._renderer = self._clip_store = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self.queue.close()
        self.store.close()

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """For a checkpoint: r̂ weights (with normalisation and version), the fitter's state
        (L2 coefficients, optimiser, RNGs, rounds, each member's bootstrap counts), the
        selection and oracle RNGs, the schedule's position (queries offered), queries still
        unanswered, the pairs already asked and which stored labels are in. Segments are
        not copied: every labelled or offered segment is already durable in the store."""
        with self._lock:
            self._absorb()
            oracle = self.labeller.oracle if self.labeller is not None else None
            return {
                "model": self.model.get_weights(),
                "fitter": self.fitter.state_dict(),
                "label_seqs": sorted(self._label_seqs),
                "offered": self.queue.offered,
                "pending": [asdict(q) for q in self.queue.pending_queries()],
                "asked": sorted(sorted(pair) for pair in self._asked),
                "rng": copy.deepcopy(self.rng.bit_generator.state),
                "oracle_rng": (copy.deepcopy(oracle._rng.bit_generator.state)
                               if oracle is not None else None),
                "last_fit": asdict(self.last_fit) if self.last_fit is not None else None,
            }

    def load_state_dict(self, state: Mapping[str, Any]) -> int:
        """Restore :meth:`state_dict` on a freshly built role over the same label store, then
        take in every stored label the checkpoint lacks (committed after it was written), in
        store order, with fresh bootstrap draws. Returns how many such labels there were."""
        records = self.store.comparisons()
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
            self._asked = {frozenset(pair) for pair in state["asked"]}
            self.rng.bit_generator.state = state["rng"]
            if self.labeller is not None and state.get("oracle_rng") is not None:
                self.labeller.oracle._rng.bit_generator.state = state["oracle_rng"]
            fit = state.get("last_fit")
            self.last_fit = FitStats(**fit) if fit is not None else None
            self._take_snapshot()
        later = [r for r in records if r.seq not in self._label_seqs]
        pending = [Query(**q) for q in state["pending"]]
        pending_ids = {q.id for q in pending}
        answered = {r.query_id for r in records}
        # Labels of queries offered after the checkpoint count towards the schedule too.
        self.queue.offered = int(state["offered"]) + sum(
            1 for r in later if r.query_id not in pending_ids)
        self.queue.restore([q for q in pending if q.id not in answered])
        for record in later:
            self._asked.add(frozenset((record.left_id, record.right_id)))
            self._on_label(record)
        with self._lock:
            self._absorb()
        return len(later)


class OracleLabeller:
    """The in-process synthetic oracle: leases from the same queue a gRPC client would."""

    def __init__(self, queue: QueryQueue, oracle: SyntheticOracle, store: LabelStore,
                 labeller: str = "oracle") -> None:
        self.queue, self.oracle, self.store, self.labeller = queue, oracle, store, labeller

    def drain(self) -> int:
        """Answer every pending query; returns how many were answered. All the answers are
        submitted before any is awaited, so they share one group commit."""
        futures = []
        while (lease := self.queue.lease(self.labeller)) is not None:
            query = lease.query
            left = self.store.get_segment(query.left_id)
            right = self.store.get_segment(query.right_id)
            choice = self.oracle.label(left, right)
            futures.append(self.queue.submit_async(query.id, choice, self.labeller,
                                                   uuid.uuid4().hex, "oracle"))
        for future in futures:
            future.result()
        return len(futures)
