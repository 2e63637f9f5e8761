"""Proximal policy optimisation (Schulman et al., 2017) with the clipped surrogate.

Read top to bottom: :class:`PPOConfig` holds every hyperparameter, :meth:`PPO.update`
turns one :class:`~prefdist.rl.buffers.RolloutBatch` into several epochs of minibatch Adam
steps on ``clipped policy loss + vf_coef * value loss - ent_coef * entropy``.

The update computes where the policy is (``policy.to(device)`` first); ``amp`` ("bf16",
"fp16") runs its forward passes in mixed precision there when that is CUDA.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from prefdist.core.devices import MixedPrecision, to_device
from prefdist.rl.buffers import (
    RolloutBatch,
    check_return_settings,
    explained_variance,
    flatten_steps,
    prepare_batch,
)
from prefdist.rl.normalization import ReturnScaler, RewardScale
from prefdist.rl.policies import GaussianMlpPolicy


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters. Defaults are the usual MuJoCo settings (SB3 / CleanRL)."""

    gamma: float = 0.99
    gae_lambda: float = 0.95
    learning_rate: float = 3e-4
    adam_eps: float = 1e-5
    n_epochs: int = 10
    minibatch_size: int = 64
    clip_range: float = 0.2
    # Clip the value prediction's change around the old value, like the policy ratio;
    # None disables it (it often hurts, see Andrychowicz et al. 2021).
    clip_range_vf: float | None = None
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    # Stop the epoch loop once the approximate KL to the behaviour policy exceeds
    # 1.5 * target_kl (SB3's rule); None never stops early.
    target_kl: float | None = None
    normalize_advantage: bool = True
    # "return_std": divide rewards by a running std of the discounted return before GAE.
    reward_scale: RewardScale = "none"
    seed: int = 0

    def __post_init__(self) -> None:
        check_return_settings(self.reward_scale, self.gamma, self.gae_lambda)
        if self.n_epochs < 1 or self.minibatch_size < 1:
            raise ValueError("n_epochs and minibatch_size must be positive")
        if self.clip_range <= 0.0:
            raise ValueError(f"clip_range must be positive, got {self.clip_range}")


def _gaussian_kl(
    old_mean: torch.Tensor, old_std: torch.Tensor, new: torch.distributions.Normal
) -> torch.Tensor:
    """Exact mean KL(old || new) over the batch, summed over action dimensions."""
    old = torch.distributions.Normal(old_mean, old_std)
    return torch.distributions.kl_divergence(old, new).sum(-1).mean()


