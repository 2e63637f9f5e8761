"""Placements: env workers as Ray actors in processes of their own, a killed worker that is
restarted and rejoins with current weights, the errors for a cluster too small or not there,
and several workers in one process.

The Ray tests share one small local Ray (2 CPUs) that the module starts and shuts down;
runs join it, so each leaves its own actors ended but the session up."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import metrics_rows

from prefdist.core.calls import gather
from prefdist.envs.tasks import resolve_task
from prefdist.labels.store import LabelStore
from prefdist.rl.registry import default_preset
from prefdist.runtime.placement import (
    ClusterUnreachable,
    Kind,
    NotEnoughCapacity,
    RayPlacement,
    WorkerLost,
    check_reachable,
    split_address,
    start_local_ray,
)
from prefdist.runtime.roles import EnvWorker
from prefdist.runtime.run import Run, RunConfig, RunInterrupted, RunStopped

ray = pytest.importorskip("ray")

RAY_CPUS = 2


def tiny(steps: int, **changes: Any) -> RunConfig:
    """A pendulum run small enough for a test: few labels, two pretraining epochs."""
    settings: dict[str, Any] = {"task": "pendulum", "steps": steps, "labels": 10,
                                "pretrain_epochs": 2, "placement": "ray", "workers": 2,
                                "worker_cpus": 0.5}
    settings.update(changes)
    return RunConfig(**settings)


@pytest.fixture(scope="module")
def ray_session() -> Iterator[Any]:
    if ray.is_initialized():
        ray.shutdown()
    start_local_ray(num_cpus=RAY_CPUS)
    try:
        yield ray
    finally:
        ray.shutdown()


def wait_for_free_cpus(cpus: float, timeout: float = 10.0) -> float:
    deadline = time.monotonic() + timeout
    free = 0.0
    while time.monotonic() < deadline:
        free = ray.available_resources().get("CPU", 0.0)
        if free >= cpus:
            break
        time.sleep(0.2)
    return free


# -- addresses, no Ray needed ------------------------------------------------------------------
@pytest.mark.parametrize(("address", "target"), [
    ("127.0.0.1:6379", ("127.0.0.1", 6379)),
    ("head.example:7000", ("head.example", 7000)),
    ("[::1]:6379", ("::1", 6379)),
    ("ray://10.0.0.5", ("10.0.0.5", 10001)),
    ("ray://10.0.0.5:10002", ("10.0.0.5", 10002)),
    ("auto", None),
])
def test_addresses_name_the_port_to_probe(address: str, target: tuple[str, int] | None) -> None:
    assert split_address(address) == target


def test_unreachable_address_fails_fast_and_touches_nothing(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # As if in a fresh process: with a Ray session already up a placement joins that one.
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    run_dir = tmp_path / "run"
    started = time.monotonic()
    with pytest.raises(ConnectionError, match=r"cannot reach a Ray cluster at '127\.0\.0\.1:1'.*"
                       r"ray start --head --port=1") as info:
        Run(tiny(1000, address="127.0.0.1:1"), run_dir).run()
    assert isinstance(info.value, ClusterUnreachable)
    assert time.monotonic() - started < 10  # ray.init itself would retry for minutes
    assert "\n" not in str(info.value)
    assert not run_dir.exists()
    with pytest.raises(ClusterUnreachable, match="no valid port"):
        check_reachable("127.0.0.1:http")


# -- on Ray ----------------------------------------------------------------------------------
def test_not_enough_cpus_is_refused_before_anything_is_written(
        ray_session: Any, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    with pytest.raises(ValueError, match=r"5 env workers x 1 CPU need 5 CPUs but the Ray "
                       r"cluster has 2: use fewer workers") as info:
        Run(tiny(1000, workers=5, worker_cpus=1.0), run_dir).run()
    assert isinstance(info.value, NotEnoughCapacity)
    assert not run_dir.exists()
    assert ray.is_initialized()  # a session the caller started is left up
    assert wait_for_free_cpus(RAY_CPUS) == RAY_CPUS


@pytest.mark.slow
def test_ray_run_spreads_workers_over_processes(ray_session: Any, tmp_path: Path,
                                                capfd: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    run = Run(tiny(4096), run_dir)
    summary = run.run()
    # Restartable workers get their constructor arguments inlined, not as object-store
    # references, so Ray logs no error-level "constructor arguments in the object store"
    # line at start (once per process: this holds while no earlier test of the session
    # made Ray log it).
    assert "constructor arguments in the object store" not in capfd.readouterr().err
    assert summary["placement"] == "ray" and summary["workers"] == 2
    assert summary["env_steps"] >= 4096 and summary["worker_restarts"] == 0
    # One node: the Ray node this process is on (node ids, so two nodes of one host differ).
    assert summary["worker_nodes"] == [ray.get_runtime_context().get_node_id()]
    identities = run.worker_identities
    assert {w["host"] for w in identities} == {os.uname().nodename}
    assert sorted(w["worker"] for w in identities) == [0, 1]
    pids = {w["pid"] for w in identities}
    assert len(pids) == 2 and os.getpid() not in pids
    steps = [row["env_steps"] for row in metrics_rows(run_dir, missing_ok=True)]
    assert steps == sorted(steps) and steps[-1] == summary["env_steps"]
    # The run ended its actors (they held 0.5 CPU each) but not the caller's session.
    assert ray.is_initialized()
    assert wait_for_free_cpus(RAY_CPUS) == RAY_CPUS


@pytest.mark.slow
def test_a_stop_asked_for_mid_run_checkpoints_and_ends_the_actors(ray_session: Any,
                                                                   tmp_path: Path) -> None:
    """What the first SIGTERM or SIGINT does to a Ray-placed run (the CLI's handlers call
    request_stop): the update in hand finishes, a checkpoint holds it, the actors end."""
    from prefdist.runtime.checkpoint import load_checkpoint

    run_dir = tmp_path / "run"
    run = Run(tiny(1_000_000), run_dir,
              progress=lambda row: run.request_stop() if row["update"] >= 2 else None)
    with pytest.raises(RunInterrupted, match="continue with prefdist train --resume") as e:
        run.run()
    assert e.value.status == 143
    rows = metrics_rows(run_dir)
    assert len(rows) == 2
    assert load_checkpoint(run_dir / "checkpoint.pt")["env_steps"] == rows[-1]["env_steps"]
    assert ray.is_initialized() and wait_for_free_cpus(RAY_CPUS) == RAY_CPUS
    Run.resume(run_dir)


@pytest.mark.slow
def test_killed_worker_is_left_out_until_restarted_then_rejoins_with_current_weights(
        ray_session: Any, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    config = tiny(24576)
    run = Run(config, run_dir)
    killed: dict[str, Any] = {}

    def kill_one_worker_mid_run() -> None:
        deadline = time.monotonic() + 60
        # A few updates in, with weights well past version 0.
        while len(metrics_rows(run_dir, missing_ok=True)) < 2:
            if time.monotonic() > deadline:
                return
            time.sleep(0.05)
        killed["pid"] = run.worker_identities[1]["pid"]
        killed["rows"] = len(metrics_rows(run_dir, missing_ok=True))
        os.kill(killed["pid"], signal.SIGKILL)

    killer = threading.Thread(target=kill_one_worker_mid_run, daemon=True)
    killer.start()
    summary = run.run()
    killer.join(timeout=5)
    assert killed, "the run ended before a worker could be killed"

    metrics = metrics_rows(run_dir, missing_ok=True)
    assert summary["env_steps"] >= config.steps
    assert summary["worker_restarts"] >= 1
    # The run did not wait for the restart: it went on with the other worker, then took the
    # restarted one back.
    live = [row["workers_live"] for row in metrics]
    assert 1 in live and live[-1] == 2 and live.index(1) >= killed["rows"]
    steps = [0] + [row["env_steps"] for row in metrics]
    per_round = {n: {b - a for a, b, m in zip(steps[:-1], steps[1:], live, strict=True)
                     if m == n} for n in (1, 2)}
    assert per_round == {1: {1024}, 2: {2048}}  # a round has the live workers' steps
    assert [row["update"] for row in metrics] == list(range(1, len(metrics) + 1))
    assert len(metrics) > killed["rows"]  # updates went on after the kill
    assert metrics[-1]["worker_restarts"] == summary["worker_restarts"]
    # Every rollout, the restarted worker's included, used the learner's latest weights
    # (a fresh replica would report version 0), and r̂ versions never went back.
    assert [row["policy_version"] for row in metrics] == [row["update"] - 1 for row in metrics]
    used = [row["reward_version_used"] for row in metrics]
    assert used == sorted(used) and used[-1] > 0
    # The worker answers from a new process now, and the run knows it.
    assert run.worker_identities[1]["pid"] != killed["pid"]
    assert run.worker_identities[1]["worker"] == 1
    assert wait_for_free_cpus(RAY_CPUS) == RAY_CPUS


@pytest.mark.slow
@pytest.mark.parametrize("lost", ["reward_model", "learner"])
def test_losing_the_reward_model_or_learner_stops_the_run_and_resume_loses_no_label(
        ray_session: Any, tmp_path: Path, lost: str) -> None:
    run_dir = tmp_path / "run"
    config = tiny(12288, checkpoint_every=1)
    run = Run(config, run_dir)
    killed: dict[str, Any] = {}

    def kill_role_mid_run() -> None:
        deadline = time.monotonic() + 60
        while len(metrics_rows(run_dir, missing_ok=True)) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        with LabelStore(run_dir / "labels.sqlite") as store:
            killed["labels"] = [c.request_id for c in store.comparisons()]
        killed["pid"] = run.role_identities[lost]["pid"]
        os.kill(killed["pid"], signal.SIGKILL)

    killer = threading.Thread(target=kill_role_mid_run, daemon=True)
    killer.start()
    with pytest.raises(RunStopped, match=r"the run stopped: .*keeps every acknowledged label "
                       r"and its last checkpoint: continue with prefdist train --resume"):
        run.run()
    killer.join(timeout=5)
    assert killed["labels"] and wait_for_free_cpus(RAY_CPUS) == RAY_CPUS
    assert not (run_dir / "summary.json").exists()

    summary = Run.resume(run_dir).run()
    assert summary["env_steps"] >= config.steps
    with LabelStore(run_dir / "labels.sqlite") as store:
        after = [c.request_id for c in store.comparisons()]
    assert set(killed["labels"]) <= set(after)  # every label stored before the loss is kept


def test_restartable_arguments_are_inlined_where_they_fit() -> None:
    import gymnasium as gym
    from ray import cloudpickle

    from prefdist.reward.model import RewardNetSpec
    from prefdist.runtime.placement import restartable_argument

    def put(value: Any) -> str:
        raise AssertionError("inlined arguments never go to the object store")

    small = {"seed": 3, "device": "cpu"}
    assert restartable_argument(small, put) is small
    # An Atari worker's spec: 110 kB pickled, under 1 kB compressed; it arrives whole.
    atari = RewardNetSpec(gym.spaces.Box(0, 255, (84, 84, 4), np.uint8), gym.spaces.Discrete(6),
                          members=3, target_std=0.05)
    packed = restartable_argument(atari, put)
    assert packed is not atari and len(cloudpickle.dumps(packed)) < 2048
    unpacked = cloudpickle.loads(cloudpickle.dumps(packed))
    assert unpacked.obs_space == atari.obs_space and unpacked.act_space == atari.act_space
    # What cannot be made small enough goes to the object store, held by the caller.
    noise = np.random.default_rng(0).integers(0, 256, 200_000, dtype=np.uint8)
    assert restartable_argument(noise, lambda value: ("held", value.size)) == ("held", 200_000)


@pytest.mark.parametrize("kind", ["compressible", "incompressible"])
def test_a_worker_with_large_constructor_arguments_restarts(ray_session: Any, kind: str
                                                            ) -> None:
    # Ray drops constructor arguments over 100 kB from the object store once the actor has
    # started, so a restart would fail for good (ray-project/ray#53727): the placement
    # inlines them compressed where it can, and otherwise holds them.
    class Holder:  # a restartable role with a large argument, as an Atari worker has
        def __init__(self, big: np.ndarray) -> None:
            self.total = float(big.sum())

        def state(self) -> tuple[int, float]:
            return os.getpid(), self.total

    placement = RayPlacement(worker_cpus=0.5)
    big = (np.ones(500_000, dtype=np.float32) if kind == "compressible"  # 2 MB
           else np.random.default_rng(1).random(500_000, dtype=np.float32))
    expected = float(big.sum())
    handle = placement.spawn(Kind.WORKER, Holder, big)
    pid, total = handle.ask(Holder.state)
    assert total == expected
    time.sleep(2)  # Ray frees the arguments it holds shortly after the actor starts
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while True:
        try:
            new_pid, total = handle.ask(Holder.state)
            break
        except WorkerLost:
            assert time.monotonic() < deadline, "the worker never came back"
            time.sleep(0.2)
    assert new_pid != pid and total == expected
    placement.shutdown()
    assert wait_for_free_cpus(RAY_CPUS) == RAY_CPUS


def test_ray_placement_kills_its_actors_in_a_session_it_joined(ray_session: Any) -> None:
    placement = RayPlacement(worker_cpus=0.5)
    assert not placement.owned

    class Echo:
        def ping(self, x: int) -> int:
            return x

    handle = placement.spawn(Kind.WORKER, Echo)
    assert gather([handle.call(Echo.ping, 3)]) == [3]
    placement.shutdown()
    assert ray.is_initialized()
    assert wait_for_free_cpus(RAY_CPUS) == RAY_CPUS


# -- several workers in one process ----------------------------------------------------------
def test_local_run_with_three_workers_steps_them_in_turn(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run = Run(tiny(3000, placement="local", workers=3), run_dir)
    summary = run.run()
    assert summary["placement"] == "local" and summary["workers"] == 3
    assert [w["worker"] for w in run.worker_identities] == [0, 1, 2]
    assert {w["pid"] for w in run.worker_identities} == {os.getpid()}
    task = resolve_task("pendulum")
    rl = default_preset(task.env_id, task.learner)
    per_update = [b["env_steps"] - a["env_steps"] for a, b in zip(
        [{"env_steps": 0}, *metrics_rows(run_dir, missing_ok=True)],
        metrics_rows(run_dir, missing_ok=True), strict=False)]
    assert per_update and set(per_update) == {3 * rl.n_steps * rl.n_envs}
    assert summary["env_steps"] >= 3000


def test_workers_roll_out_different_episodes() -> None:
    """Each worker seeds its envs from its index: three workers are three times the data,
    not one worker's episodes thrice."""
    task = resolve_task("pendulum")
    rl = default_preset(task.env_id, task.learner)
    first = [EnvWorker(task, rl, None, seed=0, worker_index=i) for i in range(2)]
    obs = [w.rollout().batch.obs for w in first]
    for w in first:
        w.close()
    assert not np.allclose(obs[0], obs[1])


