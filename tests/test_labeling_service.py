"""LabelingService over real gRPC on loopback: every RPC, every documented error path, leases,
overlap, deadlines, graceful shutdown, TLS, server configuration and the token table.

Every refused call is followed by a good call (the server still serves) and a comparison of
the label store before and after (a refused call never changes what the server stores).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import socket
import stat
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from fakes import MemoryClips, fake_segment
from google.protobuf import duration_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from helpers import self_signed

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import Query, QueryQueue
from prefdist.services.auth import (
    MIN_TOKEN_LENGTH,
    TOKENS_ENV,
    Identity,
    Role,
    TokenTable,
    generate_tokens,
    metadata,
)
from prefdist.services.labeling import CHUNK_BYTES, LabelingServicer, TaskDescription
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

ORACLE = "oracle-token-0123456789"
ALICE = "alice-token-0123456789a"
BOB = "bob-token-0123456789abc"
CAROL = "carol-token-0123456789a"
ADMIN = "admin-token-0123456789a"
TOKENS = TokenTable({
    ORACLE: Identity("oracle", Role.ORACLE),
    ALICE: Identity("alice", Role.LABELER),
    BOB: Identity("bob", Role.LABELER),
    CAROL: Identity("carol", Role.LABELER),
    ADMIN: Identity("root", Role.ADMIN),
})
TASK = TaskDescription("pendulum", "Pendulum-v1", "Prefer the clip where the pole stays up.")
TIMEOUT = 10.0  # every call's deadline: a hang fails the test instead of the suite


def md(token: str) -> tuple[tuple[str, str], ...]:
    return metadata(token)


def secs(seconds: float) -> duration_pb2.Duration:
    d = duration_pb2.Duration()
    d.FromNanoseconds(int(seconds * 1e9))
    return d


@dataclass
class Server:
    store: LabelStore
    queue: QueryQueue
    clips: MemoryClips | None
    host: ServiceHost
    channel: grpc.Channel
    stub: pb_grpc.LabelingServiceStub
    n: int = 0
    returns: dict[str, float] = field(default_factory=dict)

    def segment(self, sid: str, value: float) -> Segment:
        self.returns[sid] = 3 * value
        return fake_segment(sid, value)

    def offer(self, ready: bool = True, clip_bytes: int = 3000) -> Query:
        """Offer a query; with clips, render both of them (and mark it ready unless told)."""
        self.n += 1
        left, right = f"L{self.n}", f"R{self.n}"
        if self.clips is not None:
            self.clips.add(left, clip_bytes)
            self.clips.add(right, clip_bytes)
        query = self.queue.offer(self.segment(left, 0.25 * self.n),
                                 self.segment(right, -0.5 * self.n))
        if ready:
            self.queue.mark_ready(query.id)
        return query

    def lease(self, token: str, **kwargs: Any) -> pb.LeaseQueryResponse:
        return self.stub.LeaseQuery(pb.LeaseQueryRequest(**kwargs), metadata=md(token),
                                    timeout=TIMEOUT)

    def submit(self, token: str, query_id: str, choice: int = pb.CHOICE_LEFT,
               request_id: str | None = None) -> pb.SubmitLabelResponse:
        return self.stub.SubmitLabel(
            pb.SubmitLabelRequest(query_id=query_id, choice=choice,
                                  request_id=request_id or uuid.uuid4().hex),
            metadata=md(token), timeout=TIMEOUT)

    def release(self, token: str, query_id: str) -> pb.ReleaseLeaseResponse:
        return self.stub.ReleaseLease(pb.ReleaseLeaseRequest(query_id=query_id),
                                      metadata=md(token), timeout=TIMEOUT)

    def get_clip(self, token: str, clip_id: str) -> list[pb.GetClipResponse]:
        return list(self.stub.GetClip(pb.GetClipRequest(clip_id=clip_id), metadata=md(token),
                                      timeout=TIMEOUT))

    def stats(self, token: str) -> pb.GetStatisticsResponse:
        return self.stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md(token),
                                       timeout=TIMEOUT)

    def close(self) -> None:
        self.channel.close()
        self.host.stop(grace=0.5)
        self.queue.close()
        self.store.close()


@pytest.fixture
def make_server(tmp_path: Path) -> Iterator[Callable[..., Server]]:
    made: list[Server] = []

    def make(*, clips: bool = True, lease_seconds: float = 60.0, labels_per_query: int = 1,
             config: ServerConfig | None = None) -> Server:
        store = LabelStore(tmp_path / f"labels{len(made)}.sqlite")
        queue = QueryQueue(store, lease_seconds=lease_seconds,
                           labels_per_query=labels_per_query)
        source = MemoryClips() if clips else None
        config = config or ServerConfig(listen="127.0.0.1:0")
        servicer = LabelingServicer(queue, TOKENS, TASK, source,
                                    no_clips_reason="" if clips else "no renderer configured",
                                    server_config=config)
        try:
            host = ServiceHost([servicer], config)
        except BaseException:
            queue.close()
            store.close()
            raise
        channel = grpc.insecure_channel(host.address)
        server = Server(store, queue, source, host, channel,
                        pb_grpc.LabelingServiceStub(channel))
        made.append(server)
        return server

    yield make
    for server in made:
        server.close()


@pytest.fixture
def srv(make_server: Callable[..., Server]) -> Server:
    return make_server()


def snapshot(store: LabelStore) -> tuple[int, list[Any]]:
    return store.comparison_count(), store.comparisons()


def refused(server: Server, code: grpc.StatusCode, call: Callable[[], Any],
            match: str | None = None) -> grpc.RpcError:
    """``call`` fails with ``code``; the server then still serves and stores the same."""
    before = snapshot(server.store)
    with pytest.raises(grpc.RpcError) as info:
        result = call()
        if isinstance(result, Iterator):  # a server stream fails on its first read
            next(result)
    error = info.value
    assert error.code() == code, f"{error.code()}: {error.details()}"
    if match is not None:
        assert re.search(match, error.details() or ""), error.details()
    who = server.stub.GetIdentity(pb.GetIdentityRequest(), metadata=md(ORACLE), timeout=TIMEOUT)
    assert who.labeler_id == "oracle"
    assert snapshot(server.store) == before
    return error


# -- authentication and roles ------------------------------------------------------------------

ALL_CALLS: dict[str, Callable[[pb_grpc.LabelingServiceStub, Any], Any]] = {
    "LeaseQuery": lambda s, m: s.LeaseQuery(pb.LeaseQueryRequest(), metadata=m, timeout=TIMEOUT),
    "GetClip": lambda s, m: s.GetClip(pb.GetClipRequest(clip_id="clip-L1"), metadata=m,
                                      timeout=TIMEOUT),
    "SubmitLabel": lambda s, m: s.SubmitLabel(
        pb.SubmitLabelRequest(query_id="q", choice=pb.CHOICE_LEFT, request_id="r"),
        metadata=m, timeout=TIMEOUT),
    "ReleaseLease": lambda s, m: s.ReleaseLease(pb.ReleaseLeaseRequest(query_id="q"),
                                                metadata=m, timeout=TIMEOUT),
    "WatchQueries": lambda s, m: s.WatchQueries(pb.WatchQueriesRequest(), metadata=m,
                                                timeout=TIMEOUT),
    "GetStatistics": lambda s, m: s.GetStatistics(pb.GetStatisticsRequest(), metadata=m,
                                                  timeout=TIMEOUT),
    "GetIdentity": lambda s, m: s.GetIdentity(pb.GetIdentityRequest(), metadata=m,
                                              timeout=TIMEOUT),
    "ListLabels": lambda s, m: s.ListLabels(pb.ListLabelsRequest(), metadata=m,
                                            timeout=TIMEOUT),
    "GetServerInfo": lambda s, m: s.GetServerInfo(pb.GetServerInfoRequest(), metadata=m,
                                                  timeout=TIMEOUT),
    "GetPolicyClip": lambda s, m: s.GetPolicyClip(pb.GetPolicyClipRequest(), metadata=m,
                                                  timeout=TIMEOUT),
}

BAD_METADATA = {
    "missing": ((), "no bearer token"),
    "not bearer": ((("authorization", f"Basic {ALICE}"),), "malformed"),
    "empty bearer": ((("authorization", "Bearer "),), "malformed"),
    "bare token": ((("authorization", ALICE),), "malformed"),
    "unknown": ((("authorization", "Bearer not-a-known-token-000000"),), "unknown token"),
}


def test_every_rpc_refuses_bad_credentials(srv: Server) -> None:
    query = srv.offer()
    srv.lease(ALICE)  # a live lease must not be touched by refused calls either
    assert set(ALL_CALLS) == set(
        pb.DESCRIPTOR.services_by_name["LabelingService"].methods_by_name)
    for rpc, call in ALL_CALLS.items():
        for case, (meta, match) in BAD_METADATA.items():
            error = refused(srv, grpc.StatusCode.UNAUTHENTICATED,
                            lambda call=call, meta=meta: call(srv.stub, meta), match)
            assert error.details(), (rpc, case)
    assert srv.stats(ADMIN).leased == 1 and srv.queue.get(query.id) is not None


def test_bearer_scheme_is_case_insensitive(srv: Server) -> None:
    who = srv.stub.GetIdentity(pb.GetIdentityRequest(),
                               metadata=(("authorization", f"bearer {BOB}"),), timeout=TIMEOUT)
    assert (who.labeler_id, who.role) == ("bob", pb.ROLE_LABELER)


@pytest.mark.parametrize("token", [ALICE, ORACLE])
def test_list_labels_needs_the_admin_role(srv: Server, token: str) -> None:
    refused(srv, grpc.StatusCode.PERMISSION_DENIED,
            lambda: srv.stub.ListLabels(pb.ListLabelsRequest(), metadata=md(token),
                                        timeout=TIMEOUT), "admin")


def test_get_identity_maps_each_token_to_its_identity(srv: Server) -> None:
    expected = {ORACLE: ("oracle", pb.ROLE_ORACLE), ALICE: ("alice", pb.ROLE_LABELER),
                BOB: ("bob", pb.ROLE_LABELER), ADMIN: ("root", pb.ROLE_ADMIN)}
    for token, (name, role) in expected.items():
        who = srv.stub.GetIdentity(pb.GetIdentityRequest(), metadata=md(token),
                                   timeout=TIMEOUT)
        assert (who.labeler_id, who.role) == (name, role)


# -- LeaseQuery ------------------------------------------------------------------------------


def test_lease_offers_the_oldest_query_with_its_task_and_clips(srv: Server) -> None:
    first, second = srv.offer(), srv.offer()
    t0 = time.time()
    got = srv.lease(ALICE)
    assert got.HasField("query") and not got.HasField("retry_after")
    q = got.query
    assert q.query_id == first.id
    assert (q.left.segment_id, q.right.segment_id) == (first.left_id, first.right_id)
    assert (q.task.name, q.task.env_id, q.task.instructions) == (
        TASK.name, TASK.env_id, TASK.instructions)
    assert abs(q.create_time.ToNanoseconds() / 1e9 - first.created_at) < 1e-3
    expires = got.lease_expire_time.ToNanoseconds() / 1e9
    assert t0 + 59 < expires < time.time() + 61
    assert srv.clips is not None
    for clip in (q.left, q.right):
        meta = srv.clips.clip_for(clip.segment_id)
        assert meta is not None
        assert (clip.clip_id, clip.media_type, clip.width, clip.height, clip.fps, clip.frames,
                clip.size_bytes, clip.sha256) == (
            meta.clip_id, meta.media_type, meta.width, meta.height, meta.fps, meta.frames,
            meta.size_bytes, meta.sha256)
        assert clip.steps == 3
    # The next caller gets the next query: the first is under alice's lease.
    assert srv.lease(BOB).query.query_id == second.id
    assert not srv.lease(CAROL).HasField("query")


def test_true_returns_go_to_oracle_callers_only(srv: Server) -> None:
    queries = [srv.offer() for _ in range(3)]
    oracle = srv.lease(ORACLE).query
    assert oracle.query_id == queries[0].id
    assert oracle.left.HasField("true_return") and oracle.right.HasField("true_return")
    assert oracle.left.true_return == pytest.approx(srv.returns[queries[0].left_id])
    assert oracle.right.true_return == pytest.approx(srv.returns[queries[0].right_id])
    assert oracle.left.true_return != oracle.right.true_return
    for token in (ALICE, ADMIN):
        q = srv.lease(token).query
        assert q.query_id
        assert not q.left.HasField("true_return") and not q.right.HasField("true_return")
        # Nor on the wire: the field is absent, not zero.
        assert b"true_return" not in q.SerializeToString()
        wire = pb.Clip.FromString(q.left.SerializeToString())
        assert not wire.HasField("true_return")


def test_labelers_are_offered_only_queries_with_rendered_clips(srv: Server) -> None:
    unready = srv.offer(ready=False)
    ready = srv.offer()
    assert srv.lease(ALICE).query.query_id == ready.id
    assert not srv.lease(BOB).HasField("query")  # only the unready one is left
    assert not srv.lease(ADMIN).HasField("query")  # admins need clips too
    oracle = srv.lease(ORACLE).query  # the oracle needs none
    assert oracle.query_id == unready.id
    srv.release(ORACLE, unready.id)
    srv.queue.mark_ready(unready.id)
    assert srv.lease(BOB).query.query_id == unready.id


def test_lease_with_nothing_pending_is_ok_with_a_retry_hint(srv: Server) -> None:
    got = srv.lease(ALICE)
    assert not got.HasField("query") and not got.HasField("lease_expire_time")
    assert got.HasField("retry_after") and got.retry_after.ToNanoseconds() > 0
    assert srv.lease(ORACLE, wait=secs(0)).retry_after.ToNanoseconds() > 0


def test_retry_after_is_the_wait_until_the_earliest_lease_runs_out(
        make_server: Callable[..., Server]) -> None:
    server = make_server(lease_seconds=6.0)

    def leased(token: str) -> tuple[str, float, float]:
        before = time.monotonic()
        query_id = server.lease(token).query.query_id
        return query_id, before, time.monotonic()

    def retry_after(token: str) -> tuple[float, float, float]:
        before = time.monotonic()
        got = server.lease(token)
        assert not got.HasField("query")
        return got.retry_after.ToNanoseconds() / 1e9, before, time.monotonic()

    # Nothing pending at all: the short default.
    assert retry_after(ALICE)[0] == pytest.approx(1.0)
    first = server.offer()
    alice_id, alice_from, alice_to = leased(ALICE)
    assert alice_id == first.id
    time.sleep(1.0)  # so that the two leases end a second apart
    second = server.offer()
    bob_id, bob_from, bob_to = leased(BOB)
    assert bob_id == second.id
    # Both pending queries are leased: alice's lease ends first.
    wait, asked, answered = retry_after(CAROL)
    assert alice_from + 6.0 - answered - 1e-6 <= wait <= alice_to + 6.0 - asked + 1e-6
    # Her label ends her lease: bob's is the earliest now.
    server.submit(ALICE, first.id)
    wait, asked, answered = retry_after(CAROL)
    assert bob_from + 6.0 - answered - 1e-6 <= wait <= bob_to + 6.0 - asked + 1e-6
    # A pending query nobody holds but the caller cannot lease (its clips are rendering):
    # no lease bounds the wait, so the default again.
    server.offer(ready=False)
    assert retry_after(CAROL)[0] == pytest.approx(1.0)


def test_clips_name_their_codec_in_the_media_type(srv: Server) -> None:
    srv.offer()
    q = srv.lease(ALICE).query
    for clip in (q.left, q.right):
        assert clip.media_type == 'video/webm; codecs="vp8"'
        first = srv.get_clip(ALICE, clip.clip_id)[0]
        assert first.clip.media_type == clip.media_type
    info = srv.stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=md(ALICE),
                                  timeout=TIMEOUT)
    assert q.left.media_type in info.clip_media_types


def test_long_poll_returns_as_soon_as_a_query_is_offered(srv: Server) -> None:
    future = srv.stub.LeaseQuery.future(pb.LeaseQueryRequest(wait=secs(8)), metadata=md(ALICE),
                                        timeout=TIMEOUT)
    time.sleep(0.3)
    assert not future.done()
    srv.offer(ready=False)  # not leasable by alice: keeps waiting
    time.sleep(0.2)
    assert not future.done()
    t0 = time.monotonic()
    query = srv.offer()
    got = future.result(timeout=TIMEOUT)
    assert time.monotonic() - t0 < 1.0
    assert got.query.query_id == query.id


def test_long_poll_for_the_oracle_wakes_on_any_offer(srv: Server) -> None:
    future = srv.stub.LeaseQuery.future(pb.LeaseQueryRequest(wait=secs(8)),
                                        metadata=md(ORACLE), timeout=TIMEOUT)
    time.sleep(0.2)
    t0 = time.monotonic()
    query = srv.offer(ready=False)
    assert future.result(timeout=TIMEOUT).query.query_id == query.id
    assert time.monotonic() - t0 < 1.0


def test_long_poll_wakes_when_a_lease_is_released(srv: Server) -> None:
    query = srv.offer()
    srv.lease(ALICE)
    future = srv.stub.LeaseQuery.future(pb.LeaseQueryRequest(wait=secs(8)), metadata=md(BOB),
                                        timeout=TIMEOUT)
    time.sleep(0.2)
    assert not future.done()
    assert srv.release(ALICE, query.id).released
    assert future.result(timeout=TIMEOUT).query.query_id == query.id


def test_lease_wait_that_nothing_answers_ends_after_the_wait(srv: Server) -> None:
    t0 = time.monotonic()
    got = srv.lease(ALICE, wait=secs(0.3))
    elapsed = time.monotonic() - t0
    assert not got.HasField("query") and got.HasField("retry_after")
    assert 0.25 < elapsed < 2.0


def test_lease_wait_stops_before_the_deadline_instead_of_failing(srv: Server) -> None:
    t0 = time.monotonic()
    got = srv.stub.LeaseQuery(pb.LeaseQueryRequest(wait=secs(10)), metadata=md(ALICE),
                              timeout=0.5)
    elapsed = time.monotonic() - t0
    assert not got.HasField("query") and got.HasField("retry_after")
    assert 0.2 < elapsed < 0.5


def test_negative_wait_is_invalid(srv: Server) -> None:
    srv.offer()
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT,
            lambda: srv.lease(ALICE, wait=duration_pb2.Duration(seconds=-1)), "wait")
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT,
            lambda: srv.lease(ORACLE, wait=duration_pb2.Duration(nanos=-1)), "wait")
    assert srv.stats(ADMIN).leased == 0  # the refused calls leased nothing
    assert srv.lease(ALICE).HasField("query")


def test_a_run_without_clips_refuses_labelers_and_serves_the_oracle(
        make_server: Callable[..., Server]) -> None:
    server = make_server(clips=False)
    query = server.offer()
    for token in (ALICE, ADMIN):
        refused(server, grpc.StatusCode.FAILED_PRECONDITION, lambda t=token: server.lease(t),
                "no renderer configured")
        refused(server, grpc.StatusCode.FAILED_PRECONDITION,
                lambda t=token: server.stub.WatchQueries(pb.WatchQueriesRequest(),
                                                         metadata=md(t), timeout=TIMEOUT))
    got = server.lease(ORACLE).query
    assert got.query_id == query.id
    assert got.left.clip_id == "" and got.right.clip_id == ""
    assert got.left.HasField("true_return")
    refused(server, grpc.StatusCode.NOT_FOUND, lambda: server.get_clip(ORACLE, "clip-L1"))
    label = server.submit(ORACLE, query.id, pb.CHOICE_RIGHT).label
    assert server.store.comparisons()[0].source == "oracle"
    assert label.labeler_id == "oracle"


# -- GetClip ---------------------------------------------------------------------------------


def test_get_clip_streams_exact_bytes_in_64k_chunks(srv: Server) -> None:
    size = 3 * CHUNK_BYTES + 12345
    srv.offer(clip_bytes=size)
    q = srv.lease(ALICE).query
    assert srv.clips is not None
    assert CHUNK_BYTES == 64 * 1024
    for clip in (q.left, q.right):
        messages = srv.get_clip(ALICE, clip.clip_id)
        assert len(messages) == 4
        assert [len(m.data) for m in messages] == [CHUNK_BYTES] * 3 + [12345]
        assert [m.offset for m in messages] == [0, CHUNK_BYTES, 2 * CHUNK_BYTES,
                                                3 * CHUNK_BYTES]
        assert messages[0].HasField("clip")
        assert not any(m.HasField("clip") for m in messages[1:])
        first = messages[0].clip
        assert (first.clip_id, first.segment_id, first.size_bytes, first.sha256,
                first.media_type, first.width, first.height, first.fps, first.frames) == (
            clip.clip_id, clip.segment_id, clip.size_bytes, clip.sha256, clip.media_type,
            clip.width, clip.height, clip.fps, clip.frames)
        assert not first.HasField("true_return")
        data = b"".join(m.data for m in messages)
        assert data == srv.clips.data(clip.clip_id)
        assert len(data) == first.size_bytes == size
        assert hashlib.sha256(data).hexdigest() == first.sha256


def test_get_clip_of_a_small_clip_is_one_message(srv: Server) -> None:
    srv.offer(clip_bytes=1000)
    q = srv.lease(ORACLE).query
    messages = srv.get_clip(ORACLE, q.left.clip_id)
    assert len(messages) == 1 and messages[0].HasField("clip") and messages[0].offset == 0
    assert srv.clips is not None and messages[0].data == srv.clips.data(q.left.clip_id)


def test_get_clip_errors(srv: Server) -> None:
    srv.offer()
    q = srv.lease(ALICE).query
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT, lambda: srv.get_clip(ALICE, ""), "clip_id")
    refused(srv, grpc.StatusCode.NOT_FOUND, lambda: srv.get_clip(ALICE, "clip-nope"),
            "does not exist")
    assert srv.clips is not None
    srv.clips.corrupt(q.right.clip_id)
    refused(srv, grpc.StatusCode.DATA_LOSS, lambda: srv.get_clip(ALICE, q.right.clip_id),
            "corrupt")
    # The other clip still streams, and the cycle still completes.
    assert b"".join(m.data for m in srv.get_clip(ALICE, q.left.clip_id)) == srv.clips.data(
        q.left.clip_id)
    assert not srv.submit(ALICE, q.query_id).duplicate


# -- SubmitLabel -----------------------------------------------------------------------------


def test_submit_stores_the_label_durably_with_the_callers_identity(srv: Server) -> None:
    query = srv.offer()
    q = srv.lease(ALICE).query
    request_id = str(uuid.uuid4())
    t0 = time.time()
    got = srv.submit(ALICE, q.query_id, pb.CHOICE_TIE, request_id)
    assert not got.duplicate
    label = got.label
    assert (label.query_id, label.request_id, label.choice, label.labeler_id,
            label.left_segment_id, label.right_segment_id) == (
        query.id, request_id, pb.CHOICE_TIE, "alice", query.left_id, query.right_id)
    assert label.seq >= 1 and t0 - 1 < label.create_time.ToNanoseconds() / 1e9 < time.time() + 1
    [record] = srv.store.comparisons()
    assert (record.seq, record.query_id, record.request_id, record.choice, record.labeler,
            record.source) == (label.seq, query.id, request_id, Choice.TIE, "alice", "human")
    assert srv.queue.get(query.id) is None  # no longer pending
    assert srv.stats(ALICE).pending == 0


def test_every_choice_value_is_accepted(srv: Server) -> None:
    for choice in (pb.CHOICE_LEFT, pb.CHOICE_RIGHT, pb.CHOICE_TIE, pb.CHOICE_INCOMPARABLE):
        srv.offer()
        q = srv.lease(ORACLE).query
        assert srv.submit(ORACLE, q.query_id, choice).label.choice == choice
    assert [r.choice for r in srv.store.comparisons()] == [
        Choice.LEFT, Choice.RIGHT, Choice.TIE, Choice.INCOMPARABLE]
    assert {r.source for r in srv.store.comparisons()} == {"oracle"}


def test_resubmitting_a_request_id_returns_the_original(srv: Server) -> None:
    srv.offer()
    q = srv.lease(ALICE).query
    original = srv.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "req-1")
    before = snapshot(srv.store)
    again = srv.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "req-1")
    assert again.duplicate and again.label == original.label
    # Even when the other fields differ, the stored label comes back unchanged.
    other = srv.offer()
    changed = srv.submit(ALICE, other.id, pb.CHOICE_RIGHT, "req-1")
    assert changed.duplicate and changed.label == original.label
    assert snapshot(srv.store) == before
    assert srv.queue.get(other.id) is not None  # still pending, still leasable
    assert srv.lease(BOB).query.query_id == other.id


def test_submit_invalid_arguments(srv: Server) -> None:
    srv.offer()
    q = srv.lease(ALICE).query
    invalid = {
        "empty query_id": (pb.SubmitLabelRequest(choice=pb.CHOICE_LEFT, request_id="r"),
                           "query_id"),
        "empty request_id": (pb.SubmitLabelRequest(query_id=q.query_id, choice=pb.CHOICE_LEFT),
                             "request_id"),
        "long request_id": (pb.SubmitLabelRequest(query_id=q.query_id, choice=pb.CHOICE_LEFT,
                                                  request_id="x" * 129), "128"),
        "unspecified choice": (pb.SubmitLabelRequest(query_id=q.query_id, request_id="r"),
                               "CHOICE_UNSPECIFIED"),
        "unknown choice": (pb.SubmitLabelRequest(query_id=q.query_id, choice=9,
                                                 request_id="r"), "9"),
        "negative choice": (pb.SubmitLabelRequest(query_id=q.query_id, choice=-1,
                                                  request_id="r"), "-1"),
    }
    for case, (request, match) in invalid.items():
        refused(srv, grpc.StatusCode.INVALID_ARGUMENT,
                lambda r=request: srv.stub.SubmitLabel(r, metadata=md(ALICE), timeout=TIMEOUT),
                match)
        assert srv.queue.get(q.query_id) is not None, case
    # A request id of exactly 128 characters is fine, and the query was never touched.
    assert not srv.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "y" * 128).duplicate


def test_submit_to_an_unknown_query_is_not_found(srv: Server) -> None:
    srv.offer()
    refused(srv, grpc.StatusCode.NOT_FOUND,
            lambda: srv.submit(ALICE, "no-such-query", pb.CHOICE_LEFT, "r1"), "never offered")
    # The request id was not consumed by the refusal.
    q = srv.lease(ALICE).query
    assert not srv.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "r1").duplicate


def test_a_conflicting_second_label_already_exists(srv: Server) -> None:
    srv.offer()
    q = srv.lease(ALICE).query
    srv.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "a-1")
    refused(srv, grpc.StatusCode.ALREADY_EXISTS,
            lambda: srv.submit(BOB, q.query_id, pb.CHOICE_RIGHT, "b-1"), "already labeled")
    refused(srv, grpc.StatusCode.ALREADY_EXISTS,
            lambda: srv.submit(ALICE, q.query_id, pb.CHOICE_RIGHT, "a-2"), "already labeled")
    # Neither refusal consumed its request id.
    srv.offer()
    assert not srv.submit(BOB, srv.lease(BOB).query.query_id, request_id="b-1").duplicate


def test_reusing_another_labelers_request_id_is_refused(srv: Server) -> None:
    srv.offer()
    srv.offer()
    q1 = srv.lease(ALICE).query
    srv.submit(ALICE, q1.query_id, pb.CHOICE_LEFT, "shared-id")
    q2 = srv.lease(BOB).query
    # The documented code is FAILED_PRECONDITION in labeling.proto; the servicer (and this
    # project's brief) answer ALREADY_EXISTS: see the report.
    error = refused(srv, grpc.StatusCode.ALREADY_EXISTS,
                    lambda: srv.submit(BOB, q2.query_id, pb.CHOICE_RIGHT, "shared-id"),
                    "another labeler")
    assert "alice" not in (error.details() or "")  # no other labeler's identity leaks
    # bob's lease and query are untouched: a fresh id goes through.
    assert not srv.submit(BOB, q2.query_id, pb.CHOICE_RIGHT, "bob-own").duplicate


def test_submit_to_a_query_another_labeler_holds_is_refused(srv: Server) -> None:
    srv.offer()
    q = srv.lease(ALICE).query
    refused(srv, grpc.StatusCode.FAILED_PRECONDITION,
            lambda: srv.submit(BOB, q.query_id, pb.CHOICE_LEFT, "b-1"), "leased to another")
    refused(srv, grpc.StatusCode.FAILED_PRECONDITION,
            lambda: srv.submit(ORACLE, q.query_id, pb.CHOICE_LEFT, "o-1"))
    assert not srv.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "a-1").duplicate


def test_submit_without_a_lease_is_accepted_when_nobody_holds_it(srv: Server) -> None:
    query = srv.offer()
    assert not srv.submit(BOB, query.id, pb.CHOICE_LEFT).duplicate
    assert srv.store.comparisons()[0].labeler == "bob"


def test_oversize_message_is_resource_exhausted(make_server: Callable[..., Server]) -> None:
    server = make_server(config=ServerConfig(listen="127.0.0.1:0", max_message_bytes=256 * 1024))
    server.offer()
    q = server.lease(ALICE).query
    refused(server, grpc.StatusCode.RESOURCE_EXHAUSTED,
            lambda: server.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "r" * (4 * 1024 * 1024)))
    assert not server.submit(ALICE, q.query_id, pb.CHOICE_LEFT, "ok").duplicate


def stall_commits(store: LabelStore, monkeypatch: pytest.MonkeyPatch,
                  seconds: float | None = None) -> threading.Event:
    """Make every label insert wait (for the returned event, or ``seconds``) before it
    writes: a commit that is still under way when a test needs it to be."""
    release = threading.Event()
    for name in ("write", "add_comparisons", "add_comparison"):
        original = getattr(store, name)

        def stalled(*args: Any, _original: Any = original, **kwargs: Any) -> Any:
            release.wait(5 if seconds is None else seconds)
            return _original(*args, **kwargs)

        monkeypatch.setattr(store, name, stalled)
    return release


def test_a_submit_past_its_deadline_still_stores_and_the_server_keeps_committing(
        srv: Server, monkeypatch: pytest.MonkeyPatch) -> None:
    """DEADLINE_EXCEEDED cancels the handler while its label is being committed: the label
    is stored anyway (a retry with the same request id learns it), and later labels still
    commit (a cancelled submission once killed the queue's commit thread)."""
    srv.offer()
    srv.offer()
    q = srv.lease(ALICE).query
    release = stall_commits(srv.store, monkeypatch)
    with pytest.raises(grpc.RpcError) as info:
        srv.stub.SubmitLabel(pb.SubmitLabelRequest(query_id=q.query_id, choice=pb.CHOICE_RIGHT,
                                                   request_id="late"),
                             metadata=md(ALICE), timeout=0.3)
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    time.sleep(0.1)  # the server sees the deadline and cancels the handler
    release.set()
    retry = srv.submit(ALICE, q.query_id, pb.CHOICE_RIGHT, "late")
    assert retry.duplicate and retry.label.choice == pb.CHOICE_RIGHT
    q2 = srv.lease(BOB).query
    assert not srv.submit(BOB, q2.query_id, pb.CHOICE_LEFT, "next").duplicate
    assert srv.store.comparison_count() == 2


def test_a_cancelled_submission_future_does_not_stop_the_queues_commits(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The queue-level cause of the test above: a caller that cancels the future
    submit_async gave it (as asyncio.wrap_future does when its task is cancelled)."""
    with LabelStore(tmp_path / "q.sqlite") as store:
        queue = QueryQueue(store)
        try:
            segs = [Segment(np.zeros((3, 2), np.float32), np.zeros((3, 1), np.float32),
                            SegmentTruth(np.ones(3, np.float32)), id=f"s{i}") for i in range(4)]
            first, second = queue.offer(segs[0], segs[1]), queue.offer(segs[2], segs[3])
            release = stall_commits(store, monkeypatch)
            future = queue.submit_async(first.id, Choice.LEFT, "alice", "r1", "human")
            assert future.cancel()
            release.set()
            # The cancelled label is still committed, and the next one too.
            done = queue.submit_async(second.id, Choice.RIGHT, "alice", "r2", "human")
            assert done.result(timeout=5).record.request_id == "r2"
            assert [r.request_id for r in store.comparisons()] == ["r1", "r2"]
            assert queue.submit("x", Choice.LEFT, "alice", "r1", "human").request_id == "r1"
        finally:
            queue.close()


# -- leases: expiry, release, overlap --------------------------------------------------------


def test_an_expired_lease_returns_the_query_and_its_old_label_is_accepted(
        make_server: Callable[..., Server]) -> None:
    server = make_server(lease_seconds=0.3)
    query = server.offer()
    assert server.lease(ALICE).query.query_id == query.id
    assert not server.lease(BOB).HasField("query")
    time.sleep(0.4)
    # Expired and not reassigned: alice's late label is still taken.
    assert not server.submit(ALICE, query.id, pb.CHOICE_LEFT).duplicate
    assert server.store.comparisons()[0].labeler == "alice"


def test_an_expired_lease_that_was_reassigned_refuses_the_old_holder(
        make_server: Callable[..., Server]) -> None:
    server = make_server(lease_seconds=0.3)
    query = server.offer()
    server.lease(ALICE)
    time.sleep(0.4)
    assert server.stats(ADMIN).leased == 0
    assert server.lease(BOB).query.query_id == query.id  # back in the pool
    refused(server, grpc.StatusCode.FAILED_PRECONDITION,
            lambda: server.submit(ALICE, query.id, pb.CHOICE_LEFT))
    assert not server.submit(BOB, query.id, pb.CHOICE_RIGHT).duplicate


def test_release_lease(srv: Server) -> None:
    query = srv.offer()
    other = srv.offer()
    srv.lease(ALICE)
    assert srv.stats(ALICE).labelers[0].leased == 1
    refused(srv, grpc.StatusCode.FAILED_PRECONDITION, lambda: srv.release(BOB, query.id),
            "another labeler")
    refused(srv, grpc.StatusCode.NOT_FOUND, lambda: srv.release(ALICE, "no-such-query"))
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT, lambda: srv.release(ALICE, ""), "query_id")
    assert not srv.release(ALICE, other.id).released  # not held by anyone: a no-op
    assert srv.release(ALICE, query.id).released
    assert not srv.release(ALICE, query.id).released  # twice: a no-op
    assert srv.lease(BOB).query.query_id == query.id  # back at the front of the pool
    srv.submit(BOB, query.id)
    refused(srv, grpc.StatusCode.NOT_FOUND, lambda: srv.release(BOB, query.id),
            "not pending")


def test_overlapping_labels_take_two_labelers_and_refuse_a_third(
        make_server: Callable[..., Server]) -> None:
    server = make_server(labels_per_query=2)
    query = server.offer()
    assert server.lease(ALICE).query.query_id == query.id
    assert not server.lease(BOB).HasField("query")  # leased to alice
    server.submit(ALICE, query.id, pb.CHOICE_LEFT)
    assert not server.lease(ALICE).HasField("query")  # alice answered it already
    refused(server, grpc.StatusCode.ALREADY_EXISTS,
            lambda: server.submit(ALICE, query.id, pb.CHOICE_LEFT))  # another request id
    assert server.lease(BOB).query.query_id == query.id
    server.submit(BOB, query.id, pb.CHOICE_LEFT)
    assert not server.lease(CAROL).HasField("query")
    refused(server, grpc.StatusCode.ALREADY_EXISTS,
            lambda: server.submit(CAROL, query.id, pb.CHOICE_RIGHT))
    assert [(r.labeler, r.query_id) for r in server.store.comparisons()] == [
        ("alice", query.id), ("bob", query.id)]
    stats = server.stats(ADMIN)
    assert (stats.labels_per_query, stats.labeled, stats.pending) == (2, 2, 0)
    assert stats.HasField("agreement") and stats.agreement == 1.0


def test_agreement_is_unset_until_a_query_has_several_labels(
        make_server: Callable[..., Server]) -> None:
    server = make_server(labels_per_query=2)
    first, second = server.offer(), server.offer()
    assert not server.stats(ADMIN).HasField("agreement")  # no labels at all
    server.submit(ALICE, first.id)
    server.submit(ALICE, second.id, pb.CHOICE_RIGHT)
    one_each = server.stats(ADMIN)
    assert one_each.labeled == 2 and not one_each.HasField("agreement")  # unset, not NaN
    assert b"agreement" not in one_each.SerializeToString()
    server.submit(BOB, first.id, pb.CHOICE_RIGHT)  # disagrees with alice
    assert server.stats(ADMIN).HasField("agreement") and server.stats(ADMIN).agreement == 0.0
    server.submit(BOB, second.id, pb.CHOICE_RIGHT)  # agrees
    assert server.stats(ALICE).agreement == pytest.approx(0.5)
    # With one label per query there is never any overlap.
    single = make_server()
    single.submit(ALICE, single.offer().id)
    assert not single.stats(ADMIN).HasField("agreement")


# -- WatchQueries ----------------------------------------------------------------------------


def next_counts(stream: Iterator[pb.WatchQueriesResponse],
                want: tuple[int, int, int]) -> pb.WatchQueriesResponse:
    """Read the stream until its (available, pending, leased) equals ``want`` (updates may
    coalesce, so intermediate counts can be skipped)."""
    for message in stream:
        if (message.available, message.pending, message.leased) == want:
            return message
    raise AssertionError(f"stream ended before counts {want}")


def test_watch_queries_pushes_counts_when_they_change(srv: Server) -> None:
    stream = srv.stub.WatchQueries(pb.WatchQueriesRequest(), metadata=md(ALICE), timeout=TIMEOUT)
    try:
        first = next(stream)
        assert (first.available, first.pending, first.leased) == (0, 0, 0)
        t0 = time.monotonic()
        query = srv.offer()
        next_counts(stream, (1, 1, 0))
        assert time.monotonic() - t0 < 0.45  # pushed on the change, not on the 0.5 s tick
        srv.offer(ready=False)  # pending for everyone, available to alice only when ready
        next_counts(stream, (1, 2, 0))
        srv.lease(BOB)
        next_counts(stream, (0, 2, 1))
        srv.submit(BOB, query.id)
        next_counts(stream, (0, 1, 0))
    finally:
        stream.cancel()
    # A cancelled stream does not disturb the server.
    assert srv.stats(ADMIN).pending == 1


def test_watch_queries_counts_for_the_oracle_include_unrendered_queries(srv: Server) -> None:
    srv.offer(ready=False)
    stream = srv.stub.WatchQueries(pb.WatchQueriesRequest(), metadata=md(ORACLE),
                                   timeout=TIMEOUT)
    try:
        first = next(stream)
        assert (first.available, first.pending, first.leased) == (1, 1, 0)
        got = srv.lease(ORACLE).query
        next_counts(stream, (0, 1, 1))
        srv.submit(ORACLE, got.query_id)
        next_counts(stream, (0, 0, 0))
    finally:
        stream.cancel()


# -- GetStatistics and ListLabels ------------------------------------------------------------


def test_statistics_show_the_callers_own_counts_and_everyones_to_admins(srv: Server) -> None:
    for _ in range(4):
        srv.offer()
    for token in (ALICE, ALICE, BOB):
        srv.submit(token, srv.lease(token).query.query_id)
    srv.lease(BOB)  # bob holds one live lease
    alice = srv.stats(ALICE)
    assert (alice.pending, alice.leased, alice.labeled, alice.offered) == (1, 1, 3, 4)
    assert alice.labels_per_query == 1 and alice.labels_per_second > 0
    assert [(s.labeler_id, s.labels, s.leased) for s in alice.labelers] == [("alice", 2, 0)]
    bob = srv.stats(BOB)
    assert [(s.labeler_id, s.labels, s.leased) for s in bob.labelers] == [("bob", 1, 1)]
    oracle = srv.stats(ORACLE)
    assert [(s.labeler_id, s.labels, s.leased) for s in oracle.labelers] == [("oracle", 0, 0)]
    admin = srv.stats(ADMIN)
    assert [(s.labeler_id, s.labels, s.leased) for s in admin.labelers] == [
        ("alice", 2, 0), ("bob", 1, 1)]
    assert (admin.pending, admin.leased, admin.labeled, admin.offered) == (1, 1, 3, 4)


def test_list_labels_pages_in_commit_order(srv: Server) -> None:
    ids = []
    for _ in range(5):
        srv.offer()
        ids.append(srv.submit(ORACLE, srv.lease(ORACLE).query.query_id).label.request_id)

    def page(token: str, size: int) -> pb.ListLabelsResponse:
        return srv.stub.ListLabels(pb.ListLabelsRequest(page_token=token, page_size=size),
                                   metadata=md(ADMIN), timeout=TIMEOUT)

    seen: list[pb.Label] = []
    token = ""  # the first page
    sizes = []
    tokens = []
    while True:
        got = page(token, 2)
        assert got.labels  # no empty last page: the one before says there is no next
        sizes.append(len(got.labels))
        seen.extend(got.labels)
        if not got.next_page_token:
            break
        tokens.append(got.next_page_token)
        token = got.next_page_token
    assert sizes == [2, 2, 1]
    assert len(set(tokens)) == 2 and "" not in tokens
    assert [label.request_id for label in seen] == ids
    seqs = [label.seq for label in seen]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    assert all(label.labeler_id == "oracle" for label in seen)
    everything = page("", 0)  # 0: the default page size (100)
    assert list(everything.labels) == seen and everything.next_page_token == ""
    exact = page("", 5)  # a full last page: still no next one
    assert list(exact.labels) == seen and exact.next_page_token == ""
    # A token is not tied to the page size it came with.
    assert list(page(tokens[0], 1000).labels) == seen[2:]
    assert len(page("", 1000).labels) == 5
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT, lambda: page("", 1001), "1000")


@pytest.mark.parametrize("token", [
    "not a token", "%%%", "c2VxOg", "c2VxOi0x", "c2VxOjAx", "MTIz", "\u00e9t\u00e9",
    "c2VxOjk5OTk5OTk5OTk5OTk5OTk5OTk5OTk5", "A" * 5000])
def test_list_labels_refuses_a_malformed_page_token(srv: Server, token: str) -> None:
    srv.offer()
    srv.submit(ORACLE, srv.lease(ORACLE).query.query_id)
    first = srv.stub.ListLabels(pb.ListLabelsRequest(page_size=1), metadata=md(ADMIN),
                                timeout=TIMEOUT)
    assert len(first.labels) == 1 and first.next_page_token == ""
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT,
            lambda: srv.stub.ListLabels(pb.ListLabelsRequest(page_token=token),
                                        metadata=md(ADMIN), timeout=TIMEOUT),
            "page_token .* is malformed")


# -- precise errors: client strings, integer ranges, malformed messages ----------------------

LONG = "q" * 20_000  # echoed in full, the status message would pass grpcio's 16 KiB limit


@pytest.mark.parametrize("rpc", ["SubmitLabel", "ReleaseLease", "GetClip"])
def test_a_long_unknown_id_is_not_found_and_echoed_briefly(srv: Server, rpc: str) -> None:
    srv.offer()
    call = {"SubmitLabel": lambda: srv.submit(ALICE, LONG),
            "ReleaseLease": lambda: srv.release(ALICE, LONG),
            "GetClip": lambda: srv.get_clip(ALICE, LONG)}[rpc]
    error = refused(srv, grpc.StatusCode.NOT_FOUND, call)
    details = error.details() or ""
    assert f"{'q' * 64!r}… (20000 characters)" in details, details
    assert len(details) < 400, details
    assert srv.lease(ALICE).HasField("query")  # the query offered is untouched


def test_a_request_id_used_by_another_labeler_is_echoed_briefly(srv: Server) -> None:
    srv.offer()
    srv.offer()
    first, second = srv.lease(ALICE).query, srv.lease(BOB).query
    request_id = "r" * 128
    srv.submit(ALICE, first.query_id, request_id=request_id)
    error = refused(srv, grpc.StatusCode.ALREADY_EXISTS,
                    lambda: srv.submit(BOB, second.query_id, request_id=request_id))
    assert f"{'r' * 64!r}… (128 characters)" in (error.details() or "")


@pytest.mark.parametrize(("wait", "match"), [
    (duration_pb2.Duration(seconds=1, nanos=1_000_000_000), "nanos must be within"),
    (duration_pb2.Duration(nanos=-2**31), "nanos must be within"),
    (duration_pb2.Duration(seconds=1, nanos=-1), "same sign"),
    (duration_pb2.Duration(seconds=-1, nanos=1), "same sign"),
    (duration_pb2.Duration(seconds=2**63 - 1), "seconds must be within"),
    (duration_pb2.Duration(seconds=-2**63), "seconds must be within"),
    (duration_pb2.Duration(seconds=-1), "zero or positive"),
])
def test_a_wait_outside_durations_range_is_invalid(srv: Server, wait: duration_pb2.Duration,
                                                   match: str) -> None:
    srv.offer()
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT, lambda: srv.lease(ALICE, wait=wait),
            f"wait .*{match}|{match}")
    assert srv.stats(ADMIN).leased == 0
    # The largest valid Duration is a valid wait (capped at 30 s; a query is there at once).
    assert srv.lease(ALICE, wait=duration_pb2.Duration(seconds=315_576_000_000)).HasField("query")


def crafted_page_token(text: str) -> str:
    return base64.urlsafe_b64encode(f"seq:{text}".encode()).decode().rstrip("=")


@pytest.mark.parametrize("seq", [str(2**63), str(2**64), str(2**64 + 1), "-1", "+1", " 1",
                                 "1" * 5000, "0x10", "1e3", ""])
def test_a_crafted_page_token_out_of_range_is_invalid(srv: Server, seq: str) -> None:
    srv.offer()
    srv.submit(ORACLE, srv.lease(ORACLE).query.query_id)
    token = crafted_page_token(seq)
    error = refused(srv, grpc.StatusCode.INVALID_ARGUMENT,
                    lambda: srv.stub.ListLabels(pb.ListLabelsRequest(page_token=token),
                                                metadata=md(ADMIN), timeout=TIMEOUT),
                    "page_token .* is malformed")
    assert len(error.details() or "") < 400


def test_the_largest_seq_is_a_valid_page_token(srv: Server) -> None:
    srv.offer()
    srv.submit(ORACLE, srv.lease(ORACLE).query.query_id)
    page = srv.stub.ListLabels(pb.ListLabelsRequest(page_token=crafted_page_token(
        str(2**63 - 1))), metadata=md(ADMIN), timeout=TIMEOUT)
    assert list(page.labels) == [] and page.next_page_token == ""


CORRUPT = b"\x0a\x05ab"  # field 1, length 5, then only 2 bytes
BAD_UTF8 = b"\x0a\x02\xff\xfe"  # string field 1 holding bytes that are not UTF-8


def raw_call(channel: grpc.Channel, method: Any, data: bytes, token: str) -> Any:
    """Call ``method`` (a MethodDescriptor) with ``data`` as the request's bytes."""
    path = f"/{method.containing_service.full_name}/{method.name}"
    kind = {(False, False): channel.unary_unary, (False, True): channel.unary_stream,
            (True, False): channel.stream_unary,
            (True, True): channel.stream_stream}[(method.client_streaming,
                                                  method.server_streaming)]
    request = iter([data]) if method.client_streaming else data
    result = kind(path)(request, metadata=md(token), timeout=TIMEOUT)
    return list(result) if method.server_streaming else result


def every_method() -> list[Any]:
    from grpc_reflection.v1alpha import reflection_pb2

    services = [pb.DESCRIPTOR.services_by_name["LabelingService"],
                health_pb2.DESCRIPTOR.services_by_name["Health"],
                reflection_pb2.DESCRIPTOR.services_by_name["ServerReflection"]]
    # Health.List is not implemented by grpcio-health's servicer (UNIMPLEMENTED).
    return [m for s in services for m in s.methods if m.full_name != "grpc.health.v1.Health.List"]


@pytest.mark.parametrize("method", every_method(), ids=lambda m: m.full_name)
def test_a_corrupt_request_is_invalid_argument(srv: Server, method: Any) -> None:
    srv.offer()
    error = refused(srv, grpc.StatusCode.INVALID_ARGUMENT,
                    lambda: raw_call(srv.channel, method, CORRUPT, ADMIN),
                    f"not a valid {re.escape(method.input_type.full_name)} message")
    assert "Unexpected" not in (error.details() or "")


def test_a_string_that_is_not_utf8_is_invalid_argument(srv: Server) -> None:
    srv.offer()
    submit = pb.DESCRIPTOR.services_by_name["LabelingService"].methods_by_name["SubmitLabel"]
    refused(srv, grpc.StatusCode.INVALID_ARGUMENT,
            lambda: raw_call(srv.channel, submit, BAD_UTF8, ALICE), "UTF-8")
    assert srv.lease(ALICE).HasField("query")


def test_a_bug_in_a_handler_is_internal_and_its_text_stays_on_the_server(
        srv: Server, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    def broken() -> Any:
        raise OverflowError("secret internals 12345")

    srv.offer()
    monkeypatch.setattr(srv.queue, "statistics", broken)
    error = refused(srv, grpc.StatusCode.INTERNAL, lambda: srv.stats(ADMIN),
                    "GetStatistics failed inside the server")
    assert "secret" not in (error.details() or "")
    assert "secret internals 12345" in caplog.text  # logged with its traceback
    monkeypatch.undo()
    assert srv.stats(ADMIN).pending == 1


# -- GetServerInfo ---------------------------------------------------------------------------


def test_server_info_reports_the_servers_limits(make_server: Callable[..., Server]) -> None:
    config = ServerConfig(listen="127.0.0.1:0", max_message_bytes=4 * 1024 * 1024,
                          max_concurrent_rpcs=64)
    server = make_server(lease_seconds=42.5, labels_per_query=3, config=config)
    for token in (ALICE, ORACLE, ADMIN):  # any role
        info = server.stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=md(token),
                                         timeout=TIMEOUT)
        assert (info.max_message_bytes, info.max_concurrent_rpcs,
                info.per_token_concurrent_rpcs) == (4 * 1024 * 1024, 64, 16)
        assert info.lease_duration.ToNanoseconds() / 1e9 == 42.5
        assert (info.clip_chunk_bytes, info.labels_per_query) == (CHUNK_BYTES, 3)
        assert CHUNK_BYTES == 64 * 1024
        assert list(info.clip_media_types) == ['video/webm; codecs="vp8"',
                                               'video/webm; codecs="vp9"']
    # The defaults, and a server without clips.
    plain = make_server(clips=False)
    info = plain.stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=md(ORACLE),
                                    timeout=TIMEOUT)
    # Five tokens share the 1024 - 64 calls left beside the unauthenticated budget.
    assert (info.max_message_bytes, info.max_concurrent_rpcs,
            info.per_token_concurrent_rpcs) == (16 * 1024 * 1024, 1024, 192)
    assert info.lease_duration.ToNanoseconds() / 1e9 == 60.0 and info.labels_per_query == 1
    assert list(info.clip_media_types) == []
    # The message-size limit it reports is the one enforced.
    huge = "x" * (4 * 1024 * 1024)
    refused(server, grpc.StatusCode.RESOURCE_EXHAUSTED,
            lambda: server.release(ALICE, huge))


# -- graceful shutdown -----------------------------------------------------------------------


def test_stop_drains_health_ends_watches_and_lets_long_polls_finish(
        make_server: Callable[..., Server]) -> None:
    server = make_server(config=ServerConfig(listen="127.0.0.1:0", grace_seconds=3.0,
                                             drain_seconds=0.6))
    health = health_pb2_grpc.HealthStub(server.channel)
    service = "prefdist.v1.LabelingService"
    for name in ("", service):
        status = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=TIMEOUT)
        assert status.status == health_pb2.HealthCheckResponse.SERVING
    watch = server.stub.WatchQueries(pb.WatchQueriesRequest(), metadata=md(ALICE),
                                     timeout=TIMEOUT)
    next(watch)
    poll = server.stub.LeaseQuery.future(pb.LeaseQueryRequest(wait=secs(8)),
                                         metadata=md(ALICE), timeout=TIMEOUT)
    time.sleep(0.2)
    assert not poll.done()
    stopper = threading.Thread(target=server.host.stop)
    t0 = time.monotonic()
    stopper.start()
    try:
        seen = []
        while time.monotonic() - t0 < 0.5:  # within the drain
            seen.append(health.Check(health_pb2.HealthCheckRequest(service=service),
                                     timeout=TIMEOUT).status)
            if seen[-1] == health_pb2.HealthCheckResponse.NOT_SERVING:
                break
            time.sleep(0.02)
        assert seen[-1] == health_pb2.HealthCheckResponse.NOT_SERVING, seen
        overall = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=TIMEOUT)
        assert overall.status == health_pb2.HealthCheckResponse.NOT_SERVING
        with pytest.raises(grpc.RpcError) as info:
            for _ in watch:
                pass
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        finished = poll.result(timeout=TIMEOUT)  # OK, not cancelled
        assert not finished.HasField("query") and finished.HasField("retry_after")
    finally:
        stopper.join(TIMEOUT)
    assert not stopper.is_alive()
    assert time.monotonic() - t0 < 3.0
    with pytest.raises(grpc.RpcError) as info:
        health.Check(health_pb2.HealthCheckRequest(service=""), timeout=2)
    assert info.value.code() == grpc.StatusCode.UNAVAILABLE
    server.host.stop()  # idempotent


