"""Tokens over their life, over real gRPC on loopback: expiry, revocation and role changes at
run time (open streams included), rereading the token file on SIGHUP (a bad file keeps the
old tokens), and the tokens a human-feedback run writes."""

from __future__ import annotations

import asyncio
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import pytest
from fakes import MemoryClips, fake_segment

from prefdist.core.calls import LocalHandle
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.runtime.builder import run_tokens
from prefdist.runtime.config import RunConfig
from prefdist.runtime.reward_role import RewardModelRole
from prefdist.runtime.run import Run
from prefdist.runtime.run_dir import RunDir
from prefdist.services.auth import (
    Identity,
    Role,
    TokenEntry,
    TokenFileReloader,
    TokenTable,
    format_time,
    metadata,
    requires,
)
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

ALICE = "alice-token-0123456789a"
BOB = "bob-token-0123456789abc"
ROOT = "root-token-0123456789ab"
CAROL = "carol-token-0123456789a"
TIMEOUT = 10.0
TICKS = "/prefdist.test.AdminOnly/Ticks"


def table(**extra: TokenEntry) -> TokenTable:
    entries = {ALICE: TokenEntry(Identity("alice", Role.LABELER)),
               BOB: TokenEntry(Identity("bob", Role.LABELER)),
               ROOT: TokenEntry(Identity("root", Role.ADMIN))}
    entries.update(extra)
    return TokenTable(entries)


class AdminOnly:
    """A server stream only the admin role may call: a tick every 20 ms, forever."""

    name = "prefdist.test.AdminOnly"

    def __init__(self, tokens: TokenTable) -> None:
        self.tokens = tokens

    def add_to(self, server: grpc.aio.Server) -> None:
        handlers = {"Ticks": grpc.unary_stream_rpc_method_handler(self.Ticks)}
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(self.name,
                                                                              handlers),))

    async def close(self) -> None:
        pass

    @requires(Role.ADMIN)
    async def Ticks(self, request: bytes, context: grpc.aio.ServicerContext
                    ) -> AsyncIterator[bytes]:
        while True:
            yield b"tick"
            await asyncio.sleep(0.02)


@dataclass
class Server:
    tokens: TokenTable
    clips: MemoryClips
    queue: QueryQueue
    host: ServiceHost


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    tokens = table()
    store = LabelStore(tmp_path / "labels.sqlite")
    queue = QueryQueue(store)
    clips = MemoryClips()
    config = ServerConfig(listen="127.0.0.1:0")
    servicer = LabelingServicer(queue, tokens, TaskDescription("t", "T-v0", "x"), clips,
                                server_config=config)
    host = ServiceHost([servicer, AdminOnly(tokens)], config)
    yield Server(tokens, clips, queue, host)
    host.stop(grace=0.2)
    queue.close()
    store.close()


async def ends_with(stream: Any, code: grpc.StatusCode, within: float = 5.0) -> str:
    """Read ``stream`` until it ends, which must be with ``code`` within ``within`` s."""
    started = time.monotonic()
    with pytest.raises(grpc.aio.AioRpcError) as info:
        while True:
            await asyncio.wait_for(stream.read(), within)
            assert time.monotonic() - started < within, "the stream did not end"
    assert info.value.code() == code, info.value.details()
    return info.value.details() or ""


