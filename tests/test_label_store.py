"""The label store keeps every acknowledged label, exactly once, across crashes and bad input."""

from __future__ import annotations

import os
import queue
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.labels import store as store_module
from prefdist.labels.store import SCHEMA_VERSION, ComparisonRecord, LabelStore, QueryRecord

REPO_ROOT = Path(__file__).resolve().parents[1]


def make_segment(seed: int, k: int = 4, seg_id: str | None = None) -> Segment:
    rng = np.random.default_rng(seed)
    return Segment(
        obs=rng.normal(size=(k, 3)).astype(np.float32),
        acts=rng.integers(0, 6, size=(k,), dtype=np.int64),
        truth=SegmentTruth(
            rewards=rng.normal(size=k).astype(np.float64),
            render_state={
                "qpos": rng.normal(size=(k, 5)),
                "frames": rng.integers(0, 256, size=(k, 8, 8, 3), dtype=np.uint8),
            },
        ),
        id=seg_id or f"seg-{seed}",
        info={"env_steps": 1000 + seed, "policy_version": 3, "worker": "w0", "t": 0.25},
    )


def assert_same_segment(a: Segment, b: Segment) -> None:
    assert a.id == b.id
    for x, y in [(a.obs, b.obs), (a.acts, b.acts), (a.truth.rewards, b.truth.rewards)]:
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)
    assert list(a.truth.render_state) == list(b.truth.render_state)
    for key in a.truth.render_state:
        x, y = np.asarray(a.truth.render_state[key]), np.asarray(b.truth.render_state[key])
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)
    assert dict(a.info) == dict(b.info)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[LabelStore]:
    with LabelStore(tmp_path / "labels.db") as s:
        s.put_segments(make_segment(i) for i in range(4))
        yield s


def label(**overrides: Any) -> dict[str, Any]:
    fields: dict[str, Any] = {
        "left_id": "seg-0",
        "right_id": "seg-1",
        "choice": Choice.LEFT,
        "labeler": "alice",
        "source": "human",
        "request_id": "req-1",
    }
    fields.update(overrides)
    return fields


def snapshot(s: LabelStore) -> tuple[Any, ...]:
    return (
        s.segment_count(),
        s.comparison_count(),
        s.comparisons(),
        s.counts_by_labeler(),
    )


# ------------------------------------------------------------------------------- segments


def test_segment_round_trip_is_exact(tmp_path: Path) -> None:
    seg = make_segment(7)
    with LabelStore(tmp_path / "s.db") as s:
        s.put_segment(seg)
        assert s.has_segment(seg.id) and not s.has_segment("nope")
        assert s.segment_count() == 1
        assert_same_segment(s.get_segment(seg.id), seg)


def test_segment_round_trip_keeps_odd_dtypes_and_empty_render_state(tmp_path: Path) -> None:
    seg = Segment(
        obs=np.array([[np.nan, -0.0], [np.inf, 1.5]], dtype=">f8"),  # big-endian on purpose
        acts=np.array([True, False]),
        truth=SegmentTruth(np.array([1, 2], dtype=np.int16)),
        id="odd",
    )
    with LabelStore(tmp_path / "s.db") as s:
        s.put_segment(seg)
        got = s.get_segment("odd")
    assert got.obs.dtype == np.dtype(">f8")
    assert got.obs.tobytes() == seg.obs.tobytes()  # NaN and -0.0 bit for bit
    assert got.acts.dtype == np.bool_ and got.truth.rewards.dtype == np.int16
    assert dict(got.truth.render_state) == {} and dict(got.info) == {}


def test_segments_are_compressed(tmp_path: Path) -> None:
    # An Atari-like segment: 25 steps of 84x84x4 uint8 frames that are mostly background.
    frames = np.zeros((25, 84, 84, 4), dtype=np.uint8)
    frames[:, 40:44, 40:44, :] = 255
    seg = Segment(
        obs=frames,
        acts=np.zeros(25, dtype=np.int64),
        truth=SegmentTruth(np.zeros(25, np.float32), {"frames": frames}),
        id="atari",
    )
    with LabelStore(tmp_path / "s.db") as s:
        s.put_segment(seg)
    conn = sqlite3.connect(tmp_path / "s.db")
    try:
        query = "SELECT length(obs) + length(render_state) FROM segments"
        (stored,) = conn.execute(query).fetchone()
    finally:
        conn.close()
    assert stored < 2 * frames.nbytes / 20


