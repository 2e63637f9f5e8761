"""The durable home of every label: an embedded SQLite file, no server to run.

A human's time is never lost (DESIGN.md, invariant 4), so every write here is one SQLite
transaction in WAL mode with ``synchronous=FULL``: when a method returns, its rows are on
disk and survive a crash of this process (or a power cut) — that is what lets a gRPC
handler acknowledge a label only after :meth:`LabelStore.add_comparison` returns. A request
id makes a submission idempotent, so a client that retries after a lost reply cannot add a
label twice. Segments are stored alongside, because a label without the clips it compares is
useless to the reward model once the segment buffer has evicted them. Every query offered
for labeling is stored too, with its segments, before anyone can lease it: a restarted
process offers again what is unanswered, under the same ids, so an answer to anything ever
offered is still accepted (DESIGN.md, invariant 4). Nothing stored is ever deleted, so a
query's segments are there for as long as it can be answered.

One connection serves all threads under a lock: gRPC handlers and the reward model share a
store, and SQLite allows one writer at a time anyway. Several *processes* may open the same
file too (SQLite's file locks and a busy timeout serialise them), though a run normally has
one owner.
"""

from __future__ import annotations

import io
import json
import math
import os
import sqlite3
import threading
import time
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Any, NoReturn

import numpy as np

from prefdist.core.types import Choice, Segment, SegmentTruth, validate_mu

# Written into the SQLite header so that a foreign database is recognised before we touch it.
APPLICATION_ID = int.from_bytes(b"pfds", "big")
# Bump on any schema change and add a migration from the previous version to _MIGRATIONS.
SCHEMA_VERSION = 3
# Level 6 (zlib's default) gets Atari frames to a few percent of their raw size; higher
# levels cost several times the CPU for a little more.
_ZLIB_LEVEL = 6
# Another process holding the write lock (a second tool on the same file) makes us wait, not fail.
_BUSY_TIMEOUT_S = 30.0

# Queries offered for labeling (schema version 2). ``seq`` orders them by offer; a NaN
# disagreement (the query was not selected by disagreement) is stored as NULL.
_QUERIES_TABLE = """
CREATE TABLE queries (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT UNIQUE NOT NULL,
    left_id TEXT NOT NULL REFERENCES segments(id),
    right_id TEXT NOT NULL REFERENCES segments(id),
    disagreement REAL,
    left_return REAL,
    right_return REAL,
    steps INTEGER NOT NULL CHECK (steps >= 0),
    created_at REAL NOT NULL,
    CHECK (left_id <> right_id)
);
"""

# Queries withdrawn from offer (schema version 3): no longer leased, nor offered again after a
# restart, though an answer to one is still stored (see LabelStore.write).
_WITHDRAWALS_TABLE = """
CREATE TABLE withdrawals (
    query_id TEXT PRIMARY KEY REFERENCES queries(id),
    created_at REAL NOT NULL
);
"""

# Each migration takes a store from the version it is keyed by to the next. It runs in one
# transaction with the version bump, so a crash leaves the old schema or the new one.
_MIGRATIONS = {1: _QUERIES_TABLE, 2: _WITHDRAWALS_TABLE}

# The column of the labeler's id keeps the British spelling the first stores were written
# with (renaming it would make every existing store need a migration).
_SCHEMA = """
CREATE TABLE segments (
    id TEXT PRIMARY KEY,
    obs BLOB NOT NULL,
    acts BLOB NOT NULL,
    true_rewards BLOB NOT NULL,
    render_state BLOB NOT NULL,
    info TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE TABLE comparisons (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    request_id TEXT UNIQUE NOT NULL,
    query_id TEXT,
    left_id TEXT NOT NULL REFERENCES segments(id),
    right_id TEXT NOT NULL REFERENCES segments(id),
    choice INTEGER NOT NULL CHECK (choice IN (1, 2, 3, 4)),
    mu_left REAL,
    mu_right REAL,
    labeller TEXT NOT NULL,
    source TEXT NOT NULL,
    created_at REAL NOT NULL,
    CHECK (left_id <> right_id),
    CHECK ((choice = 4) = (mu_left IS NULL AND mu_right IS NULL))
);
CREATE INDEX comparisons_created_at ON comparisons(created_at);
CREATE INDEX comparisons_query_id ON comparisons(query_id);
CREATE TABLE meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
""" + _QUERIES_TABLE + _WITHDRAWALS_TABLE

_COMPARISON_COLUMNS = (
    "id, request_id, query_id, left_id, right_id, choice, mu_left, mu_right, labeller, source,"
    " created_at"
)
_INCOMPARABLE = int(Choice.INCOMPARABLE)
_REQUIRED_FIELDS = frozenset({"left_id", "right_id", "choice", "labeler", "source", "request_id"})
_OPTIONAL_FIELDS = frozenset({"query_id", "mu"})
_QUERY_FIELDS = ("id, left_id, right_id, disagreement, left_return, right_return, steps,"
                 " created_at")
_QUERY_COLUMNS = "seq, " + _QUERY_FIELDS
# Rows per multi-row INSERT of queries: 8 parameters each, under the 999 of older SQLite builds.
_QUERY_CHUNK = 124
# Rows per multi-row INSERT: 10 parameters each, under the 999 of older SQLite builds.
_INSERT_CHUNK = 99


@dataclass(frozen=True)
class ComparisonRecord:
    """One stored label, as every reader (reward model, statistics, gRPC replies) sees it.

    ``seq`` is the store's sequence number: strictly increasing in commit order and never
    reused, so a reader can poll for new labels with ``comparisons(since_seq=last_seq)``.
    ``mu`` is ``None`` exactly when ``choice`` is ``INCOMPARABLE``.
    """

    seq: int
    request_id: str
    query_id: str | None
    left_id: str
    right_id: str
    choice: Choice
    mu: tuple[float, float] | None
    labeler: str
    source: str
    created_at: float


@dataclass(frozen=True)
class QueryRecord:
    """A query offered for labeling, as stored: two segments (already in the store) and what
    the labelers are shown of them. ``seq`` is the store's offer order (0 for one not yet
    stored); ``disagreement`` is NaN when the query was not chosen by disagreement, and the
    true returns are for oracle-role labelers only."""

    id: str
    left_id: str
    right_id: str
    created_at: float
    disagreement: float = float("nan")
    left_return: float | None = None
    right_return: float | None = None
    steps: int = 0
    seq: int = 0


