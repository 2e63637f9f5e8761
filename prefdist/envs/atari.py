"""The paper's Atari setup (Appendix A.2 and A) as a stack of small Gymnasium wrappers.

:func:`make_atari_env` builds, inside out::

    gym.make("ALE/<Game>-v5", frameskip=1, repeat_action_probability=0.0)  raw 210x160 RGB
    NoopReset            0-30 NOOPs (raw frames) after every reset, from the env's seeded RNG
    MaxPoolFrameskip     each action repeated for 4 raw frames; max of the last two frames
    RecordFrame          (record_frames=True) that RGB frame, unmasked, in info[FRAME_KEY]
    GrayscaleObservation (gymnasium) 210x160
    ResizeObservation    (gymnasium, OpenCV INTER_AREA) 84x84
    MaskScore            score area (and BeamRider's enemy count, Enduro's speedometer) := 0
    RecordFrame          (record_frames=False) the masked 84x84 frame in info[FRAME_KEY]
    ContinuousEpisode    game over -> reset underneath; the agent never sees an episode end;
                         each life lost marked for the oracle's penalty (not in Pong)
      (or LifeEpisodes   baseline=True, the true-reward baseline: an episode per life)
    FrameStackObservation (gymnasium) 4 frames, shape (4, 84, 84) uint8, newest last
    SeedOnFirstReset     (seed given) as make_env does
    HideReward           outermost: reward 0.0, the oracle's reward in info[TRUE_REWARD_KEY]:
                         the score clipped to [-1, 1], minus LIFE_LOSS_PENALTY per life lost

Why ``frameskip=1, repeat_action_probability=0.0``: ALE v5 defaults to frameskip 4 *without*
max-pooling and to sticky actions (p = 0.25). Max-pooling needs the two last raw frames, so
the skip must happen here rather than inside ALE, and the paper's setting (Mnih et al. 2015)
had no sticky actions: its only source of randomness is the no-op start. The ALE's own cap
of 108,000 raw frames per game (30 minutes of play) is kept; hitting it just starts a new
game underneath, unpenalised.

Observation layout: channel-first ``(4, 84, 84)``, the stack on axis 0, oldest frame first
and the newest at ``obs[-1]``. That is what gymnasium's ``FrameStackObservation`` produces on
2-D frames and what PyTorch convolutions take; :class:`prefdist.reward.nets.CnnRewardEnsemble`
reads (C, H, W) whenever the first dimension is the smallest (4 < 84), so it needs no permute.

Why the stack sits *outside* :class:`ContinuousEpisode`: the agent sees one continuous stream
of frames (Appendix A: "effectively converting the environment into a single continuous
episode"), so across a game over the stack holds the old game's last frames followed by the
new game's first, rather than being reset to four copies of one frame, which would itself be
an episode-end signal.

Why the mask is applied to the 84x84 frame: it has to be *exactly* constant there. Blanking
the raw frame before the resize would leave the boundary pixels of the 84x84 image as blends
of black and whatever lies next to the score, changing from frame to frame. Instead every
84x84 pixel whose INTER_AREA footprint touches a raw mask rectangle is set to 0; pixels
outside that cover are averages of raw pixels outside the rectangle only, so no score pixel
leaks into them either (tests/test_atari_wrappers.py checks both).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Any, NamedTuple, SupportsFloat

import ale_py
import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FrameStackObservation, GrayscaleObservation, ResizeObservation

from prefdist.envs.wrappers import UNHEALTHY_KEY, HideReward, OracleReward, SeedOnFirstReset

gym.register_envs(ale_py)

# Set by RecordFrame after reset and every step: with record_frames=True the raw RGB frame
# (210, 160, 3) uint8 after max-pooling and *before* masking, else the masked 84x84 frame
# the agent sees; either way the screen the returned observation was made from (after a game
# over: the new game's first frame). HideReward makes it the step's render state, for
# clips for human labelers; with record_frames=True it also stays in info.
FRAME_KEY = "prefdist.frame"
# Set by ContinuousEpisode on every step: True where the game ended (game over, or the ALE's
# 108k-frame cap) and was reset underneath. A fact for metrics and tests; the oracle's
# penalty reads UNHEALTHY_KEY, which ContinuousEpisode sets only on penalised game overs.
# HideReward drops both from what the agent sees: they are exactly the signal A.2 removes.
GAME_OVER_KEY = "prefdist.game_over"

# Set on every step: True where the agent lost a life (the ALE's ``lives`` fell), game overs
# included; what the standard wrappers end an episode at. Dropped by HideReward like the rest.
LIFE_LOST_KEY = "prefdist.life_lost"

# The oracle compares sums of rewards clipped to [-1, 1] (§3.3, "we clipped rewards and
# effectively only predicted the sign"; A.2's standard wrappers clip too): one unit per
# reward event, a BeamRider kill counting as much as a Breakout brick.
REWARD_CLIP = 1.0

# The synthetic oracle's charge, in those clipped units, for every episode end of the
# standard wrappers: each life lost, the game over being the last one ("we replace episode
# ends with a penalty in all games except Pong", Appendix A; the standard wrappers end an
# episode at a life loss). The paper gives no value. 3 makes one death outweigh the
# clipped score of all but the rarest 25-step clips of early play (docs/fidelity... see
# docs/benchmarks.md "The Atari oracle"), so a dying clip loses to an uneventful one and to
# nearly every scoring one, as a life ending an episode makes it the worst event for the
# true-reward baseline; and it stays the same size as the score of a few rewards, so a clip
# with many kills and a death is not ranked below one with nothing. The agent never sees it:
# it has to learn it from preferences.
LIFE_LOSS_PENALTY = 3.0

NOOP_MAX = 30
FRAMESKIP = 4
FRAME_STACK = 4
OBS_SIZE = 84
RAW_SHAPE = (210, 160)  # every ALE game's screen (rows, columns)
_NOOP = 0  # ALE's action 0 is NOOP in every game's minimal action set


class AtariGame(NamedTuple):
    """One of the paper's games: its ALE id, and whether a game over costs the oracle."""

    env_id: str
    penalise_game_over: bool = True