def test_revoking_a_token_ends_its_open_streams(server: Server) -> None:
    """Alice's WatchQueries stream (waiting for a change) and her GetClip stream (held up by
    flow control, the client not reading) end with UNAUTHENTICATED once her token is
    revoked; Bob's stream goes on; new calls with her token are refused, saying why."""
    server.queue.mark_ready(server.queue.offer(fake_segment("L", 1.0),
                                               fake_segment("R", 0.0)).id)
    big = server.clips.add("big", 16 * 1024 * 1024)  # 256 chunks, far beyond any window

    async def scenario() -> None:
        async with grpc.aio.insecure_channel(server.host.address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            info = await stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=metadata(BOB),
                                            timeout=TIMEOUT)
            assert info.per_token_concurrent_rpcs == 320  # 960 among 3 tokens
            alice_watch = stub.WatchQueries(pb.WatchQueriesRequest(), metadata=metadata(ALICE))
            bob_watch = stub.WatchQueries(pb.WatchQueriesRequest(), metadata=metadata(BOB))
            assert (await alice_watch.read()).pending == 1
            assert (await bob_watch.read()).pending == 1
            clip = stub.GetClip(pb.GetClipRequest(clip_id=big.clip_id),
                                metadata=metadata(ALICE))
            assert (await clip.read()).clip.sha256 == big.sha256
            await asyncio.sleep(0.3)  # the server fills the window and waits on the client

            changes = server.tokens.update(TokenTable({
                BOB: Identity("bob", Role.LABELER), ROOT: Identity("root", Role.ADMIN),
                CAROL: Identity("carol", Role.LABELER)}))
            assert (changes.tokens, changes.added, changes.revoked, changes.changed) == (
                3, 1, 1, 0)
            assert "revoked" in await ends_with(alice_watch, grpc.StatusCode.UNAUTHENTICATED)
            received = 1
            with pytest.raises(grpc.aio.AioRpcError) as ended:
                while True:
                    await asyncio.wait_for(clip.read(), 5)
                    received += 1
            assert ended.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert received < 256, "the whole clip went to a revoked token"

            # Bob's stream is untouched: it still sees changes.
            server.queue.offer(fake_segment("L2", 1.0), fake_segment("R2", 0.0))
            assert (await asyncio.wait_for(bob_watch.read(), 5)).pending == 2
            bob_watch.cancel()
            with pytest.raises(grpc.aio.AioRpcError) as refused:
                await stub.GetIdentity(pb.GetIdentityRequest(), metadata=metadata(ALICE),
                                       timeout=TIMEOUT)
            assert refused.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert refused.value.details() == ("token was revoked: it is no longer in the "
                                               "server's token file")
            who = await stub.GetIdentity(pb.GetIdentityRequest(), metadata=metadata(CAROL),
                                         timeout=TIMEOUT)
            assert who.labeler_id == "carol"

    asyncio.run(scenario())
    budgets = server.host.budgets
    assert budgets is not None
    deadline = time.monotonic() + 5  # the server sees Bob's cancel a moment later
    while budgets.by_token and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not budgets.by_token, "an ended call still counts"


def test_a_role_change_ends_a_stream_that_needs_the_old_role(server: Server) -> None:
    async def scenario() -> None:
        async with grpc.aio.insecure_channel(server.host.address) as channel:
            ticks = channel.unary_stream(TICKS)(b"", metadata=metadata(ROOT))
            assert await ticks.read() == b"tick"
            demoted = table(**{ROOT: TokenEntry(Identity("root", Role.LABELER))})
            assert server.tokens.update(demoted).changed == 1
            message = await ends_with(ticks, grpc.StatusCode.PERMISSION_DENIED)
            assert message == "the token's role is now labeler, and Ticks needs the admin role"
            with pytest.raises(grpc.aio.AioRpcError) as refused:
                await channel.unary_stream(TICKS)(b"", metadata=metadata(ROOT)).read()
            assert refused.value.code() == grpc.StatusCode.PERMISSION_DENIED

    asyncio.run(scenario())


