"""The open file format labels leave a run in: a directory of NPZ arrays and a JSON manifest.

``docs/labels_format.md`` is the format's specification (numpy and json read it); this module
writes it (:func:`write_labels`), checks it without loading the arrays (:func:`check_labels`)
and reads it back (:func:`read_labels`). It knows nothing of runs: the caller
(:mod:`prefdist.runtime.transfer`) says which task and spaces the labels are for, and
whether they fit another run. Layout::

    labels.json     the manifest: format, task, spaces, segments (ids, info, clips), comparisons
    segments.npz    the segments' arrays, stacked: obs, acts, true_rewards, render_state.<key>
    clips/          with clips: <segment id>.webm, the clips the labelers were shown

An export is written under a temporary name beside ``out`` and renamed into place, so a
reader never sees half of one, and an existing ``out`` is never replaced.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from prefdist.core.types import Choice, ClipMeta, Segment, SegmentTruth, validate_mu
from prefdist.labels.store import ComparisonRecord

FORMAT = "prefdist-labels"
FORMAT_VERSION = 1
MANIFEST_FILE = "labels.json"
ARRAYS_FILE = "segments.npz"
CLIPS_DIR = "clips"
# How a choice is spelled in the manifest (its value in prefdist.v1.Choice beside it).
CHOICE_NAMES = {Choice.LEFT: "left", Choice.RIGHT: "right", Choice.TIE: "tie",
                Choice.INCOMPARABLE: "incomparable"}
_CHOICES = {name: choice for choice, name in CHOICE_NAMES.items()}
_RENDER = "render_state."
_ROWS = "render_state_rows."
_CLIP_SUFFIXES = {"video/webm": ".webm"}
_MANIFEST_FIELDS = ("format", "format_version", "prefdist_version", "exported_at", "run",
                    "task", "env_id", "segment_length", "spaces", "arrays", "segments",
                    "comparisons")


class LabelFormatError(ValueError):
    """An export that is not in the documented format; the message names the file and field."""


@dataclass(frozen=True)
class ExportedComparison(ComparisonRecord):
    """One comparison as the manifest holds it: the stored label (``seq``: its order in the
    run that stored it) and whether that run had imported it from an earlier export."""

    imported: bool = False


@dataclass(frozen=True)
class LabelExport:
    """An export read back: the manifest (all of ``labels.json``), the segments in array order
    and the comparisons in manifest order."""

    path: Path
    manifest: dict[str, Any]
    segments: list[Segment]
    comparisons: list[ExportedComparison]


def resolve(path: str | os.PathLike[str]) -> Path:
    """The export directory ``path`` names (the directory, or its ``labels.json``)."""
    p = Path(path)
    if p.is_file() and p.name == MANIFEST_FILE:
        return p.parent
    if p.is_dir() and (p / MANIFEST_FILE).is_file():
        return p
    if not p.exists():
        raise FileNotFoundError(f"no label export at {p}: expected a directory holding "
                                f"{MANIFEST_FILE} (written by `prefdist labels export`)")
    raise LabelFormatError(f"{p} is not a label export: it is neither a directory holding "
                           f"{MANIFEST_FILE} nor that file")


# ----------------------------------------------------------------------------------- writing

def write_labels(out: str | os.PathLike[str], header: Mapping[str, Any],
                 segment_ids: Sequence[str], load: Callable[[str], Segment],
                 comparisons: Sequence[ExportedComparison],
                 clips: Mapping[str, tuple[ClipMeta, Path]] | None = None) -> Path:
    """Write an export of ``comparisons`` between the segments ``segment_ids`` (in that
    order; ``load(id)`` reads one) to the directory ``out``.

    ``header``: the manifest's fields other than ``format``, ``format_version``, ``arrays``,
    ``segments`` and ``comparisons`` (``prefdist_version``, ``exported_at``, ``run``,
    ``task``, ``env_id``, ``segment_length``, ``spaces``). ``clips``: segment id -> (clip
    metadata, file) of the clips to copy into ``clips/`` (checked against their SHA-256).
    Segments are loaded again for each array written, one at a time, so an export of any
    size takes the memory of a segment, not of all of them. FileExistsError if ``out``
    exists; ValueError for segments the format cannot hold."""
    out = Path(out)
    if out.exists() or out.is_symlink():
        raise FileExistsError(f"{out} already exists; pass another --out (an export never "
                              "replaces anything)")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write {out}: the directory {out.parent} does not exist")
    ids = list(segment_ids)
    if len(set(ids)) != len(ids):
        raise ValueError("segments must be unique")
    known = set(ids)
    for c in comparisons:
        for sid in (c.left_id, c.right_id):
            if sid not in known:
                raise ValueError(f"comparison {c.request_id!r} names segment {sid!r}, which is "
                                 "not among the segments to export")
    plan = _plan(ids, load, int(header["segment_length"]))
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        with zipfile.ZipFile(tmp / ARRAYS_FILE, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for key, (rows, shape, dtype, part) in plan.arrays.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array_header_1_0(f, {
                        "descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                        "shape": (len(rows), *shape)})
                    for row in rows:
                        f.write(np.ascontiguousarray(part(load(ids[row])), dtype).tobytes())
            for key, rows in plan.rows.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asarray(rows, dtype=np.int64),
                                              allow_pickle=False)
        clip_entries = _copy_clips(tmp, clips or {})
        manifest = {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            **{k: header[k] for k in _MANIFEST_FIELDS if k in header},
            "arrays": ARRAYS_FILE,
            "segments": [{"id": sid, "info": info, "clip": clip_entries.get(sid)}
                         for sid, info in zip(ids, plan.info, strict=True)],
            "comparisons": [_comparison_json(c) for c in comparisons],
        }
        missing = [k for k in _MANIFEST_FIELDS if k not in manifest]
        if missing:
            raise ValueError(f"the header lacks {', '.join(missing)}")
        with (tmp / MANIFEST_FILE).open("w") as f:
            json.dump(manifest, f, indent=1)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# An array of the archive: the segment rows it holds, each row's shape and dtype, and the
# part of a segment that is its row.
_Array = tuple[list[int], tuple[int, ...], np.dtype, Callable[[Segment], np.ndarray]]


@dataclass
class _Plan:
    arrays: dict[str, _Array]
    rows: dict[str, list[int]]  # render_state_rows.<key>
    info: list[dict[str, Any]]


def _plan(ids: Sequence[str], load: Callable[[str], Segment], k: int) -> _Plan:
    """One pass over the segments: check that they stack (see docs/labels_format.md) and
    say what each array of the archive holds."""
    if not ids:
        raise ValueError("there are no segments to export")
    parts: dict[str, Callable[[Segment], np.ndarray]] = {
        "obs": lambda seg: np.asarray(seg.obs), "acts": lambda seg: np.asarray(seg.acts),
        "true_rewards": lambda seg: np.asarray(seg.truth.rewards)}
    first: dict[str, tuple[str, tuple[int, ...], np.dtype]] = {}  # key -> (segment, shape, dtype)
    rows: dict[str, list[int]] = {}
    info: list[dict[str, Any]] = []
    for i, sid in enumerate(ids):
        seg = load(sid)
        if len(seg) != k:
            raise ValueError(f"segment {sid!r} has {len(seg)} steps, not the segment length {k}")
        info.append(dict(seg.info))
        values = {key: part(seg) for key, part in parts.items()}
        for key, value in seg.truth.render_state.items():
            if not key or "/" in key:
                raise ValueError(f"render state key {key!r} cannot be a file name in the archive")
            values[_RENDER + key] = np.asarray(value)
            rows.setdefault(_ROWS + key, []).append(i)
        for key, value in values.items():
            seen = first.setdefault(key, (sid, value.shape, value.dtype))
            if (value.shape, value.dtype) != seen[1:]:
                raise ValueError(f"segment {sid!r}: {key} {value.dtype}{list(value.shape)} "
                                 f"differs from segment {seen[0]!r}'s {seen[2]}{list(seen[1])}; "
                                 "this format stacks each array")
    arrays: dict[str, _Array] = {
        key: (list(range(len(ids))), first[key][1], first[key][2], part)
        for key, part in parts.items()}
    for key in sorted(rows):
        name = key[len(_ROWS):]
        arrays[_RENDER + name] = (rows[key], first[_RENDER + name][1], first[_RENDER + name][2],
                                  lambda seg, name=name: np.asarray(seg.truth.render_state[name]))
    return _Plan(arrays, {key: rows[key] for key in sorted(rows)}, info)


def _copy_clips(root: Path, clips: Mapping[str, tuple[ClipMeta, Path]]) -> dict[str, Any]:
    entries: dict[str, Any] = {}
    if not clips:
        return entries
    (root / CLIPS_DIR).mkdir()
    for sid, (meta, source) in clips.items():
        suffix = _CLIP_SUFFIXES.get(meta.media_type.split(";")[0].strip(), ".bin")
        name = f"{CLIPS_DIR}/{sid}{suffix}"
        data = source.read_bytes()
        if hashlib.sha256(data).hexdigest() != meta.sha256:
            raise ValueError(f"clip {source} of segment {sid!r} does not match its SHA-256 "
                             "(corrupt on disk)")
        (root / name).write_bytes(data)
        entries[sid] = {"file": name, "media_type": meta.media_type, "width": meta.width,
                        "height": meta.height, "fps": meta.fps, "frames": meta.frames,
                        "sha256": meta.sha256}
    return entries


def _comparison_json(c: ExportedComparison) -> dict[str, Any]:
    return {"seq": c.seq, "request_id": c.request_id, "query_id": c.query_id,
            "left_id": c.left_id, "right_id": c.right_id, "choice": CHOICE_NAMES[c.choice],
            "mu": list(c.mu) if c.mu is not None else None, "labeler": c.labeler,
            "source": c.source, "created_at": c.created_at, "imported": c.imported}


# ----------------------------------------------------------------------------------- reading

def read_manifest(path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any]]:
    """The export's directory and its checked manifest (every field of the format present
    and well-typed, every comparison valid and naming listed segments)."""
    root = resolve(path)
    where = root / MANIFEST_FILE
    try:
        manifest = json.loads(where.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise LabelFormatError(f"{where} is not readable JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise LabelFormatError(f"{where} is not a JSON object")
    if manifest.get("format") != FORMAT:
        raise LabelFormatError(f"{where}: format is {manifest.get('format')!r}, not {FORMAT!r}: "
                               "not a prefdist label export")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise LabelFormatError(f"{where}: format_version {version!r}; this prefdist reads "
                               f"version {FORMAT_VERSION}")
    missing = [k for k in _MANIFEST_FIELDS if k not in manifest]
    if missing:
        raise LabelFormatError(f"{where} lacks {', '.join(missing)}")
    _expect(where, "env_id", manifest["env_id"], str)
    _expect(where, "task", manifest["task"], dict)
    _expect(where, "spaces", manifest["spaces"], dict)
    _expect(where, "arrays", manifest["arrays"], str)
    k = manifest["segment_length"]
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise LabelFormatError(f"{where}: segment_length must be a positive integer, got {k!r}")
    segments = _expect(where, "segments", manifest["segments"], list)
    ids: set[str] = set()
    for i, entry in enumerate(segments):
        field = f"segments[{i}]"
        _expect(where, field, entry, dict)
        sid = entry.get("id")
        if not isinstance(sid, str) or not sid:
            raise LabelFormatError(f"{where}: {field}.id must be a non-empty string")
        if sid in ids:
            raise LabelFormatError(f"{where}: {field}.id {sid!r} is listed twice")
        ids.add(sid)
        _expect(where, f"{field}.info", entry.get("info"), dict)
        if entry.get("clip") is not None:
            _expect(where, f"{field}.clip", entry["clip"], dict)
    comparisons = _expect(where, "comparisons", manifest["comparisons"], list)
    if not comparisons:
        raise LabelFormatError(f"{where} holds no comparisons")
    requests: set[str] = set()
    for i, entry in enumerate(comparisons):
        c = _comparison(where, i, entry, ids)
        if c.request_id in requests:
            raise LabelFormatError(f"{where}: comparisons[{i}].request_id {c.request_id!r} is "
                                   "used twice")
        requests.add(c.request_id)
    return root, manifest


def _expect(where: Path, field: str, value: Any, kind: type) -> Any:
    if not isinstance(value, kind):
        raise LabelFormatError(f"{where}: {field} must be a JSON "
                               f"{'object' if kind is dict else kind.__name__}, got {value!r:.60}")
    return value


def _comparison(where: Path, i: int, entry: Any, ids: set[str]) -> ExportedComparison:
    field = f"comparisons[{i}]"
    _expect(where, field, entry, dict)

    def text(name: str, optional: bool = False) -> str | None:
        value = entry.get(name)
        if optional and value is None:
            return None
        if not isinstance(value, str) or not value:
            raise LabelFormatError(f"{where}: {field}.{name} must be a non-empty string, got "
                                   f"{value!r}")
        return value

    def number(name: str) -> float:
        value = entry.get(name)
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value):
            raise LabelFormatError(f"{where}: {field}.{name} must be a finite number, got "
                                   f"{value!r}")
        return float(value)

    left, right = text("left_id"), text("right_id")
    assert left is not None and right is not None
    for name, sid in (("left_id", left), ("right_id", right)):
        if sid not in ids:
            raise LabelFormatError(f"{where}: {field}.{name} {sid!r} is not among the segments")
    if left == right:
        raise LabelFormatError(f"{where}: {field} compares segment {left!r} with itself")
    name = entry.get("choice")
    if name not in _CHOICES:
        raise LabelFormatError(f"{where}: {field}.choice must be one of "
                               f"{', '.join(_CHOICES)}, got {name!r}")
    choice = _CHOICES[name]
    mu = entry.get("mu")
    if choice is Choice.INCOMPARABLE:
        if mu is not None:
            raise LabelFormatError(f"{where}: {field}.mu must be null for an incomparable pair")
    else:
        try:
            if not isinstance(mu, list):
                raise ValueError(f"expected a list of two numbers, got {mu!r}")
            mu = validate_mu(mu)
        except ValueError as e:
            raise LabelFormatError(f"{where}: {field}.mu: {e}") from None
    seq = entry.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool):
        raise LabelFormatError(f"{where}: {field}.seq must be an integer, got {seq!r}")
    imported = entry.get("imported", False)
    if not isinstance(imported, bool):
        raise LabelFormatError(f"{where}: {field}.imported must be true or false")
    request_id, labeler, source = text("request_id"), text("labeler"), text("source")
    assert request_id is not None and labeler is not None and source is not None
    return ExportedComparison(seq=seq, request_id=request_id,
                              query_id=text("query_id", optional=True), left_id=left,
                              right_id=right, choice=choice, mu=mu, labeler=labeler,
                              source=source, created_at=number("created_at"),
                              imported=imported)


def check_labels(path: str | os.PathLike[str]) -> tuple[Path, dict[str, Any],
                                                         dict[str, tuple[tuple[int, ...], str]]]:
    """Check an export without loading its arrays: the manifest (:func:`read_manifest`),
    every archive member's CRC, and each array's shape against the manifest's segments and
    segment length. Returns the directory, the manifest and each array's (shape, dtype)."""
    root, manifest = read_manifest(path)
    where = root / str(manifest["arrays"])
    n, k = len(manifest["segments"]), int(manifest["segment_length"])
    headers: dict[str, tuple[tuple[int, ...], str]] = {}
    try:
        with zipfile.ZipFile(where) as zf:
            bad = zf.testzip()
            if bad is not None:
                raise LabelFormatError(f"{where}: member {bad} is corrupt (CRC mismatch)")
            for name in zf.namelist():
                if not name.endswith(".npy"):
                    raise LabelFormatError(f"{where}: {name} is not an .npy member")
                with zf.open(name) as f:
                    headers[name[:-4]] = _header(where, name, f)
    except FileNotFoundError:
        raise LabelFormatError(f"{where} is missing (the manifest's arrays)") from None
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise LabelFormatError(f"{where} is not a readable NPZ archive ({e})") from None
    for key in ("obs", "acts", "true_rewards"):
        if key not in headers:
            raise LabelFormatError(f"{where} lacks the array {key!r}")
        shape, _ = headers[key]
        if shape[:2] != (n, k):
            raise LabelFormatError(f"{where}: {key} has shape {list(shape)}; the manifest lists "
                                   f"{n} segments of {k} steps, so it must begin [{n}, {k}]")
    if len(headers["true_rewards"][0]) != 2:
        raise LabelFormatError(f"{where}: true_rewards must have shape [{n}, {k}]")
    for key in headers:
        if key in ("obs", "acts", "true_rewards"):
            continue
        if key.startswith(_RENDER):
            rows = _ROWS + key[len(_RENDER):]
            if rows not in headers:
                raise LabelFormatError(f"{where}: {key} has no {rows}")
            m = headers[rows][0]
            if len(m) != 1 or headers[key][0][:2] != (m[0], k):
                raise LabelFormatError(f"{where}: {key} has shape {list(headers[key][0])}, "
                                       f"{rows} {list(m)}: expected [M, {k}, ...] and [M]")
        elif key.startswith(_ROWS):
            if _RENDER + key[len(_ROWS):] not in headers:
                raise LabelFormatError(f"{where}: {key} has no {_RENDER + key[len(_ROWS):]}")
        else:
            raise LabelFormatError(f"{where}: unexpected array {key!r}")
    return root, manifest, headers


