"""The clip renderer role: clips for the queries labelers are about to see, and no others.

Selection considers many candidate pairs and offers a few (:mod:`prefdist.queries.queue`);
rendering a clip costs a second or more of CPU, so the renderer draws clips only for offered
queries, oldest first (the order labelers lease them in), and only as many as keep
``depth`` queries ready and unleased ahead of the labelers. When both clips of a query are
in the clip store it calls :meth:`QueryQueue.mark_ready`, which lets labeler-role callers
lease it. A clip the store later finds corrupt is dropped there; the store's listener tells
the renderer, which marks the query unready at once (nobody else is handed the broken
clip) and draws the clip again on its next pass, first of all.

A plain class: :meth:`ClipRenderer.start` runs it on a background thread, which wakes on
every queue change; :meth:`ClipRenderer.render_pending` does one pass synchronously (tests,
or a caller with its own loop). The drawing itself happens on render workers, handles of
:class:`prefdist.render.worker.RenderWorker` roles (Ray actors in a Ray run, objects of this
process otherwise, called on the renderer's thread): the missing clips of a query go to
different workers at once. Given none, the renderer makes one in this process.

While a pass draws, :attr:`ClipRenderer.owes_clips` is true: the continuous fitter, which
shares the reward model's process and its cores, rests before its next round until the
clips are drawn (:meth:`prefdist.runtime.continuous_fitter.ContinuousFitter.yield_while`).

If rendering cannot work here (no headless GL for a MuJoCo task) the renderer does not raise
into the run: it records the reason in :attr:`ClipRenderer.error` and
:attr:`ClipRenderer.state` becomes ``"failed"``, for the labeling service to show;
oracle-role labelers need no clips and carry on.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from prefdist.core.calls import Handle, LocalHandle, WorkerLost, gather
from prefdist.core.types import pair_key
from prefdist.render.encode import DEFAULT_DISPLAY_FPS, WEBM_FOURCCS, plan_steps
from prefdist.render.frames import DEFAULT_RENDER_SETTINGS, RenderSettings
from prefdist.render.gl import GLUnavailable
from prefdist.render.worker import RenderWorker

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence

    from prefdist.core.types import Segment
    from prefdist.envs.tasks import TaskSpec
    from prefdist.labels.store import LabelStore
    from prefdist.queries.queue import Query, QueryQueue
    from prefdist.render.clip_store import ClipStore
    from prefdist.render.encode import EncodedClip

log = logging.getLogger(__name__)

# Steps per second for tasks whose env has no dt: Atari v5 steps 4 frames of 60 Hz.
DEFAULT_STEP_RATE = 15.0
DEFAULT_DEPTH = 4
# A query whose clips fail this many times in a row is skipped (a segment missing from the
# label store, render state from another task): one bad query must not stall the others.
MAX_ATTEMPTS = 3


@dataclass(frozen=True)
class RendererStatus:
    """A snapshot for the service's status page."""

    state: str  # "idle" (not started), "running", "stopped" or "failed"
    error: str | None  # why it failed, or the last per-query error
    gl: str | None  # the GL backend in use, for MuJoCo tasks
    clips_rendered: int
    queries_ready: int  # marked ready by this renderer, still pending
    queries_skipped: int  # given up after MAX_ATTEMPTS
    mean_ms_per_clip: float  # render + encode + store, nan before the first clip
    workers: tuple[str, ...]  # the render workers drawn on ("pid P on HOST"); () if none


