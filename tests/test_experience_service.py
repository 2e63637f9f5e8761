"""ExperienceService over real gRPC on 127.0.0.1: what it takes, what it refuses (with the
field named and nothing stored), who may call it, and idempotent chunks, also across a
reopened ledger."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import grpc
import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.types import Segment
from prefdist.envs.tasks import resolve_task
from prefdist.runtime.builder import experience_settings
from prefdist.runtime.config import RunConfig
from prefdist.runtime.run_dir import RunDir
from prefdist.services.auth import Identity, Role, TokenTable, metadata
from prefdist.services.convert import numpy_to_tensor, space_from_proto
from prefdist.services.experience import (
    ChunkLedger,
    ExperienceServicer,
    decode_chunk,
    experience_spec,
)
from prefdist.services.server import MAX_MESSAGE_BYTES, ServiceHost
from prefdist.v1 import experience_pb2 as pb
from prefdist.v1 import experience_pb2_grpc as pb_grpc

CODE = grpc.StatusCode
TOKENS = {role: f"experience-test-{role.name.lower()}-0123456789" for role in Role}


@dataclasses.dataclass
class Served:
    host: ServiceHost
    servicer: ExperienceServicer
    stored: list[Segment]
    stub: pb_grpc.ExperienceServiceStub
    channel: grpc.Channel

    def close(self) -> None:
        self.channel.close()
        self.host.stop(grace=0)
        self.servicer.ledger.close()


def serve(ledger_path: Path, total_steps: int | None = None) -> Served:
    settings = experience_settings(RunConfig(task="pendulum", feedback="oracle"),
                                   resolve_task("pendulum"), RunDir(ledger_path.parent),
                                   MAX_MESSAGE_BYTES)
    stored: list[Segment] = []
    table = TokenTable({token: Identity(role.name.lower(), role)
                        for role, token in TOKENS.items()})
    servicer = ExperienceServicer(settings.spec, ChunkLedger(ledger_path), stored.extend, table,
                                  total_steps=total_steps)
    host = ServiceHost([servicer])
    channel = grpc.insecure_channel(host.address)
    return Served(host, servicer, stored, pb_grpc.ExperienceServiceStub(channel), channel)


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    s = serve(tmp_path / "experience.sqlite")
    yield s
    s.close()


K = 30  # pendulum's segment length (1.5 s at dt 0.05)


def segment(seed: int = 0, k: int = K, obs_dim: int = 3, rewards: bool = True,
            obs_dtype: type = np.float32, **changes: object) -> pb.ExperienceSegment:
    rng = np.random.default_rng(seed)
    message = pb.ExperienceSegment(
        episode_id=f"ep{seed}", start_step=0,
        observations=numpy_to_tensor(rng.normal(size=(k, obs_dim)).astype(obs_dtype)),
        actions=numpy_to_tensor(rng.uniform(-2, 2, size=(k, 1)).astype(np.float32)),
        render_state={"state": numpy_to_tensor(rng.normal(size=(k, 2)))},
        policy_version=3)
    if rewards:
        message.true_rewards.CopyFrom(numpy_to_tensor(rng.normal(size=k).astype(np.float32)))
    for name, value in changes.items():
        if value is None:
            message.ClearField(name)
        else:
            getattr(message, name).CopyFrom(value)
    return message


def chunk(chunk_id: str, segments: list[pb.ExperienceSegment], env_steps: int | None = None,
          task: str = "pendulum") -> pb.StreamExperienceRequest:
    return pb.StreamExperienceRequest(chunk=pb.ExperienceChunk(
        chunk_id=chunk_id, task=task, segments=segments,
        env_steps=K * len(segments) if env_steps is None else env_steps))


def stream(served: Served, requests: list[pb.StreamExperienceRequest], role: Role = Role.ORACLE
           ) -> list[pb.StreamExperienceResponse]:
    return list(served.stub.StreamExperience(iter(requests), metadata=metadata(TOKENS[role]),
                                             timeout=20))


def refused(served: Served, request: pb.StreamExperienceRequest, role: Role = Role.ORACLE
            ) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as e:
        stream(served, [request], role)
    return e.value.code(), e.value.details()


def test_spec_describes_the_run(served: Served) -> None:
    spec = served.stub.GetExperienceSpec(pb.GetExperienceSpecRequest(),
                                         metadata=metadata(TOKENS[Role.AGENT]), timeout=10)
    assert (spec.task, spec.env_id, spec.segment_length) == ("pendulum", "Pendulum-v1", K)
    assert space_from_proto(spec.observation_space).shape == (3,)
    assert space_from_proto(spec.action_space).shape == (1,)
    assert [(r.key, list(r.shape)) for r in spec.render_state] == [("state", [2])]
    assert spec.true_rewards_required and spec.oracle_reward == "env"
    assert spec.max_chunk_segments == 64 and spec.max_chunks_in_flight >= 1


def test_bad_chunks_are_refused_naming_the_field_and_store_nothing(served: Served) -> None:
    good = segment(1)
    wrong_shape = segment(2, obs_dim=4)
    cases = [
        (chunk("c", [good, wrong_shape]), Role.ORACLE,
         "segments[1].observations: shape (30, 4), expected (30, 3)"),
        (chunk("c", [good, good, segment(3, k=29)]), Role.ORACLE,
         "segments[2].observations: shape (29, 3), expected (30, 3)"),
        (chunk("c", [segment(4, obs_dtype=np.int64)]), Role.ORACLE,
         "segments[0].observations: dtype D_TYPE_INT64, expected D_TYPE_FLOAT32 or"),
        (chunk("c", [segment(5, actions=numpy_to_tensor(np.zeros((K, 1), np.int32)))]),
         Role.ORACLE, "segments[0].actions: dtype D_TYPE_INT32"),
        (chunk("c", [segment(6, actions=numpy_to_tensor(np.full((K, 1), 5.0, np.float32)))]),
         Role.ORACLE, "segments[0].actions: values from 5 to 5 lie outside"),
        (chunk("c", [good], task="CartPole-v1"), Role.ORACLE,
         "task: 'CartPole-v1', but this run's task is 'pendulum'"),
        (chunk("c", [good]), Role.AGENT,
         "segments[0].true_rewards: only oracle-role callers may send true rewards; 'agent' "
         "has the agent role"),
        (chunk("c", [good]), Role.ADMIN, "segments[0].true_rewards: only oracle-role"),
        (chunk("c", [segment(7, rewards=False)]), Role.ORACLE,
         "segments[0].true_rewards: missing"),
        (chunk("c", [good] * 65), Role.ORACLE,
         "segments: 65 segments, more than the max_chunk_segments of 64"),
        (chunk("c", [segment(8, observations=numpy_to_tensor(
            np.full((K, 3), np.nan, np.float32)))]), Role.ORACLE,
         "segments[0].observations: holds non-finite values"),
        (chunk("c", [segment(9, render_state=None)]), Role.ORACLE,
         "segments[0].render_state: lacks 'state'"),
        (chunk("c", [good], env_steps=10), Role.ORACLE, "env_steps: 10, fewer than the 30"),
        (chunk("", [good]), Role.ORACLE, "chunk_id: empty"),
        (chunk("x" * 5000, [good]), Role.ORACLE, "(5000 characters) is longer than 128"),
    ]
    for request, role, expected in cases:
        code, details = refused(served, request, role)
        assert code == CODE.INVALID_ARGUMENT, (expected, code, details)
        assert expected in details, (expected, details)
        assert len(details) < 600  # client strings are echoed cut short
    assert served.stored == [] and served.servicer.ledger.env_steps == 0
    assert served.servicer.ledger.chunks == 0
    # The id of a refused chunk was never taken: the corrected chunk under it is stored.
    (answer,) = stream(served, [chunk("c", [good, good])])
    assert not answer.duplicate and answer.segments_stored == 2 and answer.run_env_steps == 60


def test_labelers_may_not_call(served: Served) -> None:
    md = metadata(TOKENS[Role.LABELER])
    with pytest.raises(grpc.RpcError) as e:
        served.stub.GetExperienceSpec(pb.GetExperienceSpecRequest(), metadata=md, timeout=10)
    assert e.value.code() == CODE.PERMISSION_DENIED
    code, details = refused(served, chunk("c", [segment(1)]), Role.LABELER)
    assert code == CODE.PERMISSION_DENIED and "labeler role" in details
    assert served.stored == []


def test_segments_carry_their_provenance_and_agents_need_no_rewards(served: Served) -> None:
    served.servicer.spec = dataclasses.replace(served.servicer.spec,
                                               true_rewards_required=False)
    (answer,) = stream(served, [chunk("a1", [segment(1, rewards=False)], env_steps=45)],
                       Role.AGENT)
    assert answer.segments_stored == 1 and answer.run_env_steps == 45
    (seg,) = served.stored
    assert dict(seg.info) == {"source": "external", "episode_id": "ep1", "start_step": 0,
                              "policy_version": 3, "agent": "agent"}
    assert seg.obs.dtype == np.float32 and seg.obs.shape == (K, 3)
    assert seg.truth.rewards.shape == (K,) and not seg.truth.rewards.any()
    assert seg.truth.render_state["state"].shape == (K, 2)


def test_duplicate_chunks_store_nothing_also_after_reopening(tmp_path: Path) -> None:
    path = tmp_path / "experience.sqlite"
    first = serve(path)
    try:
        answers = stream(first, [chunk("c1", [segment(1)]), chunk("c2", [segment(2)] * 2),
                                 chunk("c1", [segment(1)])])
        assert [(a.chunk_id, a.duplicate, a.segments_stored) for a in answers] == [
            ("c1", False, 1), ("c2", False, 2), ("c1", True, 0)]
        assert answers[-1].run_env_steps == 90 and len(first.stored) == 3
    finally:
        first.close()
    again = serve(path, total_steps=150)  # as after a restart on the same run directory
    try:
        answers = stream(again, [chunk("c2", [segment(2)] * 2), chunk("c3", [segment(3)] * 2)])
        assert [(a.duplicate, a.segments_stored, a.run_env_steps, a.finished)
                for a in answers] == [(True, 0, 90, False), (False, 2, 150, True)]
        assert len(again.stored) == 2
        # Finished: a chunk seen before is still a duplicate, a new one is refused.
        (answer,) = stream(again, [chunk("c3", [segment(3)] * 2)])
        assert answer.duplicate
        code, details = refused(again, chunk("c4", [segment(4)]))
        assert code == CODE.FAILED_PRECONDITION and "finished (150 env steps of 150)" in details
        assert len(again.stored) == 2 and again.servicer.ledger.chunks == 3
    finally:
        again.close()


def test_a_stopping_run_sends_agents_back_later_and_a_finished_one_away(served: Served
                                                                        ) -> None:
    """A run stopping to be resumed (SIGTERM) answers UNAVAILABLE, which clients retry; only
    a finished run answers FAILED_PRECONDITION, which ends their streaming."""
    served.servicer.finish(stopping=True)
    code, details = refused(served, chunk("s1", [segment(1)]))
    assert code == CODE.UNAVAILABLE and "until it is resumed" in details
    assert not served.stored and served.servicer.ledger.chunks == 0
    served.servicer.finish()
    code, _ = refused(served, chunk("s1", [segment(1)]))
    assert code == CODE.FAILED_PRECONDITION and not served.stored


def test_discrete_actions_must_be_integers_in_the_space() -> None:
    spec = experience_spec("cartpole", "CartPole-v1", gym.spaces.Box(-5, 5, (4,)),
                           gym.spaces.Discrete(2), 5, {}, False, "env", MAX_MESSAGE_BYTES)
    agent = Identity("agent", Role.AGENT)

    def one(actions: np.ndarray) -> pb.ExperienceChunk:
        return pb.ExperienceChunk(chunk_id="d", task="cartpole", env_steps=5, segments=[
            pb.ExperienceSegment(episode_id="e", observations=numpy_to_tensor(
                np.zeros((5, 4), np.float32)), actions=numpy_to_tensor(actions))])

    (seg,) = decode_chunk(spec, one(np.array([0, 1, 1, 0, 1], np.int32)), agent)
    assert seg.acts.dtype == np.int64 and seg.acts.tolist() == [0, 1, 1, 0, 1]
    with pytest.raises(ValueError, match=r"segments\[0\].actions: dtype D_TYPE_FLOAT32, "
                       "expected integers"):
        decode_chunk(spec, one(np.zeros(5, np.float32)), agent)
    with pytest.raises(ValueError, match=r"segments\[0\].actions: values from 0 to 2, "
                       r"expected \[0, 1\]"):
        decode_chunk(spec, one(np.array([0, 1, 2, 0, 1])), agent)
    with pytest.raises(ValueError, match=r"segments\[0\].actions: shape \(5, 1\), "
                       r"expected \(5,\)"):
        decode_chunk(spec, one(np.zeros((5, 1), np.int64)), agent)


def test_a_recorded_chunk_survives_sigkill(tmp_path: Path) -> None:
    """The ledger commits before the chunk is answered: a process killed right after
    recording leaves the chunk id (and its env steps) in the file."""
    path = tmp_path / "experience.sqlite"
    code = ("import sys, time\n"
            "from prefdist.services.experience import ChunkLedger\n"
            "ledger = ChunkLedger(sys.argv[1])\n"
            "assert ledger.record('c1', 30, 1, 'oracle')\n"
            "print('recorded', flush=True)\n"
            "time.sleep(60)\n")
    root = Path(__file__).resolve().parent.parent
    process = subprocess.Popen([sys.executable, "-c", code, str(path)], cwd=root,
                               stdout=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONPATH": str(root)})
    try:
        assert process.stdout is not None and process.stdout.readline() == "recorded\n"
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.kill()
        process.wait()
    with ChunkLedger(path) as ledger:
        assert ledger.seen("c1") and not ledger.seen("c2")
        assert (ledger.env_steps, ledger.chunks, ledger.segments) == (30, 1, 1)
        assert not ledger.record("c1", 30, 1, "oracle") and ledger.env_steps == 30
