"""A real multi-node Ray cluster on this machine: a head and worker nodes, each started with
its own `ray start` (separate raylets with their own resources), and `prefdist train
--address` joining it from outside as a user would.

* A run spreads its env workers over both nodes, keeps the learner, the reward model and the
  labeling services on the head, and an external oracle client labels through them.
* A worker node lost mid-run: the run goes on with the workers left, takes the lost one
  back when a new node brings capacity, and completes.
* A cluster without what a run asks for (CPUs, a GPU), or a labeling port already taken on
  the head, is refused with one line naming it, before anything is written.

Nodes are found and removed through their raylets' command lines (``--node_id``); nothing
here runs `ray stop`, which would end every Ray on the machine. Ray advertises this
machine's own address for its nodes whatever it is told (it maps 127.0.0.1 to it); the
run is given 127.0.0.1 only.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import metrics_rows, prefdist_command, wait_while_running

from prefdist.labels.store import LabelStore

pytest.importorskip("ray")
pytestmark = pytest.mark.slow

RAY = str(Path(sys.executable).with_name("ray"))
HEAD_RESOURCE = "prefdist_test_head"
# Dead nodes are noticed within ~2 s instead of Ray's default ~30 s.
FAST_HEALTH_CHECKS = {"RAY_health_check_period_ms": "500", "RAY_health_check_timeout_ms": "500",
                      "RAY_health_check_failure_threshold": "4"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def processes() -> dict[int, tuple[str, int]]:
    """pid -> (command line, parent pid) of every process, from /proc."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        found[int(entry)] = (cmdline, ppid)
    return found


def kill_trees(match: Any) -> int:
    """SIGKILL every process whose command line ``match`` accepts, with all descendants."""
    table = processes()
    doomed = {pid for pid, (cmd, _) in table.items() if match(cmd)}
    grew = True
    while grew:
        children = {pid for pid, (_, ppid) in table.items() if ppid in doomed} - doomed
        doomed |= children
        grew = bool(children)
    doomed.discard(os.getpid())
    for pid in doomed:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return len(doomed)


