"""Cuts env workers' steps into fixed-length segments for queries, oracle and metrics.

The recorder sits beside the agent, not in front of it: it is where the true reward (read from
``info[TRUE_REWARD_KEY]`` by the worker) and the render state meet the observations, and it
hands them on only inside :class:`~prefdist.core.types.Segment` objects, whose ``truth``
side a learner never reads.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from prefdist.core.types import Segment, SegmentTruth


class _Episode:
    """Steps of one env's current episode since its last cut (lists; stacked at cut time)."""

    __slots__ = ("acts", "index", "obs", "render", "rewards", "segments", "start", "steps")

    def __init__(self, index: int) -> None:
        self.index = index  # episodes finished by this env before this one
        self.steps = 0  # steps recorded in this episode
        self.start = 0  # episode step of the first pending step
        self.segments = 0  # segments cut from this episode
        self.obs: list[np.ndarray] = []
        self.acts: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.render: list[Mapping[str, np.ndarray]] = []


def _copy_obs(obs: Any) -> np.ndarray:
    # Copy: vectorised envs hand out views of a buffer they overwrite on the next step.
    arr = np.asarray(obs)
    if arr.dtype == np.uint8:  # image frames stay compact
        return arr.copy()
    return arr.astype(np.float32)


def _copy_act(act: Any) -> np.ndarray:
    arr = np.asarray(act)
    if np.issubdtype(arr.dtype, np.integer):  # discrete actions stay indices
        return arr.astype(np.int64)
    return arr.astype(np.float32)


class SegmentRecorder:
    """Non-overlapping segments of exactly ``segment_length`` consecutive steps per episode.

    Per env and step the worker calls :meth:`record` with the observation the action was
    chosen from, that action, the oracle's reward for the step (``info[TRUE_REWARD_KEY]`` of
    the step it produced) and the render state of that observation (``info[RENDER_STATE_KEY]``
    that came *with* the observation, from ``reset`` or the previous ``step``); and
    :meth:`episode_end` when that env resets. Every ``segment_length`` steps of an episode
    become a :class:`Segment`; segments never straddle an episode end, and a partial tail is
    dropped, so every segment is one unbroken stretch of behaviour.

    ``max_segments_per_episode`` caps how many segments one episode yields (the rest of it
    is skipped): with long episodes, it keeps the queried clips spread over more episodes.

    Delivery: :meth:`record` returns the segment a step completed (else None) and, with
    ``hold=True`` (default), also keeps it until :meth:`pop`. Use one or the other: a caller
    that forwards the returned segments should pass ``hold=False`` so nothing accumulates.
    """

    def __init__(
        self,
        num_envs: int,
        segment_length: int,
        *,
        max_segments_per_episode: int | None = None,
        hold: bool = True,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if segment_length < 1:
            raise ValueError(f"segment_length must be >= 1, got {segment_length}")
        if max_segments_per_episode is not None and max_segments_per_episode < 1:
            raise ValueError(
                f"max_segments_per_episode must be >= 1 or None, got {max_segments_per_episode}"
            )
        self.num_envs = num_envs
        self.segment_length = segment_length
        self.max_segments_per_episode = max_segments_per_episode
        self.hold = hold
        self._episodes = [_Episode(0) for _ in range(num_envs)]
        self._held: list[Segment] = []
        self.segments_cut = 0  # total ever cut

    def _episode(self, env_index: int) -> _Episode:
        if not 0 <= env_index < self.num_envs:
            raise ValueError(f"env_index must be in [0, {self.num_envs}), got {env_index}")
        return self._episodes[env_index]

    def record(
        self,
        env_index: int,
        obs: Any,
        act: Any,
        true_reward: float,
        render_state: Mapping[str, Any] | None = None,
    ) -> Segment | None:
        """Adds one step of env ``env_index``; returns the segment it completed, if any."""
        ep = self._episode(env_index)
        ep.steps += 1
        cap = self.max_segments_per_episode
        if cap is not None and ep.segments >= cap:
            return None
        ep.obs.append(_copy_obs(obs))
        ep.acts.append(_copy_act(act))
        ep.rewards.append(float(true_reward))
        ep.render.append({k: np.array(v) for k, v in render_state.items()} if render_state else {})
        if len(ep.obs) < self.segment_length:
            return None
        segment = self._cut(env_index, ep)
        if self.hold:
            self._held.append(segment)
        return segment

    def _cut(self, env_index: int, ep: _Episode) -> Segment:
        keys = ep.render[0].keys()
        for t, state in enumerate(ep.render):
            if state.keys() != keys:
                raise ValueError(
                    f"env {env_index}: render state keys changed within a segment"
                    f" ({sorted(keys)} at its first step, {sorted(state)} at step {t})"
                )
        segment = Segment(
            obs=np.stack(ep.obs),
            acts=np.stack(ep.acts),
            truth=SegmentTruth(
                rewards=np.asarray(ep.rewards, dtype=np.float32),
                render_state={k: np.stack([s[k] for s in ep.render]) for k in keys},
            ),
            info={"env_index": env_index, "episode": ep.index, "episode_step": ep.start},
        )
        ep.obs, ep.acts, ep.rewards, ep.render = [], [], [], []
        ep.start = ep.steps
        ep.segments += 1
        self.segments_cut += 1
        return segment

    def episode_end(self, env_index: int) -> None:
        """Env ``env_index`` was reset: drop its partial segment and start a new episode."""
        ep = self._episode(env_index)
        self._episodes[env_index] = _Episode(ep.index + 1)

    def pop(self) -> list[Segment]:
        """Segments completed since the last ``pop`` (requires ``hold=True``)."""
        if not self.hold:
            raise RuntimeError(
                "this SegmentRecorder was made with hold=False: take segments from record()"
            )
        out, self._held = self._held, []
        return out

    def pending_steps(self, env_index: int) -> int:
        """Steps of env ``env_index`` waiting to complete a segment."""
        return len(self._episode(env_index).obs)


def random_policy_segments(spec: Any, n: int, seed: int,
                           max_segments_per_episode: int | None = None) -> list[Segment]:
    """``n`` segments of the uniformly random policy on ``spec`` (a TaskSpec), from one env
    running consecutive episodes, with render state: what benchmarks fit and render on."""
    from prefdist.envs import RENDER_STATE_KEY, TRUE_REWARD_KEY
    from prefdist.envs.tasks import make_env

    env = make_env(spec, seed=seed)
    env.action_space.seed(seed)
    recorder = SegmentRecorder(1, spec.segment_length, hold=False,
                               max_segments_per_episode=max_segments_per_episode)
    segments: list[Segment] = []
    obs, info = env.reset()
    while len(segments) < n:
        act = env.action_space.sample()
        state = info.get(RENDER_STATE_KEY)
        next_obs, _, terminated, truncated, info = env.step(act)
        seg = recorder.record(0, obs, act, info[TRUE_REWARD_KEY], state)
        if seg is not None:
            segments.append(seg)
        obs = next_obs
        if terminated or truncated:
            recorder.episode_end(0)
            obs, info = env.reset()
    env.close()
    return segments
