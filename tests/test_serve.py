"""``prefdist serve`` end to end: a subprocess serving pendulum with the in-process oracle,
this test as the external agent streaming Pendulum trajectories over real gRPC, the oracle
labeling queries drawn from them, an r̂ replica following the weight versions; then a
resume that knows the chunks sent before, stopped as SIGTERM stops it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import gymnasium as gym
import numpy as np
import pytest

from prefdist.labels.store import LabelStore
from prefdist.runtime.checkpoint import load_checkpoint
from prefdist.runtime.metrics import read_metrics
from prefdist.runtime.run import Run, RunInterrupted
from prefdist.runtime.serve import ServeRun
from prefdist.services.auth import metadata
from prefdist.services.client import RewardModelClient
from prefdist.services.convert import numpy_to_tensor
from prefdist.v1 import experience_pb2 as pb
from prefdist.v1 import experience_pb2_grpc as pb_grpc

ROOT = Path(__file__).resolve().parent.parent
K = 30  # pendulum's segment length
EPISODE = 200


def episode_chunk(seed: int, sent: dict[tuple[str, int], np.ndarray]
                  ) -> pb.StreamExperienceRequest:
    """One Pendulum-v1 episode of random actions as a chunk of its 6 whole segments (the
    20-step tail dropped, its steps counted); ``sent`` gets each segment's observations."""
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = []
    for _ in range(EPISODE):
        state = np.array(env.unwrapped.state, dtype=np.float64)  # the state obs was taken in
        action = rng.uniform(-2, 2, size=1).astype(np.float32)
        next_obs, reward, *_ = env.step(action)
        rows.append((obs, action, state, float(reward)))
        obs = next_obs
    env.close()
    episode = f"episode-{seed}"
    segments = []
    for start in range(0, EPISODE - K + 1, K):
        part = rows[start:start + K]
        observations = np.stack([r[0] for r in part]).astype(np.float32)
        sent[(episode, start)] = observations
        segments.append(pb.ExperienceSegment(
            episode_id=episode, start_step=start, observations=numpy_to_tensor(observations),
            actions=numpy_to_tensor(np.stack([r[1] for r in part])),
            render_state={"state": numpy_to_tensor(np.stack([r[2] for r in part]))},
            true_rewards=numpy_to_tensor(np.array([r[3] for r in part], np.float32)),
            policy_version=seed))
    return pb.StreamExperienceRequest(chunk=pb.ExperienceChunk(
        chunk_id=f"chunk-{seed}", task="pendulum", segments=segments, env_steps=EPISODE))


def start_serve(*args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "prefdist", "serve", *args], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def wait_for_services(run_dir: Path, server: subprocess.Popen[str] | threading.Thread,
                      timeout: float = 60) -> tuple[str, dict[str, str]]:
    deadline = time.monotonic() + timeout
    while not (run_dir / "services.json").exists():
        if isinstance(server, threading.Thread):
            assert server.is_alive(), "the resumed run ended"
        else:
            assert server.poll() is None, server.communicate()[0]
        assert time.monotonic() < deadline, "prefdist serve did not start serving"
        time.sleep(0.1)
    address = json.loads((run_dir / "services.json").read_text())["address"]
    tokens = {t["labeler"]: t["token"]
              for t in json.loads((run_dir / "tokens.json").read_text())["tokens"]}
    return address, tokens


def stream(stub: pb_grpc.ExperienceServiceStub, token: str,
           requests: list[pb.StreamExperienceRequest]) -> Iterator[pb.StreamExperienceResponse]:
    return stub.StreamExperience(iter(requests), metadata=metadata(token), timeout=60)


