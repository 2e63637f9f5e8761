"""The task registry: what to run, with which paper modifications, and how to build its env.

A :class:`TaskSpec` is plain typed data (picklable, so it can travel to Ray actors), and
:func:`make_env` is the one place that turns it into an env. Presets follow Appendix A.1 of
Christiano et al. (2017) on Gymnasium's v5 MuJoCo tasks: torque (control) costs removed from
the oracle's reward, early termination replaced by a penalty, 1.5 s clips, TRPO with
γ 0.995, λ 0.97, entropy bonus 0.01 (0.001 for Swimmer), predicted reward normalised to
std 1.

Clip length note: the paper says 1.5 s is "15 to 60 timesteps depending on the task". That
range matches rl-teacher's nominal per-task frame rates (10-40 fps), not the simulators'
control steps; here a clip is 1.5 s of *simulated* time, ``round(1.5 / env.dt)`` steps, so
Hopper (dt 0.008) gets 188-step clips. Override ``segment_steps`` to get shorter ones:
the paper's own step counts are 60 (Hopper, Swimmer), 45 (Walker2d) and 15 (Reacher, the
pendulums); docs/fidelity.md (deviation 1) gives the table and why seconds were taken.
"""

from __future__ import annotations

import functools
import logging
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

import gymnasium as gym
from gymnasium import spaces

from prefdist.envs.wrappers import (
    BASE_ORACLE_REWARDS,
    HideReward,
    NoTermination,
    OracleReward,
    SeedOnFirstReset,
)

# Clip length for envs that expose no dt (e.g. MountainCarContinuous): the paper's Atari
# clip length, the only step-count clip length it gives.
DEFAULT_SEGMENT_STEPS_WITHOUT_DT = 25
# Used when a generic env id registers no TimeLimit: episodes must end for segments and
# returns to be defined, and 1000 is the MuJoCo tasks' length.
DEFAULT_EPISODE_STEPS = 1000

# Early-termination tasks: per unhealthy step the oracle loses the healthy bonus (v5 pays it
# only while healthy) *and* pays a penalty equal to that bonus, so an unhealthy step is worth
# as far below "standing still" as a healthy one is above zero (a gap of 2x the bonus per
# step). That is enough: with fixed-length episodes a fall costs the gap on every remaining
# step, far more than the burst of forward speed a dive buys (under random actions a fallen
# Hopper's |x-velocity| peaks at ~2.3 m/s and averages ~0), so "stay up" dominates as it did
# with termination. A much larger penalty would make nearly every comparison of early,
# random-policy clips (25% of all labels) about falling alone and teach little about
# moving forward.
LOCOMOTION_TERMINATION_PENALTY = 1.0  # Hopper/Walker2d/Ant: healthy_reward is 1
INVERTED_PENDULUM_TERMINATION_PENALTY = 1.0  # survive bonus is 1
INVERTED_DOUBLE_PENDULUM_TERMINATION_PENALTY = 10.0  # healthy_reward is 10


