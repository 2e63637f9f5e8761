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

import contextlib
import json
import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prefdist.envs.tasks import TaskSpec, make_env, resolve_task
from prefdist.labels.oracle import SyntheticOracle
from prefdist.queries.schedule import LabelSchedule
from prefdist.reward.fitting import FitConfig
from prefdist.reward.model import RewardNetSpec
from prefdist.rl.buffers import concat_batches
from prefdist.rl.registry import RLPreset, default_preset
from prefdist.runtime.checkpoint import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    FORMAT,
    METRICS_FILE,
    SUMMARY_FILE,
    atomic_write_bytes,
    global_rng_state,
    read_run_dir,
    remove_stale_temp,
    save_checkpoint,
    set_global_rng_state,
    truncate_metrics,
)
from prefdist.runtime.metrics import MetricsLog
from prefdist.runtime.placement import (
    LocalPlacement,
    Placement,
    RayPlacement,
    WorkerLost,
    current_node,
)
from prefdist.runtime.roles import EnvWorker, LearnerRole, RewardModelRole, RewardRoleConfig
from prefdist.services.auth import TokenTable
from prefdist.services.server import DEFAULT_HOST, ServerConfig

FEEDBACK = ("oracle", "true-reward", "human")
PLACEMENTS = ("local", "ray")
# The summary's true_reward_per_step_final averages the updates of this many last env steps.
RATE_WINDOW_STEPS = 10_000
# How long the driver keeps asking a lost env worker again while its placement restarts it.
WORKER_RESTART_SECONDS = 120.0
DEFAULT_LISTEN = f"{DEFAULT_HOST}:50051"
SERVICES_FILE = "services.json"
CLIPS_DIR = "clips"
TOKENS_FILE = "tokens.json"


