"""Call budgets over real gRPC on loopback: a flood of unauthenticated streams or one token's
flood of calls leaves other callers their share; a refused call says when to retry."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import pytest
from fakes import MemoryClips, fake_segment
from google.protobuf import (
    any_pb2,
    descriptor_pb2,
    descriptor_pool,
    duration_pb2,
    message_factory,
)
from grpc_health.v1 import health_pb2, health_pb2_grpc

from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.services.auth import Identity, Role, TokenTable, metadata
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

ORACLE = "oracle-token-0123456789"
ALICE = "alice-token-0123456789a"
BOB = "bob-token-0123456789abc"
TIMEOUT = 10.0


@dataclass
class Server:
    store: LabelStore
    queue: QueryQueue
    host: ServiceHost
    n: int = 0

    def offer(self, k: int = 1) -> None:
        for _ in range(k):
            self.n += 1
            query = self.queue.offer(fake_segment(f"L{self.n}", 1.0),
                                     fake_segment(f"R{self.n}", 0.0))
            self.queue.mark_ready(query.id)


@pytest.fixture
def make_server(tmp_path: Path) -> Iterator[Any]:
    made: list[Server] = []

    def make(config: ServerConfig) -> Server:
        store = LabelStore(tmp_path / f"labels{len(made)}.sqlite")
        queue = QueryQueue(store)
        tokens = TokenTable({ORACLE: Identity("oracle", Role.ORACLE),
                             ALICE: Identity("alice", Role.LABELER),
                             BOB: Identity("bob", Role.LABELER)})
        servicer = LabelingServicer(queue, tokens, TaskDescription("t", "T-v0", "x"),
                                    MemoryClips(), server_config=config)
        server = Server(store, queue, ServiceHost([servicer], config))
        made.append(server)
        return server

    yield make
    for server in made:
        server.host.stop(grace=0.2)
        server.queue.close()
        server.store.close()


def retry_info_seconds(trailers: Any) -> float:
    """The google.rpc.RetryInfo delay in ``grpc-status-details-bin``, decoded with protobuf
    itself (from a descriptor of google.rpc.Status and RetryInfo built here: this machine
    has no googleapis protos)."""
    pool = descriptor_pool.DescriptorPool()
    for file in (any_pb2.DESCRIPTOR, duration_pb2.DESCRIPTOR):
        pool.AddSerializedFile(file.serialized_pb)
    proto = descriptor_pb2.FileDescriptorProto(
        name="google/rpc/test_status.proto", package="google.rpc", syntax="proto3",
        dependency=["google/protobuf/any.proto", "google/protobuf/duration.proto"])
    status = proto.message_type.add(name="Status")
    status.field.add(name="code", number=1, type=5, label=1)  # int32
    status.field.add(name="message", number=2, type=9, label=1)  # string
    status.field.add(name="details", number=3, type=11, label=3,
                     type_name=".google.protobuf.Any")
    retry = proto.message_type.add(name="RetryInfo")
    retry.field.add(name="retry_delay", number=1, type=11, label=1,
                    type_name=".google.protobuf.Duration")
    pool.Add(proto)
    status_cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("google.rpc.Status"))
    retry_cls = message_factory.GetMessageClass(
        pool.FindMessageTypeByName("google.rpc.RetryInfo"))
    raw = dict(trailers)["grpc-status-details-bin"]
    decoded = status_cls.FromString(raw)
    assert decoded.code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]
    assert "retry after 1 s" in decoded.message
    (detail,) = decoded.details
    assert detail.type_url == "type.googleapis.com/google.rpc.RetryInfo"
    return retry_cls.FromString(detail.value).retry_delay.ToNanoseconds() / 1e9


async def _hold_watches(address: str, n: int, channels: int
                        ) -> tuple[list[grpc.aio.Call], list[grpc.aio.AioRpcError],
                                   list[grpc.aio.Channel]]:
    """Open ``n`` Health.Watch streams without a token; return those the server keeps open
    (their first message read) and the refusals."""
    chans = [grpc.aio.insecure_channel(address) for _ in range(channels)]
    stubs = [health_pb2_grpc.HealthStub(c) for c in chans]
    calls = [stubs[i % channels].Watch(health_pb2.HealthCheckRequest()) for i in range(n)]

    async def first(call: grpc.aio.Call) -> grpc.aio.AioRpcError | None:
        try:
            reply = await call.read()
        except grpc.aio.AioRpcError as e:
            return e
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        return None

    results = await asyncio.gather(*(first(c) for c in calls))
    held = [c for c, r in zip(calls, results, strict=True) if r is None]
    return held, [r for r in results if r is not None], chans


def test_unauthenticated_watch_flood_leaves_an_oracle_working(make_server: Any) -> None:
    """The outside probe of issue 16: 1,100 Health.Watch streams with no token used to take
    the whole 1,024-call cap, and an oracle's LeaseQuery and SubmitLabel got
    RESOURCE_EXHAUSTED. Now the unauthenticated budget (64, of which 48 for streams) holds
    the first ones open and refuses the rest at once with a retry hint; while the flood keeps
    retrying, the oracle leases and submits as usual and Health.Check still answers."""
    server = make_server(ServerConfig(listen="127.0.0.1:0"))
    server.offer(30)
    address = server.host.address

    async def scenario() -> None:
        held, refused, chans = await _hold_watches(address, 1100, channels=11)
        assert len(held) == 48 and len(refused) == 1100 - 48
        first = refused[0]
        assert first.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, first.details()
        assert "unauthenticated streams" in first.details()
        assert dict(first.trailing_metadata())["retry-after"] == "1"
        assert retry_info_seconds(first.trailing_metadata()) == 1.0

        stop = asyncio.Event()

        async def keep_flooding() -> int:  # an attacker ignoring the hint
            tries = 0
            stub = health_pb2_grpc.HealthStub(chans[0])
            while not stop.is_set():
                batch = [stub.Watch(health_pb2.HealthCheckRequest()) for _ in range(50)]
                for call in batch:
                    with pytest.raises(grpc.aio.AioRpcError) as info:
                        await call.read()
                    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
                tries += len(batch)
            return tries

        flood = asyncio.create_task(keep_flooding())
        async with grpc.aio.insecure_channel(address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            md = metadata(ORACLE)
            for _ in range(20):
                lease = await stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md,
                                              timeout=TIMEOUT)
                assert lease.HasField("query")
                label = await stub.SubmitLabel(pb.SubmitLabelRequest(
                    query_id=lease.query.query_id, choice=pb.CHOICE_LEFT,
                    request_id=uuid.uuid4().hex), metadata=md, timeout=TIMEOUT)
                assert label.label.labeler_id == "oracle" and not label.duplicate
            watch = stub.WatchQueries(pb.WatchQueriesRequest(), metadata=md, timeout=TIMEOUT)
            assert (await watch.read()).pending == 10  # a token's stream opens too
            watch.cancel()
            check = await health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(), timeout=TIMEOUT)
            assert check.status == health_pb2.HealthCheckResponse.SERVING
        stop.set()
        assert await flood > 0
        for call in held:
            call.cancel()
        for chan in chans:
            await chan.close()
        # The budget is given back as the streams end.
        deadline = time.monotonic() + 5
        async with grpc.aio.insecure_channel(address) as channel:
            while True:
                again, no, _ = await _hold_watches(address, 48, channels=1)
                for call in again:
                    call.cancel()
                if not no or time.monotonic() > deadline:
                    break
                await asyncio.sleep(0.05)
            assert len(again) == 48

    asyncio.run(scenario())
    assert server.store.comparison_count() == 20


def test_one_tokens_flood_does_not_starve_another_token(make_server: Any) -> None:
    """64 calls in all: 8 unauthenticated, and each of the 3 tokens a share of the other 56
    (18). Alice opens 40 WatchQueries streams and keeps them: 18 stay open, 22 are refused
    with RESOURCE_EXHAUSTED and a retry hint naming her share. Bob, meanwhile, leases,
    submits and watches as if Alice were not there."""
    config = ServerConfig(listen="127.0.0.1:0", max_concurrent_rpcs=64)
    server = make_server(config)
    server.offer(5)
    assert config.token_share(3) == 18

    async def scenario() -> None:
        async with grpc.aio.insecure_channel(server.host.address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            info = await stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=metadata(BOB),
                                            timeout=TIMEOUT)
            assert (info.max_concurrent_rpcs, info.per_token_concurrent_rpcs) == (64, 18)
            alice = [stub.WatchQueries(pb.WatchQueriesRequest(), metadata=metadata(ALICE))
                     for _ in range(40)]

            async def first(call: grpc.aio.Call) -> grpc.aio.AioRpcError | None:
                try:
                    await call.read()
                except grpc.aio.AioRpcError as e:
                    return e
                return None

            results = await asyncio.gather(*(first(c) for c in alice))
            refused = [r for r in results if r is not None]
            assert len(refused) == 22
            assert {r.code() for r in refused} == {grpc.StatusCode.RESOURCE_EXHAUSTED}
            assert "18 calls in flight, its share of the server's 56" in refused[0].details()
            assert dict(refused[0].trailing_metadata())["retry-after"] == "1"
            # Bob is unaffected: unary calls and a stream of his own.
            md = metadata(BOB)
            for _ in range(5):
                lease = await stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md,
                                              timeout=TIMEOUT)
                await stub.SubmitLabel(pb.SubmitLabelRequest(
                    query_id=lease.query.query_id, choice=pb.CHOICE_RIGHT,
                    request_id=uuid.uuid4().hex), metadata=md, timeout=TIMEOUT)
            bobs = [stub.WatchQueries(pb.WatchQueriesRequest(), metadata=md)
                    for _ in range(18)]
            assert all(r is None for r in await asyncio.gather(*(first(c) for c in bobs)))
            # Alice's own unary calls wait for her streams to end, and then go through.
            with pytest.raises(grpc.aio.AioRpcError) as info_:
                await stub.GetIdentity(pb.GetIdentityRequest(), metadata=metadata(ALICE),
                                       timeout=TIMEOUT)
            assert info_.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            for call in alice + bobs:
                call.cancel()
            deadline = time.monotonic() + 5
            while True:
                try:
                    who = await stub.GetIdentity(pb.GetIdentityRequest(),
                                                 metadata=metadata(ALICE), timeout=TIMEOUT)
                    break
                except grpc.aio.AioRpcError as e:
                    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
                    assert time.monotonic() < deadline
                    await asyncio.sleep(0.02)
            assert who.labeler_id == "alice"

    asyncio.run(scenario())
    assert server.store.comparison_count() == 5


def test_calls_without_an_accepted_token_use_the_unauthenticated_budget(
        make_server: Any) -> None:
    """A call with an unknown token still gets its precise UNAUTHENTICATED; while such calls
    are in flight they hold unauthenticated slots, never a token's."""
    server = make_server(ServerConfig(listen="127.0.0.1:0", max_concurrent_rpcs=64))
    budgets = server.host.budgets
    assert budgets is not None and budgets.unauthenticated == 8
    with grpc.insecure_channel(server.host.address) as channel:
        stub = pb_grpc.LabelingServiceStub(channel)
        with pytest.raises(grpc.RpcError) as info:
            stub.GetIdentity(pb.GetIdentityRequest(), metadata=metadata("x" * 20),
                             timeout=TIMEOUT)
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert info.value.details() == "unknown token"
        assert stub.GetIdentity(pb.GetIdentityRequest(), metadata=metadata(ALICE),
                                timeout=TIMEOUT).labeler_id == "alice"
    deadline = time.monotonic() + 5  # a call's slot is given back as its task ends, just
    while budgets.token_calls and time.monotonic() < deadline:  # after its reply
        time.sleep(0.01)
    assert budgets.token_calls == 0 and not budgets.by_token
    assert budgets.unauthenticated_calls == 0


@pytest.mark.parametrize(("kwargs", "share"), [
    ({}, 320),  # 1024 - 64 among 3 tokens
    ({"per_token_rpcs": 100}, 100),
    ({"max_concurrent_rpcs": 64, "unauthenticated_rpcs": 4}, 20),
    ({"max_concurrent_rpcs": 32}, 16),  # 28 for tokens: 9 each, but at least 16
])
def test_token_share(kwargs: dict[str, int], share: int) -> None:
    assert ServerConfig(**kwargs).token_share(3) == share
