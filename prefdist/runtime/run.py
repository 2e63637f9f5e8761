"""A training run: the paper's three processes wired together, in one placement or another.

The driver loop below is written once against role handles (see
:mod:`prefdist.runtime.placement`), so one process and a Ray cluster run the same code:

1. RL: every env worker loads the newest policy and r̂ weights and rolls out (in parallel
   under Ray); the learner updates on the joined batch, whose rewards are r̂ only.
2. Queries: new segments go to the reward model, which offers the pairs its members disagree
   on most as the label schedule owes them; the in-process oracle answers them through the
   same queue a gRPC labeller would use.
3. Reward fitting: the reward model fits continuously on its own thread and publishes new
   normalised weights (receivers ignore stale versions).

The only deliberate wait is reward-model pretraining on the initial labels before RL starts.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prefdist.envs.tasks import TaskSpec, make_env, resolve_task
from prefdist.labels.oracle import SyntheticOracle
from prefdist.queries.schedule import LabelSchedule
from prefdist.reward.model import RewardNetSpec
from prefdist.rl.buffers import concat_batches
from prefdist.rl.train import RLPreset, default_preset
from prefdist.runtime.placement import LocalPlacement, Placement, RayPlacement, WorkerLost
from prefdist.runtime.roles import EnvWorker, LearnerRole, RewardModelRole, RewardRoleConfig

FEEDBACK = ("oracle", "true-reward", "human")
PLACEMENTS = ("local", "ray")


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
    # 0: fit continuously on the reward model's own thread (the paper's asynchronous
    # processes). N > 0: instead run N fit rounds after each policy update, which makes a
    # seeded run exactly reproducible and independent of machine load.
    fit_rounds_per_update: int = 0
    selection: str = "disagreement"
    members: int = 3
    placement: str = "local"  # "local": one process; "ray": roles as Ray actors
    address: str = ""  # Ray cluster to join ("auto", HOST:PORT, ray://...); "" starts one
    workers: int = 1
    worker_cpus: float = 1.0
    task_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACK:
            raise ValueError(f"feedback must be one of {FEEDBACK}, got {self.feedback!r}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.labels < 2 and self.feedback == "oracle":
            raise ValueError(f"labels must be >= 2 with preference feedback, got {self.labels}")


def override(config: RunConfig, pairs: list[str]) -> RunConfig:
    """Apply ``key=value`` strings to ``config``, checking keys and types."""
    known = {f.name for f in fields(RunConfig)}
    changes: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep:
            raise ValueError(f"override {pair!r} is not key=value")
        if key.startswith("task."):
            try:
                value: Any = json.loads(text)
            except json.JSONDecodeError:
                value = text
            changes.setdefault("task_overrides", dict(config.task_overrides))[key[5:]] = value
            continue
        if key not in known or key == "task_overrides":
            raise ValueError(f"unknown setting {key!r}; known: {', '.join(sorted(known))}, "
                             "or task.FIELD for the task")
        current = getattr(config, key)
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                value = text.lower() in ("true", "1")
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


def make_placement(config: RunConfig) -> Placement:
    if config.placement == "ray" or config.address:
        return RayPlacement(config.address or None, worker_cpus=config.worker_cpus)
    return LocalPlacement()


def _mean(xs: list[float]) -> float:
    return float(np.mean(xs)) if xs else math.nan


class Run:
    """One training run. ``run()`` returns the summary it writes to ``summary.json``."""

    def __init__(self, config: RunConfig, run_dir: Path,
                 progress: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.task = resolve_task(config.task, **config.task_overrides)
        self.rl = rl_preset_for(self.task)
        self.worker_identities: list[dict[str, Any]] = []
        self.worker_restarts = 0

    def _prepare_dir(self) -> None:
        cfg_path = self.run_dir / "config.json"
        if cfg_path.exists():
            raise FileExistsError(f"{self.run_dir} already holds a run; choose another --run-dir")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        resolved = {"run": asdict(self.config), "task": asdict(self.task), "rl": repr(self.rl)}
        cfg_path.write_text(json.dumps(resolved, indent=2, default=str))

    def run(self) -> dict[str, Any]:
        cfg = self.config
        torch.set_num_threads(1)
        placement = make_placement(cfg)  # before touching disk: an unreachable cluster fails
        try:
            if isinstance(placement, RayPlacement):
                placement.check_capacity(cfg.workers)
            self._prepare_dir()
            return self._run(placement)
        finally:
            placement.shutdown()

    def _run(self, placement: Placement) -> dict[str, Any]:
        cfg = self.config
        probe = make_env(self.task)
        obs_space, act_space = probe.observation_space, probe.action_space
        probe.close()
        preferences = cfg.feedback != "true-reward"
        spec = (RewardNetSpec(obs_space, act_space, members=cfg.members,
                              target_std=self.task.reward_std) if preferences else None)
        workers = [placement.spawn(EnvWorker, self.task, self.rl, spec, cfg.seed, i,
                                   kind="worker") for i in range(cfg.workers)]
        learner = placement.spawn(LearnerRole, obs_space, act_space, self.rl, cfg.seed)
        role = None
        if preferences:
            schedule = LabelSchedule(budget=cfg.labels, total_steps=cfg.steps,
                                     mode=cfg.schedule,  # type: ignore[arg-type]
                                     initial_fraction=cfg.initial_fraction)
            role = placement.spawn(
                RewardModelRole, spec, RewardRoleConfig(selection=cfg.selection), schedule,
                str(self.run_dir / "labels.sqlite"), cfg.seed, SyntheticOracle(seed=cfg.seed))
        self.worker_identities = placement.get([w.call("identity") for w in workers])
        metrics = (self.run_dir / "metrics.jsonl").open("a")
        start = time.perf_counter()
        returns: list[float] = []
        row: dict[str, Any] = {}
        try:
            policy_weights = placement.get([learner.call("weights")])[0]
            reward_weights = None
            if role is not None:
                reward_weights = self._pretrain(placement, workers, role, policy_weights)
            steps = 0
            update = 0
            rl_start = time.perf_counter()
            while steps < cfg.steps:
                if role is not None:
                    reward_weights = placement.get([role.call("weights")])[0]
                rollouts = self._gather(placement, workers, "sync_and_rollout",
                                        policy_weights, reward_weights)
                batch = concat_batches([r.batch for r in rollouts])
                stats = placement.get([learner.call("update", batch)])[0]
                policy_weights = placement.get([learner.call("weights")])[0]
                steps += batch.n_steps * batch.n_envs
                update += 1
                episodes = [e.true_return for r in rollouts for e in r.episodes]
                returns.extend(episodes)
                row = {
                    "update": update,
                    "env_steps": steps,
                    "wall_seconds": round(time.perf_counter() - start, 2),
                    "true_return": _mean(episodes),
                    "policy_version": min(r.policy_version for r in rollouts),
                    "worker_restarts": self.worker_restarts,
                    **{f"rl/{k}": v for k, v in stats.items()},
                }
                if role is not None:
                    segments = [s for r in rollouts for s in r.segments]
                    status = placement.get([role.call(
                        "ingest", segments, steps, cfg.fit_rounds_per_update,
                        cfg.fit_epochs_per_round)])[0]
                    pred = batch.rewards.ravel()
                    true = np.concatenate([r.true_rewards for r in rollouts], axis=1).ravel()
                    row.update(status)
                    row["reward_version_used"] = min(r.reward_version for r in rollouts)
                    row["predicted_reward_mean"] = float(pred.mean())
                    row["reward_pearson"] = (float(np.corrcoef(pred, true)[0, 1])
                                             if pred.std() > 0 and true.std() > 0 else math.nan)
                row["steps_per_second"] = round(steps / (time.perf_counter() - rl_start), 1)
                metrics.write(json.dumps(row, default=float) + "\n")
                metrics.flush()
                if self.progress is not None:
                    self.progress(row)
            summary = {
                "task": self.task.name,
                "feedback": cfg.feedback,
                "placement": placement.name,
                "workers": cfg.workers,
                "seed": cfg.seed,
                "env_steps": steps,
                "labels": row.get("labels", 0),
                "true_return_final": _mean(returns[-max(1, 16):]),
                "heldout_accuracy": row.get("heldout_accuracy", math.nan),
                "reward_pearson": row.get("reward_pearson", math.nan),
                "wall_seconds": round(time.perf_counter() - start, 1),
                "steps_per_second": row.get("steps_per_second", math.nan),
                "worker_restarts": self.worker_restarts,
                "worker_nodes": sorted({w["node"] for w in self.worker_identities}),
            }
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            return summary
        finally:
            metrics.close()
            if role is not None:
                placement.get([role.call("close")])
            placement.get([w.call("close") for w in workers])

    def _pretrain(self, placement: Placement, workers: list[Any], role: Any,
                  policy_weights: dict[str, Any]) -> dict[str, Any]:
        """Label segments of the untrained policy and fit on them before RL starts."""
        cfg = self.config
        need = 2 * LabelSchedule(cfg.labels, cfg.steps, initial_fraction=cfg.initial_fraction
                                 ).initial() + 2
        have = 0
        while have < need:
            rollouts = self._gather(placement, workers, "sync_and_rollout", policy_weights, None)
            segments = [s for r in rollouts for s in r.segments]
            placement.get([role.call("add_segments", segments)])
            have += len(segments)
        placement.get([role.call("ingest", [], 0, cfg.pretrain_epochs,
                                 cfg.fit_epochs_per_round)])
        if cfg.fit_rounds_per_update == 0:
            placement.get([role.call("start_fitting")])
        return placement.get([role.call("weights")])[0]

    def _gather(self, placement: Placement, workers: list[Any], method: str,
                *args: Any) -> list[Any]:
        """One call on every worker, in parallel; a worker whose process died is restarted
        by its placement and asked again (it rejoins with the weights in ``args``)."""
        futures = [w.call(method, *args) for w in workers]
        results = []
        for i, future in enumerate(futures):
            for attempt in range(5):
                try:
                    results.append(placement.get([future])[0])
                    break
                except WorkerLost:
                    self.worker_restarts += 1
                    if attempt == 4:
                        raise
                    time.sleep(0.5)
                    future = workers[i].call(method, *args)
        return results