def test_put_segment_is_idempotent_but_refuses_a_different_segment_under_the_same_id(
    store: LabelStore,
) -> None:
    store.put_segment(make_segment(0))
    assert store.put_segments([make_segment(0), make_segment(1)]) == 0
    assert store.segment_count() == 4
    with pytest.raises(ValueError, match=r"seg-0.*different content"):
        store.put_segment(make_segment(99, seg_id="seg-0"))
    assert_same_segment(store.get_segment("seg-0"), make_segment(0))


def test_put_segments_is_all_or_nothing(store: LabelStore) -> None:
    with pytest.raises(ValueError, match="seg-2"):
        store.put_segments([make_segment(10), make_segment(98, seg_id="seg-2")])
    assert not store.has_segment("seg-10")
    assert store.segment_count() == 4
    assert store.put_segments([make_segment(10)]) == 1


def test_put_segment_refuses_object_arrays(store: LabelStore) -> None:
    seg = Segment(
        obs=np.array([{"a": 1}, None], dtype=object),
        acts=np.zeros(2),
        truth=SegmentTruth(np.zeros(2)),
        id="objects",
    )
    with pytest.raises(ValueError, match=r"objects.*obs"):
        store.put_segment(seg)
    assert not store.has_segment("objects")


def test_get_unknown_segment_names_the_id(store: LabelStore) -> None:
    with pytest.raises(KeyError, match="no-such-segment"):
        store.get_segment("no-such-segment")


# ---------------------------------------------------------------------------- comparisons


def test_add_comparison_returns_the_stored_record(store: LabelStore) -> None:
    record, created = store.add_comparison(**label(query_id="q-1"))
    assert created
    assert isinstance(record, ComparisonRecord)
    assert (record.left_id, record.right_id, record.choice) == ("seg-0", "seg-1", Choice.LEFT)
    assert record.mu == (1.0, 0.0)
    assert (record.labeler, record.source, record.query_id) == ("alice", "human", "q-1")
    assert store.get_comparison_by_request("req-1") == record
    assert store.get_comparison_by_request("other") is None
    assert store.comparisons() == [record]


def test_repeated_request_id_returns_the_original_and_adds_nothing(store: LabelStore) -> None:
    first, created = store.add_comparison(**label())
    assert created
    # A retry, even one whose other fields differ, gets the first answer back.
    again, created_again = store.add_comparison(
        **label(choice=Choice.RIGHT, labeler="bob", left_id="seg-2", right_id="seg-3")
    )
    assert not created_again
    assert again == first
    assert store.comparison_count() == 1
    assert store.counts_by_labeler() == {"alice": 1}


def test_tie_is_half_half_and_soft_labels_are_kept(store: LabelStore) -> None:
    tie, _ = store.add_comparison(**label(choice=Choice.TIE, request_id="tie"))
    soft, _ = store.add_comparison(**label(request_id="soft", mu=(0.75, 0.25)))
    assert tie.mu == (0.5, 0.5)
    assert soft.mu == (0.75, 0.25)
    assert [r.mu for r in store.comparisons()] == [(0.5, 0.5), (0.75, 0.25)]


def test_incomparable_is_stored_without_mu_and_can_be_left_out(store: LabelStore) -> None:
    store.add_comparison(**label(request_id="a"))
    inc, _ = store.add_comparison(**label(choice=Choice.INCOMPARABLE, request_id="b"))
    store.add_comparison(**label(choice=Choice.RIGHT, request_id="c"))
    assert inc.mu is None
    assert store.get_comparison_by_request("b") == inc
    assert [r.request_id for r in store.comparisons()] == ["a", "b", "c"]
    assert [r.request_id for r in store.comparisons(include_incomparable=False)] == ["a", "c"]
    assert store.comparison_count() == 3
    assert store.comparison_count(include_incomparable=False) == 2
    assert store.counts_by_labeler() == {"alice": 3}


