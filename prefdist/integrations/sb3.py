"""Stable-Baselines3: :class:`PreferenceVecEnv`, a VecEnv wrapper that makes SB3's learners
learners of a prefdist run (``pip install 'prefdist[sb3]'``).

::

    venv = PreferenceVecEnv(make_vec_env("Pendulum-v1", n_envs=4), target=..., token=...)
    PPO("MlpPolicy", venv).learn(100_000)

Like :class:`~prefdist.integrations.env.PreferenceEnv`, per sub-env: steps are recorded and
shipped as segments in the background, and the rewards are r̂ of a local replica following
the run's weight stream (one batched evaluation for all sub-envs per step; 0.0 before the
first weights). SB3's auto-reset is handled: a done sub-env's segment ends with the step
that ended it (whose observation SB3 keeps in ``info["terminal_observation"]``) and the
next one starts at the reset's observation.

Render state: with a ``DummyVecEnv`` (``make_vec_env``'s default) it is read from the
sub-envs directly. Sub-envs in other processes (``SubprocVecEnv``) must send it in their
infos: wrap each in :class:`~prefdist.integrations.feedback.RenderStateInfo`
(``make_vec_env(..., wrapper_class=RenderStateInfo, vec_env_cls=SubprocVecEnv)``); without
it a run that needs render state (every MuJoCo and classic-control task) is refused at
construction.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from prefdist.envs import RENDER_STATE_KEY
from prefdist.integrations.feedback import Feedback, RenderStateInfo, executed_action
from prefdist.services.client import ENV_REWARD_KEY, VERSION_KEY
from prefdist.services.experience_client import ExperienceStats


class PreferenceVecEnv(VecEnvWrapper):
    """``venv`` as a learner of the prefdist run at ``target``; the arguments are
    :class:`~prefdist.integrations.env.PreferenceEnv`'s. Each info gets the env's own
    reward (``"env_reward"``) and the version of the weights that scored the step
    (``"reward_model_version"``). Put ``VecMonitor`` *inside* it (or ``Monitor`` in each
    sub-env, as ``make_vec_env`` does) to log the env's returns rather than r̂'s.
    ``reward_hold`` counts vec steps: PPO's and A2C's ``n_steps`` scores each rollout with
    one version of r̂."""

    def __init__(self, venv: VecEnv, target: str, token: str, tls_ca: str | None = None, *,
                 send_true_reward: bool | None = None, wait: float = 30.0,
                 queue_segments: int = 1024, backoff: tuple[float, float] = (0.5, 10.0),
                 close_timeout: float = 10.0, device: str = "cpu",
                 reward_hold: int = 1) -> None:
        super().__init__(venv)
        spec = venv.get_attr("spec", [0])[0]
        self.feedback = Feedback(venv.num_envs, venv.observation_space, venv.action_space,
                                 spec.id if spec is not None else None, target, token, tls_ca,
                                 send_true_reward=send_true_reward, wait=wait,
                                 queue_segments=queue_segments, backoff=backoff, device=device,
                                 reward_hold=reward_hold)
        self.close_timeout = close_timeout
        base = venv.unwrapped
        self._envs = getattr(base, "envs", None)  # DummyVecEnv's sub-envs, in this process
        if (self.feedback.needs_render_state and self._envs is None
                and not all(venv.env_is_wrapped(RenderStateInfo))):
            self.feedback.close(0)
            raise ValueError(
                f"{type(base).__name__} runs its envs in other processes, so their render "
                "state (which the run's clips are drawn from) must come in their infos: wrap "
                "each env in prefdist.integrations.RenderStateInfo (make_vec_env(..., "
                "wrapper_class=RenderStateInfo)), or use a DummyVecEnv")
        self._obs: np.ndarray | None = None
        self._states: list[dict[str, np.ndarray]] = [{} for _ in range(venv.num_envs)]
        self._actions: np.ndarray | None = None
        self._closed = False

    @property
    def stats(self) -> ExperienceStats:
        """The experience stream's counts (chunks sent, acknowledged, dropped, ...)."""
        return self.feedback.experience.stats()

    @property
    def reward_model_version(self) -> int:
        return self.feedback.reward.version

    def _state(self, index: int, info: Mapping[str, Any]) -> dict[str, np.ndarray]:
        if not self.feedback.needs_render_state:
            return {}
        if self._envs is not None:
            return self.feedback.state_of(self._envs[index], info)
        return self.feedback.pick_state(info.get(RENDER_STATE_KEY, {}))

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        if self._obs is not None:  # episodes cut short
            for i in range(self.num_envs):
                self.feedback.episode_end(i)
        reset_infos = self.venv.unwrapped.reset_infos
        self._obs = np.array(obs)
        self._states = [self._state(i, reset_infos[i]) for i in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._obs is None or self._actions is None:
            raise RuntimeError("call reset() before stepping")
        obs, env_rewards, dones, infos = self.venv.step_wait()
        fb = self.feedback
        space = self.action_space
        acts = np.stack([executed_action(space, a) for a in self._actions])
        reset_infos = self.venv.unwrapped.reset_infos
        states = []
        for i in range(self.num_envs):
            done = bool(dones[i])
            next_obs = infos[i].get("terminal_observation", obs[i]) if done else obs[i]
            env = self._envs[i] if self._envs is not None else None
            fb.record(i, self._obs[i], acts[i],
                      fb.true_reward(env, next_obs, float(env_rewards[i]), infos[i]),
                      self._states[i])
            if done:
                fb.episode_end(i)
            states.append(self._state(i, reset_infos[i] if done else infos[i]))
        rewards, version = fb.rewards(self._obs, acts)
        for i, info in enumerate(infos):
            info[ENV_REWARD_KEY] = float(env_rewards[i])
            info[VERSION_KEY] = version
        self._obs = np.array(obs)
        self._states = states
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.feedback.close(self.close_timeout)
        self.venv.close()