@dataclass(frozen=True)
class TaskSpec:
    """Everything a run needs to know about its task, as plain typed data.

    ``segment_steps``, when set, is the clip length in steps and wins over
    ``segment_seconds``; otherwise the length is ``segment_seconds`` of simulated time (see
    :attr:`segment_length`). ``oracle`` names a function in
    :data:`prefdist.envs.wrappers.BASE_ORACLE_REWARDS`; ``termination_penalty`` is charged
    per unhealthy step when ``no_termination`` is set. ``learner_overrides`` is free-form
    per-task hyperparameters for the learner (the learner validates its own keys).
    """

    name: str
    env_id: str
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    segment_seconds: float | None = 1.5
    segment_steps: int | None = None
    learner: str = "trpo"
    gamma: float = 0.995
    lam: float = 0.97
    entropy_coef: float = 0.01
    reward_std: float = 1.0
    oracle: str = "env"
    # The oracle's per-step reward is clipped to [-reward_clip, reward_clip] (Atari: 1).
    reward_clip: float | None = None
    no_termination: bool = False
    termination_penalty: float = 0.0
    episode_steps: int = DEFAULT_EPISODE_STEPS
    learner_overrides: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    # Atari only (``ALE/...`` ids, built by prefdist.envs.atari.make_atari_env): blank the
    # score area the agent sees (the paper's default), and draw labelers' clips from the
    # unmasked RGB frames instead of the masked 84x84 frames the agent sees.
    score_mask: bool = True
    clip_unmasked: bool = False
    # Reward-model settings the paper fixes per domain: epochs of fitting on the initial
    # labels before RL starts, and how many of the latest labels are trained on (None: all).
    pretrain_epochs: int = 50
    label_window: int | None = None
    # Comparisons per minibatch step of the reward fit (the paper gives none). On a CPU the
    # reward CNN's step costs seconds; smaller batches buy more steps for the same time.
    fit_batch_size: int = 64
    # The reward-model role's per-domain constants: segments kept for query selection, steps
    # r̂'s normalisation is refreshed on after each fit round, the label schedule of Appendix
    # A ("mujoco": a fraction up front, then ∝ 2e6/(T+2e6); "atari": 500 up front, then
    # ∝ 5e6/(T+5e6) frames), and the comparisons (per member) the continuous fitter fits
    # per RL env step: the paper's "1 label per 10 RL timesteps" (Appendix A.2).
    buffer_capacity: int = 2000
    norm_steps: int = 20_000
    label_schedule: str = "mujoco"
    fit_ratio: float = 0.1

    def __post_init__(self) -> None:
        # Own copies, so a caller mutating its dict cannot change a frozen spec (plain dicts
        # rather than read-only proxies, which do not pickle).
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        object.__setattr__(self, "learner_overrides", dict(self.learner_overrides))
        problems = []
        if not self.name:
            problems.append("name must be non-empty")
        if not self.env_id:
            problems.append("env_id must be non-empty")
        if not self.learner:
            problems.append("learner must be non-empty")
        if self.segment_steps is None and self.segment_seconds is None:
            problems.append("set segment_seconds or segment_steps")
        if self.segment_seconds is not None and not self.segment_seconds > 0:
            problems.append(f"segment_seconds must be > 0, got {self.segment_seconds}")
        if self.episode_steps < 1:
            problems.append(f"episode_steps must be >= 1, got {self.episode_steps}")
        if self.segment_steps is not None and not 1 <= self.segment_steps <= self.episode_steps:
            problems.append(
                f"segment_steps must be in [1, episode_steps={self.episode_steps}] (a segment"
                f" never straddles an episode end), got {self.segment_steps}"
            )
        if not 0 < self.gamma <= 1:
            problems.append(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 <= self.lam <= 1:
            problems.append(f"lam must be in [0, 1], got {self.lam}")
        if not self.entropy_coef >= 0:
            problems.append(f"entropy_coef must be >= 0, got {self.entropy_coef}")
        if not self.reward_std > 0:
            problems.append(f"reward_std must be > 0, got {self.reward_std}")
        if not (math.isfinite(self.termination_penalty) and self.termination_penalty >= 0):
            problems.append(
                f"termination_penalty must be finite and >= 0, got {self.termination_penalty}"
            )
        if self.label_schedule not in ("mujoco", "atari"):
            problems.append(f"label_schedule must be 'mujoco' or 'atari', got "
                            f"{self.label_schedule!r}")
        if self.fit_batch_size < 1:
            problems.append(f"fit_batch_size must be >= 1, got {self.fit_batch_size}")
        if self.buffer_capacity < 2:
            problems.append(f"buffer_capacity must be >= 2, got {self.buffer_capacity}")
        if self.norm_steps < 1:
            problems.append(f"norm_steps must be >= 1, got {self.norm_steps}")
        if not (math.isfinite(self.fit_ratio) and self.fit_ratio > 0):
            problems.append(f"fit_ratio must be a finite number > 0, got {self.fit_ratio}")
        if self.oracle not in BASE_ORACLE_REWARDS:
            known = sorted(BASE_ORACLE_REWARDS)
            problems.append(f"oracle must be one of {known}, got {self.oracle!r}")
        if problems:
            raise ValueError(f"task {self.name!r}: " + "; ".join(problems))

    @property
    def dt(self) -> float | None:
        """Seconds of simulated time per env step (from the env itself), None if it has none.
        Atari: 4 frames of the 60 Hz console (the paper's 25-step clips last 1.7 s)."""
        if self.is_atari:
            from prefdist.envs.atari import FRAMESKIP

            return FRAMESKIP / 60.0
        return env_dt(self.env_id, self.env_kwargs)

    @property
    def segment_length(self) -> int:
        """Clip length k in steps: ``segment_steps``, else ``segment_seconds / dt`` rounded.

        Rounds half up (1.5 s / 0.04 s = 37.5 → 38), at least 1, and at most
        ``episode_steps``: segments never straddle an episode end, so a longer one could
        never be cut (Reacher's 50-step episodes last 1.0 s, shorter than a 1.5 s clip).
        """
        if self.segment_steps is not None:
            return self.segment_steps
        assert self.segment_seconds is not None  # __post_init__ guarantees one is set
        dt = self.dt
        if dt is None:
            raise ValueError(
                f"task {self.name!r}: {self.env_id} has no dt, so segment_seconds cannot be"
                " turned into steps; set segment_steps"
            )
        steps = max(1, math.floor(self.segment_seconds / dt + 0.5 + 1e-9))
        return min(steps, self.episode_steps)

    @property
    def is_atari(self) -> bool:
        return is_atari_id(self.env_id)

    def oracle_reward(self) -> OracleReward:
        """The oracle's per-step reward function for this task (penalty only without ends)."""
        penalty = self.termination_penalty if self.no_termination else 0.0
        return OracleReward(self.oracle, penalty, clip=self.reward_clip)


_DT_CACHE: dict[tuple[str, str], float | None] = {}


def is_atari_id(env_id: str) -> bool:
    return env_id.startswith("ALE/")


# MuJoCo warnings that come from models prefdist does not own and that say nothing about the
# run: Gymnasium's MuJoCo XMLs still set the compiler attribute MuJoCo 3.3 deprecated, and
# MuJoCo printed "WARNING: compiler attribute 'settotalmass' is deprecated ..." at every start.
_KNOWN_MUJOCO_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)
_mujoco_log = logging.getLogger("mujoco")


