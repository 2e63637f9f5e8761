"""Stand-ins shared by several test modules: tiny segments, an in-memory clip source, a
wrapper that records what an env stack returned and a LabelingService that only says who
is calling. Each used to be copied into every module
that needed it; one copy here keeps them from drifting apart."""

from __future__ import annotations

import hashlib
from typing import Any

import gymnasium as gym
import numpy as np

from prefdist.core.types import ClipMeta, Segment, SegmentTruth
from prefdist.services.auth import TokenTable, caller, requires
from prefdist.services.handlers import add_servicer
from prefdist.v1 import labeling_pb2, labeling_pb2_grpc


def fake_segment(sid: str, reward: float = 1.0, steps: int = 3, obs_dim: int = 2) -> Segment:
    """A segment of ``steps`` zero observations (``obs_dim`` wide) and zero 1-d actions whose
    true reward is ``reward`` at every step (a true return of ``steps * reward``), with id
    ``sid``: queues, services and oracles only look at the id and the truth."""
    return Segment(np.zeros((steps, obs_dim), np.float32), np.zeros((steps, 1), np.float32),
                   SegmentTruth(np.full(steps, reward, np.float32)), id=sid)


class MemoryClips:
    """A ClipSource holding random bytes in memory, one clip per segment (clip id
    ``clip-<segment id>``), checked by SHA-256 on read. ``seed`` and the metadata the clips
    claim (size, fps, frames) are the caller's, so each test module keeps its own bytes."""

    def __init__(self, seed: int = 0, width: int = 64, height: int = 48, fps: float = 25.0,
                 frames: int = 3) -> None:
        self.by_segment: dict[str, ClipMeta] = {}
        self.by_clip: dict[str, tuple[ClipMeta, bytes]] = {}
        self._rng = np.random.default_rng(seed)
        self._shape = (width, height, fps, frames)

    def add(self, segment_id: str, size: int = 3000) -> ClipMeta:
        data = self._rng.bytes(size)
        width, height, fps, frames = self._shape
        meta = ClipMeta(clip_id=f"clip-{segment_id}", segment_id=segment_id,
                        media_type='video/webm; codecs="vp8"', width=width, height=height, fps=fps,
                        frames=frames, size_bytes=len(data),
                        sha256=hashlib.sha256(data).hexdigest())
        self.by_segment[segment_id] = meta
        self.by_clip[meta.clip_id] = (meta, data)
        return meta

    def data(self, clip_id: str) -> bytes:
        return self.by_clip[clip_id][1]

    def corrupt(self, clip_id: str) -> None:
        """Flip the first byte, so the next read fails its checksum."""
        meta, data = self.by_clip[clip_id]
        self.by_clip[clip_id] = (meta, bytes([data[0] ^ 0xFF]) + data[1:])

    def clip_for(self, segment_id: str) -> ClipMeta | None:
        return self.by_segment.get(segment_id)

    def read(self, clip_id: str) -> tuple[ClipMeta, bytes]:
        meta, data = self.by_clip[clip_id]  # KeyError for an unknown clip
        if hashlib.sha256(data).hexdigest() != meta.sha256:
            raise ValueError(f"sha256 mismatch for {clip_id}")
        return meta, data


class Spy(gym.Wrapper):
    """Sits just below HideReward and keeps what the stack under it returned last: the raw
    reward and info that HideReward then takes away from the agent."""

    last_reward: float
    last_info: dict[str, Any]

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.last_reward = float(out[1])
        self.last_info = dict(out[4])
        return out

    @classmethod
    def below(cls, env: gym.Env) -> Spy:
        """Put a Spy between ``env`` (the outermost wrapper, HideReward) and what it wraps."""
        spy = cls(env.env)  # type: ignore[attr-defined]
        env.env = spy  # type: ignore[attr-defined]
        return spy


class IdentityOnly(labeling_pb2_grpc.LabelingServiceServicer):
    """A LabelingService that answers only GetIdentity (the caller's id and role, from
    ``tokens``), beside the services a test really serves: what an external agent asks to
    learn whether its token is an oracle's. Every other RPC is UNIMPLEMENTED."""

    name = labeling_pb2.DESCRIPTOR.services_by_name["LabelingService"].full_name

    def __init__(self, tokens: TokenTable) -> None:
        self.tokens = tokens

    def add_to(self, server: Any) -> None:
        add_servicer(server, self, labeling_pb2.DESCRIPTOR.services_by_name["LabelingService"])

    async def close(self) -> None:
        pass

    @requires()
    async def GetIdentity(self, request: labeling_pb2.GetIdentityRequest,
                          context: Any) -> labeling_pb2.GetIdentityResponse:
        identity = caller()
        return labeling_pb2.GetIdentityResponse(labeler_id=identity.labeler,
                                                role=int(identity.role))
