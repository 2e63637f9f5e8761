"""SIGTERM and SIGINT stop every long-running command within seconds, as a clean stop would:
``prefdist train`` finishes the update in hand, writes a checkpoint, closes its services and
stores and exits 128 + the signal (resumable); ``prefdist oracle`` answers the pair in hand
and exits 0, as does the web labeler; a second signal stops at once. (The standalone
server's SIGTERM: tests/test_label_durability.py; a Ray-placed run's stop:
tests/test_ray_placement.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import metrics_rows, prefdist_command, wait_while_running

from prefdist.labels.store import LabelStore
from prefdist.runtime.checkpoint import load_checkpoint
from prefdist.runtime.run import Run
from prefdist.runtime.signals import GracefulStop, exit_status

ROOT = Path(__file__).resolve().parents[1]
STOP_SECONDS = 10.0  # what the issue allows; a stop here takes about one update


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> tuple[int, str, str, float]:
    """Send ``sig`` to a process this test started (by its PID); its exit status, output and
    how long it took to exit."""
    sent = time.monotonic()
    os.kill(proc.pid, sig)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, out, err, time.monotonic() - sent


def test_the_first_signal_asks_and_the_second_interrupts() -> None:
    asked: list[int] = []
    with GracefulStop(asked.append) as graceful:
        os.kill(os.getpid(), signal.SIGTERM)
        assert graceful.requested and asked == [signal.SIGTERM]
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)  # the handler runs between bytecodes; never reached
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # put back on leaving
    assert exit_status(signal.SIGTERM) == 143 and exit_status(signal.SIGINT) == 130


def test_handlers_a_library_replaced_are_put_back() -> None:
    with GracefulStop() as graceful:
        signal.signal(signal.SIGTERM, lambda signum, frame: None)  # as ray.init does
        graceful.reassert()
        os.kill(os.getpid(), signal.SIGTERM)
        assert graceful.requested


def test_a_stop_outside_the_main_thread_is_only_a_request() -> None:
    graceful = GracefulStop()
    thread = threading.Thread(target=graceful.__enter__)
    thread.start()
    thread.join()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # nothing installed
    graceful.request(signal.SIGINT)
    assert graceful.requested and graceful.signum == signal.SIGINT


@pytest.mark.slow
def test_sigterm_stops_a_human_run_and_its_oracle_within_seconds_resumably(
        tmp_path: Path) -> None:
    """While the run waits for its initial labels, then (resumed) while RL runs with an
    external oracle labeling over gRPC: each SIGTERM ends its process within seconds."""
    run_dir = tmp_path / "run"
    train_args = ("--quiet", "--set", "clip_size=64x48", "--set", "clip_fps=10",
                  "--set", "render_workers=0")
    train = subprocess.Popen(
        prefdist_command("train", "pendulum", "--feedback", "human", "--listen",
                         "127.0.0.1:0", "--run-dir", str(run_dir), "--steps", "400000",
                         "--labels", "20", "--set", "pretrain_epochs=2", *train_args),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    wait_while_running((run_dir / "services.json").exists, train, "the services came up")
    status, _, err, seconds = stop(train)
    assert status == 143 and seconds < STOP_SECONDS, (status, seconds, err)
    assert "Traceback" not in err, err
    assert "stopped on SIGTERM at pretraining" in err
    assert f"continue with prefdist train --resume {run_dir}" in err
    assert not (run_dir / "services.json").exists()  # the services were closed

    train = subprocess.Popen(
        prefdist_command("train", "--resume", str(run_dir), *train_args),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    oracle = web = None
    try:
        wait_while_running((run_dir / "services.json").exists, train, "the services came up")
        oracle = subprocess.Popen(prefdist_command("oracle", "--run-dir", str(run_dir),
                                                   "--gone-after", "5", "--quiet"),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        address = json.loads((run_dir / "services.json").read_text())["address"]
        web = subprocess.Popen(
            [sys.executable, str(ROOT / "tools" / "labeler" / "serve.py"), "--target", address,
             "--listen", "127.0.0.1:0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert web.stdout is not None and "web labeler on" in web.stdout.readline()
        status, _, err, seconds = stop(web)
        assert status == 0 and seconds < STOP_SECONDS, (status, seconds, err)
        wait_while_running(lambda: len(metrics_rows(run_dir, missing_ok=True)) >= 3, train,
                           "RL ran three updates", timeout=120)
        status, out, err, seconds = stop(oracle)
        assert status == 0 and seconds < STOP_SECONDS, (status, seconds, err)
        labeled = json.loads(out.strip().splitlines()[-1])["labels"]
        assert labeled >= 5  # the initial labels (a quarter of 20) at least
        status, _, err, seconds = stop(train)
    finally:
        for proc in (train, oracle, web):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    assert status == 143 and seconds < STOP_SECONDS, (status, seconds, err)
    assert "Traceback" not in err, err
    assert "stopped on SIGTERM at" in err and "steps" in err
    # The checkpoint was written at the stop: it holds the last update the run logged.
    rows = metrics_rows(run_dir)
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["env_steps"] == rows[-1]["env_steps"] and not state.get("pretraining")
    with LabelStore(run_dir / "labels.sqlite") as store:
        assert store.comparison_count() == labeled  # every answer the oracle had stored
    Run.resume(run_dir)  # and the run can go on from it
