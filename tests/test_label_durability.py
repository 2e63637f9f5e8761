"""Acknowledged labels survive SIGKILL: the standalone LabelingService, killed mid-load and
restarted over the same store, holds every label it answered OK exactly once, and answers a
resubmission of each with the original label (``duplicate``) without storing anything. A
label whose submission the kill cut off is accepted after the restart (the query it answers
is offered again), once."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import grpc

from prefdist.services.auth import Identity, Role, generate_tokens, metadata
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

CLIENTS = 8
KILL_AFTER_ACKS = 300  # labels acknowledged before the kill (all clients together)
CALL_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Ack:
    token: str
    query_id: str
    choice: int
    request_id: str
    seq: int


class Standalone:
    """``python -m prefdist.services.standalone`` on 127.0.0.1, any free port."""

    def __init__(self, tmp: Path, store: Path, tokens: Path) -> None:
        self.port_file = tmp / "port"
        self.port_file.unlink(missing_ok=True)  # a killed server leaves its port file
        self.log = open(tmp / "server.log", "ab")  # noqa: SIM115 (closed in wait)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "prefdist.services.standalone", "--store", str(store),
             "--tokens", str(tokens), "--listen", "127.0.0.1:0", "--port-file",
             str(self.port_file), "--depth", "2048", "--pool", "64", "--grace-seconds", "1"],
            stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while not self.port_file.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                raise AssertionError("the standalone server did not start: "
                                     + (tmp / "server.log").read_text())
            time.sleep(0.02)
        self.address = f"127.0.0.1:{int(self.port_file.read_text())}"

    def wait(self) -> int:
        code = self.proc.wait(timeout=30)
        self.log.close()
        return code


def stored(store: Path) -> dict[str, tuple[str, int, int, int]]:
    """request id -> (query id, choice, seq, how many rows carry it), read-only."""
    conn = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    try:
        rows = conn.execute("SELECT request_id, query_id, choice, id FROM comparisons").fetchall()
    finally:
        conn.close()
    out: dict[str, tuple[str, int, int, int]] = {}
    for request_id, query_id, choice, seq in rows:
        n = out[request_id][3] + 1 if request_id in out else 1
        out[request_id] = (query_id, choice, seq, n)
    return out


def label_until_stopped(address: str, token: str, stop: threading.Event, acks: list[Ack],
                        unknown: list[tuple[str, str, int, str]], lock: threading.Lock) -> None:
    """Lease + submit until ``stop`` or the server goes away. A submit that fails has an
    unknown outcome (the server may have died after committing it): kept in ``unknown``."""
    md = metadata(token)
    with grpc.insecure_channel(address) as channel:
        stub = pb_grpc.LabelingServiceStub(channel)
        while not stop.is_set():
            try:
                lease = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md,
                                        timeout=CALL_TIMEOUT_S)
            except grpc.RpcError:
                return
            assert lease.HasField("query"), "the producer fell behind"
            q = lease.query
            choice = pb.CHOICE_LEFT if q.left.true_return >= q.right.true_return \
                else pb.CHOICE_RIGHT
            request_id = uuid.uuid4().hex
            try:
                reply = stub.SubmitLabel(
                    pb.SubmitLabelRequest(query_id=q.query_id, choice=choice,
                                          request_id=request_id),
                    metadata=md, timeout=CALL_TIMEOUT_S)
            except grpc.RpcError:
                with lock:
                    unknown.append((token, q.query_id, choice, request_id))
                return
            assert not reply.duplicate and reply.label.request_id == request_id
            with lock:
                acks.append(Ack(token, q.query_id, choice, request_id, reply.label.seq))


def resubmit(address: str, items: list[tuple[str, str, int, str]]
             ) -> list[pb.SubmitLabelResponse | grpc.StatusCode]:
    """Submit each (token, query id, choice, request id) again, from a few threads."""
    results: list[pb.SubmitLabelResponse | grpc.StatusCode | None] = [None] * len(items)

    def work(start: int) -> None:
        with grpc.insecure_channel(address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            for i in range(start, len(items), 4):
                token, query_id, choice, request_id = items[i]
                try:
                    results[i] = stub.SubmitLabel(
                        pb.SubmitLabelRequest(query_id=query_id, choice=choice,
                                              request_id=request_id),
                        metadata=metadata(token), timeout=CALL_TIMEOUT_S)
                except grpc.RpcError as e:
                    results[i] = e.code()

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r is not None for r in results)
    return results  # type: ignore[return-value]


def test_acknowledged_labels_survive_sigkill_and_resubmission_is_idempotent(
        tmp_path: Path) -> None:
    store, token_file = tmp_path / "labels.sqlite", tmp_path / "tokens.json"
    tokens = list(generate_tokens(token_file, [Identity(f"oracle-{i}", Role.ORACLE)
                                               for i in range(CLIENTS)]).values())
    server = Standalone(tmp_path, store, token_file)
    acks: list[Ack] = []
    unknown: list[tuple[str, str, int, str]] = []
    lock = threading.Lock()
    stop = threading.Event()
    clients = [threading.Thread(target=label_until_stopped,
                                args=(server.address, tokens[i], stop, acks, unknown, lock))
               for i in range(CLIENTS)]
    for t in clients:
        t.start()
    deadline = time.monotonic() + 30
    while len(acks) < KILL_AFTER_ACKS and time.monotonic() < deadline:
        time.sleep(0.005)
    server.proc.send_signal(signal.SIGKILL)  # mid-load: submissions are in flight
    assert server.wait() == -signal.SIGKILL
    stop.set()
    for t in clients:
        t.join(timeout=CALL_TIMEOUT_S * 2)
    assert len(acks) >= KILL_AFTER_ACKS

    restarted = Standalone(tmp_path, store, token_file)
    try:
        # Every acknowledged label is stored exactly once, as acknowledged.
        rows = stored(store)
        for ack in acks:
            assert ack.request_id in rows, "an acknowledged label was lost"
            query_id, choice, seq, n = rows[ack.request_id]
            assert (query_id, choice, seq, n) == (ack.query_id, ack.choice, ack.seq, 1)
        count = len(rows)

        # Resubmitting each (same query id, same choice) returns the original label.
        again = resubmit(restarted.address,
                         [(a.token, a.query_id, a.choice, a.request_id) for a in acks])
        for ack, reply in zip(acks, again, strict=True):
            assert isinstance(reply, pb.SubmitLabelResponse), reply
            assert reply.duplicate
            assert (reply.label.seq, reply.label.query_id, reply.label.choice,
                    reply.label.request_id) == (ack.seq, ack.query_id, ack.choice,
                                                ack.request_id)
        # A submission cut off by the kill: retrying returns the label if it was stored, and
        # stores it now if it was not (its query was offered before the kill, so it is
        # offered again, under its id).
        for item, reply in zip(unknown, resubmit(restarted.address, unknown), strict=True):
            assert isinstance(reply, pb.SubmitLabelResponse), reply
            assert reply.duplicate == (item[3] in rows)
            assert (reply.label.query_id, reply.label.request_id) == (item[1], item[3])
        late = sum(item[3] not in rows for item in unknown)
        count += late
        after = stored(store)
        assert len(after) == count, "a resubmission stored something twice"
        assert all(n == 1 for *_, n in after.values())

        # The restarted server keeps serving new labels.
        with grpc.insecure_channel(restarted.address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            md = metadata(tokens[0])
            q = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md, timeout=5).query
            reply = stub.SubmitLabel(pb.SubmitLabelRequest(
                query_id=q.query_id, choice=pb.CHOICE_TIE, request_id="after-restart"),
                metadata=md, timeout=5)
            assert not reply.duplicate and reply.label.seq > max(a.seq for a in acks)
    finally:
        restarted.proc.send_signal(signal.SIGTERM)
        assert restarted.wait() == 0  # a graceful stop
    assert not restarted.port_file.exists()
    assert len(stored(store)) == count + 1
