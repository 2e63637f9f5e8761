"""Serving: the public gRPC services and the clips they show, inside the reward-model role.

LabelingService, RewardModelService, TrainerService and ExperienceService run in the reward
model's process, which owns the query queue, the segment buffer and the model, so no call
crosses a process boundary. With clip
settings, a clip renderer draws the offered queries' clips (on render-worker handles) into a
clip store, so that labeler-role callers can label; without, or where clips cannot be drawn
here, only oracle-role callers can, and labelers are told why.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from prefdist.core.calls import Handle
from prefdist.core.types import WEBM_MEDIA_TYPES, Segment
from prefdist.envs.tasks import TaskSpec
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.render.clip_store import ClipStore
from prefdist.render.frames import RenderSettings
from prefdist.render.renderer import ClipRenderer
from prefdist.render.worker import RenderWorker
from prefdist.reward.model import RewardNetSpec
from prefdist.services.auth import TokenChanges, TokenTable
from prefdist.services.experience import ChunkLedger, ExperienceServicer, ExperienceSpec
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.reward_model import PublishedModel, RewardModelServicer
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.services.trainer import LiveFigures, RunStatusBoard, TrainerServicer


@dataclass(frozen=True)
class ClipSettings:
    """What clips a human-feedback run draws and how long it keeps them."""

    root: str  # the clip store's directory (RUN_DIR/clips)
    task: TaskSpec
    render: RenderSettings
    depth: int = 4  # queries kept rendered ahead of the labelers
    fps: float = 30.0  # display rate; a simulator stepping faster is subsampled
    max_bytes: int | None = None  # the clip store's bound (oldest answered pruned first)
    keep_labeled: bool = False
    side_by_side: bool = False  # also both clips of a query in one video
    # VP8 first, else VP9 (the encoder's default order is VP9 first).
    codecs: tuple[str, ...] = ("VP80", "VP90")


@dataclass(frozen=True)
class ExperienceSettings:
    """What ExperienceService takes and where its chunk ledger is."""

    spec: ExperienceSpec
    ledger: str  # RUN_DIR/experience.sqlite
    # The run's step budget in external env steps (a run without a learner: prefdist
    # serve); None: the run counts its own learner's steps.
    total_steps: int | None = None


@dataclass(frozen=True)
class ServeSettings:
    server: ServerConfig
    tokens: TokenTable
    task: TaskDescription
    clips: ClipSettings | None = None  # None: no clips (oracle-role callers only)
    experience: ExperienceSettings | None = None  # None: no ExperienceService


class Serving:
    """The services over ``queue`` and ``store`` (see the module docstring). ``live``:
    TrainerService's figures read on every call (see RunStatusBoard)."""

    def __init__(self, settings: ServeSettings, spec: RewardNetSpec, queue: QueryQueue,
                 store: LabelStore, run_status: Mapping[str, Any],
                 render_workers: Sequence[Handle[RenderWorker]] = (),
                 live: LiveFigures | None = None,
                 add_segments: Callable[[list[Segment]], None] | None = None) -> None:
        """``add_segments``: where ExperienceService's segments go (the segment buffer);
        with ``settings.experience`` it is served."""
        self.published = PublishedModel(spec)
        self.board = RunStatusBoard(live)
        self.board.update(**run_status)
        self.renderer: ClipRenderer | None = None
        self.clip_store: ClipStore | None = None
        reason = "this run renders no clips (started without --feedback human)"
        if settings.clips is not None:
            reason = self._start_renderer(settings.clips, queue, store, render_workers)
        codecs = settings.clips.codecs if settings.clips is not None else ()
        self._servicers = [
            LabelingServicer(queue, settings.tokens, settings.task, clips=self.clip_store,
                             no_clips_reason=reason, server_config=settings.server,
                             clip_media_types=[WEBM_MEDIA_TYPES[c] for c in codecs
                                               if c in WEBM_MEDIA_TYPES]),
            RewardModelServicer(self.published, settings.tokens),
            TrainerServicer(self.board, settings.tokens),
        ]
        self.experience: ExperienceServicer | None = None
        if settings.experience is not None and add_segments is not None:
            given = settings.experience
            self.experience = ExperienceServicer(
                given.spec, ChunkLedger(given.ledger), add_segments, settings.tokens,
                version=lambda: self.published.version, total_steps=given.total_steps)
            self._servicers.append(self.experience)
        self._server = settings.server
        self._tokens = settings.tokens
        self.host: ServiceHost | None = None

    def start(self) -> str:
        """Start serving; returns the address bound."""
        if self.host is None:
            self.host = ServiceHost(self._servicers, self._server)
        return str(self.host.address)

    def _start_renderer(self, clips: ClipSettings, queue: QueryQueue, store: LabelStore,
                        workers: Sequence[Handle[RenderWorker]]) -> str:
        """The clip store and its renderer thread; why not, if clips cannot be drawn here."""
        clip_store = ClipStore(clips.root, max_bytes=clips.max_bytes,
                               keep_labeled=clips.keep_labeled)
        renderer = ClipRenderer(store, clip_store, clips.task, queue, depth=clips.depth,
                                settings=clips.render, display_fps=clips.fps,
                                codecs=clips.codecs, workers=workers,
                                side_by_side=clips.side_by_side)
        if not renderer.check():
            renderer.close()
            clip_store.close()
            return str(renderer.error)
        renderer.start()
        self.renderer, self.clip_store = renderer, clip_store
        return ""

    def update_tokens(self, tokens: TokenTable) -> TokenChanges:
        """Serve with ``tokens`` from now on (a reread token file); open streams of revoked
        tokens end."""
        return self._tokens.update(tokens)

    def publish(self, weights: dict[str, Any], labels: int, heldout_accuracy: float) -> None:
        """New weights for RewardModelService's readers and watchers."""
        self.published.publish(weights, labels, heldout_accuracy)

    def report(self, run_status: Mapping[str, Any]) -> None:
        """The run's figures for TrainerService."""
        self.board.update(**run_status)

    def clips_owed(self) -> bool:
        """Whether the clip renderer is drawing clips for offered queries right now."""
        renderer = self.renderer
        return renderer is not None and renderer.owes_clips

    def renderer_status(self) -> dict[str, Any]:
        if self.renderer is None:
            return {}
        s = self.renderer.status()
        return {"clips_rendered": s.clips_rendered, "clip_ms": round(s.mean_ms_per_clip, 1),
                "queries_ready": s.queries_ready, "render_workers": len(set(s.workers))}

    def experience_status(self) -> dict[str, Any]:
        """External experience taken in: env steps, chunks and segments (the ledger's)."""
        if self.experience is None:
            return {}
        ledger = self.experience.ledger
        return {"external_env_steps": ledger.env_steps, "external_chunks": ledger.chunks,
                "external_segments": ledger.segments}

    def finish_experience(self, stopping: bool = False) -> None:
        if self.experience is not None:
            self.experience.finish(stopping)

    def close(self) -> None:
        if self.host is not None:
            self.host.stop()
            self.host = None
        if self.experience is not None:
            self.experience.ledger.close()
            self.experience = None
        if self.renderer is not None and self.clip_store is not None:
            self.renderer.close()
            self.clip_store.close()
            self.renderer = self.clip_store = None
