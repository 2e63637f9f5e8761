"""Rendered clips on disk: content-addressed files and a durable segment -> clip index.

A clip's id is the SHA-256 of its bytes, so a reader can check what it got and the same
bytes are stored once however many segments show them. Files live under
``root/<id[:2]>/<id>.webm`` and are written to a temporary name, fsynced and renamed, so a
crash never leaves a torn file under a clip's name. The index is a small SQLite file
(``root/index.sqlite3``) mapping segment ids to clip metadata; it survives restarts, and on
opening, entries whose file is gone are dropped and files no entry names are deleted.
Each entry keeps the media type it was put with (with its codec, e.g.
``video/webm; codecs="vp9"``); an index written before media types named their codec holds the
bare ``video/webm``, and those clips are served with it as stored (the files are the same
WebM, VP8 or VP9, under the same names).

Disk use is bounded by ``max_bytes``: each :meth:`ClipStore.put` that takes the store over
it prunes the oldest clips first, but never a clip that is *needed* (a segment of a query
still waiting for labels, as told by :meth:`ClipStore.set_needed`), and labeled clips only
when ``keep_labeled`` is False. Needed (and kept labeled) clips may hold the store above
the bound: they are never deleted to meet it.

Implements :class:`prefdist.services.labeling.ClipSource`. Thread-safe: one lock guards the
index and the files.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from prefdist.core.types import ClipMeta, base_media_type
from prefdist.render.encode import WEBM_MEDIA_TYPE

log = logging.getLogger(__name__)

INDEX_FILE = "index.sqlite3"
_TMP_DIR = "tmp"
_SUFFIXES = {WEBM_MEDIA_TYPE: ".webm"}
DEFAULT_MAX_BYTES = 1 << 30  # ~6,000 MuJoCo clips of 1.5 s at 320x240

_SCHEMA = """
CREATE TABLE IF NOT EXISTS clips (
    segment_id TEXT PRIMARY KEY,
    clip_id TEXT NOT NULL,
    media_type TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    fps REAL NOT NULL,
    frames INTEGER NOT NULL,
    size_bytes INTEGER NOT NULL,
    created_at REAL NOT NULL,
    seq INTEGER NOT NULL,
    labeled INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS clips_clip_id ON clips(clip_id);
"""


def clip_file(root: Path, clip_id: str, media_type: str) -> Path:
    """Where a clip store under ``root`` keeps the clip ``clip_id``."""
    # By the bare type: clips stored as "video/webm" (before media types named their
    # codec) and as 'video/webm; codecs="vp8"' alike are .webm files.
    suffix = _SUFFIXES.get(base_media_type(media_type), ".bin")
    return root / clip_id[:2] / f"{clip_id}{suffix}"


def read_clip_index(root: str | os.PathLike[str]) -> dict[str, tuple[ClipMeta, Path]]:
    """The clips a clip store under ``root`` holds, by segment id, with their files: read
    only, so that a live run's store is left as it is (opening a :class:`ClipStore` would
    prune and tidy it). Entries whose file is missing or of another size are left out; an
    absent index is no clips."""
    index = Path(root) / INDEX_FILE
    if not index.is_file():
        return {}
    try:
        conn = sqlite3.connect(f"{index.resolve().as_uri()}?mode=ro", uri=True)
        try:
            rows = conn.execute("SELECT segment_id, clip_id, media_type, width, height, fps,"
                                " frames, size_bytes FROM clips").fetchall()
        finally:
            conn.close()
    except sqlite3.Error as e:
        raise ValueError(f"clip index {index} cannot be read: {e}") from None
    found: dict[str, tuple[ClipMeta, Path]] = {}
    for sid, cid, media, width, height, fps, frames, size in rows:
        path = clip_file(Path(root), cid, media)
        with contextlib.suppress(OSError):
            if path.stat().st_size == size:
                found[sid] = (ClipMeta(cid, sid, media, width, height, fps, frames, size, cid),
                              path)
    return found


@dataclass
class _Entry:
    meta: ClipMeta
    seq: int  # put order: "oldest" for pruning
    labeled: bool


class ClipStore:
    """Clips by segment id, on disk under ``root`` (see the module docstring)."""

    def __init__(self, root: str | os.PathLike[str], max_bytes: int | None = DEFAULT_MAX_BYTES,
                 keep_labeled: bool = False) -> None:
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0 or None, got {max_bytes}")
        self.root = Path(root)
        self.max_bytes = max_bytes
        self.keep_labeled = keep_labeled
        self._lock = threading.RLock()
        self._entries: dict[str, _Entry] = {}  # segment id -> entry
        self._by_clip: dict[str, set[str]] = {}  # clip id -> segment ids showing it
        self._sizes: dict[str, int] = {}  # clip id -> file size
        self._needed: frozenset[str] = frozenset()
        self._listeners: list[Callable[[list[str]], None]] = []
        self._seq = 0
        self._closed = False
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / _TMP_DIR).mkdir(exist_ok=True)
        self._conn = sqlite3.connect(self.root / INDEX_FILE, check_same_thread=False,
                                     isolation_level=None)
        try:
            self._conn.execute("PRAGMA journal_mode=WAL")
            # NORMAL, not FULL: a clip lost in a power cut is re-rendered, never a label lost.
            self._conn.execute("PRAGMA synchronous=NORMAL")
            self._conn.executescript(_SCHEMA)
            self._load()
        except BaseException:
            self._conn.close()
            raise

    # -- opening -------------------------------------------------------------------------
    def _path(self, clip_id: str, media_type: str) -> Path:
        return clip_file(self.root, clip_id, media_type)

    def _load(self) -> None:
        rows = self._conn.execute(
            "SELECT segment_id, clip_id, media_type, width, height, fps, frames, size_bytes,"
            " seq, labeled FROM clips ORDER BY seq").fetchall()
        missing: list[str] = []
        for sid, cid, media, width, height, fps, frames, size, seq, labeled in rows:
            path = self._path(cid, media)
            try:
                on_disk = path.stat().st_size
            except FileNotFoundError:
                on_disk = -1
            if on_disk != size:
                # Gone (deleted by hand, a crash between unlink and the index update) or
                # truncated: either way it has to be rendered again.
                missing.append(sid)
                continue
            meta = ClipMeta(cid, sid, media, width, height, fps, frames, size, cid)
            self._add_entry(_Entry(meta, seq, bool(labeled)))
            self._seq = max(self._seq, seq)
        if missing:
            log.warning("clip store %s: %d indexed clip(s) missing or truncated on disk; "
                        "dropped, they will be re-rendered", self.root, len(missing))
            self._delete_rows(missing)
        self._remove_orphans()

    def _remove_orphans(self) -> None:
        # Files no entry names: a crash after a file was renamed into place but before its
        # index row committed, or temporaries of an interrupted write.
        for part in (self.root / _TMP_DIR).iterdir():
            with contextlib.suppress(OSError):
                part.unlink()
        for sub in self.root.iterdir():
            if not sub.is_dir() or sub.name == _TMP_DIR or len(sub.name) != 2:
                continue
            for path in sub.iterdir():
                if path.stem not in self._by_clip:
                    with contextlib.suppress(OSError):
                        path.unlink()

    def _add_entry(self, entry: _Entry) -> None:
        meta = entry.meta
        self._entries[meta.segment_id] = entry
        self._by_clip.setdefault(meta.clip_id, set()).add(meta.segment_id)
        self._sizes[meta.clip_id] = meta.size_bytes

    def _delete_rows(self, segment_ids: Iterable[str]) -> None:
        ids = [(s,) for s in segment_ids]
        if ids:
            self._conn.execute("BEGIN")
            try:
                self._conn.executemany("DELETE FROM clips WHERE segment_id = ?", ids)
                self._conn.execute("COMMIT")
            except BaseException:
                if self._conn.in_transaction:
                    self._conn.execute("ROLLBACK")
                raise

    # -- ClipSource ----------------------------------------------------------------------
    def clip_for(self, segment_id: str) -> ClipMeta | None:
        """The clip showing ``segment_id``, or None if it is not (or no longer) rendered."""
        with self._lock:
            entry = self._entries.get(segment_id)
            return entry.meta if entry is not None else None

    def read(self, clip_id: str) -> tuple[ClipMeta, bytes]:
        """The clip's metadata and bytes, checked against its id (their SHA-256).

        KeyError for a clip that is not in the store (never rendered, or pruned). ValueError
        for one whose file is corrupt or gone: the clip is dropped from the index, so that
        the renderer draws it again (listeners of :meth:`add_listener` are told).
        """
        with self._lock:
            self._check_open()
            segments = self._by_clip.get(clip_id)
            if not segments:
                raise KeyError(clip_id)
            meta = self._entries[min(segments)].meta
            path = self._path(clip_id, meta.media_type)
            try:
                data = path.read_bytes()
            except FileNotFoundError:
                problem = "its file is missing"
            else:
                digest = hashlib.sha256(data).hexdigest()
                if digest == clip_id:
                    return meta, data
                problem = f"its bytes hash to {digest[:12]}…, not {clip_id[:12]}…"
            dropped = sorted(segments)
            self._drop_clip(clip_id)
        log.warning("clip %s (segment %s) is corrupt on disk: %s; dropped", clip_id[:12],
                    ", ".join(dropped), problem)
        self._tell(dropped)
        raise ValueError(f"clip {clip_id} is corrupt on disk ({problem}); it was dropped "
                         "and will be rendered again")

    # -- writing -------------------------------------------------------------------------
    def put(self, segment_id: str, data: bytes, *, width: int, height: int, fps: float,
            frames: int, media_type: str = WEBM_MEDIA_TYPE) -> ClipMeta:
        """Store ``data`` as the clip of ``segment_id`` (replacing an older one), then prune
        to ``max_bytes``. Durable when it returns."""
        if not segment_id:
            raise ValueError("segment_id must be non-empty")
        if not data:
            raise ValueError(f"segment {segment_id}: refusing to store an empty clip")
        clip_id = hashlib.sha256(data).hexdigest()
        meta = ClipMeta(clip_id, segment_id, media_type, int(width), int(height), float(fps),
                        int(frames), len(data), clip_id)
        path = self._path(clip_id, media_type)
        tmp = self.root / _TMP_DIR / f"{uuid.uuid4().hex}.part"
        # Written outside the lock (clips are ~100 kB; writers should not hold up readers)
        # to a private name, then renamed in under the lock.
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        with self._lock:
            try:
                self._check_open()
                path.parent.mkdir(exist_ok=True)
                # Same name, same bytes: replacing also heals a corrupt copy of this clip.
                os.replace(tmp, path)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
            old = self._entries.get(segment_id)
            self._seq += 1
            self._conn.execute(
                "INSERT OR REPLACE INTO clips (segment_id, clip_id, media_type, width, height,"
                " fps, frames, size_bytes, created_at, seq, labeled)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (segment_id, clip_id, media_type, meta.width, meta.height, meta.fps,
                 meta.frames, meta.size_bytes, time.time(), self._seq,
                 int(old.labeled) if old else 0))
            if old is not None:
                self._forget(segment_id, unlink=old.meta.clip_id != clip_id)
            self._add_entry(_Entry(meta, self._seq, old.labeled if old else False))
            self._prune(protect=segment_id)
        return meta

    def set_needed(self, segment_ids: Iterable[str]) -> None:
        """The segments whose clips must not be pruned (those of queries still waiting for
        labels); replaces the previous set. Not persisted: the renderer sets it again."""
        with self._lock:
            self._needed = frozenset(segment_ids)

    def mark_labeled(self, segment_ids: Iterable[str]) -> None:
        """These segments' queries were answered: with ``keep_labeled`` their clips stay."""
        ids = [s for s in segment_ids]
        with self._lock:
            self._check_open()
            changed = []
            for sid in ids:
                entry = self._entries.get(sid)
                if entry is not None and not entry.labeled:
                    entry.labeled = True
                    changed.append((sid,))
            if changed:
                self._conn.executemany("UPDATE clips SET labeled = 1 WHERE segment_id = ?",
                                       changed)

    def drop(self, segment_id: str) -> bool:
        """Remove ``segment_id``'s clip (its file too, unless another segment shows it)."""
        with self._lock:
            self._check_open()
            if segment_id not in self._entries:
                return False
            self._delete_rows([segment_id])
            self._forget(segment_id)
            return True

    def prune(self) -> list[str]:
        """Prune to ``max_bytes`` now; returns the segment ids whose clips were removed."""
        with self._lock:
            self._check_open()
            return self._prune()

    def _prune(self, protect: str | None = None) -> list[str]:
        if self.max_bytes is None or self.total_bytes <= self.max_bytes:
            return []
        candidates = sorted(
            (e for sid, e in self._entries.items()
             if sid != protect and sid not in self._needed
             and not (e.labeled and self.keep_labeled)),
            key=lambda e: e.seq)
        removed: list[str] = []
        for entry in candidates:
            if self.total_bytes <= self.max_bytes:
                break
            removed.append(entry.meta.segment_id)
            self._forget(entry.meta.segment_id)
        self._delete_rows(removed)
        if self.total_bytes > self.max_bytes:
            log.info("clip store %s holds %d bytes, above its %d: the rest is needed or kept",
                     self.root, self.total_bytes, self.max_bytes)
        return removed

    def _forget(self, segment_id: str, unlink: bool = True) -> None:
        """Drop an entry from memory (not the index), and its file once nothing shows it."""
        entry = self._entries.pop(segment_id)
        clip_id = entry.meta.clip_id
        others = self._by_clip.get(clip_id, set())
        others.discard(segment_id)
        if not others:
            self._by_clip.pop(clip_id, None)
            self._sizes.pop(clip_id, None)
            if unlink:
                with contextlib.suppress(FileNotFoundError):
                    self._path(clip_id, entry.meta.media_type).unlink()

    def _drop_clip(self, clip_id: str) -> None:
        segments = sorted(self._by_clip.get(clip_id, ()))
        self._delete_rows(segments)
        for sid in segments:
            self._forget(sid)

    # -- listeners -----------------------------------------------------------------------
    def add_listener(self, callback: Callable[[list[str]], None]) -> None:
        """Call ``callback(segment_ids)`` when clips are dropped as corrupt (from the reading
        thread; it must be quick): the renderer re-renders them."""
        with self._lock:
            self._listeners.append(callback)

    def remove_listener(self, callback: Callable[[list[str]], None]) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)

    def _tell(self, segment_ids: list[str]) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for callback in listeners:
            try:
                callback(segment_ids)
            except Exception:  # a listener's bug must not turn a read into a crash
                log.exception("clip store listener failed")

    # -- introspection and lifecycle -----------------------------------------------------
    @property
    def total_bytes(self) -> int:
        """Bytes of clip files on disk (each file counted once)."""
        with self._lock:
            return sum(self._sizes.values())

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def __contains__(self, segment_id: object) -> bool:
        with self._lock:
            return segment_id in self._entries

    def segment_ids(self) -> list[str]:
        """Segments with a clip, oldest first."""
        with self._lock:
            return [e.meta.segment_id for e in sorted(self._entries.values(),
                                                      key=lambda e: e.seq)]

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"clip store {self.root} is closed")

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._conn.close()

    def __enter__(self) -> ClipStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ClipStore({str(self.root)!r}, clips={len(self)}, bytes={self.total_bytes})"
