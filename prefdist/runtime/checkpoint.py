"""A run's checkpoint: everything a resume needs (``RUN_DIR/checkpoint.pt``, see
:mod:`prefdist.runtime.run_dir`).

The driver writes it every ``checkpoint_every`` policy updates and at the end of the run.
Writes are atomic (a temporary file in the same directory, fsynced, then ``os.replace``), so
a run killed at any moment, SIGKILL included, leaves the previous checkpoint or the new one,
never a torn file. What a checkpoint holds (format 1)::

    format          1
    config          asdict(RunConfig) the state was produced under
    update          policy updates done
    env_steps       RL env steps done
    wall_seconds    the run's wall clock so far (time spent dead is not counted)
    returns         true returns of the latest episodes (for the summary's final return)
    worker_restarts counter carried across the resume
    policy          GaussianMlpPolicy.get_weights(): {"version", "state"}, numpy arrays
    learner         LearnerRole.state_dict(): policy, optimiser, return scaler, RNG, updates
    reward          RewardModelRole.state_dict(), or None on the true reward
    rng             the driver process's global torch and numpy RNG states

Labels are not copied into it: the label store is their durable record and is committed
before a label is acknowledged. Nor are the queries offered for labeling: each is stored
before it can be leased, and a resume offers again those still unanswered (the reward state
keeps only the count offered and the store seq of the latest, ``queries_seq``; checkpoints
of earlier versions list their unanswered queries as ``pending``, and those still load).
A resume rebuilds the reward model's dataset from the store (the checkpoint keeps each
member's bootstrap counts) and takes in the labels committed after the checkpoint, so no
acknowledged label is lost whenever the run died.

Loading uses ``torch.load(weights_only=True)`` with numpy arrays allowed, so opening a
checkpoint never runs code from the file.

A checkpoint carries no device: every tensor is written from the CPU and read onto the CPU,
and each role moves what it loads to its own device (``load_state_dict``), so a run started
on a GPU resumes on a CPU-only machine and the reverse.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prefdist.core.devices import to_cpu

FORMAT = 1
_TMP_SUFFIX = ".tmp"


def numpy_globals() -> list[Any]:
    """What unpickling numpy arrays and scalars needs, found portably across numpy 1 and 2."""
    reconstruct = np.zeros(1).__reduce__()[0]
    scalar = np.float64(0).__reduce__()[0]
    dtypes = [type(np.dtype(t)) for t in (np.bool_, np.int8, np.int16, np.int32, np.int64,
                                          np.uint8, np.uint16, np.uint32, np.uint64,
                                          np.float16, np.float32, np.float64)]
    # bytes: pickle protocol 2 (torch.save's) writes the b"" of an empty array as bytes().
    return [reconstruct, scalar, np.ndarray, np.dtype, bytes, *dtypes]


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # not supported on every platform; the replace itself is still atomic
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, write: Any) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, fsync it and move it into
    place, so readers (and a resume after a crash) see the old file or the new one."""
    path = Path(path)
    tmp = path.with_name(path.name + _TMP_SUFFIX)
    try:
        with tmp.open("wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def save_checkpoint(path: Path, state: Mapping[str, Any]) -> None:
    """Write ``state`` (a dict of the layout above) atomically to ``path``, every tensor in
    it on the CPU."""
    if state.get("format") != FORMAT:
        raise ValueError(f"checkpoint state must carry format {FORMAT}")
    cpu_state = to_cpu(dict(state))
    atomic_write_bytes(Path(path), lambda f: torch.save(cpu_state, f))


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read and check a checkpoint; every failure is a ValueError naming the file and the fix."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(
            f"{path} does not exist: the run stopped before its first checkpoint (one is "
            "written every checkpoint_every updates); start it again with a new --run-dir")
    try:
        with torch.serialization.safe_globals(numpy_globals()):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated zip, a pickle with foreign objects, an I/O error
        raise ValueError(
            f"{path} is corrupt or not a prefdist checkpoint ({_why_unreadable(path, e)}); "
            "restore it from a backup, or start the run afresh with a new --run-dir") from None
    if not isinstance(state, dict) or "format" not in state:
        raise ValueError(f"{path} is not a prefdist checkpoint (no format field); pass the "
                         "directory a `prefdist train` run wrote")
    if state["format"] != FORMAT:
        raise ValueError(f"{path} has checkpoint format {state['format']!r}; this prefdist reads "
                         f"format {FORMAT}: use the prefdist version that wrote it")
    needed = ("config", "update", "env_steps", "policy", "learner", "reward")
    absent = [k for k in needed if k not in state]
    if absent:
        raise ValueError(f"{path} is an incomplete checkpoint (no {', '.join(absent)}); restore "
                         "it from a backup, or start the run afresh with a new --run-dir")
    return state


def _why_unreadable(path: Path, error: Exception) -> str:
    """A short reason: torch's own messages run to paragraphs."""
    if isinstance(error, OSError):
        return f"cannot read it: {error.strerror or error}"
    if not zipfile.is_zipfile(path):
        return "truncated, or not a checkpoint file at all"
    if isinstance(error, pickle.UnpicklingError):
        return ("it holds objects a prefdist checkpoint never contains, so it was not loaded: "
                "that could run code")
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0][:120]}" if text else type(error).__name__


def global_rng_state() -> dict[str, Any]:
    """This process's global RNGs (roles use their own generators; this covers the rest)."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}


def set_global_rng_state(state: Mapping[str, Any] | None) -> None:
    if not state:
        return
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])


def truncate_metrics(path: Path, update: int) -> int:
    """Keep only the rows of ``metrics.jsonl`` up to checkpointed ``update``, so the resumed
    curve continues without duplicates: rows the killed run wrote after its last checkpoint
    describe updates that are redone. A torn last line is dropped too. Returns rows dropped."""
    path = Path(path)
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            keep = isinstance(row, dict) and int(row.get("update", math.inf)) <= update
        except (ValueError, TypeError, OverflowError):
            keep = False
        if keep:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        text = "".join(line + "\n" for line in kept).encode()
        atomic_write_bytes(path, lambda f: f.write(text))
    return dropped


def remove_stale_temp(path: Path) -> None:
    """A checkpoint write that a kill interrupted leaves its temporary file; drop it."""
    Path(path).with_name(Path(path).name + _TMP_SUFFIX).unlink(missing_ok=True)
