"""The paper's Atari modifications (Appendix A.2, A) on real ALE frames and on fake envs."""

from __future__ import annotations

from typing import Any

import cv2
import gymnasium as gym
import numpy as np
import pytest
from fakes import Spy

from prefdist.envs import RENDER_STATE_KEY, TRAIN_REWARD_KEY, TRUE_REWARD_KEY
from prefdist.envs.atari import (
    ATARI_GAMES,
    FRAME_KEY,
    GAME_OVER_KEY,
    LIFE_LOSS_PENALTY,
    LIFE_LOST_KEY,
    RAW_SHAPE,
    REWARD_CLIP,
    SCORE_MASKS,
    ContinuousEpisode,
    LifeEpisodes,
    MaxPoolFrameskip,
    NoopReset,
    atari_oracle_reward,
    game_name,
    make_atari_env,
    mask_cover,
)
from prefdist.envs.wrappers import UNHEALTHY_KEY, HideReward

GAMES = list(ATARI_GAMES)


class FakeScreen(gym.Env):
    """Random 210x160 RGB frames from a seeded generator; the game ends after ``game_len``
    steps (``terminated``, or ``truncated`` with ``truncate``), with ALE-style ``lives``: 3,
    one lost every ``life_len`` steps if given, 0 at a game over (not at a truncation)."""

    def __init__(self, game_len: int = 1000, truncate: bool = False,
                 life_len: int | None = None) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (*RAW_SHAPE, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(3)
        self.game_len = game_len
        self.truncate = truncate
        self.life_len = life_len
        self.frames: list[np.ndarray] = []  # every frame emitted, in order
        self.steps = 0  # steps since the last reset
        self.resets = 0
        self.actions: list[int] = []

    def _frame(self) -> np.ndarray:
        frame = self.np_random.integers(0, 256, (*RAW_SHAPE, 3), dtype=np.uint8)
        self.frames.append(frame)
        return frame

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.steps = 0
        self.resets += 1
        return self._frame(), {"lives": 3, "episode_frame_number": 0}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.steps += 1
        self.actions.append(int(action))
        ended = self.steps >= self.game_len
        terminated = ended and not self.truncate
        lives = 3 - (self.steps // self.life_len if self.life_len else 0)
        info = {"lives": 0 if terminated else lives, "episode_frame_number": self.steps}
        truncated = ended and self.truncate
        return self._frame(), 1.0, terminated, truncated, info


def spied(game: str, **kwargs: Any) -> tuple[gym.Env, Spy]:
    env = make_atari_env(game, **kwargs)
    assert isinstance(env, HideReward), "HideReward must be the outermost wrapper"
    return env, Spy.below(env)


def find(env: gym.Env, kind: type) -> Any:
    while not isinstance(env, kind):
        env = env.env  # type: ignore[attr-defined]
    return env


def agent_view(frame: np.ndarray) -> np.ndarray:
    """What Grayscale + Resize make of a raw RGB frame, before masking."""
    gray = np.sum(np.multiply(frame, np.array([0.2125, 0.7154, 0.0721])), axis=-1)
    return cv2.resize(gray.astype(np.uint8), (84, 84), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("game", GAMES)
def test_score_area_is_exactly_black_while_the_score_changes_underneath(game: str) -> None:
    rects = SCORE_MASKS[game_name(ATARI_GAMES[game].env_id)]
    cover = mask_cover(rects, RAW_SHAPE, (84, 84))
    env, spy = spied(game, seed=0, record_frames=True)
    obs, info = env.reset()
    assert np.all(obs[:, cover] == 0)
    raw_regions: list[bytes] = []
    score_changed = False
    last_paid = -1000
    prev = info[FRAME_KEY]
    for t in range(200):
        obs, _, _, _, info = env.step(env.action_space.sample())
        frame = info[FRAME_KEY]
        # The agent's newest frame is the raw frame grayed and resized, with exactly the
        # cover set to 0; everything else is untouched.
        assert np.all(obs[:, cover] == 0)
        view = agent_view(frame)
        np.testing.assert_array_equal(obs[-1][~cover], view[~cover])
        boxes = [(slice(r.top, r.bottom), slice(r.left, r.right)) for r in rects]
        raw_regions.append(b"".join(frame[box].tobytes() for box in boxes))
        changed = any(np.any(frame[box] != prev[box]) for box in boxes)
        # Most games show a reward on the step it is paid; Q*bert shows its score only in
        # some phases, up to ~20 steps later. Enduro's odometer (the "speedometer") turns
        # every step at speed, reward or not.
        if spy.last_reward != 0:
            last_paid = t
        score_changed |= changed and (t - last_paid <= 30 or game == "enduro")
        prev = frame
    assert score_changed, f"{game}: the raw score area never changed with a reward"
    assert len(set(raw_regions)) > 1
    env.close()


def test_every_paper_game_has_a_mask_and_only_pong_ends_unpenalised() -> None:
    assert set(GAMES) == {
        "beamrider", "breakout", "enduro", "pong", "qbert", "seaquest", "space-invaders"
    }  # fmt: skip
    assert {game_name(g.env_id) for g in ATARI_GAMES.values()} == set(SCORE_MASKS)
    assert [n for n, g in ATARI_GAMES.items() if not g.penalise_game_over] == ["pong"]
    # The paper's extra blanks: BeamRider's enemy count, Enduro's speedometer.
    assert len(SCORE_MASKS["BeamRider"]) == 2
    assert SCORE_MASKS["Enduro"][0].top > 150  # the dashboard is at the bottom


def test_no_score_pixel_leaks_into_the_unmasked_pixels() -> None:
    """Resizing mixes neighbouring pixels; outside the cover none of them is a masked one."""
    rng = np.random.default_rng(0)
    for rects in SCORE_MASKS.values():
        cover = mask_cover(rects, RAW_SHAPE, (84, 84))
        for _ in range(5):
            raw = rng.integers(0, 256, RAW_SHAPE, dtype=np.uint8)
            other = raw.copy()
            for r in rects:
                other[r.top : r.bottom, r.left : r.right] = rng.integers(
                    0, 256, (r.bottom - r.top, r.right - r.left), dtype=np.uint8
                )
            a = cv2.resize(raw, (84, 84), interpolation=cv2.INTER_AREA)
            b = cv2.resize(other, (84, 84), interpolation=cv2.INTER_AREA)
            np.testing.assert_array_equal(a[~cover], b[~cover])
            assert np.any(a[cover] != b[cover])


def test_frame_stack_is_channel_first_uint8_with_the_newest_frame_last() -> None:
    from prefdist.reward.nets import CnnRewardEnsemble

    env, _ = spied("breakout", seed=1, record_frames=True)
    assert env.observation_space.shape == (4, 84, 84)
    assert env.observation_space.dtype == np.uint8
    obs, info = env.reset()
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert all(np.array_equal(obs[i], obs[-1]) for i in range(4))  # padded with the reset frame
    cover = find(env, ContinuousEpisode).env.cover
    for _ in range(6):
        prev = obs
        obs, *_, info = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs[:-1], prev[1:])  # shifted one slot towards 0
        newest = agent_view(info[FRAME_KEY])
        newest[cover] = 0
        np.testing.assert_array_equal(obs[-1], newest)
    # The reward CNN reads this layout as (C, H, W) without a permute.
    net = CnnRewardEnsemble(env.observation_space, env.action_space, members=1)
    assert not net.hwc_input
    env.close()


def test_max_pool_is_the_max_of_the_two_last_raw_frames() -> None:
    fake = FakeScreen(game_len=6)
    env = MaxPoolFrameskip(fake, skip=4)
    env.reset(seed=0)
    obs, reward, terminated, _, _ = env.step(1)
    assert len(fake.frames) == 5 and fake.actions == [1, 1, 1, 1]
    np.testing.assert_array_equal(obs, np.maximum(fake.frames[-2], fake.frames[-1]))
    assert reward == 4.0 and not terminated
    assert not np.array_equal(obs, fake.frames[-1])  # it really pools
    # The game ends on the 2nd skipped frame: still the last two frames the env produced.
    obs, reward, terminated, _, _ = env.step(2)
    assert terminated and reward == 2.0 and len(fake.frames) == 7
    np.testing.assert_array_equal(obs, np.maximum(fake.frames[-2], fake.frames[-1]))


def test_noop_starts_are_0_to_30_and_follow_the_seed() -> None:
    fake = FakeScreen()
    env = NoopReset(fake, noop_max=30)
    counts = []
    for seed in range(40):
        before = len(fake.actions)
        env.reset(seed=seed)
        assert fake.actions[before:] == [0] * env.noops  # NOOPs, one raw frame each
        counts.append(env.noops)
    assert all(0 <= n <= 30 for n in counts)
    assert len(set(counts)) > 5
    env.reset(seed=7)
    again = env.noops
    env.reset(seed=7)
    assert env.noops == again == counts[7]
    # On the real stack, per seed.
    real = make_atari_env("pong")
    noop = find(real, NoopReset)
    seen = set()
    for seed in range(6):
        real.reset(seed=seed)
        assert 0 <= noop.noops <= 30
        seen.add(noop.noops)
    assert len(seen) > 1
    real.close()


@pytest.mark.parametrize("truncate", [False, True])
@pytest.mark.parametrize("penalise", [True, False])
def test_game_end_is_hidden_reset_underneath_and_marked(truncate: bool, penalise: bool) -> None:
    fake = FakeScreen(game_len=3, truncate=truncate)
    env = ContinuousEpisode(fake, penalise_game_over=penalise)
    _, info = env.reset(seed=0)
    assert "lives" not in info and "episode_frame_number" not in info
    marks = []
    for t in range(9):
        obs, _, terminated, truncated, info = env.step(0)
        assert not terminated and not truncated
        assert "lives" not in info and "episode_frame_number" not in info
        marks.append((info[GAME_OVER_KEY], info[UNHEALTHY_KEY]))
        if t % 3 == 2:  # the game ended: the new game's first frame is returned
            np.testing.assert_array_equal(obs, fake.frames[-1])
            assert fake.steps == 0
    assert fake.resets == 1 + 3
    penalised = penalise and not truncate  # the frame cap is not the agent's doing
    assert marks == [(False, False), (False, False), (True, penalised)] * 3


def test_every_life_lost_is_marked_and_penalised_once() -> None:
    fake = FakeScreen(game_len=7, life_len=3)  # lives 3, 3, 2, 2, 2, 1, game over
    env = ContinuousEpisode(fake)
    env.reset(seed=0)
    marks = [(i[LIFE_LOST_KEY], i[UNHEALTHY_KEY], i[GAME_OVER_KEY])
             for i in (env.step(0)[-1] for _ in range(8))]
    lost = [(True, True, False)]
    assert marks == [(False, False, False)] * 2 + lost + [(False, False, False)] * 2 + lost \
        + [(True, True, True)] + [(False, False, False)]  # then the new game's first step


def test_real_life_losses_are_invisible_to_the_agent_and_penalised_for_the_oracle() -> None:
    env, spy = spied("breakout", seed=0)
    env.reset()
    losses = ends = 0
    for _ in range(250):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not terminated and not truncated
        assert set(info) == {TRUE_REWARD_KEY, RENDER_STATE_KEY}  # no lives, no end marks
        clipped = float(np.clip(spy.last_reward, -1, 1))
        ends += spy.last_info[GAME_OVER_KEY]
        if spy.last_info[LIFE_LOST_KEY]:
            losses += 1
            assert spy.last_info[UNHEALTHY_KEY]
            assert info[TRUE_REWARD_KEY] == clipped - LIFE_LOSS_PENALTY
        else:
            assert info[TRUE_REWARD_KEY] == clipped
    assert ends >= 1, "random Breakout loses its 5 lives within 250 steps"
    assert losses >= 5 * ends
    env.close()


# Steps of random play by which each game has lost a life (seed 0; Enduro has no lives:
# its day ends, a game over, at step ~3,320 whatever the agent does).
FIRST_LOSS_WITHIN = {"beamrider": 900, "breakout": 100, "enduro": 3600, "pong": 1200,
                     "qbert": 150, "seaquest": 200, "space-invaders": 300}


@pytest.mark.parametrize("game", GAMES)
def test_the_first_life_lost_costs_the_penalty_in_every_game_but_pong(game: str) -> None:
    env, spy = spied(game, seed=0)
    env.reset()
    env.action_space.seed(0)
    for _ in range(FIRST_LOSS_WITHIN[game]):
        _, _, _, _, info = env.step(env.action_space.sample())
        if spy.last_info[LIFE_LOST_KEY]:
            break
    assert spy.last_info[LIFE_LOST_KEY], f"no life lost in {game}"
    clipped = float(np.clip(spy.last_reward, -1, 1))
    penalty = 0.0 if game == "pong" else LIFE_LOSS_PENALTY  # Pong: a lost point, no penalty
    assert spy.last_info[UNHEALTHY_KEY] == (game != "pong")
    assert info[TRUE_REWARD_KEY] == clipped - penalty
    env.close()


def test_the_oracle_sums_clipped_rewards_on_real_frames() -> None:
    from prefdist.envs.recorder import random_policy_segments
    from prefdist.envs.tasks import resolve_task

    env, spy = spied("space-invaders", seed=0)  # aliens are worth 5 to 30 points
    env.reset()
    env.action_space.seed(0)
    raw = []
    for _ in range(400):
        _, _, _, _, info = env.step(env.action_space.sample())
        raw.append(spy.last_reward)
        if not spy.last_info[LIFE_LOST_KEY]:
            assert info[TRUE_REWARD_KEY] == np.sign(spy.last_reward)
    assert max(raw) >= 5, "random Space Invaders shoots an alien within 400 steps"
    env.close()
    segments = random_policy_segments(resolve_task("space-invaders"), 12, seed=0)
    returns = [s.truth.rewards for s in segments]
    assert all(set(np.unique(r)) <= {-1.0, 0.0, 1.0, 1.0 - LIFE_LOSS_PENALTY,
                                     -LIFE_LOSS_PENALTY} for r in returns)
    assert any(r.sum() >= 1 for r in returns)


def test_the_baseline_ends_an_episode_at_every_life_and_learns_the_clipped_score() -> None:
    """The true-reward baseline as the standard wrappers: a life lost ends its episode, the
    game goes on underneath (no new game until the game over), its reward is the clipped
    score with no penalty; the oracle's reward (metrics) is what preference runs see."""
    env, spy = spied("breakout", seed=0, baseline=True)
    env.reset()
    episodes = games = 0
    for _ in range(300):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not truncated
        clipped = float(np.clip(spy.last_reward, -1, 1))
        assert info[TRAIN_REWARD_KEY] == clipped
        lost = spy.last_info[LIFE_LOST_KEY]
        assert terminated == lost
        assert info[TRUE_REWARD_KEY] == clipped - (LIFE_LOSS_PENALTY if lost else 0.0)
        if terminated:
            episodes += 1
            games += spy.last_info[GAME_OVER_KEY]
            frames = find(env, NoopReset).unwrapped.ale.getEpisodeFrameNumber()
            obs, _ = env.reset()
            after = find(env, NoopReset).unwrapped.ale.getEpisodeFrameNumber()
            # Within a game the reset changes nothing; after a game over a new game starts.
            assert (after < frames) == bool(spy.last_info[GAME_OVER_KEY]) or after == 0
            assert obs.shape == (4, 84, 84)
    assert games >= 1 and episodes >= 5 * games
    env.close()


def test_life_episodes_reset_only_after_a_game_over() -> None:
    fake = FakeScreen(game_len=7, life_len=3)
    env = LifeEpisodes(fake)
    env.reset(seed=0)
    ends = []
    for _ in range(14):
        _, _, terminated, truncated, _info = env.step(0)
        assert not truncated
        ends.append(terminated)
        if terminated:
            env.reset()
    # Lives lost at steps 3 and 6 of each game, the game over at 7; only that resets.
    assert ends == [False, False, True, False, False, True, True] * 2
    assert fake.resets == 1 + 2  # the first reset, and one after each game over
    with pytest.raises(ValueError, match="exclude each other"):
        make_atari_env("pong", baseline=True, episode_ends=True)


def test_pong_match_end_is_not_penalised() -> None:
    env, spy = spied("pong", seed=0)
    env.reset()
    for _ in range(1500):  # NOOP loses 0-21 in ~760 steps
        _, _, terminated, truncated, info = env.step(0)
        assert not terminated and not truncated
        if spy.last_info[GAME_OVER_KEY]:
            break
    assert spy.last_info[GAME_OVER_KEY], "the match never ended"
    assert not spy.last_info[UNHEALTHY_KEY]
    assert info[TRUE_REWARD_KEY] == spy.last_reward == -1.0  # the last point, no penalty
    env.close()


def test_oracle_reward_clips_and_charges_only_marked_steps() -> None:
    env = gym.make("CartPole-v1")  # unused by the oracle
    assert REWARD_CLIP == 1.0
    assert atari_oracle_reward(env, None, 5.0, {}) == 1.0
    assert atari_oracle_reward(env, None, -30.0, {}) == -1.0
    assert atari_oracle_reward(env, None, 0.5, {}) == 0.5
    assert atari_oracle_reward(env, None, 5.0, {UNHEALTHY_KEY: False, GAME_OVER_KEY: True}) == 1.0
    assert atari_oracle_reward(env, None, 5.0, {UNHEALTHY_KEY: True}) == 1.0 - LIFE_LOSS_PENALTY
    assert LIFE_LOSS_PENALTY > REWARD_CLIP  # a death outweighs any one reward


def test_record_frames_is_off_by_default_and_gives_the_unmasked_frame() -> None:
    env = make_atari_env("pong", seed=0)
    _, info = env.reset()
    _, *_, info = env.step(0)
    assert FRAME_KEY not in info
    env.close()
    env = make_atari_env("pong", seed=0, record_frames=True)
    _, info = env.reset()
    assert info[FRAME_KEY].shape == (210, 160, 3) and info[FRAME_KEY].dtype == np.uint8
    obs, *_, info = env.step(0)
    frame = info[FRAME_KEY]
    assert frame.shape == (210, 160, 3) and frame.dtype == np.uint8
    top = SCORE_MASKS["Pong"][0]
    # Unmasked: the score digits differ from the band's background there.
    band = frame[top.top : top.bottom, top.left : top.right]
    assert len(np.unique(band.reshape(-1, 3), axis=0)) > 1
    assert np.all(obs[-1][mask_cover([top], RAW_SHAPE, (84, 84))] == 0)
    env.close()


def test_a_game_without_a_mask_needs_mask_false() -> None:
    with pytest.raises(ValueError, match=r"MsPacman.*mask=False"):
        make_atari_env("ALE/MsPacman-v5")
    env = make_atari_env("ALE/MsPacman-v5", mask=False, seed=0)
    obs, _ = env.reset()
    assert obs.shape == (4, 84, 84)
    assert find(env, ContinuousEpisode).penalise_game_over  # Appendix A's default
    env.close()


@pytest.mark.parametrize("game", ["tetris-deluxe", "ALE/NoSuchGame-v5", "CartPole-v1", "Pong"])
def test_unknown_game_lists_the_known_ones(game: str) -> None:
    with pytest.raises(ValueError, match=r"known games: beamrider, breakout, .*space-invaders"):
        make_atari_env(game)


def test_ale_ids_of_paper_games_resolve_to_their_presets() -> None:
    env = make_atari_env("ALE/Pong-v5")
    assert not find(env, ContinuousEpisode).penalise_game_over
    env.close()


def test_presets_build_the_atari_stack_with_frames_for_clips() -> None:
    from prefdist.envs.tasks import make_env, resolve_task

    spec = resolve_task("pong")
    assert (spec.is_atari, spec.learner, spec.segment_length, spec.reward_std) == (
        True, "a2c", 25, 0.05)
    assert spec.termination_penalty == 0.0  # Pong: a game over is not penalised
    assert resolve_task("breakout").termination_penalty == LIFE_LOSS_PENALTY
    env = make_env(spec, seed=0)
    obs, info = env.reset()
    frame = info[RENDER_STATE_KEY]["frames"]
    # By default a clip shows what the agent sees: the newest frame of its stack, masked.
    assert frame.shape == (84, 84) and np.array_equal(frame, obs[-1])
    obs, _, _, _, info = env.step(0)
    assert np.array_equal(info[RENDER_STATE_KEY]["frames"], obs[-1])
    env.close()
    env = make_env(resolve_task("pong", clip_unmasked=True), seed=0)
    _, info = env.reset()
    assert info[RENDER_STATE_KEY]["frames"].shape == (210, 160, 3)  # the console's own frame
    env.close()


def _enduro_frame(ground: tuple[int, int, int] = (0, 68, 0)) -> np.ndarray:
    """A hand-built Enduro console frame: ground, the black border, the road's edges (one
    pixel wide, the player's colour) and the player's car at its slowest position."""
    frame = np.zeros((210, 160, 3), np.uint8)
    frame[51:155, 8:] = ground
    for y in range(100, 155):
        frame[y, 130 - y // 2] = frame[y, 40 + y // 2] = (192, 192, 192)
    frame[139:150, 84:100] = (192, 192, 192)
    return frame


class _Screen:
    """What stay_even_reward reads of an env: the console's current frame."""

    def __init__(self, frame: np.ndarray) -> None:
        self.unwrapped = self
        self.ale = self
        self.frame = frame

    def getScreenRGB(self) -> np.ndarray:  # the ALE's name
        return self.frame


def test_enduro_even_scores_cars_level_with_the_players() -> None:
    from prefdist.envs.wrappers import car_level_with_player

    for ground in [(0, 68, 0), (236, 236, 236), (74, 74, 74), (0, 0, 0)]:  # day, snow, fog, night
        empty = _enduro_frame(ground)
        assert not car_level_with_player(empty)  # the player's car and the road's edges alone
        beside = empty.copy()
        beside[144:155, 40:52] = (110, 156, 66)  # a car in the left lane, level with ours
        assert car_level_with_player(beside)
        ahead = empty.copy()
        ahead[110:120, 60:70] = (110, 156, 66)  # a car further up the road
        assert not car_level_with_player(ahead)
    lights = _enduro_frame((0, 0, 0))
    lights[146:148, 110:112] = lights[146:148, 116:118] = (214, 92, 214)  # tail lights at night
    assert car_level_with_player(lights)
    with pytest.raises(ValueError, match="210, 160, 3"):
        car_level_with_player(np.zeros((84, 84), np.uint8))


def test_enduro_even_prefers_the_clip_that_holds_level_with_a_car() -> None:
    from prefdist.envs.tasks import make_env, resolve_task
    from prefdist.envs.wrappers import ENDURO_LEVEL_BONUS, stay_even_reward

    spec = resolve_task("enduro-even")
    assert spec.env_id == resolve_task("enduro").env_id and spec.oracle == "stay_even"
    empty = _enduro_frame()
    beside = empty.copy()
    beside[144:155, 40:52] = (110, 156, 66)

    def clip(frames: list[np.ndarray], scores: list[float]) -> float:
        return sum(stay_even_reward(_Screen(f), None, r, {}) for f, r in zip(frames, scores,
                                                                             strict=True))

    even = clip([beside] * 25, [0.0] * 25)  # alongside a car the whole clip
    still = clip([empty] * 25, [0.0] * 25)  # no car near, nothing passed (standing still)
    passing = clip([beside] * 3 + [empty] * 22, [0.0, 0.0, 1.0] + [0.0] * 22)  # draws level, passes
    passed = clip([beside] * 3 + [empty] * 22, [0.0, 0.0, -1.0] + [0.0] * 22)  # is passed
    assert even == pytest.approx(25 * ENDURO_LEVEL_BONUS)
    assert even > still == 0.0 > passing == passed
    env = make_env(spec, seed=0)
    env.reset()
    for _ in range(20):
        _, _, _, _, info = env.step(env.action_space.sample())
        assert info[TRUE_REWARD_KEY] <= ENDURO_LEVEL_BONUS
    env.close()