def test_an_expired_token_is_refused_with_a_clear_message(server: Server) -> None:
    """A token past its expiry is refused, naming the time; a stream open when its token
    expires ends then; one whose expiry is extended meanwhile goes on."""
    now = time.time()
    server.tokens.update(table(**{
        CAROL: TokenEntry(Identity("carol", Role.LABELER), expires=now - 60),
        ROOT: TokenEntry(Identity("root", Role.ADMIN), expires=now + 0.8),
        ALICE: TokenEntry(Identity("alice", Role.LABELER), expires=now + 0.8)}))

    async def scenario() -> None:
        async with grpc.aio.insecure_channel(server.host.address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            with pytest.raises(grpc.aio.AioRpcError) as refused:
                await stub.GetIdentity(pb.GetIdentityRequest(), metadata=metadata(CAROL),
                                       timeout=TIMEOUT)
            assert refused.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert refused.value.details() == (
                f"token of 'carol' expired at {format_time(now - 60)}; ask the run's admin "
                "for a new one")
            ticks = channel.unary_stream(TICKS)(b"", metadata=metadata(ROOT))
            watch = stub.WatchQueries(pb.WatchQueriesRequest(), metadata=metadata(ALICE))
            assert await ticks.read() == b"tick" and (await watch.read()).pending == 0
            server.tokens.update(table(**{  # Alice's token now lasts an hour more
                ROOT: TokenEntry(Identity("root", Role.ADMIN), expires=now + 0.8),
                ALICE: TokenEntry(Identity("alice", Role.LABELER), expires=now + 3600)}))
            message = await ends_with(ticks, grpc.StatusCode.UNAUTHENTICATED, within=5)
            assert message.startswith("token of 'root' expired at ")
            assert time.time() >= now + 0.8
            server.queue.offer(fake_segment("L", 1.0), fake_segment("R", 0.0))
            assert (await asyncio.wait_for(watch.read(), 5)).pending == 1
            watch.cancel()

    asyncio.run(scenario())


def write(path: Path, entries: list[dict[str, Any]]) -> Path:
    path.write_text(json.dumps({"tokens": entries}))
    return path


def test_token_file_expiry(tmp_path: Path) -> None:
    path = write(tmp_path / "tokens.json", [
        {"token": ALICE, "labeler": "alice", "role": "labeler",
         "expires": "2030-01-31T19:00:00+01:00"},
        {"token": BOB, "labeler": "bob", "role": "labeler", "expires": "2020-06-01T00:00:00Z"},
        {"token": ROOT, "labeler": "root", "role": "admin"}])
    tokens = TokenTable.from_file(path)
    assert tokens.identify(ALICE) == Identity("alice", Role.LABELER)
    assert tokens.identify(BOB) is None  # expired
    assert tokens.authenticate(BOB) == ("token of 'bob' expired at 2020-06-01T00:00:00Z; ask "
                                        "the run's admin for a new one")
    found = tokens.authenticate(ALICE)
    assert not isinstance(found, str) and format_time(found.expires or 0) == \
        "2030-01-31T18:00:00Z"
    # It crosses processes (a Ray role) with its tokens and without its open streams.
    copy = pickle.loads(pickle.dumps(tokens))
    assert copy.identify(ALICE) == Identity("alice", Role.LABELER) and len(copy) == 3


@pytest.mark.parametrize(("expires", "match"), [
    (12345, "expires must be an RFC 3339 time string"),
    ("tomorrow", "expires 'tomorrow' is not an RFC 3339 time"),
    ("2030-01-31T18:00:00", "expires .2030-01-31T18:00:00. names no time zone"),
])
def test_token_file_expiry_errors(tmp_path: Path, expires: Any, match: str) -> None:
    path = write(tmp_path / "tokens.json", [
        {"token": ALICE, "labeler": "alice", "role": "labeler", "expires": expires}])
    with pytest.raises(ValueError, match=f"entry 0: {match}"):
        TokenTable.from_file(path)


def test_a_bad_token_file_on_reread_keeps_the_old_tokens(tmp_path: Path) -> None:
    """The standalone server rereads its token file on SIGHUP: an added token works and a
    removed one is refused at once; a file that does not parse (broken JSON, a bad entry)
    changes nothing, and the server says why on stderr and keeps serving."""
    path = write(tmp_path / "tokens.json", [{"token": ALICE, "labeler": "alice",
                                             "role": "oracle"}])
    port_file, log = tmp_path / "port", tmp_path / "server.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "prefdist.services.standalone", "--store",
             str(tmp_path / "labels.sqlite"), "--tokens", str(path), "--listen", "127.0.0.1:0",
             "--port-file", str(port_file), "--depth", "8", "--pool", "4",
             "--grace-seconds", "0.5"], stdout=out, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while not port_file.exists():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.02)
        channel = grpc.insecure_channel(f"127.0.0.1:{int(port_file.read_text())}")
        stub = pb_grpc.LabelingServiceStub(channel)

        def who(token: str) -> str | grpc.StatusCode:
            try:
                return stub.GetIdentity(pb.GetIdentityRequest(), metadata=metadata(token),
                                        timeout=TIMEOUT).labeler_id
            except grpc.RpcError as e:
                return e.code()

        def hang_up_and_wait_for(line: str) -> None:
            seen = log.read_text().count(line)
            proc.send_signal(signal.SIGHUP)
            deadline = time.monotonic() + 10
            while log.read_text().count(line) == seen:
                assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.02)

        assert who(ALICE) == "alice" and who(BOB) == grpc.StatusCode.UNAUTHENTICATED
        write(path, [{"token": BOB, "labeler": "bob", "role": "oracle"}])
        hang_up_and_wait_for("(1 added, 1 revoked, 0 changed)")
        assert who(BOB) == "bob" and who(ALICE) == grpc.StatusCode.UNAUTHENTICATED
        for broken, why in (("{not json", "is not readable JSON"),
                            (json.dumps({"tokens": [{"token": ALICE, "labeler": "alice",
                                                     "role": "boss"}]}),
                             "entry 0: role must be labeler, oracle, admin or agent")):
            path.write_text(broken)
            hang_up_and_wait_for("tokens not reread, the previous ones stay in force")
            assert why in log.read_text().splitlines()[-1]
            assert who(BOB) == "bob" and who(ALICE) == grpc.StatusCode.UNAUTHENTICATED
        lease = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=metadata(BOB),
                                timeout=TIMEOUT)
        assert lease.HasField("query")  # still serving
        channel.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, log.read_text()


