"""Ships an external agent's segments into a prefdist run over ExperienceService.

::

    client = ExperienceClient("127.0.0.1:50051", token)
    client.spec.segment_length             # what the run takes (GetExperienceSpec)
    client.put("ep-7", 0, obs, acts, {"state": states})   # one segment, never blocks
    client.count_steps(12)                 # steps no segment holds (an episode's tail)
    client.close(timeout=10)               # flush what is queued

:meth:`ExperienceClient.put` only appends to a bounded local queue; a background thread cuts
the queue into chunks and streams them (StreamExperience), keeping at most the spec's
``max_chunks_in_flight`` chunks unanswered. When the queue is full the oldest segment is
dropped (counted in :attr:`ExperienceStats.dropped`; its steps are still reported, in the
next chunk's ``env_steps``, which is always the steps of the chunk's segments plus those
counted by :meth:`ExperienceClient.count_steps` or dropped since the previous chunk).
A broken stream (server down, restarting) is reconnected with backoff and the unanswered
chunks are sent again under the same ids, which the server answers as duplicates if it
had stored them: nothing is stored twice. A chunk the server
refuses (INVALID_ARGUMENT) is dropped with a logged error instead of being sent forever.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Any

import grpc
import gymnasium as gym
import numpy as np

from prefdist.services.auth import metadata
from prefdist.services.client import MAX_MESSAGE_BYTES, RewardServiceError, open_channel
from prefdist.services.convert import numpy_dtype, numpy_to_tensor, space_from_proto
from prefdist.v1 import experience_pb2 as pb
from prefdist.v1 import experience_pb2_grpc as pb_grpc
from prefdist.v1 import labeling_pb2, labeling_pb2_grpc

log = logging.getLogger(__name__)

# Codes no retry can cure: streaming stops and the client drops what it is given.
_FATAL = frozenset({grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED,
                    grpc.StatusCode.UNIMPLEMENTED, grpc.StatusCode.FAILED_PRECONDITION})
# A chunk's segments may fill at most this much of a message (the rest is framing).
_CHUNK_BYTES = MAX_MESSAGE_BYTES // 2


@dataclass(frozen=True)
class RenderKey:
    """One per-step render-state array the run needs: its key, per-step shape and dtype."""

    key: str
    shape: tuple[int, ...]
    dtype: np.dtype


@dataclass(frozen=True)
class ExperienceSpec:
    """GetExperienceSpec's answer, with Gymnasium spaces and numpy dtypes."""

    task: str
    env_id: str
    observation_space: gym.Space
    action_space: gym.Space
    segment_length: int
    render_state: tuple[RenderKey, ...]
    true_rewards_required: bool
    max_chunk_segments: int
    max_chunks_in_flight: int
    oracle_reward: str

    @classmethod
    def from_proto(cls, m: pb.GetExperienceSpecResponse) -> ExperienceSpec:
        if m.segment_length < 1 or m.max_chunk_segments < 1 or m.max_chunks_in_flight < 1:
            raise ValueError(f"the server's experience spec is unusable: segment_length "
                             f"{m.segment_length}, max_chunk_segments {m.max_chunk_segments}, "
                             f"max_chunks_in_flight {m.max_chunks_in_flight} (each must be "
                             ">= 1)")
        keys = tuple(RenderKey(k.key, tuple(int(d) for d in k.shape), numpy_dtype(k.dtype))
                     for k in m.render_state)
        return cls(m.task, m.env_id, space_from_proto(m.observation_space),
                   space_from_proto(m.action_space), int(m.segment_length), keys,
                   bool(m.true_rewards_required), int(m.max_chunk_segments),
                   int(m.max_chunks_in_flight), m.oracle_reward)


@dataclass(frozen=True)
class ExperienceStats:
    """Counts since the client started. ``sent`` counts chunk sends (a resent chunk again),
    ``acked`` chunks answered, ``duplicates`` those answered as stored before, ``refused``
    chunks dropped after INVALID_ARGUMENT, ``dropped`` segments dropped from a full queue
    (or after streaming stopped), ``reconnects`` streams opened after the first."""

    sent: int = 0
    acked: int = 0
    duplicates: int = 0
    refused: int = 0
    dropped: int = 0
    reconnects: int = 0
    segments_stored: int = 0
    run_env_steps: int = 0
    reward_model_version: int = 0
    finished: bool = False


def _space_dtype(space: gym.Space) -> np.dtype:
    if isinstance(space, gym.spaces.Discrete):
        return np.dtype(np.int64)
    return np.dtype(space.dtype)


