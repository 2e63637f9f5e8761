"""Builds a run's roles from its :class:`RunConfig`, for whichever placement it runs on.

The only place that decides what a run is made of: env workers, the learner, the reward
model (unless the run learns from the true reward) with its label schedule and in-process
oracle, render workers for human feedback, and the public services. The placement decides
where each runs; nothing here depends on which.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from prefdist.core.calls import Handle, WorkerLost, gather
from prefdist.envs.tasks import TaskSpec, make_env
from prefdist.labels.oracle import SyntheticOracle
from prefdist.queries.schedule import LabelSchedule
from prefdist.render.worker import RenderWorker
from prefdist.reward.fitting import FitConfig
from prefdist.reward.model import RewardNetSpec
from prefdist.rl.registry import RLPreset
from prefdist.runtime.config import RunConfig, rl_preset_for
from prefdist.runtime.placement import Devices, Kind, LocalPlacement, Placement, RayPlacement
from prefdist.runtime.reward_role import RewardModelRole, RewardRoleConfig
from prefdist.runtime.roles import EnvWorker, LearnerRole, RoleIdentity
from prefdist.runtime.run_dir import RunDir
from prefdist.runtime.transfer import InitSources, check_init
from prefdist.runtime.workers import WorkerGroup
from prefdist.services.auth import TokenTable

if TYPE_CHECKING:
    from prefdist.runtime.serving import ExperienceSettings


@dataclass(frozen=True)
class Ablation:
    """What one ablation of Section 3.3 sets: run settings (:class:`RunConfig` fields), task
    settings (:class:`TaskSpec` fields, as task overrides), reward-fit settings
    (:class:`FitConfig` fields) and reward-net settings (:class:`RewardNetSpec` fields)."""

    run: Mapping[str, Any] = field(default_factory=dict)
    task: Mapping[str, Any] = field(default_factory=dict)
    fit: Mapping[str, Any] = field(default_factory=dict)
    nets: Mapping[str, Any] = field(default_factory=dict)


# The paper's ablations (Section 3.3), by the names of Figure 5, as the settings each is.
ABLATION_SETTINGS: dict[str, Ablation] = {
    "none": Ablation(),
    # "We pick queries uniformly at random rather than prioritizing queries for which there
    # is disagreement."
    "random-queries": Ablation(run={"selection": "random"}),
    # "We train only one predictor rather than an ensemble. In this setting, we also choose
    # queries at random." The one member still holds out its out-of-bag 1/e for the L2 rule.
    "no-ensemble": Ablation(run={"members": 1, "selection": "random"}),
    # "We train on queries only gathered at the beginning of training": the whole budget
    # from the untrained policy, before RL.
    "no-online-queries": Ablation(run={"schedule": "offline"}),
    # "We remove the l2 regularization and use only dropout": L2 0 and not adapted; dropout
    # 0.5 after every hidden layer (the Atari CNN's rate, which it keeps; the MuJoCo MLP,
    # which has none in the full method, gets it, or nothing would regularise it).
    "no-regularization": Ablation(fit={"adaptive_l2": False, "l2": 0.0}, nets={"dropout": 0.5}),
    # "On the robotics tasks only, we use trajectory segments of length 1."
    "no-segments": Ablation(task={"segment_steps": 1}),
    # "An oracle which provides the true total reward over a trajectory segment, and fit r̂
    # to these total rewards using mean squared error" (oracle feedback only: RunConfig).
    "target": Ablation(fit={"objective": "target"}),
}


def ablated(config: RunConfig, task: TaskSpec) -> RunConfig:
    """``config`` with its ablation's run and task settings applied (a no-op for "none", and
    for a config already ablated, so a resume gets the same settings). The driver calls it
    before anything else, so config.json records what the ablation stands for; its fit and
    net settings come in :func:`fit_config` and :func:`net_spec`.

    A setting the ablation fixes that was given another value than the default (e.g.
    ``ablation=no-ensemble`` with ``members=5``, or ``no-online-queries`` with
    ``schedule=constant``) contradicts it and is refused, as is ``no-segments`` on Atari."""
    ablation = ABLATION_SETTINGS[config.ablation]
    if ablation.task and task.is_atari:
        raise ValueError(f"ablation={config.ablation} is for the robotics tasks only (as in "
                         "the paper): the Atari reward model reads stacks of consecutive "
                         f"frames; {task.name} is an Atari task")
    defaults = {f.name: f.default for f in fields(RunConfig)}
    conflicts = [f"{key}={getattr(config, key)!r}" for key, value in ablation.run.items()
                 if getattr(config, key) not in (value, defaults[key])]
    conflicts += [f"task.{key}={config.task_overrides[key]!r}"
                  for key, value in ablation.task.items()
                  if key in config.task_overrides and config.task_overrides[key] != value]
    if conflicts:
        sets = ", ".join(f"{k}={v!r}" for k, v in {**ablation.run, **{
            f"task.{k}": v for k, v in ablation.task.items()}}.items())
        raise ValueError(f"ablation={config.ablation} sets {sets}, which {', '.join(conflicts)} "
                         "contradicts: drop it")
    if not ablation.run and not ablation.task:
        return config
    return replace(config, **ablation.run,
                   task_overrides={**config.task_overrides, **ablation.task})


def fit_config(config: RunConfig, task: TaskSpec) -> FitConfig:
    """The reward fit's settings: the task's window and batch size, and the ablation's."""
    return FitConfig(max_labels=task.label_window, batch_size=task.fit_batch_size,
                     **ABLATION_SETTINGS[config.ablation].fit)


