"""The ``prefdist`` command as a user meets it: bad input gets one line on stderr that names
the problem and the fix, exit status 2, no traceback, and nothing created or changed on
disk; good input trains (here with three env workers in one process)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import prefdist_command

TIMEOUT = 120


def prefdist(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(prefdist_command(*args), cwd=cwd, capture_output=True, text=True,
                          timeout=TIMEOUT)


def snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    """Every file under ``root`` with its bytes and mtime (a change to either shows)."""
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def assert_refused(result: subprocess.CompletedProcess[str], *fragments: str) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("prefdist: "), line
    for fragment in fragments:
        assert fragment in line, (fragment, line)
    return line


@pytest.mark.parametrize(("args", "fragments"), [
    # An unknown preset: the message lists the presets (and the near miss Gymnasium knows).
    (["pendulm"], ["unknown task 'pendulm'", "not a preset (pendulum,", "Gymnasium env id"]),
    (["NoSuchEnv-v0"], ["unknown task 'NoSuchEnv-v0'", "Gymnasium cannot make it"]),
    (["CartPole-v1"], ["CartPole-v1 has action space Discrete(2)", "need Box"]),
    (["pendulum", "--set", "stepz=1"], ["unknown setting 'stepz'", "known: ablation, address,",
                                         "task.FIELD"]),
    (["pendulum", "--set", "steps=many"], ["setting 'steps' takes a int, got 'many'"]),
    (["pendulum", "--set", "steps"], ["override 'steps' is not key=value"]),
    (["pendulum", "--set", "workers=0"], ["workers must be at least 1, got 0"]),
    (["pendulum", "--set", "placement=cloud"], ["placement must be one of", "'cloud'"]),
    (["pendulum", "--set", "task.segment_stepz=5"], ["unknown task override 'segment_stepz'"]),
    (["pendulum", "--address", "127.0.0.1:1"],
     ["cannot reach a Ray cluster at '127.0.0.1:1'", "ray start --head --port=1",
      "leave out --address"]),
    (["pendulum", "--feedback", "human", "--listen", "nonsense"],
     ["listen address must be HOST:PORT, got 'nonsense'"]),
    (["pendulum", "--feedback", "human", "--tls-cert", "c.pem"],
     ["TLS needs both a certificate and a key"]),
    (["pendulum", "--feedback", "human", "--tokens", "missing.json"],
     ["token file missing.json does not exist"]),
    (["pendulum", "--feedback", "true-reward", "--listen", "127.0.0.1:0"],
     ["no labels or reward model to serve"]),
    (["half-cheetah", "--set", "ablation=no-ensemble", "--set", "members=5"],
     ["ablation=no-ensemble sets members=1, selection='random', which members=5 contradicts"]),
    (["pendulum", "--set", "labels_per_query=2"], ["overlapping labels", "--feedback human"]),
    (["ALE/MsPacman-v5"], ["no score mask is defined for MsPacman",
                           "--set task.score_mask=false"]),
    (["pendulum", "--feedback", "human", "--set", "clip_size=huge"],
     ["clip_size must be WIDTHxHEIGHT", "'huge'"]),
    (["pendulum", "--feedback", "human", "--set", "render_gpus=2"],
     ["render_gpus is a share of one GPU", "got 2.0"]),
    (["pendulum", "--address", "ray://127.0.0.1:1"],
     ["cannot reach a Ray cluster at 'ray://127.0.0.1:1'", "--ray-client-server-port=1"]),
])
def test_bad_input_is_one_line_and_touches_nothing(
        tmp_path: Path, args: list[str], fragments: list[str]) -> None:
    run_dir = tmp_path / "run"
    result = prefdist("train", *args, "--run-dir", str(run_dir), "--steps", "1000",
                      cwd=tmp_path)
    assert_refused(result, *fragments)
    assert not run_dir.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no runs/ or stray files either


@pytest.mark.parametrize("setting", ["learner_device", "reward_device"])
def test_a_gpu_this_machine_lacks_is_one_line_and_leaves_no_run_dir(
        tmp_path: Path, setting: str) -> None:
    import torch

    # No CUDA here: any CUDA is refused; with GPUs, one beyond their count is.
    value = "cuda:99" if torch.cuda.is_available() else "cuda"
    run_dir = tmp_path / "run"
    result = prefdist("train", "pendulum", "--run-dir", str(run_dir), "--steps", "1000",
                      "--set", f"{setting}={value}", cwd=tmp_path)
    line = assert_refused(result, f"prefdist: {setting}={value} ")
    if value == "cuda":
        assert "asks for CUDA but" in line and f"set {setting}=cpu" in line
    assert not run_dir.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_more_workers_than_the_cluster_has_cpus_is_refused(tmp_path: Path) -> None:
    # A private Ray with this machine's CPUs (2 here); 64 workers of 1 CPU cannot fit.
    run_dir = tmp_path / "run"
    result = prefdist("train", "pendulum", "--run-dir", str(run_dir), "--set", "placement=ray",
                      "--set", "workers=64", cwd=tmp_path)
    assert_refused(result, "64 env workers x 1 CPU need 64 CPUs but the Ray cluster has",
                   "--set workers=N")
    assert not run_dir.exists()


@pytest.mark.skipif(bool(shutil.which("nvidia-smi")), reason="Ray would find this machine's GPUs")
def test_cuda_on_a_ray_cluster_without_gpus_is_refused(tmp_path: Path) -> None:
    # A private Ray with this machine's resources: no GPU.
    run_dir = tmp_path / "run"
    result = prefdist("train", "pendulum", "--run-dir", str(run_dir), "--set", "placement=ray",
                      "--set", "learner_device=cuda", cwd=tmp_path)
    assert_refused(result, "learner_device=cuda needs 0.5 GPU on a node of the Ray cluster, "
                   "but it has 0: add a GPU node", "or set learner_device=cpu")
    assert not run_dir.exists()


def test_a_run_dir_that_holds_a_run_is_left_alone(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text('{"run": {}}')
    (run_dir / "metrics.jsonl").write_text('{"update": 1}\n')
    before = snapshot(tmp_path)
    result = prefdist("train", "pendulum", "--run-dir", str(run_dir), cwd=tmp_path)
    assert_refused(result, f"{run_dir} already holds a run", "pass another --run-dir",
                   f"--resume {run_dir}")
    assert snapshot(tmp_path) == before


def test_a_run_dir_that_is_a_file_is_refused(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.write_text("notes")
    before = snapshot(tmp_path)
    result = prefdist("train", "pendulum", "--run-dir", str(run_dir), cwd=tmp_path)
    assert_refused(result, "is a file, not a directory", "pass another --run-dir")
    assert snapshot(tmp_path) == before


@pytest.mark.slow
def test_train_with_three_local_workers(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    result = prefdist("train", "pendulum", "--steps", "3000", "--labels", "10", "--quiet",
                      "--run-dir", str(run_dir), "--set", "workers=3", "--set",
                      "pretrain_epochs=2", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["placement"] == "local" and summary["workers"] == 3
    assert summary["env_steps"] >= 3000 and summary["labels"] == 10
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    assert json.loads((run_dir / "config.json").read_text())["run"]["workers"] == 3


@pytest.mark.parametrize(("args", "fragments"), [
    ([], ["oracle needs --target HOST:PORT and --token TOKEN"]),
    (["--run-dir", "nope"], ["nope has no usable services.json", "--feedback human"]),
    (["--target", "127.0.0.1:1", "--token", "t" * 20, "--gone-after", "1"],
     ["no labeling service answered within 1 s"]),
])
def test_oracle_bad_input_is_one_line(tmp_path: Path, args: list[str],
                                      fragments: list[str]) -> None:
    assert_refused(prefdist("oracle", *args, cwd=tmp_path), *fragments)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_the_run_resumes(tmp_path: Path) -> None:
    import signal
    import time

    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "prefdist", "train", "pendulum", "--steps", "1000000",
         "--labels", "10", "--quiet", "--run-dir", str(run_dir), "--set", "pretrain_epochs=2",
         "--set", "checkpoint_every=1"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # As from a terminal, whatever started the tests: a shell's background job (`cmd &`
        # in a script, nohup) ignores SIGINT, and an ignored signal stays ignored in children.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + TIMEOUT
        while not (run_dir / "checkpoint.pt").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (out, err)
    assert "Traceback" not in err, err
    assert f"continue with prefdist train --resume {run_dir}" in err
    resumed = prefdist("train", "--resume", str(run_dir), "--steps", "3000", "--quiet",
                       cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout.strip().splitlines()[-1])["env_steps"] >= 3000