def _header(where: Path, name: str, f: IO[bytes]) -> tuple[tuple[int, ...], str]:
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except ValueError as e:
        raise LabelFormatError(f"{where}: {name} is not a readable .npy array ({e})") from None
    if dtype.hasobject:
        raise LabelFormatError(f"{where}: {name} holds Python objects; the format holds plain "
                               "numeric arrays only")
    return tuple(int(d) for d in shape), dtype.str


def read_labels(path: str | os.PathLike[str]) -> LabelExport:
    """Read a whole export (checked as :func:`check_labels` does): its segments, arrays
    bit-for-bit as exported, and its comparisons."""
    root, manifest, _ = check_labels(path)
    where = root / str(manifest["arrays"])
    entries = manifest["segments"]
    ids = {entry["id"] for entry in entries}
    try:
        with np.load(where, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise LabelFormatError(f"{where} cannot be read ({e})") from None
    render: list[dict[str, np.ndarray]] = [{} for _ in entries]
    for key, value in arrays.items():
        if key.startswith(_RENDER):
            rows = arrays[_ROWS + key[len(_RENDER):]]
            if rows.dtype.kind not in "iu" or len(np.unique(rows)) != len(rows) or (
                    len(rows) and not (rows.min() >= 0 and rows.max() < len(entries))):
                raise LabelFormatError(f"{where}: {_ROWS + key[len(_RENDER):]} must list "
                                       f"distinct integer rows below {len(entries)}")
            for row, state in zip(rows.tolist(), value, strict=True):
                render[row][key[len(_RENDER):]] = state
    segments = [Segment(obs=arrays["obs"][i], acts=arrays["acts"][i],
                        truth=SegmentTruth(arrays["true_rewards"][i], render[i]),
                        id=entry["id"], info=entry["info"])
                for i, entry in enumerate(entries)]
    comparisons = [_comparison(root / MANIFEST_FILE, i, entry, ids)
                   for i, entry in enumerate(manifest["comparisons"])]
    return LabelExport(root, manifest, segments, comparisons)

