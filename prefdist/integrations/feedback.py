"""What :class:`~prefdist.integrations.env.PreferenceEnv` and the SB3 wrapper share: one
experience stream and one r̂ replica for N envs, a segment recorder, the oracle's reward.

Per env and step the wrapper calls :meth:`Feedback.record` with the observation the action
was chosen in (and the render state that came with it), the action as executed and the
step's outcome; completed segments go to the :class:`ExperienceClient` queue. Rewards for a
batch come from :meth:`Feedback.rewards`: r̂ of the local replica, or 0.0 (version 0) until
the first weights arrive. Nothing here waits on the network.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from prefdist.envs import RENDER_STATE_KEY
from prefdist.envs.recorder import SegmentRecorder
from prefdist.envs.tasks import resolve_task
from prefdist.envs.wrappers import OracleReward, OracleRewardFn, render_state
from prefdist.services.client import RewardModelClient, _check_space, _wire_array
from prefdist.services.experience import ExperienceSpec
from prefdist.services.experience_client import ExperienceClient
from prefdist.v1 import labeling_pb2

log = logging.getLogger(__name__)

FRAMES_KEY = "frames"


def executed_action(space: gym.Space, action: Any) -> np.ndarray:
    """The action as the env executes it: Box actions clipped to the space (as prefdist
    records and fits r̂ on them), Discrete ones as an integer."""
    if isinstance(space, gym.spaces.Box):
        act = np.asarray(action, dtype=np.float32).reshape(space.shape)
        return np.clip(act, space.low, space.high)
    return np.asarray(action, dtype=np.int64).reshape(())


def task_oracle(spec: ExperienceSpec) -> OracleRewardFn:
    """The run's oracle reward, computed here from each step (its task's definition, or the
    base reward the spec names if this prefdist does not know the task)."""
    try:
        task = resolve_task(spec.task)
    except ValueError:
        return OracleReward(spec.oracle_reward)
    oracle = task.oracle_reward()
    if spec.oracle_reward and oracle.base != spec.oracle_reward:
        return OracleReward(spec.oracle_reward)
    return oracle


def env_render_state(env: gym.Env, frames: bool = False) -> dict[str, np.ndarray]:
    """:func:`~prefdist.envs.wrappers.render_state` of ``env``; with ``frames`` also its
    frame under ``"frames"`` (an env made with ``render_mode="rgb_array"``; rendering costs
    far more than the step, so only runs that show frames ask for it)."""
    state = render_state(env)
    if frames and FRAMES_KEY not in state:
        frame = env.render() if env.render_mode == "rgb_array" else None
        if frame is not None:
            state[FRAMES_KEY] = np.asarray(frame, dtype=np.uint8)
    return state


class RenderStateInfo(gym.Wrapper):
    """Puts the env's render state into ``info["prefdist.render_state"]`` after ``reset``
    and every ``step``: how the SB3 wrapper gets it from envs in other processes
    (``SubprocVecEnv``). Wrap each env in it, e.g. ``make_vec_env(..., wrapper_class=
    RenderStateInfo, vec_env_cls=SubprocVecEnv)``. ``frames``: add each step's
    ``rgb_array`` frame too, for runs whose clips are drawn from frames (envs whose state
    cannot be replayed)."""

    def __init__(self, env: gym.Env, frames: bool = False) -> None:
        super().__init__(env)
        self.frames = frames

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, {**info, RENDER_STATE_KEY: env_render_state(self.env, self.frames)}

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        state = env_render_state(self.env, self.frames)
        return obs, reward, terminated, truncated, {**info, RENDER_STATE_KEY: state}


class Feedback:
    """The experience stream, the r̂ replica and the recorder of ``num_envs`` envs."""

    def __init__(self, num_envs: int, observation_space: gym.Space, action_space: gym.Space,
                 env_id: str | None, target: str, token: str, tls_ca: str | None = None, *,
                 send_true_reward: bool | None = None, wait: float = 30.0,
                 queue_segments: int = 1024, backoff: tuple[float, float] = (0.5, 10.0),
                 device: str = "cpu", reward_hold: int = 1) -> None:
        self.experience = ExperienceClient(target, token, tls_ca, wait=wait,
                                           queue_segments=queue_segments, backoff=backoff)
        try:
            spec = self.experience.spec
            if env_id is not None and spec.env_id and env_id != spec.env_id:
                raise ValueError(f"the env is {env_id}, but the run at {target} takes "
                                 f"experience of {spec.env_id} (task {spec.task!r})")
            _check_space(observation_space, spec.obs_space, "observation")
            _check_space(action_space, spec.act_space, "action")
            self.send_true_reward = self._true_rewards(send_true_reward)
            self.reward = RewardModelClient(target, token, tls_ca, backoff=backoff,
                                            device=device)
        except BaseException:
            self.experience.close(timeout=0)
            raise
        self.spec = spec
        self.action_space = action_space
        self.oracle = task_oracle(spec) if self.send_true_reward else None
        self.recorder = SegmentRecorder(num_envs, spec.segment_length, hold=False)
        self.episode_ids = [self.experience.new_id("e") for _ in range(num_envs)]
        if reward_hold < 1:
            raise ValueError(f"reward_hold must be >= 1, got {reward_hold}")
        self.reward_hold = reward_hold
        self._replica: Any = None  # the replica scoring steps now
        self._calls = 0  # calls of rewards()
        self.reward.follow()  # in the background: r̂ is 0.0 until the first weights

    def _true_rewards(self, asked: bool | None) -> bool:
        spec = self.experience.spec
        role = self.experience.role()
        is_oracle = role == labeling_pb2.ROLE_ORACLE
        if spec.true_rewards_required and role is not None and not is_oracle:
            raise ValueError(f"the run at {self.experience.target} is labeled by its synthetic "
                             "oracle, which needs true rewards, and only an oracle-role token "
                             f"may send them; this token's role is {labeling_pb2.Role.Name(role)}"
                             " (use the run's oracle token, from RUN_DIR/tokens.json)")
        if asked is None:
            return spec.true_rewards_required or is_oracle
        if asked and role is not None and not is_oracle:
            raise ValueError("send_true_reward=True needs an oracle-role token; this one's "
                             f"role is {labeling_pb2.Role.Name(role)}")
        if not asked and spec.true_rewards_required:
            raise ValueError(f"the run at {self.experience.target} is labeled by its synthetic "
                             "oracle, which needs true rewards: use its oracle token and "
                             "send_true_reward=True (or leave it unset)")
        return asked

    @property
    def needs_render_state(self) -> bool:
        return bool(self.spec.render_state)

    def state_of(self, env: gym.Env, info: Mapping[str, Any] | None = None
                 ) -> dict[str, np.ndarray]:
        """The render state of ``env`` now, with the keys the run needs: the one in the
        step's ``info`` where the env puts it there (prefdist's own envs, e.g. an Atari
        preset's preprocessed frames, and envs wrapped in :class:`RenderStateInfo`), else
        read from the env."""
        if not self.spec.render_state:
            return {}
        given = (info or {}).get(RENDER_STATE_KEY)
        if given:
            return self.pick_state(given)
        frames = any(k.key == FRAMES_KEY for k in self.spec.render_state)
        return self.pick_state(env_render_state(env, frames))

    def pick_state(self, state: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The keys the run needs from ``state``; ValueError naming the missing ones."""
        needed = [k.key for k in self.spec.render_state]
        missing = [k for k in needed if k not in state]
        if missing:
            hint = (" (frames: make the env with render_mode='rgb_array')"
                    if FRAMES_KEY in missing else "")
            raise ValueError(f"the run at {self.experience.target} needs render state "
                             f"{missing} per step, which this env does not give (it has "
                             f"{sorted(state)}){hint}")
        return {k: np.asarray(state[k]) for k in needed}

    def true_reward(self, env: gym.Env | None, obs: Any, env_reward: float,
                    info: Mapping[str, Any]) -> float:
        if self.oracle is None:
            return 0.0
        return float(self.oracle(env, obs, float(env_reward), info))  # type: ignore[arg-type]

    def record(self, index: int, obs: Any, action: np.ndarray, true_reward: float,
               state: Mapping[str, np.ndarray]) -> None:
        """One step of env ``index``; ships the segment it completes."""
        segment = self.recorder.record(index, obs, action, true_reward, state)
        if segment is None:
            return
        self.experience.put(
            self.episode_ids[index], int(segment.info["episode_step"]), segment.obs,
            segment.acts, segment.truth.render_state,
            segment.truth.rewards if self.send_true_reward else None)

    def episode_end(self, index: int) -> None:
        """Env ``index``'s episode ended: its partial tail's steps are counted, not sent."""
        self.experience.count_steps(self.recorder.pending_steps(index))
        self.recorder.episode_end(index)
        self.episode_ids[index] = self.experience.new_id("e")

    def rewards(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, int]:
        """r̂ of a batch and the version that scored it; zeros and 0 before any weights.
        A newer version is taken up only on every ``reward_hold``-th call (the first weights
        at once), so that each stretch of ``reward_hold`` calls is scored by one version."""
        if self.reward._fatal is not None:
            raise self.reward._fatal
        if self._replica is None or self._calls % self.reward_hold == 0:
            self._replica = self.reward.replica
        self._calls += 1
        replica = self._replica
        if replica is None:
            return np.zeros(len(obs), dtype=np.float32), 0
        return replica.predict(_wire_array(obs), _wire_array(actions)), replica.version

    def close(self, timeout: float = 10.0) -> bool:
        """Flush the experience stream (up to ``timeout`` s) and stop following r̂."""
        for i in range(self.recorder.num_envs):  # the steps of segments left unfinished
            self.experience.count_steps(self.recorder.pending_steps(i))
        try:
            return self.experience.close(timeout)
        finally:
            self.reward.close()
