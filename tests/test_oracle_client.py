"""The synthetic oracle as a gRPC client: it answers by the true returns the service gives
oracle-role callers, and refuses to run with a token that is not an oracle's."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from fakes import fake_segment

from prefdist.core.types import Choice
from prefdist.labels.oracle import SyntheticOracle
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.services.auth import Identity, Role, TokenTable
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.oracle_client import OracleClientError, run_oracle
from prefdist.services.server import ServiceHost

ORACLE, LABELER = "o" * 32, "l" * 32


@pytest.fixture
def served(tmp_path: Path):
    store = LabelStore(tmp_path / "labels.sqlite")
    queue = QueryQueue(store)
    tokens = TokenTable({ORACLE: Identity("bot", Role.ORACLE),
                         LABELER: Identity("alice", Role.LABELER)})
    host = ServiceHost([LabelingServicer(queue, tokens, TaskDescription("t", "T-v0", "x"))])
    channel = grpc.insecure_channel(host.address)
    yield queue, store, channel, host
    channel.close()
    host.stop(0)
    queue.close()
    store.close()


def test_oracle_client_labels_by_true_return(served) -> None:
    queue, store, channel, _ = served
    rng = np.random.default_rng(0)
    returns = rng.normal(size=(6, 2))
    for i, (a, b) in enumerate(returns):
        queue.offer(fake_segment(f"l{i}", a / 5, steps=5, obs_dim=3),
                    fake_segment(f"r{i}", b / 5, steps=5, obs_dim=3))
    report = run_oracle(channel, ORACLE, SyntheticOracle(seed=0), max_labels=6)
    assert report.labels == 6 and report.duplicates == 0
    got = {r.left_id: r for r in store.comparisons()}
    for i, (a, b) in enumerate(returns):
        record = got[f"l{i}"]
        assert record.labeler == "bot" and record.source == "oracle"
        assert record.choice == (Choice.LEFT if a > b else Choice.RIGHT)


def test_oracle_client_refuses_a_labeler_token_and_an_unknown_one(served) -> None:
    _, store, channel, _ = served
    with pytest.raises(OracleClientError, match="needs an oracle-role token"):
        run_oracle(channel, LABELER, SyntheticOracle(), max_labels=1)
    with pytest.raises(OracleClientError, match="refused this token"):
        run_oracle(channel, "x" * 32, SyntheticOracle(), max_labels=1)
    assert store.comparison_count() == 0


def test_oracle_client_stops_when_the_service_goes_away(served) -> None:
    """A finished training stops its services; the oracle notices and returns."""
    _, _, channel, host = served
    threading.Timer(0.5, host.stop, args=(0,)).start()
    started = time.monotonic()
    report = run_oracle(channel, ORACLE, SyntheticOracle(), gone_after_s=1)
    assert report.labels == 0 and time.monotonic() - started < 15