def net_spec(config: RunConfig, task: TaskSpec, obs_space: Any, act_space: Any
             ) -> RewardNetSpec:
    """The reward nets of a preference run for the task's spaces (the ablation's dropout)."""
    return RewardNetSpec(obs_space, act_space, members=config.members,
                         target_std=task.reward_std, **ABLATION_SETTINGS[config.ablation].nets)


def make_placement(config: RunConfig) -> Placement:
    """One process, or Ray (a local one, or the cluster at ``address``)."""
    if config.placement == "ray" or config.address:
        return RayPlacement(config.address or None, worker_cpus=config.worker_cpus,
                            render_gpus=config.render_gpus, role_gpus=config.role_gpus,
                            worker_gpus=config.worker_gpus)
    return LocalPlacement()


def render_workers(config: RunConfig) -> int:
    """Render workers a run draws its clips on (human feedback only)."""
    return config.render_workers if config.feedback == "human" else 0


def label_schedule(config: RunConfig, task: TaskSpec) -> LabelSchedule:
    """The task's label schedule for the run's budget and length (Appendix A)."""
    mode: Any = config.schedule
    if task.label_schedule == "atari":  # 500 labels up front, then ∝ 5e6/(T+5e6) frames
        from prefdist.envs.atari import FRAMESKIP

        schedule = LabelSchedule.atari(config.labels, config.steps, mode=mode,
                                       frames_per_step=FRAMESKIP)
    else:
        schedule = LabelSchedule(budget=config.labels, total_steps=config.steps, mode=mode,
                                 initial_fraction=config.initial_fraction)
    if config.initial_labels > 0:
        schedule = replace(schedule, initial_labels=min(config.initial_labels, config.labels))
    return schedule


def fit_ratio(config: RunConfig, task: TaskSpec) -> float:
    """Comparisons (per member) the continuous fitter fits per RL env step: the run's
    setting, else the task's (the paper's 0.1; less for Atari's reward CNN on a CPU)."""
    return config.fit_ratio or task.fit_ratio


@dataclass
class Roles:
    """The handles of one run's roles."""

    workers: WorkerGroup
    learner: Handle[LearnerRole]
    reward: Handle[RewardModelRole] | None  # None: the run learns from the true reward
    schedule: LabelSchedule | None
    identities: dict[str, dict[str, Any]]  # learner, reward_model: node and pid

    def close(self) -> None:
        if self.reward is not None:
            with contextlib.suppress(WorkerLost):  # lost with its node: nothing to close
                self.reward.ask(RewardModelRole.close)
        self.workers.close()


def check_init_sources(config: RunConfig, task: TaskSpec) -> InitSources | None:
    """``init_labels`` and ``init_reward`` checked against a new run (see
    :func:`prefdist.runtime.transfer.check_init`): a driver calls it before it writes the
    run directory, so that a mismatch leaves nothing behind, and hands the result to
    :func:`build_roles`. None when the run has neither."""
    if not config.init_labels and not config.init_reward:
        return None
    return check_init(config, task, reward_net_spec(config, task))


