"""The synthetic oracle as an external gRPC client (``prefdist oracle --target HOST:PORT``).

It is just another labeler of the public API: it leases queries with an oracle-role token
(which makes the service include each clip's true return), answers with
:meth:`prefdist.labels.oracle.SyntheticOracle.preference_from_returns` — the same rule, noise
options included, as the in-process oracle — and submits with a fresh request id, retrying a
submission whose reply was lost under the same id so that no label is stored twice.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass

import grpc

from prefdist.labels.oracle import SyntheticOracle
from prefdist.services.auth import metadata
from prefdist.services.convert import duration
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

LEASE_WAIT_S = 5.0
# CANCELLED too: a server shutting down cancels the calls still in flight.
_RETRYABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED,
              grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.CANCELLED)


class OracleClientError(RuntimeError):
    """The oracle cannot work against this server (bad token, wrong role, unreachable)."""


@dataclass
class OracleReport:
    labels: int = 0
    duplicates: int = 0  # submissions the server already had (a retry whose first reply was lost)
    refused: int = 0  # queries answered by someone else first, or whose lease was taken


def _details(e: grpc.RpcError) -> str:
    return f"{e.code().name}: {e.details()}"


def run_oracle(channel: grpc.Channel, token: str, oracle: SyntheticOracle, *,
               max_labels: int | None = None, gone_after_s: float = 10.0,
               log: Callable[[str], None] = lambda line: None,
               stop: Callable[[], bool] = lambda: False) -> OracleReport:
    """Label until ``max_labels`` are stored, ``stop()`` says so, or the server has been
    unreachable for ``gone_after_s`` seconds (a finished training run shuts its services
    down); returns what was done. Raises OracleClientError when the token is refused, is not
    an oracle-role token, or the server never answers."""
    stub = pb_grpc.LabelingServiceStub(channel)
    md = metadata(token)
    report = OracleReport()
    try:
        who = stub.GetIdentity(pb.GetIdentityRequest(), metadata=md, timeout=gone_after_s,
                               wait_for_ready=True)
    except grpc.RpcError as e:
        if e.code() in _RETRYABLE:
            raise OracleClientError(f"no labeling service answered within {gone_after_s:.0f}"
                                    f" s ({_details(e)})") from None
        raise OracleClientError(f"the service refused this token ({_details(e)})") from None
    if who.role != pb.ROLE_ORACLE:
        raise OracleClientError(
            f"token of {who.labeler_id!r} has role {pb.Role.Name(who.role)}; the oracle needs "
            "an oracle-role token (only those receive the true returns it answers by)")
    log(f"labeling as {who.labeler_id!r}")
    unreachable_since: float | None = None
    while not stop() and (max_labels is None or report.labels < max_labels):
        try:
            reply = stub.LeaseQuery(pb.LeaseQueryRequest(wait=duration(LEASE_WAIT_S)),
                                    metadata=md, timeout=LEASE_WAIT_S + 5.0)
            unreachable_since = None
        except grpc.RpcError as e:
            if e.code() not in _RETRYABLE:
                raise OracleClientError(f"LeaseQuery failed ({_details(e)})") from None
            now = time.monotonic()
            unreachable_since = unreachable_since or now
            if now - unreachable_since >= gone_after_s:
                log(f"the service is gone ({_details(e)}); stopping")
                break
            time.sleep(0.5)
            continue
        if not reply.HasField("query"):
            continue
        query = reply.query
        if not (query.left.HasField("true_return") and query.right.HasField("true_return")):
            raise OracleClientError("the service sent a query without true returns")
        choice = int(oracle.preference_from_returns([query.left.true_return],
                                                    [query.right.true_return])[0])
        outcome = _submit(stub, md, query.query_id, choice, gone_after_s)
        if outcome == "stored":
            report.labels += 1
        elif outcome == "duplicate":
            report.duplicates += 1
        else:
            report.refused += 1
    return report


def _submit(stub: pb_grpc.LabelingServiceStub, md: tuple[tuple[str, str]], query_id: str,
            choice: int, give_up_after_s: float) -> str:
    """Submit once, retrying transport failures under the same request id."""
    request = pb.SubmitLabelRequest(query_id=query_id, choice=choice,  # type: ignore[arg-type]
                                    request_id=uuid.uuid4().hex)
    deadline = time.monotonic() + give_up_after_s
    while True:
        try:
            reply = stub.SubmitLabel(request, metadata=md, timeout=10.0)
            return "duplicate" if reply.duplicate else "stored"
        except grpc.RpcError as e:
            code = e.code()
            if code in (grpc.StatusCode.ALREADY_EXISTS, grpc.StatusCode.FAILED_PRECONDITION,
                        grpc.StatusCode.NOT_FOUND):
                return "refused"
            if code not in _RETRYABLE or time.monotonic() > deadline:
                raise OracleClientError(f"SubmitLabel failed ({_details(e)})") from None
            time.sleep(0.2)