ATARI_GAMES: dict[str, AtariGame] = {
    "beamrider": AtariGame("ALE/BeamRider-v5"),
    "breakout": AtariGame("ALE/Breakout-v5"),
    "enduro": AtariGame("ALE/Enduro-v5"),
    # Pong's "game over" is the end of a 21-point match, not a failure (Appendix A).
    "pong": AtariGame("ALE/Pong-v5", penalise_game_over=False),
    "qbert": AtariGame("ALE/Qbert-v5"),
    "seaquest": AtariGame("ALE/Seaquest-v5"),
    "space-invaders": AtariGame("ALE/SpaceInvaders-v5"),
}
"""The paper's seven games (those of Mnih et al. 2013) by preset name."""


class Rect(NamedTuple):
    """Raw ALE pixels ``rows [top, bottom) x columns [left, right)`` of the 210x160 screen."""

    top: int
    bottom: int
    left: int
    right: int


SCORE_MASKS: dict[str, tuple[Rect, ...]] = {
    # Found on real frames (ALE 0.12, seeded random play, per-pixel maps of where HUD glyphs
    # ever appear over thousands of frames, and of what changes when a reward arrives); the
    # evidence for each is in the comments. Keyed by the game's name in its ALE id.
    "BeamRider": (
        # Score (6 digits, rows 10-17, cols 61-105) and "SECTOR nn" (rows 21-28, cols
        # 60-106), one block above the top beam (row 43-47).
        Rect(8, 30, 56, 112),
        # Enemy ships left in the sector (green, 1-2 digits, rows 32-39, cols 20-30). The
        # torpedo indicator at the right (rows 32-39, cols 128-147) stays visible.
        Rect(30, 41, 16, 36),
    ),
    # Score (cols 36-79), lives and player digits, rows 5-14: the whole band above the grey
    # top wall (from row 17), which the ball never crosses.
    "Breakout": (Rect(0, 17, 0, 160),),
    # The red dashboard (rows 161-190, cols 48-111): its top line is the odometer, the
    # "speedometer" of A.2 (it runs with speed and changes every frame at speed), its bottom
    # line the day number and the cars still to pass, which changes with every reward.
    "Enduro": (Rect(161, 191, 48, 112),),
    # Both scores (rows 1-20, up to two digits each) above the top wall at row 24.
    "Pong": (Rect(0, 24, 0, 160),),
    # Score (5 digits, rows 6-12, cols 34-70; room on the left for a 6th). Shown only in
    # some phases of play, and updated up to ~20 steps after the reward. Not the full band:
    # Q*bert dropping onto / jumping off the top cube passes rows 10-33 at cols 60-99 (so
    # for a few frames its head is hidden at cols 60-72), and the lives icons below (rows
    # 16-27) are not the score.
    "Qbert": (Rect(5, 13, 24, 72),),
    # Score (right-aligned at col 105, rows 9-16, growing left): the sky band above the
    # reserve subs (rows 22-29), which has nothing else in it.
    "Seaquest": (Rect(0, 19, 0, 160),),
    # Both players' scores (rows 10-19). The laser's top reaches row 20 and the invaders
    # start at row 31, so the band stops at row 20.
    "SpaceInvaders": (Rect(0, 20, 0, 160),),
}
"""Where each game shows its score (the agent must not read its reward off the screen)."""


