"""A run directory: every file a run writes, by name, and the checks on them.

::

    config.json     the run's settings as resolved (``run``), its task and learner, resumes
    metrics.jsonl   one row per policy update (prefdist.runtime.metrics)
    tensorboard/    the same rows as TensorBoard scalars
    checkpoint.pt   everything a resume needs (prefdist.runtime.checkpoint)
    labels.sqlite   the label store: every acknowledged label and the segments it compares
    experience.sqlite  ExperienceService's ledger: every accepted chunk id and its env steps
    summary.json    the final figures, once the run has finished
    tokens.json     bearer tokens a serving run generated (kept across resumes)
    services.json   where a serving run listens, and where its tokens are
    clips/          rendered clips of a human-feedback run

Nothing else in prefdist spells these names.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefdist.runtime.checkpoint import (
    atomic_write_bytes,
    load_checkpoint,
    remove_stale_temp,
    save_checkpoint,
    truncate_metrics,
)
from prefdist.runtime.config import upgrade_settings

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"
CHECKPOINT_FILE = "checkpoint.pt"
LABELS_FILE = "labels.sqlite"
EXPERIENCE_FILE = "experience.sqlite"
SUMMARY_FILE = "summary.json"
TOKENS_FILE = "tokens.json"
SERVICES_FILE = "services.json"
CLIPS_DIR = "clips"


def _write_json(path: Path, value: Any) -> None:
    text = json.dumps(value, indent=2, default=str).encode()
    atomic_write_bytes(path, lambda f: f.write(text))


@dataclass(frozen=True)
class RunDir:
    """The directory of one run (see the module docstring)."""

    path: Path

    def __init__(self, path: Path | str) -> None:
        object.__setattr__(self, "path", Path(path))

    def __str__(self) -> str:
        return str(self.path)

    config = property(lambda self: self.path / CONFIG_FILE)
    metrics = property(lambda self: self.path / METRICS_FILE)
    tensorboard = property(lambda self: self.path / TENSORBOARD_DIR)
    checkpoint = property(lambda self: self.path / CHECKPOINT_FILE)
    labels = property(lambda self: self.path / LABELS_FILE)
    experience = property(lambda self: self.path / EXPERIENCE_FILE)
    summary = property(lambda self: self.path / SUMMARY_FILE)
    tokens = property(lambda self: self.path / TOKENS_FILE)
    services = property(lambda self: self.path / SERVICES_FILE)
    clips = property(lambda self: self.path / CLIPS_DIR)

    # -- a new run ---------------------------------------------------------------------------
    def check_new(self) -> None:
        """A new run may start here: FileExistsError saying why not."""
        if self.config.exists():
            raise FileExistsError(f"{self.path} already holds a run; pass another --run-dir, "
                                  f"or --resume {self.path} to continue it")
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path} is a file, not a directory; pass another "
                                  "--run-dir")

    def create(self, resolved: dict[str, Any]) -> None:
        """Make the directory and write ``config.json`` (``resolved``: run, task, rl)."""
        self.check_new()
        self.path.mkdir(parents=True, exist_ok=True)
        self.config.write_text(json.dumps(resolved, indent=2, default=str))

    # -- reading -----------------------------------------------------------------------------
    def read_config(self) -> dict[str, Any]:
        """``config.json``; FileNotFoundError / ValueError naming what is wrong."""
        if not self.path.is_dir():
            raise FileNotFoundError(f"run directory {self.path} does not exist")
        if not self.config.is_file():
            raise FileNotFoundError(f"{self.path} has no {CONFIG_FILE}; is it a prefdist run "
                                    "directory?")
        try:
            resolved = json.loads(self.config.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{self.config} is not valid JSON ({e})") from None
        if not isinstance(resolved, dict):
            raise ValueError(f"{self.config} is not a JSON object")
        return resolved

    def read_resumable(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """Check that the run can be resumed, touching nothing: returns the run settings
        from ``config.json`` and the checkpoint. Any problem is a ValueError saying what to
        do."""
        if not self.path.is_dir():
            raise ValueError(f"no run directory at {self.path}; check the path, or start a new "
                             "run without --resume")
        if not self.config.is_file():
            raise ValueError(f"{self.path} is not a prefdist run directory (no {CONFIG_FILE}); "
                             "pass the --run-dir of an earlier `prefdist train`")
        try:
            run = json.loads(self.config.read_text())["run"]
            if not isinstance(run, dict):
                raise TypeError("'run' is not an object")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{self.config} is corrupt ({type(e).__name__}: {e}); restore it, "
                             "or start the run afresh with a new --run-dir") from None
        state = load_checkpoint(self.checkpoint)
        reward = state.get("reward")
        if reward is not None:
            self._check_label_store(reward.get("label_seqs", []))
        return run, state

    def _check_label_store(self, seqs: list[int]) -> None:
        """The store must hold every label the checkpoint was trained on."""
        from prefdist.labels.store import LabelStore

        if not self.labels.is_file():
            raise ValueError(f"{self.labels} is missing: a resume needs the run's labels; "
                             "restore the file, or start the run afresh with a new --run-dir")
        try:
            # Not migrated here: a check leaves the directory as it was (the run migrates).
            with LabelStore(self.labels, migrate=False) as store:
                have = {r.seq for r in store.comparisons()}
        except ValueError as e:
            raise ValueError(f"{e}; restore the run's label store, or start afresh with a new "
                             "--run-dir") from None
        missing = set(seqs) - have
        if missing:
            raise ValueError(
                f"{self.labels} lacks {len(missing)} of the {len(seqs)} labels in the "
                "checkpoint (it is not this run's label store, or an older copy); restore the "
                "right file")

    # -- a resume ----------------------------------------------------------------------------
    def prepare_resume(self, state: dict[str, Any], settings: dict[str, Any]) -> None:
        """Make the directory continue from the checkpoint ``state`` with ``settings`` (the
        resumed run's). Metrics rows past the checkpoint describe updates that will be redone,
        so they are dropped: the curve goes on without duplicates. ``config.json`` records
        the resume and what it changed."""
        truncate_metrics(self.metrics, int(state["update"]))
        remove_stale_temp(self.checkpoint)
        self.summary.unlink(missing_ok=True)  # the run is not finished
        self.clear_services()  # a killed run's address: clients wait for the new one
        resolved = json.loads(self.config.read_text())
        before = upgrade_settings(resolved["run"])
        resolved["run"] = settings
        resolved.setdefault("resumes", []).append({
            "update": int(state["update"]), "env_steps": int(state["env_steps"]),
            "time": round(time.time(), 1),
            "changes": {k: v for k, v in settings.items() if before.get(k) != v},
        })
        _write_json(self.config, resolved)

    # -- writing -----------------------------------------------------------------------------
    def save_checkpoint(self, state: dict[str, Any]) -> None:
        save_checkpoint(self.checkpoint, state)

    def write_summary(self, summary: dict[str, Any]) -> None:
        self.summary.write_text(json.dumps(summary, indent=2))

    def write_services(self, services: dict[str, Any]) -> None:
        """``services.json``: where the run serves, written once its services listen and
        removed when they close, so that it exists only while someone answers there."""
        _write_json(self.services, services)

    def clear_services(self) -> None:
        self.services.unlink(missing_ok=True)
