"""LabelingService: the public gRPC face of a run's query queue.

It adds nothing to the queue's rules (:mod:`prefdist.queries.queue`): it authenticates the
caller, turns requests into queue calls and queue refusals into precise status codes, and
streams clips. Oracle-role callers get true returns and need no clips; labeler and admin
callers are offered only queries whose clips are rendered, from a :class:`ClipSource`.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import functools
import math
import threading
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Protocol

import grpc

from prefdist.core.types import WEBM_MEDIA_TYPES, Choice, ClipMeta, pair_key
from prefdist.labels.store import ComparisonRecord, QueryRecord
from prefdist.queries.queue import (
    AlreadyLabeled,
    Lease,
    LeasedToOther,
    QueryNotFound,
    QueryQueue,
    Submitted,
)
from prefdist.services.auth import LABELING_ROLES, Identity, Role, TokenTable, caller, requires
from prefdist.services.checks import INT64_MAX, brief, duration_seconds, scrub
from prefdist.services.convert import duration, timestamp
from prefdist.services.handlers import add_servicer
from prefdist.services.server import ServerConfig
from prefdist.services.team import LabelerTally, TeamTally
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

CHUNK_BYTES = 64 * 1024
MAX_REQUEST_ID = 128
MAX_LEASE_WAIT_S = 30.0
MAX_PAGE = 1000
DEFAULT_PAGE = 100
POLICY_CLIP_LOOKBACK = 50  # GetPolicyClip looks at this many of the newest queries
_RETRY_AFTER_S = 1.0  # retry_after when no lease's end bounds the wait
_PAGE_TOKEN_PREFIX = "seq:"
_WATCH_COALESCE_S = 0.05
_WATCH_TICK_S = 0.5  # also re-count this often: leases run out without any call


class ClipSource(Protocol):
    """Where rendered clips come from (the renderer's clip store)."""

    def clip_for(self, segment_id: str) -> ClipMeta | None:
        """The clip showing ``segment_id``, or None if it is not rendered."""

    def read(self, clip_id: str) -> tuple[ClipMeta, bytes]:
        """The clip's bytes, checked against its checksum. KeyError for an unknown clip,
        ValueError for one whose stored bytes are corrupt."""


@dataclass(frozen=True)
class TaskDescription:
    name: str
    env_id: str
    instructions: str


def label_message(record: ComparisonRecord) -> pb.Label:
    return pb.Label(seq=record.seq, query_id=record.query_id or "",
                    request_id=record.request_id, choice=int(record.choice),
                    labeler_id=record.labeler, left_segment_id=record.left_id,
                    right_segment_id=record.right_id,
                    create_time=timestamp(record.created_at))


def page_token(after_seq: int) -> str:
    """ListLabels' opaque page token for the labels after store seq ``after_seq``."""
    raw = f"{_PAGE_TOKEN_PREFIX}{after_seq}".encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def parse_page_token(token: str) -> int:
    """The store seq a :func:`page_token` continues after (0 for the empty first-page
    token); ValueError for anything this server did not hand out."""
    if not token:
        return 0
    try:
        raw = base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)).decode("ascii")
    except (binascii.Error, UnicodeDecodeError, ValueError):
        raw = ""
    digits = raw[len(_PAGE_TOKEN_PREFIX):] if raw.startswith(_PAGE_TOKEN_PREFIX) else ""
    # A seq is an int64 of at most 19 digits: the length test keeps int() from parsing (or
    # refusing, past 4,300 digits) a number no store holds.
    if not (digits.isdigit() and len(digits) <= 19) or int(digits) > INT64_MAX or \
            page_token(int(digits)) != token:
        raise ValueError(f"page_token {brief(token)} is malformed: pass the next_page_token "
                         "of an earlier ListLabels response as it was received, or an empty "
                         "page_token for the first page")
    return int(digits)