def _route_mujoco_warning(message: str) -> None:
    known = message.startswith(_KNOWN_MUJOCO_WARNINGS)
    _mujoco_log.log(logging.DEBUG if known else logging.WARNING, "%s", message)


@functools.cache
def route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings (printed to stderr by default) to the ``mujoco`` logger: the
    known ones at DEBUG, every other at WARNING. Once per process, before the first MuJoCo
    model loads; a no-op without MuJoCo."""
    try:
        import mujoco
    except ImportError:
        return
    mujoco.set_mju_user_warning(_route_mujoco_warning)


def _make(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make``, with MuJoCo's warnings routed first where the env is a MuJoCo one."""
    if "mujoco" in str(gym.spec(env_id).entry_point):
        route_mujoco_warnings()
    return gym.make(env_id, **kwargs)


def env_dt(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> float | None:
    """The env's own ``unwrapped.dt`` (MuJoCo: timestep x frame_skip), cached per id+kwargs."""
    kwargs = dict(env_kwargs or {})
    key = (env_id, repr(sorted(kwargs.items())))
    if key not in _DT_CACHE:
        env = _make(env_id, **kwargs)
        try:
            dt = getattr(env.unwrapped, "dt", None)
            _DT_CACHE[key] = None if dt is None else float(dt)
        finally:
            env.close()
    return _DT_CACHE[key]


_HEALTH = {"terminate_when_unhealthy": False}  # v5 kwarg; NoTermination does the rest

PRESETS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            name="pendulum",
            env_id="Pendulum-v1",
            # Not a paper task: a quick smoke task. Its reward (angle, speed and a small
            # torque term) is left unchanged, as is its 200-step episode.
            description="quick non-paper task: swing up and balance; env reward unchanged",
            learner="ppo",
            # Pendulum needs a short horizon; these are the values PPO was tuned with on the
            # true reward (prefdist.rl.registry.PENDULUM_PPO), and no entropy bonus.
            gamma=0.95,
            lam=0.95,
            entropy_coef=0.0,
            episode_steps=200,
        ),
        TaskSpec(
            name="hopper",
            env_id="Hopper-v5",
            description="hop forward; falling is penalised, not terminal",
            env_kwargs=_HEALTH,
            oracle="healthy_forward",
            no_termination=True,
            termination_penalty=LOCOMOTION_TERMINATION_PENALTY,
        ),
        TaskSpec(
            name="walker2d",
            env_id="Walker2d-v5",
            description="walk forward; falling is penalised, not terminal",
            env_kwargs=_HEALTH,
            oracle="healthy_forward",
            no_termination=True,
            termination_penalty=LOCOMOTION_TERMINATION_PENALTY,
        ),
        TaskSpec(
            name="swimmer",
            env_id="Swimmer-v5",
            description="swim forward",
            oracle="forward",
            entropy_coef=0.001,
        ),
        TaskSpec(
            name="half-cheetah",
            env_id="HalfCheetah-v5",
            description="run forward",
            oracle="forward",
        ),
        TaskSpec(
            name="ant",
            env_id="Ant-v5",
            description="walk forward (+x); leaving the torso's z range is penalised, not terminal",
            env_kwargs=_HEALTH,
            oracle="healthy_forward",
            no_termination=True,
            termination_penalty=LOCOMOTION_TERMINATION_PENALTY,
        ),
        TaskSpec(
            name="reacher",
            env_id="Reacher-v5",
            description="move the fingertip to the target; 50-step (1 s) episodes",
            oracle="reacher",
            episode_steps=50,
        ),
        # InvertedPendulum/InvertedDoublePendulum v5 have no terminate_when_unhealthy kwarg:
        # NoTermination swallows their `terminated` and keeps stepping.
        TaskSpec(
            name="inverted-pendulum",
            env_id="InvertedPendulum-v5",
            description="keep the pole up; a fallen pole is penalised, not terminal",
            oracle="env",
            no_termination=True,
            termination_penalty=INVERTED_PENDULUM_TERMINATION_PENALTY,
        ),
        TaskSpec(
            name="inverted-double-pendulum",
            env_id="InvertedDoublePendulum-v5",
            description="keep both poles up; a fallen tip is penalised, not terminal",
            oracle="env",
            no_termination=True,
            termination_penalty=INVERTED_DOUBLE_PENDULUM_TERMINATION_PENALTY,
        ),
    )
}