class RayCluster:
    """Nodes of one Ray cluster on this machine, each its own `ray start`."""

    def __init__(self, head_cpus: float) -> None:
        # Short: Ray's unix sockets live under it (path limit ~107 bytes).
        self.temp = tempfile.mkdtemp(prefix="pdray-", dir="/tmp")
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.env = {**os.environ, **FAST_HEALTH_CHECKS, "RAY_USAGE_STATS_ENABLED": "0"}
        self.nodes: dict[str, str] = {}  # name -> node id
        self.client_port = free_port()  # Ray Client's server, on the head
        self._start(["--head", f"--port={self.port}", f"--num-cpus={head_cpus:g}",
                     f"--ray-client-server-port={self.client_port}",
                     f"--dashboard-port={free_port()}", "--include-dashboard=false",
                     f"--metrics-export-port={free_port()}"], "head", HEAD_RESOURCE)

    def _start(self, args: list[str], name: str, resource: str) -> None:
        resources = json.dumps({resource: 1})
        result = subprocess.run(
            [RAY, "start", *args, f"--resources={resources}", f"--temp-dir={self.temp}",
             "--disable-usage-stats"],
            env=self.env, capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stdout + result.stderr
        self.nodes[name] = self._node_id(resource)

    def _node_id(self, resource: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for cmd, _ in processes().values():
                if "raylet/raylet" in cmd and f"{resource}," in cmd and self.temp in cmd:
                    return cmd.split("--node_id=", 1)[1].split()[0]
            time.sleep(0.2)
        raise AssertionError(f"no raylet with resource {resource} came up")

    def add_node(self, name: str, cpus: float) -> str:
        self._start([f"--address={self.address}", f"--num-cpus={cpus:g}"], name,
                    f"prefdist_test_{name}")
        return self.nodes[name]

    def kill_node(self, name: str) -> None:
        """The node dies at once: its raylet and everything under it, SIGKILLed."""
        node_id = self.nodes[name]
        assert kill_trees(lambda cmd: f"--node_id={node_id}" in cmd and "raylet/raylet" in cmd)

    def shutdown(self) -> None:
        kill_trees(lambda cmd: self.temp in cmd or f":{self.port} " in f"{cmd} "
                   or f"--gcs-address=127.0.0.1:{self.port}" in cmd)
        shutil.rmtree(self.temp, ignore_errors=True)


@pytest.fixture(scope="module")
def two_nodes() -> Iterator[RayCluster]:
    """A head with 1 CPU and a worker node with 2."""
    cluster = RayCluster(head_cpus=1)
    try:
        cluster.add_node("worker", cpus=2)
        yield cluster
    finally:
        cluster.shutdown()


def test_run_spreads_workers_over_nodes_and_serves_an_external_oracle_from_the_head(
        two_nodes: RayCluster, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train = subprocess.Popen(
        prefdist_command(
            "train", "pendulum", "--feedback", "human", "--address", two_nodes.address,
            "--listen", "127.0.0.1:0", "--steps", "8192", "--labels", "10",
            "--run-dir", str(run_dir), "--set", "workers=2", "--set", "worker_cpus=1",
            "--set", "render_workers=0", "--set", "pretrain_epochs=2", "--quiet"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    oracle = None
    try:
        wait_while_running((run_dir / "services.json").exists, train, "the services came up")
        services = json.loads((run_dir / "services.json").read_text())
        assert services["address"].startswith("127.0.0.1:")
        assert services["node"] == two_nodes.nodes["head"]  # served from the head node
        oracle = subprocess.Popen(prefdist_command("oracle", "--run-dir", str(run_dir),
                                                   "--gone-after", "3", "--quiet"),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        train_out, train_err = train.communicate(timeout=300)
        oracle_out, oracle_err = oracle.communicate(timeout=60)
    finally:
        for proc in (train, oracle):
            if proc is not None and proc.poll() is None:
                proc.kill()
    assert train.returncode == 0, train_err
    assert oracle.returncode == 0, oracle_err
    summary = json.loads(train_out.strip().splitlines()[-1])
    assert summary["placement"] == "ray" and summary["env_steps"] >= 8192
    # One env worker on each node (SPREAD); the learner, the reward model (label store,
    # services) and the driver on the head.
    assert sorted(summary["worker_nodes"]) == sorted(two_nodes.nodes.values())
    head = two_nodes.nodes["head"]
    assert summary["role_nodes"] == {"driver": head, "learner": head, "reward_model": head}
    labeled = json.loads(oracle_out.strip().splitlines()[-1])
    # Every label came over gRPC from the oracle client and was stored (the last may land
    # after the run's last metrics row).
    assert labeled["labels"] >= summary["labels"] >= 5
    with LabelStore(run_dir / "labels.sqlite") as store:
        assert store.comparison_count() == labeled["labels"]
        assert {r.source for r in store.comparisons()} == {"oracle"}


def test_a_run_through_ray_client_places_its_roles_on_the_cluster(two_nodes: RayCluster,
                                                                  tmp_path: Path) -> None:
    result = subprocess.run(
        prefdist_command(
            "train", "pendulum", "--address", f"ray://127.0.0.1:{two_nodes.client_port}",
            "--steps", "4096", "--labels", "10", "--run-dir", str(tmp_path / "run"),
            "--set", "workers=2", "--set", "worker_cpus=1", "--set", "pretrain_epochs=2",
            "--quiet"),
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["env_steps"] >= 4096 and summary["labels"] == 10
    assert sorted(summary["worker_nodes"]) == sorted(two_nodes.nodes.values())
    # Through Ray Client the driver's script runs on the head, and so do the roles pinned
    # to its node.
    head = two_nodes.nodes["head"]
    assert summary["role_nodes"] == {"driver": head, "learner": head, "reward_model": head}


@pytest.mark.parametrize(("settings", "message"), [
    (["--set", "workers=4", "--set", "worker_cpus=1"],
     "4 env workers x 1 CPU need 4 CPUs but the Ray cluster has 3"),
    (["--set", "worker_cpus=4"],
     "an env worker asks for 4 CPU but the largest node of the Ray cluster has 2"),
    (["--feedback", "human", "--set", "render_gpus=0.5"],
     "2 render workers x 0.5 GPU need 1 GPUs but the Ray cluster has 0"),
])
def test_a_cluster_without_the_resources_asked_for_is_refused_naming_them(
        two_nodes: RayCluster, tmp_path: Path, settings: list[str], message: str) -> None:
    run_dir = tmp_path / "run"
    result = subprocess.run(
        prefdist_command("train", "pendulum", "--address", two_nodes.address, "--steps", "2048",
            "--run-dir", str(run_dir), *settings),
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert not run_dir.exists()  # refused before anything was written


def test_a_labeling_port_taken_on_the_head_is_refused(two_nodes: RayCluster,
                                                       tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run_dir = tmp_path / "run"
        result = subprocess.run(
            prefdist_command("train", "pendulum", "--feedback", "human",
                             "--address", two_nodes.address, "--listen", f"127.0.0.1:{port}",
                             "--run-dir", str(run_dir)),
            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert f"cannot serve on 127.0.0.1:{port}: Address already in use" in result.stderr
    assert "--listen HOST:PORT" in result.stderr and "Traceback" not in result.stderr
    assert not run_dir.exists()


def test_losing_a_worker_node_mid_run_the_run_goes_on_and_takes_new_capacity(
        tmp_path: Path) -> None:
    cluster = RayCluster(head_cpus=1)
    run_dir = tmp_path / "run"
    train = None
    try:
        cluster.add_node("doomed", cpus=1)
        steps = 61440
        train = subprocess.Popen(
            prefdist_command(
                "train", "pendulum", "--address", cluster.address, "--steps", str(steps),
                "--labels", "10", "--run-dir", str(run_dir), "--set", "workers=2",
                "--set", "worker_cpus=1", "--set", "pretrain_epochs=2", "--quiet"),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_while_running(lambda: len(metrics_rows(run_dir, missing_ok=True)) >= 2, train,
                           "two updates")
        cluster.kill_node("doomed")
        # The head's one CPU holds the other worker, so the lost one has nowhere to go: the
        # run goes on with one.
        wait_while_running(lambda: sum(r["workers_live"] == 1
                                       for r in metrics_rows(run_dir, missing_ok=True)) >= 3,
                           train, "three one-worker updates")
        cluster.add_node("fresh", cpus=1)  # capacity returns
        wait_while_running(
            lambda: metrics_rows(run_dir, missing_ok=True)[-1]["workers_live"] == 2, train,
            "the lost worker rejoined on the new node")
        out, err = train.communicate(timeout=300)
    finally:
        if train is not None and train.poll() is None:
            train.kill()
        cluster.shutdown()
    assert train.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["env_steps"] >= steps and summary["worker_restarts"] >= 1
    assert sorted(summary["worker_nodes"]) == sorted(cluster.nodes.values())
    metrics = metrics_rows(run_dir, missing_ok=True)
    assert [r["update"] for r in metrics] == list(range(1, len(metrics) + 1))
    live = [r["workers_live"] for r in metrics]
    first_loss = live.index(1)
    assert live[:first_loss] == [2] * first_loss and live[-1] == 2
