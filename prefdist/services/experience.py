"""ExperienceService: trajectories from RL code outside the run, into its segment buffer.

An external agent (``proto/prefdist/v1/experience.proto``) asks :class:`ExperienceSpec` what
the run takes, then streams chunks of exactly-``segment_length`` segments. Each chunk is
decoded and checked in full before anything of it is stored (:func:`decode_chunk`: a
refused chunk is INVALID_ARGUMENT naming the field, e.g. ``segments[2].observations: shape
(25, 4), expected (25, 3)``, and stores nothing). An accepted chunk's id is committed to a
durable :class:`ChunkLedger` (``RUN_DIR/experience.sqlite``) before its segments go to the
run's segment buffer and before it is answered, so a chunk id seen before, also by a server
that was killed and restarted on the same run directory, is answered ``duplicate`` and stores
nothing. The ledger also sums each accepted chunk's ``env_steps``: a run without a learner
of its own (``prefdist serve``) counts its env steps, and its step budget, by it.

Back-pressure: a stream's chunks are taken in one at a time and each is answered once its
segments are in the buffer (which is bounded: the oldest segments make room); the next is
read only then, so beyond :data:`MAX_CHUNKS_IN_FLIGHT` unanswered chunks gRPC's flow control
holds the client's sends.
"""

from __future__ import annotations

import asyncio
import math
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import grpc
import gymnasium as gym
import numpy as np

from prefdist.core.types import Segment, SegmentTruth
from prefdist.services.auth import Identity, Role, TokenTable, caller, requires
from prefdist.services.checks import INT64_MAX, brief
from prefdist.services.convert import dtype_name, space_to_proto, tensor_to_numpy
from prefdist.services.handlers import add_servicer
from prefdist.v1 import common_pb2
from prefdist.v1 import experience_pb2 as pb
from prefdist.v1 import experience_pb2_grpc as pb_grpc

# Who may stream experience: agents, the oracle and admins (labelers may not).
EXPERIENCE_ROLES = (Role.AGENT, Role.ORACLE, Role.ADMIN)
MAX_ID_CHARS = 128  # chunk_id and episode_id
MAX_CHUNK_SEGMENTS = 64
# Chunks a client may have sent and not had answered: the server takes a stream's chunks in
# one at a time, so more only wait in gRPC's buffers.
MAX_CHUNKS_IN_FLIGHT = 4
# A chunk at the most segments stays below this share of the server's message limit.
_MESSAGE_SHARE = 0.8
_FLOAT_DTYPES = frozenset({common_pb2.D_TYPE_FLOAT32, common_pb2.D_TYPE_FLOAT64})
_INTEGER_DTYPES = frozenset({common_pb2.D_TYPE_UINT8, common_pb2.D_TYPE_INT32,
                             common_pb2.D_TYPE_INT64})
_DTYPE_OF = {np.dtype(np.float32): common_pb2.D_TYPE_FLOAT32,
             np.dtype(np.float64): common_pb2.D_TYPE_FLOAT64,
             np.dtype(np.uint8): common_pb2.D_TYPE_UINT8,
             np.dtype(np.int32): common_pb2.D_TYPE_INT32,
             np.dtype(np.int64): common_pb2.D_TYPE_INT64}


@dataclass(frozen=True)
class RenderKey:
    """One per-step render-state array: its key, per-step shape and element type."""

    key: str
    shape: tuple[int, ...]
    dtype: np.dtype


@dataclass(frozen=True)
class ExperienceSpec:
    """What a run takes (GetExperienceSpecResponse)."""

    task: str
    env_id: str
    obs_space: gym.Space
    act_space: gym.Space
    segment_length: int
    render_state: tuple[RenderKey, ...]
    true_rewards_required: bool
    oracle_reward: str
    max_chunk_segments: int = MAX_CHUNK_SEGMENTS
    max_chunks_in_flight: int = MAX_CHUNKS_IN_FLIGHT

    def to_proto(self) -> pb.GetExperienceSpecResponse:
        return pb.GetExperienceSpecResponse(
            task=self.task, env_id=self.env_id,
            observation_space=space_to_proto(self.obs_space),
            action_space=space_to_proto(self.act_space),
            segment_length=self.segment_length,
            render_state=[pb.RenderStateKey(key=k.key, shape=list(k.shape),
                                            dtype=_DTYPE_OF[np.dtype(k.dtype)])
                          for k in self.render_state],
            true_rewards_required=self.true_rewards_required,
            max_chunk_segments=self.max_chunk_segments,
            max_chunks_in_flight=self.max_chunks_in_flight,
            oracle_reward=self.oracle_reward)


