"""A run's checkpoint: everything a resume needs, in ``RUN_DIR/checkpoint.pt``.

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
before a label is acknowledged. A resume rebuilds the reward model's dataset from the store
(the checkpoint keeps each member's bootstrap counts) and takes in the labels committed after
the checkpoint, so no acknowledged label is lost whenever the run died.

Loading uses ``torch.load(weights_only=True)`` with numpy arrays allowed, so opening a
checkpoint never runs code from the file.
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

CHECKPOINT_FILE = "checkpoint.pt"
CONFIG_FILE = "config.json"
LABELS_FILE = "labels.sqlite"
METRICS_FILE = "metrics.jsonl"
SUMMARY_FILE = "summary.json"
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
    """Write ``state`` (a dict of the layout above) atomically to ``path``."""
    if state.get("format") != FORMAT:
        raise ValueError(f"checkpoint state must carry format {FORMAT}")
    atomic_write_bytes(Path(path), lambda f: torch.save(dict(state), f))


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


def read_run_dir(run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Check that ``run_dir`` can be resumed, touching nothing: returns the run settings
    from ``config.json`` and the checkpoint. Any problem is a ValueError saying what to do."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"no run directory at {run_dir}; check the path, or start a new run "
                         "without --resume")
    cfg_path = run_dir / CONFIG_FILE
    if not cfg_path.is_file():
        raise ValueError(f"{run_dir} is not a prefdist run directory (no {CONFIG_FILE}); pass "
                         "the --run-dir of an earlier `prefdist train`")
    try:
        resolved = json.loads(cfg_path.read_text())
        run = resolved["run"]
        if not isinstance(run, dict):
            raise TypeError("'run' is not an object")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{cfg_path} is corrupt ({type(e).__name__}: {e}); restore it, or start "
                         "the run afresh with a new --run-dir") from None
    checkpoint = load_checkpoint(run_dir / CHECKPOINT_FILE)
    reward = checkpoint.get("reward")
    if reward is not None:
        _check_label_store(run_dir / LABELS_FILE, reward.get("label_seqs", []))
    return run, checkpoint


def _check_label_store(path: Path, seqs: list[int]) -> None:
    """The store must hold every label the checkpoint was trained on."""
    from prefdist.labels.store import LabelStore

    if not path.is_file():
        raise ValueError(f"{path} is missing: a resume needs the run's labels; restore the "
                         "file, or start the run afresh with a new --run-dir")
    try:
        with LabelStore(path) as store:
            have = {r.seq for r in store.comparisons()}
    except ValueError as e:
        raise ValueError(f"{e}; restore the run's label store, or start afresh with a new "
                         "--run-dir") from None
    missing = set(seqs) - have
    if missing:
        raise ValueError(
            f"{path} lacks {len(missing)} of the {len(seqs)} labels in the checkpoint (it is not "
            "this run's label store, or an older copy); restore the right file")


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