@dataclass(frozen=True)
class OpenQuery:
    """A stored query with fewer labels than it takes, and the labels it has (oldest first);
    ``withdrawn``: withdrawn from offer (answers to it are still taken, it is not leased)."""

    query: QueryRecord
    labels: list[ComparisonRecord]
    withdrawn: bool = False


@dataclass(frozen=True)
class WriteResult:
    """What :meth:`LabelStore.write` stored: the queries (``seq`` set) and, per comparison,
    ``(record, created)`` as :meth:`LabelStore.add_comparisons` returns them."""

    queries: list[QueryRecord]
    comparisons: list[tuple[ComparisonRecord, bool]]


@dataclass(frozen=True)
class _NewComparison:
    """A submission that has passed every check that does not need the database."""

    left_id: str
    right_id: str
    choice: Choice
    mu: tuple[float, float] | None
    labeler: str
    source: str
    request_id: str
    query_id: str | None


@dataclass(frozen=True)
class _SegmentRow:
    id: str
    obs: bytes
    acts: bytes
    true_rewards: bytes
    render_state: bytes
    info: str


@dataclass(frozen=True)
class EncodedSegment:
    """A segment compressed for :meth:`LabelStore.write` (see ``encode_segments``)."""

    segment: Segment
    row: _SegmentRow