def test_stop_lets_a_submission_in_flight_commit(srv: Server,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    srv.offer()
    q = srv.lease(ALICE).query
    stall_commits(srv.store, monkeypatch, seconds=0.3)
    future = srv.stub.SubmitLabel.future(
        pb.SubmitLabelRequest(query_id=q.query_id, choice=pb.CHOICE_LEFT, request_id="inflight"),
        metadata=md(ALICE), timeout=TIMEOUT)
    time.sleep(0.1)
    srv.host.stop(grace=3)
    assert future.result(timeout=TIMEOUT).label.request_id == "inflight"
    assert srv.store.comparison_count() == 1


# -- TLS and server configuration ------------------------------------------------------------


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path]]:
    directory = tmp_path_factory.mktemp("tls")
    return {name: self_signed(directory, name) for name in ("server", "other")}


def test_tls_serves_verified_clients_and_refuses_plaintext(
        make_server: Callable[..., Server], certs: dict[str, tuple[Path, Path]]) -> None:
    cert, key = certs["server"]
    server = make_server(config=ServerConfig(listen="127.0.0.1:0", tls_cert=str(cert),
                                             tls_key=str(key)))
    server.offer()
    credentials = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
    for target in (server.host.address, f"localhost:{server.host.port}"):
        with grpc.secure_channel(target, credentials) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            who = stub.GetIdentity(pb.GetIdentityRequest(), metadata=md(ALICE), timeout=TIMEOUT)
            assert who.labeler_id == "alice"
    with grpc.secure_channel(server.host.address, credentials) as channel:
        stub = pb_grpc.LabelingServiceStub(channel)
        q = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md(ALICE), timeout=TIMEOUT).query
        assert stub.SubmitLabel(pb.SubmitLabelRequest(query_id=q.query_id, choice=pb.CHOICE_LEFT,
                                                      request_id="tls"),
                                metadata=md(ALICE), timeout=TIMEOUT).label.labeler_id == "alice"
    # The plaintext fixture channel cannot talk to a TLS server.
    with pytest.raises(grpc.RpcError) as info:
        server.stub.GetIdentity(pb.GetIdentityRequest(), metadata=md(ALICE), timeout=3)
    assert info.value.code() == grpc.StatusCode.UNAVAILABLE
    # Nor can a client that does not trust the certificate.
    untrusted = grpc.ssl_channel_credentials(root_certificates=certs["other"][0].read_bytes())
    with grpc.secure_channel(server.host.address, untrusted) as channel:
        with pytest.raises(grpc.RpcError) as info:
            pb_grpc.LabelingServiceStub(channel).GetIdentity(
                pb.GetIdentityRequest(), metadata=md(ALICE), timeout=3)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
    assert server.store.comparison_count() == 1