@pytest.mark.slow
def test_human_run_draws_its_clips_on_render_worker_actors(ray_session: Any,
                                                           tmp_path: Path) -> None:
    """With human feedback on Ray the clips (here with side-by-side composites) are drawn by
    render-worker actors (processes of their own, a CPU share each) and reach a labeler
    through the LabelingService."""
    import grpc

    from prefdist.render.encode import decode_webm
    from prefdist.services.auth import metadata
    from prefdist.v1 import labeling_pb2 as pb
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc

    tokens = tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"tokens": [
        {"token": "r" * 32, "labeler": "rita", "role": "labeler"}]}))
    run_dir = tmp_path / "run"
    # 1 env worker + 2 render workers at 0.5 CPU each fit the session's 2 CPUs.
    run = Run(tiny(3000, feedback="human", workers=1, labels=6, listen="127.0.0.1:0",
                   tokens_file=str(tokens), render_workers=2, side_by_side_clips=True),
              run_dir)
    summary: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: summary.update(run.run()), daemon=True)
    thread.start()
    answered = 0
    try:
        deadline = time.monotonic() + 120
        while run.services is None:
            assert time.monotonic() < deadline and thread.is_alive()
            time.sleep(0.1)
        channel = grpc.insecure_channel(run.services["address"])
        stub = pb_grpc.LabelingServiceStub(channel)
        md = metadata("r" * 32)
        while thread.is_alive() and answered < 6 and time.monotonic() < deadline:
            try:
                reply = stub.LeaseQuery(pb.LeaseQueryRequest(wait={"seconds": 2}),
                                        metadata=md, timeout=10)
                if not reply.HasField("query"):
                    continue
                assert reply.query.side_by_side.clip_id  # drawn by a worker with the pair
                for clip in (reply.query.left, reply.query.right, reply.query.side_by_side):
                    data = b"".join(c.data for c in stub.GetClip(
                        pb.GetClipRequest(clip_id=clip.clip_id), metadata=md, timeout=10))
                    assert len(decode_webm(data).frames) == clip.frames > 0
                stub.SubmitLabel(pb.SubmitLabelRequest(
                    query_id=reply.query.query_id, choice=pb.CHOICE_LEFT,
                    request_id=f"rita-{answered}"), metadata=md, timeout=10)
                answered += 1
            except grpc.RpcError:
                thread.join(timeout=10)  # the run finished and stopped its services
                if thread.is_alive():
                    raise
        channel.close()
    finally:
        thread.join(timeout=120)
    assert not thread.is_alive() and summary["env_steps"] >= 3000
    assert answered >= 2  # the initial queries (25% of 6), then online ones
    last = [row for row in metrics_rows(run_dir, missing_ok=True) if "clips_rendered" in row][-1]
    assert last["render_workers"] == 2 and last["clips_rendered"] >= 2
    assert wait_for_free_cpus(RAY_CPUS) == RAY_CPUS  # the render workers were ended too