BAD_INPUTS = [
    pytest.param({"left_id": "missing-left"}, KeyError, "left_id.*missing-left", id="unknown-left"),
    pytest.param(
        {"right_id": "missing-right"}, KeyError, "right_id.*missing-right", id="unknown-right"
    ),
    pytest.param({"right_id": "seg-0"}, ValueError, "same segment 'seg-0'", id="left-is-right"),
    pytest.param({"request_id": ""}, ValueError, "request_id", id="empty-request-id"),
    pytest.param({"labeler": ""}, ValueError, "labeler", id="empty-labeler"),
    pytest.param({"source": ""}, ValueError, "source", id="empty-source"),
    pytest.param({"choice": 1}, ValueError, "choice must be a Choice", id="choice-int"),
    pytest.param({"choice": "LEFT"}, ValueError, "choice must be a Choice", id="choice-str"),
    pytest.param({"mu": (0.7, 0.7)}, ValueError, "mu.*simplex", id="mu-sum"),
    pytest.param({"mu": (1.5, -0.5)}, ValueError, "mu.*simplex", id="mu-range"),
    pytest.param({"mu": (float("nan"), 0.5)}, ValueError, "mu", id="mu-nan"),
    pytest.param({"mu": (1.0,)}, ValueError, "mu.*two numbers", id="mu-length"),
    pytest.param(
        {"choice": Choice.INCOMPARABLE, "mu": (0.5, 0.5)},
        ValueError,
        "mu must be None for an INCOMPARABLE",
        id="mu-for-incomparable",
    ),
]


@pytest.mark.parametrize(("overrides", "error", "message"), BAD_INPUTS)
def test_bad_comparison_is_refused_and_changes_nothing(
    store: LabelStore, overrides: dict[str, Any], error: type[Exception], message: str
) -> None:
    store.add_comparison(**label(request_id="earlier"))
    before = snapshot(store)
    with pytest.raises(error, match=message):
        store.add_comparison(**label(**{"request_id": "bad", **overrides}))
    assert snapshot(store) == before
    assert store.get_comparison_by_request("bad") is None
    # The store is still usable, and the refused request id is free for a correct retry.
    _, created = store.add_comparison(**label(request_id="bad"))
    assert created
    assert store.comparison_count() == 2


@pytest.mark.parametrize(("overrides", "error", "message"), BAD_INPUTS)
def test_add_comparisons_is_all_or_nothing(
    store: LabelStore, overrides: dict[str, Any], error: type[Exception], message: str
) -> None:
    before = snapshot(store)
    items = [
        label(request_id="good-1"),
        label(**{"request_id": "bad", **overrides}),
        label(request_id="good-2"),
    ]
    with pytest.raises(error, match=f"comparison #1.*{message}"):
        store.add_comparisons(items)
    assert snapshot(store) == before
    assert store.get_comparison_by_request("good-1") is None


def test_add_comparisons_group_commit(store: LabelStore) -> None:
    store.add_comparison(**label(request_id="old"))
    results = store.add_comparisons(
        [
            label(request_id="n1"),
            label(request_id="old", choice=Choice.RIGHT),  # already stored
            label(request_id="n2", choice=Choice.TIE, left_id="seg-2", right_id="seg-3"),
            label(request_id="n1", choice=Choice.RIGHT),  # repeated within the batch
        ]
    )
    assert [created for _, created in results] == [True, False, True, False]
    assert results[1][0] == store.get_comparison_by_request("old")
    assert results[3][0] == results[0][0]
    assert results[1][0].choice == Choice.LEFT and results[3][0].choice == Choice.LEFT
    assert [r.request_id for r in store.comparisons()] == ["old", "n1", "n2"]
    assert store.add_comparisons([]) == []


def test_add_comparisons_names_unknown_and_missing_fields(store: LabelStore) -> None:
    with pytest.raises(ValueError, match=r"#0.*unknown field.*'colour'"):
        store.add_comparisons([{**label(), "colour": "red"}])
    incomplete = label()
    del incomplete["labeler"]
    with pytest.raises(ValueError, match=r"#0.*missing field.*'labeler'"):
        store.add_comparisons([incomplete])
    assert store.comparison_count() == 0


def test_comparisons_since_seq_and_limit_recent(store: LabelStore) -> None:
    records = []
    for i in range(10):
        choice = Choice.INCOMPARABLE if i % 3 == 0 else Choice.LEFT
        records.append(store.add_comparison(**label(request_id=f"r{i}", choice=choice))[0])
    seqs = [r.seq for r in records]
    assert seqs == sorted(seqs) and len(set(seqs)) == 10
    assert store.comparisons(since_seq=seqs[6]) == records[7:]
    assert store.comparisons(limit_recent=3) == records[7:]
    comparable = [r for r in records if r.choice is not Choice.INCOMPARABLE]
    assert store.comparisons(limit_recent=3, include_incomparable=False) == comparable[-3:]
    assert store.comparisons(limit_recent=100) == records
    assert store.comparisons(limit_recent=0) == []
    with pytest.raises(ValueError, match="limit_recent"):
        store.comparisons(limit_recent=-1)


