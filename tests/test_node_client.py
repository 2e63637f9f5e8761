"""A third-party client in another language: ``tests/node/label_cycle.mjs`` (Node,
@grpc/grpc-js and @grpc/proto-loader, given only the files in ``proto/`` and the standard
reflection proto) labels a real ``prefdist train --feedback human`` run of the pendulum
preset: discovery by server reflection v1, LeaseQuery, GetClip twice (checked by size and
SHA-256), SubmitLabel (and its idempotent retry), GetRunStatus.

Skips when ``node`` or the Node packages are missing (``npm ci`` at the repository root
installs them from package-lock.json; ``.ci/run`` does).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from helpers import prefdist_command, wait_while_running

from prefdist.labels.store import LabelStore

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tests" / "node" / "label_cycle.mjs"
NODE = shutil.which("node")
PACKAGES = ("@grpc/grpc-js", "@grpc/proto-loader", "@grpc/reflection")
LABELS = 12  # the run's label budget; initial_fraction 0.25 makes 3 initial labels
INITIAL = 3
CYCLES = INITIAL  # one Node run per initial query: the run then leaves pretraining


def _missing() -> str | None:
    if NODE is None:
        return "node is not installed (tests/node/label_cycle.mjs needs Node 18 or later)"
    absent = [p for p in PACKAGES if not (ROOT / "node_modules" / p / "package.json").exists()]
    if absent:
        return f"node_modules lacks {', '.join(absent)}: run `npm ci` at the repository root"
    return None


def label_cycle(address: str, token: str) -> dict[str, Any]:
    """One run of the Node client; its JSON line, asserted to report success."""
    assert NODE is not None
    proc = subprocess.run([NODE, str(SCRIPT), "--target", address, "--token", token,
                           "--wait", "5", "--timeout", "30"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    lines = proc.stdout.strip().splitlines()
    assert lines, f"no output from label_cycle.mjs ({proc.returncode}):\n{proc.stderr}"
    result = json.loads(lines[-1])
    assert proc.returncode == 0 and result["ok"], (
        f"label_cycle.mjs failed at {result.get('failed_step')}: {result.get('error')}\n"
        f"{lines[-1]}\n{proc.stderr}")
    return result


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the process this test started (by its PID), SIGKILL if it lingers."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)


def test_a_node_client_labels_a_human_feedback_run(tmp_path: Path) -> None:
    missing = _missing()
    if missing:
        pytest.skip(missing)
    token = secrets.token_hex(16)
    tokens = tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"tokens": [
        {"token": token, "labeler": "noa", "role": "labeler"},
        {"token": secrets.token_hex(16), "labeler": "ops", "role": "admin"}]}))
    run_dir = tmp_path / "run"
    # Pendulum's clips are drawn by pygame; without SDL_NO_SIGNAL_HANDLERS its SDL catches
    # the run's SIGTERM (and only posts a quit event nobody reads), so the run would not stop.
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_NO_SIGNAL_HANDLERS": "1"}
    started = time.monotonic()
    train = subprocess.Popen(
        prefdist_command("train", "pendulum", "--feedback", "human", "--listen", "127.0.0.1:0",
                         "--tokens", str(tokens), "--run-dir", str(run_dir),
                         "--steps", "50000", "--labels", str(LABELS),
                         "--set", "pretrain_epochs=5", "--set", "clip_size=160x120",
                         "--set", "clip_fps=10", "--quiet"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        wait_while_running((run_dir / "services.json").exists, train, "the services came up",
                           timeout=60)
        address = json.loads((run_dir / "services.json").read_text())["address"]
        assert address.startswith("127.0.0.1:")
        results = [label_cycle(address, token) for _ in range(CYCLES)]
    finally:
        stop(train)
    elapsed = time.monotonic() - started

    for r in results:
        # Discovery by the standard reflection v1 service (not only v1alpha).
        assert r["reflection"]["version"] == "v1", r["reflection"]
        assert {"prefdist.v1.LabelingService", "prefdist.v1.TrainerService"} <= set(
            r["reflection"]["services"])
        assert r["identity"] == {"labeler_id": "noa", "role": "ROLE_LABELER"}
        assert r["lease"]["task"] == "pendulum" and r["lease"]["lease_expire_time"]
        assert r["clips_verified"] and [c["side"] for c in r["clips"]] == ["left", "right"]
        for clip in r["clips"]:
            assert clip["size_ok"] and clip["sha256_ok"] and clip["webm"], clip
            assert clip["bytes"] > 0 and (clip["width"], clip["height"]) == (120, 120), clip
        assert r["label_stored"] and r["label"]["labeler_id"] == "noa"
        assert r["resubmit"] == {"duplicate": True, "seq": r["label"]["seq"]}
        assert r["status"]["initial_labels"] == INITIAL, r["status"]
    assert len({r["lease"]["query_id"] for r in results}) == CYCLES
    first, last = results[0]["status_before"], results[-1]["status"]
    assert last["labels_answered"] > first["labels_answered"], (first, last)

    with LabelStore(run_dir / "labels.sqlite") as store:
        records = store.comparisons()
    assert {r["label"]["request_id"] for r in results} <= {c.request_id for c in records}
    assert {(c.labeler, c.source) for c in records} == {("noa", "human")}
    assert elapsed < 90, f"took {elapsed:.0f} s"