# Section 3.2's novel MuJoCo behaviours, taught by a scripted preference instead of the
# authors so that they can be reproduced (the paper: 900 and 800 queries). Each oracle
# (prefdist.envs.wrappers.backflip_reward, one_leg_reward) scores what a person can check
# in the clip; the labelers' guides are in prefdist.envs.instructions.NOVEL_GUIDES.
PRESETS["hopper-backflip"] = replace(
    PRESETS["hopper"], name="hopper-backflip", oracle="backflip",
    # Turning over is the task: no penalty for leaving the healthy angle range, which
    # Hopper's own termination test (|pitch| < 0.2 rad) would charge; the oracle charges
    # lying on the ground itself.
    termination_penalty=0.0,
    description="Hopper, novel behaviour: backflips landing upright (scripted oracle: 10 "
    "per backward turn off the ground, -0.1 per step fallen, +0.02 per step upright; "
    "paper: 900 labels)")
PRESETS["half-cheetah-one-leg"] = replace(
    PRESETS["half-cheetah"], name="half-cheetah-one-leg", oracle="one_leg",
    description="HalfCheetah, novel behaviour: run forward on the back leg, the front leg "
    "held up (scripted oracle: forward speed while only the back leg touches the ground, "
    "-1 per step the front leg, torso or head does; paper: 800 labels)")


def _atari_spec(name: str, env_id: str, penalise_game_over: bool) -> TaskSpec:
    """Appendix A.2: A2C (γ 0.99, entropy 0.01), 25-step clips, r̂ normalised to std 0.05,
    one endless episode per worker; the oracle sums clipped rewards and charges every life
    lost (not in Pong)."""
    from prefdist.envs.atari import LIFE_LOSS_PENALTY, REWARD_CLIP

    return TaskSpec(
        name=name,
        env_id=env_id,
        description=f"Atari {env_id[4:-3]} from pixels; score area blanked",
        segment_seconds=None,
        segment_steps=25,
        learner="a2c",
        gamma=0.99,
        lam=1.0,
        entropy_coef=0.01,
        reward_std=0.05,
        oracle="env",  # the game score, clipped to [-1, 1]
        reward_clip=REWARD_CLIP,
        no_termination=True,  # the agent never sees a life loss or game end (make_atari_env)
        termination_penalty=LIFE_LOSS_PENALTY if penalise_game_over else 0.0,
        # The ALE ends every game by 108,000 frames (27,000 agent steps).
        episode_steps=27_000,
        pretrain_epochs=200,
        label_window=3000,
        # A segment is ~0.9 MB (25 stacks of 4x84x84 and their frames).
        buffer_capacity=500,
        # CNN forward passes are costly, and 2,000 stacks already pin a mean and std well.
        norm_steps=2000,
        label_schedule="atari",
        # A minibatch step of the reward CNN costs ~4.3 s of one core for 64 comparisons
        # (docs/benchmarks.md): the paper's 0.1 at A2C's ~240 steps/s would need 1.6 of this
        # machine's 2 cores, and RL stalls (tools/bench/atari.py: 0.15 of the true-reward
        # steps/s). A fifth of it is about what a quarter of the wall clock fitted before
        # (0.86-0.90); on a GPU, --set fit_ratio=0.1.
        fit_ratio=0.02,
    )