def test_bad_tls_configuration_is_a_value_error(
        make_server: Callable[..., Server], certs: dict[str, tuple[Path, Path]],
        tmp_path: Path) -> None:
    cert, key = certs["server"]
    with pytest.raises(ValueError, match="both a certificate and a key"):
        ServerConfig(tls_cert=str(cert))
    with pytest.raises(ValueError, match="both a certificate and a key"):
        ServerConfig(tls_key=str(key))
    missing = tmp_path / "missing.pem"
    with pytest.raises(ValueError, match=r"cannot read the TLS certificate or key.*missing\.pem"):
        make_server(config=ServerConfig(tls_cert=str(missing), tls_key=str(key)))
    with pytest.raises(ValueError, match=r"cannot read the TLS certificate or key.*missing\.pem"):
        make_server(config=ServerConfig(tls_cert=str(cert), tls_key=str(missing)))
    with pytest.raises(ValueError, match="cannot read the TLS certificate or key"):
        make_server(config=ServerConfig(tls_cert=str(tmp_path), tls_key=str(key)))  # a folder
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate\n")
    with pytest.raises(ValueError, match=r"garbage\.pem is not a PEM certificate"):
        make_server(config=ServerConfig(tls_cert=str(garbage), tls_key=str(key)))
    with pytest.raises(ValueError, match=r"garbage\.pem is not a PEM private key"):
        make_server(config=ServerConfig(tls_cert=str(cert), tls_key=str(garbage)))
    swapped = certs["other"][1]  # a valid key, but not the certificate's
    with pytest.raises(ValueError, match=r"TLS.*not a valid matching pair"):
        make_server(config=ServerConfig(tls_cert=str(cert), tls_key=str(swapped)))
    # Nothing was left listening, and a good configuration still works afterwards.
    server = make_server(config=ServerConfig(tls_cert=str(cert), tls_key=str(key)))
    assert server.host.port > 0


