"""Wiring the roles in one process: the paper's three processes, asynchronously.

RL runs on the calling thread; reward fitting runs continuously on a background thread and
publishes new r̂ weights, which the env worker picks up between rollouts (stale versions are
ignored). Queries are selected as the label schedule owes them and answered by the
in-process oracle through the same query queue a gRPC labeller would use. The only
deliberate wait is reward-model pretraining on the initial labels before RL starts.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prefdist.envs.tasks import TaskSpec, make_env, resolve_task
from prefdist.labels.oracle import SyntheticOracle
from prefdist.labels.store import LabelStore
from prefdist.queries.schedule import LabelSchedule
from prefdist.reward.model import RewardNetSpec
from prefdist.rl.train import RLPreset, default_preset
from prefdist.runtime.roles import (
    EnvWorker,
    LearnerRole,
    OracleLabeller,
    RewardModelRole,
    RewardRoleConfig,
)

FEEDBACK = ("oracle", "true-reward", "human")


@dataclass
class RunConfig:
    """Everything a run is decided by; stored as ``config.json`` in the run directory."""

    task: str = "pendulum"
    feedback: str = "oracle"
    seed: int = 0
    steps: int = 100_000
    labels: int = 200
    schedule: str = "anneal"  # "anneal" | "constant" | "offline"
    initial_fraction: float = 0.25
    pretrain_epochs: int = 50
    fit_epochs_per_round: float = 1.0
    # 0: fit continuously on a background thread (the paper's asynchronous processes).
    # N > 0: instead run N fit rounds after each policy update on the calling thread, which
    # makes a seeded run exactly reproducible and independent of machine load.
    fit_rounds_per_update: int = 0
    selection: str = "disagreement"
    members: int = 3
    log_every: int = 1
    task_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACK:
            raise ValueError(f"feedback must be one of {FEEDBACK}, got {self.feedback!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.labels < 2 and self.feedback == "oracle":
            raise ValueError(f"labels must be >= 2 with preference feedback, got {self.labels}")


def override(config: RunConfig, pairs: list[str]) -> RunConfig:
    """Apply ``key=value`` strings to ``config``, checking keys and types."""
    types = {f.name: f.type for f in fields(RunConfig)}
    changes: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep:
            raise ValueError(f"override {pair!r} is not key=value")
        if key.startswith("task."):
            changes.setdefault("task_overrides", dict(config.task_overrides))[key[5:]] = (
                json.loads(text) if text[:1] in "0123456789-[{tf\"n" else text)
            continue
        if key not in types:
            raise ValueError(f"unknown setting {key!r}; known: {', '.join(sorted(types))}, "
                             "or task.FIELD for the task")
        current = getattr(config, key)
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                value: Any = text.lower() in ("true", "1")
            elif isinstance(current, int):
                value = int(text)
            elif isinstance(current, float):
                value = float(text)
            else:
                value = text
        except ValueError:
            raise ValueError(f"setting {key!r} takes a {type(current).__name__}, got {text!r}"
                             ) from None
        changes[key] = value
    return replace(config, **changes)


def rl_preset_for(task: TaskSpec) -> RLPreset:
    """The learner's collection shape and settings, with the task's γ, λ and entropy bonus
    (the paper's 0.995 / 0.97 / 0.01 for MuJoCo, 0.001 for Swimmer)."""
    preset = default_preset(task.env_id, task.learner)
    learner = replace(preset.learner, gamma=task.gamma, gae_lambda=task.lam,
                      ent_coef=task.entropy_coef)
    return replace(preset, learner=learner)


def _mean(xs: list[float]) -> float:
    return float(np.mean(xs)) if xs else math.nan


class LocalRun:
    """A run in one process. ``run()`` returns the summary it writes to ``summary.json``."""

    def __init__(self, config: RunConfig, run_dir: Path,
                 progress: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.config = config
        self.run_dir = run_dir
        self.progress = progress
        self.task = resolve_task(config.task, **config.task_overrides)
        self.rl = rl_preset_for(self.task)

    def _prepare_dir(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        cfg_path = self.run_dir / "config.json"
        resolved = {"run": asdict(self.config), "task": {
            k: v for k, v in asdict(self.task).items()}, "rl": repr(self.rl)}
        if cfg_path.exists():
            raise FileExistsError(
                f"{self.run_dir} already holds a run; choose another --run-dir")
        cfg_path.write_text(json.dumps(resolved, indent=2, default=str))

    def run(self) -> dict[str, Any]:
        cfg = self.config
        torch.set_num_threads(1)
        self._prepare_dir()
        probe = make_env(self.task)
        obs_space, act_space = probe.observation_space, probe.action_space
        probe.close()
        preferences = cfg.feedback != "true-reward"
        spec = (RewardNetSpec(obs_space, act_space, members=cfg.members,
                              target_std=self.task.reward_std) if preferences else None)
        worker = EnvWorker(self.task, self.rl, spec, cfg.seed)
        learner = LearnerRole(obs_space, act_space, self.rl, cfg.seed)
        worker.set_policy_weights(learner.weights())
        store = LabelStore(self.run_dir / "labels.sqlite")
        role: RewardModelRole | None = None
        labeller: OracleLabeller | None = None
        stop = threading.Event()
        fitter_thread: threading.Thread | None = None
        metrics = (self.run_dir / "metrics.jsonl").open("a")
        start = time.perf_counter()
        returns: list[float] = []
        try:
            if preferences and spec is not None:
                schedule = LabelSchedule(budget=cfg.labels, total_steps=cfg.steps,
                                         mode=cfg.schedule,  # type: ignore[arg-type]
                                         initial_fraction=cfg.initial_fraction)
                role = RewardModelRole(spec, RewardRoleConfig(selection=cfg.selection),
                                       schedule, store, cfg.seed)
                labeller = OracleLabeller(role.queue, SyntheticOracle(seed=cfg.seed), store)
                # Initial labels come from the untrained policy; collect until the buffer has
                # enough distinct segments to pair, without training the policy.
                need = 2 * schedule.initial() + 2
                while len(role.buffer) < min(need, role.buffer.capacity):
                    role.add_segments(worker.rollout().segments)
                role.request_labels(0)
                labeller.drain()
                for _ in range(cfg.pretrain_epochs):
                    role.fit_round(cfg.fit_epochs_per_round)
                worker.set_reward_weights(role.weights())
                if cfg.fit_rounds_per_update == 0:
                    fitter_thread = threading.Thread(target=self._fit_forever, args=(role, stop),
                                                     daemon=True, name="reward-fit")
                    fitter_thread.start()
            steps_done = worker.total_steps
            rl_start_steps = steps_done
            rl_start = time.perf_counter()
            update = 0
            while worker.total_steps - rl_start_steps < cfg.steps:
                if role is not None:
                    worker.set_reward_weights(role.weights())
                rollout = worker.rollout()
                stats = learner.update(rollout.batch)
                worker.set_policy_weights(learner.weights())
                update += 1
                returns.extend(e.true_return for e in rollout.episodes)
                row: dict[str, Any] = {
                    "update": update,
                    "env_steps": worker.total_steps - rl_start_steps,
                    "wall_seconds": round(time.perf_counter() - start, 2),
                    "true_return": _mean([e.true_return for e in rollout.episodes]),
                    "policy_version": rollout.policy_version,
                    **{f"rl/{k}": v for k, v in stats.items()},
                }
                if role is not None and labeller is not None:
                    role.add_segments(rollout.segments)
                    role.request_labels(worker.total_steps - rl_start_steps)
                    labeller.drain()
                    for _ in range(cfg.fit_rounds_per_update):
                        role.fit_round(cfg.fit_epochs_per_round)
                    pred = rollout.batch.rewards.ravel()
                    true = rollout.true_rewards.ravel()
                    fit = role.last_fit
                    row.update({
                        "labels": role.labels,
                        "reward_version": rollout.reward_version,
                        "predicted_reward_mean": float(pred.mean()),
                        "reward_pearson": float(np.corrcoef(pred, true)[0, 1])
                        if pred.std() > 0 and true.std() > 0 else math.nan,
                        "heldout_accuracy": _mean([a for a in fit.val_accuracy
                                                   if not math.isnan(a)]) if fit else math.nan,
                        "val_train_loss_ratio": _mean([r for r in fit.loss_ratio
                                                       if not math.isnan(r)]) if fit else math.nan,
                        "l2": _mean(fit.l2) if fit else math.nan,
                        "fit_rounds": role.fitter.rounds,
                    })
                row["steps_per_second"] = round(
                    (worker.total_steps - rl_start_steps) / (time.perf_counter() - rl_start), 1)
                metrics.write(json.dumps(row, default=float) + "\n")
                metrics.flush()
                if self.progress is not None and update % cfg.log_every == 0:
                    self.progress(row)
            summary = {
                "task": self.task.name,
                "feedback": cfg.feedback,
                "seed": cfg.seed,
                "env_steps": worker.total_steps - rl_start_steps,
                "labels": role.labels if role else 0,
                "true_return_final": _mean(returns[-max(1, 4 * self.rl.n_envs):]),
                "heldout_accuracy": row.get("heldout_accuracy", math.nan),
                "reward_pearson": row.get("reward_pearson", math.nan),
                "wall_seconds": round(time.perf_counter() - start, 1),
                "steps_per_second": row["steps_per_second"],
            }
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            return summary
        finally:
            stop.set()
            if fitter_thread is not None:
                fitter_thread.join()
            metrics.close()
            worker.close()
            store.close()

    @staticmethod
    def _fit_forever(role: RewardModelRole, stop: threading.Event,
                     duty_cycle: float = 0.5) -> None:
        """Fit round after round, resting between rounds so that fitting takes at most
        ``duty_cycle`` of the wall clock: Python-side work holds the GIL, and on two cores
        an unthrottled fitter would starve env stepping."""
        while not stop.is_set():
            started = time.perf_counter()
            if role.fit_round() is None:
                stop.wait(0.05)
                continue
            busy = time.perf_counter() - started
            stop.wait(busy * (1.0 - duty_cycle) / duty_cycle)
