"""A run directory written before the runtime redesign (commit cbb4a74) resumes after it.

``fixtures/run-cbb4a74`` is a tiny finished Pendulum run (oracle feedback, 20 labels, a
served API with its tokens.json) written by that commit. Its fit is paced by policy updates
(``fit_rounds_per_update=1``), so a resume is exactly reproducible: the figures below are what
that commit printed when it resumed the same directory with the same settings.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from prefdist.cli import main

FIXTURE = Path(__file__).parent / "fixtures" / "run-cbb4a74"

# `prefdist train --resume DIR --set steps=6144 --set labels=30` at cbb4a74.
EXPECTED = {"env_steps": 6144, "labels": 30, "true_return_final": -1183.0301441701054,
            "true_reward_per_step_final": -5.771349747975667,
            "heldout_accuracy": 0.7285353541374207, "reward_pearson": 0.5198520133526704}


@pytest.mark.slow
def test_run_dir_from_before_the_redesign_resumes_with_the_same_figures(
        tmp_path: Path) -> None:
    run_dir = shutil.copytree(FIXTURE, tmp_path / "run")
    # The figures are the CPU's: on a machine with a GPU, "auto" (the devices' default, which
    # the old run's settings get) would compute elsewhere, within float tolerance only.
    assert main(["train", "--resume", str(run_dir), "--set", "steps=6144",
                 "--set", "labels=30", "--set", "learner_device=cpu",
                 "--set", "reward_device=cpu"]) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    for key, value in EXPECTED.items():
        assert summary[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").open()]
    assert [r["update"] for r in rows] == [1, 2, 3, 4, 5, 6]
    # The labels the old run stored are all still there, and 10 more were added.
    config = json.loads((run_dir / "config.json").read_text())
    assert config["resumes"][-1]["changes"] == {"steps": 6144, "labels": 30,
                                                "learner_device": "cpu", "reward_device": "cpu"}
