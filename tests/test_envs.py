"""The task registry and the paper's env modifications (invariant 1: no reward to the agent)."""

from __future__ import annotations

import logging
import pickle
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from fakes import Spy

from prefdist.envs import RENDER_STATE_KEY, TRUE_REWARD_KEY
from prefdist.envs.tasks import (
    PRESETS,
    TaskSpec,
    describe_presets,
    make_env,
    resolve_task,
)
from prefdist.envs.wrappers import UNHEALTHY_KEY, HideReward, NoTermination, OracleReward

# Atari presets have tests of their own (tests/test_atari_wrappers.py).
NON_ATARI = [n for n in PRESETS if not PRESETS[n].is_atari]
MUJOCO_PRESETS = [n for n in NON_ATARI if n != "pendulum"]
# Scripted novel behaviours: their oracles score other things (tests/test_novel_behaviours.py).
NOVEL = ("hopper-backflip", "half-cheetah-one-leg")
EARLY_TERMINATION = ["hopper", "walker2d", "ant", "inverted-pendulum", "inverted-double-pendulum"]


def spied(name: str, seed: int = 0, **overrides: Any) -> tuple[gym.Env, Spy]:
    env = make_env(resolve_task(name, **overrides), seed=seed)
    return env, Spy.below(env)


@pytest.mark.parametrize("name", NON_ATARI)
def test_every_preset_hides_reward_and_reports_oracle_reward(name: str) -> None:
    env = make_env(PRESETS[name], seed=0)
    assert isinstance(env, HideReward), "HideReward must be the outermost wrapper"
    _, info = env.reset()
    assert set(info) == {RENDER_STATE_KEY}
    true_rewards = []
    for _ in range(5):
        _, reward, terminated, _, info = env.step(env.action_space.sample())
        assert reward == 0.0 and isinstance(reward, float)
        # Nothing else: v5 info carries reward terms (reward_forward, x_velocity, ...).
        assert set(info) == {TRUE_REWARD_KEY, RENDER_STATE_KEY}
        assert isinstance(info[TRUE_REWARD_KEY], float)
        assert np.isfinite(info[TRUE_REWARD_KEY])
        true_rewards.append(info[TRUE_REWARD_KEY])
        assert not terminated
    assert any(r != 0.0 for r in true_rewards)
    env.close()


def test_generic_box_env_id_hides_reward_too() -> None:
    spec = resolve_task("MountainCarContinuous-v0")
    assert spec.oracle == "env" and not spec.no_termination
    # No dt on MountainCar: the clip length falls back to a step count.
    assert spec.dt is None and spec.segment_length == 25
    assert spec.episode_steps == 999
    env, spy = spied("MountainCarContinuous-v0")
    env.reset()
    _, reward, _, _, info = env.step(env.action_space.sample())
    assert reward == 0.0
    assert info[TRUE_REWARD_KEY] == pytest.approx(spy.last_reward)
    assert info[RENDER_STATE_KEY]["state"].shape == (2,)


def _hidden_costs(name: str, info: dict[str, Any]) -> float:
    """What the oracle must leave out of the env's reward: torques (and Ant's contact forces)."""
    cost = float(info.get("reward_ctrl", 0.0))
    if name == "ant":
        cost += float(info["reward_contact"])
    return cost


@pytest.mark.parametrize("name", [n for n in NON_ATARI if n not in NOVEL])
def test_oracle_reward_is_env_reward_without_control_cost_while_healthy(name: str) -> None:
    env, spy = spied(name, seed=1)
    env.reset()
    healthy_steps = 0
    for _ in range(20):
        _, _, _, _, info = env.step(env.action_space.sample())
        raw = spy.last_info
        if raw.get(UNHEALTHY_KEY, False):
            continue
        healthy_steps += 1
        if name in ("pendulum", "inverted-pendulum", "inverted-double-pendulum"):
            # Rewards with no invisible terms stay as they are.
            assert "reward_ctrl" not in raw
            expected = spy.last_reward
        else:
            assert raw["reward_ctrl"] < 0  # the env did charge a control cost ...
            expected = spy.last_reward - _hidden_costs(name, raw)  # ... and the oracle drops it
        assert info[TRUE_REWARD_KEY] == pytest.approx(expected, rel=1e-6, abs=1e-6)
    assert healthy_steps > 0


