"""A Gymnasium wrapper that makes any RL code a learner of a prefdist run.

::

    env = PreferenceEnv(gym.make("Pendulum-v1"), target="127.0.0.1:50051", token=TOKEN)

Each step is recorded (the observation the action was chosen in, the action as executed,
the render state, and with an oracle token the task's true reward, computed here), cut into
segments of the run's ``segment_length`` and shipped in the background; the run draws its
queries from them. The reward the agent gets is r̂ of a local replica of the run's reward
model, which follows the weight stream: 0.0 (``info["reward_model_version"] == 0``) until
the first weights arrive. ``step()`` never waits on the network: if the service goes down
the env keeps stepping on the last weights, warns once and reconnects.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from prefdist.integrations.feedback import Feedback, executed_action
from prefdist.services.client import ENV_REWARD_KEY, VERSION_KEY
from prefdist.services.experience_client import ExperienceStats


class PreferenceEnv(gym.Wrapper):
    """``env`` as a learner of the prefdist run at ``target`` (``host:port``), with ``token``
    (an agent's, or the oracle's when the run is labeled by its synthetic oracle).

    ``send_true_reward``: None (default) sends the task's oracle reward when the run needs
    it or the token is an oracle's; True/False force it (True needs an oracle token).
    ``wait`` bounds the wait for the run's spec at construction (the only wait there is).
    The env's own reward goes to ``info["env_reward"]``, the version of the weights that
    scored the step to ``info["reward_model_version"]``. :meth:`close` flushes the queued
    segments for up to ``close_timeout`` seconds.

    ``reward_hold``: newer weights are taken up only every ``reward_hold`` steps (the first
    ones at once). Set it to an on-policy learner's rollout length so that each rollout is
    scored by one version of r̂, as prefdist's own learners score theirs (the weights change
    every second or so while the run fits); 1 takes each version up at once."""

    def __init__(self, env: gym.Env, target: str, token: str, tls_ca: str | None = None, *,
                 send_true_reward: bool | None = None, wait: float = 30.0,
                 queue_segments: int = 1024, backoff: tuple[float, float] = (0.5, 10.0),
                 close_timeout: float = 10.0, device: str = "cpu",
                 reward_hold: int = 1) -> None:
        super().__init__(env)
        env_id = env.spec.id if env.spec is not None else None
        self.feedback = Feedback(1, env.observation_space, env.action_space, env_id, target,
                                 token, tls_ca, send_true_reward=send_true_reward, wait=wait,
                                 queue_segments=queue_segments, backoff=backoff, device=device,
                                 reward_hold=reward_hold)
        self.close_timeout = close_timeout
        self._obs: Any = None
        self._state: dict[str, np.ndarray] = {}
        self._closed = False

    @property
    def stats(self) -> ExperienceStats:
        """The experience stream's counts (chunks sent, acknowledged, dropped, ...)."""
        return self.feedback.experience.stats()

    @property
    def reward_model_version(self) -> int:
        """The version of the local r̂ replica; 0 before the first weights."""
        return self.feedback.reward.version

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if self._obs is not None:  # an episode cut short by the caller
            self.feedback.episode_end(0)
        self._obs = obs
        self._state = self.feedback.state_of(self.env, info)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step(): r̂ needs the observation the "
                               "first action is taken in")
        obs_t, state_t = self._obs, self._state
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        act = executed_action(self.env.action_space, action)
        fb = self.feedback
        fb.record(0, obs_t, act, fb.true_reward(self.env, obs, float(env_reward), info), state_t)
        rewards, version = fb.rewards(np.asarray(obs_t)[None], act[None])
        if terminated or truncated:
            fb.episode_end(0)
            self._obs, self._state = None, {}
        else:
            self._obs, self._state = obs, fb.state_of(self.env, info)
        info = {**info, ENV_REWARD_KEY: float(env_reward), VERSION_KEY: version}
        return obs, float(rewards[0]), terminated, truncated, info

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.feedback.close(self.close_timeout)
        super().close()

    def __enter__(self) -> PreferenceEnv:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
