"""The query queue, the roles, and an end-to-end run of the quick preset in one process."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import PENDULUM_ORACLE

from prefdist.envs.tasks import resolve_task
from prefdist.labels.store import LabelStore
from prefdist.reward.model import RewardNetSpec
from prefdist.rl.registry import default_preset
from prefdist.runtime.evaluate import random_policy_return
from prefdist.runtime.roles import EnvWorker
from prefdist.runtime.run import Run, RunConfig, override


def test_env_worker_rewards_the_learner_with_r_hat_only() -> None:
    task = resolve_task("pendulum")
    rl = default_preset(task.env_id, task.learner)
    probe = EnvWorker(task, rl, None, seed=0)
    obs_space, act_space = probe.envs[0].observation_space, probe.envs[0].action_space
    probe.close()
    worker = EnvWorker(task, rl, RewardNetSpec(obs_space, act_space), seed=0)
    rollout = worker.rollout()
    batch = rollout.batch
    assert worker.reward is not None
    clipped = np.clip(batch.actions, -2.0, 2.0)
    expected = worker.reward.predict(batch.obs.reshape(-1, 3), clipped.reshape(-1, 1))
    assert np.allclose(batch.rewards.ravel(), expected, atol=1e-5)
    assert not np.allclose(batch.rewards, rollout.true_rewards)
    assert rollout.segments and all(len(s) == task.segment_length for s in rollout.segments)
    worker.close()


def test_overrides_are_type_checked() -> None:
    config = override(RunConfig(), ["steps=5000", "selection=random", "task.segment_steps=10"])
    assert config.steps == 5000 and config.task_overrides == {"segment_steps": 10}
    with pytest.raises(ValueError, match="unknown setting 'stepz'"):
        override(RunConfig(), ["stepz=1"])
    with pytest.raises(ValueError, match="takes a int"):
        override(RunConfig(), ["steps=many"])
    with pytest.raises(ValueError, match="feedback must be one of"):
        RunConfig(feedback="crowd")


def test_envs_per_worker_sets_each_workers_envs(tmp_path: Path) -> None:
    # The paper's A2C batch is 16 envs x 5 steps: one worker of 16 by default, or (on a
    # cluster) 16 workers of 1 env each.
    assert Run(RunConfig(task="pong", feedback="true-reward"), tmp_path / "a").rl.n_envs == 16
    run = Run(RunConfig(task="pong", feedback="true-reward", workers=16, envs_per_worker=1),
              tmp_path / "b")
    assert run.rl.n_envs == 1 and run.rl.n_steps == 5
    with pytest.raises(ValueError, match="envs_per_worker must be >= 0"):
        RunConfig(envs_per_worker=-1)


def test_pendulum_learns_from_synthetic_preferences(
        pendulum_oracle_run: tuple[Path, dict[str, Any]]) -> None:
    """End to end in one process: pretraining, labeling, fitting and RL, with fit rounds
    interleaved deterministically so the figure does not depend on machine load (the run is
    conftest's, shared with tests/test_human_feedback.py)."""
    run_dir, summary = pendulum_oracle_run
    assert summary["labels"] == 100
    random_return = random_policy_return(resolve_task("pendulum"), episodes=8, seed=123)
    assert summary["true_return_final"] > random_return + 400, (summary, random_return)
    assert summary["heldout_accuracy"] > 0.75
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").open()]
    assert rows[-1]["env_steps"] >= 40_000 and not math.isnan(rows[-1]["reward_pearson"])
    assert (run_dir / "labels.sqlite").exists()
    with LabelStore(run_dir / "labels.sqlite") as store:
        assert store.comparison_count() == 100
    with pytest.raises(FileExistsError, match="already holds a run"):
        Run(RunConfig(**PENDULUM_ORACLE), run_dir).run()


def test_same_seed_gives_identical_updates_in_process(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Also: pretraining says how far it got (here after every round, the notices' pace
    turned to 0 s; they change nothing the runs compute)."""
    import prefdist.runtime.run as run_module

    config = RunConfig(task="pendulum", steps=3072, labels=20, pretrain_epochs=3,
                       fit_rounds_per_update=1)
    runs = []
    notices: list[str] = []
    for name in ("a", "b"):
        monkeypatch.setattr(run_module, "PRETRAIN_NOTICE_SECONDS", 0.0 if name == "a" else 1e9)
        Run(config, tmp_path / name, notice=notices.append).run()
        rows = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").open()]
        timing = ("second", "time/")  # wall-clock figures differ between any two runs
        runs.append([{k: v for k, v in row.items() if not any(t in k for t in timing)}
                     for row in rows])
    assert len(runs[0]) == 3 and runs[0] == runs[1]
    said = [n for n in notices if n.startswith("pretraining:")]
    assert [n.split(" on ")[0] for n in said] == ["pretraining: 1 of 3 rounds",
                                                  "pretraining: 2 of 3 rounds"]
    assert "held-out accuracy" in said[0]


def test_pretraining_fits_on_every_core_and_rl_keeps_one_thread(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """RL waits for pretraining, so its fit rounds may use every core; after them (and in
    the rounds that run beside RL) the role is back to its one thread."""
    import os

    import gymnasium as gym
    import torch

    from prefdist.queries.schedule import LabelSchedule
    from prefdist.runtime.reward_role import RewardModelRole, RewardRoleConfig

    spec = RewardNetSpec(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-2, 2, (1,)), members=3)
    role = RewardModelRole(spec, RewardRoleConfig(), LabelSchedule(budget=4, total_steps=100),
                           str(tmp_path / "l.sqlite"), seed=0)
    threads: list[int] = []
    monkeypatch.setattr(role.fitting, "fit_round",
                        lambda epochs: threads.append(torch.get_num_threads()))
    try:
        role.ingest([], 0, 2, 1.0, all_cores=True)
        assert threads == [len(os.sched_getaffinity(0))] * 2
        assert torch.get_num_threads() == 1
        role.ingest([], 0, 1, 1.0)
        assert threads[-1] == 1
    finally:
        role.close()