def test_hopper_falls_is_not_terminated_and_is_penalised() -> None:
    spec = resolve_task("hopper")
    assert spec.termination_penalty > 0
    env, spy = spied("hopper", seed=0)
    env.reset()
    unhealthy_steps = 0
    for t in range(1, spec.episode_steps + 1):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        raw = spy.last_info
        assert not terminated
        assert truncated == (t == spec.episode_steps)
        assert raw[UNHEALTHY_KEY] == (not env.unwrapped.is_healthy)
        if raw[UNHEALTHY_KEY]:
            unhealthy_steps += 1
            assert raw["reward_survive"] == 0.0
            expected = raw["reward_forward"] - spec.termination_penalty
        else:
            expected = raw["reward_forward"] + raw["reward_survive"]
        assert info[TRUE_REWARD_KEY] == pytest.approx(expected)
    assert unhealthy_steps > 100, "a random hopper should fall and stay down"


@pytest.mark.parametrize("name", EARLY_TERMINATION)
def test_early_termination_tasks_run_to_the_time_limit(name: str) -> None:
    spec = PRESETS[name]
    env, spy = spied(name, seed=2)
    env.reset()
    steps, unhealthy = 0, 0
    while True:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        unhealthy += spy.last_info[UNHEALTHY_KEY]
        assert not terminated
        if truncated:
            break
    assert steps == spec.episode_steps == 1000
    if name != "ant":  # random Ant rarely leaves its z range; the others fall quickly
        assert unhealthy > 0


def test_inverted_pendulum_swallows_termination_and_penalises_it() -> None:
    """No terminate_when_unhealthy kwarg in v5: the wrapper swallows `terminated`."""
    env, spy = spied("inverted-pendulum", seed=0)
    env.reset()
    penalty = PRESETS["inverted-pendulum"].termination_penalty
    seen = False
    for _ in range(200):
        _, _, terminated, _, info = env.step(env.action_space.sample())
        assert not terminated
        if spy.last_info[UNHEALTHY_KEY]:
            seen = True
            assert info[TRUE_REWARD_KEY] == pytest.approx(0.0 - penalty)
        else:
            assert info[TRUE_REWARD_KEY] == pytest.approx(1.0)
    assert seen


