"""Synchronous advantage actor-critic (A2C; Mnih et al., 2016), the paper's Atari learner.

Read top to bottom: :class:`A2CConfig` holds every hyperparameter; :meth:`A2C.update` turns
one :class:`~prefdist.rl.buffers.RolloutBatch` of ``n_steps x n_envs`` steps into exactly
one RMSProp step on

    loss = -mean(A log π(a|s)) + vf_coef · mean((V(s) - R)²) - ent_coef · mean(H[π(·|s)])

over all samples, where R is the n-step return bootstrapped from the value of the
observation after the batch, and A = R - V(s) with V as it was when the batch was collected.

Defaults are the paper's (Appendix A.2, following OpenAI baselines' A2C): 16 envs x 5 steps,
γ 0.99, entropy 0.01, value coefficient 0.5, RMSProp with lr 7e-4, α 0.99, ε 1e-5, the lr
decaying linearly to 0 at 80M env steps, gradients clipped to norm 0.5. An env step is one
agent step of the frame-skipped env (4 frames on Atari): the paper's "80 million timesteps"
is OpenAI baselines' A2C default ``total_timesteps=int(80e6)``, counted the same way (320M
frames); where the paper means frames (its label schedule) it says frames.

Episode ends: the paper's Atari envs never tell the agent that an episode (or a life) ended,
so every batch bootstraps from ``last_values``; where an episode does end (toy tasks) the
return is cut there, and a time-limit truncation bootstraps from the final observation's
value (:func:`~prefdist.rl.buffers.compute_gae` does all three).

RMSProp is TensorFlow's, as in the paper's code (:class:`TFRMSprop`), not torch's: with
torch's, the first update alone takes a fresh CNN policy's entropy from log 6 ≈ 1.79 to
0.8-1.1 (``tf_rmsprop=False`` selects it, for comparison).

The update computes where the policy is (``policy.to(device)`` first); ``amp`` ("bf16",
"fp16") runs its forward pass in mixed precision there when that is CUDA.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from prefdist.core.devices import MixedPrecision, to_device
from prefdist.rl.buffers import (
    RolloutBatch,
    check_return_settings,
    compute_gae,
    explained_variance,
    flatten_steps,
)
from prefdist.rl.normalization import ReturnScaler, RewardScale
from prefdist.rl.policies import Policy


class TFRMSprop(torch.optim.Optimizer):
    """RMSProp as TensorFlow 1 computes it (``tf.train.RMSPropOptimizer``, which OpenAI
    baselines' A2C, and so the paper, used), without momentum:

        ms ← α ms + (1 - α) g²,    θ ← θ - lr · g / sqrt(ms + ε),    ms starting at 1.

    ``torch.optim.RMSprop`` differs twice. Its ms starts at 0, so its first step moves every
    weight by about lr / sqrt(1 - α) = 10 lr in the sign of its gradient whatever the
    gradient's size; on the 1.7M weights of the Atari CNN that one step takes a fresh
    policy's entropy from log 6 = 1.79 to 0.8-1.1. And it adds ε outside the square root, so a
    weight with a tiny gradient can take steps of up to ~lr; here ε under the root bounds
    the step by lr · g / sqrt(ε).
    """

    def __init__(
        self,
        params: Iterable[torch.nn.Parameter],
        lr: float,
        alpha: float = 0.99,
        eps: float = 1e-5,
    ):
        super().__init__(params, {"lr": lr, "alpha": alpha, "eps": eps})

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            lr, alpha, eps = group["lr"], group["alpha"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["square_avg"] = torch.ones_like(p)
                square_avg = state["square_avg"]
                square_avg.mul_(alpha).addcmul_(p.grad, p.grad, value=1.0 - alpha)
                p.addcdiv_(p.grad, (square_avg + eps).sqrt_(), value=-lr)
        return loss


@dataclass(frozen=True)
class A2CConfig:
    """A2C hyperparameters; defaults are the paper's Atari settings."""

    # Steps per env and update (the paper's n = 5). The collector's n_steps: RLPreset
    # insists the two agree, and this learner does not depend on it otherwise.
    n_steps: int = 5
    gamma: float = 0.99
    # 1.0 is A2C proper: plain n-step returns. Below 1 gives GAE(λ) advantages instead.
    gae_lambda: float = 1.0
    learning_rate: float = 7e-4
    rmsprop_alpha: float = 0.99
    rmsprop_eps: float = 1e-5
    # TensorFlow's RMSProp (see TFRMSprop), as the paper; False: torch.optim.RMSprop, whose
    # larger early steps suit small MLPs on toy tasks.
    tf_rmsprop: bool = True
    # Env steps (all envs together, as seen by the learner) at which the lr reaches 0,
    # linearly from learning_rate at step 0; None keeps the lr constant.
    lr_decay_steps: int | None = 80_000_000
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    # Off as in the paper's A2C; with 80-sample batches normalising adds noise.
    normalize_advantage: bool = False
    # "return_std": divide rewards by a running std of the discounted return first.
    reward_scale: RewardScale = "none"
    seed: int = 0  # no randomness of its own; kept so every learner config takes a seed

    def __post_init__(self) -> None:
        check_return_settings(self.reward_scale, self.gamma, self.gae_lambda)
        if self.n_steps < 1:
            raise ValueError(f"n_steps must be positive, got {self.n_steps}")
        if self.learning_rate < 0.0 or self.max_grad_norm <= 0.0:
            raise ValueError("need learning_rate >= 0 and max_grad_norm > 0")
        if self.lr_decay_steps is not None and self.lr_decay_steps < 1:
            raise ValueError(f"lr_decay_steps must be positive or None, got {self.lr_decay_steps}")
        if not 0.0 <= self.rmsprop_alpha < 1.0 or self.rmsprop_eps <= 0.0:
            raise ValueError("need 0 <= rmsprop_alpha < 1 and rmsprop_eps > 0")


class A2C:
    """Learner that owns ``policy`` and updates it in place from rollout batches.

    Works with any policy of :mod:`prefdist.rl.policies` (``evaluate`` gives log-prob,
    entropy and value); the paper pairs it with :class:`~prefdist.rl.policies.CategoricalCnnPolicy`.
    """

    def __init__(self, policy: Policy, config: A2CConfig | None = None, amp: str = "off"):
        self.policy = policy
        self.config = config or A2CConfig()
        cfg = self.config
        self.precision = MixedPrecision(amp, policy.device)  # off on the CPU
        rmsprop = TFRMSprop if cfg.tf_rmsprop else torch.optim.RMSprop
        self.optimizer: torch.optim.Optimizer = rmsprop(
            policy.parameters(), lr=cfg.learning_rate, alpha=cfg.rmsprop_alpha, eps=cfg.rmsprop_eps
        )
        self.return_scaler = ReturnScaler(cfg.gamma)
        self.num_updates = 0
        # The lr schedule's clock: env steps in the batches this learner has consumed.
        self.env_steps = 0

    def learning_rate_at(self, env_steps: int) -> float:
        """The linearly decaying lr: ``learning_rate`` at 0 env steps, 0 from
        ``lr_decay_steps`` on."""
        cfg = self.config
        if cfg.lr_decay_steps is None:
            return cfg.learning_rate
        return cfg.learning_rate * max(0.0, 1.0 - env_steps / cfg.lr_decay_steps)

    def compute_targets(self, batch: RolloutBatch) -> tuple[np.ndarray, np.ndarray]:
        """Advantages and value targets ``(T, N)`` for ``batch``: n-step returns
        bootstrapped from ``batch.last_values``, cut at episode ends (by default; GAE for
        ``gae_lambda < 1``). With ``reward_scale="return_std"`` this also advances the
        running return statistics, so call it once per batch (``update`` does)."""
        cfg = self.config
        rewards = batch.rewards
        if cfg.reward_scale == "return_std":
            rewards = self.return_scaler.scale(batch.rewards, batch.dones)
        return compute_gae(
            rewards, batch.values, batch.dones, batch.truncation_values, batch.last_values,
            cfg.gamma, cfg.gae_lambda,
        )  # fmt: skip

    def update(self, batch: RolloutBatch) -> dict[str, float]:
        """One A2C step on the whole batch; returns diagnostics for logging."""
        cfg = self.config
        policy = self.policy

        # 1. Learning rate for this step, from the env steps consumed before it.
        lr = self.learning_rate_at(self.env_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr

        # 2. Targets. The advantages use the values recorded at collection time: the
        #    policy has not changed since (A2C is on-policy and synchronous), so they are
        #    the current critic's, and need no gradient.
        advantages, returns = self.compute_targets(batch)
        device = policy.device
        obs = to_device(flatten_steps(batch.obs), device)  # uint8 frames stay uint8 here
        actions = to_device(flatten_steps(batch.actions), device)
        adv = to_device(flatten_steps(advantages), device)
        ret = to_device(flatten_steps(returns), device)
        if cfg.normalize_advantage and len(adv) > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)

        # 3. One forward pass and one step over all n_steps x n_envs samples (the forward
        #    in mixed precision where that is on; the losses in float32 always).
        with self.precision.autocast():
            log_probs, entropy, values = policy.evaluate(obs, actions)
        log_probs, entropy, values = log_probs.float(), entropy.float(), values.float()
        policy_loss = -(adv * log_probs).mean()
        value_loss = F.mse_loss(values, ret)
        entropy_mean = entropy.mean()
        loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy_mean
        self.optimizer.zero_grad()
        self.precision.backward(loss)
        self.precision.unscale(self.optimizer)
        # The norm before clipping: how hard the clip bites is the diagnostic.
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
        self.precision.step(self.optimizer)

        # 4. Bookkeeping. The normaliser (MLP policies) moves only after the step, so the
        #    step used exactly the normalisation the batch was collected with.
        policy.update_obs_stats(flatten_steps(batch.obs))
        policy.version += 1
        self.num_updates += 1
        self.env_steps += batch.n_steps * batch.n_envs

        stats = {
            "policy_loss": policy_loss.item(),
            "value_loss": value_loss.item(),
            "entropy": entropy_mean.item(),
            "learning_rate": lr,
            "explained_variance": explained_variance(batch.values, returns),
            "grad_norm": float(grad_norm),
            "advantage_mean": float(advantages.mean()),
        }
        if cfg.reward_scale == "return_std":
            stats["return_std"] = float(np.sqrt(self.return_scaler.return_rms.var.item()))
        return stats

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs: policy (with any normaliser), version, RMSProp
        state, return scaler, update count and the lr schedule's env-step clock."""
        return {
            "config": asdict(self.config),
            "policy": self.policy.state_dict(),
            "policy_version": self.policy.version,
            "optimizer": self.optimizer.state_dict(),
            "return_scaler": self.return_scaler.state_dict(),
            "num_updates": self.num_updates,
            "env_steps": self.env_steps,
            "grad_scaler": self.precision.state_dict(),  # {} unless fp16 on CUDA
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.policy.version = int(state["policy_version"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.return_scaler.load_state_dict(state["return_scaler"])
        self.num_updates = int(state["num_updates"])
        self.env_steps = int(state["env_steps"])
        self.precision.load_state_dict(state.get("grad_scaler"))
