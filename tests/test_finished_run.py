"""A finished run keeps serving its status, clips and labels (read-only) for
``finished_serve_seconds``, or until SIGTERM, so that a dashboard sees the end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import grpc
import pytest
from helpers import prefdist_command, wait_while_running

from prefdist.services.auth import metadata
from prefdist.v1 import labeling_pb2, labeling_pb2_grpc, trainer_pb2, trainer_pb2_grpc


@pytest.mark.slow
def test_a_finished_run_serves_status_until_sigterm_and_leases_nothing(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        prefdist_command("train", "pendulum", "--steps", "2048", "--labels", "10",
                         "--listen", "127.0.0.1:0", "--run-dir", str(run_dir), "--quiet",
                         "--set", "pretrain_epochs=2", "--set", "fit_rounds_per_update=1",
                         "--set", "finished_serve_seconds=-1"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_while_running(lambda: (run_dir / "summary.json").exists(), proc,
                           "the run finished", timeout=180)
        services = json.loads((run_dir / "services.json").read_text())
        tokens = json.loads((run_dir / "tokens.json").read_text())["tokens"]
        admin = metadata(next(t["token"] for t in tokens if t["role"] == "admin"))
        oracle = metadata(next(t["token"] for t in tokens if t["role"] == "oracle"))
        with grpc.insecure_channel(services["address"]) as channel:
            trainer = trainer_pb2_grpc.TrainerServiceStub(channel)
            labeling = labeling_pb2_grpc.LabelingServiceStub(channel)
            status = trainer.GetRunStatus(trainer_pb2.GetRunStatusRequest(), metadata=admin,
                                          timeout=10)
            assert status.phase == trainer_pb2.RUN_PHASE_FINISHED
            assert status.env_steps == 2048 and status.labels == 10
            # Read-only: nothing more is leased, and the stored labels are there to read.
            lease = labeling.LeaseQuery(labeling_pb2.LeaseQueryRequest(), metadata=oracle,
                                        timeout=10)
            assert not lease.HasField("query")
            labels = labeling.ListLabels(labeling_pb2.ListLabelsRequest(page_size=100),
                                         metadata=admin, timeout=10)
            assert len(labels.labels) == 10
        assert proc.poll() is None  # still serving, long after the summary was written
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "finished; serving status, clips and labels on" in out
        assert json.loads(out.strip().splitlines()[-1])["env_steps"] == 2048
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
