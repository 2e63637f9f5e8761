"""The paper's ablations (Section 3.3) as one switch, ``--set ablation=NAME``: each changes
exactly the settings it stands for, and config.json records them."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pytest
from torch import nn

from prefdist.envs.tasks import make_env, resolve_task
from prefdist.reward.model import RewardModel
from prefdist.runtime.builder import (
    ABLATION_SETTINGS,
    ablated,
    fit_config,
    label_schedule,
    net_spec,
    resolved_config,
)
from prefdist.runtime.config import ABLATIONS, RunConfig, override
from prefdist.runtime.run import Run


def _built(ablation: str, *pairs: str, task: str = "half-cheetah") -> dict[str, Any]:
    """Everything a run's roles are built from, flattened to ``where.key: value``: the run
    settings, the task (as the env workers cut segments), the label schedule, the reward
    fit and the reward nets."""
    config = override(RunConfig(task=task, labels=700, steps=100_000),
                      [f"ablation={ablation}", *pairs])
    config = ablated(config, resolve_task(config.task, **config.task_overrides))
    spec = resolve_task(config.task, **config.task_overrides)
    env = make_env(spec)
    nets = net_spec(config, spec, env.observation_space, env.action_space)
    env.close()
    schedule = label_schedule(config, spec)
    parts = {
        "run": {k: v for k, v in asdict(config).items() if k != "ablation"},
        "task": {"segment_length": spec.segment_length},
        "schedule": {"initial": schedule.initial(), "mode": schedule.mode},
        "fit": asdict(fit_config(config, spec)),
        "nets": {"members": nets.members, "dropout": nets.dropout},
    }
    return {f"{where}.{k}": v for where, values in parts.items() for k, v in values.items()}


def _changes(ablation: str) -> dict[str, Any]:
    """What ``ablation`` changes against the full method, as ``where.key: new value``."""
    base, ablated_ = _built("none"), _built(ablation)
    assert base.keys() == ablated_.keys()
    return {k: v for k, v in ablated_.items() if base[k] != v}


def test_random_queries_only_selects_at_random() -> None:
    assert _changes("random-queries") == {"run.selection": "random"}


def test_no_ensemble_trains_one_member_and_selects_at_random() -> None:
    assert _changes("no-ensemble") == {"run.members": 1, "run.selection": "random",
                                       "nets.members": 1}


def test_no_online_queries_asks_the_whole_budget_before_rl() -> None:
    assert _changes("no-online-queries") == {"run.schedule": "offline",
                                             "schedule.mode": "offline",
                                             "schedule.initial": 700}


def test_no_regularization_drops_l2_and_keeps_dropout() -> None:
    assert _changes("no-regularization") == {"fit.adaptive_l2": False, "fit.l2": 0.0,
                                             "nets.dropout": 0.5}
    # The nets built from that spec really drop out (in training mode) and have no L2 term.
    config = ablated(RunConfig(task="half-cheetah", ablation="no-regularization"),
                     resolve_task("half-cheetah"))
    env = make_env(resolve_task("half-cheetah"))
    model = RewardModel(net_spec(config, resolve_task("half-cheetah"), env.observation_space,
                                 env.action_space), seed=0)
    env.close()
    rates = [m.p for m in model.nets.modules() if isinstance(m, nn.Dropout)]
    assert rates == [0.5]  # one module, applied after each hidden layer
    plain = RewardModel(net_spec(RunConfig(task="half-cheetah"), resolve_task("half-cheetah"),
                                 model.spec.obs_space, model.spec.act_space), seed=0)
    assert not any(isinstance(m, nn.Dropout) for m in plain.nets.modules())


def test_no_segments_cuts_one_step_segments() -> None:
    changes = _changes("no-segments")
    assert changes == {"run.task_overrides": {"segment_steps": 1}, "task.segment_length": 1}
    assert _built("none")["task.segment_length"] == 30  # 1.5 s at HalfCheetah's dt of 0.05 s


def test_target_regresses_on_segment_returns() -> None:
    assert _changes("target") == {"fit.objective": "target"}


def test_unknown_and_contradicting_ablations_are_refused() -> None:
    assert set(ABLATIONS) == set(ABLATION_SETTINGS)
    with pytest.raises(ValueError, match="ablation must be one of none, random-queries, "
                                         "no-ensemble, no-online-queries, no-regularization, "
                                         "no-segments, target; got 'no-l2'"):
        override(RunConfig(), ["ablation=no-l2"])
    with pytest.raises(ValueError, match="which members=5 contradicts"):
        _built("no-ensemble", "members=5")
    with pytest.raises(ValueError, match="which schedule='constant' contradicts"):
        _built("no-online-queries", "schedule=constant")
    with pytest.raises(ValueError, match=r"task\.segment_steps=5 contradicts"):
        _built("no-segments", "task.segment_steps=5")
    # Agreeing values are not contradictions.
    assert _built("random-queries", "selection=random")["run.selection"] == "random"
    with pytest.raises(ValueError, match="robotics tasks only"):
        ablated(RunConfig(task="pong", ablation="no-segments"), resolve_task("pong"))
    with pytest.raises(ValueError, match="only the synthetic oracle knows: it needs "
                                         "--feedback oracle, not human"):
        RunConfig(feedback="human", ablation="target")
    with pytest.raises(ValueError, match="true-reward has none"):
        RunConfig(feedback="true-reward", ablation="random-queries")


@pytest.mark.parametrize("ablation", [a for a in ABLATIONS if a != "none"])
def test_each_ablation_is_in_the_runs_resolved_config(tmp_path: Path, ablation: str) -> None:
    run = Run(override(RunConfig(task="half-cheetah"), [f"ablation={ablation}"]),
              tmp_path / ablation)
    resolved = json.loads(json.dumps(resolved_config(run.config, run.task, run.rl)))
    assert resolved["run"]["ablation"] == ablation
    settings = ABLATION_SETTINGS[ablation]
    for key, value in settings.run.items():
        assert resolved["run"][key] == value
    for key, value in settings.task.items():
        assert resolved["run"]["task_overrides"][key] == value
        assert resolved["task"][key] == value
    for key, value in settings.fit.items():
        assert resolved["fit"][key] == value
    for key, value in settings.nets.items():
        assert resolved["reward_nets"][key] == value
    # A resume rebuilds the same settings from what config.json holds.
    again = RunConfig(**resolved["run"])
    assert ablated(again, run.task) == again == run.config


def test_the_true_reward_baseline_of_trpo_tasks_has_no_entropy_bonus(tmp_path: Path) -> None:
    # Appendix A.1: the bonus is added "when learning from the reward predictor".
    def bonus(task: str, feedback: str) -> float:
        run = Run(RunConfig(task=task, feedback=feedback), tmp_path / f"{task}-{feedback}")
        return float(run.rl.learner.ent_coef)

    assert bonus("half-cheetah", "oracle") == 0.01 and bonus("swimmer", "oracle") == 0.001
    assert bonus("half-cheetah", "true-reward") == bonus("swimmer", "true-reward") == 0.0
    assert bonus("pong", "true-reward") == bonus("pong", "oracle") == 0.01  # A2C's standard
