"""The learner registry: which learner and settings a task gets, and building one.

:class:`RLPreset` is a learner's hyperparameters with the collection shape they were tuned
with; :func:`default_preset` picks one for an env id and algorithm, :func:`make_learner`
builds the learner. Every learner (PPO, TRPO, A2C) is a :class:`Learner`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from prefdist.envs.tasks import is_atari_id
from prefdist.rl.a2c import A2C, A2CConfig
from prefdist.rl.buffers import RolloutBatch
from prefdist.rl.policies import GaussianMlpPolicy, Policy
from prefdist.rl.ppo import PPO, PPOConfig
from prefdist.rl.trpo import TRPO, TRPOConfig

LearnerConfig = PPOConfig | TRPOConfig | A2CConfig


@runtime_checkable
class Learner(Protocol):
    """What the runtime asks of a learner (:class:`PPO`, :class:`TRPO`, :class:`A2C`): it owns
    a policy and updates it in place from rollout batches, and its whole state (policy,
    optimiser, return scaler, RNG, counters) round-trips through a state dict."""

    @property
    def policy(self) -> Policy:
        """The policy this learner updates in place."""
        ...

    def update(self, batch: RolloutBatch) -> dict[str, float]:
        """One update on ``batch``; returns diagnostics for logging."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        ...


@dataclass(frozen=True)
class RLPreset:
    """Learner hyperparameters plus the collection shape they were tuned with.

    ``hidden_sizes`` is for MLP policies and ``log_std_init`` for Gaussian ones; the policy
    itself follows from the env's spaces (:func:`prefdist.rl.policies.make_policy`).
    """

    n_envs: int
    n_steps: int  # per env and update; the batch is n_envs * n_steps
    learner: LearnerConfig
    hidden_sizes: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.learner, A2CConfig) and self.learner.n_steps != self.n_steps:
            raise ValueError(
                f"A2C preset collects n_steps={self.n_steps} per env but its config says "
                f"n_steps={self.learner.n_steps}; set both to the same value"
            )


# Tuned on Pendulum-v1 with the true reward over 100k steps (3 seeds each). Pendulum is
# short-horizon and its returns are large (-1500..0): a small γ and return scaling learn much
# faster than the MuJoCo defaults (with γ 0.995 and entropy 0.01 TRPO is still near random
# at 60k steps).
PENDULUM_PPO = RLPreset(
    n_envs=8,
    n_steps=128,
    learner=PPOConfig(
        gamma=0.95, gae_lambda=0.95, learning_rate=1e-3, n_epochs=10, minibatch_size=64,
        ent_coef=0.0, reward_scale="return_std",
    ),
)  # fmt: skip
PENDULUM_TRPO = RLPreset(
    n_envs=4,
    n_steps=256,
    learner=TRPOConfig(
        gamma=0.95, gae_lambda=0.95, max_kl=0.01, ent_coef=0.0, vf_learning_rate=1e-3,
        vf_epochs=5, reward_scale="return_std",
    ),
)  # fmt: skip
# The paper's Atari setting (Appendix A.2): 16 synchronous envs x 5 steps, A2C defaults.
ATARI_A2C = RLPreset(n_envs=16, n_steps=5, learner=A2CConfig())
# Toy discrete tasks (CartPole, Acrobot, ...): 8 envs for a small machine and the paper's
# settings otherwise, but a constant lr of 1e-2: TensorFlow's RMSProp starts its g² average
# at 1, so for a small MLP's small gradients its steps stay ~lr·g for hundreds of updates,
# and at 7e-4 CartPole barely moves in 30k steps. With the true reward on CartPole-v1, seeds
# 0-4 average 160-220 over the last 10k of 30k steps and seeds 0-1 300-480 over the last 10k
# of 100k (random: ~22).
TOY_A2C = RLPreset(n_envs=8, n_steps=5, learner=A2CConfig(learning_rate=1e-2, lr_decay_steps=None))
PRESETS: dict[tuple[str, str], RLPreset] = {
    ("Pendulum-v1", "ppo"): PENDULUM_PPO,
    ("Pendulum-v1", "trpo"): PENDULUM_TRPO,
}
ALGOS = ("ppo", "trpo", "a2c")


def default_preset(env_id: str, algo: str) -> RLPreset:
    """A tuned preset where there is one, else the paper's TRPO / standard PPO settings,
    and for A2C the paper's Atari setting on Atari (``ALE/...``) ids or a toy-task one
    otherwise."""
    if (env_id, algo) in PRESETS:
        return PRESETS[(env_id, algo)]
    if algo == "trpo":
        return RLPreset(n_envs=1, n_steps=1024, learner=TRPOConfig())
    if algo == "ppo":
        return RLPreset(n_envs=1, n_steps=2048, learner=PPOConfig())
    if algo == "a2c":
        return ATARI_A2C if is_atari_id(env_id) else TOY_A2C
    raise ValueError(f"unknown algo {algo!r}; expected one of {ALGOS}")


def make_learner(policy: Policy, config: LearnerConfig, amp: str = "off") -> Learner:
    """The learner ``config`` is for, owning ``policy`` and computing where it is (move it
    first). ``amp``: mixed precision on CUDA for A2C and PPO ("off", "bf16", "fp16"); TRPO
    computes in float32."""
    if isinstance(config, A2CConfig):
        return A2C(policy, config, amp=amp)
    if isinstance(config, PPOConfig | TRPOConfig):
        if not isinstance(policy, GaussianMlpPolicy):
            # Their KL terms are written for Gaussians; A2C takes any policy.
            raise TypeError(
                f"{type(config).__name__} needs a GaussianMlpPolicy (Box actions), got "
                f"{type(policy).__name__}; use A2C for discrete actions"
            )
        return (PPO(policy, config, amp=amp) if isinstance(config, PPOConfig)
                else TRPO(policy, config))
    raise TypeError(f"expected PPOConfig, TRPOConfig or A2CConfig, got {type(config).__name__}")