def build_roles(config: RunConfig, task: TaskSpec, rl: RLPreset, placement: Placement,
                run_dir: RunDir, resumed: dict[str, Any] | None,
                notice: Callable[[str], None], devices: Devices | None = None,
                init: InitSources | None = None) -> Roles:
    """Every role of the run, on ``devices`` (the placement's :meth:`Placement.place_devices`;
    None: all on the CPU). A new run with ``init_labels`` or ``init_reward`` starts its
    reward model from them: ``init`` as :func:`check_init_sources` returned it (checked
    here when not given); a resumed run ignores them (its store and checkpoint hold them)."""
    devices = devices or Devices()
    probe = make_env(task)
    obs_space, act_space = probe.observation_space, probe.action_space
    probe.close()
    preferences = config.feedback != "true-reward"
    spec = net_spec(config, task, obs_space, act_space) if preferences else None
    if resumed is not None:
        init = None
    elif init is None and spec is not None:
        init = check_init(config, task, spec)
    # Resumed workers get fresh env and action-noise streams rather than replaying the ones
    # the run started with (still a function of the seed and the checkpoint).
    worker_seed = config.seed if resumed is None else config.seed + 7919 * int(resumed["update"])
    workers = [placement.spawn(Kind.WORKER, EnvWorker, task, rl, spec, worker_seed, i,
                               devices.worker)
               for i in range(config.workers)]
    learner = placement.spawn(Kind.LEARNER, LearnerRole, obs_space, act_space, rl, config.seed,
                              devices.learner, config.amp)
    reward, schedule = (build_reward_role(config, task, spec, placement, run_dir, devices,
                                          init, notice)
                        if spec is not None else (None, None))
    group = WorkerGroup(workers, placement.share,
                        restarts=int(resumed.get("worker_restarts", 0)) if resumed else 0,
                        notice=notice)
    named: dict[str, Handle[Any]] = {"learner": learner}
    if reward is not None:
        named["reward_model"] = reward
    identities = dict(zip(named, gather([h.call(RoleIdentity.identity)
                                         for h in named.values()]), strict=True))
    return Roles(group, learner, reward, schedule, identities)


def reward_net_spec(config: RunConfig, task: TaskSpec) -> RewardNetSpec:
    """The reward nets of a preference run, for the spaces of the task's env."""
    probe = make_env(task)
    obs_space, act_space = probe.observation_space, probe.action_space
    probe.close()
    return net_spec(config, task, obs_space, act_space)


def build_reward_role(config: RunConfig, task: TaskSpec, spec: RewardNetSpec,
                      placement: Placement, run_dir: RunDir, devices: Devices,
                      init: InitSources | None = None,
                      notice: Callable[[str], None] = lambda message: None,
                      ) -> tuple[Handle[RewardModelRole], LabelSchedule]:
    """The reward-model role of a preference run (with the in-process oracle for oracle
    feedback) and its label schedule; ``init``: what it starts from (init_labels,
    init_reward; None on a resume)."""
    schedule = label_schedule(config, task)
    role_config = RewardRoleConfig(
        fit=fit_config(config, task),
        buffer_capacity=task.buffer_capacity, norm_steps=task.norm_steps,
        selection=config.selection, lease_seconds=config.lease_seconds,
        labels_per_query=config.labels_per_query, device=devices.reward, amp=config.amp,
        reserve=query_reserve(config), fresh_queries=config.fresh_queries,
        oracle_lag=config.oracle_lag)
    oracle = SyntheticOracle(seed=config.seed) if config.feedback == "oracle" else None
    init_labels = str(init.labels) if init is not None and init.labels else None
    reward = placement.spawn(Kind.REWARD_MODEL, RewardModelRole, spec, role_config, schedule,
                             str(run_dir.labels), config.seed, oracle, init_labels,
                             init.reward if init is not None else None)
    if init is not None:
        _tell_init(init, schedule, notice)
    return reward, schedule


def _tell_init(init: InitSources, schedule: LabelSchedule,
               notice: Callable[[str], None]) -> None:
    if init.labels is not None:
        ask = max(0, schedule.budget - init.label_count)
        notice(f"init_labels: {init.label_count} labels from {init.labels}, fitted on from "
               f"the start; they count toward the label budget ({schedule.budget}): up to "
               f"{ask} new ones will be asked for")
    if init.reward_from is not None:
        notice(f"init_reward: the reward model starts from {init.reward_from}'s latest "
               "checkpoint; no pretraining, RL starts on it at once")


