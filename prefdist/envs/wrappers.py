"""The paper's env modifications as Gymnasium wrappers, and the oracle's reward functions.

:class:`HideReward` is invariant 1 made structural: it is the outermost wrapper of every env
:func:`prefdist.envs.tasks.make_env` builds, and whatever the agent steps gets reward 0.0 and
an ``info`` holding only the two prefdist keys. The oracle's reward rides in
``info[TRUE_REWARD_KEY]`` for the segment recorder; every other info entry is dropped, because
MuJoCo's ``reward_forward``/``x_velocity`` (and Atari's ``lives``, or an ``episode`` return
from ``RecordEpisodeStatistics``) would hand the agent its reward by another door.

:class:`NoTermination` removes agent-dependent episode ends (Appendix A: termination "encodes
information about the task"), marking instead each step on which the env would have ended the
episode, so that the oracle can charge a penalty the agent has to learn from preferences.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from prefdist.envs import RENDER_STATE_KEY, TRAIN_REWARD_KEY, TRUE_REWARD_KEY

# Set by NoTermination on every step: True where the env would have ended the episode
# (fallen over, pole down). Only oracle rewards read it; HideReward strips it from what the
# agent sees, since it is exactly the termination signal Appendix A removes.
UNHEALTHY_KEY = "prefdist.unhealthy"

OracleRewardFn = Callable[[gym.Env, Any, float, Mapping[str, Any]], float]
"""``(env, obs, env_reward, info) -> oracle reward`` for one step; ``env`` is the wrapped env
below :class:`HideReward`, ``info`` the step's full info (MuJoCo v5 reward terms included)."""


def _info_term(info: Mapping[str, Any], key: str, base: str) -> float:
    try:
        return float(info[key])
    except KeyError:
        raise KeyError(
            f"oracle reward {base!r} needs info[{key!r}], which this env does not report "
            f"(info keys: {sorted(info)}); pick another oracle for this task"
        ) from None