class LabelStore:
    """Segments, comparisons between them, and run state, in one SQLite file.

    Open it with a path (created if absent); use it as a context manager or call
    :meth:`close`. All methods are safe to call from any thread.
    """

    def __init__(self, path: str | os.PathLike[str], *, migrate: bool = True) -> None:
        """``migrate=False`` opens a store of an older schema version as it is, for a check
        that must change nothing on disk: only what every version has (segments,
        comparisons, meta) may then be read, and nothing written."""
        self.path = os.fspath(path)
        self._migrate = migrate
        self.schema_version = SCHEMA_VERSION
        self._lock = threading.RLock()
        self._closed = False
        try:
            self._conn = sqlite3.connect(
                self.path,
                timeout=_BUSY_TIMEOUT_S,
                check_same_thread=False,
                isolation_level=None,  # we issue BEGIN/COMMIT ourselves
            )
        except sqlite3.Error as e:
            raise ValueError(f"cannot open label store {self.path!r}: {e}") from None
        try:
            self._open_schema()
        except BaseException:
            self._conn.close()
            raise

    # ----------------------------------------------------------------------------- lifecycle

    def _open_schema(self) -> None:
        conn = self._conn
        try:
            # Read-only probes first: a file that is not ours must not be modified at all.
            app_id = conn.execute("PRAGMA application_id").fetchone()[0]
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            n_objects = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
        except sqlite3.DatabaseError as e:
            raise ValueError(f"{self.path!r} is not a readable SQLite database: {e}") from None
        fresh = app_id == 0 and version == 0 and n_objects == 0
        if not fresh:
            self._check_version(app_id, version)
        mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if mode not in ("wal", "memory"):
            raise ValueError(f"label store {self.path!r}: cannot switch to WAL (got {mode!r})")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        if fresh:
            with self._transaction():
                # Re-check under the write lock: another process may have created it meanwhile.
                app_id = conn.execute("PRAGMA application_id").fetchone()[0]
                version = conn.execute("PRAGMA user_version").fetchone()[0]
                if app_id == 0 and version == 0:
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            conn.execute(statement)
                    # Header pragmas are part of the transaction: a crash leaves no half schema.
                    conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
                    conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                else:
                    self._check_version(app_id, version)
        elif version < SCHEMA_VERSION and not self._migrate:
            self.schema_version = version
        else:
            if version < SCHEMA_VERSION:
                self._upgrade()
            # Stores written before the query index existed get it (same schema version:
            # an index changes no row and no query's answer).
            conn.execute(
                "CREATE INDEX IF NOT EXISTS comparisons_query_id ON comparisons(query_id)")

    def _upgrade(self) -> None:
        """Migrate an older store to this schema, in one transaction: all of it or none.
        Under the write lock the version is read again, since another process opening the
        same file may have migrated it meanwhile."""
        conn = self._conn
        with self._transaction():
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            while version < SCHEMA_VERSION:
                for statement in _MIGRATIONS[version].split(";"):
                    if statement.strip():
                        conn.execute(statement)
                version += 1
                conn.execute(f"PRAGMA user_version={version}")

    def _check_version(self, app_id: int, version: int) -> None:
        if app_id != APPLICATION_ID:
            raise ValueError(
                f"{self.path!r} is a SQLite database but not a prefdist label store"
                f" (application_id {app_id:#x}, expected {APPLICATION_ID:#x})"
            )
        if version > SCHEMA_VERSION:
            raise ValueError(
                f"label store {self.path!r} has schema version {version}, newer than the"
                f" {SCHEMA_VERSION} this prefdist understands; upgrade prefdist to open it"
            )
        if version < SCHEMA_VERSION and any(v not in _MIGRATIONS
                                            for v in range(version, SCHEMA_VERSION)):
            raise ValueError(
                f"label store {self.path!r} has schema version {version}, which this prefdist"
                f" (version {SCHEMA_VERSION}) cannot migrate"
            )

    def close(self) -> None:
        """Close the file; later calls raise. Closing twice is harmless."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._conn.close()

    def __enter__(self) -> LabelStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LabelStore({self.path!r}{', closed' if self._closed else ''})"

    @contextmanager
    def _connection(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._closed:
                raise ValueError(f"label store {self.path!r} is closed")
            yield self._conn

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: all of it commits (and is fsynced) or none of it does.

        IMMEDIATE takes the write lock up front, so a second process waits at BEGIN rather
        than failing half-way with SQLITE_BUSY.
        """
        with self._connection() as conn:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
                conn.execute("COMMIT")
            except BaseException:
                # SQLite rolls back by itself after some errors; a second ROLLBACK would fail.
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise

    # ------------------------------------------------------------------------------ segments

    def put_segment(self, seg: Segment) -> None:
        """Store ``seg``; storing the same segment again is a no-op.

        Raises ValueError if a *different* segment with the same id is already stored: ids
        are references from comparisons, so a silent overwrite would change old labels'
        meaning.
        """
        self.put_segments([seg])

    def put_segments(self, segments: Iterable[Segment]) -> int:
        """Store many segments in one transaction (one fsync); return how many were new.

        All or nothing: if any segment conflicts with a stored one, none is stored.
        """
        # Compression is the expensive part; do it before taking the lock.
        rows = [(seg, _encode_segment(seg)) for seg in segments]
        if not rows:
            return 0
        with self._transaction() as conn:
            return self._insert_segments(conn, rows, time.time())

    @staticmethod
    def _insert_segments(conn: sqlite3.Connection, rows: Sequence[tuple[Segment, _SegmentRow]],
                         now: float) -> int:
        """Insert encoded segments inside the caller's transaction; return how many were
        new. ValueError if one conflicts with a stored segment (the caller rolls back)."""
        new = 0
        for seg, row in rows:
            stored = conn.execute(
                "SELECT obs, acts, true_rewards, render_state, info FROM segments WHERE id = ?",
                (row.id,),
            ).fetchone()
            if stored is not None:
                if not _same_segment(stored, seg, row.info):
                    raise ValueError(
                        f"segment {row.id!r} is already stored with different content;"
                        " segment ids must be unique"
                    )
                continue
            conn.execute(
                "INSERT INTO segments (id, obs, acts, true_rewards, render_state, info,"
                " created_at) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (row.id, row.obs, row.acts, row.true_rewards, row.render_state, row.info, now),
            )
            new += 1
        return new

    def get_segment(self, segment_id: str) -> Segment:
        """The stored segment, arrays bit-for-bit as put (dtype and shape included)."""
        with self._connection() as conn:
            row = conn.execute(
                "SELECT obs, acts, true_rewards, render_state, info FROM segments WHERE id = ?",
                (segment_id,),
            ).fetchone()
        if row is None:
            raise KeyError(f"segment {segment_id!r} is not in the label store")
        obs, acts, rewards, render_state, info = row
        return Segment(
            obs=_load_array(obs),
            acts=_load_array(acts),
            truth=SegmentTruth(_load_array(rewards), _load_arrays(render_state)),
            id=segment_id,
            info=json.loads(info),
        )

    def has_segment(self, segment_id: str) -> bool:
        with self._connection() as conn:
            row = conn.execute("SELECT 1 FROM segments WHERE id = ?", (segment_id,)).fetchone()
        return row is not None

    def segment_count(self) -> int:
        with self._connection() as conn:
            return conn.execute("SELECT count(*) FROM segments").fetchone()[0]

    # --------------------------------------------------------------------------- comparisons

    def add_comparison(
        self,
        *,
        left_id: str,
        right_id: str,
        choice: Choice,
        labeler: str,
        source: str,
        request_id: str,
        query_id: str | None = None,
        mu: tuple[float, float] | None = None,
    ) -> tuple[ComparisonRecord, bool]:
        """Record one label durably; return ``(record, created)``.

        ``mu`` defaults to ``choice.mu``; an explicit one allows soft labels and must lie on
        the simplex (it is refused for ``INCOMPARABLE``, which has no μ).

        Idempotent by ``request_id``: if a label with that id is already stored, nothing is
        written and the *original* record comes back with ``created=False``, even when this
        call's other fields differ — the first answer wins, so a client retrying after a lost
        reply always sees what was actually stored. Checks that need no database (types,
        empty strings, μ, ``left_id == right_id``) run before that lookup, so a malformed
        retry is still an error.

        Raises ValueError for a malformed field and KeyError for an unknown segment id, each
        naming the field or id; on any error nothing is written.
        """
        item = _check_comparison(
            left_id=left_id,
            right_id=right_id,
            choice=choice,
            labeler=labeler,
            source=source,
            request_id=request_id,
            query_id=query_id,
            mu=mu,
        )
        with self._transaction() as conn:
            return self._insert_comparison_batch(conn, [item], time.time())[0]

    def add_comparisons(
        self, items: Sequence[Mapping[str, Any]]
    ) -> list[tuple[ComparisonRecord, bool]]:
        """:meth:`add_comparison` for many labels in one transaction and one fsync.

        Each item is a mapping of :meth:`add_comparison`'s keyword arguments. Group commit
        lets a server answer many concurrent submissions for the price of one disk flush.
        All or nothing: if any item is invalid the error names its index and none is written.
        Items repeating a request id (stored earlier, or earlier in ``items``) come back as
        the original record with ``created=False``.
        """
        return self.write(comparisons=items).comparisons

    @staticmethod
    def _check_comparison_items(items: Sequence[Mapping[str, Any]]) -> list[_NewComparison]:
        checked: list[_NewComparison] = []
        for i, raw in enumerate(items):
            with _item_context(i, raw):
                if not isinstance(raw, Mapping):
                    raise ValueError(f"must be a mapping of field names, got {type(raw).__name__}")
                unknown = set(raw) - _REQUIRED_FIELDS - _OPTIONAL_FIELDS
                if unknown:
                    raise ValueError(f"unknown field(s) {sorted(unknown)}")
                missing = _REQUIRED_FIELDS - set(raw)
                if missing:
                    raise ValueError(f"missing field(s) {sorted(missing)}")
                checked.append(_check_comparison(**raw))
        return checked

    def _insert_comparison_batch(self, conn: sqlite3.Connection, checked: list[_NewComparison],
                                 now: float) -> list[tuple[ComparisonRecord, bool]]:
        # Insert first, look up only what was not new: in the common case the whole batch
        # is one INSERT between BEGIN and COMMIT. Each statement gives up the GIL and must
        # win it back, which under a busy server costs far more than the statement. The
        # write lock is held from BEGIN IMMEDIATE on, so what the lookup finds stays true
        # until COMMIT.
        first: dict[str, int] = {}  # request id -> index in `checked` of its first use
        for i, item in enumerate(checked):
            first.setdefault(item.request_id, i)
        stored = self._insert_new_comparisons(conn, [(i, checked[i]) for i in first.values()],
                                              now)
        created = set(stored)
        if len(stored) < len(first):  # some request ids were stored before: their originals
            stored.update(self._comparisons_by_request(
                conn, [rid for rid in first if rid not in created]))
        return [(stored[item.request_id],
                 item.request_id in created and first[item.request_id] == i)
                for i, item in enumerate(checked)]

    @staticmethod
    def _comparisons_by_request(conn: sqlite3.Connection, request_ids: Sequence[str]
                                ) -> dict[str, ComparisonRecord]:
        found: dict[str, ComparisonRecord] = {}
        unique = list(dict.fromkeys(request_ids))
        for start in range(0, len(unique), 500):  # SQLite's bound-parameter limit
            chunk = unique[start:start + 500]
            rows = conn.execute(
                f"SELECT {_COMPARISON_COLUMNS} FROM comparisons WHERE request_id IN"
                f" ({','.join('?' * len(chunk))})", chunk).fetchall()
            for row in rows:
                record = _record(row)
                found[record.request_id] = record
        return found

    @staticmethod
    def _missing_segment_ids(conn: sqlite3.Connection, segment_ids: Sequence[str]) -> set[str]:
        """Those of ``segment_ids`` not in the store: one count when all are there."""
        unique = list(dict.fromkeys(segment_ids))
        chunks = [unique[start:start + 500] for start in range(0, len(unique), 500)]
        found = sum(conn.execute(
            f"SELECT count(*) FROM segments WHERE id IN ({','.join('?' * len(chunk))})",
            chunk).fetchone()[0] for chunk in chunks)
        if found == len(unique):
            return set()
        present: set[str] = set()
        for chunk in chunks:
            present.update(row[0] for row in conn.execute(
                f"SELECT id FROM segments WHERE id IN ({','.join('?' * len(chunk))})", chunk))
        return set(unique) - present

    @staticmethod
    def _insert_new_comparisons(conn: sqlite3.Connection,
                                items: Sequence[tuple[int | None, _NewComparison]],
                                now: float) -> dict[str, ComparisonRecord]:
        """Insert those of ``items`` (each with its index in the caller's batch for error
        messages, or None; request ids unique among them) whose request id is not stored
        yet: one statement per chunk of rows. Returns the inserted ones by request id.

        A segment that is not stored is a KeyError naming the field (the foreign keys find
        it, so a batch of stored segments costs no lookup), any other schema violation a
        ValueError naming the item; either way the statement changed nothing."""
        records: dict[str, ComparisonRecord] = {}
        for start in range(0, len(items), _INSERT_CHUNK):
            chunk = items[start:start + _INSERT_CHUNK]
            values: list[object] = []
            for _, item in chunk:
                mu_left, mu_right = item.mu if item.mu is not None else (None, None)
                values += (item.request_id, item.query_id, item.left_id, item.right_id,
                           int(item.choice), mu_left, mu_right, item.labeler, item.source, now)
            try:
                rows = conn.execute(
                    "INSERT INTO comparisons (request_id, query_id, left_id, right_id, choice,"
                    " mu_left, mu_right, labeller, source, created_at) VALUES "
                    + ",".join(["(?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"] * len(chunk))
                    + " ON CONFLICT (request_id) DO NOTHING RETURNING id, request_id",
                    values).fetchall()
            except sqlite3.IntegrityError as e:
                LabelStore._blame(conn, chunk, e)
            by_request = {item.request_id: item for _, item in chunk}
            for seq, request_id in rows:
                item = by_request[request_id]
                records[request_id] = ComparisonRecord(
                    seq=seq, request_id=request_id, query_id=item.query_id,
                    left_id=item.left_id, right_id=item.right_id, choice=item.choice,
                    mu=item.mu, labeler=item.labeler, source=item.source, created_at=now)
        return records

    @staticmethod
    def _blame(conn: sqlite3.Connection, chunk: Sequence[tuple[int | None, _NewComparison]],
               error: sqlite3.IntegrityError) -> NoReturn:
        """Raise the error naming the item of ``chunk`` whose insert failed with ``error``."""
        stored = LabelStore._comparisons_by_request(conn, [item.request_id for _, item in chunk])
        fresh = [(index, item) for index, item in chunk if item.request_id not in stored]
        if len(fresh) > 1:  # try each row alone (the caller's rollback undoes those that fit)
            for one in fresh:
                LabelStore._insert_new_comparisons(conn, [one], 0.0)
        for index, item in fresh:
            try:
                _check_segments(item, LabelStore._missing_segment_ids(
                    conn, [item.left_id, item.right_id]))
                raise ValueError(
                    f"comparison {item.request_id!r} violates the store's schema: {error}")
            except (KeyError, ValueError) as e:
                if index is None:
                    raise e from None
                with _item_context(index, item):
                    raise e from None
        raise ValueError(f"a batch of comparisons violates the store's schema: {error}")

    def get_comparisons_by_request(self, request_ids: Sequence[str]) -> dict[str, ComparisonRecord]:
        """The stored labels among ``request_ids``, by request id (absent ones left out): one
        lookup for a whole batch of submissions."""
        with self._connection() as conn:
            return self._comparisons_by_request(conn, request_ids)

    def has_labels_for_query(self, query_id: str) -> bool:
        """Whether any label answers ``query_id``."""
        with self._connection() as conn:
            row = conn.execute("SELECT 1 FROM comparisons WHERE query_id = ? LIMIT 1",
                               (query_id,)).fetchone()
        return row is not None

    def get_comparison_by_request(self, request_id: str) -> ComparisonRecord | None:
        """The label stored under ``request_id``, so a server can answer a retry it already took."""
        return self.get_comparisons_by_request([request_id]).get(request_id)

    def comparisons(
        self,
        *,
        since_seq: int = 0,
        limit_recent: int | None = None,
        include_incomparable: bool = True,
        limit: int | None = None,
    ) -> list[ComparisonRecord]:
        """Labels with ``seq > since_seq``, oldest first.

        ``limit_recent`` keeps only the newest N after filtering (the paper's Atari predictor
        trains on the latest 3,000 labels); ``limit`` keeps the oldest N instead (a page);
        ``include_incomparable=False`` drops labels with no μ, which the reward model cannot
        train on.
        """
        if limit_recent is not None and limit_recent < 0:
            raise ValueError(f"limit_recent must be >= 0 or None, got {limit_recent}")
        where = "id > ?" + ("" if include_incomparable else f" AND choice != {_INCOMPARABLE}")
        sql = f"SELECT {_COMPARISON_COLUMNS} FROM comparisons WHERE {where}"
        params: tuple[int, ...] = (since_seq,)
        if limit is not None and (limit < 0 or limit_recent is not None):
            raise ValueError("limit must be >= 0, and cannot be combined with limit_recent")
        if limit_recent is None:
            sql += " ORDER BY id"
            if limit is not None:
                sql += f" LIMIT {int(limit)}"
        else:
            sql = f"SELECT * FROM ({sql} ORDER BY id DESC LIMIT ?) ORDER BY id"
            params = (since_seq, limit_recent)
        with self._connection() as conn:
            rows = conn.execute(sql, params).fetchall()
        return [_record(row) for row in rows]

    def comparison_count(self, include_incomparable: bool = True) -> int:
        sql = "SELECT count(*) FROM comparisons"
        if not include_incomparable:
            sql += f" WHERE choice != {_INCOMPARABLE}"
        with self._connection() as conn:
            return conn.execute(sql).fetchone()[0]

    def incomparable_count(self) -> int:
        """Labels stored as INCOMPARABLE (kept, never trained on)."""
        with self._connection() as conn:
            row = conn.execute(
                f"SELECT count(*) FROM comparisons WHERE choice = {_INCOMPARABLE}").fetchone()
        return int(row[0])

    def counts_by_labeler(self) -> dict[str, int]:
        """Labels per labeler, incomparable ones included (they cost the labeler as much)."""
        with self._connection() as conn:
            rows = conn.execute(
                "SELECT labeller, count(*) FROM comparisons GROUP BY labeller ORDER BY labeller"
            ).fetchall()
        return dict(rows)

    # ------------------------------------------------------------------------------- queries

    def add_queries(self, queries: Sequence[QueryRecord],
                    segments: Iterable[Segment] = ()) -> list[QueryRecord]:
        """Store ``segments`` (as :meth:`put_segments`) and the ``queries`` between them in
        one transaction and one fsync; return the queries as stored, ``seq`` set.

        A query offered this way is durable before anyone can lease it. Storing a query id
        again with the same content is a no-op (its stored record comes back); with other
        content it is a ValueError. All or nothing: ValueError for a malformed query and
        KeyError for a segment that is neither stored nor among ``segments``, each naming
        the query, and then nothing is written.
        """
        return self.write(segments=self.encode_segments(segments), queries=queries).queries

    def encode_segments(self, segments: Iterable[Segment]) -> list[EncodedSegment]:
        """Segments compressed for :meth:`write`: the costly part of storing them, done
        before the write lock is taken (by the caller's thread, not a committing one)."""
        return [EncodedSegment(seg, _encode_segment(seg)) for seg in segments]

    def write(self, *, segments: Sequence[EncodedSegment] = (),
              queries: Sequence[QueryRecord] = (),
              comparisons: Sequence[Mapping[str, Any]] = (),
              withdrawals: Sequence[str] = ()) -> WriteResult:
        """:meth:`put_segments`, :meth:`add_queries` and :meth:`add_comparisons` in one
        transaction and one fsync, all or nothing: new queries can share a group commit
        with labels, so offering them costs the labels no disk flush of their own. The
        checks and errors are those of the three methods. ``withdrawals``: ids of stored
        queries (or of ``queries``) withdrawn from offer, so that a restarted process does
        not offer them again (:meth:`open_queries` marks them); labels for them are still
        stored. Withdrawing a query twice is a no-op; an unknown id is a KeyError."""
        checked_queries = [_check_query(i, q) for i, q in enumerate(queries)]
        withdrawals = list(dict.fromkeys(withdrawals))
        for qid in withdrawals:
            if not isinstance(qid, str) or not qid:
                raise ValueError(f"withdrawals must be query ids, got {qid!r}")
        if withdrawals:
            self._require_withdrawals()
        checked = self._check_comparison_items(comparisons)
        for encoded in segments:
            if not isinstance(encoded, EncodedSegment):
                raise ValueError("segments must come from encode_segments, got "
                                 f"{type(encoded).__name__}")
        if not checked_queries and not segments and not checked and not withdrawals:
            return WriteResult([], [])
        if checked_queries:
            self._require_queries()
        params = [(q.id, q.left_id, q.right_id,
                   None if math.isnan(q.disagreement) else q.disagreement,
                   q.left_return, q.right_return, q.steps, q.created_at)
                  for q in checked_queries]
        now = time.time()
        with self._transaction() as conn:  # SQL only in here: labels wait for this lock
            self._insert_segments(conn, [(e.segment, e.row) for e in segments], now)
            stored, seqs = self._insert_queries(conn, checked_queries, params)
            self._insert_withdrawals(conn, withdrawals, now)
            results = self._insert_comparison_batch(conn, checked, now)
        return WriteResult([stored[q.id] if q.id in stored else QueryRecord(
            q.id, q.left_id, q.right_id, q.created_at, q.disagreement, q.left_return,
            q.right_return, q.steps, seqs[q.id]) for q in checked_queries], results)

    def _insert_queries(self, conn: sqlite3.Connection, checked: list[QueryRecord],
                        params: list[tuple[object, ...]]
                        ) -> tuple[dict[str, QueryRecord], dict[str, int]]:
        """Insert the queries not stored yet, inside the caller's transaction; returns the
        ones already stored (by id) and the new ones' seqs (by id)."""
        if not checked:
            return {}, {}
        missing = self._missing_segment_ids(
            conn, [sid for q in checked for sid in (q.left_id, q.right_id)])
        for i, query in enumerate(checked):
            for field_name, sid in (("left_id", query.left_id), ("right_id", query.right_id)):
                if sid in missing:
                    raise KeyError(f"query #{i} ({query.id!r}): {field_name}: segment {sid!r} "
                                   "is not in the label store; store it with the query")
        stored = self._queries_by_id(conn, [q.id for q in checked])
        new: dict[str, tuple[object, ...]] = {}  # in order
        for i, query in enumerate(checked):
            old = stored.get(query.id)
            if old is not None:
                if not _same_query(old, query):
                    raise ValueError(f"query #{i}: id {query.id!r} is already stored with "
                                     "different content; query ids must be unique")
            elif query.id in new:
                if new[query.id] != params[i]:
                    raise ValueError(f"query #{i}: id {query.id!r} is given twice with "
                                     "different content; query ids must be unique")
            else:
                new[query.id] = params[i]
        # A few multi-row statements, not one per query (each statement gives up the GIL
        # and must win it back). AUTOINCREMENT numbers one statement's rows in order, and
        # the write lock is ours, so the last seq says every row's.
        seqs: dict[str, int] = {}
        fresh = list(new.values())
        for start in range(0, len(fresh), _QUERY_CHUNK):
            chunk = fresh[start:start + _QUERY_CHUNK]
            cursor = conn.execute(
                f"INSERT INTO queries ({_QUERY_FIELDS}) VALUES "
                + ",".join(["(?, ?, ?, ?, ?, ?, ?, ?)"] * len(chunk)),
                [value for row in chunk for value in row])
            assert cursor.lastrowid is not None
            first = cursor.lastrowid - len(chunk) + 1
            seqs.update((str(row[0]), first + k) for k, row in enumerate(chunk))
        return stored, seqs

    @staticmethod
    def _insert_withdrawals(conn: sqlite3.Connection, ids: Sequence[str], now: float) -> None:
        for start in range(0, len(ids), 500):  # SQLite's bound-parameter limit
            chunk = ids[start:start + 500]
            found = {row[0] for row in conn.execute(
                f"SELECT id FROM queries WHERE id IN ({','.join('?' * len(chunk))})", chunk)}
            unknown = [qid for qid in chunk if qid not in found]
            if unknown:
                raise KeyError(f"withdrawal of query {unknown[0]!r}, which is not stored")
            conn.executemany("INSERT OR IGNORE INTO withdrawals (query_id, created_at)"
                             " VALUES (?, ?)", [(qid, now) for qid in chunk])

    def withdrawal_count(self) -> int:
        """How many stored queries were withdrawn from offer (0 for a store of a schema
        before withdrawals, opened without migrating)."""
        if self.schema_version < 3:
            return 0
        with self._connection() as conn:
            return int(conn.execute("SELECT count(*) FROM withdrawals").fetchone()[0])

    def _require_withdrawals(self) -> None:
        if self.schema_version < 3:
            raise ValueError(f"label store {self.path!r} was opened without migrating its "
                             f"schema version {self.schema_version}: it cannot record "
                             "withdrawals; open it with migrate=True")

    def queries(self, *, since_seq: int = 0) -> list[QueryRecord]:
        """Every stored query with ``seq > since_seq``, in offer order."""
        self._require_queries()
        with self._connection() as conn:
            rows = conn.execute(f"SELECT {_QUERY_COLUMNS} FROM queries WHERE seq > ?"
                                " ORDER BY seq", (since_seq,)).fetchall()
        return [_query_record(row) for row in rows]

    def last_query_seq(self) -> int:
        """The ``seq`` of the latest stored query (0 when none is)."""
        self._require_queries()
        with self._connection() as conn:
            return int(conn.execute("SELECT coalesce(max(seq), 0) FROM queries").fetchone()[0])

    def open_queries(self, labels_per_query: int) -> list[OpenQuery]:
        """The stored queries with fewer than ``labels_per_query`` labels, in offer order,
        each with the labels it has and whether it was withdrawn: what a restarted process
        offers again (the withdrawn ones it does not offer, but takes answers to)."""
        if labels_per_query < 1:
            raise ValueError(f"labels_per_query must be at least 1, got {labels_per_query}")
        self._require_queries()
        with self._connection() as conn:
            rows = conn.execute(
                f"SELECT {', '.join('q.' + c for c in _QUERY_COLUMNS.split(', '))},"
                " count(c.id) FROM queries q LEFT JOIN comparisons c ON c.query_id = q.id"
                " GROUP BY q.seq HAVING count(c.id) < ? ORDER BY q.seq",
                (labels_per_query,)).fetchall()
            partial = [row[0:9] for row in rows if row[9] > 0]
            labels: dict[str, list[ComparisonRecord]] = {}
            ids = [row[1] for row in partial]
            for start in range(0, len(ids), 500):  # SQLite's bound-parameter limit
                chunk = ids[start:start + 500]
                for row in conn.execute(
                        f"SELECT {_COMPARISON_COLUMNS} FROM comparisons WHERE query_id IN"
                        f" ({','.join('?' * len(chunk))}) ORDER BY id", chunk):
                    record = _record(row)
                    assert record.query_id is not None
                    labels.setdefault(record.query_id, []).append(record)
            withdrawn: set[str] = set()
            if self.schema_version >= 3:
                withdrawn = {row[0] for row in conn.execute("SELECT query_id FROM withdrawals")}
        out = []
        for row in rows:
            query = _query_record(row[0:9])
            out.append(OpenQuery(query, labels.get(query.id, []), query.id in withdrawn))
        return out

    def _require_queries(self) -> None:
        if self.schema_version < 2:
            raise ValueError(f"label store {self.path!r} was opened without migrating its "
                             f"schema version {self.schema_version}: it has no queries; open "
                             "it with migrate=True")

    @staticmethod
    def _queries_by_id(conn: sqlite3.Connection, ids: Sequence[str]) -> dict[str, QueryRecord]:
        found: dict[str, QueryRecord] = {}
        unique = list(dict.fromkeys(ids))
        for start in range(0, len(unique), 500):
            chunk = unique[start:start + 500]
            for row in conn.execute(f"SELECT {_QUERY_COLUMNS} FROM queries WHERE id IN"
                                    f" ({','.join('?' * len(chunk))})", chunk):
                record = _query_record(row)
                found[record.id] = record
        return found

    # ------------------------------------------------------------------------------- imports

    def import_labels(self, segments: Iterable[Segment],
                      comparisons: Sequence[Mapping[str, Any]],
                      provenance: Mapping[str, Any]) -> list[ComparisonRecord]:
        """Store labels another run stored (read from a label export): ``segments`` as
        :meth:`put_segments` does and ``comparisons`` (mappings of :meth:`add_comparison`'s
        keyword arguments and ``created_at``) with their request ids, query ids, labelers,
        sources and times as they were, in one transaction, all or nothing. Each import is
        recorded under the meta key ``imported``: ``provenance`` (a JSON object: where the
        labels came from) with the store seqs the import took (``first_seq``, ``last_seq``)
        and how many it stored. Returns the comparisons as stored, in the given order
        (those whose request id was stored before as they were stored then). Errors are
        those of :meth:`add_comparisons`."""
        rows = self.encode_segments(segments)
        checked = self._check_comparison_items(
            [{k: v for k, v in c.items() if k != "created_at"} for c in comparisons])
        created: list[float] = []
        for i, c in enumerate(comparisons):
            at = c.get("created_at")
            if isinstance(at, bool) or not isinstance(at, int | float) or not math.isfinite(at):
                raise ValueError(f"comparison #{i}: created_at must be a finite number, got "
                                 f"{at!r}")
            created.append(float(at))
        try:
            json.dumps(dict(provenance), allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"provenance must be a JSON object: {e}") from None
        with self._transaction() as conn:
            self._insert_segments(conn, [(e.segment, e.row) for e in rows], time.time())
            seqs: list[int] = []
            for i, (item, at) in enumerate(zip(checked, created, strict=True)):
                mu_left, mu_right = item.mu if item.mu is not None else (None, None)
                try:
                    row = conn.execute(
                        "INSERT INTO comparisons (request_id, query_id, left_id, right_id,"
                        " choice, mu_left, mu_right, labeller, source, created_at) VALUES"
                        " (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (request_id) DO NOTHING"
                        " RETURNING id",
                        (item.request_id, item.query_id, item.left_id, item.right_id,
                         int(item.choice), mu_left, mu_right, item.labeler, item.source, at),
                    ).fetchone()
                except sqlite3.IntegrityError as e:
                    self._blame(conn, [(i, item)], e)
                if row is not None:
                    seqs.append(int(row[0]))
            stored = self._comparisons_by_request(conn, [c.request_id for c in checked])
            if seqs:
                before = conn.execute("SELECT value FROM meta WHERE key = 'imported'").fetchone()
                imports = json.loads(before[0]) if before is not None else []
                imports.append({**provenance, "first_seq": min(seqs), "last_seq": max(seqs),
                                "count": len(seqs)})
                conn.execute("INSERT INTO meta (key, value) VALUES ('imported', ?) ON CONFLICT"
                             "(key) DO UPDATE SET value = excluded.value", (json.dumps(imports),))
        return [stored[c.request_id] for c in checked]

    def imports(self) -> list[dict[str, Any]]:
        """What :meth:`import_labels` recorded, oldest first (each with its seq range)."""
        value = self.get_meta("imported")
        return json.loads(value) if value is not None else []

    def imported_seqs(self) -> set[int]:
        """The store seqs of the comparisons imported from other runs' exports."""
        return {seq for entry in self.imports()
                for seq in range(int(entry["first_seq"]), int(entry["last_seq"]) + 1)}

    # ---------------------------------------------------------------------------------- meta

    def set_meta(self, key: str, value: str) -> None:
        """Durably record a piece of run state (e.g. the label schedule's position) for resume."""
        if not isinstance(key, str) or not key:
            raise ValueError(f"meta key must be a non-empty string, got {key!r}")
        if not isinstance(value, str):
            raise ValueError(f"meta {key!r}: value must be a string, got {type(value).__name__}")
        with self._transaction() as conn:
            conn.execute(
                "INSERT INTO meta (key, value) VALUES (?, ?)"
                " ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (key, value),
            )

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        with self._connection() as conn:
            row = conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else row[0]

    def take_meta(self, key: str) -> str | None:
        """A meta key's value, deleted in the same transaction (None if it was not set): a
        record meant to be read once, by the next process over the store."""
        with self._transaction() as conn:
            row = conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
            if row is not None:
                conn.execute("DELETE FROM meta WHERE key = ?", (key,))
        return None if row is None else row[0]