def query_reserve(config: RunConfig) -> int:
    """Queries the run offers ahead of its label schedule where labels come from outside
    the process, rendered but leased only once the schedule owes them (see
    :mod:`prefdist.runtime.query_source`): its ``render_depth``, so that the renderer has
    that many drawn before the schedule releases them. 0 with the in-process oracle and
    with ``await_labels`` (each update waits for every query offered)."""
    return config.render_depth if config.feedback == "human" and not config.await_labels else 0


def run_tokens(config: RunConfig, run_dir: RunDir, tokens: TokenTable | None
               ) -> tuple[TokenTable, str, dict[str, str]]:
    """The run's token table, where it comes from (a file, or ``$PREFDIST_TOKENS``) and the
    tokens of RUN_DIR/tokens.json to print (labeler id -> token; none when the run brings its
    own). A fresh RUN_DIR/tokens.json holds an admin (``local``) and an ``oracle`` token, and
    for human feedback a ``labeler`` token too; an existing one (a resumed run) is kept as it
    is, so a token its admin removed stays removed."""
    from prefdist.services.auth import TOKENS_ENV, Identity, Role, generate_tokens

    if tokens is not None:
        return tokens, config.tokens_file, {}
    if os.environ.get(TOKENS_ENV):
        return TokenTable.from_env(), f"${TOKENS_ENV}", {}
    # Someone labels a human-feedback run: a labeler token of its own (the admin token sees
    # everyone's statistics and lists every label, which a labeler has no need of).
    identities = [Identity("local", Role.ADMIN), Identity("oracle", Role.ORACLE)]
    if config.serve_only:  # the RL code that streams experience and reads r̂
        identities.append(Identity("agent", Role.AGENT))
    if config.feedback == "human":
        identities.append(Identity("labeler", Role.LABELER))
    generated = generate_tokens(run_dir.tokens, identities)
    return TokenTable.from_file(run_dir.tokens), str(run_dir.tokens), generated


def start_services(config: RunConfig, task: TaskSpec, placement: Placement, run_dir: RunDir,
                   reward: Handle[RewardModelRole], tokens: TokenTable | None,
                   run_status: dict[str, Any], node: str,
                   notice: Callable[[str], None]) -> dict[str, Any]:
    """Start the public services in the reward model's process (with render workers for
    human feedback); write services.json (address, where the tokens are), say how to
    connect, and return what services.json holds."""
    from prefdist.envs.instructions import instructions_for
    from prefdist.render.frames import RenderSettings
    from prefdist.runtime.serving import ClipSettings, ServeSettings
    from prefdist.services.labeling import TaskDescription

    tokens, where, generated = run_tokens(config, run_dir, tokens)
    clips, renderers = None, []
    if config.feedback == "human":
        width, height = config.clip_dimensions()
        settings = RenderSettings(width=width, height=height)
        renderers = [placement.spawn(Kind.RENDER, RenderWorker, task, settings)
                     for _ in range(render_workers(config))]
        clips = ClipSettings(
            root=str(run_dir.clips), task=task, render=settings, depth=config.render_depth,
            fps=config.clip_fps,
            max_bytes=int(config.clip_store_mb * 1e6) if config.clip_store_mb else None,
            keep_labeled=config.keep_labeled_clips, side_by_side=config.side_by_side_clips)
    server = config.server_config()
    serve = ServeSettings(server, tokens,
                          TaskDescription(task.name, task.env_id,
                                          instructions_for(task.env_id, task.name)),
                          clips, experience_settings(config, task, run_dir,
                                                     server.max_message_bytes))
    address = reward.ask(RewardModelRole.serve, serve, run_status, renderers)
    services = {"address": address, "tokens": where, "tls": bool(config.tls_cert), "node": node}
    run_dir.write_services(services)
    lines = [f"serving LabelingService, RewardModelService, TrainerService and "
             f"ExperienceService on {address} (tokens: {where})"]
    if "agent" in generated:
        sends = ("oracle" if config.feedback == "oracle" else "agent")
        lines.append(f"  your RL code: env = PreferenceEnv(env, target={address!r}, "
                     f"token={generated[sends]!r})  (from prefdist.integrations import "
                     "PreferenceEnv" + ("; the oracle token, since the synthetic oracle "
                                        "judges by the true rewards it sends)"
                                        if sends == "oracle" else ")"))
        lines.append(f"  an agent token: {generated['agent']}")
    if "oracle" in generated:
        lines.append(f"  synthetic oracle: prefdist oracle --target {address} "
                     f"--token {generated['oracle']}")
    if "local" in generated:
        lines.append(f"  your admin token: {generated['local']}")
    if "labeler" in generated:
        lines.append(f"  a labeler token: {generated['labeler']}")
    if config.feedback == "human":
        lines.append(f"  label it yourself: {_labeler_command()} --target "
                     f"{address}, then open http://127.0.0.1:8080/ and sign in with "
                     + ("the labeler token" if "labeler" in generated else
                        "a labeler or admin token"))
    if not where.startswith("$"):
        lines.append(f"  add or revoke tokens: edit {where}, then kill -HUP {os.getpid()}")
    notice("\n".join(lines))
    return services