def test_counts_by_labeler(store: LabelStore) -> None:
    store.add_comparisons(
        [
            label(request_id="1", labeler="alice"),
            label(request_id="2", labeler="bob"),
            label(request_id="3", labeler="bob", choice=Choice.INCOMPARABLE),
        ]
    )
    assert store.counts_by_labeler() == {"alice": 1, "bob": 2}


def test_concurrent_writers_from_threads(store: LabelStore) -> None:
    errors: list[BaseException] = []

    def work(t: int) -> None:
        try:
            for i in range(25):
                store.add_comparison(**label(request_id=f"t{t}-{i % 20}", labeler=f"l{t}"))
                store.comparisons(limit_recent=5)
        except BaseException as e:
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    assert not errors
    assert store.comparison_count() == 80
    assert store.counts_by_labeler() == {f"l{t}": 20 for t in range(4)}


# ---------------------------------------------------------------------- meta and reopening


def test_meta(store: LabelStore) -> None:
    assert store.get_meta("labels_requested") is None
    assert store.get_meta("labels_requested", "0") == "0"
    store.set_meta("labels_requested", "10")
    store.set_meta("labels_requested", "12")
    assert store.get_meta("labels_requested") == "12"
    with pytest.raises(ValueError, match="string"):
        store.set_meta("labels_requested", 13)  # type: ignore[arg-type]


def test_reopening_gives_everything_back(tmp_path: Path) -> None:
    path = tmp_path / "labels.db"
    with LabelStore(path) as s:
        s.put_segments(make_segment(i) for i in range(3))
        a, _ = s.add_comparison(**label(request_id="a"))
        b, _ = s.add_comparison(**label(request_id="b", choice=Choice.INCOMPARABLE))
        s.set_meta("phase", "rl")
    with LabelStore(str(path)) as s:
        assert s.segment_count() == 3
        for i in range(3):
            assert_same_segment(s.get_segment(f"seg-{i}"), make_segment(i))
        assert s.comparisons() == [a, b]
        assert s.get_meta("phase") == "rl"
        assert s.add_comparison(**label(request_id="a", choice=Choice.RIGHT)) == (a, False)
        c, _ = s.add_comparison(**label(request_id="c"))
        assert c.seq > b.seq


def test_closed_store_says_so(tmp_path: Path) -> None:
    s = LabelStore(tmp_path / "x.db")
    s.close()
    s.close()
    with pytest.raises(ValueError, match="closed"):
        s.segment_count()


def test_empty_file_becomes_a_store(tmp_path: Path) -> None:
    path = tmp_path / "empty.db"
    path.touch()
    with LabelStore(path) as s:
        assert s.segment_count() == 0


