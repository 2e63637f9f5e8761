"""End to end over the public API: `prefdist train --feedback human` serves the labeling
service, and `prefdist oracle` — the synthetic oracle as an external gRPC client — labels its
queries. It must learn the quick preset as well as the in-process oracle on the same budget;
and a labeler-role client labels the clips a human-feedback run renders."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import prefdist_command, wait_while_running

from prefdist.envs.recorder import random_policy_segments
from prefdist.envs.tasks import resolve_task
from prefdist.labels.store import LabelStore
from prefdist.runtime.evaluate import random_policy_return

pytestmark = pytest.mark.slow

# The in-process oracle test's settings (tests/test_runtime.py): 40k steps, 100 labels.
# Each update's fit rounds wait for the queries offered so far to be answered, as the
# in-process oracle answers them at once: the external oracle's run is then as reproducible.
SETTINGS = ["--steps", "40000", "--labels", "100", "--set", "pretrain_epochs=30",
            "--set", "fit_rounds_per_update=3", "--set", "await_labels=true", "--quiet"]


def learned_reward_quality(run_dir: Path, segments: list) -> dict[str, float]:
    """How well a finished run's r̂ (its final checkpoint) matches the true reward on fixed
    segments: preference accuracy on pairs of them and the per-step Pearson r. Unlike the
    summary's figures (out-of-bag accuracy on the run's own labels, r on its last round's
    rollouts) they do not move with what each run's policy happened to do."""
    from prefdist.envs.tasks import make_env
    from prefdist.labels.oracle import SyntheticOracle
    from prefdist.reward.fitting import preference_accuracy
    from prefdist.reward.model import RewardModel, RewardNetSpec
    from prefdist.runtime.checkpoint import load_checkpoint
    from prefdist.runtime.evaluate import load_task
    from prefdist.runtime.run_dir import CHECKPOINT_FILE

    state = load_checkpoint(run_dir / CHECKPOINT_FILE)
    task = load_task(run_dir)
    env = make_env(task)
    spec = RewardNetSpec(env.observation_space, env.action_space,
                         members=state["config"]["members"], target_std=task.reward_std)
    env.close()
    model = RewardModel(spec, seed=0)
    assert model.set_weights(state["reward"]["model"])
    half = len(segments) // 2  # segment i against i + half: from different episodes
    left, right = segments[:half], segments[half:]
    mu = [c.mu for c in SyntheticOracle(seed=0).label_batch(left, right)]
    accuracy = preference_accuracy(
        model, np.stack([s.obs for s in left]), np.stack([s.acts for s in left]),
        np.stack([s.obs for s in right]), np.stack([s.acts for s in right]), np.array(mu))
    pred = model.predict(np.concatenate([s.obs for s in segments]),
                         np.concatenate([s.acts for s in segments]))
    true = np.concatenate([s.truth.rewards for s in segments])
    return {"accuracy": accuracy, "pearson": float(np.corrcoef(pred, true)[0, 1])}