# ---------------------------------------------------------------------------------- helpers


def _check_comparison(
    *,
    left_id: str,
    right_id: str,
    choice: Choice,
    labeler: str,
    source: str,
    request_id: str,
    query_id: str | None = None,
    mu: tuple[float, float] | None = None,
) -> _NewComparison:
    for name, value in (
        ("request_id", request_id),
        ("left_id", left_id),
        ("right_id", right_id),
        ("labeler", labeler),
        ("source", source),
    ):
        if not isinstance(value, str) or not value:
            raise ValueError(f"{name} must be a non-empty string, got {value!r}")
    if query_id is not None and (not isinstance(query_id, str) or not query_id):
        raise ValueError(f"query_id must be a non-empty string or None, got {query_id!r}")
    if left_id == right_id:
        raise ValueError(f"left_id and right_id are the same segment {left_id!r}")
    if not isinstance(choice, Choice):
        raise ValueError(f"choice must be a Choice, got {choice!r}")
    if mu is None:
        mu = choice.mu
    elif choice is Choice.INCOMPARABLE:
        raise ValueError(f"mu must be None for an INCOMPARABLE choice, got {mu!r}")
    else:
        try:
            mu = validate_mu(mu)
        except ValueError as e:
            raise ValueError(f"mu: {e}") from None
    return _NewComparison(
        left_id=left_id,
        right_id=right_id,
        choice=choice,
        mu=mu,
        labeler=labeler,
        source=source,
        request_id=request_id,
        query_id=query_id,
    )