class PPO:
    """Learner that owns ``policy`` and updates it in place from rollout batches."""

    def __init__(self, policy: GaussianMlpPolicy, config: PPOConfig | None = None,
                 amp: str = "off"):
        self.policy = policy
        self.config = config or PPOConfig()
        self.precision = MixedPrecision(amp, policy.device)  # off on the CPU
        self.optimizer = torch.optim.Adam(
            policy.parameters(), lr=self.config.learning_rate, eps=self.config.adam_eps
        )
        self.return_scaler = ReturnScaler(self.config.gamma)
        # Minibatch shuffling has its own generator so that a seeded run is reproducible
        # whatever else draws from torch's global RNG.
        self.generator = torch.Generator().manual_seed(self.config.seed)
        self.num_updates = 0

    def update(self, batch: RolloutBatch) -> dict[str, float]:
        """One PPO iteration on ``batch``; returns diagnostics for logging."""
        cfg = self.config
        policy = self.policy
        scaler = self.return_scaler if cfg.reward_scale == "return_std" else None
        device = policy.device
        advantages, returns, obs, actions, old_log_probs = prepare_batch(
            batch, cfg.gamma, cfg.gae_lambda, scaler, device
        )
        old_values = to_device(flatten_steps(batch.values), device, torch.float32)
        adv = to_device(flatten_steps(advantages), device)
        ret = to_device(flatten_steps(returns), device)
        with torch.no_grad():
            old_dist = policy.distribution(obs)
            old_mean, old_std = old_dist.mean.clone(), old_dist.stddev.clone()

        n = obs.shape[0]
        sums = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "clip_fraction": 0.0}
        n_minibatches = 0
        approx_kl = 0.0
        epochs_run = 0
        stop = False
        for _epoch in range(cfg.n_epochs):
            # Drawn on the CPU (the generator's device), so every device shuffles alike.
            perm = torch.randperm(n, generator=self.generator).to(device)
            for start in range(0, n, cfg.minibatch_size):
                idx = perm[start : start + cfg.minibatch_size]
                with self.precision.autocast():
                    log_probs, entropy, values = policy.evaluate(obs[idx], actions[idx])
                log_probs, entropy, values = log_probs.float(), entropy.float(), values.float()
                log_ratio = log_probs - old_log_probs[idx]
                ratio = log_ratio.exp()
                with torch.no_grad():
                    # Low-variance unbiased KL estimator (Schulman's "k3").
                    approx_kl = float(((ratio - 1.0) - log_ratio).mean())
                if cfg.target_kl is not None and approx_kl > 1.5 * cfg.target_kl:
                    stop = True
                    break

                mb_adv = adv[idx]
                if cfg.normalize_advantage and len(idx) > 1:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                clipped_ratio = ratio.clamp(1.0 - cfg.clip_range, 1.0 + cfg.clip_range)
                policy_loss = torch.max(-mb_adv * ratio, -mb_adv * clipped_ratio).mean()

                if cfg.clip_range_vf is None:
                    value_loss = F.mse_loss(values, ret[idx])
                else:
                    values_clipped = old_values[idx] + (values - old_values[idx]).clamp(
                        -cfg.clip_range_vf, cfg.clip_range_vf
                    )
                    value_loss = torch.max(
                        (values - ret[idx]) ** 2, (values_clipped - ret[idx]) ** 2
                    ).mean()

                loss = policy_loss - cfg.ent_coef * entropy.mean() + cfg.vf_coef * value_loss
                self.optimizer.zero_grad()
                self.precision.backward(loss)
                self.precision.unscale(self.optimizer)
                torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
                self.precision.step(self.optimizer)

                sums["policy_loss"] += policy_loss.item()
                sums["value_loss"] += value_loss.item()
                sums["entropy"] += entropy.mean().item()
                sums["clip_fraction"] += float(
                    ((ratio - 1.0).abs() > cfg.clip_range).float().mean()
                )
                n_minibatches += 1
            if stop:
                break
            epochs_run += 1

        with torch.no_grad():
            kl = float(_gaussian_kl(old_mean, old_std, policy.distribution(obs)))
        stats = {k: v / max(n_minibatches, 1) for k, v in sums.items()}
        stats.update(
            kl=kl,
            approx_kl=approx_kl,
            epochs=float(epochs_run),
            minibatch_steps=float(n_minibatches),
            explained_variance=explained_variance(batch.values, returns),
            std=policy.log_std.exp().mean().item(),
            learning_rate=float(self.optimizer.param_groups[0]["lr"]),
        )
        if cfg.reward_scale == "return_std":
            stats["return_std"] = float(np.sqrt(self.return_scaler.return_rms.var.item()))

        # The normaliser moves only after the step, so the step itself used exactly the
        # normalisation the batch was collected with (its log-probs stay valid).
        if policy.normalize_obs:
            policy.obs_rms.update(flatten_steps(batch.obs).reshape(n, -1))
        policy.version += 1
        self.num_updates += 1
        return stats

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs: policy (with normaliser), version, Adam state,
        return scaler and the shuffling RNG."""
        return {
            "config": asdict(self.config),
            "policy": self.policy.state_dict(),
            "policy_version": self.policy.version,
            "optimizer": self.optimizer.state_dict(),
            "return_scaler": self.return_scaler.state_dict(),
            "generator": self.generator.get_state(),
            "num_updates": self.num_updates,
            "grad_scaler": self.precision.state_dict(),  # {} unless fp16 on CUDA
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.policy.version = int(state["policy_version"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.return_scaler.load_state_dict(state["return_scaler"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
        self.precision.load_state_dict(state.get("grad_scaler"))