@pytest.mark.parametrize("listen", ["nonsense", "127.0.0.1", ":50051", "127.0.0.1:",
                                    "127.0.0.1:port", "127.0.0.1:70000"])
def test_a_malformed_listen_address_is_a_value_error(listen: str) -> None:
    with pytest.raises(ValueError, match="HOST:PORT"):
        ServerConfig(listen=listen)


def test_a_port_in_use_is_a_value_error(make_server: Callable[..., Server]) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        with pytest.raises(ValueError, match=f"cannot listen on 127.0.0.1:{port}"):
            make_server(config=ServerConfig(listen=f"127.0.0.1:{port}"))
    first = make_server()
    with pytest.raises(ValueError, match="cannot listen"):
        make_server(config=ServerConfig(listen=first.host.address))
    first.offer()
    assert first.lease(ALICE).HasField("query")  # the first server is unharmed


def test_default_listen_address_is_loopback() -> None:
    assert ServerConfig().listen.startswith("127.0.0.1:")


@pytest.mark.parametrize("kwargs", [{"max_message_bytes": 0}, {"max_message_bytes": 64 * 1024},
                                    {"max_concurrent_rpcs": 0}, {"max_concurrent_rpcs": 1},
                                    {"max_concurrent_rpcs": 8, "unauthenticated_rpcs": 8},
                                    {"unauthenticated_rpcs": 0}, {"per_token_rpcs": -1},
                                    {"grace_seconds": -1.0}, {"drain_seconds": -1.0}])