def _check_query(index: int, query: object) -> QueryRecord:
    """``query`` as a QueryRecord to store, or a ValueError naming its index and field."""
    if not isinstance(query, QueryRecord):
        raise ValueError(f"query #{index}: expected a QueryRecord, got {type(query).__name__}")
    where = f"query #{index} ({query.id!r})"
    for name in ("id", "left_id", "right_id"):
        value = getattr(query, name)
        if not isinstance(value, str) or not value:
            raise ValueError(f"{where}: {name} must be a non-empty string, got {value!r}")
    if query.left_id == query.right_id:
        raise ValueError(f"{where}: left_id and right_id are the same segment {query.left_id!r}")
    if not isinstance(query.steps, int) or isinstance(query.steps, bool) or query.steps < 0:
        raise ValueError(f"{where}: steps must be an integer >= 0, got {query.steps!r}")
    for name in ("created_at", "disagreement", "left_return", "right_return"):
        value = getattr(query, name)
        if value is None and name in ("left_return", "right_return"):
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: {name} must be a number, got {value!r}")
        if math.isinf(value) or (math.isnan(value) and name != "disagreement"):
            raise ValueError(f"{where}: {name} must be finite, got {value!r}")
    # NaN as the one math.nan object, so that records compare equal (tuples compare
    # identical members as equal) whether they came from the caller or from the file.
    disagreement = math.nan if math.isnan(query.disagreement) else float(query.disagreement)
    if (query.seq == 0 and type(query.created_at) is float and disagreement is query.disagreement
            and all(r is None or type(r) is float
                    for r in (query.left_return, query.right_return))):
        return query  # already as stored: the usual case, and no copy to make
    return QueryRecord(
        query.id, query.left_id, query.right_id, float(query.created_at), disagreement,
        None if query.left_return is None else float(query.left_return),
        None if query.right_return is None else float(query.right_return), query.steps)