def test_serve_learns_from_streamed_experience_and_resumes(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    process = start_serve("pendulum", "--steps", "4000", "--labels", "20", "--listen",
                          "127.0.0.1:0", "--run-dir", str(run_dir), "--quiet",
                          "--set", "pretrain_epochs=2", "--set", "checkpoint_every=3",
                          # an episode's 200 steps grant 200 comparisons: a fit round
                          "--set", "fit_ratio=1")
    sent: dict[tuple[str, int], np.ndarray] = {}
    try:
        address, tokens = wait_for_services(run_dir, process)
        assert set(tokens) == {"local", "oracle", "agent"}
        channel = grpc.insecure_channel(address)
        stub = pb_grpc.ExperienceServiceStub(channel)
        follower = RewardModelClient(address, tokens["agent"])
        follower.follow()
        versions: list[int] = []
        # 17 episodes in, no wait on the server: pretraining and labels happen meanwhile.
        answers = list(stream(stub, tokens["oracle"],
                              [episode_chunk(seed, sent) for seed in range(17)]))
        assert [a.run_env_steps for a in answers] == [EPISODE * (i + 1) for i in range(17)]
        assert all(a.segments_stored == 6 and not a.finished for a in answers)
        # The replica follows the versions the fitter publishes: pretraining's, then those
        # fitted on the credit that more experience grants (fitting is paced by it).
        versions.append(follower.wait_for(1, 60))
        list(stream(stub, tokens["oracle"], [episode_chunk(17, sent)]))
        versions.append(follower.wait_for(versions[-1] + 1, 60))
        list(stream(stub, tokens["oracle"], [episode_chunk(18, sent)]))
        (last,) = stream(stub, tokens["oracle"], [episode_chunk(19, sent)])
        assert last.finished and last.run_env_steps == 4000
        assert versions[1] > versions[0] >= 1
        output = process.communicate(timeout=60)[0]
        assert process.returncode == 0, output
        follower.close()
        channel.close()
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=30)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] == 4000 and summary["external_chunks"] == 20
    rows = read_metrics(run_dir)
    assert rows[-1]["env_steps"] == 4000 and np.isfinite(rows[-1]["reward_pearson"])
    with LabelStore(run_dir / "labels.sqlite") as store:
        labels = store.comparisons()
        queries = store.queries()
        assert 5 <= len(labels) <= 20 and len(queries) >= len(labels)
        for query in queries:  # drawn from the streamed segments, exactly as sent
            for segment_id in (query.left_id, query.right_id):
                segment = store.get_segment(segment_id)
                assert segment.info["source"] == "external"
                key = (segment.info["episode_id"], segment.info["start_step"])
                np.testing.assert_array_equal(segment.obs, sent[key])

    # Resume for more steps (in this process, which has its imports already): the chunks
    # sent before are known; a stop request (what SIGTERM makes) ends it with a checkpoint.
    resumed = ServeRun.resume(run_dir, ["steps=6000"])
    outcome: list[BaseException] = []

    def run() -> None:
        try:
            resumed.run()
        except BaseException as e:  # handed to the test's thread
            outcome.append(e)

    thread = threading.Thread(target=run)
    thread.start()
    try:
        address, tokens = wait_for_services(run_dir, thread)
        with grpc.insecure_channel(address) as channel:
            stub = pb_grpc.ExperienceServiceStub(channel)
            answers = list(stream(stub, tokens["oracle"],
                                  [episode_chunk(19, sent), episode_chunk(20, sent)]))
        assert [(a.duplicate, a.run_env_steps) for a in answers] == [(True, 4000),
                                                                    (False, 4200)]
    finally:
        resumed.request_stop()
        thread.join(timeout=60)
    assert not thread.is_alive()
    (stopped,) = outcome
    assert isinstance(stopped, RunInterrupted) and "prefdist serve --resume" in str(stopped)
    assert load_checkpoint(run_dir / "checkpoint.pt")["env_steps"] == 4200
    config = json.loads((run_dir / "config.json").read_text())
    assert config["run"]["serve_only"] and config["resumes"][-1]["changes"] == {"steps": 6000}
    with pytest.raises(ValueError, match="is a `prefdist serve` run; continue it with "
                       "prefdist serve --resume"):
        Run.resume(run_dir)
