"""RolloutCollector: where the learner's reward comes from, and episode bookkeeping."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from prefdist.envs import RENDER_STATE_KEY, TRUE_REWARD_KEY
from prefdist.rl.policies import GaussianMlpPolicy
from prefdist.rl.rollout import EpisodeStats, ModelReward, RolloutCollector, TrueReward

HUGE = 1e9
SENTINEL = -7.25


class CountingEnv(gym.Env):
    """obs = [steps into the episode, episode number]. The oracle reward is ``oracle_scale``
    times the step count; the reward *returned* by ``step`` is huge, as if a wrapper had
    forgotten to hide it, so any path from it to the learner shows up."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def __init__(self, terminate_at: int | None = None, oracle_scale: float = 1.0):
        self.terminate_at = terminate_at
        self.oracle_scale = oracle_scale
        self.t = 0
        self.episode = -1
        self.actions: list[np.ndarray] = []

    def _obs(self) -> np.ndarray:
        return np.array([self.t, self.episode], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        super().reset(seed=seed)
        self.t, self.episode = 0, self.episode + 1
        return self._obs(), {RENDER_STATE_KEY: {"state": self._obs()}}

    def step(self, action: np.ndarray):  # type: ignore[override]
        self.actions.append(np.array(action))
        self.t += 1
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        info = {
            TRUE_REWARD_KEY: self.oracle_scale * self.t,
            RENDER_STATE_KEY: {"state": self._obs()},
        }
        return self._obs(), HUGE, terminated, False, info


class Sentinel:
    def rewards(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, infos: Sequence[Any]
    ) -> np.ndarray:
        return np.full(len(obs), SENTINEL, dtype=np.float32)


def _policy(log_std_init: float = 0.0) -> GaussianMlpPolicy:
    return GaussianMlpPolicy(
        CountingEnv.observation_space, CountingEnv.action_space, log_std_init=log_std_init, seed=0
    )


def test_learner_sees_only_the_reward_source_never_the_env_reward() -> None:
    """Invariant 1: huge hidden (and leaked) env rewards, a sentinel reward source."""
    envs = [
        gym.wrappers.TimeLimit(CountingEnv(oracle_scale=HUGE), 4),
        CountingEnv(terminate_at=3, oracle_scale=HUGE),
    ]
    seen: list[float] = []
    collector = RolloutCollector(
        envs, _policy(), n_steps=10, reward_source=Sentinel(),
        on_step=lambda i, o, a, r, s: seen.append(r),
    )  # fmt: skip
    batch, episodes = collector.collect()
    assert np.all(batch.rewards == SENTINEL)
    for name, array in batch._asdict().items():
        assert np.all(np.abs(array) < 1e6), f"{name} carries the env's reward"
    # The true reward still reaches the recorder hook and the metrics.
    assert len(seen) == 20 and min(seen) >= HUGE
    assert episodes and all(e.true_return >= HUGE for e in episodes)


def test_true_reward_source_reads_the_oracle_reward_of_each_step() -> None:
    collector = RolloutCollector([CountingEnv(terminate_at=3)], _policy(), 7, TrueReward())
    batch, _ = collector.collect()
    # The oracle pays the step count; episodes of 3 steps: 1, 2, 3, 1, 2, 3, 1.
    np.testing.assert_array_equal(batch.rewards[:, 0], [1, 2, 3, 1, 2, 3, 1])


def test_model_reward_is_called_with_obs_and_executed_actions() -> None:
    calls: list[tuple[np.ndarray, np.ndarray]] = []

    def predict(obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
        calls.append((obs.copy(), acts.copy()))
        return obs[:, 0] * 10

    env = CountingEnv(terminate_at=2)
    collector = RolloutCollector([env], _policy(log_std_init=2.0), 4, ModelReward(predict), seed=0)
    batch, _ = collector.collect()
    np.testing.assert_array_equal(batch.rewards[:, 0], [0, 10, 0, 10])  # r̂(o_t), o_t[0] = t
    assert len(calls) == 1  # the whole rollout in one batched call, not one per step
    np.testing.assert_array_equal(calls[0][0], batch.obs.reshape(4, -1))
    executed = calls[0][1]
    np.testing.assert_array_equal(executed, np.stack(env.actions))
    assert np.all(np.abs(executed) <= 1.0)  # clipped, although std e^2 samples far outside


def test_model_reward_can_normalise_an_unnormalised_predictor() -> None:
    rng = np.random.default_rng(0)
    source = ModelReward(lambda obs, acts: 50.0 + 8.0 * rng.normal(size=len(obs)), normalize=True)
    obs, acts = np.zeros((16, 2), np.float32), np.zeros((16, 1), np.float32)
    for _ in range(50):
        source.rewards(obs, acts, obs, [{}] * 16)
    later = np.concatenate([source.rewards(obs, acts, obs, [{}] * 16) for _ in range(50)])
    assert abs(later.mean()) < 0.1 and abs(later.std() - 1.0) < 0.1


def test_resets_truncation_bootstrap_episodes_and_step_hook() -> None:
    envs = [gym.wrappers.TimeLimit(CountingEnv(), max_episode_steps=3), CountingEnv(terminate_at=2)]
    policy = _policy()
    steps: list[tuple[int, np.ndarray, np.ndarray, float, Any]] = []
    ended: list[int] = []
    collector = RolloutCollector(
        envs, policy, n_steps=5, reward_source=TrueReward(),
        on_step=lambda *args: steps.append(args), on_episode_end=ended.append,
    )  # fmt: skip
    batch, episodes = collector.collect()

    np.testing.assert_array_equal(batch.dones[:, 0], [0, 0, 1, 0, 0])  # time limit at step 3
    np.testing.assert_array_equal(batch.dones[:, 1], [0, 1, 0, 1, 0])  # terminal every 2
    # After an episode end the next observation is the new episode's first...
    np.testing.assert_array_equal(batch.obs[3, 0], [0, 1])
    np.testing.assert_array_equal(batch.obs[2, 1], [0, 1])
    # ...while the truncation is bootstrapped from the *final* observation [3, 0].
    expected = policy.predict_values(np.array([[3, 0]], dtype=np.float32))[0]
    assert batch.truncation_values[2, 0] == pytest.approx(expected)
    assert np.count_nonzero(batch.truncation_values[:, 0]) == 1
    assert np.all(batch.truncation_values[:, 1] == 0)  # terminal states bootstrap nothing
    np.testing.assert_allclose(
        batch.last_values, policy.predict_values(np.array([[2, 1], [1, 2]], dtype=np.float32))
    )

    assert episodes == [EpisodeStats(1, 3.0, 2), EpisodeStats(0, 6.0, 3), EpisodeStats(1, 3.0, 2)]
    assert ended == [1, 0, 1]
    assert len(steps) == 10
    for env_index, obs, action, true_reward, render_state in steps:
        # The render state handed over is the one the observation was taken in.
        np.testing.assert_array_equal(render_state["state"], obs)
        assert true_reward == obs[0] + 1
        assert action.shape == (1,) and abs(action[0]) <= 1.0
        assert env_index in (0, 1)

    # The next batch continues the episodes where this one stopped.
    batch2, _ = collector.collect()
    np.testing.assert_array_equal(batch2.obs[0], [[2, 1], [1, 2]])
    assert collector.total_steps == 20


def test_missing_true_reward_and_bad_reward_shape_fail_clearly() -> None:
    class NoInfo(CountingEnv):
        def step(self, action: np.ndarray):  # type: ignore[override]
            obs, r, term, trunc, _ = super().step(action)
            return obs, r, term, trunc, {}

    with pytest.raises(KeyError, match="HideReward"):
        RolloutCollector([NoInfo()], _policy(), 2, Sentinel()).collect()

    class Scalar:
        def rewards(
            self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, infos: Sequence[Any]
        ) -> np.ndarray:
            return np.zeros(())

    with pytest.raises(ValueError, match="one reward per env"):
        RolloutCollector([CountingEnv()], _policy(), 2, Scalar()).collect()