def _same_query(stored: QueryRecord, query: QueryRecord) -> bool:
    """The same content, seq aside (a NaN disagreement equals a NaN one)."""
    if math.isnan(stored.disagreement) or math.isnan(query.disagreement):
        if not (math.isnan(stored.disagreement) and math.isnan(query.disagreement)):
            return False
        stored = replace(stored, disagreement=0.0)
        query = replace(query, disagreement=0.0)
    return replace(stored, seq=0) == replace(query, seq=0)


def _query_record(row: Sequence[Any]) -> QueryRecord:
    seq, qid, left_id, right_id, disagreement, left_return, right_return, steps, created = row
    return QueryRecord(id=qid, left_id=left_id, right_id=right_id, created_at=created,
                       disagreement=math.nan if disagreement is None else disagreement,
                       left_return=left_return, right_return=right_return, steps=steps,
                       seq=seq)


def _check_segments(item: _NewComparison, missing: set[str]) -> None:
    """KeyError naming the field if one of ``item``'s segments is among ``missing``."""
    for field_name, segment_id in (("left_id", item.left_id), ("right_id", item.right_id)):
        if segment_id in missing:
            raise KeyError(
                f"{field_name}: segment {segment_id!r} is not in the label store;"
                " store the segment before labeling it"
            )


