"""A2C and the categorical policies: the update's math on hand-sized cases, the lr schedule,
the CNN's shapes and input layout, discrete and image rollouts, checkpoints, presets, and
learning CartPole from the true reward."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefdist.envs import RENDER_STATE_KEY, TRUE_REWARD_KEY
from prefdist.envs.wrappers import HideReward
from prefdist.reward.nets import CnnRewardEnsemble
from prefdist.rl.a2c import A2C, A2CConfig, TFRMSprop
from prefdist.rl.buffers import RolloutBatch, concat_batches
from prefdist.rl.loop import train
from prefdist.rl.policies import (
    CategoricalCnnPolicy,
    CategoricalMlpPolicy,
    GaussianMlpPolicy,
    make_policy,
)
from prefdist.rl.ppo import PPOConfig
from prefdist.rl.registry import RLPreset, default_preset, make_learner
from prefdist.rl.rollout import ModelReward, RolloutCollector, TrueReward

VEC = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
FRAMES = gym.spaces.Box(0, 255, shape=(84, 84, 4), dtype=np.uint8)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _batch(
    rewards: Sequence[Sequence[float]],
    values: Sequence[Sequence[float]],
    dones: Sequence[Sequence[float]],
    last_values: Sequence[float],
    truncation_values: Sequence[Sequence[float]] | None = None,
    obs: np.ndarray | None = None,
    actions: np.ndarray | None = None,
) -> RolloutBatch:
    """A (T, N) batch from nested lists; observations and actions default to zeros."""
    r = np.asarray(rewards, dtype=np.float32)
    t, n = r.shape
    return RolloutBatch(
        obs=np.zeros((t, n, 4), np.float32) if obs is None else obs,
        actions=np.zeros((t, n), np.int64) if actions is None else actions,
        log_probs=np.zeros((t, n), np.float32),
        values=np.asarray(values, dtype=np.float32),
        rewards=r,
        dones=np.asarray(dones, dtype=np.float32),
        truncation_values=(
            np.zeros((t, n), np.float32)
            if truncation_values is None
            else np.asarray(truncation_values, dtype=np.float32)
        ),
        last_values=np.asarray(last_values, dtype=np.float32),
    )


def _mlp_policy(n_actions: int = 3, seed: int = 0) -> CategoricalMlpPolicy:
    # No observation normaliser: it moves after each update and would blur before/after
    # comparisons of the same observation.
    return CategoricalMlpPolicy(VEC, gym.spaces.Discrete(n_actions), normalize_obs=False, seed=seed)


# --- targets ---------------------------------------------------------------------------


def test_n_step_returns_bootstrap_and_stop_at_episode_ends() -> None:
    # γ = 0.5, rewards 1, 2, 3, V(s_t) = 0.5, 1, 1.5 and V(s_3) = 10 in three envs:
    # env 0 continues (as Atari envs always do for the agent), env 1 reaches a terminal
    # state at t = 1, env 2 hits a time limit at t = 1 whose final observation has V = 4.
    batch = _batch(
        rewards=[[1, 1, 1], [2, 2, 2], [3, 3, 3]],
        values=[[0.5] * 3, [1.0] * 3, [1.5] * 3],
        dones=[[0, 0, 0], [0, 1, 1], [0, 0, 0]],
        truncation_values=[[0, 0, 0], [0, 0, 4], [0, 0, 0]],
        last_values=[10, 10, 10],
    )
    advantages, returns = A2C(_mlp_policy(), A2CConfig(gamma=0.5)).compute_targets(batch)
    # env 0: R_2 = 3 + .5*10 = 8, R_1 = 2 + .5*8 = 6, R_0 = 1 + .5*6 = 4
    # env 1: R_2 = 8 (next episode), R_1 = 2 (terminal: nothing after), R_0 = 1 + .5*2 = 2
    # env 2: R_2 = 8, R_1 = 2 + .5*4 = 4 (bootstrapped from the final obs), R_0 = 3
    expected = np.array([[4, 2, 3], [6, 2, 4], [8, 8, 8]], dtype=np.float32)
    np.testing.assert_allclose(returns, expected, rtol=1e-6)
    np.testing.assert_allclose(advantages, expected - batch.values, rtol=1e-6)


def test_gae_lambda_below_one_gives_td_advantages() -> None:
    batch = _batch(rewards=[[1], [2]], values=[[0.5], [1.0]], dones=[[0], [0]], last_values=[4])
    advantages, _ = A2C(_mlp_policy(), A2CConfig(gamma=0.5, gae_lambda=0.0)).compute_targets(batch)
    # δ_t = r_t + γ V(s_{t+1}) - V(s_t): 1 + .5 - .5 = 1 and 2 + 2 - 1 = 3
    np.testing.assert_allclose(advantages[:, 0], [1.0, 3.0])


# --- the update --------------------------------------------------------------------------


def test_losses_match_hand_computed_values_at_a_uniform_policy() -> None:
    policy = _mlp_policy(n_actions=2)
    with torch.no_grad():  # logits 0 (π uniform) and V 0 everywhere
        for head in (policy.pi_net[-1], policy.vf_net[-1]):
            head.weight.zero_()
            head.bias.zero_()
    obs = np.random.default_rng(0).normal(size=(2, 1, 4)).astype(np.float32)
    # γ 0.5, rewards 1 then -1 and an episode end: R = (1 - .5, -1) = (.5, -1) = A
    batch = _batch(
        rewards=[[1], [-1]], values=[[0], [0]], dones=[[0], [1]], last_values=[7],
        obs=obs, actions=np.array([[0], [1]]),
    )  # fmt: skip
    stats = A2C(policy, A2CConfig(gamma=0.5)).update(batch)
    log2 = math.log(2.0)
    assert stats["policy_loss"] == pytest.approx(-((0.5 - 1.0) / 2) * -log2)  # -mean(A log π)
    assert stats["value_loss"] == pytest.approx((0.5**2 + 1.0**2) / 2)  # mean((V - R)²)
    assert stats["entropy"] == pytest.approx(log2)
    assert stats["explained_variance"] == pytest.approx(0.0)  # V = 0 explains nothing
    assert stats["learning_rate"] == pytest.approx(7e-4)
    assert stats["grad_norm"] > 0.0


def _one_sample(policy: CategoricalMlpPolicy, action: int, reward: float) -> RolloutBatch:
    """One step of one env that ended the episode: R = reward, A = reward - V(s)."""
    obs = np.ones((1, 1, 4), dtype=np.float32)
    value = float(policy.predict_values(obs[0])[0])
    return _batch(
        rewards=[[reward]], values=[[value]], dones=[[1]], last_values=[0],
        obs=obs, actions=np.array([[action]]),
    )  # fmt: skip


def _log_prob(policy: CategoricalMlpPolicy, action: int) -> float:
    with torch.no_grad():
        obs = torch.ones(1, 4)
        return float(policy.evaluate(obs, torch.tensor([action]))[0][0])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_step_raises_log_prob_of_positive_advantage_and_lowers_negative(sign: float) -> None:
    policy = _mlp_policy()
    batch = _one_sample(policy, action=1, reward=sign * 5.0)
    before = _log_prob(policy, 1)
    A2C(policy, A2CConfig(ent_coef=0.0, learning_rate=0.05)).update(batch)
    after = _log_prob(policy, 1)
    assert (after - before) * sign > 1e-4, (before, after)


def test_entropy_bonus_raises_entropy_when_advantages_are_zero() -> None:
    policy = _mlp_policy()
    with torch.no_grad():
        policy.pi_net[-1].bias.copy_(torch.tensor([2.0, 0.0, -2.0]))  # far from uniform
    obs = torch.ones(1, 4)

    def entropy() -> float:
        with torch.no_grad():
            return float(policy.distribution(obs).entropy()[0])

    before = entropy()
    batch = _one_sample(policy, action=0, reward=0.0)
    batch = batch._replace(values=np.zeros_like(batch.values))  # R = 0 = V: A = 0
    stats = A2C(policy, A2CConfig(ent_coef=0.01, learning_rate=0.05)).update(batch)
    assert stats["policy_loss"] == 0.0
    assert entropy() > before + 1e-6


def test_value_loss_moves_v_toward_the_return() -> None:
    policy = _mlp_policy()
    obs = np.ones((1, 4), dtype=np.float32)
    before = float(policy.predict_values(obs)[0])
    A2C(policy, A2CConfig(learning_rate=0.05)).update(_one_sample(policy, action=0, reward=5.0))
    after = float(policy.predict_values(obs)[0])
    assert abs(after - 5.0) < abs(before - 5.0) - 1e-3, (before, after)


def test_learning_rate_decays_linearly_to_zero_at_lr_decay_steps() -> None:
    policy = _mlp_policy()
    learner = A2C(policy, A2CConfig(lr_decay_steps=40))
    assert learner.learning_rate_at(0) == pytest.approx(7e-4)
    assert learner.learning_rate_at(20) == pytest.approx(3.5e-4)
    assert learner.learning_rate_at(40) == 0.0 and learner.learning_rate_at(1000) == 0.0
    # 5 steps x 2 envs = 10 env steps per update: lr 7e-4 * (1, .75, .5, .25, 0)
    batch = _batch(rewards=[[1, -1]] * 5, values=[[0, 0]] * 5, dones=[[0, 0]] * 5,
                   last_values=[1, 1], obs=np.ones((5, 2, 4), np.float32))  # fmt: skip
    lrs = [learner.update(batch)["learning_rate"] for _ in range(4)]
    np.testing.assert_allclose(lrs, 7e-4 * np.array([1.0, 0.75, 0.5, 0.25]))
    assert learner.env_steps == 40
    frozen = copy.deepcopy(policy.state_dict())
    assert learner.update(batch)["learning_rate"] == 0.0
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in frozen.items())  # lr 0
    assert A2C(_mlp_policy(), A2CConfig(lr_decay_steps=None)).learning_rate_at(10**9) == 7e-4


def test_tf_rmsprop_matches_tensorflows_update_rule() -> None:
    w = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    optimizer = TFRMSprop([w], lr=0.1, alpha=0.9, eps=1e-5)
    ms = np.ones(2)  # TensorFlow 1 starts the mean square at 1, not 0
    expected = np.array([1.0, -2.0])
    for g in ([0.5, -3.0], [0.1, 1.0]):
        w.grad = torch.tensor(g)
        optimizer.step()
        ms = 0.9 * ms + 0.1 * np.square(g)
        expected -= 0.1 * np.array(g) / np.sqrt(ms + 1e-5)  # ε inside the root
        np.testing.assert_allclose(w.detach().numpy(), expected, rtol=1e-6)


def test_one_update_leaves_a_fresh_cnn_policy_near_uniform() -> None:
    # torch's RMSprop (ms from 0) moves every one of the CNN's 1.7M weights by ~10 lr in
    # the first step and takes this policy's entropy from log 6 = 1.79 to ~0.76.
    rng = np.random.default_rng(0)
    policy = CategoricalCnnPolicy(FRAMES, gym.spaces.Discrete(6), seed=0)
    obs = rng.integers(0, 256, size=(5, 16, 84, 84, 4), dtype=np.uint8)
    actions, _, values = policy.act(obs.reshape(80, 84, 84, 4), generator=torch.Generator())
    batch = _batch(
        rewards=rng.choice([-1.0, 0.0, 1.0], size=(5, 16)), values=values.reshape(5, 16),
        dones=np.zeros((5, 16)), last_values=np.zeros(16), obs=obs,
        actions=actions.reshape(5, 16),
    )  # fmt: skip
    A2C(policy).update(batch)
    with torch.no_grad():
        entropy = policy.distribution(torch.from_numpy(obs.reshape(80, 84, 84, 4))).entropy()
    assert float(entropy.mean()) > 0.99 * math.log(6)


def test_config_defaults_are_the_papers_and_bad_values_fail() -> None:
    cfg = A2CConfig()
    assert (cfg.n_steps, cfg.gamma, cfg.gae_lambda, cfg.ent_coef, cfg.vf_coef) == (
        5, 0.99, 1.0, 0.01, 0.5,
    )  # fmt: skip
    assert (cfg.learning_rate, cfg.rmsprop_alpha, cfg.rmsprop_eps) == (7e-4, 0.99, 1e-5)
    assert (cfg.lr_decay_steps, cfg.max_grad_norm) == (80_000_000, 0.5)
    optimizer = A2C(_mlp_policy(), cfg).optimizer
    assert isinstance(optimizer, TFRMSprop)
    assert optimizer.defaults["alpha"] == 0.99 and optimizer.defaults["eps"] == 1e-5
    torch_rmsprop = A2C(_mlp_policy(), A2CConfig(tf_rmsprop=False)).optimizer
    assert isinstance(torch_rmsprop, torch.optim.RMSprop)
    with pytest.raises(ValueError, match="reward_scale"):
        A2CConfig(reward_scale="std")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lr_decay_steps"):
        A2CConfig(lr_decay_steps=0)


# --- policies ----------------------------------------------------------------------------


def test_cnn_policy_shapes_on_uint8_frame_stacks() -> None:
    policy = CategoricalCnnPolicy(FRAMES, gym.spaces.Discrete(6), seed=0)
    obs = np.random.default_rng(0).integers(0, 256, size=(5, 84, 84, 4), dtype=np.uint8)
    actions, log_probs, values = policy.act(obs, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (5,) and actions.dtype == np.int64
    assert np.all((actions >= 0) & (actions < 6))
    assert log_probs.shape == (5,) and values.shape == (5,)
    logits, v = policy(torch.from_numpy(obs))
    assert logits.shape == (5, 6) and v.shape == (5,)
    assert policy.fc[0].in_features == 7 * 7 * 64  # the Nature-DQN torso on 84x84
    # Policy head gain 0.01: the initial policy is close to uniform.
    entropy = policy.distribution(torch.from_numpy(obs)).entropy()
    np.testing.assert_allclose(entropy.detach().numpy(), math.log(6), atol=1e-3)
    lp, _, v2 = policy.evaluate(torch.from_numpy(obs), torch.from_numpy(actions))
    np.testing.assert_allclose(lp.detach().numpy(), log_probs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v2.detach().numpy(), values, rtol=1e-5, atol=1e-6)
    assert np.array_equal(policy.act(obs, deterministic=True)[0], logits.argmax(-1).numpy())


def test_cnn_policy_reads_frames_as_the_reward_cnn_does() -> None:
    obs = np.random.default_rng(1).integers(0, 256, size=(3, 84, 84, 4), dtype=np.uint8)
    acts = np.array([0, 1, 2])
    policy = CategoricalCnnPolicy(FRAMES, gym.spaces.Discrete(3), seed=0)
    # One array feeds both nets.
    rewards = CnnRewardEnsemble(FRAMES, gym.spaces.Discrete(3))(
        torch.from_numpy(obs), torch.from_numpy(acts)
    )
    assert rewards.shape == (3, 3)
    # Channels-first stacks work too, and mean the same thing: the same weights give the
    # same outputs on the transposed frames.
    first = gym.spaces.Box(0, 255, shape=(4, 84, 84), dtype=np.uint8)
    policy_cf = CategoricalCnnPolicy(first, gym.spaces.Discrete(3), seed=1)
    policy_cf.load_state_dict(policy.state_dict())
    with torch.no_grad():
        a = policy(torch.from_numpy(obs))
        b = policy_cf(torch.from_numpy(np.ascontiguousarray(np.moveaxis(obs, -1, 1))))
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)


def test_make_policy_picks_by_spaces_and_weights_broadcast() -> None:
    assert isinstance(make_policy(FRAMES, gym.spaces.Discrete(4)), CategoricalCnnPolicy)
    assert isinstance(make_policy(VEC, gym.spaces.Discrete(2)), CategoricalMlpPolicy)
    box = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    assert isinstance(make_policy(VEC, box), GaussianMlpPolicy)
    with pytest.raises(ValueError, match="Discrete action space"):
        CategoricalMlpPolicy(VEC, box)

    learner_policy = CategoricalMlpPolicy(VEC, gym.spaces.Discrete(2), seed=0)
    learner_policy.update_obs_stats(np.random.default_rng(0).normal(3.0, 2.0, size=(50, 4)))
    learner_policy.version = 4
    replica = CategoricalMlpPolicy(VEC, gym.spaces.Discrete(2), seed=1)
    assert replica.set_weights(learner_policy.get_weights()) and replica.version == 4
    obs = np.random.default_rng(1).normal(3.0, 2.0, size=(8, 4)).astype(np.float32)
    gens = [torch.Generator().manual_seed(0) for _ in range(2)]
    mine, theirs = learner_policy.act(obs, generator=gens[0]), replica.act(obs, generator=gens[1])
    for x, y in zip(mine, theirs, strict=True):
        np.testing.assert_array_equal(x, y)
    stale = learner_policy.get_weights() | {"version": 3}
    assert replica.set_weights(stale) is False
    np.testing.assert_array_equal(learner_policy.clip_actions(np.array([2, 0])), [2, 0])


# --- rollouts with discrete actions and images --------------------------------------------


class FrameEnv(gym.Env):
    """84x84x4 uint8 frames whose pixels all equal the step count; ``Discrete(3)``; the
    oracle pays the action index; episodes end after ``length`` steps."""

    observation_space = FRAMES
    action_space = gym.spaces.Discrete(3)

    def __init__(self, length: int = 3):
        self.length = length
        self.t = 0
        self.actions: list[Any] = []

    def _obs(self) -> np.ndarray:
        return np.full((84, 84, 4), self.t, dtype=np.uint8)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {RENDER_STATE_KEY: {}}

    def step(self, action: Any):  # type: ignore[override]
        assert self.action_space.contains(action)
        self.actions.append(action)
        self.t += 1
        info = {TRUE_REWARD_KEY: float(action), RENDER_STATE_KEY: {}}
        return self._obs(), 0.0, self.t >= self.length, False, info


def test_collector_stores_int_actions_and_uint8_frames_for_the_reward_model() -> None:
    envs = [FrameEnv(length=3), FrameEnv(length=2)]
    policy = CategoricalCnnPolicy(FRAMES, FrameEnv.action_space, seed=0)
    calls: list[tuple[np.ndarray, np.ndarray]] = []

    def predict(obs: np.ndarray, acts: np.ndarray) -> np.ndarray:
        calls.append((obs, acts))
        return acts.astype(np.float32)  # r̂ = the action index

    hooked: list[tuple[np.ndarray, np.ndarray]] = []
    collector = RolloutCollector(
        envs, policy, 4, ModelReward(predict), seed=0,
        on_step=lambda i, o, a, r, s: hooked.append((o, a)),
    )  # fmt: skip
    batch, episodes = collector.collect()

    assert batch.obs.dtype == np.uint8 and batch.obs.shape == (4, 2, 84, 84, 4)
    assert batch.actions.dtype == np.int64 and batch.actions.shape == (4, 2)
    np.testing.assert_array_equal(batch.actions[:, 0], envs[0].actions)
    np.testing.assert_array_equal(batch.obs[:, 0, 0, 0, 0], [0, 1, 2, 0])  # reset after 3
    np.testing.assert_array_equal(batch.dones[:, 1], [0, 1, 0, 1])
    # The reward model gets the whole rollout in one call, in the reward nets' layout:
    # uint8 frames (T*N, 84, 84, 4) and int64 indices (T*N,), which it one-hots.
    ((obs, acts),) = calls
    assert obs.dtype == np.uint8 and obs.shape == (8, 84, 84, 4)
    assert acts.dtype == np.int64 and acts.shape == (8,)
    np.testing.assert_array_equal(batch.rewards, batch.actions)
    # The recorder hook sees one scalar index and one uint8 frame stack per env step.
    assert len(hooked) == 8
    assert all(np.ndim(a) == 0 and np.issubdtype(np.asarray(a).dtype, np.integer)
               for _, a in hooked)  # fmt: skip
    assert all(o.dtype == np.uint8 and o.shape == (84, 84, 4) for o, _ in hooked)
    assert [e.length for e in episodes] == [2, 3, 2]
    # Batches from several workers still join along the env axis.
    joined = concat_batches([batch, batch])
    assert joined.actions.shape == (4, 4) and joined.last_values.shape == (4,)
    # And A2C takes the batch as it is.
    stats = A2C(policy).update(batch)
    assert np.isfinite(stats["policy_loss"]) and policy.version == 1


def test_collector_on_cartpole_gives_float_obs_and_int_actions() -> None:
    envs = [HideReward(gym.make("CartPole-v1")) for _ in range(2)]
    policy = CategoricalMlpPolicy(envs[0].observation_space, envs[0].action_space, seed=0)
    batch, _ = RolloutCollector(envs, policy, 5, TrueReward(), seed=0).collect()
    assert batch.obs.dtype == np.float32 and batch.obs.shape == (5, 2, 4)
    assert batch.actions.dtype == np.int64 and batch.actions.shape == (5, 2)
    np.testing.assert_array_equal(batch.rewards, 1.0)


# --- checkpoints and presets -------------------------------------------------------------


def _cartpole_setup(seed: int) -> tuple[A2C, RolloutCollector]:
    envs = [HideReward(gym.make("CartPole-v1")) for _ in range(2)]
    policy = CategoricalMlpPolicy(envs[0].observation_space, envs[0].action_space, seed=seed)
    # A short lr schedule, so a resume that lost the env-step clock would step differently.
    learner = A2C(policy, A2CConfig(lr_decay_steps=200, reward_scale="return_std"))
    return learner, RolloutCollector(envs, policy, 5, TrueReward(), seed=5)


def test_state_dict_resume_reproduces_the_next_update() -> None:
    learner, collector = _cartpole_setup(seed=5)
    batches = [collector.collect()[0] for _ in range(3)]
    learner.update(batches[0])
    learner.update(batches[1])
    checkpoint = copy.deepcopy(learner.state_dict())
    expected = learner.update(batches[2])

    resumed, _ = _cartpole_setup(seed=99)  # different initial weights, all overwritten
    resumed.load_state_dict(checkpoint)
    assert resumed.env_steps == 20 and resumed.policy.version == 2
    assert resumed.update(batches[2]) == expected
    for k, v in learner.policy.state_dict().items():
        assert torch.equal(v, resumed.policy.state_dict()[k]), k
    assert expected["learning_rate"] == pytest.approx(7e-4 * (1 - 20 / 200))


def test_presets_and_learner_choice() -> None:
    atari = default_preset("ALE/Pong-v5", "a2c")
    assert (atari.n_envs, atari.n_steps) == (16, 5) and atari.learner == A2CConfig()
    toy = default_preset("CartPole-v1", "a2c")
    assert isinstance(toy.learner, A2CConfig) and toy.n_steps == toy.learner.n_steps
    with pytest.raises(ValueError, match="n_steps"):
        RLPreset(n_envs=1, n_steps=20, learner=A2CConfig())
    with pytest.raises(ValueError, match="unknown algo"):
        default_preset("CartPole-v1", "dqn")
    with pytest.raises(TypeError, match="GaussianMlpPolicy"):
        make_learner(_mlp_policy(), PPOConfig())


def test_a2c_steps_the_projects_atari_env() -> None:
    pytest.importorskip("ale_py")
    from prefdist.envs.atari import make_atari_env

    envs = [make_atari_env("pong", seed=i) for i in range(2)]
    try:
        policy = make_policy(envs[0].observation_space, envs[0].action_space, seed=0)
        # (4, 84, 84) channel-first stacks there; the policy reads them as the reward CNN does.
        assert isinstance(policy, CategoricalCnnPolicy) and not policy.channels_last
        collector = RolloutCollector(envs, policy, 5, TrueReward(), seed=0)
        batch, _ = collector.collect()
        assert batch.obs.shape == (5, 2, 4, 84, 84) and batch.obs.dtype == np.uint8
        assert batch.actions.shape == (5, 2) and batch.actions.dtype == np.int64
        stats = A2C(policy, default_preset("ALE/Pong-v5", "a2c").learner).update(batch)
        assert np.isfinite(stats["value_loss"]) and stats["learning_rate"] == 7e-4
    finally:
        for env in envs:
            env.close()


# --- learning ----------------------------------------------------------------------------

# A uniformly random policy balances CartPole-v1 for about 22 steps. With this budget
# (~6 s on one core) seeds 0-4 average 160-220 over their last 10k steps.
CARTPOLE_RANDOM_RETURN = 22.0
BUDGET_STEPS = 30_000


@pytest.mark.slow
def test_a2c_true_reward_learns_cartpole() -> None:
    start = time.perf_counter()
    result = train(
        lambda: HideReward(gym.make("CartPole-v1")),
        default_preset("CartPole-v1", "a2c"), BUDGET_STEPS, seed=0,
    )  # fmt: skip
    first = np.mean([r for _, r in result.episodes[:20]])
    last = np.mean([r for steps, r in result.episodes if steps > BUDGET_STEPS - 10_000])
    assert first < 2 * CARTPOLE_RANDOM_RETURN, f"the initial policy should be about random: {first}"
    assert last > 3 * CARTPOLE_RANDOM_RETURN, f"returns did not improve enough: {first} -> {last}"
    assert time.perf_counter() - start < 120  # a CI budget, with a margin for slow machines


class SideEnv(gym.Env):
    """36x36 frame stacks (4, 36, 36) with a bright block on the left or the right, drawn
    afresh each step; the oracle pays 1 for the action on the block's side (2 of 6 actions
    name a side, as Pong's RIGHT and LEFT do), else 0. A random policy earns 1/6."""

    observation_space = gym.spaces.Box(0, 255, (4, 36, 36), np.uint8)
    action_space = gym.spaces.Discrete(6)

    def _obs(self) -> np.ndarray:
        obs = np.zeros((4, 36, 36), np.uint8)
        col = 4 if self.side == 0 else 24
        obs[:, 14:22, col:col + 8] = 255
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        super().reset(seed=seed)
        self.side = int(self.np_random.integers(2))
        return self._obs(), {}

    def step(self, action: Any):  # type: ignore[override]
        reward = float(action == 2 + self.side)
        self.side = int(self.np_random.integers(2))
        return self._obs(), 0.0, False, False, {TRUE_REWARD_KEY: reward}


def test_a2c_with_the_papers_settings_learns_from_pixels() -> None:
    # The Atari path as a whole, the paper's defaults unchanged: the Nature CNN on uint8
    # stacks, 16 envs x 5 steps, TensorFlow's RMSProp (whose mean square starts at 1, so
    # the first few hundred updates are small steps) and the entropy bonus.
    envs = [SideEnv() for _ in range(16)]
    policy = CategoricalCnnPolicy(envs[0].observation_space, envs[0].action_space, seed=0)
    a2c = A2C(policy, A2CConfig())
    collector = RolloutCollector(envs, policy, 5, TrueReward(), seed=0)
    rewards = []
    for _ in range(900):
        batch, _ = collector.collect()
        a2c.update(batch)
        rewards.append(float(batch.rewards.mean()))
    first, last = np.mean(rewards[:50]), np.mean(rewards[-50:])
    assert abs(first - 1 / 6) < 0.06, f"the initial policy should be about random: {first}"
    assert last > 0.9, f"A2C did not learn the pixel task: {first:.2f} -> {last:.2f}"