def test_a_run_rereads_its_token_file_on_sighup(tmp_path: Path) -> None:
    """The driver's SIGHUP handler rereads RUN_DIR's token file and hands the table to the
    reward-model role that serves; a bad file leaves the served tokens alone."""
    path = write(tmp_path / "tokens.json", [{"token": ALICE, "labeler": "alice",
                                             "role": "labeler"}])
    served = TokenTable.from_file(path)

    class Serving:
        def update_tokens(self, tokens: TokenTable) -> Any:
            return served.update(tokens)

    role = RewardModelRole.__new__(RewardModelRole)  # only its update_tokens is called
    role.serving = Serving()  # type: ignore[assignment]
    notices: list[str] = []
    run = Run(RunConfig(task="pendulum", feedback="human"), tmp_path / "run", notice=notices.append)
    run.services = {"tokens": str(path)}

    def hang_up() -> None:
        count = len(notices)
        os.kill(os.getpid(), signal.SIGHUP)
        deadline = time.monotonic() + 10
        while len(notices) == count:
            assert time.monotonic() < deadline
            time.sleep(0.01)

    before = signal.getsignal(signal.SIGHUP)
    with run._tokens_reread_on_sighup(LocalHandle(role)):
        write(path, [{"token": BOB, "labeler": "bob", "role": "labeler"}])
        hang_up()
        assert served.identify(BOB) == Identity("bob", Role.LABELER)
        assert served.identify(ALICE) is None
        assert notices[-1] == f"tokens reread from {path}: 1 tokens (1 added, 1 revoked, " \
                              "0 changed)"
        path.write_text("")
        hang_up()
        assert notices[-1].startswith("tokens not reread, the previous ones stay in force: ")
        assert served.identify(BOB) == Identity("bob", Role.LABELER)
    assert signal.getsignal(signal.SIGHUP) is before


def test_reloader_reports_a_serving_process_that_is_gone(tmp_path: Path) -> None:
    path = write(tmp_path / "tokens.json", [{"token": ALICE, "labeler": "a", "role": "admin"}])

    def gone(tokens: TokenTable) -> Any:
        raise RuntimeError("the reward model's process died")

    logs: list[str] = []
    reloader = TokenFileReloader(path, gone, logs.append)
    try:
        assert not reloader.reload()
        assert "not installed" in logs[-1] and "process died" in logs[-1]
    finally:
        reloader.close()


@pytest.mark.parametrize(("feedback", "names"), [
    ("human", {"local": "admin", "oracle": "oracle", "labeler": "labeler"}),
    ("oracle", {"local": "admin", "oracle": "oracle"}),
])
def test_a_run_writes_tokens_for_its_feedback(tmp_path: Path, feedback: str,
                                              names: dict[str, str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A human-feedback run writes a labeler token beside the admin and oracle ones; a
    resumed run keeps its file as it is (a token its admin removed stays removed)."""
    monkeypatch.delenv("PREFDIST_TOKENS", raising=False)
    run_dir = RunDir(tmp_path)
    tokens, where, printed = run_tokens(RunConfig(task="pendulum", feedback=feedback),
                                        run_dir, None)
    assert where == str(run_dir.tokens) and set(printed) == set(names)
    written = json.loads(run_dir.tokens.read_text())["tokens"]
    assert {t["labeler"]: t["role"] for t in written} == names
    for t in written:
        assert tokens.identify(t["token"]) == Identity(t["labeler"], Role[t["role"].upper()])
    kept = [t for t in written if t["labeler"] != "oracle"]
    run_dir.tokens.write_text(json.dumps({"tokens": kept}))
    again, _, printed = run_tokens(RunConfig(task="pendulum", feedback=feedback), run_dir, None)
    assert len(again) == len(kept) and "oracle" not in printed