class RunStopped(RuntimeError):
    """A role the run cannot go on without was lost (its process or node died); the run
    directory holds what a ``--resume`` needs."""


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
    pretrain_epochs: int = 0  # 0: the task's (the paper's 50 MuJoCo... 200 Atari)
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
    # Envs each worker steps (and batches one policy forward over); 0: the learner preset's
    # (16 for A2C: one worker is the paper's 16 x 5 batch; 16 workers of 1 env are too).
    envs_per_worker: int = 0
    worker_cpus: float = 1.0
    # Write checkpoint.pt every this many policy updates (and always at the end); 0: only
    # at the end. A killed run resumes from its latest checkpoint (`train --resume`).
    checkpoint_every: int = 10
    # The public gRPC services (LabelingService, RewardModelService, TrainerService), served
    # from the reward model's process. "": none with oracle feedback, DEFAULT_LISTEN with
    # human feedback. Port 0 picks a free port (see RUN_DIR/services.json).
    listen: str = ""
    # Bearer tokens: a JSON token file; "" uses $PREFDIST_TOKENS when set, else writes
    # RUN_DIR/tokens.json with fresh tokens (kept across resumes).
    tokens_file: str = ""
    tls_cert: str = ""  # PEM certificate and key: serve over TLS
    tls_key: str = ""
    reflection: bool = True  # gRPC server reflection
    lease_seconds: float = 60.0  # how long a labeller holds a query
    labels_per_query: int = 1  # >1: overlapping labels from different labellers (human only)
    # With human feedback, RL starts only once the initial queries are answered (the paper's
    # pretraining); False starts at once and fits on labels as they come.
    wait_for_initial_labels: bool = True
    render_depth: int = 4  # queries kept rendered ahead of human labellers
    # Ray placement, human feedback: render-worker actors that draw the clips (each with
    # worker_cpus CPUs and render_gpus of a GPU, which puts them on GPU nodes). 0, and the
    # local placement: the reward model's process draws them on a thread of its own.
    render_workers: int = 2
    render_gpus: float = 0.0
    clip_size: str = "320x240"  # WIDTHxHEIGHT of rendered MuJoCo clips (Atari: as recorded)
    clip_fps: float = 30.0  # display rate; a simulator stepping faster is subsampled
    # RUN_DIR/clips is pruned (oldest first) to this many MB; clips of pending queries stay.
    # 0: no bound. keep_labelled_clips keeps labelled queries' clips out of pruning.
    clip_store_mb: float = 1024.0
    keep_labelled_clips: bool = False
    # Also render both clips of each query side by side in one video (Query.side_by_side),
    # which the web labeller then plays: two clips in one player cannot drift apart.
    side_by_side_clips: bool = False
    task_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACK:
            raise ValueError(f"feedback must be one of {FEEDBACK}, got {self.feedback!r}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.envs_per_worker < 0:
            raise ValueError(f"envs_per_worker must be >= 0 (0: the preset's), got "
                             f"{self.envs_per_worker}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        if self.labels < 2 and self.feedback != "true-reward":
            raise ValueError(f"labels must be >= 2 with preference feedback, got {self.labels}")
        if self.labels_per_query < 1:
            raise ValueError(f"labels_per_query must be >= 1, got {self.labels_per_query}")
        if self.labels_per_query > 1 and self.feedback != "human":
            raise ValueError("labels_per_query > 1 (overlapping labels) needs --feedback human")
        if self.render_depth < 1:
            raise ValueError(f"render_depth must be >= 1, got {self.render_depth}")
        self.clip_dimensions()  # raises on a malformed size
        if not self.clip_fps > 0:
            raise ValueError(f"clip_fps must be positive, got {self.clip_fps}")
        if self.clip_store_mb < 0:
            raise ValueError(f"clip_store_mb must be >= 0 (0: no bound), got "
                             f"{self.clip_store_mb}")
        if self.render_workers < 0:
            raise ValueError(f"render_workers must be >= 0, got {self.render_workers}")
        if not 0 <= self.render_gpus <= 1:
            raise ValueError(f"render_gpus is a share of one GPU per render worker, from 0 "
                             f"to 1; got {self.render_gpus}")
        if self.lease_seconds <= 0:
            raise ValueError(f"lease_seconds must be positive, got {self.lease_seconds}")
        if self.listen and self.feedback == "true-reward":
            raise ValueError("--feedback true-reward has no labels or reward model to serve; "
                             "drop --listen")
        self.server_config()  # a malformed address or half a TLS pair fails here

    def clip_dimensions(self) -> tuple[int, int]:
        """``clip_size`` as (width, height)."""
        w, sep, h = self.clip_size.lower().partition("x")
        if not (sep and w.isdigit() and h.isdigit() and int(w) >= 16 and int(h) >= 16):
            raise ValueError(f"clip_size must be WIDTHxHEIGHT with both at least 16, e.g. "
                             f"320x240; got {self.clip_size!r}")
        return int(w), int(h)

    @property
    def serves(self) -> bool:
        return self.feedback == "human" or bool(self.listen)

    def server_config(self) -> ServerConfig:
        return ServerConfig(listen=self.listen or DEFAULT_LISTEN,
                            tls_cert=self.tls_cert or None, tls_key=self.tls_key or None,
                            reflection=self.reflection,
                            # Health checkers get a second to see NOT_SERVING at shutdown.
                            drain_seconds=1.0)


def override(config: RunConfig, pairs: list[str]) -> RunConfig:
    """Apply ``key=value`` strings to ``config``, checking keys and types."""
    known = {f.name for f in fields(RunConfig)} - {"task_overrides"}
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


# Settings a resume may change: how long, how many labels, and where and how the work runs.
# The others fix what the checkpointed state means (task, seed, nets, selection, ...).
RESUME_SETTINGS = ("steps", "labels", "pretrain_epochs", "checkpoint_every",
                   "fit_rounds_per_update", "fit_epochs_per_round", "placement", "address",
                   "workers", "worker_cpus",
                   "listen", "tokens_file", "tls_cert", "tls_key", "reflection",
                   "lease_seconds", "wait_for_initial_labels", "render_depth",
                   "render_workers", "render_gpus", "clip_size", "clip_fps", "clip_store_mb",
                   "keep_labelled_clips", "side_by_side_clips")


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
                 progress: Callable[[dict[str, Any]], None] | None = None,
                 notice: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.notice = notice or (lambda message: None)
        self.started_at = time.time()
        self.services: dict[str, Any] | None = None  # address and tokens, once serving
        # A broken token file fails here, before anything starts.
        self.tokens = TokenTable.from_file(config.tokens_file) if config.tokens_file else None
        self.task = resolve_task(config.task, **config.task_overrides)
        self.rl = rl_preset_for(self.task)
        if self.config.envs_per_worker:
            self.rl = replace(self.rl, n_envs=self.config.envs_per_worker)
        self.worker_identities: list[dict[str, Any]] = []
        self.worker_nodes: set[str] = set()  # every node an env worker ran on
        self.worker_restarts = 0
        # Env workers lost (their process or node died) and not back yet: index -> the
        # probe call whose answer says the worker is up again.
        self._lost: dict[int, Any] = {}
        self.role_identities: dict[str, dict[str, Any]] = {}  # learner, reward_model
        # The checkpoint this run continues from (see :meth:`resume`), or None.
        self.resume_from: dict[str, Any] | None = None
        self.labels_after_checkpoint = 0  # stored labels a resume found beyond its checkpoint

    def _prepare_dir(self) -> None:
        cfg_path = self.run_dir / "config.json"
        if cfg_path.exists():
            raise FileExistsError(f"{self.run_dir} already holds a run; choose another --run-dir")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        resolved = {"run": asdict(self.config), "task": asdict(self.task), "rl": repr(self.rl)}
        cfg_path.write_text(json.dumps(resolved, indent=2, default=str))

    @classmethod
    def resume(cls, run_dir: Path | str, changes: list[str] | None = None,
               progress: Callable[[dict[str, Any]], None] | None = None,
               notice: Callable[[str], None] | None = None) -> Run:
        """The run in ``run_dir``, to continue from its latest checkpoint when :meth:`run`
        is called. ``changes`` are ``key=value`` overrides, limited to :data:`RESUME_SETTINGS`
        (e.g. ``steps=...`` to train a finished run further). Every problem (no such
        directory, no or corrupt checkpoint, a foreign label store, a finished run) is a
        ValueError saying what to do, raised before anything on disk is touched."""
        run_dir = Path(run_dir)
        settings, state = read_run_dir(run_dir)
        try:
            config = RunConfig(**settings)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{run_dir / CONFIG_FILE} holds settings this prefdist cannot use "
                             f"({e}); use the prefdist version that wrote it") from None
        current, saved = asdict(config), state["config"]
        differs = [k for k in current if k not in RESUME_SETTINGS and saved.get(k) != current[k]]
        if differs:
            raise ValueError(f"{run_dir / CONFIG_FILE} and {CHECKPOINT_FILE} disagree on "
                             f"{', '.join(differs)}; restore config.json to the run's settings")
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

    def _prepare_resume(self) -> None:
        """Make the directory continue from the checkpoint. Metrics rows past it describe
        updates that will be redone, so they are dropped: the curve goes on from the
        checkpoint without duplicates. config.json records the resume and any changes."""
        state = self.resume_from
        assert state is not None
        truncate_metrics(self.run_dir / METRICS_FILE, int(state["update"]))
        remove_stale_temp(self.run_dir / CHECKPOINT_FILE)
        (self.run_dir / SUMMARY_FILE).unlink(missing_ok=True)  # the run is not finished
        cfg_path = self.run_dir / CONFIG_FILE
        resolved = json.loads(cfg_path.read_text())
        before = resolved["run"]
        resolved["run"] = asdict(self.config)
        resolved.setdefault("resumes", []).append({
            "update": int(state["update"]), "env_steps": int(state["env_steps"]),
            "time": round(time.time(), 1),
            "changes": {k: v for k, v in resolved["run"].items() if before.get(k) != v},
        })
        text = json.dumps(resolved, indent=2, default=str).encode()
        atomic_write_bytes(cfg_path, lambda f: f.write(text))

    def _restore(self, placement: Placement, learner: Any, role: Any) -> None:
        """Load the checkpoint into the freshly built roles. After building them: building
        a reward model reseeds torch's global RNG, whose saved state is restored here."""
        state = self.resume_from
        assert state is not None
        futures = [learner.call("load_state_dict", state["learner"])]
        if role is not None:
            futures.append(role.call("load_state_dict", state["reward"]))
        results = placement.get(futures)
        self.labels_after_checkpoint = int(results[1]) if role is not None else 0
        set_global_rng_state(state.get("rng"))
        self.worker_restarts = int(state.get("worker_restarts", 0))

    def _checkpoint(self, placement: Placement, learner: Any, role: Any, update: int,
                    steps: int, returns: list[float], policy_weights: dict[str, Any],
                    wall_seconds: float, pretraining: bool = False) -> None:
        """Everything a resume needs, written atomically (:mod:`prefdist.runtime.checkpoint`).
        ``pretraining``: written before the reward model's pretraining, which a resume from
        it then runs (again) before RL."""
        futures = [learner.call("state_dict")]
        if role is not None:
            futures.append(role.call("state_dict"))
        states = placement.get(futures)
        save_checkpoint(self.run_dir / CHECKPOINT_FILE, {
            "format": FORMAT,
            "config": asdict(self.config),
            "update": update,
            "env_steps": steps,
            "wall_seconds": round(wall_seconds, 2),
            "returns": [float(r) for r in returns[-100:]],
            "worker_restarts": self.worker_restarts,
            "policy": policy_weights,
            "learner": states[0],
            "reward": states[1] if role is not None else None,
            "rng": global_rng_state(),
            "pretraining": pretraining,
        })

    def run(self) -> dict[str, Any]:
        cfg = self.config
        torch.set_num_threads(1)
        placement = make_placement(cfg)  # before touching disk: an unreachable cluster fails
        try:
            if isinstance(placement, RayPlacement):
                placement.check_capacity(cfg.workers, self._render_workers(placement),
                                         cfg.render_gpus)
            # The services listen in the reward model's process, on this (the driver's) node;
            # through Ray Client the driver is elsewhere and serving itself will say.
            if cfg.serves and not cfg.address.startswith("ray://"):
                cfg.server_config().check_port_free()
            if self.resume_from is None:
                self._prepare_dir()
            else:
                self._prepare_resume()
            try:
                return self._run(placement)
            except WorkerLost as e:  # the learner or reward model, or every env worker
                has = (self.run_dir / CHECKPOINT_FILE).exists()
                raise RunStopped(
                    f"the run stopped: {e}. {self.run_dir} keeps every acknowledged label"
                    + (f" and its last checkpoint: continue with prefdist train --resume "
                       f"{self.run_dir}" if has else
                       " (no checkpoint yet: start the run again)")) from None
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
        resumed = self.resume_from
        # Resumed workers get fresh env and action-noise streams rather than replaying the
        # ones the run started with (still a function of the seed and the checkpoint).
        worker_seed = cfg.seed if resumed is None else cfg.seed + 7919 * int(resumed["update"])
        workers = [placement.spawn(EnvWorker, self.task, self.rl, spec, worker_seed, i,
                                   kind="worker") for i in range(cfg.workers)]
        learner = placement.spawn(LearnerRole, obs_space, act_space, self.rl, cfg.seed)
        role = None
        schedule: LabelSchedule | None = None
        if preferences:
            if self.task.is_atari:  # 500 labels up front, then ∝ 5e6/(T+5e6) frames
                from prefdist.envs.atari import FRAMESKIP

                schedule = LabelSchedule.atari(cfg.labels, cfg.steps,
                                               mode=cfg.schedule,  # type: ignore[arg-type]
                                               frames_per_step=FRAMESKIP)
            else:
                schedule = LabelSchedule(budget=cfg.labels, total_steps=cfg.steps,
                                         mode=cfg.schedule,  # type: ignore[arg-type]
                                         initial_fraction=cfg.initial_fraction)
            role_config = RewardRoleConfig(
                fit=FitConfig(max_labels=self.task.label_window),
                # An Atari segment is ~0.9 MB (25 stacks of 4x84x84 and their frames).
                buffer_capacity=500 if self.task.is_atari else 2000,
                # Renormalising r̂ after each round runs it over these steps: CNN forward
                # passes are costly, and 2,000 stacks already pin a mean and std well.
                norm_steps=2000 if self.task.is_atari else 20_000,
                selection=cfg.selection, lease_seconds=cfg.lease_seconds,
                labels_per_query=cfg.labels_per_query)
            oracle = SyntheticOracle(seed=cfg.seed) if cfg.feedback == "oracle" else None
            role = placement.spawn(RewardModelRole, spec, role_config, schedule,
                                   str(self.run_dir / "labels.sqlite"), cfg.seed, oracle)
        self.worker_identities = placement.get([w.call("identity") for w in workers])
        self.worker_nodes = {w["node"] for w in self.worker_identities}
        # On a resume TensorBoard hides what the dead run logged past the checkpoint, as
        # truncate_metrics did for metrics.jsonl.
        metrics = MetricsLog(self.run_dir, purge_step=int(resumed["env_steps"]) + 1
                             if resumed else None)
        # A resumed run's clock goes on from the checkpoint's (time spent dead not counted).
        start = time.perf_counter() - (float(resumed["wall_seconds"]) if resumed else 0.0)
        returns: list[float] = list(resumed["returns"]) if resumed else []
        row: dict[str, Any] = {}
        roles = {name: r for name, r in (("learner", learner), ("reward_model", role))
                 if r is not None}
        self.role_identities = dict(zip(roles, placement.get(
            [r.call("identity") for r in roles.values()]), strict=True))
        try:
            if resumed is not None:
                self._restore(placement, learner, role)
            if role is not None and cfg.serves:
                self._serve(placement, role, resumed)
            policy_weights = placement.get([learner.call("weights")])[0]
            reward_weights = None
            if role is not None and (resumed is None or resumed.get("pretraining")):
                assert schedule is not None
                if resumed is None:
                    # A run lost while pretraining resumes from here with the labels stored
                    # so far (the initial labels are the costliest to redo) and asks only
                    # for the rest.
                    self._checkpoint(placement, learner, role, 0, 0, returns, policy_weights,
                                     time.perf_counter() - start, pretraining=True)
                reward_weights = self._pretrain(placement, workers, role, schedule,
                                                policy_weights)
                self._checkpoint(placement, learner, role, 0, 0, returns, policy_weights,
                                 time.perf_counter() - start)
            elif role is not None and cfg.fit_rounds_per_update == 0:
                # pretrained before the checkpoint
                placement.get([role.call("start_fitting", self.fit_duty_cycle)])
            steps = int(resumed["env_steps"]) if resumed else 0
            update = int(resumed["update"]) if resumed else 0
            first_steps, saved_update = steps, update
            rl_start = time.perf_counter()
            rates: deque[float] = deque(maxlen=max(1, int(RATE_WINDOW_STEPS // max(
                1, cfg.workers * self.rl.n_envs * self.rl.n_steps))))
            while steps < cfg.steps:
                if role is not None:
                    reward_weights = placement.get([role.call("weights")])[0]
                gather_started = time.perf_counter()
                rollouts = self._gather(placement, workers, "sync_and_rollout",
                                        policy_weights, reward_weights)
                gathered = time.perf_counter()
                batch = concat_batches([r.batch for r in rollouts])
                stats = placement.get([learner.call("update", batch)])[0]
                policy_weights = placement.get([learner.call("weights")])[0]
                updated = time.perf_counter()
                steps += batch.n_steps * batch.n_envs
                update += 1
                episodes = [e.true_return for r in rollouts for e in r.episodes]
                returns.extend(episodes)
                # The oracle's reward per env step: the measure where episodes never end
                # (Atari: the agent plays one endless game), and comparable across runs.
                rate = float(np.mean([r.true_rewards.mean() for r in rollouts]))
                rates.append(rate)
                row = {
                    "update": update,
                    "env_steps": steps,
                    "wall_seconds": round(time.perf_counter() - start, 2),
                    "true_return": _mean(episodes),
                    "true_reward_per_step": rate,
                    "policy_version": min(r.policy_version for r in rollouts),
                    "worker_restarts": self.worker_restarts,
                    "workers_live": len(workers) - len(self._lost),
                    # Where a round's time goes (tools/bench/scaling.py): waiting for the
                    # rollouts, of that the slowest worker's own time and its r̂
                    # inference, and the learner's update with the weights fetch.
                    "time/gather": round(gathered - gather_started, 4),
                    "time/worker": round(max(r.seconds for r in rollouts), 4),
                    "time/reward_inference": round(max(r.reward_seconds for r in rollouts), 4),
                    "time/update": round(updated - gathered, 4),
                    **{f"rl/{k}": v for k, v in stats.items()},
                }
                row["steps_per_second"] = round(
                    (steps - first_steps) / (time.perf_counter() - rl_start), 1)
                if role is not None:
                    segments = [s for r in rollouts for s in r.segments]
                    pred = batch.rewards.ravel()
                    true = np.concatenate([r.true_rewards for r in rollouts], axis=1).ravel()
                    row["reward_version_used"] = min(r.reward_version for r in rollouts)
                    row["predicted_reward_mean"] = float(pred.mean())
                    row["reward_pearson"] = (float(np.corrcoef(pred, true)[0, 1])
                                             if pred.std() > 0 and true.std() > 0 else math.nan)
                    status = placement.get([role.call(
                        "ingest", segments, steps, cfg.fit_rounds_per_update,
                        cfg.fit_epochs_per_round,
                        self._run_status(row, "training") if cfg.serves else None)])[0]
                    row["time/ingest"] = round(time.perf_counter() - updated, 4)
                    row.update(status)
                metrics.write(row)
                if self.progress is not None:
                    self.progress(row)
                if cfg.checkpoint_every and update % cfg.checkpoint_every == 0:
                    self._checkpoint(placement, learner, role, update, steps, returns,
                                     policy_weights, time.perf_counter() - start)
                    saved_update = update
            if update != saved_update:  # always one at the end
                self._checkpoint(placement, learner, role, update, steps, returns,
                                 policy_weights, time.perf_counter() - start)
            summary = {
                "task": self.task.name,
                "feedback": cfg.feedback,
                "placement": placement.name,
                "workers": cfg.workers,
                "seed": cfg.seed,
                "env_steps": steps,
                "labels": row.get("labels", 0),
                "true_return_final": _mean(returns[-max(1, 16):]),
                "true_reward_per_step_final": _mean(list(rates)),
                "heldout_accuracy": row.get("heldout_accuracy", math.nan),
                "reward_pearson": row.get("reward_pearson", math.nan),
                "wall_seconds": round(time.perf_counter() - start, 1),
                "steps_per_second": row.get("steps_per_second", math.nan),
                "worker_restarts": self.worker_restarts,
                "worker_nodes": sorted(self.worker_nodes),
                # Where the learner and reward model ran: the driver's node (the head).
                "role_nodes": {"driver": current_node(), **{
                    name: who["node"] for name, who in self.role_identities.items()}},
            }
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            if role is not None and cfg.serves:
                placement.get([role.call("report", self._run_status(row, "finished"))])
            return summary
        finally:
            metrics.close()
            if role is not None:
                with contextlib.suppress(WorkerLost):  # lost with its node: nothing to close
                    placement.get([role.call("close")])
            for i, w in enumerate(workers):
                # One that died at the very end comes back as a fresh process: nothing to
                # close; a lost one may never come back (its node gone), so is not waited on.
                if i in self._lost:
                    continue
                with contextlib.suppress(WorkerLost):
                    placement.get([w.call("close")])

    @property
    def fit_duty_cycle(self) -> float:
        """The share of wall time the continuous fitter may fit. Half for MLP reward nets;
        a quarter for the Atari CNN on CPU, whose rounds are heavy enough that at half they
        take the env stepping's core (tools/bench/atari.py: 0.59 of the true-reward steps/s
        at half, 0.86 at a quarter, on 2 cores)."""
        import torch

        return 0.25 if self.task.is_atari and not torch.cuda.is_available() else 0.5

    def _render_workers(self, placement: Placement) -> int:
        cfg = self.config
        return (cfg.render_workers if cfg.feedback == "human"
                and isinstance(placement, RayPlacement) else 0)

    def _serve(self, placement: Placement, role: Any, resumed: dict[str, Any] | None) -> None:
        """Start the public services in the reward model's process; write services.json
        (address, where the tokens are) and say how to connect."""
        from prefdist.envs.instructions import instructions_for
        from prefdist.services.auth import TOKENS_ENV, generate_tokens
        from prefdist.services.labeling import TaskDescription

        cfg = self.config
        generated: dict[str, str] = {}
        if self.tokens is not None:
            tokens, where = self.tokens, cfg.tokens_file
        elif os.environ.get(TOKENS_ENV):
            tokens, where = TokenTable.from_env(), f"${TOKENS_ENV}"
        else:
            path = self.run_dir / TOKENS_FILE
            generated = generate_tokens(path)
            tokens, where = TokenTable.from_file(path), str(path)
        task = TaskDescription(self.task.name, self.task.env_id,
                               instructions_for(self.task.env_id))
        status = self._run_status({"env_steps": int(resumed["env_steps"]) if resumed else 0},
                                  "pretraining" if resumed is None else "training")
        clips = None
        if cfg.feedback == "human":
            from prefdist.render.frames import RenderSettings
            from prefdist.render.worker import RenderWorker

            width, height = cfg.clip_dimensions()
            settings = RenderSettings(width=width, height=height)
            renderers = [placement.spawn(RenderWorker, self.task, settings, kind="render",
                                         num_gpus=cfg.render_gpus)
                         for _ in range(self._render_workers(placement))]
            clips = {"root": str(self.run_dir / CLIPS_DIR), "spec": self.task,
                     "depth": cfg.render_depth, "workers": renderers, "settings": settings,
                     "fps": cfg.clip_fps,
                     "max_bytes": int(cfg.clip_store_mb * 1e6) if cfg.clip_store_mb else None,
                     "keep_labelled": cfg.keep_labelled_clips,
                     "side_by_side": cfg.side_by_side_clips}
        address = placement.get([role.call("serve", cfg.server_config(), tokens, task,
                                           status, clips)])[0]
        self.services = {"address": address, "tokens": where, "tls": bool(cfg.tls_cert),
                         "node": self.role_identities["reward_model"]["node"]}
        atomic_write_bytes(self.run_dir / SERVICES_FILE,
                           lambda f: f.write(json.dumps(self.services, indent=2).encode()))
        lines = [f"serving LabelingService, RewardModelService and TrainerService on {address}"
                 f" (tokens: {where})"]
        if "oracle" in generated:
            lines.append(f"  synthetic oracle: prefdist oracle --target {address} "
                         f"--token {generated['oracle']}")
        if "local" in generated:
            lines.append(f"  your admin token: {generated['local']}")
        if cfg.feedback == "human":
            lines.append(f"  label it yourself: python tools/labeller/serve.py --target "
                         f"{address}, then open http://127.0.0.1:8080/ and sign in with a "
                         "labeller or admin token")
        self.notice("\n".join(lines))

    def _run_status(self, row: dict[str, Any], phase: str) -> dict[str, Any]:
        """TrainerService's view of the run, from a metrics row."""
        cfg = self.config
        status: dict[str, Any] = {
            "task": self.task.name, "feedback": cfg.feedback, "phase": phase,
            "total_steps": cfg.steps, "label_budget": cfg.labels,
            "started_at": self.started_at, "updated_at": time.time(),
        }
        for key in ("env_steps", "true_return", "predicted_reward_mean", "reward_pearson",
                    "steps_per_second"):
            if key in row:
                status[key] = row[key]
        if "update" in row:
            status["policy_version"] = row["update"]
        return status

    def _wait_for_labels(self, placement: Placement, role: Any) -> None:
        """Until every query offered so far is answered (human feedback's pretraining)."""
        said = -1
        while True:
            status = placement.get([role.call("status")])[0]
            pending, offered = status["queries_pending"], status["queries_offered"]
            if pending == 0:
                return
            if offered - pending != said:
                said = offered - pending
                self.notice(f"waiting for the initial labels: {said} of {offered} answered")
            time.sleep(0.5)

    def _pretrain(self, placement: Placement, workers: list[Any], role: Any,
                  schedule: LabelSchedule, policy_weights: dict[str, Any]) -> dict[str, Any]:
        """Label segments of the untrained policy and fit on them before RL starts."""
        cfg = self.config
        need = 2 * schedule.initial() + 2
        have = 0
        while have < need:
            rollouts = self._gather(placement, workers, "sync_and_rollout", policy_weights, None)
            segments = [s for r in rollouts for s in r.segments]
            placement.get([role.call("add_segments", segments)])
            have += len(segments)
        human = cfg.feedback == "human"
        epochs = cfg.pretrain_epochs or self.task.pretrain_epochs
        placement.get([role.call("ingest", [], 0, 0 if human else epochs,
                                 cfg.fit_epochs_per_round)])
        if human and cfg.wait_for_initial_labels:
            self._wait_for_labels(placement, role)
            placement.get([role.call("ingest", [], 0, epochs,
                                     cfg.fit_epochs_per_round)])
        if cfg.fit_rounds_per_update == 0:
            placement.get([role.call("start_fitting", self.fit_duty_cycle)])
        return placement.get([role.call("weights")])[0]

    def _gather(self, placement: Placement, workers: list[Any], method: str,
                *args: Any) -> list[Any]:
        """One call on every live worker, in parallel. A worker whose process or node died
        is left out, and the run goes on with the others: its placement restarts it (Ray:
        on any node with room, once there is room) and it rejoins, with the weights in
        ``args``, on the first round after it answers again. Only with every worker lost
        does a round wait, for up to :data:`WORKER_RESTART_SECONDS`."""
        deadline = time.monotonic() + WORKER_RESTART_SECONDS
        args = tuple(placement.share(a) for a in args)  # the same weights go to every worker
        while True:
            self._check_rejoined(placement, workers)
            calls = [(i, w.call(method, *args)) for i, w in enumerate(workers)
                     if i not in self._lost]
            results = []
            for i, future in calls:
                try:
                    result = placement.get([future])[0]
                except WorkerLost as e:
                    self._lost[i] = workers[i].call("identity")
                    self.notice(f"env worker {i} lost ({e}); going on with "
                                f"{len(workers) - len(self._lost)} of {len(workers)}; it "
                                "rejoins once restarted")
                    continue
                self._note_worker(i, getattr(result, "worker", None))
                results.append(result)
            if results:
                return results
            if time.monotonic() > deadline:
                raise WorkerLost(f"all {len(workers)} env workers were lost and none came back "
                                 f"within {WORKER_RESTART_SECONDS:.0f} s")
            time.sleep(0.5)

    def _check_rejoined(self, placement: Placement, workers: list[Any]) -> None:
        """Take back the lost workers that answer again (without waiting for the others)."""
        for i, probe in list(self._lost.items()):
            if not placement.done(probe):
                continue
            try:
                identity = placement.get([probe])[0]
            except WorkerLost:  # died again, or the probe reached the dead process
                self._lost[i] = workers[i].call("identity")
                continue
            del self._lost[i]
            self._note_worker(i, identity)
            self.notice(f"env worker {i} is back (node {str(identity.get('node'))[:12]})")

    def _note_worker(self, index: int, identity: dict[str, Any] | None) -> None:
        """Count a restart when worker ``index`` answers from a new process: that holds
        whether a call failed or (killed between calls) the worker came back silently."""
        if not identity or index >= len(self.worker_identities):
            return
        if identity != self.worker_identities[index]:
            self.worker_restarts += 1
            self.worker_identities[index] = identity
            self.worker_nodes.add(identity["node"])