def game_name(env_id: str) -> str:
    """``"ALE/SpaceInvaders-v5"`` -> ``"SpaceInvaders"``, the key of :data:`SCORE_MASKS`."""
    m = re.fullmatch(r"ALE/(\w+)-v\d+", env_id)
    if m is None:
        raise ValueError(f"{env_id!r} is not an ALE id of the form 'ALE/<Game>-v5'")
    return m.group(1)


def mask_cover(
    rects: Sequence[Rect], raw_shape: tuple[int, int], shape: tuple[int, int]
) -> np.ndarray:
    """Boolean ``shape`` array: the resized pixels whose footprint touches any raw rectangle.

    A resized pixel ``i`` averages raw rows ``[i*R/H, (i+1)*R/H)`` (INTER_AREA), so rows
    ``floor(top*H/R)`` to ``ceil(bottom*H/R)`` (exclusive) are the ones that can see the
    rectangle; integer arithmetic keeps the bounds exact.
    """
    (raw_h, raw_w), (h, w) = raw_shape, shape
    cover = np.zeros(shape, dtype=bool)
    for r in rects:
        if not (0 <= r.top < r.bottom <= raw_h and 0 <= r.left < r.right <= raw_w):
            raise ValueError(f"mask {r} does not fit a {raw_h}x{raw_w} screen")
        rows = slice(r.top * h // raw_h, -(-r.bottom * h // raw_h))  # floor, ceil
        cols = slice(r.left * w // raw_w, -(-r.right * w // raw_w))
        cover[rows, cols] = True
    return cover


class NoopReset(gym.Wrapper):
    """After each reset, a random number of NOOPs in ``[0, noop_max]`` (raw frames).

    Drawn from the env's own ``np_random``, which ``reset(seed=...)`` seeds, so a seeded env
    repeats its starts and later resets continue the seeded stream. Without it a sticky-free
    ALE game is deterministic and every episode would start identically. ``noops`` is the
    count used by the last reset.
    """

    def __init__(self, env: gym.Env, noop_max: int = NOOP_MAX) -> None:
        super().__init__(env)
        if noop_max < 0:
            raise ValueError(f"noop_max must be >= 0, got {noop_max}")
        meanings = getattr(env.unwrapped, "get_action_meanings", None)
        if meanings is not None and meanings()[_NOOP] != "NOOP":
            raise ValueError(f"action {_NOOP} of {env} is {meanings()[_NOOP]}, not NOOP")
        self.noop_max = noop_max
        self.noops = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.noops = int(self.env.unwrapped.np_random.integers(0, self.noop_max + 1))
        for _ in range(self.noops):
            obs, _, terminated, truncated, info = self.env.step(_NOOP)
            if terminated or truncated:  # not in the paper's games; keep the start valid
                obs, info = self.env.reset()
        return obs, info


class MaxPoolFrameskip(gym.Wrapper):
    """Repeats each action ``skip`` times, sums the reward, returns the max of the last two frames.

    Max-pooling removes the flicker of sprites that the Atari draws on alternate frames. Not
    gymnasium's ``MaxAndSkipObservation``: when the game ends on the first or second of the
    skipped frames that one returns the max of the previous step's frames and misses the last
    one; here the two frames are always the last two the env produced (after a reset, the
    reset frame is the one before the first).
    """

    def __init__(self, env: gym.Env, skip: int = FRAMESKIP) -> None:
        super().__init__(env)
        if skip < 1:
            raise ValueError(f"skip must be >= 1, got {skip}")
        self.skip = skip
        self._last: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._last = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._last is None:
            raise RuntimeError("step() before reset()")
        total = 0.0
        terminated = truncated = False
        info: dict[str, Any] = {}
        prev = last = self._last
        for _ in range(self.skip):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            prev, last = last, obs
            if terminated or truncated:
                break
        self._last = last
        return np.maximum(prev, last), total, terminated, truncated, info


class RecordFrame(gym.Wrapper):
    """Copies the observation at this point of the stack into ``info[FRAME_KEY]`` after
    reset and every step: the unmasked RGB frame right after max-pooling, or the masked
    84x84 frame the agent sees (a quarter of an observation's memory) after masking."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, {**info, FRAME_KEY: np.array(obs, dtype=np.uint8)}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, FRAME_KEY: np.array(obs, np.uint8)}


class MaskScore(gym.ObservationWrapper):
    """Sets to 0 (black) every pixel of the resized frame that can show a masked raw area."""

    def __init__(
        self, env: gym.Env, rects: Sequence[Rect], raw_shape: tuple[int, int] = RAW_SHAPE
    ) -> None:
        super().__init__(env)
        shape = env.observation_space.shape
        if shape is None or len(shape) != 2:
            raise ValueError(f"MaskScore needs 2-D (grayscale) frames, got shape {shape}")
        self.rects = tuple(rects)
        self.cover = mask_cover(self.rects, raw_shape, (shape[0], shape[1]))

    def observation(self, observation: np.ndarray) -> np.ndarray:
        out = np.array(observation, copy=True)
        out[self.cover] = 0
        return out


class _Lives:
    """Reads the ALE's ``lives`` from step infos and tells when one was lost."""

    def __init__(self) -> None:
        self.lives: int | None = None

    def reset(self, info: Mapping[str, Any]) -> None:
        self.lives = info.get("lives")

    def lost(self, info: Mapping[str, Any], terminated: bool) -> bool:
        """Whether this step lost a life: ``lives`` fell, or the game was over (the last life:
        some games end without counting it down)."""
        lives, before = info.get("lives"), self.lives
        self.lives = lives
        fell = lives is not None and before is not None and lives < before
        return fell or terminated


class ContinuousEpisode(gym.Wrapper):
    """One endless episode: when the game ends it is reset underneath and play goes on.

    The agent never sees ``terminated``/``truncated`` (Appendix A: "we do not send life loss
    or episode end signals to the agent (we do continue to actually reset the environment)").
    The step on which a game ended returns the new game's first observation, with
    ``info[GAME_OVER_KEY]`` True. ``info[LIFE_LOST_KEY]`` marks every life lost (a game over
    is the last one), and ``info[UNHEALTHY_KEY]`` the same steps in a game whose episode
    ends are penalised, so that the oracle charges them (:data:`atari_oracle_reward`): those
    are the episode ends of the standard wrappers, which end an episode at a life loss.
    Hitting the ALE's frame cap (``truncated``) is not the agent's doing and is never
    penalised. ``lives`` and ``episode_frame_number`` are dropped from info: both reveal
    life losses and game restarts.
    """

    HIDDEN_INFO = ("lives", "episode_frame_number")

    def __init__(self, env: gym.Env, penalise_game_over: bool = True) -> None:
        super().__init__(env)
        self.penalise_game_over = penalise_game_over
        self._lives = _Lives()

    def _strip(self, info: Mapping[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in info.items() if k not in self.HIDDEN_INFO}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._lives.reset(info)
        return obs, self._strip(info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        out = self._strip(info)
        lost = self._lives.lost(info, bool(terminated))
        ended = bool(terminated) or bool(truncated)
        if ended:
            obs, reset_info = self.env.reset()
            self._lives.reset(reset_info)
            # The reset's info (e.g. FRAME_KEY) describes the observation returned.
            out.update(self._strip(reset_info))
        out[GAME_OVER_KEY] = ended
        out[LIFE_LOST_KEY] = lost
        out[UNHEALTHY_KEY] = lost and self.penalise_game_over
        return obs, reward, False, False, out


class LifeEpisodes(ContinuousEpisode):
    """The standard wrappers' episodes, for the true-reward baseline only: an episode ends
    (``terminated``) at every life lost, and at the ALE's frame cap (``truncated``).

    Only a game over resets the game: after a life loss :meth:`reset` hands back the last
    observation and play goes on in the same game (as OpenAI baselines' ``EpisodicLifeEnv``,
    minus its extra no-op step). The oracle's marks are set exactly as
    :class:`ContinuousEpisode` sets them, so the true reward in the metrics is the same
    function in both; the baseline learns from ``TRAIN_REWARD_KEY`` instead (the clipped
    score, no penalty: the episode end is its signal).
    """

    def __init__(self, env: gym.Env, penalise_game_over: bool = True) -> None:
        super().__init__(env, penalise_game_over)
        self._game_over = True
        self._last: tuple[Any, dict[str, Any]] | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if self._game_over or self._last is None or seed is not None:
            self._game_over = False
            obs, info = super().reset(seed=seed, options=options)
            return obs, info
        obs, info = self._last
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        out = self._strip(info)
        lost = self._lives.lost(info, bool(terminated))
        out[GAME_OVER_KEY] = bool(terminated) or bool(truncated)
        out[LIFE_LOST_KEY] = lost
        out[UNHEALTHY_KEY] = lost and self.penalise_game_over
        self._game_over = bool(out[GAME_OVER_KEY])
        self._last = (obs, {k: v for k, v in out.items() if k == FRAME_KEY})
        return obs, reward, lost, bool(truncated) and not lost, out


# The oracle's reward for a step: the game's score for it (the ALE's, summed over the
# skipped frames) clipped to [-1, 1], minus LIFE_LOSS_PENALTY for each life lost in a game
# whose episode ends are penalised (all but Pong). Which steps those are is decided by
# ContinuousEpisode, which marks them in info[UNHEALTHY_KEY]: exactly what OracleReward
# charges its penalty on.
atari_oracle_reward = OracleReward("env", LIFE_LOSS_PENALTY, clip=REWARD_CLIP)

# What the true-reward baseline learns from (TRAIN_REWARD_KEY): the clipped score alone.
atari_baseline_reward = OracleReward("env", clip=REWARD_CLIP)


def _baseline_reward(oracle: Callable[..., float] | None) -> OracleReward:
    """The oracle's reward without its penalty: what the true-reward baseline learns from."""
    if oracle is None:
        return atari_baseline_reward
    if isinstance(oracle, OracleReward):
        return replace(oracle, termination_penalty=0.0)
    raise ValueError("baseline=True needs the oracle reward as an OracleReward (it drops the"
                     f" penalty from it for the baseline), got {oracle!r}")


def _resolve(game: str) -> tuple[str, bool]:
    """``(ALE id, penalise_game_over)`` for a preset name or an ``ALE/<Game>-v5`` id."""
    if game in ATARI_GAMES:
        return ATARI_GAMES[game]
    for spec in ATARI_GAMES.values():
        if spec.env_id == game:
            return spec
    if re.fullmatch(r"ALE/\w+-v5", game) and game in gym.registry:
        # Not one of the paper's games: Appendix A's rule, penalise every game over.
        return game, True
    raise ValueError(
        f"unknown Atari game {game!r}; known games: {', '.join(ATARI_GAMES)}"
        " (another ALE game may be given by its id, e.g. 'ALE/MsPacman-v5', with mask=False"
        " or after adding its score area to SCORE_MASKS)"
    )


def make_atari_env(
    game: str, *, seed: int | None = None, mask: bool = True, record_frames: bool = False,
    oracle_reward: Callable[[gym.Env, Any, float, Mapping[str, Any]], float] | None = None,
    episode_ends: bool = False, baseline: bool = False, render_mode: str | None = None,
) -> gym.Env:
    """The agent-facing env for an Atari game: reward 0 (:class:`HideReward` outermost),
    observations ``(4, 84, 84)`` uint8, never an episode end. See the module docstring.

    ``game`` is a preset name (:data:`ATARI_GAMES`) or an ``ALE/<Game>-v5`` id. ``mask=False``
    leaves the score visible (ablations; games without a :data:`SCORE_MASKS` entry).
    ``record_frames`` puts each step's unmasked RGB frame in ``info[FRAME_KEY]``. Either way
    each step's render state (what clips are drawn from) is ``{"frames": frame}``: the
    unmasked RGB frame with ``record_frames``, else the masked 84x84 frame the agent sees.
    ``oracle_reward`` replaces :data:`atari_oracle_reward` (a task's own oracle).
    ``episode_ends=True`` is for evaluation only: each game is an episode that ends, as the
    agent never sees in training (no :class:`ContinuousEpisode`). ``baseline=True`` builds
    the true-reward baseline's env, as the standard wrappers (Appendix A.2): an episode ends
    at every life lost (:class:`LifeEpisodes`) and ``info[TRAIN_REWARD_KEY]`` is the clipped
    score, while the oracle's reward (metrics) stays what it is in preference runs.
    """
    env_id, penalise = _resolve(game)
    rects: tuple[Rect, ...] = ()
    if mask:
        name = game_name(env_id)
        if name not in SCORE_MASKS:
            raise ValueError(
                f"no score mask is defined for {name} ({env_id}): its score would be visible"
                " to the agent. Add its score area to SCORE_MASKS in prefdist/envs/atari.py,"
                " or pass mask=False to run it unmasked."
            )
        rects = SCORE_MASKS[name]
    env: gym.Env = gym.make(
        env_id, frameskip=1, repeat_action_probability=0.0, full_action_space=False,
        render_mode=render_mode,
    )
    env = NoopReset(env, NOOP_MAX)
    env = MaxPoolFrameskip(env, FRAMESKIP)
    if record_frames:
        env = RecordFrame(env)
    env = GrayscaleObservation(env)
    env = ResizeObservation(env, (OBS_SIZE, OBS_SIZE))
    if rects:
        env = MaskScore(env, rects)
    if not record_frames:
        env = RecordFrame(env)
    if baseline and episode_ends:
        raise ValueError("episode_ends (evaluation) and baseline (training) exclude each other")
    if baseline:
        env = LifeEpisodes(env, penalise_game_over=penalise)
    elif not episode_ends:
        env = ContinuousEpisode(env, penalise_game_over=penalise)
    env = FrameStackObservation(env, FRAME_STACK)
    if seed is not None:
        env = SeedOnFirstReset(env, seed)
    return HideReward(env, oracle_reward or atari_oracle_reward,
                      keep_info=(FRAME_KEY,) if record_frames else (), frames_key=FRAME_KEY,
                      train_reward=_baseline_reward(oracle_reward) if baseline else None)
