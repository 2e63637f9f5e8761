"""A training run: the paper's three processes wired together, in one placement or another.

:mod:`prefdist.runtime.builder` makes the roles for the run's placement; the loop below is
written once against their handles, so one process and a Ray cluster run the same code:

1. RL: every env worker loads the newest policy and r̂ weights and rolls out (in parallel
   under Ray); the learner updates on the joined batch, whose rewards are r̂ only.
2. Queries: new segments go to the reward model, which offers the pairs its members disagree
   on most as the label schedule owes them; the in-process oracle answers them through the
   same queue a gRPC labeler would use.
3. Reward fitting: the reward model fits continuously on its own thread and publishes new
   normalised weights (receivers ignore stale versions).

The only deliberate wait is reward-model pretraining on the initial labels before RL starts.
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from prefdist.core.calls import Handle, WorkerLost
from prefdist.core.memory import reuse_freed_memory
from prefdist.envs.tasks import resolve_task
from prefdist.queries.schedule import LabelSchedule
from prefdist.rl.buffers import concat_batches
from prefdist.runtime.builder import (
    Roles,
    ablated,
    build_roles,
    check_init_sources,
    fit_ratio,
    learner_preset,
    make_placement,
    render_workers,
    resolved_config,
    start_services,
)
from prefdist.runtime.checkpoint import FORMAT, global_rng_state, set_global_rng_state
from prefdist.runtime.config import RESUME_SETTINGS, RunConfig, override, upgrade_settings
from prefdist.runtime.metrics import RATE_WINDOW_STEPS, MetricsLog, run_summary, update_row
from prefdist.runtime.placement import Devices, Placement
from prefdist.runtime.reward_role import RewardModelRole
from prefdist.runtime.roles import LearnerRole
from prefdist.runtime.run_dir import CHECKPOINT_FILE, CONFIG_FILE, RunDir
from prefdist.runtime.signals import GracefulStop, exit_status
from prefdist.runtime.transfer import InitSources, pretrains
from prefdist.services.auth import TokenChanges, TokenFileReloader, TokenTable, reload_on_sighup

__all__ = ["Run", "RunConfig", "RunStopped", "override"]


class RunStopped(RuntimeError):
    """A role the run cannot go on without was lost (its process or node died); the run
    directory holds what a ``--resume`` needs."""


# A line at most this often while pretraining fits (see Run._pretrain).
PRETRAIN_NOTICE_SECONDS = 30.0


class RunInterrupted(RuntimeError):
    """The run stopped when asked to (:meth:`Run.request_stop`, or the first SIGTERM or
    SIGINT under :class:`GracefulStop`): after the update in progress it wrote a
    checkpoint, closed its roles, services and stores, and can be resumed.
    ``status``: the exit status a command reports for it (128 + the signal)."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