def test_server_config_refuses_nonsense_limits(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        ServerConfig(**kwargs)


# -- the token table -------------------------------------------------------------------------

T1 = "a" * 32
T2 = "b" * 32


def write_tokens(path: Path, entries: Any) -> Path:
    path.write_text(json.dumps({"tokens": entries}))
    return path


def test_token_table_from_file(tmp_path: Path) -> None:
    path = write_tokens(tmp_path / "tokens.json", [
        {"token": T1, "labeler": "alice", "role": "labeler"},
        {"token": T2, "labeler": "boss", "role": "ADMIN"},
    ])
    table = TokenTable.from_file(path)
    assert len(table) == 2
    assert table.identify(T1) == Identity("alice", Role.LABELER)
    assert table.identify(T2) == Identity("boss", Role.ADMIN)
    assert table.identify("c" * 32) is None
    assert table.identify(T1[:-1]) is None


@pytest.mark.parametrize(("content", "match"), [
    ("{not json", "not readable JSON"),
    ("[]", "must hold"),
    ('{"tokens": {}}', "must hold"),
    (json.dumps({"tokens": [{"token": T1, "labeler": "alice"}]}), "entry 0: needs exactly"),
    (json.dumps({"tokens": [{"token": T1, "labeler": "a", "role": "labeler", "x": 1}]}),
     "entry 0: needs exactly"),
    (json.dumps({"tokens": ["just-a-token"]}), "entry 0: needs exactly"),
    (json.dumps({"tokens": [{"token": T1, "labeler": "alice", "role": "boss"}]}),
     "entry 0: role must be"),
    (json.dumps({"tokens": [{"token": T1, "labeler": "", "role": "labeler"}]}),
     "entry 0: labeler must be"),
    (json.dumps({"tokens": [{"token": "short", "labeler": "alice", "role": "labeler"}]}),
     f"at least {MIN_TOKEN_LENGTH} characters"),
    (json.dumps({"tokens": [{"token": 12345678901234567890, "labeler": "alice",
                             "role": "labeler"}]}), "must be a string"),
    (json.dumps({"tokens": [{"token": T1, "labeler": "alice", "role": "labeler"},
                            {"token": T1, "labeler": "bob", "role": "oracle"}]}),
     "entry 1: the same token is given twice"),
    (json.dumps({"tokens": []}), "empty"),
])
def test_token_file_errors(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "tokens.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=match):
        TokenTable.from_file(path)


def test_a_missing_token_file_is_a_value_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        TokenTable.from_file(tmp_path / "nope.json")
    with pytest.raises(ValueError, match="not readable"):
        TokenTable.from_file(tmp_path)  # a folder


def test_token_table_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    table = TokenTable.from_env(f"alice:labeler:{T1}, oracle:oracle:{T2},")
    assert table.identify(T1) == Identity("alice", Role.LABELER)
    assert table.identify(T2) == Identity("oracle", Role.ORACLE)
    monkeypatch.setenv(TOKENS_ENV, f"me:admin:{T1}")
    assert TokenTable.from_env().identify(T1) == Identity("me", Role.ADMIN)
    # A token may itself hold colons: only the first two separate fields.
    colon = "x:y:" + "z" * 20
    assert TokenTable.from_env(f"bob:labeler:{colon}").identify(colon) == Identity(
        "bob", Role.LABELER)


@pytest.mark.parametrize(("value", "match"), [
    ("", "holds no tokens"),
    (" , ", "holds no tokens"),
    (f"alice:{T1}", "entry 0: expected labeler:role:token"),
    (f"alice:labeler:{T1},bob", "entry 1: expected labeler:role:token"),
    (f"alice:boss:{T1}", "entry 0: role must be"),
    (f":labeler:{T1}", "entry 0: labeler must be"),
    ("alice:labeler:short", f"at least {MIN_TOKEN_LENGTH} characters"),
    (f"alice:labeler:{T1},bob:oracle:{T1}", "entry 1: the same token is given twice"),
])
def test_token_env_errors(value: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TokenTable.from_env(value)


def test_token_env_default_is_the_environment_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TOKENS_ENV, raising=False)
    with pytest.raises(ValueError, match="holds no tokens"):
        TokenTable.from_env()


def test_tokens_with_spaces_are_refused() -> None:
    with pytest.raises(ValueError, match="spaces or commas"):
        TokenTable({"a" * 10 + " " + "b" * 10: Identity("alice", Role.LABELER)})


def test_generate_tokens_writes_an_owner_only_file_and_is_stable(tmp_path: Path) -> None:
    path = tmp_path / "tokens.json"
    tokens = generate_tokens(path)
    assert set(tokens) == {"local", "oracle"}
    assert all(len(t) == 64 and int(t, 16) >= 0 for t in tokens.values())
    assert tokens["local"] != tokens["oracle"]
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    table = TokenTable.from_file(path)
    assert table.identify(tokens["local"]) == Identity("local", Role.ADMIN)
    assert table.identify(tokens["oracle"]) == Identity("oracle", Role.ORACLE)
    content = path.read_bytes()
    assert generate_tokens(path) == tokens  # a resumed run keeps its tokens
    assert generate_tokens(path, [Identity("someone", Role.LABELER)]) == tokens
    assert path.read_bytes() == content
    custom = generate_tokens(tmp_path / "custom.json", [Identity("alice", Role.LABELER)])
    assert TokenTable.from_file(tmp_path / "custom.json").identify(custom["alice"]) == Identity(
        "alice", Role.LABELER)