class LabelingServicer(pb_grpc.LabelingServiceServicer):
    name = pb.DESCRIPTOR.services_by_name["LabelingService"].full_name

    def __init__(self, queue: QueryQueue, tokens: TokenTable, task: TaskDescription,
                 clips: ClipSource | None = None, no_clips_reason: str = "",
                 server_config: ServerConfig | None = None,
                 clip_media_types: Sequence[str] | None = None) -> None:
        """``server_config``: the configuration of the ServiceHost this servicer is added
        to (its defaults when None), for GetServerInfo's limits. ``clip_media_types``: the
        media types ``clips`` may hold (None: any WebM type prefdist writes; none without
        clips)."""
        self.queue = queue
        self.tokens = tokens
        self.task = pb.TaskInfo(name=task.name, env_id=task.env_id,
                                instructions=task.instructions)
        self.clips = clips
        self.no_clips_reason = no_clips_reason or "this run renders no clips"
        self.server_config = server_config or ServerConfig()
        if clips is None:
            self.clip_media_types: list[str] = []
        elif clip_media_types is None:
            self.clip_media_types = list(WEBM_MEDIA_TYPES.values())
        else:
            self.clip_media_types = list(clip_media_types)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changed: asyncio.Event | None = None
        self._closing = False
        # Calls that may wait for a change (LeaseQuery with a wait, WatchQueries), counted on
        # the loop's thread; and whether a wake-up is already scheduled. With nobody waiting
        # a change costs the loop nothing (under load most leases do not wait).
        self._waiters = 0
        self._wake_scheduled = False
        # Commit outcomes waiting to be handed to their handlers on the loop: the queue
        # resolves a whole group commit at once on its thread, and one wake-up of the loop
        # hands over all of them (one per label would cost a syscall and a GIL hand-off each).
        self._outcomes: list[tuple[asyncio.Future[Submitted], Future[Submitted]]] = []
        self._outcomes_lock = threading.Lock()
        self._outcomes_scheduled = False
        self.team = TeamTally(queue.store)

    def add_to(self, server: grpc.aio.Server) -> None:
        add_servicer(server, self, pb.DESCRIPTOR.services_by_name["LabelingService"])
        self._loop = asyncio.get_running_loop()
        self._changed = asyncio.Event()
        self.queue.subscribe(self._on_change)

    async def close(self) -> None:
        self._closing = True
        self.queue.unsubscribe(self._on_change)
        self._wake()

    # -- change notification -----------------------------------------------------------------
    def _on_change(self) -> None:  # any thread
        # A waiter counts itself before it looks at the queue, so a change it could miss
        # sees it counted; a change while a wake-up is scheduled is seen by that wake-up.
        if not self._waiters or self._wake_scheduled:
            return
        loop = self._loop
        if loop is not None and not loop.is_closed():
            self._wake_scheduled = True
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        self._wake_scheduled = False
        event = self._changed
        self._changed = asyncio.Event()
        if event is not None:
            event.set()

    # -- commit outcomes -----------------------------------------------------------------------
    def _outcome_of(self, future: Future[Submitted]) -> asyncio.Future[Submitted]:
        """An asyncio future with ``future``'s outcome (like asyncio.wrap_future, batched)."""
        assert self._loop is not None
        waiter: asyncio.Future[Submitted] = self._loop.create_future()
        future.add_done_callback(functools.partial(self._on_outcome, waiter))
        return waiter

    def _on_outcome(self, waiter: asyncio.Future[Submitted],
                    future: Future[Submitted]) -> None:  # the queue's commit thread
        with self._outcomes_lock:
            self._outcomes.append((waiter, future))
            if self._outcomes_scheduled:
                return
            self._outcomes_scheduled = True
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._hand_over_outcomes)

    def _hand_over_outcomes(self) -> None:  # the loop's thread
        with self._outcomes_lock:
            outcomes, self._outcomes = self._outcomes, []
            self._outcomes_scheduled = False
        for waiter, future in outcomes:
            if waiter.done():  # the handler was cancelled (deadline, client gone)
                continue
            if future.cancelled():
                waiter.cancel()
            elif (error := future.exception()) is not None:
                waiter.set_exception(error)
            else:
                waiter.set_result(future.result())

    async def _wait_for_change(self, timeout: float) -> None:
        event = self._changed
        assert event is not None
        with contextlib.suppress(asyncio.TimeoutError):  # not builtin TimeoutError on 3.10
            await asyncio.wait_for(event.wait(), timeout)

    # -- helpers -----------------------------------------------------------------------------
    @staticmethod
    def _needs_clips(identity: Identity) -> bool:
        return identity.role != Role.ORACLE

    async def _refuse_without_clips(self, identity: Identity,
                                    context: grpc.aio.ServicerContext) -> None:
        if self._needs_clips(identity) and self.clips is None:
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                f"clips are unavailable: {self.no_clips_reason}. Labelers "
                                "need rendered clips; oracle-role tokens need none")

    def _clip(self, segment_id: str, true_return: float | None, steps: int,
              oracle: bool) -> pb.Clip:
        clip = pb.Clip(segment_id=segment_id, steps=steps)
        meta = self.clips.clip_for(segment_id) if self.clips is not None else None
        if meta is not None:
            clip.clip_id = meta.clip_id
            clip.media_type = meta.media_type
            clip.width, clip.height, clip.fps = meta.width, meta.height, meta.fps
            clip.frames, clip.size_bytes, clip.sha256 = meta.frames, meta.size_bytes, meta.sha256
        if oracle and true_return is not None:
            clip.true_return = true_return
        return clip

    def _query_message(self, lease: Lease, identity: Identity) -> pb.LeaseQueryResponse:
        q = lease.query
        oracle = identity.role == Role.ORACLE
        query = pb.Query(query_id=q.id,
                         left=self._clip(q.left_id, q.left_return, q.steps, oracle),
                         right=self._clip(q.right_id, q.right_return, q.steps, oracle),
                         task=self.task, create_time=timestamp(q.created_at))
        composite = self._clip(pair_key(q.left_id, q.right_id), None, q.steps, False)
        if composite.clip_id:
            composite.segment_id = ""  # it shows two
            query.side_by_side.CopyFrom(composite)
        return pb.LeaseQueryResponse(query=query,
                                     lease_expire_time=timestamp(lease.expires_wall))

    def _retry_after(self) -> float:
        """LeaseQueryResponse.retry_after without a query (documented in the proto)."""
        wait = self.queue.seconds_until_a_lease_ends()
        return _RETRY_AFTER_S if wait is None else wait

    # -- RPCs --------------------------------------------------------------------------------
    @requires(*LABELING_ROLES)
    async def LeaseQuery(self, request: pb.LeaseQueryRequest,
                         context: grpc.aio.ServicerContext) -> pb.LeaseQueryResponse:
        identity = caller()
        await self._refuse_without_clips(identity, context)
        try:
            wait = duration_seconds("wait", request.wait) if request.HasField("wait") else 0.0
        except ValueError as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        if wait < 0:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                f"wait must be zero or positive, got {wait} s")
        remaining = context.time_remaining()
        wait = min(wait, MAX_LEASE_WAIT_S)
        if remaining is not None:  # answer (with no query) just before the deadline
            wait = max(0.0, min(wait, remaining - 0.05))
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait
        ready_only = self._needs_clips(identity)
        may_wait = wait > 0
        if may_wait:
            self._waiters += 1  # before the first try: see _on_change
        try:
            while True:
                lease = self.queue.lease(identity.labeler, ready_only=ready_only)
                if lease is not None:
                    return self._query_message(lease, identity)
                left = deadline - loop.time()
                if left <= 0 or self._closing:
                    return pb.LeaseQueryResponse(retry_after=duration(self._retry_after()))
                await self._wait_for_change(left)
        finally:
            if may_wait:
                self._waiters -= 1

    @requires(*LABELING_ROLES)
    async def GetClip(self, request: pb.GetClipRequest, context: grpc.aio.ServicerContext):
        if not request.clip_id:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "clip_id is empty")
        if self.clips is None:
            await context.abort(grpc.StatusCode.NOT_FOUND,
                                f"clip {brief(request.clip_id)} does not exist: "
                                f"{self.no_clips_reason}")
        assert self.clips is not None
        try:
            meta, data = await asyncio.to_thread(self.clips.read, request.clip_id)
        except KeyError:
            await context.abort(grpc.StatusCode.NOT_FOUND,
                                f"clip {brief(request.clip_id)} does not exist (never "
                                "rendered, or pruned)")
        except ValueError as e:
            await context.abort(grpc.StatusCode.DATA_LOSS,
                                f"clip {brief(request.clip_id)} is corrupt on the server "
                                f"({scrub(str(e), request.clip_id)}); it will be re-rendered, "
                                "lease again")
        # The metadata of the bytes read (their checksum), not a second clip_for lookup that
        # may since have changed or gone.
        first = pb.Clip(clip_id=meta.clip_id, segment_id=meta.segment_id,
                        media_type=meta.media_type, width=meta.width, height=meta.height,
                        fps=meta.fps, frames=meta.frames, size_bytes=meta.size_bytes,
                        sha256=meta.sha256)
        for offset in range(0, max(1, len(data)), CHUNK_BYTES):
            yield pb.GetClipResponse(clip=first if offset == 0 else None,
                                     data=data[offset:offset + CHUNK_BYTES], offset=offset)

    @requires(*LABELING_ROLES)
    async def SubmitLabel(self, request: pb.SubmitLabelRequest,
                          context: grpc.aio.ServicerContext) -> pb.SubmitLabelResponse:
        identity = caller()
        code = grpc.StatusCode.INVALID_ARGUMENT
        if not request.query_id:
            await context.abort(code, "query_id is empty")
        if not request.request_id:
            await context.abort(code, "request_id is empty: give each label a unique id "
                                "(a UUID) so that a retry cannot store it twice")
        if len(request.request_id) > MAX_REQUEST_ID:
            await context.abort(code, f"request_id is longer than {MAX_REQUEST_ID} characters")
        if request.choice == pb.CHOICE_UNSPECIFIED:
            await context.abort(code, "choice is CHOICE_UNSPECIFIED: send CHOICE_LEFT, "
                                "CHOICE_RIGHT, CHOICE_TIE or CHOICE_INCOMPARABLE")
        try:
            choice = Choice(request.choice)
        except ValueError:
            await context.abort(code, f"choice {request.choice} is not a known Choice value "
                                "(CHOICE_LEFT, CHOICE_RIGHT, CHOICE_TIE, CHOICE_INCOMPARABLE)")
        source = "oracle" if identity.role == Role.ORACLE else "human"
        try:
            future = self.queue.submit_async(request.query_id, choice, identity.labeler,
                                             request.request_id, source)
            submitted = await self._outcome_of(future)
        except QueryNotFound as e:
            await context.abort(grpc.StatusCode.NOT_FOUND, scrub(str(e), request.query_id))
        except AlreadyLabeled as e:
            await context.abort(grpc.StatusCode.ALREADY_EXISTS, scrub(str(e), request.query_id))
        except LeasedToOther as e:
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                scrub(str(e), request.query_id))
        except ValueError as e:
            await context.abort(code, scrub(str(e), request.query_id, request.request_id))
        except RuntimeError as e:  # the queue closed: the server is going down
            await context.abort(grpc.StatusCode.UNAVAILABLE, f"label not stored: {e}")
        record = submitted.record
        if submitted.duplicate and record.labeler != identity.labeler:
            await context.abort(grpc.StatusCode.ALREADY_EXISTS,
                                f"request id {brief(request.request_id)} was used by another "
                                "labeler; use a fresh id for each label")
        return pb.SubmitLabelResponse(label=label_message(record),
                                      duplicate=submitted.duplicate)

    @requires(*LABELING_ROLES)
    async def ReleaseLease(self, request: pb.ReleaseLeaseRequest,
                           context: grpc.aio.ServicerContext) -> pb.ReleaseLeaseResponse:
        if not request.query_id:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "query_id is empty")
        try:
            released = self.queue.release(request.query_id, caller().labeler)
        except QueryNotFound as e:
            await context.abort(grpc.StatusCode.NOT_FOUND, scrub(str(e), request.query_id))
        except LeasedToOther as e:
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                scrub(str(e), request.query_id))
        return pb.ReleaseLeaseResponse(released=released)

    @requires(*LABELING_ROLES)
    async def WatchQueries(self, request: pb.WatchQueriesRequest,
                           context: grpc.aio.ServicerContext):
        identity = caller()
        await self._refuse_without_clips(identity, context)
        ready_only = self._needs_clips(identity)
        last = None
        self._waiters += 1  # for the stream's life: see _on_change
        try:
            while not self._closing:
                counts = self.queue.counts(identity.labeler, ready_only=ready_only)
                if counts != last:
                    yield pb.WatchQueriesResponse(available=counts.available,
                                                  pending=counts.pending, leased=counts.leased)
                    last = counts
                await self._wait_for_change(_WATCH_TICK_S)
                await asyncio.sleep(_WATCH_COALESCE_S)
        finally:
            self._waiters -= 1
        await context.abort(grpc.StatusCode.UNAVAILABLE, "the server is shutting down")

    @requires(*LABELING_ROLES)
    async def GetStatistics(self, request: pb.GetStatisticsRequest,
                            context: grpc.aio.ServicerContext) -> pb.GetStatisticsResponse:
        identity = caller()
        stats = self.queue.statistics()
        counts = self.queue.counts()
        leases = self.queue.leases_by_labeler()
        tallies = await asyncio.to_thread(self.team.refresh)
        names = set(stats.by_labeler) | set(leases)
        if identity.role != Role.ADMIN:
            names = {identity.labeler}
        response = pb.GetStatisticsResponse(
            pending=counts.pending, leased=counts.leased, labeled=stats.labeled,
            offered=stats.offered, labels_per_second=stats.labels_per_second,
            labels_per_query=self.queue.labels_per_query,
            labelers=[self._labeler_statistics(n, stats.by_labeler.get(n, 0),
                                               leases.get(n, 0), tallies.get(n))
                      for n in sorted(names)])
        if math.isfinite(stats.agreement):  # NaN: no query has several labels (unset)
            response.agreement = stats.agreement
        return response

    @staticmethod
    def _labeler_statistics(name: str, labels: int, leased: int,
                            tally: LabelerTally | None) -> pb.LabelerStatistics:
        entry = pb.LabelerStatistics(labeler_id=name, labels=labels, leased=leased)
        if tally is not None and tally.first_time is not None and tally.last_time is not None:
            entry.first_label_time.CopyFrom(timestamp(tally.first_time))
            entry.last_label_time.CopyFrom(timestamp(tally.last_time))
            entry.labels_per_hour = tally.labels_per_hour
            entry.compared = tally.compared
            if tally.agreement is not None:
                entry.agreement = tally.agreement
        return entry

    @requires()
    async def GetIdentity(self, request: pb.GetIdentityRequest,
                          context: grpc.aio.ServicerContext) -> pb.GetIdentityResponse:
        identity = caller()
        return pb.GetIdentityResponse(labeler_id=identity.labeler, role=int(identity.role))

    @requires(Role.ADMIN)
    async def ListLabels(self, request: pb.ListLabelsRequest,
                         context: grpc.aio.ServicerContext) -> pb.ListLabelsResponse:
        size = request.page_size or DEFAULT_PAGE
        if size > MAX_PAGE:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                f"page_size {size} is above the maximum of {MAX_PAGE}")
        try:
            after = parse_page_token(request.page_token)
        except ValueError as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        # One more than a page: whether there is a next page, without an empty last one.
        records = await asyncio.to_thread(self.queue.store.comparisons,
                                          since_seq=after, limit=size + 1)
        page = records[:size]
        more = len(records) > size
        return pb.ListLabelsResponse(labels=[label_message(r) for r in page],
                                     next_page_token=page_token(page[-1].seq) if more else "")

    @requires()
    async def GetServerInfo(self, request: pb.GetServerInfoRequest,
                            context: grpc.aio.ServicerContext) -> pb.GetServerInfoResponse:
        cfg = self.server_config
        return pb.GetServerInfoResponse(
            max_message_bytes=cfg.max_message_bytes,
            max_concurrent_rpcs=cfg.max_concurrent_rpcs,
            per_token_concurrent_rpcs=cfg.token_share(len(self.tokens)),
            lease_duration=duration(self.queue.lease_seconds),
            clip_chunk_bytes=CHUNK_BYTES, labels_per_query=self.queue.labels_per_query,
            clip_media_types=self.clip_media_types)

    def _newest_rendered(self) -> tuple[QueryRecord, ClipMeta] | None:
        """The newest of the last POLICY_CLIP_LOOKBACK stored queries (answered or not) whose
        left clip is rendered and still stored."""
        assert self.clips is not None
        store = self.queue.store
        recent = store.queries(since_seq=max(0, store.last_query_seq() - POLICY_CLIP_LOOKBACK))
        for query in reversed(recent):
            meta = self.clips.clip_for(query.left_id)
            if meta is not None:
                return query, meta
        return None

    @requires(*LABELING_ROLES)
    async def GetPolicyClip(self, request: pb.GetPolicyClipRequest,
                            context: grpc.aio.ServicerContext) -> pb.GetPolicyClipResponse:
        if self.clips is None:
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                f"clips are unavailable: {self.no_clips_reason}")
        newest = await asyncio.to_thread(self._newest_rendered)
        if newest is None:
            await context.abort(grpc.StatusCode.NOT_FOUND,
                                "no clip is rendered yet: the run has offered no query with "
                                "rendered clips; ask again later")
        query, meta = newest
        clip = pb.Clip(clip_id=meta.clip_id, segment_id=meta.segment_id,
                       media_type=meta.media_type, width=meta.width, height=meta.height,
                       fps=meta.fps, frames=meta.frames, size_bytes=meta.size_bytes,
                       sha256=meta.sha256, steps=query.steps)
        return pb.GetPolicyClipResponse(clip=clip, query_id=query.id,
                                        create_time=timestamp(query.created_at))
