"""GaussianMlpPolicy: construction, batched acting, clipping and weight broadcast."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefdist.rl.policies import GaussianMlpPolicy

OBS = gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
ACT = gym.spaces.Box(-2.0, 2.0, shape=(1,), dtype=np.float32)


def test_rejects_non_box_spaces_with_clear_message() -> None:
    with pytest.raises(ValueError, match="Box action space"):
        GaussianMlpPolicy(OBS, gym.spaces.Discrete(3))
    with pytest.raises(ValueError, match="Box observation space"):
        GaussianMlpPolicy(gym.spaces.Discrete(4), ACT)


def test_act_is_batched_and_log_probs_refer_to_unclipped_actions() -> None:
    policy = GaussianMlpPolicy(OBS, ACT, log_std_init=1.5, seed=0)
    obs = np.random.default_rng(0).normal(size=(256, 3)).astype(np.float32)
    gen = torch.Generator().manual_seed(0)
    actions, log_probs, values = policy.act(obs, generator=gen)
    assert actions.shape == (256, 1) and log_probs.shape == (256,) and values.shape == (256,)
    # std e^1.5 ≈ 4.5 around a mean ≈ 0: many samples fall outside [-2, 2]...
    assert np.abs(actions).max() > 2.0
    # ...their log-probs are those of the unclipped sample...
    lp, _, v = policy.evaluate(torch.from_numpy(obs), torch.from_numpy(actions))
    np.testing.assert_allclose(lp.detach().numpy(), log_probs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(v.detach().numpy(), values, rtol=1e-5, atol=1e-6)
    # ...and only what goes to the env is clipped.
    clipped = policy.clip_actions(actions)
    assert clipped.min() >= -2.0 and clipped.max() <= 2.0
    inside = np.abs(actions) <= 2.0
    np.testing.assert_array_equal(clipped[inside], actions[inside])


def test_deterministic_act_returns_the_mean_and_rejects_unbatched_obs() -> None:
    policy = GaussianMlpPolicy(OBS, ACT, seed=0)
    obs = np.ones((2, 3), dtype=np.float32)
    a1, _, _ = policy.act(obs, deterministic=True)
    a2, _, _ = policy.act(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_allclose(a1, policy.distribution(torch.from_numpy(obs)).mean.detach().numpy())
    with pytest.raises(ValueError, match="batch of observations"):
        policy.act(np.ones(3, dtype=np.float32))


def test_seed_fixes_initial_weights() -> None:
    a = GaussianMlpPolicy(OBS, ACT, seed=3).get_weights()["state"]
    b = GaussianMlpPolicy(OBS, ACT, seed=3).get_weights()["state"]
    c = GaussianMlpPolicy(OBS, ACT, seed=4).get_weights()["state"]
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not all(np.array_equal(a[k], c[k]) for k in a)


def test_weights_broadcast_includes_normaliser_and_ignores_stale_versions() -> None:
    learner_policy = GaussianMlpPolicy(OBS, ACT, seed=0)
    replica = GaussianMlpPolicy(OBS, ACT, seed=1)
    learner_policy.obs_rms.update(np.random.default_rng(0).normal(5.0, 3.0, size=(100, 3)))
    learner_policy.version = 7
    weights = learner_policy.get_weights()
    # Plain numpy and ints: shippable without torch tensors.
    assert weights["version"] == 7
    assert all(isinstance(v, np.ndarray) for v in weights["state"].values())
    assert {"obs_rms.mean", "obs_rms.var", "obs_rms.count", "log_std"} <= set(weights["state"])

    assert replica.set_weights(weights) is True
    obs = np.random.default_rng(1).normal(5.0, 3.0, size=(8, 3)).astype(np.float32)
    a, lp, v = learner_policy.act(obs, generator=torch.Generator().manual_seed(0))
    b, lp2, v2 = replica.act(obs, generator=torch.Generator().manual_seed(0))
    for x, y in ((a, b), (lp, lp2), (v, v2)):
        np.testing.assert_array_equal(x, y)
    assert replica.version == 7

    stale = GaussianMlpPolicy(OBS, ACT, seed=2).get_weights()
    stale["version"] = 6
    assert replica.set_weights(stale) is False
    np.testing.assert_array_equal(
        replica.act(obs, deterministic=True)[0], learner_policy.act(obs, deterministic=True)[0]
    )

    # Mutating the exported dict must not reach into the policy.
    weights["state"]["log_std"][:] = 99.0
    assert learner_policy.log_std[0].item() != 99.0
