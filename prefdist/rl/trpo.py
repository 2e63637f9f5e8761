"""Trust region policy optimisation (Schulman et al., 2015), the paper's MuJoCo learner.

Each update maximises the importance-sampled surrogate ``E[ratio * A] + ent_coef * H``
subject to ``mean KL(old || new) <= max_kl``:

1. g = ∇ surrogate at the current parameters;
2. s ≈ F⁻¹ g by conjugate gradient, where F (the Fisher matrix = Hessian of the mean KL at
   the current parameters, plus damping) is only ever used through Hessian-vector products;
3. the largest step along s that the quadratic KL model allows, β s with
   β = sqrt(2 max_kl / sᵀFs), is shrunk geometrically until the *measured* KL is within
   max_kl and the surrogate *measurably* improves; if no fraction passes, the policy keeps
   its old parameters (a bad step is worse than none);
4. the value function, a separate network, is fitted to the λ-returns with Adam.

Defaults follow the paper (Appendix A.1): γ 0.995, λ 0.97, entropy bonus 0.01.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.nn.utils import parameters_to_vector

from prefdist.core.devices import to_device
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
class TRPOConfig:
    """TRPO hyperparameters; defaults are the paper's MuJoCo settings (use ent_coef=0.001
    for Swimmer) and the reference implementation's CG / line-search constants."""

    gamma: float = 0.995
    gae_lambda: float = 0.97
    max_kl: float = 0.01
    ent_coef: float = 0.01
    cg_iters: int = 10
    cg_damping: float = 0.1
    # Step sizes tried: full, shrink, shrink², ... (10 halvings go down to ~0.002).
    line_search_max_steps: int = 10
    line_search_shrink: float = 0.5
    # Also require improvement >= accept_ratio * (first-order predicted improvement of the
    # tried step). 0 only asks for a strict improvement.
    line_search_accept_ratio: float = 0.0
    vf_learning_rate: float = 1e-3
    vf_epochs: int = 5
    vf_minibatch_size: int = 64
    normalize_advantage: bool = True
    # "return_std": divide rewards by a running std of the discounted return before GAE.
    reward_scale: RewardScale = "none"
    seed: int = 0

    def __post_init__(self) -> None:
        check_return_settings(self.reward_scale, self.gamma, self.gae_lambda)
        if self.max_kl <= 0.0 or self.cg_damping < 0.0:
            raise ValueError("max_kl must be positive and cg_damping non-negative")
        if not 0.0 < self.line_search_shrink < 1.0:
            raise ValueError(f"line_search_shrink must be in (0, 1), got {self.line_search_shrink}")


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    iters: int = 10,
    residual_tol: float = 1e-10,
) -> torch.Tensor:
    """Approximately solve ``A x = b`` for symmetric positive-definite ``A`` given only
    ``matvec(v) = A v``; exact after ``dim`` iterations in exact arithmetic. Starts at 0."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = torch.dot(r, r)
    for _ in range(iters):
        if rr <= residual_tol:
            break
        ap = matvec(p)
        alpha = rr / torch.dot(p, ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


@torch.no_grad()
def _set_flat(params: list[torch.nn.Parameter], flat: torch.Tensor) -> None:
    """Copy a flat vector into ``params`` in place (each keeps its own storage)."""
    offset = 0
    for p in params:
        p.copy_(flat[offset : offset + p.numel()].view_as(p))
        offset += p.numel()


class TRPO:
    """Learner that owns ``policy`` and updates it in place from rollout batches."""

    def __init__(self, policy: GaussianMlpPolicy, config: TRPOConfig | None = None):
        self.policy = policy
        self.config = config or TRPOConfig()
        self.value_optimizer = torch.optim.Adam(
            policy.value_parameters(), lr=self.config.vf_learning_rate
        )
        self.return_scaler = ReturnScaler(self.config.gamma)
        self.generator = torch.Generator().manual_seed(self.config.seed)
        self.num_updates = 0

    def update(self, batch: RolloutBatch) -> dict[str, float]:
        """One TRPO iteration on ``batch``; returns diagnostics for logging."""
        cfg = self.config
        policy = self.policy
        scaler = self.return_scaler if cfg.reward_scale == "return_std" else None
        # Computes where the policy is, always in float32: conjugate gradients on
        # Hessian-vector products have no precision to spare.
        device = policy.device
        advantages, returns, obs, actions, old_log_probs = prepare_batch(
            batch, cfg.gamma, cfg.gae_lambda, scaler, device
        )
        adv = to_device(flatten_steps(advantages), device)
        ret = to_device(flatten_steps(returns), device)
        if cfg.normalize_advantage and len(adv) > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)

        params = policy.policy_parameters()
        with torch.no_grad():  # a constant while the parameters move
            old_dist = policy.distribution(obs)

        def surrogate() -> torch.Tensor:
            dist = policy.distribution(obs)
            ratio = (dist.log_prob(actions).sum(-1) - old_log_probs).exp()
            return (ratio * adv).mean() + cfg.ent_coef * dist.entropy().sum(-1).mean()

        def mean_kl() -> torch.Tensor:
            return (
                torch.distributions.kl_divergence(old_dist, policy.distribution(obs)).sum(-1).mean()
            )

        surr_before = surrogate()
        grad = parameters_to_vector(torch.autograd.grad(surr_before, params))
        surr_before = surr_before.item()
        entropy_before = float(old_dist.entropy().sum(-1).mean())

        # Hessian of the KL at the current parameters, via double backprop. The first
        # derivative's graph is built once and reused by every CG iteration.
        kl_grad = parameters_to_vector(torch.autograd.grad(mean_kl(), params, create_graph=True))

        def fisher_vector_product(v: torch.Tensor) -> torch.Tensor:
            hv = torch.autograd.grad(kl_grad @ v, params, retain_graph=True)
            return parameters_to_vector(hv) + cfg.cg_damping * v

        old_params = parameters_to_vector(params).detach().clone()
        accepted, fraction, kl, improvement, expected, tries = False, 0.0, 0.0, 0.0, 0.0, 0
        full_step = None
        if torch.isfinite(grad).all() and float(grad.norm()) > 0.0:
            step_dir = conjugate_gradient(fisher_vector_product, grad, cfg.cg_iters)
            shs = float(step_dir @ fisher_vector_product(step_dir))
            if np.isfinite(shs) and shs > 0.0:
                full_step = math.sqrt(2.0 * cfg.max_kl / shs) * step_dir
        if full_step is not None:
            expected_full = float(grad @ full_step)
            with torch.no_grad():
                for tries in range(1, cfg.line_search_max_steps + 1):
                    frac = cfg.line_search_shrink ** (tries - 1)
                    _set_flat(params, old_params + frac * full_step)
                    kl_try = float(mean_kl())
                    improve_try = float(surrogate()) - surr_before
                    if (
                        np.isfinite(kl_try)
                        and kl_try <= cfg.max_kl
                        and improve_try > 0.0
                        and improve_try >= cfg.line_search_accept_ratio * frac * expected_full
                    ):
                        accepted, fraction, kl, improvement = True, frac, kl_try, improve_try
                        expected = frac * expected_full
                        break
        if not accepted:
            _set_flat(params, old_params)

        value_loss = self._fit_value(obs, ret)
        stats = {
            "policy_loss": -(surr_before + improvement),
            "value_loss": value_loss,
            "entropy": entropy_before,
            "kl": kl,
            "line_search_accepted": float(accepted),
            "step_fraction": fraction,
            "line_search_tries": float(tries),
            "surrogate_improvement": improvement,
            "expected_improvement": expected,
            "explained_variance": explained_variance(batch.values, returns),
            "std": policy.log_std.exp().mean().item(),
        }
        if cfg.reward_scale == "return_std":
            stats["return_std"] = float(np.sqrt(self.return_scaler.return_rms.var.item()))

        # Normaliser moves only after the step: the trust region above was measured with
        # the normalisation the batch was collected with.
        if policy.normalize_obs:
            policy.obs_rms.update(flatten_steps(batch.obs).reshape(obs.shape[0], -1))
        policy.version += 1
        self.num_updates += 1
        return stats

    def _fit_value(self, obs: torch.Tensor, returns: torch.Tensor) -> float:
        """Minibatch Adam regression of V onto the λ-returns; mean loss of the last epoch."""
        cfg = self.config
        n = obs.shape[0]
        last_epoch_loss = 0.0
        for _epoch in range(cfg.vf_epochs):
            perm = torch.randperm(n, generator=self.generator).to(obs.device)
            total, count = 0.0, 0
            for start in range(0, n, cfg.vf_minibatch_size):
                idx = perm[start : start + cfg.vf_minibatch_size]
                loss = F.mse_loss(self.policy.value(obs[idx]), returns[idx])
                self.value_optimizer.zero_grad()
                loss.backward()
                self.value_optimizer.step()
                total += loss.item() * len(idx)
                count += len(idx)
            last_epoch_loss = total / max(count, 1)
        return last_epoch_loss

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs: policy (with normaliser), version, the value
        function's Adam state, return scaler and the shuffling RNG."""
        return {
            "config": asdict(self.config),
            "policy": self.policy.state_dict(),
            "policy_version": self.policy.version,
            "value_optimizer": self.value_optimizer.state_dict(),
            "return_scaler": self.return_scaler.state_dict(),
            "generator": self.generator.get_state(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.policy.version = int(state["policy_version"])
        self.value_optimizer.load_state_dict(state["value_optimizer"])
        self.return_scaler.load_state_dict(state["return_scaler"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
