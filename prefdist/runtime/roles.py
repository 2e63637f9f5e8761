"""The env worker and learner roles (the reward-model role is in
:mod:`prefdist.runtime.reward_role`).

Each role is a plain class with one job. Placement (one process here; Ray actors in cluster
mode) is decided where the roles are wired together, never inside them. What crosses between
roles is numpy data and weight snapshots carrying a version, so the same objects can be
shipped by Ray unchanged; receivers ignore snapshots older than what they hold.

Each role computes on the device it is given (a device setting, resolved in its own
process: :func:`prefdist.core.devices.resolve_device`); what it hands out is device-free
(numpy, or CPU tensors in a state dict), so a snapshot from a learner on a GPU loads into a
worker on a CPU and the reverse.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from prefdist.core.devices import resolve_device, to_cpu
from prefdist.core.memory import reuse_freed_memory
from prefdist.core.types import Segment
from prefdist.envs.recorder import SegmentRecorder
from prefdist.envs.tasks import TaskSpec, make_env
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.rl.buffers import RolloutBatch
from prefdist.rl.policies import make_policy
from prefdist.rl.registry import Learner, RLPreset, make_learner
from prefdist.rl.rollout import (
    EpisodeStats,
    ModelReward,
    RewardSource,
    RolloutCollector,
    TrueReward,
)
from prefdist.runtime.placement import current_node


@dataclass
class Rollout:
    """What one worker rollout yields: the learner's batch (r̂ only) and, kept apart, what
    the query side and metrics need."""

    batch: RolloutBatch
    segments: list[Segment]
    episodes: list[EpisodeStats]
    true_rewards: np.ndarray  # (T, N): metrics only, never given to the learner
    policy_version: int
    reward_version: int
    # The worker's identity() when it rolled out: a new pid tells the driver that the
    # worker's process was restarted (Ray restarts one killed between calls silently).
    worker: dict[str, Any] = field(default_factory=dict)
    # Time in the worker: loading weights and rolling out, and of that r̂ inference. The
    # driver's wait for a round minus the slowest worker's time is transport.
    seconds: float = 0.0
    reward_seconds: float = 0.0


class EnvWorker:
    """Vectorised envs, a policy replica and (unless on the true reward) an r̂ replica, both
    computing on ``device`` (the run's ``worker_device``; the CPU by default)."""

    def __init__(self, task: TaskSpec, rl: RLPreset, reward_spec: RewardNetSpec | None,
                 seed: int, worker_index: int = 0, device: str = "cpu") -> None:
        import os

        import torch

        torch.set_num_threads(1)
        reuse_freed_memory()
        self.device = resolve_device(device, "worker_device")
        self.worker_index = worker_index
        self.node = current_node()
        self.host = os.uname().nodename
        self.pid = os.getpid()
        base = seed + 1000 * worker_index
        # The true-reward baseline's envs end episodes where the standard wrappers do (Atari).
        self.envs = [make_env(task, seed=base + i, baseline=reward_spec is None)
                     for i in range(rl.n_envs)]
        space_env = self.envs[0]
        self.policy = make_policy(space_env.observation_space, space_env.action_space,
                                  rl.hidden_sizes, rl.log_std_init, seed=seed).to(self.device)
        self.reward = (RewardModel(reward_spec, seed=seed, device=self.device)
                       if reward_spec is not None else None)
        self._reward_seconds = 0.0  # r̂ inference time of the current rollout
        source: RewardSource = (
            TrueReward() if self.reward is None else ModelReward(self._timed_predict)
        )
        self.recorder = SegmentRecorder(rl.n_envs, task.segment_length, hold=False)
        self._segments: list[Segment] = []
        self._true: list[tuple[int, float]] = []
        self.collector = RolloutCollector(self.envs, self.policy, rl.n_steps, source,
                                          on_step=self._on_step,
                                          on_episode_end=self.recorder.episode_end, seed=base)

    def _timed_predict(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        assert self.reward is not None
        started = time.perf_counter()
        try:
            return self.reward.predict(obs, actions)
        finally:
            self._reward_seconds += time.perf_counter() - started

    def _on_step(self, env_index: int, obs: np.ndarray, act: np.ndarray, true_reward: float,
                 render_state: Any) -> None:
        self._true.append((env_index, true_reward))
        seg = self.recorder.record(env_index, obs, act, true_reward, render_state)
        if seg is not None:
            self._segments.append(seg)

    def set_policy_weights(self, weights: Mapping[str, Any]) -> bool:
        return self.policy.set_weights(weights)

    def set_reward_weights(self, weights: Mapping[str, Any]) -> bool:
        return self.reward is not None and self.reward.set_weights(weights)

    def identity(self) -> dict[str, Any]:
        """Where this worker runs (for placement checks and logs)."""
        return {"worker": self.worker_index, "node": self.node, "host": self.host,
                "pid": self.pid, "device": str(self.device)}

    def sync_and_rollout(self, policy_weights: Mapping[str, Any],
                         reward_weights: Mapping[str, Any] | None) -> Rollout:
        """Load the newest weights (stale ones are ignored), then roll out: one round trip
        per update when the worker is remote."""
        started = time.perf_counter()
        self.set_policy_weights(policy_weights)
        if reward_weights is not None:
            self.set_reward_weights(reward_weights)
        rollout = self.rollout()
        rollout.seconds = time.perf_counter() - started
        return rollout

    def rollout(self) -> Rollout:
        started = time.perf_counter()
        self._reward_seconds = 0.0
        batch, episodes = self.collector.collect()
        true = np.array([r for _, r in self._true], dtype=np.float32).reshape(
            batch.n_steps, batch.n_envs)
        segments, self._segments, self._true = self._segments, [], []
        return Rollout(batch, segments, episodes, true, self.policy.version,
                       self.reward.version if self.reward is not None else -1,
                       worker=self.identity(), seconds=time.perf_counter() - started,
                       reward_seconds=self._reward_seconds)

    @property
    def total_steps(self) -> int:
        return self.collector.total_steps

    def close(self) -> None:
        for env in self.envs:
            env.close()


class RoleIdentity:
    device: Any = "cpu"

    def identity(self) -> dict[str, Any]:
        """Where this role runs: node (Ray node id, or the host name in one process), pid,
        and the device it computes on."""
        return {"node": current_node(), "pid": os.getpid(), "device": str(self.device)}


class LearnerRole(RoleIdentity):
    """Owns the policy and its optimiser, on ``device`` (the run's ``learner_device``, with
    mixed precision ``amp`` where that is CUDA); every update bumps the weights' version."""

    def __init__(self, observation_space: Any, action_space: Any, rl: RLPreset,
                 seed: int, device: str = "cpu", amp: str = "off") -> None:
        from dataclasses import replace

        reuse_freed_memory()
        self.device = resolve_device(device, "learner_device")
        # Built on the CPU from the seed, then moved: the same initial weights everywhere.
        self.policy = make_policy(observation_space, action_space, rl.hidden_sizes,
                                  rl.log_std_init, seed=seed).to(self.device)
        self.learner: Learner = make_learner(self.policy, replace(rl.learner, seed=seed),
                                             amp=amp)

    def update(self, batch: RolloutBatch) -> dict[str, float]:
        return self.learner.update(batch)

    def weights(self) -> dict[str, Any]:
        """The policy's weights as numpy, with their version (device-free)."""
        return self.policy.get_weights()

    def state_dict(self) -> dict[str, Any]:
        """For a checkpoint: policy (with its observation normaliser and version), optimiser,
        return scaler, minibatch RNG and update count, as CPU tensors whatever the device. A
        copy, so later updates leave it be."""
        return copy.deepcopy(to_cpu(self.learner.state_dict()))

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`, from a checkpoint written on any device: the policy
        and the optimiser's state move to this role's device."""
        self.learner.load_state_dict(dict(state))
