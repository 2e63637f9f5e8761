"""Checkpoints and resume: a run killed at any moment (SIGKILL included) continues from its
latest checkpoint with every acknowledged label and its curve intact; a resume that cannot
work says why in one line and leaves the run directory as it was."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import metrics_rows, prefdist_command, wait_while_running

from prefdist.cli import main
from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.envs.tasks import make_env, resolve_task
from prefdist.labels.oracle import SyntheticOracle
from prefdist.labels.store import LabelStore
from prefdist.queries.schedule import LabelSchedule
from prefdist.reward.model import RewardNetSpec
from prefdist.runtime.checkpoint import load_checkpoint
from prefdist.runtime.config import rl_preset_for
from prefdist.runtime.reward_role import RewardModelRole, RewardRoleConfig
from prefdist.runtime.roles import LearnerRole
from prefdist.runtime.run import Run, RunConfig

TINY = RunConfig(task="pendulum", steps=3072, labels=20, pretrain_epochs=3,
                 fit_rounds_per_update=1, checkpoint_every=2)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny finished run (3 updates; checkpoints after updates 2 and 3). Copy before use."""
    run_dir = tmp_path_factory.mktemp("base") / "run"
    Run(TINY, run_dir).run()
    return run_dir


def copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def assert_same(a: Any, b: Any, where: str = "state") -> None:
    """Exact equality of nested checkpoint state (dicts, sequences, arrays, tensors)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, torch.as_tensor(b)), where
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, np.asarray(b), equal_nan=True), where
    elif isinstance(a, float) and np.isnan(a):
        assert isinstance(b, float) and np.isnan(b), where
    else:
        assert a == b, where


def test_checkpoint_restores_every_role_exactly(finished_run: Path, tmp_path: Path) -> None:
    """Fresh roles loaded from the checkpoint hold the same state, down to the RNGs, the L2
    coefficients, Adam moments and every member's bootstrap counts; the reward model's
    dataset is rebuilt from the label store, not stored twice."""
    run_dir = copy_run(finished_run, tmp_path / "run")
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["format"] == 1 and state["update"] == 3 and state["env_steps"] == 3072
    assert state["policy"]["version"] == state["learner"]["policy_version"] == 3
    task = resolve_task("pendulum")
    env = make_env(task)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()

    learner = LearnerRole(obs_space, act_space, rl_preset_for(task), seed=7)
    learner.load_state_dict(state["learner"])
    restored = learner.state_dict()
    assert restored.pop("config")["seed"] == 7  # construction settings, not state
    assert_same(restored, {k: v for k, v in state["learner"].items() if k != "config"},
                "learner")
    assert_same(learner.weights(), state["policy"], "policy")

    spec = RewardNetSpec(obs_space, act_space, members=3, target_std=task.reward_std)
    schedule = LabelSchedule(budget=20, total_steps=3072, initial_fraction=0.25)
    role = RewardModelRole(spec, RewardRoleConfig(), schedule, str(run_dir / "labels.sqlite"),
                           seed=7, oracle=SyntheticOracle(seed=7))
    try:
        assert role.load_state_dict(state["reward"]) == 0  # nothing stored after it
        assert_same(role.state_dict(), state["reward"], "reward")
        assert role.labels == 20 and role.queue.offered == 20
        data = state["reward"]["fitter"]["data"]
        assert data["weights"].shape == (20, 3) and (data["weights"] == 0).any()  # held out
    finally:
        role.close()


def test_unanswered_queries_survive_a_restart_under_their_ids(tmp_path: Path) -> None:
    """Human labeling: queries offered before the checkpoint and not answered by the crash
    are offered again under the same ids (a labeler's late answer still counts); one
    answered after the checkpoint is trained on and not offered again."""
    spec = RewardNetSpec(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-2, 2, (1,)), members=3)
    schedule = LabelSchedule(budget=4, total_steps=1000, initial_fraction=1.0)
    rng = np.random.default_rng(0)
    segments = [Segment(rng.normal(size=(5, 3)).astype(np.float32),
                        rng.normal(size=(5, 1)).astype(np.float32),
                        SegmentTruth(rng.normal(size=5).astype(np.float32))) for _ in range(12)]

    def role() -> RewardModelRole:
        return RewardModelRole(spec, RewardRoleConfig(), schedule, str(tmp_path / "l.sqlite"),
                               seed=0)

    before = role()
    before.add_segments(segments)
    assert before.request_labels(0) == 4
    queries = before.queue.pending_queries()
    before.queue.submit(queries[0].id, Choice.LEFT, "alice", "r0", "human")
    state = before.state_dict()
    before.queue.submit(queries[1].id, Choice.TIE, "alice", "r1", "human")  # after it
    before.close()  # the process dies here

    after = role()
    try:
        assert after.load_state_dict(state) == 1
        assert after.labels == 2 and after.queue.offered == 4
        assert [q.id for q in after.queue.pending_queries()] == [q.id for q in queries[2:]]
        after.queue.submit(queries[2].id, Choice.RIGHT, "bob", "r2", "human")
        assert after.labels == 3
        after.add_segments(segments)
        assert after.request_labels(0) == 0  # the schedule's position survived too
    finally:
        after.close()


def tiny_reward_role(path: Path, budget: int) -> tuple[RewardModelRole, list[Segment]]:
    """A human-feedback reward role (no in-process oracle) over the store at ``path``, and
    segments to give it; half the label budget is owed at step 0, the rest by step 1000."""
    spec = RewardNetSpec(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-2, 2, (1,)), members=3)
    schedule = LabelSchedule(budget=budget, total_steps=1000, initial_fraction=0.5)
    rng = np.random.default_rng(0)
    segments = [Segment(rng.normal(size=(5, 3)).astype(np.float32),
                        rng.normal(size=(5, 1)).astype(np.float32),
                        SegmentTruth(rng.normal(size=5).astype(np.float32))) for _ in range(12)]
    return RewardModelRole(spec, RewardRoleConfig(), schedule, str(path), seed=0), segments


def test_a_query_offered_after_the_checkpoint_and_leased_at_the_crash_is_trained_on(
        tmp_path: Path) -> None:
    """Every offered query is in the store: one offered after the last checkpoint and
    leased when the process died is offered again under its id, and its holder's answer is
    accepted and trained on, its segments read from the store (the new process's segment
    buffer never held them)."""
    before, segments = tiny_reward_role(tmp_path / "l.sqlite", budget=6)
    before.add_segments(segments)
    assert before.request_labels(0) == 3
    state = before.state_dict()
    assert state["offered"] == 3 and state["queries_seq"] == 3 and "pending" not in state
    assert before.request_labels(1000) == 3  # after the checkpoint
    offered = before.queue.pending_queries()
    leases = [before.queue.lease("alice") for _ in range(4)]
    held = leases[-1].query  # the 4th offered: after the checkpoint
    assert held == offered[3]
    before.close()  # the process stops here, alice's leases with it (the store notes them)

    after, _ = tiny_reward_role(tmp_path / "l.sqlite", budget=6)
    try:
        assert after.load_state_dict(state) == 0
        assert after.queue.offered == 6  # the schedule counts the queries stored after it
        assert [q.id for q in after.queue.pending_queries()] == [q.id for q in offered]
        # alice's four are withheld for her a while; the two nobody leased are not
        assert [after.queue.lease("bob").query for _ in range(2)] == offered[4:]
        assert after.queue.lease("bob") is None
        assert len(after.queries.buffer) == 0
        record = after.queue.submit(held.id, Choice.LEFT, "alice", "late", "human")
        assert (record.left_id, record.right_id) == (held.left_id, held.right_id)
        assert after.labels == 1 and after.queue.pending() == 5
        again = after.queue.submit_async(held.id, Choice.LEFT, "alice", "late", "human")
        assert again.result().duplicate and after.labels == 1
        after.add_segments(segments)
        assert after.request_labels(1000) == 0  # the budget was offered before the crash
        resumed = after.state_dict()
    finally:
        after.close()
    with LabelStore(tmp_path / "l.sqlite") as store:
        assert [r.request_id for r in store.comparisons()] == ["late"]
    assert resumed["label_seqs"] == [record.seq] and resumed["queries_seq"] == 6


def test_a_checkpoint_listing_pending_queries_resumes_them_into_the_store(
        tmp_path: Path) -> None:
    """A checkpoint of an earlier prefdist lists its unanswered queries (``pending``) and
    its store has none: they are offered again under their ids and stored from then on."""
    before, segments = tiny_reward_role(tmp_path / "l.sqlite", budget=6)
    before.add_segments(segments)
    assert before.request_labels(0) == 3
    queries = before.queue.pending_queries()
    before.queue.submit(queries[0].id, Choice.LEFT, "alice", "r0", "human")
    state = before.state_dict()
    del state["queries_seq"]
    state["pending"] = [asdict(q) for q in before.queue.pending_queries()]
    before.close()
    with sqlite3.connect(tmp_path / "l.sqlite") as conn:
        conn.execute("DELETE FROM queries")  # as an earlier prefdist's store
    conn.close()

    for _ in range(2):  # and once more from the same checkpoint, as after a second crash
        after, _ = tiny_reward_role(tmp_path / "l.sqlite", budget=6)
        try:
            assert after.load_state_dict(state) == 0
            assert after.queue.offered == 3
            assert [q.id for q in after.queue.pending_queries()] == [q.id for q in queries[1:]]
        finally:
            after.close()
    with LabelStore(tmp_path / "l.sqlite") as store:
        assert [q.id for q in store.queries()] == [q.id for q in queries[1:]]


def test_resume_takes_in_labels_stored_after_the_checkpoint(finished_run: Path,
                                                            tmp_path: Path) -> None:
    """A finished run trains on with a larger step target; labels committed after its
    checkpoint (as a gRPC labeler's would be) are trained on; the curve continues."""
    run_dir = copy_run(finished_run, tmp_path / "run")
    saved = load_checkpoint(run_dir / "checkpoint.pt")
    with LabelStore(run_dir / "labels.sqlite") as store:
        first, second = store.comparisons()[:2]
        for i, choice in enumerate((Choice.LEFT, Choice.INCOMPARABLE)):
            store.add_comparison(left_id=first.left_id, right_id=second.right_id, choice=choice,
                                 labeler="alice", source="human", request_id=f"late-{i}")
    with pytest.raises(ValueError, match=r"already finished .*--set steps="):
        Run.resume(run_dir)
    run = Run.resume(run_dir, ["steps=5120"])
    summary = run.run()
    assert run.labels_after_checkpoint == 2
    assert summary["env_steps"] == 5120 and (run_dir / "summary.json").exists()
    got = metrics_rows(run_dir)
    assert [r["update"] for r in got] == [1, 2, 3, 4, 5]
    assert all(a["env_steps"] < b["env_steps"] for a, b in itertools.pairwise(got))
    assert got[3]["labels"] == 21  # 20 + the late comparable label; budget already spent
    assert got[3]["wall_seconds"] >= saved["wall_seconds"]
    with LabelStore(run_dir / "labels.sqlite") as store:
        assert store.comparison_count(include_incomparable=False) == got[-1]["labels"]
    resumes = json.loads((run_dir / "config.json").read_text())["resumes"]
    assert resumes == [{"update": 3, "env_steps": 3072, "time": resumes[0]["time"],
                        "changes": {"steps": 5120}}]
    assert load_checkpoint(run_dir / "checkpoint.pt")["update"] == 5


def test_a_sigkilled_run_resumes_with_its_labels_and_curve(tmp_path: Path) -> None:
    """Kill -9 a CLI run (reward model fitting on its own thread) just after it logged an
    update it had not checkpointed yet, then resume it to the end."""
    run_dir = tmp_path / "run"
    ckpt = run_dir / "checkpoint.pt"
    cmd = prefdist_command("train", "pendulum", "--steps", "60000",
                           "--labels", "60", "--run-dir", str(run_dir), "--quiet",
                           "--set", "checkpoint_every=2", "--set", "pretrain_epochs=5")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline and proc.poll() is None:
            logged = (len((run_dir / "metrics.jsonl").read_text().splitlines())
                      if (run_dir / "metrics.jsonl").exists() else 0)
            if ckpt.exists() and logged >= 3 and logged % 2 == 1:  # past a checkpoint
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    with LabelStore(run_dir / "labels.sqlite") as store:
        labels_at_kill = store.comparison_count()
    saved = load_checkpoint(ckpt)
    assert labels_at_kill >= len(saved["reward"]["label_seqs"]) > 0
    assert not (run_dir / "summary.json").exists()

    target = saved["env_steps"] + 3 * 1024  # train on a little, not the original 60k
    run = Run.resume(run_dir, [f"steps={target}"])
    summary = run.run()
    # The schedule asks for a label nearly every update, so the killed run had committed
    # some after its checkpoint: the resume must have taken them in.
    assert run.labels_after_checkpoint == labels_at_kill - len(saved["reward"]["label_seqs"]) > 0
    got = metrics_rows(run_dir)
    updates = [r["update"] for r in got]
    assert updates == list(range(1, len(got) + 1))  # rows after the checkpoint were dropped
    after = got[saved["update"]]
    assert after["env_steps"] > saved["env_steps"] and after["update"] == saved["update"] + 1
    assert all(a["env_steps"] < b["env_steps"] for a, b in itertools.pairwise(got))
    with LabelStore(run_dir / "labels.sqlite") as store:
        assert store.comparison_count() >= labels_at_kill  # no acknowledged label lost
        assert got[-1]["labels"] == store.comparison_count(include_incomparable=False)
    assert summary["env_steps"] == got[-1]["env_steps"] >= target
    assert json.loads((run_dir / "summary.json").read_text())["env_steps"] == target


def test_an_answer_to_a_query_leased_before_a_sigkill_is_taken_after_the_resume(
        tmp_path: Path) -> None:
    """Over real gRPC: a labeler leases the initial queries of a human-feedback run, the run
    is killed -9 (the queries were offered after its last checkpoint), and once it is resumed
    the labeler's answers, under the query ids of its void leases, are accepted, stored once
    and trained on."""
    import threading

    import grpc

    from prefdist.services.auth import metadata
    from prefdist.v1 import labeling_pb2 as pb
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc

    run_dir, tokens = tmp_path / "run", tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"tokens": [
        {"token": "o" * 32, "labeler": "ora", "role": "oracle"}]}))
    md = metadata("o" * 32)
    # 8 labels: the 2 initial ones are offered at once, and RL waits for their answers. One
    # short update (2 envs of the preset's 8) once they are in.
    proc = subprocess.Popen(
        prefdist_command("train", "pendulum", "--feedback", "human", "--listen", "127.0.0.1:0",
                         "--tokens", str(tokens), "--steps", "256", "--labels", "8",
                         "--run-dir", str(run_dir), "--quiet", "--set", "pretrain_epochs=2",
                         "--set", "envs_per_worker=2"),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_while_running((run_dir / "services.json").exists, proc, "the services came up",
                           timeout=60)
        address = json.loads((run_dir / "services.json").read_text())["address"]
        with grpc.insecure_channel(address) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            leased = []
            while len(leased) < 2:
                reply = stub.LeaseQuery(pb.LeaseQueryRequest(wait={"seconds": 5}),
                                        metadata=md, timeout=30)
                assert reply.HasField("query") or proc.poll() is None, proc.communicate()
                if reply.HasField("query"):
                    leased.append(reply.query)
        assert (run_dir / "checkpoint.pt").exists()  # written before the queries were offered
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    with LabelStore(run_dir / "labels.sqlite") as store:
        assert store.comparison_count() == 0

    run = Run.resume(run_dir)
    summary: dict[str, Any] = {}
    # A daemon: a failed assertion must not leave pytest waiting on a run that waits for labels.
    thread = threading.Thread(target=lambda: summary.update(run.run()), daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while run.services is None:
            assert time.monotonic() < deadline and thread.is_alive()
            time.sleep(0.05)
        with grpc.insecure_channel(run.services["address"]) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            replies = []
            for i, query in enumerate(leased):
                choice = (pb.CHOICE_LEFT if query.left.true_return >= query.right.true_return
                          else pb.CHOICE_RIGHT)
                request = pb.SubmitLabelRequest(query_id=query.query_id, choice=choice,
                                                request_id=f"after-kill-{i}")
                replies.append(stub.SubmitLabel(request, metadata=md, timeout=30))
                again = stub.SubmitLabel(request, metadata=md, timeout=30)  # a retry
                assert again.duplicate and again.label == replies[-1].label
    finally:
        thread.join(timeout=120)  # pretraining waited for these two answers
    assert not thread.is_alive() and summary["env_steps"] == 256
    assert [r.duplicate for r in replies] == [False, False]
    assert [r.label.query_id for r in replies] == [q.query_id for q in leased]
    with LabelStore(run_dir / "labels.sqlite") as store:
        mine = [r for r in store.comparisons() if r.labeler == "ora"]
    assert sorted(r.request_id for r in mine) == ["after-kill-0", "after-kill-1"]
    trained = load_checkpoint(run_dir / "checkpoint.pt")["reward"]["label_seqs"]
    assert {r.label.seq for r in replies} <= set(trained) and summary["labels"] >= 2


def test_a_run_killed_while_pretraining_resumes_with_the_initial_labels_it_had(
        tmp_path: Path) -> None:
    """Kill -9 a CLI run during its reward-model pretraining, after its initial labels were
    stored: the resume pretrains again on those labels instead of asking for them anew."""
    run_dir = tmp_path / "run"
    cmd = prefdist_command("train", "pendulum", "--steps", "4096",
                           "--labels", "40", "--run-dir", str(run_dir), "--quiet",
                           # minutes of pretraining: killed long before
                           "--set", "pretrain_epochs=2000")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        stored = 0
        while time.monotonic() < deadline and proc.poll() is None and stored < 10:
            if (run_dir / "labels.sqlite").exists():
                with LabelStore(run_dir / "labels.sqlite") as store:
                    stored = store.comparison_count()
            time.sleep(0.1)
        time.sleep(0.5)  # into the fitting epochs
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert not metrics_rows(run_dir)  # RL had not started
    saved = load_checkpoint(run_dir / "checkpoint.pt")
    assert saved["pretraining"] and saved["reward"]["label_seqs"] == []
    with LabelStore(run_dir / "labels.sqlite") as store:
        initial = [c.request_id for c in store.comparisons()]
    assert len(initial) == 10  # the schedule's 25% of 40, all answered by the oracle

    run = Run.resume(run_dir, ["pretrain_epochs=3"])
    summary = run.run()
    assert run.labels_after_checkpoint == 10
    with LabelStore(run_dir / "labels.sqlite") as store:
        after = [c.request_id for c in store.comparisons()]
    # The initial labels were reused, not asked again: the budget holds.
    assert after[:10] == initial and len(after) == summary["labels"] <= 40
    assert summary["env_steps"] >= 4096 and not load_checkpoint(run_dir / "checkpoint.pt")[
        "pretraining"]


def snapshot(run_dir: Path) -> dict[str, str]:
    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def _truncate_checkpoint(d: Path) -> None:
    data = (d / "checkpoint.pt").read_bytes()
    (d / "checkpoint.pt").write_bytes(data[: len(data) // 2])


def _foreign_checkpoint(d: Path) -> None:
    torch.save({"model": torch.zeros(3)}, d / "checkpoint.pt")


def _foreign_store(d: Path) -> None:
    (d / "labels.sqlite").unlink()
    LabelStore(d / "labels.sqlite").close()


BAD = {
    "missing-dir": (lambda d: shutil.rmtree(d), [], "no run directory at"),
    "no-config": (lambda d: (d / "config.json").unlink(), [], "not a prefdist run directory"),
    "no-checkpoint": (lambda d: (d / "checkpoint.pt").unlink(), [],
                      "before its first checkpoint"),
    "truncated-checkpoint": (_truncate_checkpoint, [], "corrupt or not a prefdist checkpoint"),
    "foreign-checkpoint": (_foreign_checkpoint, [], "not a prefdist checkpoint"),
    "corrupt-config": (lambda d: (d / "config.json").write_text("{"), [],
                       "config.json is corrupt"),
    "no-label-store": (lambda d: (d / "labels.sqlite").unlink(), [], "labels.sqlite is missing"),
    "foreign-label-store": (_foreign_store, [], "lacks 20 of the 20 labels"),
    "finished": (lambda d: None, [], "already finished"),
    "fixed-setting": (lambda d: None, ["--steps", "9000", "--set", "members=2"],
                      "cannot change members when resuming"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_resume_is_one_line_and_touches_nothing(case: str, finished_run: Path,
                                                    tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    damage, extra, message = BAD[case]
    run_dir = copy_run(finished_run, tmp_path / "run")
    damage(run_dir)
    before = snapshot(run_dir) if run_dir.exists() else None
    assert main(["train", "--resume", str(run_dir), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("prefdist: ") and err.count("\n") == 1, err
    assert message in err and "Traceback" not in err
    assert (snapshot(run_dir) if run_dir.exists() else None) == before


def test_train_without_preset_or_resume_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train"]) == 2
    assert "needs a PRESET" in capsys.readouterr().err