def _atari_presets() -> dict[str, TaskSpec]:
    from prefdist.envs.atari import ATARI_GAMES

    presets = {name: _atari_spec(name, game.env_id, game.penalise_game_over)
               for name, game in ATARI_GAMES.items()}
    # Section 3.3's novel behaviour, taught here by a scripted preference instead of a
    # person so that it can be reproduced: keep level with the other cars.
    presets["enduro-even"] = replace(
        presets["enduro"], name="enduro-even", oracle="stay_even",
        description="Enduro, novel behaviour: stay even with other cars (scripted oracle: "
        "every pass, either way, costs 1)")
    return presets


def _check_atari(spec: TaskSpec) -> None:
    """Refuse an Atari task whose score would be visible to the agent."""
    from prefdist.envs.atari import SCORE_MASKS, game_name

    game = game_name(spec.env_id)
    if spec.score_mask and game not in SCORE_MASKS:
        raise ValueError(
            f"no score mask is defined for {game} ({spec.env_id}): the agent would read its "
            f"reward off the screen. Pass --set task.score_mask=false to run it unmasked, "
            f"or add its score area to SCORE_MASKS in prefdist/envs/atari.py "
            f"(masked games: {', '.join(sorted(SCORE_MASKS))})")


PRESETS.update(_atari_presets())