def test_text_file_is_refused_and_left_alone(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("these are not labels\n" * 10)
    with pytest.raises(ValueError, match=r"notes\.txt"):
        LabelStore(path)
    assert path.read_text() == "these are not labels\n" * 10


def test_foreign_sqlite_database_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE t (x)")
    conn.close()
    with pytest.raises(ValueError, match=r"other\.db.*not a prefdist label store"):
        LabelStore(path)


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "future.db"
    LabelStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA user_version=99")
    conn.close()
    with pytest.raises(ValueError, match=r"future\.db.*version 99.*newer"):
        LabelStore(path)


# --------------------------------------------------------------------------------- queries

V1_STORE = REPO_ROOT / "tests" / "fixtures" / "run-cbb4a74" / "labels.sqlite"


def query(qid: str, left: str = "seg-0", right: str = "seg-1", **overrides: Any) -> QueryRecord:
    fields: dict[str, Any] = {"id": qid, "left_id": left, "right_id": right,
                              "created_at": 1.5, "disagreement": 0.25, "left_return": 1.0,
                              "right_return": -2.0, "steps": 4}
    fields.update(overrides)
    return QueryRecord(**fields)


def test_queries_are_stored_with_their_segments_in_one_transaction(tmp_path: Path) -> None:
    with LabelStore(tmp_path / "labels.db") as s:
        segs = [make_segment(i) for i in range(10, 14)]
        stored = s.add_queries([query("q1", "seg-10", "seg-11"),
                                query("q2", "seg-12", "seg-13", disagreement=float("nan"),
                                      left_return=None)], segs)
        assert [q.seq for q in stored] == [1, 2] and s.segment_count() == 4
        assert s.queries() == stored and s.queries(since_seq=1) == stored[1:]
        assert np.isnan(s.queries()[1].disagreement) and s.queries()[1].left_return is None
        assert s.last_query_seq() == 2
        assert_same_segment(s.get_segment("seg-12"), segs[2])
        # The same query again changes nothing; other content under its id is refused.
        assert s.add_queries([query("q1", "seg-10", "seg-11")]) == stored[:1]
        with pytest.raises(ValueError, match=r"'q1' is already stored with different content"):
            s.add_queries([query("q1", "seg-10", "seg-12")])
        assert s.last_query_seq() == 2


def test_a_bad_query_stores_nothing_and_says_which(tmp_path: Path) -> None:
    with LabelStore(tmp_path / "labels.db") as s:
        fresh = make_segment(20)
        with pytest.raises(KeyError, match=r"query #1 \('q2'\): right_id: segment 'nope'"):
            s.add_queries([query("q1", "seg-20", "seg-21"), query("q2", "seg-20", "nope")],
                          [fresh, make_segment(21)])
        assert s.queries() == [] and s.segment_count() == 0  # all or nothing
        for bad, match in [(query("q", "seg-20", "seg-20"), "same segment"),
                           (query("", "seg-20", "seg-21"), "id must be a non-empty string"),
                           (query("q", steps=-1), "steps must be an integer >= 0"),
                           (query("q", created_at=float("inf")), "created_at must be finite"),
                           (query("q", left_return="1"), "left_return must be a number")]:
            with pytest.raises(ValueError, match=match):
                s.add_queries([bad], [fresh])
        assert s.segment_count() == 0


def test_queries_and_labels_written_together_are_all_or_nothing(store: LabelStore) -> None:
    many = [query(f"q{i}", f"seg-{i % 4}", f"seg-{(i + 1) % 4}") for i in range(300)]
    segs = store.encode_segments([make_segment(9)])
    with pytest.raises(KeyError, match=r"comparison #1 .*'nope'"):
        store.write(segments=segs, queries=many,
                    comparisons=[label(request_id="ok"), label(request_id="x", right_id="nope")])
    assert store.queries() == [] and store.comparison_count() == 0
    assert not store.has_segment("seg-9")
    written = store.write(segments=segs, queries=many, comparisons=[label(request_id="ok")])
    assert [q.seq for q in written.queries] == list(range(1, 301))  # several statements
    assert written.queries == store.queries() and written.comparisons[0][1]
    assert store.has_segment("seg-9")
    with pytest.raises(ValueError, match="encode_segments"):
        store.write(segments=[make_segment(10)])  # type: ignore[list-item]


def test_open_queries_are_those_short_of_labels_with_the_labels_they_have(
        store: LabelStore) -> None:
    store.add_queries([query("q1", "seg-0", "seg-1"), query("q2", "seg-1", "seg-2"),
                       query("q3", "seg-2", "seg-3")])
    store.add_comparison(**label(request_id="r1", query_id="q1"))
    store.add_comparison(**label(request_id="r2", query_id="q2", labeler="bob"))
    store.add_comparison(**label(request_id="r3", query_id="q2", labeler="carol"))
    assert [o.query.id for o in store.open_queries(1)] == ["q3"]
    two = store.open_queries(2)
    assert [(o.query.id, [r.request_id for r in o.labels]) for o in two] == [
        ("q1", ["r1"]), ("q3", [])]
    assert [o.query.id for o in store.open_queries(3)] == ["q1", "q2", "q3"]
    with pytest.raises(ValueError, match="labels_per_query"):
        store.open_queries(0)


def test_a_store_of_schema_1_is_migrated_atomically_and_keeps_its_rows(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "old.sqlite"
    path.write_bytes(V1_STORE.read_bytes())
    before = path.read_bytes()
    # A check that must change nothing opens it as it is (and reads only what v1 has).
    with LabelStore(path, migrate=False) as s:
        assert s.schema_version == 1 and s.comparison_count() == 20
        with pytest.raises(ValueError, match="without migrating"):
            s.queries()
    assert path.read_bytes() == before
    # A migration that fails part-way leaves the store as it was.
    monkeypatch.setitem(store_module._MIGRATIONS, 1,
                        store_module._QUERIES_TABLE + "; CREATE TABLE segments (x)")
    with pytest.raises(sqlite3.OperationalError, match="already exists"):
        LabelStore(path)
    monkeypatch.undo()
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    assert conn.execute("SELECT count(*) FROM sqlite_master WHERE name = 'queries'"
                        ).fetchone()[0] == 0
    conn.close()
    with LabelStore(path) as s:
        assert s.schema_version == 3 and s.comparison_count() == 20 and s.queries() == []
        first = s.comparisons()[0]
        s.add_queries([query("q", first.left_id, first.right_id)])
    with LabelStore(path) as s:  # and opens as version 3 from then on
        assert [q.id for q in s.queries()] == ["q"]
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 3
    conn.close()


# ----------------------------------------------------------------------------------- crash

_WRITER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from prefdist.core.types import Choice
    from prefdist.labels.store import LabelStore
    from prefdist.core.types import Segment, SegmentTruth

    store = LabelStore(sys.argv[1])
    choices = list(Choice)
    i = int(sys.argv[2])
    while True:
        segs = [
            Segment(
                obs=np.full((5, 3), i, np.float32),
                acts=np.arange(5),
                truth=SegmentTruth(np.ones(5), {"frames": np.zeros((5, 16, 16), np.uint8)}),
                id=f"s{i}-{side}",
            )
            for side in "lr"
        ]
        store.put_segments(segs)
        store.add_comparison(
            left_id=segs[0].id, right_id=segs[1].id, choice=choices[i % 4],
            labeler="crash", source="oracle", request_id=f"req-{i}",
        )
        # Acknowledge only after add_comparison returned, as a gRPC handler would.
        print(f"req-{i}", flush=True)
        i += 1
    """
)


def _run_writer_until_killed(path: Path, start: int, n_acks: int, tmp_path: Path) -> list[str]:
    """Start the writer, read ``n_acks`` acknowledgements, SIGKILL it; return every ack seen."""
    pythonpath = os.pathsep.join(p for p in [str(REPO_ROOT), os.environ.get("PYTHONPATH")] if p)
    env = {**os.environ, "PYTHONPATH": pythonpath}
    stderr_path = tmp_path / f"writer-{start}.err"
    lines: queue.Queue[str | None] = queue.Queue()
    with open(stderr_path, "w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-c", _WRITER, str(path), str(start)],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            env=env,
        )

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line.strip())
        lines.put(None)  # EOF

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    acknowledged: list[str] = []
    try:
        while len(acknowledged) < n_acks:
            try:
                line = lines.get(timeout=60)
            except queue.Empty:
                pytest.fail("writer produced no acknowledgement for 60 s")
            if line is None:
                pytest.fail(f"writer exited early: {stderr_path.read_text()}")
            acknowledged.append(line)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    reader.join(timeout=30)
    # Lines printed between our last read and the kill were acknowledged too.
    while (line := lines.get(timeout=5)) is not None:
        acknowledged.append(line)
    return acknowledged


def test_sigkill_loses_no_acknowledged_label(tmp_path: Path) -> None:
    path = tmp_path / "crash.db"
    acknowledged: list[str] = []
    # Several kills on one file: recovery after a crash must itself leave a sound store.
    for round_ in range(3):
        acknowledged += _run_writer_until_killed(path, 1000 * round_, 50, tmp_path)
        with LabelStore(path) as s:
            stored = [r.request_id for r in s.comparisons()]
            for request_id in acknowledged:
                assert stored.count(request_id) == 1, request_id
                record = s.get_comparison_by_request(request_id)
                assert record is not None
                assert s.has_segment(record.left_id) and s.has_segment(record.right_id)
            assert len(set(stored)) == len(stored)
            # Only a label in flight at a kill may be stored without an acknowledgement.
            assert 0 <= len(stored) - len(acknowledged) <= round_ + 1
        conn = sqlite3.connect(path)
        try:
            assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
            assert conn.execute("PRAGMA foreign_key_check").fetchall() == []
        finally:
            conn.close()