def segment_bytes(spec: ExperienceSpec) -> int:
    """About how many bytes one segment takes on the wire at most (floats as float64)."""
    def size(shape: tuple[int, ...], dtype: np.dtype) -> int:
        return math.prod(shape) * (8 if dtype.kind == "f" else dtype.itemsize)

    def space_size(space: gym.Space) -> int:
        if isinstance(space, gym.spaces.Discrete):
            return 8
        return size(tuple(space.shape), np.dtype(space.dtype))

    per_step = space_size(spec.obs_space) + space_size(spec.act_space) + 8  # + true reward
    per_step += sum(size(k.shape, np.dtype(k.dtype)) for k in spec.render_state)
    return spec.segment_length * per_step + 1024


def chunk_limit(spec: ExperienceSpec, max_message_bytes: int) -> int:
    """The most segments a chunk may hold so that it fits the server's message limit."""
    fits = int(max_message_bytes * _MESSAGE_SHARE) // segment_bytes(spec)
    return max(1, min(MAX_CHUNK_SEGMENTS, fits))


# -- checks ------------------------------------------------------------------------------------

def _shape_text(shape: Sequence[int]) -> str:
    return "(" + ", ".join(str(d) for d in shape) + (",)" if len(shape) == 1 else ")")


def _tensor(message: common_pb2.Tensor, where: str, shape: tuple[int, ...],
            dtypes: frozenset[int], what: str) -> np.ndarray:
    """The array of ``message`` with exactly ``shape`` and a dtype in ``dtypes`` (``what``
    names them for the message), finite if it is float."""
    if tuple(message.shape) != shape:
        raise ValueError(f"{where}: shape {_shape_text(message.shape)}, expected "
                         f"{_shape_text(shape)}")
    if message.dtype not in dtypes:
        raise ValueError(f"{where}: dtype {dtype_name(message.dtype)}, expected {what}")
    array = tensor_to_numpy(message, where)
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise ValueError(f"{where}: holds non-finite values (NaN or infinity) at "
                         f"{int(np.count_nonzero(~np.isfinite(array)))} of {array.size} "
                         "elements")
    return array


def _space_array(message: common_pb2.Tensor, where: str, space: gym.Space,
                 length: int) -> np.ndarray:
    """Observations or actions of ``space`` for ``length`` steps, as the space's dtype."""
    if isinstance(space, gym.spaces.Discrete):
        array = _tensor(message, where, (length,), _INTEGER_DTYPES,
                        "integers (D_TYPE_INT64 or D_TYPE_INT32) for a Discrete space")
        low, high = int(space.start), int(space.start + space.n) - 1
        if array.size and (array.min() < low or array.max() > high):
            raise ValueError(f"{where}: values from {array.min()} to {array.max()}, expected "
                             f"[{low}, {high}] for the Discrete({space.n}) space")
        return array.astype(np.int64)
    assert isinstance(space, gym.spaces.Box)
    dtype = np.dtype(space.dtype)
    if dtype.kind == "f":
        array = _tensor(message, where, (length, *space.shape), _FLOAT_DTYPES,
                        "D_TYPE_FLOAT32 or D_TYPE_FLOAT64")
    else:
        wire = _DTYPE_OF[dtype]
        array = _tensor(message, where, (length, *space.shape), frozenset({wire}),
                        dtype_name(wire))
    return array.astype(dtype, copy=False)