def _type_name(hint: Any) -> str:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(hint))
    if hint is type(None):
        return "None"
    origin = typing.get_origin(hint)
    if origin is not None:
        return getattr(origin, "__name__", str(origin))
    return getattr(hint, "__name__", str(hint))


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """``value`` if it fits ``hint`` (ints accepted for floats; bools never for numbers)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
    else:
        options = (hint,)
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    for opt in options:
        if opt is type(None) and value is None:
            return None
        if opt is bool and isinstance(value, bool):
            return value
        if opt is int and is_number and isinstance(value, int):
            return value
        if opt is float and is_number:
            return float(value)
        if opt is str and isinstance(value, str):
            return value
        if typing.get_origin(opt) is Mapping and isinstance(value, Mapping):
            return dict(value)
    raise ValueError(
        f"override {key}={value!r}: expected {_type_name(hint)}, got {type(value).__name__}"
    )


def _apply_overrides(spec: TaskSpec, overrides: Mapping[str, Any]) -> TaskSpec:
    if not overrides:
        return spec
    hints = typing.get_type_hints(TaskSpec)
    known = [f.name for f in fields(TaskSpec)]
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in hints:
            raise ValueError(f"unknown task override {key!r}; TaskSpec fields are: {known}")
        changes[key] = _coerce(key, value, hints[key])
    # Dict-valued fields merge into the preset's, so overriding one env kwarg keeps the
    # paper's (e.g. terminate_when_unhealthy=False stays when ctrl_cost_weight changes).
    for key in ("env_kwargs", "learner_overrides"):
        if key in changes:
            changes[key] = {**getattr(spec, key), **changes[key]}
    return replace(spec, **changes)


def _generic_spec(env_id: str) -> TaskSpec:
    try:
        env = _make(env_id)
    except gym.error.Error as e:
        raise ValueError(
            f"unknown task {env_id!r}: not a preset ({', '.join(PRESETS)}) and Gymnasium"
            f" cannot make it ({e}). A Gymnasium env id with Box observation and action"
            " spaces is also accepted."
        ) from None
    try:
        for what, space in (("observation", env.observation_space), ("action", env.action_space)):
            if not isinstance(space, spaces.Box):
                raise ValueError(
                    f"{env_id} has {what} space {space}; prefdist tasks need Box observation"
                    " and action spaces"
                )
        dt = getattr(env.unwrapped, "dt", None)
        max_steps = env.spec.max_episode_steps if env.spec is not None else None
    finally:
        env.close()
    return TaskSpec(
        name=env_id,
        env_id=env_id,
        description="generic Gymnasium env: env reward and termination unchanged",
        segment_seconds=1.5 if dt is not None else None,
        segment_steps=None if dt is not None else DEFAULT_SEGMENT_STEPS_WITHOUT_DT,
        episode_steps=max_steps or DEFAULT_EPISODE_STEPS,
    )


def resolve_task(name_or_env_id: str, **overrides: Any) -> TaskSpec:
    """A preset by name, or generic defaults for a Gymnasium id, with ``overrides`` applied.

    Generic ids keep the env's own reward as the oracle's and its own termination (set
    ``no_termination=True`` to swallow it; ``termination_penalty`` then applies to the steps
    the env reports as terminal). Raises ValueError for an unknown name, a non-Box space, an
    unknown override key, a value of the wrong type, or an invalid resulting spec.
    """
    preset = PRESETS.get(name_or_env_id)
    if preset is None and is_atari_id(name_or_env_id):  # a paper game by its ALE id
        preset = next((p for p in PRESETS.values() if p.env_id == name_or_env_id), None)
    if preset is not None:
        spec = preset
    elif is_atari_id(name_or_env_id) and name_or_env_id in gym.registry:
        spec = _atari_spec(name_or_env_id, name_or_env_id, penalise_game_over=True)
    else:
        spec = _generic_spec(name_or_env_id)
    spec = _apply_overrides(spec, overrides)
    if spec.is_atari:
        _check_atari(spec)
    return spec


def make_env(spec: TaskSpec, *, seed: int | None = None, render_mode: str | None = None,
             episode_ends: bool = False, baseline: bool = False) -> gym.Env:
    """The agent-facing env for ``spec``: its reward is always 0 (:class:`HideReward` outermost).

    Atari tasks: :func:`prefdist.envs.atari.make_atari_env`; ``episode_ends`` (evaluation
    only) makes each game an episode that ends there; ``baseline`` (the true-reward
    baseline's envs) ends an episode at every life lost and reports the clipped score as
    what the baseline learns from. Other tasks ignore ``baseline``: their baseline learns
    from the oracle's reward. Otherwise the stack, inside out:
    ``gym.make`` (with ``spec.env_kwargs`` and a TimeLimit of ``spec.episode_steps``),
    :class:`NoTermination` if ``spec.no_termination``, seeding of the first reset if ``seed``
    is given, then :class:`HideReward` with the task's oracle reward.
    """
    if spec.is_atari:
        from prefdist.envs.atari import make_atari_env

        return make_atari_env(spec.env_id, seed=seed, mask=spec.score_mask,
                              record_frames=spec.clip_unmasked,
                              oracle_reward=spec.oracle_reward(),
                              episode_ends=episode_ends, baseline=baseline,
                              render_mode=render_mode)
    env = _make(
        spec.env_id,
        max_episode_steps=spec.episode_steps,
        render_mode=render_mode,
        **spec.env_kwargs,
    )
    if spec.no_termination:
        env = NoTermination(env)
    if seed is not None:
        env = SeedOnFirstReset(env, seed)
    return HideReward(env, spec.oracle_reward())


def describe_presets() -> list[dict[str, Any]]:
    """One row per preset, for ``prefdist presets``: what it is and its clip length."""
    rows = []
    for spec in PRESETS.values():
        rows.append(
            {
                "name": spec.name,
                "env_id": spec.env_id,
                "description": spec.description,
                "dt": spec.dt,
                "segment_length": spec.segment_length,
                "clip_seconds": (spec.segment_length * spec.dt if spec.dt is not None else None),
                "episode_steps": spec.episode_steps,
                "learner": spec.learner,
                "gamma": spec.gamma,
                "lam": spec.lam,
                "entropy_coef": spec.entropy_coef,
                "reward_std": spec.reward_std,
                "oracle": spec.oracle,
                "no_termination": spec.no_termination,
                "termination_penalty": spec.termination_penalty,
            }
        )
    return rows
