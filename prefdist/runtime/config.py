"""A run's settings: :class:`RunConfig`, what a resume may change, and ``--set`` overrides."""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import Any

from prefdist.core.devices import parse_amp, parse_device
from prefdist.envs.tasks import TaskSpec
from prefdist.rl.registry import RLPreset, default_preset
from prefdist.services.server import DEFAULT_HOST, ServerConfig

FEEDBACK = ("oracle", "true-reward", "human")
PLACEMENTS = ("local", "ray")
# The paper's ablations (Section 3.3, Figures 5a and 5b), each one switch; what each sets is
# prefdist.runtime.builder.ABLATION_SETTINGS, applied by builder.ablated.
ABLATIONS = ("none", "random-queries", "no-ensemble", "no-online-queries",
             "no-regularization", "no-segments", "target")
DEFAULT_LISTEN = f"{DEFAULT_HOST}:50051"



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
    # Labels asked for before RL starts, overriding the schedule's (0): MuJoCo's
    # initial_fraction of the budget, Atari's 500. Scales Atari's pretraining to a CPU.
    initial_labels: int = 0
    pretrain_epochs: int = 0  # 0: the task's (the paper's 50 MuJoCo... 200 Atari)
    fit_epochs_per_round: float = 1.0
    # 0: fit continuously on the reward model's own thread (the paper's asynchronous
    # processes), fit_ratio comparisons (per ensemble member) per RL env step (0: the
    # task's, the paper's "1 label per 10 RL timesteps" of Appendix A.2 but for Atari on a
    # CPU). N > 0: instead run N fit rounds after each policy update, which makes a seeded
    # run exactly reproducible and independent of machine load.
    fit_rounds_per_update: int = 0
    fit_ratio: float = 0.0
    selection: str = "disagreement"
    members: int = 3
    # One of the paper's ablations (ABLATIONS; "none": the full method). The builder turns
    # it into the settings it stands for (see builder.ablated), which config.json records.
    ablation: str = "none"
    placement: str = "local"  # "local": one process; "ray": roles as Ray actors
    address: str = ""  # Ray cluster to join ("auto", HOST:PORT, ray://...); "" starts one
    workers: int = 1
    # Envs each worker steps (and batches one policy forward over); 0: the learner preset's
    # (16 for A2C: one worker is the paper's 16 x 5 batch; 16 workers of 1 env are too).
    envs_per_worker: int = 0
    worker_cpus: float = 1.0
    # Where the networks compute: "auto" (CUDA where torch sees a GPU, else the CPU), "cpu",
    # "cuda" or "cuda:N". The learner's updates; the reward model's fitting, selection and
    # served predictions; the env workers' rollout inference (their policy and r̂ replicas:
    # the CPU by default; under Ray a worker sees a GPU only with worker_gpus > 0). Under
    # Ray, "auto" is CUDA where the cluster has a GPU for the role. A resume may change
    # them: checkpoints hold CPU tensors and load on any device.
    learner_device: str = "auto"
    reward_device: str = "auto"
    worker_device: str = "cpu"
    # Ray placement: the share of one GPU that the learner and the reward model each ask
    # for when they compute on CUDA (0.5: both fit on one GPU), and that each env worker
    # asks for (0: none; > 0 puts workers on GPU nodes).
    role_gpus: float = 0.5
    worker_gpus: float = 0.0
    # Mixed precision where a role computes on CUDA: "off", "bf16" or "fp16" (with a
    # gradient scaler) for the learner's updates (A2C, PPO; TRPO's second-order step stays
    # float32) and the reward fit. On the CPU everything is float32 whatever this says.
    amp: str = "off"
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
    # Serve plaintext on an address beyond loopback all the same (refused without it).
    insecure: bool = False
    reflection: bool = True  # gRPC server reflection
    lease_seconds: float = 60.0  # how long a labeler holds a query
    labels_per_query: int = 1  # >1: overlapping labels from different labelers (human only)
    # Each policy update waits, before its fit rounds, until every query offered so far is
    # answered: a run labeled by a script over gRPC is then as reproducible as one with the
    # in-process oracle. RL stalls while nobody labels: for tests and benchmarks.
    await_labels: bool = False
    # With human feedback, RL starts only once the initial queries are answered (the paper's
    # pretraining); False starts at once and fits on labels as they come.
    wait_for_initial_labels: bool = True
    # Queries kept rendered ahead of human labelers, also offered (and rendered) ahead of
    # the label schedule for them, leased once it owes them (see builder.query_reserve).
    render_depth: int = 4
    # Fresh queries (beyond the paper): after each r̂ update, re-score the queries waiting
    # unleased and replace those no longer among the most informative by better ones (see
    # prefdist.runtime.query_source). Needs disagreement selection with an ensemble.
    fresh_queries: bool = False
    # The in-process oracle's answers lag the offers made during RL by this many env steps,
    # as people's answers do (what fresh_queries acts on); 0: at once.
    oracle_lag: int = 0
    # Ray placement, human feedback: render-worker actors that draw the clips (each with
    # worker_cpus CPUs and render_gpus of a GPU, which puts them on GPU nodes). 0, and the
    # local placement: the reward model's process draws them on a thread of its own.
    render_workers: int = 2
    render_gpus: float = 0.0
    clip_size: str = "320x240"  # WIDTHxHEIGHT of rendered MuJoCo clips (Atari: as recorded)
    clip_fps: float = 30.0  # display rate; a simulator stepping faster is subsampled
    # RUN_DIR/clips is pruned (oldest first) to this many MB; clips of pending queries stay.
    # 0: no bound. keep_labeled_clips keeps labeled queries' clips out of pruning.
    clip_store_mb: float = 1024.0
    keep_labeled_clips: bool = False
    # Also render both clips of each query side by side in one video (Query.side_by_side),
    # which the web labeler then plays: two clips in one player cannot drift apart.
    side_by_side_clips: bool = False
    # Once the run has finished, keep its services up this many seconds (status, clips and
    # labels readable; no new leases; answers to queries leased before are still stored)
    # for dashboards and labelers to see the end; -1: until SIGTERM or Ctrl-C.
    finished_serve_seconds: float = 0.0
    # A run with no learner and no env workers of its own (`prefdist serve`): its
    # experience comes from RL code outside over ExperienceService, and its env steps and
    # step budget are those that code reports.
    serve_only: bool = False
    # Start a new run from what an earlier one learned (see prefdist.runtime.transfer and
    # docs/labels_format.md): init_labels imports a label export (`prefdist labels export`)
    # into its label store, and the labels count toward its label schedule; init_reward
    # starts its reward model from another run directory's latest checkpoint (weights and
    # normalisation) and skips pretraining. Fixed for the run's life: a resume keeps them.
    init_labels: str = ""
    init_reward: str = ""
    task_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACK:
            raise ValueError(f"feedback must be one of {FEEDBACK}, got {self.feedback!r}")
        if self.ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {', '.join(ABLATIONS)}; got "
                             f"{self.ablation!r}")
        if self.ablation != "none" and self.feedback == "true-reward":
            raise ValueError(f"ablation={self.ablation} changes how the reward model learns; "
                             "--feedback true-reward has none")
        if self.ablation == "target" and self.feedback != "oracle":
            raise ValueError("ablation=target fits r̂ to the true reward summed over each "
                             "segment, which only the synthetic oracle knows: it needs "
                             f"--feedback oracle, not {self.feedback}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if self.steps < 1:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.envs_per_worker < 0:
            raise ValueError(f"envs_per_worker must be >= 0 (0: the preset's), got "
                             f"{self.envs_per_worker}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        for setting in ("learner_device", "reward_device", "worker_device"):
            setattr(self, setting, parse_device(getattr(self, setting), setting))
        self.amp = parse_amp(self.amp)
        if not 0 < self.role_gpus <= 1:
            raise ValueError(f"role_gpus is the share of one GPU the learner and the reward "
                             f"model each ask for, above 0 and at most 1; got {self.role_gpus}")
        if not 0 <= self.worker_gpus <= 1:
            raise ValueError(f"worker_gpus is a share of one GPU per env worker, from 0 to 1; "
                             f"got {self.worker_gpus}")
        if not (math.isfinite(self.fit_ratio) and self.fit_ratio >= 0):
            raise ValueError(f"fit_ratio is comparisons fitted per RL env step (the paper's "
                             f"0.1; 0: the task's), a finite number >= 0; got "
                             f"{self.fit_ratio}")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        if self.labels < 2 and self.feedback != "true-reward":
            raise ValueError(f"labels must be >= 2 with preference feedback, got {self.labels}")
        if self.initial_labels < 0:
            raise ValueError(f"initial_labels must be >= 0 (0: the schedule's), got "
                             f"{self.initial_labels}")
        if self.labels_per_query < 1:
            raise ValueError(f"labels_per_query must be >= 1, got {self.labels_per_query}")
        if self.labels_per_query > 1 and self.feedback != "human":
            raise ValueError("labels_per_query > 1 (overlapping labels) needs --feedback human")
        if self.fresh_queries and self.feedback == "true-reward":
            raise ValueError("fresh_queries replaces waiting queries; --feedback true-reward "
                             "asks none")
        if self.fresh_queries and (self.selection != "disagreement" or self.members < 2
                                   or self.ablation in ("random-queries", "no-ensemble")):
            raise ValueError("fresh_queries ranks waiting queries by ensemble disagreement: it "
                             "needs selection=disagreement and members >= 2 (not the "
                             "random-queries or no-ensemble ablation); got selection="
                             f"{self.selection}, members={self.members}, "
                             f"ablation={self.ablation}")
        if self.oracle_lag < 0:
            raise ValueError(f"oracle_lag must be >= 0 env steps, got {self.oracle_lag}")
        if self.oracle_lag and self.feedback != "oracle":
            raise ValueError("oracle_lag delays the in-process oracle's answers: it needs "
                             f"--feedback oracle, got {self.feedback}")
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
        if self.finished_serve_seconds < 0 and self.finished_serve_seconds != -1:
            raise ValueError(f"finished_serve_seconds must be >= 0, or -1 (until SIGTERM); got "
                             f"{self.finished_serve_seconds}")
        if self.lease_seconds <= 0:
            raise ValueError(f"lease_seconds must be positive, got {self.lease_seconds}")
        if (self.init_labels or self.init_reward) and self.feedback == "true-reward":
            raise ValueError("init_labels and init_reward start a reward model; --feedback "
                             "true-reward has none")
        if self.listen and self.feedback == "true-reward":
            raise ValueError("--feedback true-reward has no labels or reward model to serve; "
                             "drop --listen")
        if self.serve_only and self.feedback == "true-reward":
            raise ValueError("prefdist serve learns a reward from preferences: --feedback "
                             "oracle or human (true-reward has nothing to serve)")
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
        return self.feedback == "human" or bool(self.listen) or self.serve_only

    def server_config(self) -> ServerConfig:
        return ServerConfig(listen=self.listen or DEFAULT_LISTEN,
                            tls_cert=self.tls_cert or None, tls_key=self.tls_key or None,
                            insecure=self.insecure, reflection=self.reflection,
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


# Settings renamed since run directories were first written (old name: new name), so that
# their config.json and checkpoint still resume.
RENAMED_SETTINGS = {"keep_labelled_clips": "keep_labeled_clips"}
# Task settings since removed, dropped from stored overrides: fit_duty_cycle (the fitter's
# share of wall time) gave way to fit_ratio, fitting paced by RL's env steps.
REMOVED_TASK_SETTINGS = ("fit_duty_cycle",)


def upgrade_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` (a stored ``asdict(RunConfig)``) under the current names, with the
    defaults of settings added since it was stored."""
    defaults = {f.name: f.default for f in fields(RunConfig) if f.default is not MISSING}
    upgraded = {**defaults, **{RENAMED_SETTINGS.get(k, k): v for k, v in settings.items()}}
    overrides = upgraded.get("task_overrides")
    if isinstance(overrides, dict) and any(k in REMOVED_TASK_SETTINGS for k in overrides):
        upgraded["task_overrides"] = {k: v for k, v in overrides.items()
                                      if k not in REMOVED_TASK_SETTINGS}
    return upgraded


# Settings a resume may change: how long, how many labels, and where and how the work runs
# (devices included: a run started on a GPU resumes on a CPU-only machine and the reverse).
# The others fix what the checkpointed state means (task, seed, nets, selection, ...).
RESUME_SETTINGS = ("steps", "labels", "pretrain_epochs", "checkpoint_every",
                   "fit_rounds_per_update", "fit_epochs_per_round", "fit_ratio", "placement",
                   "address",
                   "workers", "worker_cpus", "learner_device", "reward_device",
                   "worker_device", "role_gpus", "worker_gpus", "amp",
                   "listen", "tokens_file", "tls_cert", "tls_key", "insecure", "reflection",
                   "lease_seconds", "wait_for_initial_labels", "render_depth",
                   "render_workers", "render_gpus", "clip_size", "clip_fps", "clip_store_mb",
                   "keep_labeled_clips", "side_by_side_clips", "finished_serve_seconds",
                   "await_labels")


def rl_preset_for(task: TaskSpec) -> RLPreset:
    """The learner's collection shape and settings, with the task's γ, λ and entropy bonus
    (the paper's 0.995 / 0.97 / 0.01 for MuJoCo, 0.001 for Swimmer)."""
    preset = default_preset(task.env_id, task.learner)
    learner = replace(preset.learner, gamma=task.gamma, gae_lambda=task.lam,
                      ent_coef=task.entropy_coef)
    return replace(preset, learner=learner)
