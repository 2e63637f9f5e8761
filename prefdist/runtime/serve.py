"""``prefdist serve``: a run with no learner and no env workers of its own.

RL code outside the run (Stable-Baselines3, CleanRL, a plain Gymnasium loop, through
``prefdist.integrations.PreferenceEnv``) streams its segments in over ExperienceService
(:mod:`prefdist.services.experience`) and follows r̂ over RewardModelService. Everything
else is a preference run's, built by the same code as ``prefdist train``'s
(:mod:`prefdist.runtime.builder`): the reward-model role with its query source, label
store, continuous fitter, in-process oracle (oracle feedback) or clip renderer and labeler
token (human feedback), the services, tokens, the run directory and its checkpoints, so
``--resume`` works as it does for train.

The driver (:meth:`ServeRun._run`) never makes a client wait: chunks are taken in by the
services' thread whatever the driver does. About twice a second it reads the external env
steps (the chunk ledger's sum, durable) and:

1. until the buffer holds enough segments for the initial queries, does nothing more; then
   pretrains as ``prefdist train`` does (:meth:`Run._fit_initial`: the initial queries, the
   labels, ``pretrain_epochs`` fit rounds, then continuous fitting). Clients keep stepping
   on reward 0 until the first weights are published;
2. afterwards offers the queries the label schedule owes at those steps (the in-process
   oracle answers them at once) and writes a metrics row;
3. stops once the steps reach ``--steps`` (ExperienceService then refuses new chunks with
   FAILED_PRECONDITION), with a checkpoint, and keeps serving for
   ``finished_serve_seconds``.

A checkpoint is written every ``checkpoint_every`` metrics rows, at the end and on the first
SIGTERM or SIGINT.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from prefdist.core.calls import Handle, WorkerLost
from prefdist.queries.schedule import LabelSchedule
from prefdist.runtime.builder import (
    build_reward_role,
    fit_ratio,
    reward_net_spec,
    start_services,
)
from prefdist.runtime.checkpoint import FORMAT, global_rng_state, set_global_rng_state
from prefdist.runtime.config import RunConfig
from prefdist.runtime.metrics import MetricsLog
from prefdist.runtime.placement import Devices, Placement, current_node
from prefdist.runtime.reward_role import RewardModelRole
from prefdist.runtime.roles import RoleIdentity
from prefdist.runtime.run import Run
from prefdist.runtime.transfer import pretrains

__all__ = ["ServeRun"]

TICK_SECONDS = 0.5


class ServeRun(Run):
    """A :class:`Run` whose experience comes from outside (see the module docstring)."""

    command = "serve"
    serve_only = True

    def __init__(self, config: RunConfig, run_dir: Path | str, *args: Any, **kwargs: Any
                 ) -> None:
        super().__init__(replace(config, serve_only=True), run_dir, *args, **kwargs)
        self._schedule: LabelSchedule | None = None

    def _label_schedule(self) -> LabelSchedule | None:
        return self._schedule

    def _status(self, row: dict[str, Any], phase: str) -> dict[str, Any]:
        status = super()._status(row, phase)
        status.pop("policy_version", None)  # the policy is the client's
        return status

    def _run(self, placement: Placement) -> dict[str, Any]:
        cfg, resumed = self.config, self.resume_from
        reward, schedule = build_reward_role(cfg, self.task, reward_net_spec(cfg, self.task),
                                             placement, self.dir, self.devices or Devices(),
                                             None if resumed else self.init, self.notice)
        self._schedule = schedule
        identity = reward.ask(RoleIdentity.identity)
        metrics = MetricsLog(self.run_dir, purge_step=int(resumed["env_steps"]) + 1
                             if resumed else None)
        start = time.perf_counter() - (float(resumed["wall_seconds"]) if resumed else 0.0)
        update = int(resumed["update"]) if resumed else 0
        steps = int(resumed["env_steps"]) if resumed else 0
        # A run from a trained reward model (init_reward) does not pretrain.
        pretrained = (resumed is not None and not resumed.get("pretraining")) or (
            resumed is None and not pretrains(cfg))
        row: dict[str, Any] = {}

        def checkpoint(pretraining: bool = False) -> None:
            self._save(reward, update, steps, time.perf_counter() - start, pretraining)

        hangup = contextlib.ExitStack()
        try:
            if resumed is not None:
                self.labels_after_checkpoint = int(reward.ask(RewardModelRole.load_state_dict,
                                                              resumed["reward"]))
                set_global_rng_state(resumed.get("rng"))
            self.services = start_services(
                cfg, self.task, placement, self.dir, reward, self.tokens,
                self._status({"env_steps": steps}, "training" if pretrained else "pretraining"),
                identity["node"], self.notice)
            hangup.enter_context(self._tokens_reread_on_sighup(reward))
            if resumed is None:
                checkpoint(pretraining=not pretrained)
            if pretrained and cfg.fit_rounds_per_update == 0:
                reward.ask(RewardModelRole.start_fitting, fit_ratio(cfg, self.task), steps)
            first_steps, first_time, saved_update = steps, time.perf_counter(), update
            need = 2 * schedule.initial() + 2  # segments the initial queries are drawn from
            said_waiting = False
            logged = -1  # the env steps of the latest metrics row
            while not self.stopping:
                experience = reward.ask(RewardModelRole.experience_status)
                steps = int(experience["external_env_steps"])
                if not pretrained:
                    if experience["segments_buffered"] >= need:
                        self.notice(f"pretraining on {experience['segments_buffered']} "
                                    f"segments of {steps} external env steps")
                        self._fit_initial(reward, steps)
                        if self.stopping:  # its checkpoint redoes pretraining
                            break
                        pretrained = True
                        checkpoint()
                        saved_update = update
                    elif not said_waiting:
                        said_waiting = True
                        self.notice(f"waiting for experience: pretraining starts once {need} "
                                    "segments have come in")
                elif steps != logged:
                    logged = steps
                    update += 1
                    status = reward.ask(RewardModelRole.ingest, [], steps,
                                        cfg.fit_rounds_per_update, cfg.fit_epochs_per_round,
                                        self._status({**row, "env_steps": steps}, "training"),
                                        cfg.await_labels)
                    now = time.perf_counter()
                    row = {"update": update, "env_steps": steps,
                           "wall_seconds": round(now - start, 2),
                           "steps_per_second": round((steps - first_steps)
                                                     / max(now - first_time, 1e-9), 1),
                           **status, **experience,
                           "reward_pearson": reward.ask(RewardModelRole.reward_pearson)}
                    metrics.write(row)
                    if self.progress is not None:
                        self.progress(row)
                    if cfg.checkpoint_every and update % cfg.checkpoint_every == 0:
                        checkpoint()
                        saved_update = update
                # At the budget: once its last row is written (or with too few segments
                # ever to pretrain on).
                if steps >= cfg.steps and (logged == steps or not pretrained):
                    break
                self.signals.event.wait(TICK_SECONDS)
            if self.stopping:
                reward.ask(RewardModelRole.finish, True)  # no fitting, leases or experience
            # Chunks taken in since the last tick count (intake has ended, or the budget is
            # reached).
            steps = int(reward.ask(RewardModelRole.experience_status)["external_env_steps"])
            if update != saved_update or self.stopping or not pretrained:
                checkpoint(pretraining=not pretrained)
            if self.stopping:
                self._interrupted(f"{steps} of {cfg.steps} steps")
            summary = self._summary(row, placement, identity, time.perf_counter() - start)
            self.dir.write_summary(summary)
            reward.ask(RewardModelRole.report, self._status(row, "finished"))
            reward.ask(RewardModelRole.finish)
            if cfg.finished_serve_seconds:
                self._linger(cfg.finished_serve_seconds)
            return summary
        finally:
            hangup.close()
            metrics.close()
            with contextlib.suppress(WorkerLost):
                reward.ask(RewardModelRole.close)
            if self.services is not None:
                self.dir.clear_services()

    def _summary(self, row: dict[str, Any], placement: Placement, identity: dict[str, Any],
                 wall: float) -> dict[str, Any]:
        cfg = self.config
        return {
            "task": self.task.name, "feedback": cfg.feedback, "placement": placement.name,
            "serve_only": True, "seed": cfg.seed, "env_steps": row.get("env_steps", 0),
            "labels": row.get("labels", 0),
            "heldout_accuracy": row.get("heldout_accuracy", math.nan),
            "reward_pearson": row.get("reward_pearson", math.nan),
            "reward_version": row.get("reward_version", 0),
            "external_chunks": row.get("external_chunks", 0),
            "wall_seconds": round(wall, 1),
            "steps_per_second": row.get("steps_per_second", math.nan),
            "role_nodes": {"driver": current_node(), "reward_model": identity["node"]},
            "role_devices": {"reward_model": identity.get("device", "cpu")},
        }

    def _save(self, reward: Handle[RewardModelRole], update: int, steps: int,
              wall_seconds: float, pretraining: bool = False) -> None:
        """The checkpoint (:mod:`prefdist.runtime.checkpoint`'s layout, with no policy or
        learner)."""
        self.dir.save_checkpoint({
            "format": FORMAT, "config": asdict(self.config), "update": update,
            "env_steps": steps, "wall_seconds": round(wall_seconds, 2), "returns": [],
            "worker_restarts": 0, "policy": None, "learner": None,
            "reward": reward.ask(RewardModelRole.state_dict), "rng": global_rng_state(),
            "pretraining": pretraining,
        })