class ExperienceClient:
    """Streams segments into a run's segment buffer in the background (module docstring).

    The constructor asks for the run's spec (waiting up to ``wait`` seconds for the server,
    then raising :class:`RewardServiceError`); everything after it is asynchronous.
    ``queue_segments`` bounds the local queue; ``flush_seconds`` is how long a partly full
    chunk (or one that only counts steps) may wait; ``backoff`` is the first and largest
    wait between reconnections, doubling after each failure."""

    def __init__(self, target: str, token: str, tls_ca: str | None = None, *,
                 wait: float = 30.0, queue_segments: int = 1024, flush_seconds: float = 1.0,
                 backoff: tuple[float, float] = (0.5, 10.0)) -> None:
        if queue_segments < 1:
            raise ValueError(f"queue_segments must be >= 1, got {queue_segments}")
        if not 0 < backoff[0] <= backoff[1]:
            raise ValueError(f"backoff must be (first, largest) with 0 < first <= largest, "
                             f"got {backoff}")
        self.target = target
        self.flush_seconds = flush_seconds
        self.backoff = backoff
        self._channel = open_channel(target, tls_ca)
        self._stub = pb_grpc.ExperienceServiceStub(self._channel)
        self._metadata = metadata(token)
        try:
            response = self._stub.GetExperienceSpec(
                pb.GetExperienceSpecRequest(), timeout=wait, metadata=self._metadata,
                wait_for_ready=True)
        except grpc.RpcError as e:
            self._channel.close()
            raise RewardServiceError.from_rpc("GetExperienceSpec", e) from None
        self.spec = ExperienceSpec.from_proto(response)
        self._prefix = uuid.uuid4().hex[:16]  # chunk and episode ids unique across the run
        self._lock = threading.Condition()
        self._queue: collections.deque[_Pending] = collections.deque()
        self._queue_limit = queue_segments
        self._steps = 0  # env steps in no queued segment, not yet in a chunk
        self._unacked: collections.OrderedDict[str, pb.ExperienceChunk] = (
            collections.OrderedDict())
        self._resend: collections.deque[pb.ExperienceChunk] = collections.deque()
        self._seq = 0
        self._due = time.monotonic() + flush_seconds  # when a partial chunk goes anyway
        self._stats = ExperienceStats()
        self._closing = False  # flush what is left, then stop
        self._stop = threading.Event()
        self._dead = False  # streaming stopped for good (fatal error, finished run)
        self._session = 0  # which stream the request iterator belongs to
        self._call: Any = None
        self.last_error: Exception | None = None
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"prefdist-experience-{target}")
        self._thread.start()

    # -- the caller's side (never blocks on the network) -------------------------------------
    def new_id(self, kind: str) -> str:
        """A fresh id for an episode (or anything else) unique to this client."""
        with self._lock:
            self._seq += 1
            return f"{self._prefix}-{kind}{self._seq}"

    def count_steps(self, n: int = 1) -> None:
        """Count ``n`` env steps that no segment holds (an episode's partial tail): the
        run's step count and budget include them. A segment's steps come with it."""
        with self._lock:
            self._steps += n

    def put(self, episode_id: str, start_step: int, observations: Any, actions: Any,
            render_state: Mapping[str, Any], true_rewards: Any | None = None,
            policy_version: int = 0) -> None:
        """Queue one segment of ``segment_length`` steps (arrays with that leading dimension);
        converted to the wire on the background thread. Drops the oldest queued segment if
        the queue is full. ValueError at once for a segment of the wrong length."""
        n = self.spec.segment_length
        for name, arr in (("observations", observations), ("actions", actions)):
            if len(arr) != n:
                raise ValueError(f"{name} has {len(arr)} steps, the run's segments have {n}")
        item = _Pending(episode_id, int(start_step), observations, actions, dict(render_state),
                        true_rewards, int(policy_version))
        with self._lock:
            if self._dead:
                self._stats = replace(self._stats, dropped=self._stats.dropped + 1)
                return
            if len(self._queue) >= self._queue_limit:
                self._queue.popleft()
                self._steps += n  # its steps are still reported
                self._stats = replace(self._stats, dropped=self._stats.dropped + 1)
            self._queue.append(item)
            self._lock.notify_all()

    def role(self, timeout: float = 5.0) -> int | None:
        """The token's role (``labeling_pb2.ROLE_*``) by LabelingService.GetIdentity; None
        where the server does not say (it serves no LabelingService, or cannot be reached)."""
        stub = labeling_pb2_grpc.LabelingServiceStub(self._channel)
        try:
            return stub.GetIdentity(labeling_pb2.GetIdentityRequest(), timeout=timeout,
                                    metadata=self._metadata).role
        except grpc.RpcError:
            return None

    def stats(self) -> ExperienceStats:
        with self._lock:
            return self._stats

    @property
    def queued(self) -> int:
        """Segments waiting in the local queue."""
        with self._lock:
            return len(self._queue)

    @property
    def unacknowledged(self) -> int:
        """Chunks sent (or to be sent again) and not yet answered."""
        with self._lock:
            return len(self._unacked)

    # -- wire format ---------------------------------------------------------------------------
    def _segment_message(self, item: _Pending) -> pb.ExperienceSegment:
        spec = self.spec
        obs = np.asarray(item.observations, dtype=_space_dtype(spec.observation_space))
        acts = np.asarray(item.actions, dtype=_space_dtype(spec.action_space))
        states = {}
        for key in spec.render_state:
            if key.key not in item.render_state:
                raise ValueError(f"segment of episode {item.episode_id} has no render state "
                                 f"{key.key!r}, which the run needs (it has "
                                 f"{sorted(item.render_state)})")
            states[key.key] = numpy_to_tensor(np.asarray(item.render_state[key.key],
                                                         dtype=key.dtype))
        message = pb.ExperienceSegment(
            episode_id=item.episode_id, start_step=item.start_step,
            observations=numpy_to_tensor(obs), actions=numpy_to_tensor(acts),
            render_state=states, policy_version=item.policy_version)
        if item.true_rewards is not None:
            message.true_rewards.CopyFrom(
                numpy_to_tensor(np.asarray(item.true_rewards, dtype=np.float32)))
        return message

    def _take(self) -> tuple[str, list[_Pending], int] | None:
        """The next chunk's id, queued segments and step count, if a chunk is due (lock
        held): the queue holds a chunk's worth, or a partial one waited long enough."""
        pending = bool(self._queue or self._steps)
        due = pending and (len(self._queue) >= self.spec.max_chunk_segments or self._closing
                           or time.monotonic() >= self._due)
        if not due:
            return None
        items = [self._queue.popleft()
                 for _ in range(min(len(self._queue), self.spec.max_chunk_segments))]
        steps, self._steps = self._steps, 0
        self._seq += 1
        self._due = time.monotonic() + self.flush_seconds
        return f"{self._prefix}-c{self._seq}", items, steps

    def _build(self, chunk_id: str, items: list[_Pending], steps: int) -> pb.ExperienceChunk:
        """The chunk of ``items`` (lock not held: converting takes time). Segments that do
        not fit one message go back to the front of the queue."""
        segments: list[pb.ExperienceSegment] = []
        size = dropped = 0
        for i, item in enumerate(items):
            try:
                message = self._segment_message(item)
            except ValueError as e:
                log.error("dropped a segment that cannot be sent: %s", e)
                dropped += 1
                continue
            if segments and size + message.ByteSize() > _CHUNK_BYTES:
                with self._lock:
                    self._queue.extendleft(reversed(items[i:]))
                break
            segments.append(message)
            size += message.ByteSize()
        if dropped:
            with self._lock:
                self._stats = replace(self._stats, dropped=self._stats.dropped + dropped)
        # The dropped segments' steps are reported too: they were taken.
        steps += self.spec.segment_length * (len(segments) + dropped)
        return pb.ExperienceChunk(chunk_id=chunk_id, task=self.spec.task, segments=segments,
                                  env_steps=steps)

    # -- the background thread -----------------------------------------------------------------
    def _requests(self, session: int) -> Iterator[pb.StreamExperienceRequest]:
        """The stream's requests: first the unanswered chunks again, then new ones as the
        in-flight limit allows. Ends when its stream does (or, closing, when all is sent)."""
        while True:
            taken = None
            with self._lock:
                while True:
                    if self._session != session or self._stop.is_set():
                        return
                    if self._resend:
                        chunk = self._resend.popleft()
                        break
                    if len(self._unacked) < self.spec.max_chunks_in_flight:
                        taken = self._take()
                        if taken is not None:
                            break
                    if self._closing and not self._unacked and not self._queue:
                        return  # everything is answered: end the stream
                    timeout = max(0.0, self._due - time.monotonic()) if (
                        self._queue or self._steps) else None
                    self._lock.wait(timeout)
            if taken is not None:
                chunk = self._build(*taken)
            with self._lock:
                if taken is not None:
                    self._unacked[chunk.chunk_id] = chunk
                    if self._session != session:  # the stream broke while it was built
                        self._resend.append(chunk)  # the next stream sends it
                        self._lock.notify_all()
                        return
                self._stats = replace(self._stats, sent=self._stats.sent + 1)
            yield pb.StreamExperienceRequest(chunk=chunk)

    def _run(self) -> None:
        delay = self.backoff[0]
        outage = False
        first = True
        while not self._stop.is_set():
            with self._lock:
                self._session += 1
                session = self._session
                # Resend, in order, whatever the last stream left unanswered.
                self._resend = collections.deque(self._unacked.values())
                if not first:
                    self._stats = replace(self._stats, reconnects=self._stats.reconnects + 1)
            first = False
            answered = 0
            try:
                call = self._stub.StreamExperience(self._requests(session),
                                                   metadata=self._metadata)
                self._call = call
                if self._stop.is_set():
                    call.cancel()
                for response in call:
                    answered += 1
                    self._answered(response)
                    if outage:
                        log.warning("experience stream to %s is back", self.target)
                        outage = False
                    delay = self.backoff[0]
                with self._lock:
                    if self._closing and not (self._unacked or self._queue or self._steps):
                        break
                # The server ended the stream without an error: open another after a wait.
            except grpc.RpcError as e:
                if self._stop.is_set():
                    break
                error = RewardServiceError.from_rpc("StreamExperience", e)
                self.last_error = error
                if error.code == grpc.StatusCode.INVALID_ARGUMENT:
                    self._refused(error)
                    continue  # the rest goes again at once
                if error.code in _FATAL:
                    log.error("stopped streaming experience to %s: %s", self.target, error)
                    self._die()
                    break
                if not outage:
                    log.warning("experience stream to %s broke (%s); reconnecting with "
                                "backoff, %d chunks to resend", self.target, error,
                                self.unacknowledged)
                    outage = True
            except Exception as e:  # a bug must not kill the agent's loop
                if self._stop.is_set():
                    break
                self.last_error = e
                log.exception("experience stream to %s failed", self.target)
                outage = True
            finally:
                with self._lock:
                    self._session += 1  # ends this stream's request iterator
                    self._lock.notify_all()
            if answered:
                delay = self.backoff[0]
            self._stop.wait(delay)
            delay = min(2 * delay, self.backoff[1])

    def _answered(self, response: pb.StreamExperienceResponse) -> None:
        with self._lock:
            chunk = self._unacked.pop(response.chunk_id, None)
            if chunk is None:
                log.warning("the server answered chunk %s, which is not in flight",
                            response.chunk_id)
                return
            s = self._stats
            self._stats = replace(
                s, acked=s.acked + 1, duplicates=s.duplicates + int(response.duplicate),
                segments_stored=s.segments_stored + response.segments_stored,
                run_env_steps=max(s.run_env_steps, response.run_env_steps),
                reward_model_version=max(s.reward_model_version,
                                         response.reward_model_version),
                finished=s.finished or response.finished)
            self._lock.notify_all()
        if response.finished:
            log.warning("the run at %s has reached its step budget: no more experience is "
                        "sent", self.target)
            self._die()

    def _refused(self, error: RewardServiceError) -> None:
        """The stream's first unanswered chunk broke a rule: drop it, keep the rest."""
        with self._lock:
            if not self._unacked:
                log.error("experience stream to %s refused: %s", self.target, error.details)
                return
            chunk_id, chunk = self._unacked.popitem(last=False)
            self._stats = replace(self._stats, refused=self._stats.refused + 1)
            self._lock.notify_all()
        log.error("the server refused experience chunk %s (%d segments, dropped): %s",
                  chunk_id, len(chunk.segments), error.details)

    def _die(self) -> None:
        with self._lock:
            self._dead = True
            lost = len(self._queue) + sum(len(c.segments) for c in self._unacked.values())
            self._queue.clear()
            self._unacked.clear()
            self._steps = 0
            self._stats = replace(self._stats, dropped=self._stats.dropped + lost)
            self._lock.notify_all()

    # -- closing -------------------------------------------------------------------------------
    def flush(self, timeout: float) -> bool:
        """Wait until everything queued so far is answered; False if ``timeout`` ran out."""
        deadline = time.monotonic() + timeout
        with self._lock:
            self._due = time.monotonic()  # send partial chunks now
            self._lock.notify_all()
            while self._queue or self._unacked or self._steps:
                if self._dead:
                    return False
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.05))
                self._due = min(self._due, time.monotonic())
        return True

    def close(self, timeout: float = 10.0) -> bool:
        """Flush for up to ``timeout`` seconds, then stop and close the channel
        (idempotent). Returns whether everything was answered."""
        if self._stop.is_set():
            return True
        with self._lock:
            self._closing = True
            self._lock.notify_all()
        flushed = self.flush(timeout)
        if not flushed:
            with self._lock:
                lost = len(self._queue) + len(self._unacked)
            log.warning("closing the experience stream to %s with %d segments or chunks not "
                        "delivered", self.target, lost)
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        call = self._call
        if call is not None:
            call.cancel()
        self._thread.join(timeout=5.0)
        self._channel.close()
        return flushed

    def __enter__(self) -> ExperienceClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


@dataclass
class _Pending:
    """A queued segment as the caller gave it (converted on the background thread)."""

    episode_id: str
    start_step: int
    observations: Any
    actions: Any
    render_state: dict[str, Any]
    true_rewards: Any | None
    policy_version: int