def _actions_in_bounds(acts: np.ndarray, where: str, space: gym.Space) -> None:
    if not isinstance(space, gym.spaces.Box) or np.dtype(space.dtype).kind != "f":
        return
    slack = 1e-5 * (1.0 + np.abs(np.where(np.isfinite(space.high), space.high, 0.0)))
    if np.any(acts > space.high + slack) or np.any(acts < space.low - slack):
        raise ValueError(f"{where}: values from {acts.min():.4g} to {acts.max():.4g} lie "
                         f"outside the action space's bounds [{space.low.min():.4g}, "
                         f"{space.high.max():.4g}]; send the actions as executed, clipped "
                         "to the space")


def _check_id(value: str, where: str) -> None:
    if not value:
        raise ValueError(f"{where}: empty; give 1 to {MAX_ID_CHARS} characters")
    if len(value) > MAX_ID_CHARS:
        raise ValueError(f"{where}: {brief(value)} is longer than {MAX_ID_CHARS} characters")


def decode_chunk(spec: ExperienceSpec, chunk: pb.ExperienceChunk, who: Identity
                 ) -> list[Segment]:
    """The chunk's segments, each checked against ``spec`` (see the module docstring);
    ValueError naming the field for anything the proto refuses. ``who``: the caller (only
    oracle-role callers may send true rewards)."""
    _check_id(chunk.chunk_id, "chunk_id")
    if chunk.task != spec.task:
        raise ValueError(f"task: {brief(chunk.task)}, but this run's task is {spec.task!r} "
                         f"({spec.env_id}); send experience for it, or to the run of yours")
    if len(chunk.segments) > spec.max_chunk_segments:
        raise ValueError(f"segments: {len(chunk.segments)} segments, more than the "
                         f"max_chunk_segments of {spec.max_chunk_segments}; split the chunk")
    k = spec.segment_length
    held = k * len(chunk.segments)
    if chunk.env_steps > INT64_MAX:
        raise ValueError(f"env_steps: {chunk.env_steps} is beyond int64")
    if chunk.env_steps < held:
        raise ValueError(f"env_steps: {chunk.env_steps}, fewer than the {held} steps its "
                         f"{len(chunk.segments)} segments hold; count every env step taken "
                         "since the previous chunk")
    keys = {r.key: r for r in spec.render_state}
    segments = []
    for i, message in enumerate(chunk.segments):
        where = f"segments[{i}]"
        _check_id(message.episode_id, f"{where}.episode_id")
        if message.start_step > INT64_MAX or message.policy_version > INT64_MAX:
            raise ValueError(f"{where}.start_step and .policy_version must be within int64")
        obs = _space_array(message.observations, f"{where}.observations", spec.obs_space, k)
        acts = _space_array(message.actions, f"{where}.actions", spec.act_space, k)
        _actions_in_bounds(acts, f"{where}.actions", spec.act_space)
        missing = sorted(set(keys) - set(message.render_state))
        if missing:
            raise ValueError(f"{where}.render_state: lacks {', '.join(map(repr, missing))}; "
                             f"this run's renderer needs {sorted(keys)} per step")
        unknown = sorted(set(message.render_state) - set(keys))
        if unknown:
            raise ValueError(f"{where}.render_state: unknown key {brief(unknown[0])}; this "
                             f"run takes {sorted(keys) or 'none'}")
        render = {}
        for key, r in keys.items():
            dtype = np.dtype(r.dtype)
            allowed = (_FLOAT_DTYPES if dtype.kind == "f" else frozenset({_DTYPE_OF[dtype]}))
            render[key] = _tensor(message.render_state[key], f"{where}.render_state[{key!r}]",
                                  (k, *r.shape), allowed,
                                  " or ".join(sorted(dtype_name(d) for d in allowed))
                                  ).astype(dtype, copy=False)
        if message.HasField("true_rewards"):
            if who.role != Role.ORACLE:
                raise ValueError(f"{where}.true_rewards: only oracle-role callers may send "
                                 f"true rewards; {brief(who.labeler)} has the "
                                 f"{who.role.name.lower()} role")
            rewards = _tensor(message.true_rewards, f"{where}.true_rewards", (k,),
                              _FLOAT_DTYPES, "D_TYPE_FLOAT32 or D_TYPE_FLOAT64")
        elif spec.true_rewards_required:
            raise ValueError(f"{where}.true_rewards: missing; this run is labeled by its "
                             "in-process synthetic oracle, which judges by them: send the "
                             f"task's {spec.oracle_reward!r} reward with an oracle-role token")
        else:
            rewards = np.zeros(k, dtype=np.float32)
        segments.append(Segment(
            obs=obs, acts=acts,
            truth=SegmentTruth(rewards=rewards.astype(np.float32), render_state=render),
            info={"source": "external", "episode_id": message.episode_id,
                  "start_step": int(message.start_step),
                  "policy_version": int(message.policy_version),
                  "agent": who.labeler}))
    return segments