@contextmanager
def _item_context(index: int, item: object) -> Iterator[None]:
    """Prefix an error with which batch item caused it, keeping its type (ValueError/KeyError)."""
    try:
        yield
    except (ValueError, KeyError) as e:
        if isinstance(item, Mapping):
            request_id = item.get("request_id")
        else:
            request_id = getattr(item, "request_id", None)
        message = e.args[0] if e.args else repr(e)
        raise type(e)(f"comparison #{index} (request_id={request_id!r}): {message}") from None


def _record(row: tuple[Any, ...]) -> ComparisonRecord:
    seq, request_id, query_id, left_id, right_id, choice, mu_left, mu_right, *rest = row
    labeler, source, created_at = rest
    return ComparisonRecord(
        seq=seq,
        request_id=request_id,
        query_id=query_id,
        left_id=left_id,
        right_id=right_id,
        choice=Choice(choice),
        mu=None if mu_left is None else (float(mu_left), float(mu_right)),
        labeler=labeler,
        source=source,
        created_at=created_at,
    )


def _dump_array(segment_id: str, name: str, value: object) -> bytes:
    buf = io.BytesIO()
    try:
        np.save(buf, np.asarray(value), allow_pickle=False)
    except ValueError as e:  # object arrays: pickling would make the store unsafe to open
        raise ValueError(f"segment {segment_id!r}: cannot store {name}: {e}") from None
    return zlib.compress(buf.getvalue(), _ZLIB_LEVEL)


