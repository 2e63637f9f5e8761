"""Joining a serving run from its run directory, and starting one from Python.

::

    with serve_run("pendulum", Path("runs/p"), "--steps", "100000", "--labels", "200") as run:
        env = PreferenceEnv(gym.make("Pendulum-v1"), target=run.address, token=run.token)

A serving run (``prefdist serve``, or ``prefdist train`` while it serves) writes
``RUN_DIR/services.json`` (its address) once it serves and keeps ``RUN_DIR/tokens.json``
(its bearer tokens, one per labeler id, each with a role) beside it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

# The run directory's files (prefdist.runtime.run_dir's layout, on the same import floor as
# this package, so not imported from there; tests/test_integrations.py checks they agree).
SERVICES_FILE = "services.json"
TOKENS_FILE = "tokens.json"


@dataclass(frozen=True)
class ServedRun:
    """A run that serves: its address (``host:port``), a token of the role asked for, and
    the ``prefdist serve`` process where :func:`serve_run` started it."""

    address: str
    token: str
    run_dir: Path
    process: subprocess.Popen[bytes] | None = None


def join_run(run_dir: Path, role: str = "oracle", timeout: float = 120.0,
             process: subprocess.Popen[bytes] | None = None) -> ServedRun:
    """The run serving from ``run_dir``, with a token of ``role`` (``oracle``, ``agent``,
    ``labeler`` or ``admin``) from its tokens.json. Waits up to ``timeout`` s for the run to
    start serving (RuntimeError past it, or at once if ``process`` exits meanwhile)."""
    run_dir = Path(run_dir)
    services = run_dir / SERVICES_FILE
    deadline = time.monotonic() + timeout
    while not services.exists():
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"prefdist serve exited with status {process.returncode} "
                               f"before serving from {run_dir}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"no run serves from {run_dir}: no {SERVICES_FILE} after "
                               f"{timeout:.0f} s")
        time.sleep(0.1)
    address = _read_json(services)["address"]
    tokens = _read_json(run_dir / TOKENS_FILE).get("tokens", [])
    token = next((t["token"] for t in tokens if t.get("role") == role), None)
    if token is None:
        roles = sorted({str(t.get("role")) for t in tokens})
        raise RuntimeError(f"{run_dir / TOKENS_FILE} has no {role!r} token (it has {roles}); "
                           "a run labeled by its synthetic oracle has an 'oracle' one")
    return ServedRun(address, token, run_dir, process)


def _read_json(path: Path, attempts: int = 20) -> dict:
    """``path``'s JSON; retried briefly, since the run writes its files as it starts."""
    for attempt in range(attempts):
        try:
            return json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.1)
    raise AssertionError("unreachable")


@contextlib.contextmanager
def serve_run(target: str, run_dir: Path, *serve_args: str, role: str = "oracle",
              timeout: float = 180.0, log: Path | None = None,
              env: dict[str, str] | None = None) -> Iterator[ServedRun]:
    """``prefdist serve TARGET --run-dir RUN_DIR --listen 127.0.0.1:0 --quiet SERVE_ARGS`` in
    a subprocess for the ``with`` block, yielding it once it serves (see :func:`join_run`).
    Its output goes to ``log`` (default: RUN_DIR's name + ``.log`` beside it). At the end of
    the block a run still going gets SIGTERM (it checkpoints and exits; SIGKILL after 60 s);
    wait on ``.process`` inside the block to let it finish at its ``--steps``."""
    run_dir = Path(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    (run_dir / SERVICES_FILE).unlink(missing_ok=True)  # a killed run's, from before
    log = log or run_dir.with_name(run_dir.name + ".log")
    command = [sys.executable, "-m", "prefdist", "serve", target, "--run-dir", str(run_dir),
               "--listen", "127.0.0.1:0", "--quiet", *serve_args]
    with open(log, "wb") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT,
                                   env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})
    try:
        try:
            served = join_run(run_dir, role, timeout, process)
        except RuntimeError as e:
            tail = log.read_text(errors="replace")[-4000:]
            raise RuntimeError(f"{e}; its output ({log}):\n{tail}") from None
        yield served
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def labels_in(run_dir: Path) -> int:
    """How many comparisons the run's label store holds."""
    from prefdist.labels.store import LabelStore

    with LabelStore(Path(run_dir) / "labels.sqlite") as store:
        return len(store.comparisons())
