"""A short Atari run in local mode: the paper's Pong preset with the in-process oracle goes
through pretraining, labeling and A2C on the learned reward, and writes its run directory.
Too short to learn; tests/test_a2c.py shows A2C learning, tests/test_atari_wrappers.py the
env. The steps are few, the stack (16 envs, CNN policy, reward CNN) is the paper's."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from prefdist.labels.store import LabelStore
from prefdist.runtime.run import Run, RunConfig


@pytest.mark.slow
def test_a_short_pong_run_pretrains_labels_and_trains(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    config = RunConfig(task="pong", steps=400, labels=6, pretrain_epochs=2, seed=0)
    summary = Run(config, run_dir).run()
    assert summary["env_steps"] >= 400 and summary["labels"] == 6
    assert math.isnan(summary["true_return_final"])  # one endless game: no episode ends
    assert math.isfinite(summary["true_reward_per_step_final"])
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(math.isfinite(r["rl/policy_loss"]) for r in rows)
    assert all("true_reward_per_step" in r and "heldout_accuracy" in r for r in rows)
    for name in ("config.json", "checkpoint.pt", "summary.json", "labels.sqlite"):
        assert (run_dir / name).exists(), name
    with LabelStore(run_dir / "labels.sqlite") as store:
        assert store.comparison_count() == 6
        segment = store.get_segment(store.comparisons()[0].left_id)
    # The reward model trains on what the agent sees; clips can show the same frames.
    assert segment.obs.shape == (25, 4, 84, 84) and segment.acts.shape == (25,)
    assert segment.truth.render_state["frames"].shape == (25, 84, 84)
    # Each stack is the last one shifted by a frame, so the reward model's data keeps 28 of
    # the 100 frames (prefdist.reward.fitting.ComparisonDataset).
    assert np.array_equal(segment.obs[1:, :-1], segment.obs[:-1, 1:])
    # Evaluation plays whole games (they end there, unlike in training) and scores them.
    from prefdist.runtime.evaluate import evaluate

    result = evaluate(run_dir, episodes=1)
    assert -21 <= result.returns[0] <= 21 and result.returns[0] == int(result.returns[0])
    assert 0 < result.lengths[0] < 27_000
