"""Property-based tests of the labeling API (hypothesis), over real gRPC on loopback and a
real SQLite store, against a simple model of the query queue.

Random sequences of lease, submit (valid, invalid, duplicate, for unknown queries or ones
offered before a restart),
release, lease expiry (a controlled clock) and server restarts keep three invariants:

* every acknowledged label is stored exactly once, as acknowledged (ListLabels, after every
  step), and a resubmitted request id returns it unchanged, across restarts;
* every status code is one the proto documents for that RPC, and the one the model expects;
* no call crashes the server (it answers the next call).

And any message (every field any value of its type) or any bytes, sent to every RPC, get
one of the codes the proto documents for it.

CI runs a bounded number of examples; ``HYPOTHESIS_PROFILE=long`` runs many more (see
tests/README.md or docs, "Property-based tests").
"""

from __future__ import annotations

import os
import secrets
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import pytest

hypothesis = pytest.importorskip("hypothesis")

from google.protobuf import message_factory  # noqa: E402
from google.protobuf.descriptor import FieldDescriptor  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.stateful import (  # noqa: E402
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

from prefdist.labels.store import LabelStore  # noqa: E402
from prefdist.queries.queue import LEASES_AT_CLOSE, QueryQueue  # noqa: E402
from prefdist.services.auth import Identity, Role, TokenTable, metadata  # noqa: E402
from prefdist.services.labeling import LabelingServicer  # noqa: E402
from prefdist.services.server import ServerConfig, ServiceHost  # noqa: E402
from prefdist.services.standalone import TASK, SyntheticQueries  # noqa: E402
from prefdist.v1 import labeling_pb2 as pb  # noqa: E402
from prefdist.v1 import labeling_pb2_grpc as pb_grpc  # noqa: E402

settings.register_profile(
    "ci", max_examples=int(os.environ.get("PREFDIST_HYPOTHESIS_EXAMPLES", "25")),
    stateful_step_count=30, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile(
    "long", max_examples=2000, stateful_step_count=80, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")

LEASE_SECONDS = 60.0
LABELERS = ("ann", "ben")
CALL_TIMEOUT = 10.0
# Codes each RPC may answer (the proto's file comment for every RPC, plus its own list).
COMMON = {grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED,
          grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED,
          grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.UNAVAILABLE}
DOCUMENTED = {
    "LeaseQuery": COMMON | {grpc.StatusCode.FAILED_PRECONDITION},
    "GetClip": COMMON | {grpc.StatusCode.NOT_FOUND, grpc.StatusCode.DATA_LOSS},
    "SubmitLabel": COMMON | {grpc.StatusCode.NOT_FOUND, grpc.StatusCode.ALREADY_EXISTS,
                             grpc.StatusCode.FAILED_PRECONDITION},
    "ReleaseLease": COMMON | {grpc.StatusCode.NOT_FOUND, grpc.StatusCode.FAILED_PRECONDITION},
    "WatchQueries": COMMON | {grpc.StatusCode.FAILED_PRECONDITION},
    "GetStatistics": COMMON,
    "GetIdentity": COMMON,
    "ListLabels": COMMON,
    "GetServerInfo": COMMON,
    "GetPolicyClip": COMMON | {grpc.StatusCode.NOT_FOUND, grpc.StatusCode.FAILED_PRECONDITION},
}
SERVICE = pb.DESCRIPTOR.services_by_name["LabelingService"]
assert set(DOCUMENTED) == set(SERVICE.methods_by_name), "a new RPC needs its codes here"
CHOICES = (pb.CHOICE_LEFT, pb.CHOICE_RIGHT, pb.CHOICE_TIE, pb.CHOICE_INCOMPARABLE)


class Clock:
    """The queue's clock, moved by the test: leases run out when the test says."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@dataclass
class Acked:
    labeler: str
    query_id: str
    choice: int
    seq: int


@dataclass
class Model:
    """What the server should hold and answer, by the proto's rules."""

    acked: dict[str, Acked] = field(default_factory=dict)  # request id -> label
    done: set[str] = field(default_factory=set)  # queries with their label
    leases: dict[str, tuple[str, float]] = field(default_factory=dict)  # query -> holder, end
    offered: set[str] = field(default_factory=set)  # ever, by any process over the store
    seen: list[str] = field(default_factory=list)  # the same, in the order first leased
    held: dict[str, float] = field(default_factory=dict)  # restored query -> held until

    def holder(self, query_id: str, now: float) -> str | None:
        held = self.leases.get(query_id)
        return held[0] if held is not None and held[1] > now else None


class Server:
    """A LabelingService as a run has it (queue, store, servicer, host), in this process."""

    def __init__(self, store_path: Path, tokens: TokenTable, clock: Clock) -> None:
        self.store = LabelStore(store_path)
        # As a human-feedback run has it: queries restored at a restart are withheld from new
        # leases for one lease period (their old holders' answers are taken meanwhile).
        self.queue = QueryQueue(self.store, lease_seconds=LEASE_SECONDS, clock=clock,
                                hold_restored_seconds=LEASE_SECONDS)
        self.producer = SyntheticQueries(self.queue, depth=3, steps=2, obs_shape=(2,),
                                         act_shape=(1,), pool=8, seed=0)
        self.producer.fill()  # and again after every step (not on its thread: deterministic)
        config = ServerConfig(grace_seconds=0.5)
        self.host = ServiceHost([LabelingServicer(self.queue, tokens, TASK,
                                                  server_config=config)], config)
        self.channel = grpc.insecure_channel(self.host.address)
        self.stub = pb_grpc.LabelingServiceStub(self.channel)

    def close(self) -> None:
        self.channel.close()
        self.host.stop()
        self.queue.close()
        self.store.close()


class LabelingMachine(RuleBasedStateMachine):
    store_dir: Path  # set by the test

    def __init__(self) -> None:
        super().__init__()
        self.clock = Clock()
        self.tokens = {name: secrets.token_hex(16) for name in (*LABELERS, "admin")}
        self.table = TokenTable({
            **{self.tokens[n]: Identity(n, Role.ORACLE) for n in LABELERS},
            self.tokens["admin"]: Identity("admin", Role.ADMIN)})
        self.path = self.store_dir / f"{uuid.uuid4().hex}.sqlite"
        self.model = Model()
        self.server: Server | None = None

    @initialize()
    def start(self) -> None:
        self.server = Server(self.path, self.table, self.clock)

    def teardown(self) -> None:
        if self.server is not None:
            self.server.close()

    # -- calls --------------------------------------------------------------------------
    def call(self, rpc: str, request: object, who: str) -> tuple[object | None,
                                                                  grpc.StatusCode]:
        assert self.server is not None
        try:
            reply = getattr(self.server.stub, rpc)(request, metadata=metadata(self.tokens[who]),
                                                   timeout=CALL_TIMEOUT)
        except grpc.RpcError as e:
            code = e.code()
            assert code in DOCUMENTED[rpc], f"{rpc} answered {code}: {e.details()}"
            return None, code
        return reply, grpc.StatusCode.OK

    def pick(self, pool: set[str], index: int) -> str | None:
        """The ``index``-th of ``pool`` in the order the queries were first seen: ids are
        random, but that order replays exactly (hypothesis needs the same draws)."""
        items = [q for q in self.model.seen if q in pool]
        return items[index % len(items)] if items else None

    def target(self, which: str, index: int) -> str | None:
        """A query id to name in a call: one offered and unanswered, one answered, or one
        never offered (None when the model has none of that kind yet)."""
        m = self.model
        if which == "unknown":
            return f"q-{index}-{uuid.uuid4().hex}"
        return self.pick(m.offered - m.done if which == "offered" else m.done, index)

    # -- rules --------------------------------------------------------------------------
    @rule(who=st.sampled_from(LABELERS))
    def lease(self, who: str) -> None:
        reply, code = self.call("LeaseQuery", pb.LeaseQueryRequest(), who)
        assert code == grpc.StatusCode.OK
        assert isinstance(reply, pb.LeaseQueryResponse)
        if not reply.HasField("query"):
            return
        qid, now = reply.query.query_id, self.clock.now
        assert qid not in self.model.done, "leased a query that has its label"
        assert self.model.holder(qid, now) in (None, who), "leased a query someone holds"
        assert self.model.held.get(qid, 0.0) <= now, "leased a restored query still held back"
        if qid not in self.model.offered:
            self.model.offered.add(qid)
            self.model.seen.append(qid)
        self.model.leases[qid] = (who, now + LEASE_SECONDS)

    @rule(who=st.sampled_from(LABELERS), which=st.sampled_from(
              ["offered", "offered", "offered", "done", "unknown"]),
          index=st.integers(0, 1000), choice=st.sampled_from(CHOICES))
    def submit(self, who: str, which: str, index: int, choice: int) -> None:
        m, now = self.model, self.clock.now
        qid = self.target(which, index)
        if qid is None:
            return
        rid = uuid.uuid4().hex
        reply, code = self.call("SubmitLabel", pb.SubmitLabelRequest(
            query_id=qid, choice=choice, request_id=rid), who)
        if which == "unknown":
            assert code == grpc.StatusCode.NOT_FOUND
            return
        if qid in m.done:
            assert code == grpc.StatusCode.ALREADY_EXISTS
            return
        if m.holder(qid, now) not in (None, who):
            assert code == grpc.StatusCode.FAILED_PRECONDITION
            return
        # Any query ever offered (before a restart too) takes its first answer.
        assert code == grpc.StatusCode.OK
        assert isinstance(reply, pb.SubmitLabelResponse) and not reply.duplicate
        label = reply.label
        assert (label.query_id, label.choice, label.request_id, label.labeler_id) == (
            qid, choice, rid, who)
        m.acked[rid] = Acked(who, qid, choice, label.seq)
        m.done.add(qid)
        m.leases.pop(qid, None)

    @precondition(lambda self: bool(self.model.acked))
    @rule(index=st.integers(0, 1000), same_labeler=st.booleans(),
          choice=st.sampled_from(CHOICES))
    def resubmit(self, index: int, same_labeler: bool, choice: int) -> None:
        """A retried request id: the stored label, whatever the other fields say; another
        labeler's use of it is ALREADY_EXISTS. Nothing is stored either way."""
        rid = list(self.model.acked)[index % len(self.model.acked)]  # in acknowledgement order
        acked = self.model.acked[rid]
        who = acked.labeler if same_labeler else next(n for n in LABELERS if n != acked.labeler)
        reply, code = self.call("SubmitLabel", pb.SubmitLabelRequest(
            query_id=acked.query_id, choice=choice, request_id=rid), who)
        if not same_labeler:
            assert code == grpc.StatusCode.ALREADY_EXISTS
            return
        assert code == grpc.StatusCode.OK and isinstance(reply, pb.SubmitLabelResponse)
        assert reply.duplicate
        assert (reply.label.seq, reply.label.choice, reply.label.query_id) == (
            acked.seq, acked.choice, acked.query_id)

    @rule(who=st.sampled_from(LABELERS),
          request=st.sampled_from(["empty query", "empty request id", "long request id",
                                   "unspecified choice", "unknown choice"]))
    def submit_invalid(self, who: str, request: str) -> None:
        qid = self.pick(self.model.offered - self.model.done, 0) or "q"
        fields = {"query_id": qid, "choice": pb.CHOICE_LEFT, "request_id": uuid.uuid4().hex}
        if request == "empty query":
            fields["query_id"] = ""
        elif request == "empty request id":
            fields["request_id"] = ""
        elif request == "long request id":
            fields["request_id"] = "r" * 129
        elif request == "unspecified choice":
            fields["choice"] = pb.CHOICE_UNSPECIFIED
        else:
            fields["choice"] = 99
        _, code = self.call("SubmitLabel", pb.SubmitLabelRequest(**fields), who)
        assert code == grpc.StatusCode.INVALID_ARGUMENT

    @rule(who=st.sampled_from(LABELERS), which=st.sampled_from(["offered", "done", "unknown"]),
          index=st.integers(0, 1000))
    def release(self, who: str, which: str, index: int) -> None:
        m, now = self.model, self.clock.now
        qid = self.target(which, index)
        if qid is None:
            return
        reply, code = self.call("ReleaseLease", pb.ReleaseLeaseRequest(query_id=qid), who)
        holder = m.holder(qid, now)
        if which in ("unknown", "done"):
            assert code == grpc.StatusCode.NOT_FOUND
        elif holder not in (None, who):
            assert code == grpc.StatusCode.FAILED_PRECONDITION
        else:
            assert code == grpc.StatusCode.OK and isinstance(reply, pb.ReleaseLeaseResponse)
            assert reply.released == (holder == who)
            m.leases.pop(qid, None)

    @rule()
    def leases_run_out(self) -> None:
        self.clock.now += LEASE_SECONDS + 1.0

    @rule()
    def restart(self) -> None:
        """The server stops and starts again over the same store: leases are gone; labels,
        request ids and every query offered are kept (an answer to any of them is taken).
        The queries under a live lease at the stop (or still held back) are held back for
        what was left of it."""
        assert self.server is not None
        self.server.close()
        self.server = None
        m, now = self.model, self.clock.now
        ends = [*((q, until) for q, (_, until) in m.leases.items()), *m.held.items()]
        m.held = {}
        for q, until in ends:
            if until > now and q not in m.done:
                m.held[q] = max(m.held.get(q, 0.0), until)
        m.leases.clear()
        self.server = Server(self.path, self.table, self.clock)

    @rule()
    def crash(self) -> None:
        """As :meth:`restart`, but the process dies: it leaves no record of its leases, so
        every query offered and unanswered is held back for a lease period."""
        assert self.server is not None
        self.server.close()
        self.server = None
        with LabelStore(self.path) as store:
            store.take_meta(LEASES_AT_CLOSE)  # what a process that never closed leaves
        m = self.model
        m.leases.clear()
        m.held = {q: self.clock.now + LEASE_SECONDS for q in m.offered - m.done}
        self.server = Server(self.path, self.table, self.clock)

    # -- invariants ---------------------------------------------------------------------
    @invariant()
    def every_acknowledged_label_is_stored_once(self) -> None:
        if self.server is None:
            return
        self.server.producer.fill()  # the queue full again for the next step
        labels: list[pb.Label] = []
        token = ""
        while True:
            reply, code = self.call("ListLabels", pb.ListLabelsRequest(
                page_size=1000, page_token=token), "admin")
            assert code == grpc.StatusCode.OK and isinstance(reply, pb.ListLabelsResponse)
            labels += reply.labels
            token = reply.next_page_token
            if not token:
                break
        by_request = {label.request_id: label for label in labels}
        assert len(by_request) == len(labels), "a request id is stored twice"
        assert set(by_request) == set(self.model.acked), "stored and acknowledged differ"
        for rid, acked in self.model.acked.items():
            label = by_request[rid]
            assert (label.seq, label.labeler_id, label.query_id, label.choice) == (
                acked.seq, acked.labeler, acked.query_id, acked.choice)


# -- any message, any bytes, on every RPC -------------------------------------------------------
def messages(descriptor: Any, depth: int = 0) -> st.SearchStrategy[dict[str, Any]]:
    """Keyword arguments for a message of ``descriptor``: every field present or not, with
    any value its type can hold (enum values beyond those defined included), nested
    messages (Duration, Timestamp) three deep."""
    fd = FieldDescriptor
    ints = {fd.TYPE_INT32: st.integers(-2**31, 2**31 - 1),
            fd.TYPE_SINT32: st.integers(-2**31, 2**31 - 1),
            fd.TYPE_UINT32: st.integers(0, 2**32 - 1),
            fd.TYPE_INT64: st.integers(-2**63, 2**63 - 1),
            fd.TYPE_SINT64: st.integers(-2**63, 2**63 - 1),
            fd.TYPE_UINT64: st.integers(0, 2**64 - 1),
            fd.TYPE_ENUM: st.integers(-2**31, 2**31 - 1)}
    fields: dict[str, st.SearchStrategy[Any]] = {}
    for f in descriptor.fields:
        value: st.SearchStrategy[Any]
        if f.type in ints:
            value = st.one_of(st.integers(-3, 3), ints[f.type]).filter(
                lambda v, t=f.type: v >= 0 or t not in (fd.TYPE_UINT32, fd.TYPE_UINT64))
        elif f.type == fd.TYPE_BOOL:
            value = st.booleans()
        elif f.type in (fd.TYPE_DOUBLE, fd.TYPE_FLOAT):
            value = st.floats(width=32 if f.type == fd.TYPE_FLOAT else 64)
        elif f.type == fd.TYPE_STRING:
            value = st.one_of(st.text(max_size=40), st.text(min_size=200, max_size=300),
                              st.just("x" * 20_000))
        elif f.type == fd.TYPE_BYTES:
            value = st.binary(max_size=64)
        elif f.type == fd.TYPE_MESSAGE and depth < 3:
            cls = message_factory.GetMessageClass(f.message_type)
            value = messages(f.message_type, depth + 1).map(lambda kw, c=cls: c(**kw))
        else:
            continue
        if f.is_repeated:
            value = st.lists(value, max_size=3)
        fields[f.name] = value
    return st.fixed_dictionaries({}, optional=fields)


@pytest.fixture(scope="module")
def serving(tmp_path_factory: pytest.TempPathFactory) -> Any:
    tokens = {"labeler": secrets.token_hex(16), "oracle": secrets.token_hex(16),
              "admin": secrets.token_hex(16)}
    table = TokenTable({tokens["labeler"]: Identity("lia", Role.LABELER),
                        tokens["oracle"]: Identity("ora", Role.ORACLE),
                        tokens["admin"]: Identity("adm", Role.ADMIN)})
    server = Server(tmp_path_factory.mktemp("fuzz") / "labels.sqlite", table, Clock())
    try:
        yield server, tokens
    finally:
        server.close()


def call_raw(server: Server, rpc: str, payload: bytes, token: str) -> grpc.StatusCode:
    """``payload`` as the request's bytes, as they arrive on the wire; the call's code."""
    method = SERVICE.methods_by_name[rpc]
    path = f"/{SERVICE.full_name}/{rpc}"
    md = metadata(token)
    try:
        if method.server_streaming:
            stream = server.channel.unary_stream(path)(payload, metadata=md, timeout=1.0)
            for _ in stream:  # WatchQueries never ends by itself: its deadline ends it
                pass
        else:
            server.channel.unary_unary(path)(payload, metadata=md, timeout=CALL_TIMEOUT)
    except grpc.RpcError as e:
        return e.code()
    return grpc.StatusCode.OK


def still_serving(server: Server, token: str) -> None:
    info = server.stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=metadata(token),
                                     timeout=CALL_TIMEOUT)
    assert info.max_message_bytes > 0


def allowed(rpc: str, code: grpc.StatusCode) -> bool:
    ok = {grpc.StatusCode.OK}
    if rpc == "WatchQueries":  # the test's deadline ends the stream
        ok.add(grpc.StatusCode.DEADLINE_EXCEEDED)
    return code in DOCUMENTED[rpc] | ok


@pytest.mark.slow
@settings(settings.get_profile(PROFILE), max_examples=4 * settings.get_profile(
    PROFILE).max_examples)
@given(rpc=st.sampled_from(sorted(DOCUMENTED)), role=st.sampled_from(["labeler", "oracle",
                                                                       "admin"]),
       data=st.data())
def test_any_message_on_any_rpc_gets_a_documented_code(serving: Any, rpc: str, role: str,
                                                       data: st.DataObject) -> None:
    server, tokens = serving
    method = SERVICE.methods_by_name[rpc]
    fields = data.draw(messages(method.input_type), label="fields")
    request = message_factory.GetMessageClass(method.input_type)(**fields)
    code = call_raw(server, rpc, request.SerializeToString(), tokens[role])
    assert allowed(rpc, code), f"{rpc}({fields}) as {role}: {code}"
    still_serving(server, tokens["oracle"])


@pytest.mark.slow
@settings(settings.get_profile(PROFILE), max_examples=4 * settings.get_profile(
    PROFILE).max_examples)
@given(rpc=st.sampled_from(sorted(DOCUMENTED)), payload=st.binary(max_size=300))
def test_any_bytes_on_any_rpc_get_a_documented_code(serving: Any, rpc: str,
                                                    payload: bytes) -> None:
    server, tokens = serving
    code = call_raw(server, rpc, payload, tokens["admin"])
    assert allowed(rpc, code), f"{rpc}({payload!r}): {code}"
    still_serving(server, tokens["oracle"])


@pytest.mark.slow
def test_random_call_sequences_keep_every_acknowledged_label(tmp_path: Path) -> None:
    LabelingMachine.store_dir = tmp_path
    run_state_machine_as_test(LabelingMachine, settings=settings.get_profile(PROFILE))