class _Diverging(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        return np.zeros(1, np.float32), {}

    def step(self, action: Any) -> Any:
        return np.array([np.nan], np.float32), 0.0, True, False, {}


def test_no_termination_truncates_a_diverged_simulation() -> None:
    env = NoTermination(_Diverging())
    env.reset()
    _, _, terminated, truncated, info = env.step(np.zeros(1))
    assert not terminated and truncated and info[UNHEALTHY_KEY]


def test_render_state_is_the_state_that_produced_the_observation() -> None:
    env = make_env(PRESETS["hopper"], seed=0)
    obs, info = env.reset()
    for _ in range(10):
        state = info[RENDER_STATE_KEY]
        assert state["qpos"].dtype == np.float64 and state["qvel"].dtype == np.float64
        # Hopper's observation is qpos[1:] and clipped qvel of the same instant.
        np.testing.assert_allclose(obs[:5], state["qpos"][1:])
        np.testing.assert_allclose(obs[5:], np.clip(state["qvel"], -10, 10))
        before = state["qpos"].copy()
        obs, _, _, _, info = env.step(env.action_space.sample())
        np.testing.assert_array_equal(state["qpos"], before)  # a copy, not a live view
    env = make_env(PRESETS["pendulum"], seed=0)
    obs, info = env.reset()
    theta, _ = info[RENDER_STATE_KEY]["state"]
    np.testing.assert_allclose(obs[:2], [np.cos(theta), np.sin(theta)], rtol=1e-6)


def test_segment_lengths_are_one_and_a_half_seconds() -> None:
    rows = {r["name"]: r for r in describe_presets()}
    assert set(rows) == set(PRESETS)
    for name, row in rows.items():
        k, dt = row["segment_length"], row["dt"]
        print(f"{name:26s} dt={dt:<6} k={k:<4} ({row['clip_seconds']:.3f} s)")
        assert 1 <= k <= row["episode_steps"]
        if PRESETS[name].is_atari:  # the paper's 25 steps: 1.7 s at 15 agent steps a second
            assert k == 25 and row["clip_seconds"] == pytest.approx(25 / 15)
        elif name != "reacher":
            assert abs(k * dt - 1.5) <= dt / 2 + 1e-9
    assert rows["half-cheetah"]["dt"] == pytest.approx(0.05)
    assert rows["half-cheetah"]["segment_length"] == 30
    assert rows["hopper"]["segment_length"] == 188  # 1.5 / 0.008 = 187.5, rounded half up
    assert rows["swimmer"]["segment_length"] == 38  # 37.5
    assert rows["pendulum"]["segment_length"] == 30
    # Reacher's episodes are 50 steps (1.0 s): clips are capped at an episode.
    assert rows["reacher"]["segment_length"] == 50


def test_segment_length_overrides() -> None:
    assert resolve_task("hopper", segment_steps=25).segment_length == 25
    assert resolve_task("hopper", segment_seconds=0.5).segment_length == 63  # 62.5
    with pytest.raises(ValueError, match="segment_steps"):
        resolve_task("reacher", segment_steps=51)


def test_overrides_merge_env_kwargs_and_coerce_numbers() -> None:
    spec = resolve_task("hopper", env_kwargs={"ctrl_cost_weight": 0.0}, gamma=1)
    assert spec.env_kwargs == {"terminate_when_unhealthy": False, "ctrl_cost_weight": 0.0}
    assert spec.gamma == 1.0 and isinstance(spec.gamma, float)
    assert PRESETS["hopper"].env_kwargs == {"terminate_when_unhealthy": False}


def test_unknown_task_lists_presets_and_mentions_gymnasium_ids() -> None:
    with pytest.raises(ValueError) as e:
        resolve_task("hoper")
    msg = str(e.value)
    assert all(name in msg for name in PRESETS)
    assert "Gymnasium env id" in msg


def test_discrete_action_env_is_rejected_naming_the_space() -> None:
    with pytest.raises(ValueError, match=r"action space Discrete\(2\)"):
        resolve_task("CartPole-v1")


@pytest.mark.parametrize(
    ("overrides", "pattern"),
    [
        ({"gamm": 0.9}, r"unknown task override 'gamm'.*gamma"),
        ({"gamma": "high"}, r"gamma='high': expected float, got str"),
        ({"episode_steps": 2.5}, r"episode_steps=2.5: expected int"),
        ({"episode_steps": True}, r"episode_steps=True: expected int, got bool"),
        ({"segment_steps": "10"}, r"segment_steps='10': expected int \| None"),
        ({"env_kwargs": [1]}, r"env_kwargs=\[1\]: expected Mapping"),
        ({"gamma": 1.5}, r"gamma must be in \(0, 1\]"),
        ({"oracle": "nope"}, r"oracle must be one of"),
    ],
)
def test_bad_overrides_name_the_key_and_expected_type(
    overrides: dict[str, Any], pattern: str
) -> None:
    with pytest.raises(ValueError, match=pattern):
        resolve_task("hopper", **overrides)


def test_seeded_envs_are_reproducible() -> None:
    def first_obs(seed: int) -> np.ndarray:
        env = make_env(PRESETS["hopper"], seed=seed)
        obs, _ = env.reset()
        for _ in range(3):
            obs, *_ = env.step(env.action_space.sample())
        return obs

    np.testing.assert_array_equal(first_obs(3), first_obs(3))
    assert not np.array_equal(first_obs(3), first_obs(4))


def test_task_spec_is_frozen_and_picklable() -> None:
    spec = PRESETS["hopper"]
    assert pickle.loads(pickle.dumps(spec)) == spec
    assert pickle.loads(pickle.dumps(spec.oracle_reward())) == spec.oracle_reward()
    with pytest.raises(AttributeError):
        spec.gamma = 0.5  # type: ignore[misc]
    assert spec.learner == "trpo" and spec.gamma == 0.995 and spec.lam == 0.97
    assert PRESETS["swimmer"].entropy_coef == 0.001


def test_oracle_without_needed_info_key_says_which() -> None:
    oracle = OracleReward("forward")
    with pytest.raises(KeyError, match="reward_forward"):
        oracle(None, None, 0.0, {"reward_ctrl": -1.0})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown oracle reward"):
        OracleReward("speed")


def test_task_spec_rejects_missing_clip_length() -> None:
    with pytest.raises(ValueError, match="segment_seconds or segment_steps"):
        TaskSpec(name="x", env_id="Pendulum-v1", segment_seconds=None)


def test_mujoco_warnings_are_logged_and_gymnasiums_known_deprecation_is_quiet(
        caplog: pytest.LogCaptureFixture) -> None:
    """Gymnasium's MuJoCo models still use a compiler attribute MuJoCo deprecates, and
    MuJoCo printed its warning at every start; a user reads "WARNING:" as a failure."""
    import subprocess
    import sys

    from prefdist.envs import tasks

    with caplog.at_level(logging.DEBUG, logger="mujoco"):
        make_env(resolve_task("half-cheetah")).close()  # loads a model with settotalmass
        tasks._route_mujoco_warning("Nan, Inf or huge value in QACC at DOF 0.")
    levels = [(r.levelno, r.getMessage()[:26]) for r in caplog.records if r.name == "mujoco"]
    assert (logging.DEBUG, "compiler attribute 'settot") in levels
    assert (logging.WARNING, "Nan, Inf or huge value in ") in levels
    presets = subprocess.run([sys.executable, "-m", "prefdist.cli", "presets"],
                             capture_output=True, text=True, timeout=120)
    assert presets.returncode == 0 and "half-cheetah" in presets.stdout
    assert "WARNING" not in presets.stderr and "settotalmass" not in presets.stderr