class ClipRenderer:
    """Renders clips for offered queries and marks them ready (see the module docstring).

    ``labels`` is the run's label store (offered queries' segments are stored there, render
    state included), ``clips`` the clip store the labeling service reads, ``spec`` the task
    (None for tasks whose segments carry recorded frames), ``queue`` the run's query queue.
    ``depth`` is how many ready, unleased queries to keep ahead of the labelers.
    ``step_rate`` overrides the task's steps per second (``1 / spec.dt``). ``workers``:
    render-worker handles to draw on (see the module docstring); none: one in this process.
    ``side_by_side``: also a composite of each query's two clips in one video (stored under
    :func:`prefdist.core.types.pair_key`); the query is ready once all three are.
    """

    def __init__(self, labels: LabelStore, clips: ClipStore, spec: TaskSpec | None,
                 queue: QueryQueue, *, depth: int = DEFAULT_DEPTH,
                 settings: RenderSettings = DEFAULT_RENDER_SETTINGS,
                 display_fps: float = DEFAULT_DISPLAY_FPS, step_rate: float | None = None,
                 codecs: Sequence[str] = WEBM_FOURCCS, poll_seconds: float = 1.0,
                 workers: Sequence[Handle[RenderWorker]] = (), side_by_side: bool = False) -> None:
        if depth < 1:
            raise ValueError(f"render-ahead depth must be at least 1, got {depth}")
        if not display_fps > 0:
            raise ValueError(f"display_fps must be positive, got {display_fps}")
        if step_rate is not None and not step_rate > 0:
            raise ValueError(f"step_rate must be positive or None, got {step_rate}")
        self.labels = labels
        self.clips = clips
        self.spec = spec
        self.queue = queue
        self.depth = depth
        self.settings = settings
        self.display_fps = display_fps
        self.codecs = tuple(codecs)
        self.poll_seconds = poll_seconds
        # Without render workers (a caller with no placement) one draws in this process.
        self.workers = list(workers) or [LocalHandle(RenderWorker(spec, settings))]
        self.side_by_side = side_by_side
        self._next_worker = 0
        self._worker_names: tuple[str, ...] = ()
        self._step_rate = step_rate
        self._checked = False
        self._gl: str | None = None
        self._state = "idle"
        self._error: str | None = None
        self._check_lock = threading.Lock()
        self._pass_lock = threading.Lock()  # one pass (or segment render) at a time
        self._lock = threading.Lock()  # the bookkeeping below, held briefly (status reads it)
        self._ready: dict[str, tuple[str, ...]] = {}  # query id -> its clips' keys
        self._attempts: dict[str, int] = {}
        self._skipped: set[str] = set()
        self._rendered = 0
        self._render_seconds = 0.0
        self._wake = threading.Event()
        self._drawing = threading.Event()  # a pass is drawing clips (owes_clips)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        clips.add_listener(self._on_corrupt)

    # -- status ----------------------------------------------------------------------------
    @property
    def state(self) -> str:
        return self._state

    @property
    def error(self) -> str | None:
        return self._error

    @property
    def owes_clips(self) -> bool:
        """Whether clips are being drawn for offered queries right now (labelers may be
        waiting for them): others sharing this process's cores may hold back meanwhile."""
        return self._drawing.is_set()

    @property
    def available(self) -> bool:
        """False once the renderer found it cannot render here (see :attr:`error`)."""
        return self._state != "failed"

    def status(self) -> RendererStatus:
        pending = {q.id for q in self.queue.pending_queries()}
        with self._lock:
            ready = sum(1 for q in self._ready if q in pending)
            mean = (1000 * self._render_seconds / self._rendered if self._rendered
                    else float("nan"))
            return RendererStatus(self._state, self._error, self._gl, self._rendered, ready,
                                  len(self._skipped), mean, self._worker_names)

    def check(self) -> bool:
        """Make sure rendering can work here (headless GL for MuJoCo tasks); False, with
        :attr:`error` set, if not. Cheap after the first call."""
        with self._check_lock:
            if not self._checked:
                self._checked = True
                self._first_check()
        return self._state != "failed"

    def _first_check(self) -> None:
        try:
            found = gather([w.call(RenderWorker.check) for w in self.workers])
            self._gl = found[0]["gl"]
            self._worker_names = tuple(f"pid {w['pid']} on {w['host']}" for w in found)
            if self._step_rate is None and self.spec is not None:
                dt = self.spec.dt  # makes the env once: after ensure_gl, which must be first
                self._step_rate = 1.0 / dt if dt else None
        except GLUnavailable as e:
            self._fail(f"clips cannot be rendered: {e}")
        except Exception as e:  # the task's env cannot even be made: same outcome
            name = self.spec.name if self.spec is not None else "?"
            self._fail(f"clips cannot be rendered for task {name!r}: {type(e).__name__}: {e}")
        if self._step_rate is None:
            self._step_rate = DEFAULT_STEP_RATE

    def _fail(self, message: str) -> None:
        self._state = "failed"
        self._error = message
        log.error("clip renderer: %s", message)

    # -- one pass --------------------------------------------------------------------------
    def render_pending(self, max_queries: int | None = None) -> int:
        """Render clips for offered queries until ``depth`` are ready ahead (or
        ``max_queries`` have been made ready); returns how many queries were marked ready.
        Also re-renders clips of ready queries that the store dropped as corrupt. Never
        raises for rendering problems: see :attr:`state` and :attr:`error`."""
        if not self.check():
            return 0
        with self._pass_lock, self._owing():
            pending = self.queue.pending_queries()
            self._settle(pending)
            self._repair()
            # Ready queries nobody holds: what labelers can lease without waiting.
            ahead = self.queue.counts(ready_only=True).available
            budget = self.depth - ahead
            if max_queries is not None:
                budget = min(budget, max_queries)
            made_ready = 0
            for query in pending:
                if budget <= 0 or self._stop.is_set() or self._state == "failed":
                    break
                with self._lock:
                    if query.id in self._ready or query.id in self._skipped:
                        continue
                if self._render_query(query):
                    made_ready += 1
                    budget -= 1
            return made_ready

    @contextlib.contextmanager
    def _owing(self) -> Iterator[None]:
        self._drawing.set()
        try:
            yield
        finally:
            self._drawing.clear()

    def _settle(self, pending: list[Query]) -> None:
        """Tell the clip store which clips are needed, and which queries were answered."""
        live = {q.id for q in pending}
        needed = {key for q in pending for key in self._keys(q.left_id, q.right_id)}
        withdrawn = self.queue.withdrawn_ids()
        with self._lock:
            # A query leaves the queue's pending set when it has all its labels, or is
            # withdrawn (replaced by a fresh query): its clips are not a labeled one's.
            done = [qid for qid in self._ready if qid not in live]
            clips = {qid: self._ready.pop(qid) for qid in done}
            labeled = {sid for qid, sids in clips.items() if qid not in withdrawn
                       for sid in sids} - needed
            for qid in [q for q in self._attempts if q not in live]:
                del self._attempts[qid]
            self._skipped &= live
        # Before any put of this pass, so its pruning keeps every pending query's clips.
        self.clips.set_needed(needed)
        if labeled:
            self.clips.mark_labeled(labeled)

    def _keys(self, left_id: str, right_id: str) -> tuple[str, ...]:
        """The clip-store keys of a query's clips: its segments', and its composite's."""
        if self.side_by_side:
            return left_id, right_id, pair_key(left_id, right_id)
        return left_id, right_id

    def _repair(self) -> None:
        """Ready queries whose clip the store dropped (corrupt, or deleted by hand): unready
        them if the listener has not already, draw the clip again and mark them ready. This
        comes before rendering ahead: a labeler may be waiting for exactly this query."""
        with self._lock:
            ready = [(q, s) for q, s in self._ready.items() if q not in self._skipped]
        for qid, keys in ready:
            if any(self.clips.clip_for(key) is None for key in keys):
                self.queue.mark_unready(qid)
                log.info("clip renderer: re-rendering a dropped clip of ready query %s", qid)
                if self._render_missing(qid, keys):
                    self.queue.mark_ready(qid)

    def _render_query(self, query: Query) -> bool:
        keys = self._keys(query.left_id, query.right_id)
        if not self._render_missing(query.id, keys):
            return False
        with self._lock:
            self._ready[query.id] = keys
        self.queue.mark_ready(query.id)
        return True

    def _render_missing(self, query_id: str, keys: tuple[str, ...]) -> bool:
        """Render whichever of the query's clips the store lacks (all three, where a
        composite is asked for: they come from one drawing); False if that failed."""
        try:
            missing = [key for key in keys if self.clips.clip_for(key) is None]
            if self.side_by_side and missing:
                self._render_pair(keys[0], keys[1])
            else:
                self._render_segments(missing)
        except GLUnavailable as e:
            self._fail(f"clips cannot be rendered: {e}")
            return False
        except Exception as e:
            with self._lock:
                attempts = self._attempts.get(query_id, 0) + 1
                self._attempts[query_id] = attempts
                self._error = f"query {query_id}: {type(e).__name__}: {e}"
                if attempts >= MAX_ATTEMPTS:
                    self._skipped.add(query_id)
            if attempts >= MAX_ATTEMPTS:
                log.error("clip renderer: giving up on query %s after %d attempts: %s",
                          query_id, attempts, e)
            else:
                log.warning("clip renderer: query %s failed (attempt %d): %s", query_id,
                            attempts, e)
            return False
        with self._lock:
            self._attempts.pop(query_id, None)
        return True

    def render_segment(self, segment_id: str) -> None:
        """Render one stored segment's clip into the clip store (replacing any)."""
        if not self.check():
            raise RuntimeError(self._error or "the clip renderer cannot render")
        with self._pass_lock:
            self._render_segments([segment_id])

    def _render_segments(self, segment_ids: list[str]) -> None:
        if not segment_ids:
            return
        started = time.perf_counter()
        jobs = [self._job(sid) for sid in segment_ids]
        for sid, clip in zip(segment_ids, self._draw(jobs), strict=True):
            self._put(sid, clip)
        with self._lock:
            self._rendered += len(segment_ids)
            self._render_seconds += time.perf_counter() - started

    def _job(self, segment_id: str) -> tuple[Segment, list[int], float]:
        segment = self.labels.get_segment(segment_id)
        if not segment.truth.render_state:
            raise ValueError(f"segment {segment_id} has no render state; its task cannot be "
                             "shown as a clip")
        steps, fps = plan_steps(len(segment), self._step_rate, self.display_fps)
        return segment, steps, fps

    def _render_pair(self, left_id: str, right_id: str) -> None:
        started = time.perf_counter()
        (left, left_steps, fps), (right, right_steps, _) = self._job(left_id), self._job(right_id)
        args = (left.truth.render_state, right.truth.render_state, (left_steps, right_steps),
                fps, self.codecs)
        clips = self._worker().ask(RenderWorker.render_pair, *args)
        for key, clip in zip(self._keys(left_id, right_id), clips, strict=True):
            self._put(key, clip)
        with self._lock:
            self._rendered += 2  # the composite is not a clip of its own in the figures
            self._render_seconds += time.perf_counter() - started

    def _put(self, key: str, clip: EncodedClip) -> None:
        self.clips.put(key, clip.data, width=clip.width, height=clip.height, fps=clip.fps,
                       frames=clip.frames, media_type=clip.media_type)

    def _worker(self) -> Handle[RenderWorker]:
        """The next render worker, round robin."""
        worker = self.workers[self._next_worker % len(self.workers)]
        self._next_worker += 1
        return worker

    def _draw(self, jobs: list[tuple[Segment, list[int], float]]) -> list[EncodedClip]:
        return gather([self._worker().call(RenderWorker.render, segment.truth.render_state,
                                           steps, fps, self.codecs)
                       for segment, steps, fps in jobs])  # one worker each

    def _on_corrupt(self, segment_ids: list[str]) -> None:  # any thread; must be quick
        dropped = set(segment_ids)
        with self._lock:
            hit = [q for q, segs in self._ready.items() if dropped.intersection(segs)]
        for qid in hit:  # before anyone else leases it with a clip that is gone
            self.queue.mark_unready(qid)
        self._wake.set()  # the next pass's _repair draws the clips again

    def _on_queue_change(self) -> None:  # any thread; must be quick
        self._wake.set()

    # -- background thread -----------------------------------------------------------------
    def start(self) -> None:
        """Render on a background thread until :meth:`stop`. If rendering cannot work here
        the thread is not started and :attr:`state` is ``"failed"``."""
        if self._thread is not None:
            return
        if not self.check():
            return
        self._stop.clear()
        self._state = "running"
        self.queue.subscribe(self._on_queue_change)
        self._thread = threading.Thread(target=self._run, daemon=True, name="clip-renderer")
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._wake.clear()
                try:
                    self.render_pending()
                except Exception as e:  # a bug, or the stores closed under us
                    self._error = f"{type(e).__name__}: {e}"
                    log.exception("clip renderer pass failed")
                if self._state == "failed":
                    return
                # Our own mark_ready wakes us once more; that pass finds nothing to do.
                self._wake.wait(self.poll_seconds)
        finally:
            self._close_workers()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the background thread (after the clip it is drawing, if any)."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        self._wake.set()
        self.queue.unsubscribe(self._on_queue_change)
        thread.join(timeout)
        self._thread = None
        self._stop.clear()  # a later synchronous render_pending works again
        if self._state == "running":
            self._state = "stopped"

    def close(self) -> None:
        """Stop, and free the workers' renderers this thread drew with. The renderer
        thread frees its own as it ends (an in-process worker's GL contexts are current on
        the thread that drew)."""
        self.stop()
        self.clips.remove_listener(self._on_corrupt)
        self._close_workers()

    def _close_workers(self) -> None:
        for worker in self.workers:
            with contextlib.suppress(WorkerLost):  # a lost one has nothing left to free
                worker.ask(RenderWorker.close)
