"""Interoperability of the public API with clients that are not prefdist.

(a) A generic client with no proto files learns the services through server reflection and
    calls them with dynamically built messages.
(b) A client generated from ``proto/`` alone, in a process that cannot import the installed
    ``prefdist`` package, runs the whole lease -> GetClip -> SubmitLabel cycle.
(c) Reflection can be turned off.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import google.protobuf
import grpc
import grpc_tools
import pytest
from fakes import MemoryClips, fake_segment
from google.protobuf import descriptor_pool
from google.protobuf.message_factory import GetMessageClass
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)
from grpc_tools import protoc

from prefdist.core.types import Choice
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import Query, QueryQueue
from prefdist.services.auth import Identity, Role, TokenTable, metadata
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.v1 import labeling_pb2

ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = ROOT / "proto"
LABELER = "interop-labeler-token-0001"
ORACLE = "interop-oracle-token-000001"
TOKENS = TokenTable({LABELER: Identity("alice", Role.LABELER),
                     ORACLE: Identity("oracle", Role.ORACLE)})
LABELING = "prefdist.v1.LabelingService"
TIMEOUT = 10.0


@dataclass
class Live:
    store: LabelStore
    queue: QueryQueue
    clips: MemoryClips
    host: ServiceHost

    def offer(self, clip_bytes: int = 100_000) -> Query:
        n = self.queue.pending() + self.store.comparison_count() + 1
        segs = [fake_segment(f"{side}{n}", v, steps=4) for side, v in (("L", 1.0), ("R", 2.0))]
        for seg in segs:
            self.clips.add(seg.id, clip_bytes)
        query = self.queue.offer(*segs)
        self.queue.mark_ready(query.id)
        return query


def start(tmp_path: Path, config: ServerConfig) -> Live:
    store = LabelStore(tmp_path / "labels.sqlite")
    queue = QueryQueue(store)
    clips = MemoryClips(seed=1, width=32, height=32, fps=20.0, frames=4)
    servicer = LabelingServicer(queue, TOKENS, TaskDescription("t", "Pendulum-v1", "up"), clips)
    return Live(store, queue, clips, ServiceHost([servicer], config))


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    server = start(tmp_path, ServerConfig(listen="127.0.0.1:0"))
    yield server
    server.host.stop(grace=0.5)
    server.queue.close()
    server.store.close()


# -- (a) server reflection ---------------------------------------------------------------------


def test_a_generic_client_discovers_and_calls_the_service_through_reflection(
        live: Live) -> None:
    query = live.offer()
    with grpc.insecure_channel(live.host.address) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        services = set(database.get_services())
        assert {LABELING, "grpc.health.v1.Health",
                "grpc.reflection.v1alpha.ServerReflection"} <= services
        pool = descriptor_pool.DescriptorPool(database)
        service = pool.FindServiceByName(LABELING)
        assert {"LeaseQuery", "GetClip", "SubmitLabel", "ReleaseLease", "WatchQueries",
                "GetStatistics", "GetIdentity", "ListLabels", "GetServerInfo"} <= set(
                    service.methods_by_name)

        def unary(name: str):  # (request class, callable) built from reflection alone
            method = service.methods_by_name[name]
            request = GetMessageClass(method.input_type)
            response = GetMessageClass(method.output_type)
            assert request is not getattr(labeling_pb2, method.input_type.name)
            return request, channel.unary_unary(
                f"/{LABELING}/{name}", request_serializer=request.SerializeToString,
                response_deserializer=response.FromString)

        lease_request, lease = unary("LeaseQuery")
        assert lease_request.DESCRIPTOR.file.pool is pool
        duration = GetMessageClass(pool.FindMessageTypeByName("google.protobuf.Duration"))
        got = lease(lease_request(wait=duration(seconds=1)), metadata=metadata(LABELER),
                    timeout=TIMEOUT)
        assert got.HasField("query") and got.query.query_id == query.id
        assert got.query.left.sha256 == live.clips.by_segment[query.left_id].sha256
        assert not got.query.left.HasField("true_return")

        choice = pool.FindEnumTypeByName("prefdist.v1.Choice").values_by_name["CHOICE_RIGHT"]
        submit_request, submit = unary("SubmitLabel")
        answer = submit(submit_request(query_id=got.query.query_id, choice=choice.number,
                                       request_id="reflected-1"),
                        metadata=metadata(LABELER), timeout=TIMEOUT)
        assert not answer.duplicate
        assert (answer.label.query_id, answer.label.labeler_id, answer.label.choice) == (
            query.id, "alice", choice.number)

        identity_request, identity = unary("GetIdentity")
        role = pool.FindEnumTypeByName("prefdist.v1.Role").values_by_number
        who = identity(identity_request(), metadata=metadata(ORACLE), timeout=TIMEOUT)
        assert role[who.role].name == "ROLE_ORACLE"
    [record] = live.store.comparisons()
    assert (record.query_id, record.choice, record.labeler, record.request_id) == (
        query.id, Choice.RIGHT, "alice", "reflected-1")


def test_reflection_lists_the_services_with_the_plain_reflection_protocol(live: Live) -> None:
    with grpc.insecure_channel(live.host.address) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        [reply] = list(stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=TIMEOUT))
        names = {s.name for s in reply.list_services_response.service}
        assert {LABELING, "grpc.health.v1.Health",
                "grpc.reflection.v1alpha.ServerReflection"} <= names
        health = health_pb2_grpc.HealthStub(channel)
        assert health.Check(health_pb2.HealthCheckRequest(service=LABELING),
                            timeout=TIMEOUT).status == health_pb2.HealthCheckResponse.SERVING


def test_reflection_v1_answers_as_v1alpha_does(live: Live) -> None:
    """grpcurl and buf curl ask for grpc.reflection.v1 first. Its messages are v1alpha's,
    field for field, so a v1 call made with v1alpha's classes must list the same services
    and resolve the same files."""
    def ask(service: str, request: reflection_pb2.ServerReflectionRequest
            ) -> reflection_pb2.ServerReflectionResponse:
        with grpc.insecure_channel(live.host.address) as channel:
            call = channel.stream_stream(
                f"/{service}/ServerReflectionInfo",
                request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
                response_deserializer=reflection_pb2.ServerReflectionResponse.FromString)
            [reply] = list(call(iter([request]), timeout=TIMEOUT))
            return reply

    listing = reflection_pb2.ServerReflectionRequest(list_services="")
    v1, v1alpha = (ask(f"grpc.reflection.{v}.ServerReflection", listing)
                   for v in ("v1", "v1alpha"))
    names = {s.name for s in v1.list_services_response.service}
    assert names == {s.name for s in v1alpha.list_services_response.service}
    assert {LABELING, "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection"} <= names
    symbol = reflection_pb2.ServerReflectionRequest(file_containing_symbol=LABELING)
    files = ask("grpc.reflection.v1.ServerReflection", symbol).file_descriptor_response
    assert files.file_descriptor_proto  # the service's file and its imports


# -- (b) a client generated from proto/ alone ----------------------------------------------------

CLIENT = textwrap.dedent('''
    """A labeling client made from proto/ alone: no prefdist installation."""
    import hashlib, importlib.util, json, sys, uuid

    gen, sites, address, token = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3], sys.argv[4]
    assert "prefdist" not in sys.modules
    sys.path[:0] = [gen]
    sys.path.extend(sites)
    import prefdist
    checks = {
        "file": prefdist.__file__,
        "path": list(prefdist.__path__),
        "services_spec": importlib.util.find_spec("prefdist.services") is not None,
    }
    try:
        import prefdist.services  # noqa: F401
        checks["services_import"] = "imported"
    except ModuleNotFoundError:
        checks["services_import"] = "ModuleNotFoundError"

    import grpc
    from google.protobuf import duration_pb2
    from prefdist.v1 import labeling_pb2 as pb, labeling_pb2_grpc as pb_grpc
    checks["labeling_pb2"] = pb.__file__

    md = (("authorization", "Bearer " + token),)
    with grpc.insecure_channel(address) as channel:
        stub = pb_grpc.LabelingServiceStub(channel)
        lease = stub.LeaseQuery(pb.LeaseQueryRequest(wait=duration_pb2.Duration(seconds=5)),
                                metadata=md, timeout=10)
        query = lease.query
        clips = {}
        for side, clip in (("left", query.left), ("right", query.right)):
            messages = list(stub.GetClip(pb.GetClipRequest(clip_id=clip.clip_id), metadata=md,
                                         timeout=10))
            data = b"".join(m.data for m in messages)
            clips[side] = {"clip_id": clip.clip_id, "segment_id": clip.segment_id,
                           "messages": len(messages), "size": len(data),
                           "sha256": hashlib.sha256(data).hexdigest(),
                           "advertised": clip.sha256,
                           "first_has_clip": messages[0].HasField("clip"),
                           "true_return": clip.HasField("true_return"),
                           "media_type": clip.media_type}
        request_id = uuid.uuid4().hex
        request = pb.SubmitLabelRequest(query_id=query.query_id, choice=pb.CHOICE_RIGHT,
                                        request_id=request_id)
        label = stub.SubmitLabel(request, metadata=md, timeout=10)
        again = stub.SubmitLabel(request, metadata=md, timeout=10)
        who = stub.GetIdentity(pb.GetIdentityRequest(), metadata=md, timeout=10)
        info = stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=md, timeout=10)
    print(json.dumps({
        "lease_expire_time": lease.HasField("lease_expire_time"),
        "create_time": query.HasField("create_time"),
        "server_info": {"max_message_bytes": info.max_message_bytes,
                        "max_concurrent_rpcs": info.max_concurrent_rpcs,
                        "per_token_concurrent_rpcs": info.per_token_concurrent_rpcs,
                        "lease_seconds": info.lease_duration.ToNanoseconds() / 1e9,
                        "clip_chunk_bytes": info.clip_chunk_bytes,
                        "labels_per_query": info.labels_per_query,
                        "clip_media_types": list(info.clip_media_types)},
        "checks": checks, "query_id": query.query_id, "task": query.task.env_id,
        "clips": clips, "request_id": request_id,
        "label": {"seq": label.label.seq, "choice": pb.Choice.Name(label.label.choice),
                  "labeler": label.label.labeler_id, "duplicate": label.duplicate},
        "again_duplicate": again.duplicate, "again_seq": again.label.seq,
        "identity": [who.labeler_id, pb.Role.Name(who.role)],
    }))
''')


def generate_client(out: Path) -> None:
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    files = sorted(p.relative_to(PROTO_ROOT).as_posix()
                   for p in (PROTO_ROOT / "prefdist" / "v1").glob("*.proto"))
    assert "prefdist/v1/labeling.proto" in files
    out.mkdir(parents=True, exist_ok=True)
    code = protoc.main(["protoc", f"-I{PROTO_ROOT}", f"-I{well_known}", f"--python_out={out}",
                        f"--grpc_python_out={out}", *files])
    assert code == 0, "protoc failed"
    for package in (out / "prefdist", out / "prefdist" / "v1"):  # protoc writes no __init__
        (package / "__init__.py").write_text("")


def test_a_client_generated_from_the_protos_alone_labels_a_query(live: Live,
                                                                 tmp_path: Path) -> None:
    gen = tmp_path / "gen"
    generate_client(gen)
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    query = live.offer(clip_bytes=150_000)  # three 64 KiB chunks per clip
    # Only what grpc and protobuf need, not the site-packages' .pth files (they would put
    # the repository's prefdist back on the path through its editable install).
    sites = sorted({str(Path(grpc.__file__).resolve().parents[1]),
                    str(Path(google.protobuf.__file__).resolve().parents[2])})
    done = subprocess.run(
        [sys.executable, "-I", "-S", str(script), str(gen), json.dumps(sites),
         live.host.address, LABELER],
        capture_output=True, text=True, timeout=60, cwd=tmp_path,
        env={"PYTHONPATH": str(gen), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)

    checks = out["checks"]
    assert Path(checks["file"]).resolve().is_relative_to(gen.resolve())
    assert checks["path"] and all(Path(p).resolve().is_relative_to(gen.resolve())
                                  for p in checks["path"])
    assert checks["services_spec"] is False
    assert checks["services_import"] == "ModuleNotFoundError"
    assert Path(checks["labeling_pb2"]).resolve().is_relative_to(gen.resolve())

    assert out["query_id"] == query.id and out["task"] == "Pendulum-v1"
    for side, segment_id in (("left", query.left_id), ("right", query.right_id)):
        clip = out["clips"][side]
        meta, data = live.clips.by_clip[f"clip-{segment_id}"]
        assert clip["segment_id"] == segment_id
        assert clip["messages"] == 3 and clip["first_has_clip"]
        assert clip["size"] == len(data) == 150_000
        assert clip["sha256"] == clip["advertised"] == meta.sha256
        assert clip["true_return"] is False
        assert clip["media_type"] == 'video/webm; codecs="vp8"'
    assert out["lease_expire_time"] and out["create_time"]
    assert out["server_info"] == {
        "max_message_bytes": 16 * 1024 * 1024, "max_concurrent_rpcs": 1024,
        "per_token_concurrent_rpcs": 480, "lease_seconds": 60.0, "clip_chunk_bytes": 65536,
        "labels_per_query": 1,
        "clip_media_types": ['video/webm; codecs="vp8"', 'video/webm; codecs="vp9"']}
    assert out["label"] == {"seq": out["label"]["seq"], "choice": "CHOICE_RIGHT",
                            "labeler": "alice", "duplicate": False}
    assert out["again_duplicate"] is True and out["again_seq"] == out["label"]["seq"]
    assert out["identity"] == ["alice", "ROLE_LABELER"]

    [record] = live.store.comparisons()
    assert (record.seq, record.query_id, record.request_id, record.choice, record.labeler,
            record.source) == (out["label"]["seq"], query.id, out["request_id"], Choice.RIGHT,
                               "alice", "human")
    assert live.queue.get(query.id) is None


# -- (c) reflection off ----------------------------------------------------------------------


def test_reflection_can_be_turned_off(tmp_path: Path) -> None:
    server = start(tmp_path, ServerConfig(listen="127.0.0.1:0", reflection=False))
    try:
        with grpc.insecure_channel(server.host.address) as channel:
            stub = reflection_pb2_grpc.ServerReflectionStub(channel)
            with pytest.raises(grpc.RpcError) as info:
                list(stub.ServerReflectionInfo(
                    iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                    timeout=TIMEOUT))
            assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED
            # Everything else is still served.
            health = health_pb2_grpc.HealthStub(channel)
            assert health.Check(health_pb2.HealthCheckRequest(service=LABELING),
                                timeout=TIMEOUT).status == health_pb2.HealthCheckResponse.SERVING
            who = channel.unary_unary(
                f"/{LABELING}/GetIdentity",
                request_serializer=labeling_pb2.GetIdentityRequest.SerializeToString,
                response_deserializer=labeling_pb2.GetIdentityResponse.FromString)(
                    labeling_pb2.GetIdentityRequest(), metadata=metadata(ORACLE),
                    timeout=TIMEOUT)
            assert who.labeler_id == "oracle"
    finally:
        server.host.stop(grace=0.5)
        server.queue.close()
        server.store.close()