# -- the ledger --------------------------------------------------------------------------------

_SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS chunks (
    chunk_id TEXT PRIMARY KEY,
    env_steps INTEGER NOT NULL,
    segments INTEGER NOT NULL,
    caller TEXT NOT NULL,
    created_at REAL NOT NULL
)
"""


class ChunkLedger:
    """The ids of every accepted chunk, durable before a chunk is answered, and the env
    steps they count (``RUN_DIR/experience.sqlite``, apart from the label store).
    Thread-safe."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        try:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")  # a commit is on disk when answered
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version not in (0, _SCHEMA_VERSION):
                raise ValueError(f"{self.path} has experience-ledger schema {version}; this "
                                 f"prefdist reads schema {_SCHEMA_VERSION}")
            self._db.execute(_SCHEMA)
            self._db.execute(f"PRAGMA user_version={_SCHEMA_VERSION}")
            steps, chunks, segments = self._db.execute(
                "SELECT COALESCE(SUM(env_steps), 0), COUNT(*), COALESCE(SUM(segments), 0) "
                "FROM chunks").fetchone()
        except (sqlite3.DatabaseError, ValueError) as e:
            self._db.close()
            raise ValueError(f"cannot open the experience ledger {self.path}: {e}") from None
        self.env_steps, self.chunks, self.segments = int(steps), int(chunks), int(segments)

    def seen(self, chunk_id: str) -> bool:
        with self._lock:
            return self._db.execute("SELECT 1 FROM chunks WHERE chunk_id = ?",
                                    (chunk_id,)).fetchone() is not None

    def record(self, chunk_id: str, env_steps: int, segments: int, who: str) -> bool:
        """Commit the chunk; False (nothing written) if its id is in the ledger already."""
        with self._lock:
            cursor = self._db.execute(
                "INSERT OR IGNORE INTO chunks (chunk_id, env_steps, segments, caller, "
                "created_at) VALUES (?, ?, ?, ?, ?)",
                (chunk_id, env_steps, segments, who, time.time()))
            if cursor.rowcount != 1:
                return False
            self.env_steps += env_steps
            self.chunks += 1
            self.segments += segments
            return True

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> ChunkLedger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- the servicer ------------------------------------------------------------------------------