def env_reward(env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
    """The env's own reward: for tasks whose reward has no hidden terms (Pendulum, generic ids,
    InvertedPendulum's survive bonus, InvertedDoublePendulum's distance/velocity penalties,
    which a viewer can see)."""
    return float(reward)


def forward_reward(env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
    """Swimmer, HalfCheetah: forward velocity only; the control cost is dropped (A.1)."""
    return _info_term(info, "reward_forward", "forward")


def reacher_reward(env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
    """Reacher: negative fingertip-target distance only; the control cost is dropped (A.1)."""
    return _info_term(info, "reward_dist", "reacher")


def healthy_forward_reward(env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
    """Hopper, Walker2d, Ant: forward velocity plus the healthy bonus while healthy.

    Dropped: the control cost (torques are invisible, A.1) and, for Ant, the contact cost: it
    is a penalty on contact *forces* (``cfrc_ext``), just as invisible in a clip as torques,
    and tiny anyway (weight 5e-4). The original rl-teacher Ant oracle also used the forward
    term alone. v5 already pays ``reward_survive`` only while healthy; the explicit check
    keeps that true for envs made with a different ``healthy_reward`` convention.
    """
    forward = _info_term(info, "reward_forward", "healthy_forward")
    if info.get(UNHEALTHY_KEY, False):
        return forward
    return forward + _info_term(info, "reward_survive", "healthy_forward")


# Enduro keeping level with other cars (Section 3.2's novel Atari behaviour, scripted): the
# console frame's rows that the player's car covers at every speed (its 11 rows start at
# y = 139-144 as it speeds up), the columns left of the playfield (the console's black
# border), the colour of the player's car and of the road's edges (both drawn in it), how
# many other-coloured pixels in those rows make a car level with the player's, and what
# each step with one there earns.
ENDURO_LEVEL_ROWS = slice(144, 150)
ENDURO_PLAYFIELD_LEFT = 8
ENDURO_PLAYER_RGB = (192, 192, 192)
ENDURO_LEVEL_MIN_PIXELS = 4
ENDURO_LEVEL_BONUS = 0.1


def car_level_with_player(frame: np.ndarray) -> bool:
    """Whether another car is level with the player's in an Enduro console frame
    (``(210, 160, 3)`` RGB): some of its pixels lie in the rows the player's car covers.

    In those rows each row's most common colour is the ground (grass, snow, fog or night),
    the player's car and the road's edges are :data:`ENDURO_PLAYER_RGB`, and anything else
    is another car (by day its body, at night its tail lights): at least
    :data:`ENDURO_LEVEL_MIN_PIXELS` such pixels count as one beside the player's."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"an Enduro frame is (210, 160, 3) RGB, got {frame.shape}")
    band = frame[ENDURO_LEVEL_ROWS, ENDURO_PLAYFIELD_LEFT:].astype(np.int32)
    colours = (band[..., 0] << 16) | (band[..., 1] << 8) | band[..., 2]
    r, g, b = ENDURO_PLAYER_RGB
    other = colours != ((r << 16) | (g << 8) | b)
    for row, row_other in zip(colours, other, strict=True):
        values, counts = np.unique(row, return_counts=True)
        row_other &= row != values[counts.argmax()]
    return int(other.sum()) >= ENDURO_LEVEL_MIN_PIXELS


def stay_even_reward(env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
    """Enduro's novel behaviour, "keep alongside other cars", as what a person can check in
    a clip: every step with another car level with the player's earns
    :data:`ENDURO_LEVEL_BONUS` (:func:`car_level_with_player`, on the console's current
    frame), and every pass the game scores costs 1, either way (Enduro scores +1 for a car
    passed and -1 for being passed by one passed before). So the best a driver can do is
    draw level with a car and hold its speed there. Crawling along, as a random policy does,
    earns only the moments in which faster cars overtake it (about 11% of steps, and the
    game does not score those), racing earns a charge per car."""
    frame = env.unwrapped.ale.getScreenRGB()  # type: ignore[attr-defined]
    level = ENDURO_LEVEL_BONUS if car_level_with_player(frame) else 0.0
    return level - abs(float(reward))


def floor_contacts(env: gym.Env) -> frozenset[str]:
    """Names of the MuJoCo geoms touching the geom named ``floor`` in the env's current
    state (``data.contact``, as the last ``mj_step`` or ``mj_forward`` found it)."""
    import mujoco

    base = env.unwrapped
    model, data = base.model, base.data  # type: ignore[attr-defined]
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    touching = set()
    for i in range(data.ncon):
        g1, g2 = int(data.contact[i].geom1), int(data.contact[i].geom2)
        if floor in (g1, g2):
            touching.add(model.geom(g2 if g1 == floor else g1).name)
    return frozenset(touching)


# Hopper backflips (Section 3.2's novel behaviour, scripted): the points for one whole
# backward turn of the torso, and per step, the charge for lying on the ground and the
# bonus for standing upright (the torso within BACKFLIP_UPRIGHT_RADIANS of vertical, its
# centre at least BACKFLIP_UPRIGHT_HEIGHT above the floor: Hopper stands at 1.25 m).
BACKFLIP_POINTS_PER_TURN = 10.0
BACKFLIP_FALLEN_PENALTY = 0.1
BACKFLIP_UPRIGHT_BONUS = 0.02
BACKFLIP_UPRIGHT_RADIANS = 0.4
BACKFLIP_UPRIGHT_HEIGHT = 1.0
_HOPPER_BODY_GEOMS = frozenset({"torso_geom", "thigh_geom"})  # touching the floor: fallen


def backflip_reward(env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
    """Hopper's novel behaviour, "a sequence of backflips, landing upright each time", as
    what a person can check in a clip: every backward turn of the torso while the body is
    off the ground scores BACKFLIP_POINTS_PER_TURN (pro rata, per step: the pitch rate
    times dt; turning forward scores as much below zero), every step the torso or thigh
    lies on the floor costs BACKFLIP_FALLEN_PENALTY (and turns there do not count: rolling
    is no flip), and every step standing upright earns BACKFLIP_UPRIGHT_BONUS, so that a
    flip must end on the foot. Hopper's pitch joint ``rooty`` turns about +y: a positive
    rate tips the torso forward (toward +x, where it hops), so backward is ``-qvel[2]``."""
    base = env.unwrapped
    qpos, qvel, dt = base.data.qpos, base.data.qvel, float(base.dt)  # type: ignore[attr-defined]
    if floor_contacts(env) & _HOPPER_BODY_GEOMS:
        return -BACKFLIP_FALLEN_PENALTY
    turns = -float(qvel[2]) * dt / (2 * np.pi)
    pitch = float(np.arctan2(np.sin(qpos[2]), np.cos(qpos[2])))  # wrapped to (-pi, pi]
    upright = abs(pitch) < BACKFLIP_UPRIGHT_RADIANS and float(qpos[1]) >= BACKFLIP_UPRIGHT_HEIGHT
    return BACKFLIP_POINTS_PER_TURN * turns + (BACKFLIP_UPRIGHT_BONUS if upright else 0.0)


# HalfCheetah on one leg: the geoms that must stay off the floor (the front leg, the torso
# and the head), and what each step on which one touches it costs.
ONE_LEG_OFF_GROUND = frozenset({"fthigh", "fshin", "ffoot", "torso", "head"})
ONE_LEG_TOUCH_PENALTY = 1.0


def one_leg_reward(env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
    """HalfCheetah's novel behaviour, "moving forward while standing on one leg", as what
    a person can check in a clip: on steps where only the back leg touches the ground (or
    nothing does, mid-hop) the reward is the forward speed (m/s of the root along +x); a
    step on which the front leg, the torso or the head touches the ground costs
    ONE_LEG_TOUCH_PENALTY whatever the speed, so running on both legs is worse than
    standing on the back leg."""
    if floor_contacts(env) & ONE_LEG_OFF_GROUND:
        return -ONE_LEG_TOUCH_PENALTY
    return float(env.unwrapped.data.qvel[0])  # type: ignore[attr-defined]


BASE_ORACLE_REWARDS: dict[str, OracleRewardFn] = {
    "env": env_reward,
    "forward": forward_reward,
    "reacher": reacher_reward,
    "healthy_forward": healthy_forward_reward,
    "stay_even": stay_even_reward,
    "backflip": backflip_reward,
    "one_leg": one_leg_reward,
}
"""Oracle reward functions by the name a :class:`~prefdist.envs.tasks.TaskSpec` uses."""


@dataclass(frozen=True)
class OracleReward:
    """A named base reward, clipped to ``[-clip, clip]`` when ``clip`` is set, minus
    ``termination_penalty`` on every unhealthy step.

    A picklable value (not a closure) so that an env factory can travel to a Ray actor.
    The penalty applies only where :class:`NoTermination` (or, for Atari,
    :class:`prefdist.envs.atari.ContinuousEpisode`) marked the step unhealthy. Atari's
    oracle clips (§3.3: "we clipped rewards and effectively only predicted the sign").
    """

    base: str = "env"
    termination_penalty: float = 0.0
    clip: float | None = None

    def __post_init__(self) -> None:
        if self.base not in BASE_ORACLE_REWARDS:
            raise ValueError(
                f"unknown oracle reward {self.base!r}; known: {sorted(BASE_ORACLE_REWARDS)}"
            )
        if not np.isfinite(self.termination_penalty) or self.termination_penalty < 0:
            raise ValueError(
                f"termination_penalty must be finite and >= 0, got {self.termination_penalty}"
            )
        if self.clip is not None and not (np.isfinite(self.clip) and self.clip > 0):
            raise ValueError(f"clip must be finite and > 0 (or None), got {self.clip}")

    def __call__(self, env: gym.Env, obs: Any, reward: float, info: Mapping[str, Any]) -> float:
        value = BASE_ORACLE_REWARDS[self.base](env, obs, reward, info)
        if self.clip is not None:
            value = min(max(value, -self.clip), self.clip)
        if info.get(UNHEALTHY_KEY, False):
            value -= self.termination_penalty
        return value


def render_state(env: gym.Env) -> dict[str, np.ndarray]:
    """Copies of what a renderer needs to redraw ``env`` as it is now.

    MuJoCo: ``qpos``/``qvel`` (``set_state`` plus a forward pass reproduces the frame).
    Classic control (Pendulum, MountainCar, ...): the ``state`` vector their ``render`` draws.
    Anything else: empty; such tasks need another way to be shown (e.g. frames for Atari).
    """
    base = env.unwrapped
    data = getattr(base, "data", None)
    if data is not None and hasattr(data, "qpos") and hasattr(data, "qvel"):
        return {
            "qpos": np.array(data.qpos, dtype=np.float64),
            "qvel": np.array(data.qvel, dtype=np.float64),
        }
    state = getattr(base, "state", None)
    if isinstance(state, np.ndarray) or (
        isinstance(state, tuple | list) and all(isinstance(x, int | float) for x in state)
    ):
        return {"state": np.array(state, dtype=np.float64)}
    return {}


class HideReward(gym.Wrapper):
    """Reward 0.0 to the agent; the oracle's reward and render state go into ``info``.

    ``info`` after ``reset`` is ``{RENDER_STATE_KEY: ...}``; after ``step`` it is
    ``{TRUE_REWARD_KEY: float, RENDER_STATE_KEY: ...}``, plus only the keys listed in
    ``keep_info`` (default none): every other key is dropped, since env info commonly carries
    reward terms. Render state describes the state the returned observation was taken in.
    With ``train_reward`` (envs built for the true-reward baseline only) each step's info
    also holds ``TRAIN_REWARD_KEY``: what that baseline learns from.
    """

    def __init__(
        self,
        env: gym.Env,
        oracle_reward: OracleRewardFn = env_reward,
        *,
        keep_info: Collection[str] = (),
        frames_key: str | None = None,
        train_reward: OracleRewardFn | None = None,
    ) -> None:
        super().__init__(env)
        self.oracle_reward = oracle_reward
        # The true-reward baseline's own reward, where it is not the oracle's (Atari).
        self.train_reward = train_reward
        self.keep_info = frozenset(keep_info)
        # Envs whose state cannot be replayed (Atari) put each step's frame in info under
        # this key; it becomes the render state ``{"frames": frame}``.
        self.frames_key = frames_key
        forbidden = self.keep_info & {TRUE_REWARD_KEY, RENDER_STATE_KEY, UNHEALTHY_KEY,
                                      TRAIN_REWARD_KEY}
        if forbidden:
            raise ValueError(f"keep_info may not name prefdist's own keys: {sorted(forbidden)}")

    def _kept(self, info: Mapping[str, Any]) -> dict[str, Any]:
        if not self.keep_info:
            return {}
        return {k: v for k, v in info.items() if k in self.keep_info}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        out = self._kept(info)
        out[RENDER_STATE_KEY] = self._render_state(info)
        return obs, out

    def _render_state(self, info: Mapping[str, Any]) -> dict[str, np.ndarray]:
        if self.frames_key is not None and self.frames_key in info:
            return {"frames": np.asarray(info[self.frames_key], dtype=np.uint8)}
        return render_state(self.env)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        true_reward = float(self.oracle_reward(self.env, obs, float(reward), info))
        out = self._kept(info)
        out[TRUE_REWARD_KEY] = true_reward
        if self.train_reward is not None:
            out[TRAIN_REWARD_KEY] = float(self.train_reward(self.env, obs, float(reward), info))
        out[RENDER_STATE_KEY] = self._render_state(info)
        return obs, 0.0, terminated, truncated, out


class NoTermination(gym.Wrapper):
    """Never ends an episode early; marks ``info[UNHEALTHY_KEY]`` on steps that would have.

    Put it outside the ``TimeLimit`` so episodes last exactly the time limit. Envs with a v5
    ``terminate_when_unhealthy`` kwarg (Hopper, Walker2d, Ant) should be made with it False,
    and are judged by their ``is_healthy``; envs without one (InvertedPendulum,
    InvertedDoublePendulum) have their ``terminated`` swallowed and keep stepping, which
    MuJoCo allows: their termination test is recomputed from the state each step, so a pole
    that swings back up counts as healthy again.

    One exception: if the simulation has diverged (non-finite observation) continuing is
    meaningless, so the step is reported as ``truncated`` (not ``terminated``: a forced reset
    that says nothing about the task).
    """

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        healthy = getattr(self.env.unwrapped, "is_healthy", True)
        unhealthy = bool(terminated) or not bool(healthy)
        info = dict(info)
        info[UNHEALTHY_KEY] = unhealthy
        if unhealthy and not np.all(np.isfinite(np.asarray(obs, dtype=np.float64))):
            truncated = True
        return obs, reward, False, truncated, info


class SeedOnFirstReset(gym.Wrapper):
    """Seeds the first ``reset`` (and the spaces) so a factory can take a seed up front.

    An env worker then just calls ``reset()``; later resets continue the seeded generator,
    so a run is reproducible from the factory's seed alone.
    """

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self._pending_seed: int | None = seed
        env.action_space.seed(seed)
        env.observation_space.seed(seed)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        return self.env.reset(seed=seed, options=options)
