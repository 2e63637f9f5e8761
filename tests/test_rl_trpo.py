"""TRPO: the trust region holds, the line search falls back, CG solves what it should."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefdist.envs.wrappers import HideReward
from prefdist.rl.policies import GaussianMlpPolicy
from prefdist.rl.rollout import RolloutCollector, TrueReward
from prefdist.rl.trpo import TRPO, TRPOConfig, conjugate_gradient

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _pendulum_setup(seed: int = 0) -> tuple[GaussianMlpPolicy, RolloutCollector]:
    envs = [HideReward(gym.make("Pendulum-v1")) for _ in range(2)]
    policy = GaussianMlpPolicy(envs[0].observation_space, envs[0].action_space, seed=seed)
    return policy, RolloutCollector(envs, policy, 256, TrueReward(), seed=seed)


def _step_kl(old: GaussianMlpPolicy, new: GaussianMlpPolicy, obs: np.ndarray) -> float:
    """KL(old || new) of the policy step, with the normalisation the batch used (the
    normaliser only moves after the step, by design)."""
    stepped = copy.deepcopy(new)
    stepped.obs_rms.load_state_dict(old.obs_rms.state_dict())
    obs_t = torch.from_numpy(obs.reshape(-1, obs.shape[-1]))
    with torch.no_grad():
        kl = torch.distributions.kl_divergence(old.distribution(obs_t), stepped.distribution(obs_t))
    return float(kl.sum(-1).mean())


def test_conjugate_gradient_solves_spd_system() -> None:
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(6, 6, generator=gen, dtype=torch.float64)
    a = m @ m.T + 0.5 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, generator=gen, dtype=torch.float64)
    x = conjugate_gradient(lambda v: a @ v, b, iters=20)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-8, atol=1e-8)
    # Few iterations still give a descent direction of the quadratic (what TRPO relies on).
    assert float(b @ conjugate_gradient(lambda v: a @ v, b, iters=2)) > 0


@pytest.mark.parametrize(
    ("max_kl", "cg_damping"),
    # The last case has no damping and a big region, where the quadratic KL model
    # underestimates the real KL and the line search has to shrink the step.
    [(0.01, 0.1), (0.001, 0.1), (0.5, 0.0)],
)
def test_measured_kl_stays_within_max_kl(max_kl: float, cg_damping: float) -> None:
    policy, collector = _pendulum_setup()
    learner = TRPO(policy, TRPOConfig(max_kl=max_kl, cg_damping=cg_damping))
    accepted, backtracked = 0, 0
    for _ in range(4):
        batch, _ = collector.collect()
        old = copy.deepcopy(policy)
        stats = learner.update(batch)
        kl = _step_kl(old, policy, batch.obs)
        assert kl <= max_kl * (1 + 1e-4) + 1e-7
        assert kl == pytest.approx(stats["kl"], rel=1e-3, abs=1e-7)
        if stats["line_search_accepted"]:
            accepted += 1
            # A real step was taken, not a vanishing one.
            assert kl > 0.01 * max_kl and 0 < stats["step_fraction"] <= 1
            assert stats["surrogate_improvement"] > 0
            backtracked += stats["line_search_tries"] > 1
    assert accepted >= 3
    if max_kl == 0.5:
        assert backtracked


def test_line_search_failure_keeps_old_policy_and_still_fits_values() -> None:
    policy, collector = _pendulum_setup()
    # No step can improve by a billion times the predicted amount.
    learner = TRPO(policy, TRPOConfig(line_search_accept_ratio=1e9))
    batch, _ = collector.collect()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    stats = learner.update(batch)
    assert stats["line_search_accepted"] == 0.0
    assert stats["step_fraction"] == 0.0 and stats["kl"] == 0.0
    after = policy.state_dict()
    for name in before:
        if name.startswith(("pi_net.", "log_std")):
            assert torch.equal(after[name], before[name]), f"{name} moved without an accepted step"
    assert any(not torch.equal(after[n], before[n]) for n in before if n.startswith("vf_net."))