class ExperienceServicer(pb_grpc.ExperienceServiceServicer):
    """ExperienceService over ``ledger``; accepted segments go to ``add_segments`` (the
    run's segment buffer, thread-safe). ``version()``: the newest published reward-model
    version. ``total_steps``: the run's step budget in external env steps (None: the run
    has its own learner and counts its own steps); :meth:`finish` ends intake too."""

    name = pb.DESCRIPTOR.services_by_name["ExperienceService"].full_name

    def __init__(self, spec: ExperienceSpec, ledger: ChunkLedger,
                 add_segments: Callable[[list[Segment]], None], tokens: TokenTable,
                 version: Callable[[], int] = lambda: 0,
                 total_steps: int | None = None) -> None:
        self.spec = spec
        self.ledger = ledger
        self.add_segments = add_segments
        self.tokens = tokens
        self.version = version
        self.total_steps = total_steps
        self._finished = False
        self._stopping = False
        self._take_lock = threading.Lock()

    def add_to(self, server: grpc.aio.Server) -> None:
        add_servicer(server, self, pb.DESCRIPTOR.services_by_name["ExperienceService"])

    async def close(self) -> None:
        pass

    def finish(self, stopping: bool = False) -> None:
        """Take no more experience: the run has finished, or (``stopping``) it is stopping
        to be resumed, and clients should come back (UNAVAILABLE rather than
        FAILED_PRECONDITION, and no ``finished`` in the answers)."""
        if stopping:
            self._stopping = True
        else:
            self._finished = True

    @property
    def finished(self) -> bool:
        return self._finished or (self.total_steps is not None
                                  and self.ledger.env_steps >= self.total_steps)

    def _take(self, chunk: pb.ExperienceChunk, segments: list[Segment], who: str) -> bool:
        """Commit the chunk to the ledger, then hand its segments on; False for a chunk
        whose id is in the ledger already (nothing stored). Serialised, so that the ledger's
        order is the buffer's."""
        with self._take_lock:
            if not self.ledger.record(chunk.chunk_id, int(chunk.env_steps), len(segments),
                                      who):
                return False
            if segments:
                self.add_segments(segments)
            return True

    def _response(self, chunk_id: str, duplicate: bool, stored: int
                  ) -> pb.StreamExperienceResponse:
        return pb.StreamExperienceResponse(
            chunk_id=chunk_id, duplicate=duplicate, segments_stored=stored,
            run_env_steps=self.ledger.env_steps, reward_model_version=int(self.version()),
            finished=self.finished)

    @requires(*EXPERIENCE_ROLES)
    async def GetExperienceSpec(self, request: pb.GetExperienceSpecRequest,
                                context: grpc.aio.ServicerContext
                                ) -> pb.GetExperienceSpecResponse:
        return self.spec.to_proto()

    @requires(*EXPERIENCE_ROLES)
    async def StreamExperience(self, request_iterator, context: grpc.aio.ServicerContext):
        who = caller()
        async for request in request_iterator:
            chunk = request.chunk
            try:  # off the loop: a chunk of frames takes a while to decode
                segments = await asyncio.to_thread(decode_chunk, self.spec, chunk, who)
            except ValueError as e:
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
            if await asyncio.to_thread(self.ledger.seen, chunk.chunk_id):
                yield self._response(chunk.chunk_id, True, 0)
                continue
            if self._stopping and not self.finished:
                await context.abort(grpc.StatusCode.UNAVAILABLE,
                                    "the run is stopping (with a checkpoint) and takes no "
                                    "experience until it is resumed: send the chunk again then")
            if self.finished:
                await context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                    f"the run has finished ({self.ledger.env_steps} env steps"
                                    + (f" of {self.total_steps}" if self.total_steps else "")
                                    + ") and takes no more experience")
            taken = await asyncio.to_thread(self._take, chunk, segments, who.labeler)
            yield self._response(chunk.chunk_id, not taken, len(segments) if taken else 0)


def experience_spec(task_name: str, env_id: str, obs_space: gym.Space, act_space: gym.Space,
                    segment_length: int, render_state: dict[str, np.ndarray],
                    true_rewards_required: bool, oracle_reward: str,
                    max_message_bytes: int) -> ExperienceSpec:
    """The spec of a run whose env's render state at one step is ``render_state``, with the
    most segments per chunk that fit ``max_message_bytes``."""
    keys = tuple(RenderKey(k, tuple(np.shape(v)), np.asarray(v).dtype)
                 for k, v in sorted(render_state.items()))
    odd = [k.key for k in keys if np.dtype(k.dtype) not in _DTYPE_OF]
    if odd:
        raise ValueError(f"render state {odd} has a dtype the wire cannot carry")
    spec = ExperienceSpec(task_name, env_id, obs_space, act_space, segment_length, keys,
                          true_rewards_required, oracle_reward)
    limit = chunk_limit(spec, max_message_bytes)
    return ExperienceSpec(task_name, env_id, obs_space, act_space, segment_length, keys,
                          true_rewards_required, oracle_reward, max_chunk_segments=limit)