class Run:
    """One training run. ``run()`` returns the summary it writes to ``summary.json``;
    :meth:`request_stop` (from any thread) makes it stop at its next safe point, with a
    checkpoint, and raise :class:`RunInterrupted`."""

    # Which command runs such runs, and resumes them (prefdist.runtime.serve.ServeRun: a
    # run with no learner of its own, `prefdist serve`).
    command = "train"
    serve_only = False

    def __init__(self, config: RunConfig, run_dir: Path | str,
                 progress: Callable[[dict[str, Any]], None] | None = None,
                 notice: Callable[[str], None] | None = None) -> None:
        # The ablation's settings, applied before anything reads them (see builder.ablated).
        config = ablated(config, resolve_task(config.task, **config.task_overrides))
        self.config = config
        self.dir = RunDir(run_dir)
        self.run_dir = self.dir.path
        self.progress = progress
        self.notice = notice or (lambda message: None)
        self.started_at = time.time()
        self.services: dict[str, Any] | None = None  # address and tokens, once serving
        # A broken token file fails here, before anything starts.
        self.tokens = TokenTable.from_file(config.tokens_file) if config.tokens_file else None
        self.task = resolve_task(config.task, **config.task_overrides)
        self.rl = learner_preset(config, self.task)
        self.roles: Roles | None = None
        self.devices: Devices | None = None  # where the roles compute, once placed
        # The checkpoint this run continues from (see :meth:`resume`), or None.
        self.resume_from: dict[str, Any] | None = None
        self.labels_after_checkpoint = 0  # stored labels a resume found beyond its checkpoint
        self.init: InitSources | None = None  # init_labels / init_reward, once checked
        # How a stop is asked for; the CLI enters it, so SIGTERM and SIGINT ask (see
        # prefdist.runtime.signals). Not entered, only request_stop() asks.
        self.signals = GracefulStop(self._stop_asked)

    def request_stop(self) -> None:
        """Stop at the next safe point: after the update in progress (a checkpoint is
        written), between pretraining's fit rounds, or at once while serving a finished
        run. Safe to call from any thread or a signal handler."""
        self.signals.request()

    @property
    def stopping(self) -> bool:
        return self.signals.requested

    def _stop_asked(self, signum: int) -> None:
        self.notice(f"{signal.Signals(signum).name}: stopping after the current update, with "
                    "a checkpoint (send it again to stop at once)")

    @property
    def worker_identities(self) -> list[dict[str, Any]]:
        return self.roles.workers.identities if self.roles else []

    @property
    def role_identities(self) -> dict[str, dict[str, Any]]:
        return self.roles.identities if self.roles else {}

    @classmethod
    def resume(cls, run_dir: Path | str, changes: list[str] | None = None,
               progress: Callable[[dict[str, Any]], None] | None = None,
               notice: Callable[[str], None] | None = None) -> Run:
        """The run in ``run_dir``, to continue from its latest checkpoint when :meth:`run`
        is called. ``changes`` are ``key=value`` overrides, limited to :data:`RESUME_SETTINGS`
        (e.g. ``steps=...`` to train a finished run further). Every problem (no such
        directory, no or corrupt checkpoint, a foreign label store, a finished run) is a
        ValueError saying what to do, raised before anything on disk is touched."""
        settings, state = RunDir(run_dir).read_resumable()
        try:
            config = RunConfig(**upgrade_settings(settings))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{Path(run_dir) / CONFIG_FILE} holds settings this prefdist "
                             f"cannot use ({e}); use the prefdist version that wrote it") from None
        current, saved = asdict(config), upgrade_settings(state["config"])
        differs = [k for k in current if k not in RESUME_SETTINGS and saved.get(k) != current[k]]
        if differs:
            raise ValueError(f"{Path(run_dir) / CONFIG_FILE} and {CHECKPOINT_FILE} disagree on "
                             f"{', '.join(differs)}; restore config.json to the run's settings")
        if config.serve_only != cls.serve_only:
            other = "serve" if config.serve_only else "train"
            raise ValueError(f"{run_dir} is a `prefdist {other}` run; continue it with "
                             f"prefdist {other} --resume {run_dir}")
        changed = override(config, list(changes or []))
        fixed = [k for k, v in asdict(changed).items() if k not in RESUME_SETTINGS
                 and v != current[k]]
        if fixed:
            raise ValueError(f"cannot change {', '.join(fixed)} when resuming: the checkpoint's "
                             "state depends on it. A resume may change "
                             f"{', '.join(RESUME_SETTINGS)}; for other settings start a new run")
        done = int(state["env_steps"])
        if done >= changed.steps:
            raise ValueError(f"{run_dir} already finished ({done} of {changed.steps} steps); to "
                             f"train on, resume with a larger target, e.g. --set steps={2 * done}")
        run = cls(changed, run_dir, progress, notice)
        run.resume_from = state
        return run

    def run(self) -> dict[str, Any]:
        cfg = self.config
        torch.set_num_threads(1)
        reuse_freed_memory()
        placement = make_placement(cfg)  # before touching disk: an unreachable cluster fails
        self.signals.reassert()  # Ray's start-up may have replaced the handlers
        try:
            # So does a device setting this machine (or cluster) cannot meet.
            self.devices = placement.place_devices(
                cfg.learner_device,
                cfg.reward_device if cfg.feedback != "true-reward" else None,
                cfg.worker_device,
                other_gpus=cfg.workers * cfg.worker_gpus + render_workers(cfg) * cfg.render_gpus)
            placement.check_capacity(cfg.workers, render_workers(cfg), cfg.render_gpus)
            if cfg.amp != "off" and not self.devices.gpu_roles:
                self.notice(f"amp={cfg.amp} has no effect here: the learner and the reward "
                            "model compute on the CPU, in float32")
            # The services listen in the reward model's process, on this (the driver's) node;
            # through Ray Client the driver is elsewhere and serving itself will say.
            if cfg.serves and not cfg.address.startswith("ray://"):
                cfg.server_config().check_port_free()
            if self.resume_from is None:
                # An export or reward model that does not fit the run: no run directory.
                self.init = check_init_sources(cfg, self.task)
                self.dir.create(resolved_config(cfg, self.task, self.rl))
            else:
                self.dir.prepare_resume(self.resume_from, asdict(cfg))
            try:
                return self._run(placement)
            except WorkerLost as e:  # the learner or reward model, or every env worker
                has = self.dir.checkpoint.exists()
                raise RunStopped(
                    f"the run stopped: {e}. {self.run_dir} keeps every acknowledged label"
                    + (f" and its last checkpoint: continue with prefdist {self.command} "
                       f"--resume {self.run_dir}" if has else
                       " (no checkpoint yet: start the run again)")) from None
        finally:
            placement.shutdown()

    def _run(self, placement: Placement) -> dict[str, Any]:
        cfg, resumed = self.config, self.resume_from
        roles = self.roles = build_roles(cfg, self.task, self.rl, placement, self.dir, resumed,
                                         self.notice, self.devices, self.init)
        self.signals.reassert()  # so may the roles' libraries (SDL, renderers)
        learner, reward = roles.learner, roles.reward
        # On a resume TensorBoard hides what the dead run logged past the checkpoint, as
        # prepare_resume did for metrics.jsonl.
        metrics = MetricsLog(self.run_dir, purge_step=int(resumed["env_steps"]) + 1
                             if resumed else None)
        # A resumed run's clock goes on from the checkpoint's (time spent dead not counted).
        start = time.perf_counter() - (float(resumed["wall_seconds"]) if resumed else 0.0)
        returns: list[float] = list(resumed["returns"]) if resumed else []
        steps = int(resumed["env_steps"]) if resumed else 0
        update = int(resumed["update"]) if resumed else 0
        row: dict[str, Any] = {}

        def checkpoint(policy: dict[str, Any], pretraining: bool = False) -> None:
            self._checkpoint(roles, update, steps, returns, policy,
                             time.perf_counter() - start, pretraining)

        hangup = contextlib.ExitStack()
        try:
            if resumed is not None:
                self._restore(roles)
            if reward is not None and cfg.serves:
                self.services = start_services(
                    cfg, self.task, placement, self.dir, reward, self.tokens,
                    self._status({"env_steps": steps}, "training" if resumed else "pretraining"),
                    roles.identities["reward_model"]["node"], self.notice)
                hangup.enter_context(self._tokens_reread_on_sighup(reward))
            policy = learner.ask(LearnerRole.weights)
            if reward is not None and pretrains(cfg) and (resumed is None
                                                          or resumed.get("pretraining")):
                if resumed is None:
                    # A run lost while pretraining resumes from here with the labels stored
                    # so far (the initial labels are the costliest to redo) and asks only
                    # for the rest.
                    checkpoint(policy, pretraining=True)
                self._pretrain(roles, policy, steps)
                if self.stopping:  # its checkpoint redoes pretraining on the stored labels
                    self._interrupted("pretraining")
                checkpoint(policy)
            elif reward is not None and cfg.fit_rounds_per_update == 0:
                reward.ask(RewardModelRole.start_fitting, fit_ratio(cfg, self.task), steps)
            first_steps, saved_update = steps, update
            rl_start = time.perf_counter()
            rates: deque[float] = deque(maxlen=max(1, int(RATE_WINDOW_STEPS // max(
                1, cfg.workers * self.rl.n_envs * self.rl.n_steps))))
            while steps < cfg.steps and not self.stopping:
                # 1. RL: roll out with the newest weights; the learner sees r̂ only.
                reward_weights = reward.ask(RewardModelRole.weights) if reward else None
                gather_started = time.perf_counter()
                rollouts = roles.workers.rollout(policy, reward_weights)
                gathered = time.perf_counter()
                batch = concat_batches([r.batch for r in rollouts])
                stats = learner.ask(LearnerRole.update, batch)
                policy = learner.ask(LearnerRole.weights)
                updated = time.perf_counter()
                steps += batch.n_steps * batch.n_envs
                update += 1
                returns.extend(e.true_return for r in rollouts for e in r.episodes)
                row = update_row(update, steps, rollouts, batch, stats, {
                    "wall": updated - start, "gather": gathered - gather_started,
                    "update": updated - gathered,
                    "steps_per_second": (steps - first_steps) / (updated - rl_start)},
                    roles.workers.restarts, roles.workers.live)
                rates.append(row["true_reward_per_step"])
                # 2. and 3.: new segments become queries; labels arrive; r̂ is refitted.
                if reward is not None:
                    row.update(reward.ask(
                        RewardModelRole.ingest, [s for r in rollouts for s in r.segments],
                        steps, cfg.fit_rounds_per_update, cfg.fit_epochs_per_round,
                        self._status(row, "training") if cfg.serves else None,
                        cfg.await_labels))
                    row["time/ingest"] = round(time.perf_counter() - updated, 4)
                metrics.write(row)
                if self.progress is not None:
                    self.progress(row)
                if cfg.checkpoint_every and update % cfg.checkpoint_every == 0:
                    checkpoint(policy)
                    saved_update = update
            if self.stopping and reward is not None:
                reward.ask(RewardModelRole.finish, True)  # no more fitting or leases
            if update != saved_update:  # always one at the end
                checkpoint(policy)
            if self.stopping:
                self._interrupted(f"{steps} of {cfg.steps} steps")
            summary = run_summary(cfg, self.task.name, placement.name, roles.workers,
                                  roles.identities, row, returns, rates,
                                  time.perf_counter() - start)
            self.dir.write_summary(summary)
            if reward is not None and cfg.serves:
                reward.ask(RewardModelRole.report, self._status(row, "finished"))
                if cfg.finished_serve_seconds:
                    reward.ask(RewardModelRole.finish)
                    self._linger(cfg.finished_serve_seconds)
            return summary
        finally:
            hangup.close()
            metrics.close()
            roles.close()
            if self.services is not None:
                self.dir.clear_services()

    @contextlib.contextmanager
    def _tokens_reread_on_sighup(self, reward: Handle[RewardModelRole]) -> Iterator[None]:
        """Meanwhile SIGHUP rereads the run's token file into its services (edit it, then
        ``kill -HUP <pid>``): added tokens work at once, revoked ones are refused and their
        open streams end. A file that does not parse changes nothing (the notice says why).
        Tokens from $PREFDIST_TOKENS have no file to reread."""
        where = str((self.services or {}).get("tokens", ""))
        if not where or where.startswith("$"):
            yield
            return

        def apply(table: TokenTable) -> TokenChanges:
            return reward.ask(RewardModelRole.update_tokens, table)

        reloader = TokenFileReloader(where, apply, self.notice)
        try:
            with reload_on_sighup(reloader):
                yield
        finally:
            reloader.close()

    def _linger(self, seconds: float) -> None:
        """Keep serving the finished run ``seconds`` (-1: until SIGTERM or Ctrl-C)."""
        where = (self.services or {}).get("address")
        self.notice(f"finished; serving status, clips and labels on {where} " + (
            "until SIGTERM or Ctrl-C" if seconds < 0 else f"for {seconds:g} s more"))
        end = math.inf if seconds < 0 else time.monotonic() + seconds
        with contextlib.suppress(KeyboardInterrupt):
            while (left := end - time.monotonic()) > 0 and not self.stopping:
                self.signals.event.wait(min(left, 60.0))

    def _interrupted(self, where: str) -> None:
        """Raise :class:`RunInterrupted` for a stop that was asked for, at ``where``."""
        signum = self.signals.signum or signal.SIGTERM
        name = signal.Signals(signum).name
        has = self.dir.checkpoint.exists()
        raise RunInterrupted(
            f"stopped on {name} at {where}; {self.run_dir} keeps every stored label"
            + (f" and a checkpoint: continue with prefdist {self.command} --resume "
               f"{self.run_dir}" if has else " (no checkpoint yet: start the run again)"),
            exit_status(signum))

    def _status(self, row: dict[str, Any], phase: str) -> dict[str, Any]:
        """TrainerService's view of the run, from a metrics row."""
        cfg = self.config
        status: dict[str, Any] = {
            "task": self.task.name, "feedback": cfg.feedback, "phase": phase,
            "total_steps": cfg.steps, "label_budget": cfg.labels,
            "start_time": self.started_at, "update_time": time.time(),
            "initial_labels": self._initial_labels(),
        }
        for key in ("env_steps", "true_return", "predicted_reward_mean", "reward_pearson",
                    "steps_per_second"):
            if key in row:
                status[key] = row[key]
        if "update" in row:
            status["policy_version"] = row["update"]
        return status

    def _initial_labels(self) -> int:
        """Labels RL waits for (GetRunStatusResponse.initial_labels): the schedule's initial
        count, or 0 without a schedule or with human feedback that does not wait."""
        cfg = self.config
        schedule = self._label_schedule()
        if schedule is None or not pretrains(cfg) or (cfg.feedback == "human"
                                                      and not cfg.wait_for_initial_labels):
            return 0
        return schedule.initial()

    def _label_schedule(self) -> LabelSchedule | None:
        return self.roles.schedule if self.roles is not None else None

    def _pretrain(self, roles: Roles, policy: dict[str, Any], env_steps: int) -> None:
        """Label segments of the untrained policy and fit on them before RL starts (at
        ``env_steps``); with human feedback, first wait until every query offered so far is
        answered."""
        reward = roles.reward
        assert reward is not None and roles.schedule is not None
        need, have = 2 * roles.schedule.initial() + 2, 0
        while have < need and not self.stopping:
            segments = [s for r in roles.workers.rollout(policy, None) for s in r.segments]
            reward.ask(RewardModelRole.add_segments, segments)
            have += len(segments)
        self._fit_initial(reward, env_steps)

    def _fit_initial(self, reward: Handle[RewardModelRole], env_steps: int) -> None:
        """Pretraining on the segments in the reward model's buffer: offer the initial
        queries, with human feedback wait until those due are answered, fit
        ``pretrain_epochs`` rounds on them, then start continuous fitting, paced by RL's
        env steps from ``env_steps`` (those taken so far) on."""
        cfg = self.config
        human = cfg.feedback == "human"
        epochs = cfg.pretrain_epochs or self.task.pretrain_epochs
        reward.ask(RewardModelRole.ingest, [], 0, 0)  # offers the initial queries
        if human and cfg.wait_for_initial_labels:
            said = -1
            # Only for the queries due now: those offered ahead of the schedule are held.
            while (status := reward.ask(RewardModelRole.status))["queries_pending"] > \
                    status["queries_ahead"]:
                if self.stopping:
                    return
                answered = status["queries_offered"] - status["queries_pending"]
                if answered != said:
                    said = answered
                    due = status["queries_offered"] - status["queries_ahead"]
                    self.notice(f"waiting for the initial labels: {said} of {due} answered")
                self.signals.event.wait(0.5)
        if not human or cfg.wait_for_initial_labels:
            # Round by round, so that a stop asked for meanwhile waits one round at most,
            # with a line now and then (the Atari CNN's pretraining takes many minutes).
            said = time.monotonic()
            for done in range(1, epochs + 1):
                if self.stopping:
                    return
                status = reward.ask(RewardModelRole.ingest, [], 0, 1, cfg.fit_epochs_per_round,
                                    all_cores=True)
                if time.monotonic() - said >= PRETRAIN_NOTICE_SECONDS and done < epochs:
                    said = time.monotonic()
                    self.notice(f"pretraining: {done} of {epochs} rounds on "
                                f"{status['labels']} labels, held-out accuracy "
                                f"{status['heldout_accuracy']:.2f}")
        if cfg.fit_rounds_per_update == 0:
            reward.ask(RewardModelRole.start_fitting, fit_ratio(cfg, self.task), env_steps)

    def _restore(self, roles: Roles) -> None:
        """Load the checkpoint into the freshly built roles. After building them: building
        a reward model reseeds torch's global RNG, whose saved state is restored here."""
        state = self.resume_from
        assert state is not None
        futures: list[Any] = [roles.learner.call(LearnerRole.load_state_dict, state["learner"])]
        if roles.reward is not None:
            futures.append(roles.reward.call(RewardModelRole.load_state_dict, state["reward"]))
        results = [f.result() for f in futures]
        self.labels_after_checkpoint = int(results[1]) if roles.reward is not None else 0
        set_global_rng_state(state.get("rng"))

    def _checkpoint(self, roles: Roles, update: int, steps: int, returns: list[float],
                    policy: dict[str, Any], wall_seconds: float,
                    pretraining: bool = False) -> None:
        """Everything a resume needs, written atomically (:mod:`prefdist.runtime.checkpoint`).
        ``pretraining``: written before the reward model's pretraining, which a resume from
        it then runs (again) before RL."""
        learner = roles.learner.call(LearnerRole.state_dict)
        reward = roles.reward.call(RewardModelRole.state_dict) if roles.reward else None
        self.dir.save_checkpoint({
            "format": FORMAT,
            "config": asdict(self.config),
            "update": update,
            "env_steps": steps,
            "wall_seconds": round(wall_seconds, 2),
            "returns": [float(r) for r in returns[-100:]],
            "worker_restarts": roles.workers.restarts,
            "policy": policy,
            "learner": learner.result(),
            "reward": reward.result() if reward is not None else None,
            "rng": global_rng_state(),
            "pretraining": pretraining,
        })