def _dump_arrays(segment_id: str, arrays: Mapping[str, np.ndarray]) -> bytes:
    """The layout of ``np.savez`` (a zip of ``<key>.npy``), written by hand: ``np.savez(**d)``
    would mistake a key named ``file`` or ``allow_pickle`` for its own arguments, and only
    recent numpy lets it refuse object arrays."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for key, value in arrays.items():
            # A fixed timestamp keeps the bytes a function of the arrays alone.
            entry = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(entry, "w", force_zip64=True) as f:
                try:
                    np.lib.format.write_array(f, np.asarray(value), allow_pickle=False)
                except ValueError as e:
                    raise ValueError(
                        f"segment {segment_id!r}: cannot store render_state[{key!r}]: {e}"
                    ) from None
    return zlib.compress(buf.getvalue(), _ZLIB_LEVEL)


def _load_array(blob: bytes) -> np.ndarray:
    return np.load(io.BytesIO(zlib.decompress(blob)), allow_pickle=False)


def _load_arrays(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(zlib.decompress(blob)), allow_pickle=False) as npz:
        return {key: npz[key] for key in npz.files}


def _dump_info(segment_id: str, info: Mapping[str, float | int | str]) -> str:
    try:
        return json.dumps(dict(info), sort_keys=True, allow_nan=True)
    except (TypeError, ValueError) as e:
        raise ValueError(f"segment {segment_id!r}: info is not JSON-serialisable: {e}") from None


def _encode_segment(seg: Segment) -> _SegmentRow:
    if not isinstance(seg, Segment):
        raise ValueError(f"expected a Segment, got {type(seg).__name__}")
    return _SegmentRow(
        id=seg.id,
        obs=_dump_array(seg.id, "obs", seg.obs),
        acts=_dump_array(seg.id, "acts", seg.acts),
        true_rewards=_dump_array(seg.id, "true rewards", seg.truth.rewards),
        render_state=_dump_arrays(seg.id, seg.truth.render_state),
        info=_dump_info(seg.id, seg.info),
    )


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    # Bitwise, so NaNs and -0.0 compare as stored: "the same segment" means the same bytes.
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _same_segment(stored: tuple[bytes, bytes, bytes, bytes, str], seg: Segment, info: str) -> bool:
    """Compare decoded arrays, not blobs: compressed bytes may differ across zlib builds."""
    obs, acts, rewards, render_state, stored_info = stored
    # Re-dump so that both sides are in the same canonical form (and NaN equals NaN).
    if json.dumps(json.loads(stored_info), sort_keys=True) != info:
        return False
    old_render = _load_arrays(render_state)
    new_render = seg.truth.render_state
    if list(old_render) != list(new_render):
        return False
    pairs = [
        (_load_array(obs), seg.obs),
        (_load_array(acts), seg.acts),
        (_load_array(rewards), seg.truth.rewards),
        *((old_render[k], new_render[k]) for k in old_render),
    ]
    return all(_same_array(a, np.asarray(b)) for a, b in pairs)