def experience_settings(config: RunConfig, task: TaskSpec, run_dir: RunDir,
                        max_message_bytes: int) -> ExperienceSettings:
    """ExperienceService's settings: the task's spaces and render state (from one probe of
    its env), the segment length, whether chunks must carry true rewards (the in-process
    oracle judges by them) and, for a run without a learner, the step budget."""
    from prefdist.envs import RENDER_STATE_KEY
    from prefdist.runtime.serving import ExperienceSettings
    from prefdist.services.experience import experience_spec

    probe = make_env(task)
    try:
        _, info = probe.reset(seed=config.seed)
        spec = experience_spec(task.name, task.env_id, probe.observation_space,
                               probe.action_space, task.segment_length,
                               dict(info.get(RENDER_STATE_KEY, {})),
                               true_rewards_required=config.feedback == "oracle",
                               oracle_reward=task.oracle, max_message_bytes=max_message_bytes)
    finally:
        probe.close()
    return ExperienceSettings(spec, str(run_dir.experience),
                              config.steps if config.serve_only else None)


def resolved_config(config: RunConfig, task: TaskSpec, rl: RLPreset) -> dict[str, Any]:
    """What config.json records of a new run: its settings (an ablation's applied, see
    :func:`ablated`), the task, the learner and, for a preference run, the reward fit's
    settings and the reward nets' members and dropout (None: the net's own default)."""
    resolved: dict[str, Any] = {"run": asdict(config), "task": asdict(task), "rl": repr(rl)}
    if config.feedback != "true-reward":
        nets = {"members": config.members, "dropout": None,
                **ABLATION_SETTINGS[config.ablation].nets}
        resolved.update(fit=asdict(fit_config(config, task)), reward_nets=nets)
    return resolved


def learner_preset(config: RunConfig, task: TaskSpec) -> RLPreset:
    """The learner's collection shape and settings for the run (``envs_per_worker``).

    TRPO on the true reward learns without the task's entropy bonus: the paper adds it
    "when learning from the reward predictor" (Appendix A.1), as the one setting it changed
    from TRPO's usual ones (Section 2.2.1), so its true-reward baseline had none. A2C's
    bonus (0.01) is one of A2C's standard settings (A.2) and stays for both."""
    rl = rl_preset_for(task)
    if config.feedback == "true-reward" and task.learner == "trpo":
        rl = replace(rl, learner=replace(rl.learner, ent_coef=0.0))
    return replace(rl, n_envs=config.envs_per_worker) if config.envs_per_worker else rl


def _labeler_command() -> str:
    """How to start the web labeler from here: this interpreter (the venv prefdist runs in)
    and the checkout's tools/labeler/serve.py (relative to the working directory where it
    lies below it)."""
    script = Path(__file__).resolve().parents[2] / "tools" / "labeler" / "serve.py"
    if not script.exists():  # an installed prefdist: the labeler is in the source tree
        return f"{sys.executable} tools/labeler/serve.py (from a prefdist checkout)"
    with contextlib.suppress(ValueError):
        script = script.relative_to(Path.cwd())
    return f"{sys.executable} {script}"