def test_external_oracle_learns_as_well_as_the_in_process_one(
        tmp_path: Path, pendulum_oracle_run: tuple[Path, dict[str, Any]]) -> None:
    """Against the in-process oracle's run of the same settings (conftest's, shared with
    tests/test_runtime.py)."""
    human_dir = tmp_path / "human"
    local_dir, in_process = pendulum_oracle_run
    train = subprocess.Popen(
        prefdist_command("train", "pendulum", "--feedback", "human", "--listen", "127.0.0.1:0",
                         "--run-dir", str(human_dir), *SETTINGS),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_while_running((human_dir / "services.json").exists, train, "the services came up",
                           timeout=60)
        services = json.loads((human_dir / "services.json").read_text())
        assert services["address"].startswith("127.0.0.1:")
        oracle = subprocess.Popen(prefdist_command("oracle", "--run-dir", str(human_dir),
                                                   "--gone-after", "3", "--quiet"),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        train_out, train_err = train.communicate(timeout=400)
        oracle_out, oracle_err = oracle.communicate(timeout=60)
    finally:
        for proc in (train, locals().get("oracle")):
            if proc is not None and proc.poll() is None:
                proc.kill()
    assert train.returncode == 0, train_err
    assert oracle.returncode == 0, oracle_err
    assert "serving LabelingService" in train_out and "prefdist oracle --target" in train_out
    human = json.loads(train_out.strip().splitlines()[-1])
    done = json.loads(oracle_out.strip().splitlines()[-1])
    assert human["labels"] == 100 and done["labels"] == 100, (human, done)
    with LabelStore(human_dir / "labels.sqlite") as store:
        assert store.comparison_count() == 100
        assert {r.source for r in store.comparisons()} == {"oracle"}

    random_return = random_policy_return(resolve_task("pendulum"), episodes=8, seed=123)
    # Both learn by the in-process test's bar (tests/test_runtime.py). Returns of a single
    # seed at 40k steps vary by hundreds between runs (labels arriving over gRPC a moment
    # later change the run), so "as well as" is judged on the learned reward: each final r̂'s
    # preference accuracy and correlation with the true reward on the same fixed segments.
    for summary in (human, in_process):
        assert summary["true_return_final"] > random_return + 400, (summary, random_return)
    segments = random_policy_segments(resolve_task("pendulum"), 400, seed=321)
    human_r, local_r = (learned_reward_quality(d, segments) for d in (human_dir, local_dir))
    assert human_r["accuracy"] > local_r["accuracy"] - 0.05, (human_r, local_r)
    assert human_r["pearson"] > local_r["pearson"] - 0.05, (human_r, local_r)
    assert min(human_r["pearson"], local_r["pearson"]) > 0.6, (human_r, local_r)


def label_one(stub, md, n: int) -> int:
    """Lease, fetch both clips, check them, answer; 1 if a query was answered."""
    from prefdist.render.encode import decode_webm
    from prefdist.v1 import labeling_pb2 as pb

    reply = stub.LeaseQuery(pb.LeaseQueryRequest(wait={"seconds": 2}), metadata=md, timeout=10)
    if not reply.HasField("query"):
        return 0
    query = reply.query
    assert "pendulum should be pointing approximately up" in query.task.instructions
    for clip in (query.left, query.right):
        assert not clip.HasField("true_return")  # people never see the true reward
        data = b"".join(c.data for c in stub.GetClip(
            pb.GetClipRequest(clip_id=clip.clip_id), metadata=md, timeout=10))
        decoded = decode_webm(data)
        assert len(data) == clip.size_bytes and len(decoded.frames) == clip.frames > 0
        # The run's clip_size (pendulum's square frames fit into it) and clip_fps (pendulum
        # steps at 20 Hz: every other step is shown).
        assert decoded.height == clip.height == 120 and decoded.width == clip.width == 120
        assert clip.fps == decoded.fps == 10.0
    stub.SubmitLabel(pb.SubmitLabelRequest(query_id=query.query_id, choice=pb.CHOICE_LEFT,
                                           request_id=f"hana-{n}"), metadata=md, timeout=10)
    return 1


def test_a_labeler_labels_rendered_clips_of_a_running_training(tmp_path: Path) -> None:
    """The human path without the oracle: a labeler-role token leases queries whose clips
    the run rendered, fetches both WebM clips, and answers; RL starts once it has. Meanwhile
    GetRunStatus shows the run's progress: the initial labels it waits for, every answer at
    once (not only at the next policy update), and the label schedule's target."""
    import threading

    import grpc

    from prefdist.runtime.builder import label_schedule
    from prefdist.runtime.run import Run, RunConfig
    from prefdist.services.auth import metadata
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc
    from prefdist.v1 import trainer_pb2, trainer_pb2_grpc

    tokens = tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"tokens": [
        {"token": "h" * 32, "labeler": "hana", "role": "labeler"}]}))
    config = RunConfig(task="pendulum", feedback="human", steps=6000, labels=12,
                       listen="127.0.0.1:0", tokens_file=str(tokens), pretrain_epochs=5,
                       clip_size="160x120", clip_fps=10.0)
    run = Run(config, tmp_path / "run")
    summary: dict = {}
    # A daemon: a failed assertion must not leave pytest waiting on a run that waits for labels.
    thread = threading.Thread(target=lambda: summary.update(run.run()), daemon=True)
    thread.start()
    try:
        wait_for_services = time.monotonic() + 60
        while run.services is None:
            assert time.monotonic() < wait_for_services and thread.is_alive()
            time.sleep(0.1)
        channel = grpc.insecure_channel(run.services["address"])
        stub = pb_grpc.LabelingServiceStub(channel)
        trainer = trainer_pb2_grpc.TrainerServiceStub(channel)
        md = metadata("h" * 32)

        def run_status() -> trainer_pb2.GetRunStatusResponse:
            return trainer.GetRunStatus(trainer_pb2.GetRunStatusRequest(), metadata=md,
                                        timeout=10)

        initial = label_schedule(config, run.task).initial()
        assert initial == 3  # a quarter of the 12 labels
        first = run_status()
        assert first.phase == trainer_pb2.RUN_PHASE_PRETRAINING
        assert (first.initial_labels, first.next_label_target, first.label_budget) == (
            initial, initial, 12)
        assert (first.labels_answered, first.labels) == (0, 0)
        statuses = []  # (labels answered so far, the run status right after)
        answered = 0
        while thread.is_alive() and answered < 12:
            try:
                if label_one(stub, md, answered):
                    answered += 1
                    statuses.append((answered, run_status()))
            except grpc.RpcError:
                thread.join(timeout=10)  # the run finished and stopped its services meanwhile
                if thread.is_alive():
                    raise
        channel.close()
    finally:
        thread.join(timeout=120)
    assert not thread.is_alive() and summary["env_steps"] >= 6000
    # Every answer shows at once, in pretraining too (where the driver reports nothing).
    assert [n for n, _ in statuses] == list(range(1, len(statuses) + 1))
    assert len(statuses) >= initial
    for n, status in statuses:
        assert status.labels_answered == status.labels == n  # no incomparable answers
        assert status.initial_labels == initial
        assert initial <= status.next_label_target <= 12
    pretraining = [s for _, s in statuses if s.phase == trainer_pb2.RUN_PHASE_PRETRAINING]
    assert len(pretraining) >= initial - 1  # RL starts only once the initial ones are in
    assert all(s.next_label_target == initial and s.env_steps == 0 for s in pretraining)
    targets = [s.next_label_target for _, s in statuses]
    assert targets == sorted(targets)
    training = [s for _, s in statuses if s.phase == trainer_pb2.RUN_PHASE_TRAINING]
    for status in training:  # the schedule's target where the run reported it
        assert status.next_label_target == label_schedule(config, run.task).due(
            status.env_steps)
    with LabelStore(tmp_path / "run" / "labels.sqlite") as store:
        records = store.comparisons()
    # At least the initial queries; a submit cut short by the run's end may still be stored.
    assert answered >= 3 and answered <= len(records) <= answered + 1
    assert {(r.labeler, r.source) for r in records} == {("hana", "human")}
