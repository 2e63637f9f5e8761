"""The scripted preferences of the novel MuJoCo behaviours (hopper-backflip,
half-cheetah-one-leg): on hand-built clips (qpos/qvel sequences, contacts as MuJoCo finds
them), each oracle prefers the intended behaviour and not a trivially bad one."""

from __future__ import annotations

from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest

from prefdist.envs.instructions import GUIDES, NOVEL_GUIDES, instructions_for
from prefdist.envs.tasks import TaskSpec, make_env, resolve_task
from prefdist.envs.wrappers import floor_contacts

State = tuple[np.ndarray, np.ndarray]  # qpos, qvel


@pytest.fixture(scope="module")
def hopper() -> Iterator[tuple[TaskSpec, gym.Env]]:
    task = resolve_task("hopper-backflip")
    env = make_env(task, seed=0)
    env.reset()
    yield task, env
    env.close()


@pytest.fixture(scope="module")
def cheetah() -> Iterator[tuple[TaskSpec, gym.Env]]:
    task = resolve_task("half-cheetah-one-leg")
    env = make_env(task, seed=0)
    env.reset()
    yield task, env
    env.close()


def clip_return(task: TaskSpec, env: gym.Env, states: list[State]) -> float:
    """The oracle's return over a clip of these states (each set, then forward-simulated for
    its contacts), as the synthetic oracle sums it to compare two clips."""
    assert len(states) == task.segment_length
    oracle = task.oracle_reward()
    total = 0.0
    for qpos, qvel in states:
        env.unwrapped.set_state(qpos, qvel)  # type: ignore[attr-defined]
        total += oracle(env, None, 0.0, {})
    return total


# -- Hopper: qpos = rootx, rootz, rooty (pitch), thigh, leg, foot -------------------------------

def hopper_state(z: float, pitch: float, pitch_rate: float = 0.0) -> State:
    qpos, qvel = np.zeros(6), np.zeros(6)
    qpos[1], qpos[2], qvel[2] = z, pitch, pitch_rate
    return qpos, qvel


def hopper_flip(task: TaskSpec, direction: float = 1.0, land: str = "upright",
                air_steps: int = 100) -> list[State]:
    """Stand, jump and turn once (backward for ``direction`` 1: pitch falls by 2 pi), then
    ``land`` upright or lie fallen for the rest of the clip."""
    k, dt = task.segment_length, float(task.dt or 0)
    before = 30
    rate = -direction * 2 * np.pi / (air_steps * dt)
    states = [hopper_state(1.25, 0.0) for _ in range(before)]
    for i in range(air_steps):
        s = (i + 0.5) / air_steps
        states.append(hopper_state(1.25 + 1.0 * np.sin(np.pi * s), rate * dt * (i + 0.5), rate))
    after = k - len(states)
    end = -direction * 2 * np.pi
    states += [hopper_state(1.25, end) if land == "upright" else hopper_state(0.05, end + np.pi / 2)
               for _ in range(after)]
    return states


def test_backflip_oracle_prefers_a_backflip_landed_upright(
        hopper: tuple[TaskSpec, gym.Env]) -> None:
    task, env = hopper
    k = task.segment_length
    assert task.env_id == "Hopper-v5" and k == 188 and task.termination_penalty == 0.0
    # Contacts are MuJoCo's own: standing on the foot, vs the body lying on the floor.
    env.unwrapped.set_state(*hopper_state(1.2, 0.0))  # type: ignore[attr-defined]
    assert floor_contacts(env) == {"foot_geom"}
    env.unwrapped.set_state(*hopper_state(0.05, np.pi / 2))  # type: ignore[attr-defined]
    assert {"torso_geom", "thigh_geom"} <= floor_contacts(env)

    flip = clip_return(task, env, hopper_flip(task))
    standing = clip_return(task, env, [hopper_state(1.25, 0.0)] * k)
    fallen = clip_return(task, env, [hopper_state(0.05, np.pi / 2)] * k)
    forward_flip = clip_return(task, env, hopper_flip(task, direction=-1.0))
    crashed = clip_return(task, env, hopper_flip(task, land="fallen"))
    # Rolling backward while lying on the ground turns as much, but is no flip.
    rate = -2 * np.pi / (k * float(task.dt or 0))
    rolling = clip_return(task, env, [hopper_state(0.05, np.pi / 2 + rate * task.dt * i, rate)
                                      for i in range(k)])
    # One turn (10), and upright on the ground and in the first and last moments of the jump.
    assert 10.0 + 0.02 * (k - 100) <= flip <= 10.0 + 0.02 * k
    assert flip > crashed > standing > forward_flip > fallen
    assert standing > rolling == pytest.approx(fallen)


# -- HalfCheetah: qpos = rootx, rootz, rooty (pitch, + is nose down), 6 leg joints ---------------

def cheetah_state(z: float, pitch: float, speed: float) -> State:
    qpos, qvel = np.zeros(9), np.zeros(9)
    qpos[1], qpos[2], qvel[0] = z, pitch, speed
    return qpos, qvel


ON_BACK_LEG = (0.0, -0.3)  # rootz, pitch: nose up, only the back foot on the floor
ON_BOTH_LEGS = (-0.2, 0.0)  # lowered level: both feet on the floor
ON_ITS_BACK = (-0.6, np.pi)  # turned over


def test_one_leg_oracle_prefers_running_on_the_back_leg(
        cheetah: tuple[TaskSpec, gym.Env]) -> None:
    task, env = cheetah
    k = task.segment_length
    assert task.env_id == "HalfCheetah-v5" and k == 30
    env.unwrapped.set_state(*cheetah_state(*ON_BACK_LEG, 0.0))  # type: ignore[attr-defined]
    assert floor_contacts(env) == {"bfoot"}
    env.unwrapped.set_state(*cheetah_state(*ON_BOTH_LEGS, 0.0))  # type: ignore[attr-defined]
    assert floor_contacts(env) == {"bfoot", "ffoot"}

    def run(pose: tuple[float, float], speed: float) -> float:
        return clip_return(task, env, [cheetah_state(*pose, speed)] * k)

    one_leg = run(ON_BACK_LEG, 2.0)
    assert one_leg == pytest.approx(2.0 * k)
    # Faster on both legs (what the plain half-cheetah oracle wants) is worse than standing
    # still on one; so is running on its back; backwards on one leg is worse than still.
    assert one_leg > run(ON_BACK_LEG, 0.5) > run(ON_BACK_LEG, 0.0) > run(ON_BOTH_LEGS, 6.0)
    assert run(ON_BOTH_LEGS, 6.0) == run(ON_BOTH_LEGS, 0.0) == run(ON_ITS_BACK, 6.0) == -k
    assert run(ON_BACK_LEG, 0.0) > run(ON_BACK_LEG, -1.0)
    # A clip half on one leg, half on both, ranks between the two.
    half = clip_return(task, env, [cheetah_state(*ON_BACK_LEG, 2.0)] * (k // 2)
                       + [cheetah_state(*ON_BOTH_LEGS, 2.0)] * (k - k // 2))
    assert one_leg > half > run(ON_BOTH_LEGS, 2.0)


def test_novel_presets_in_a_real_rollout_and_their_guides(
        hopper: tuple[TaskSpec, gym.Env]) -> None:
    # Through make_env's stack the oracle's reward is what the segment recorder receives.
    task = resolve_task("half-cheetah-one-leg")
    env = make_env(task, seed=1)
    env.reset()
    for _ in range(5):
        _, reward, _, _, info = env.step(env.action_space.sample())
        assert reward == 0.0
        expected = (-1.0 if floor_contacts(env) & {"fthigh", "fshin", "ffoot", "torso", "head"}
                    else float(env.unwrapped.data.qvel[0]))  # type: ignore[attr-defined]
        assert info["prefdist.true_reward"] == pytest.approx(expected)
    env.close()
    for name, env_id in (("hopper-backflip", "Hopper-v5"),
                         ("half-cheetah-one-leg", "HalfCheetah-v5")):
        text = instructions_for(env_id, name)
        assert NOVEL_GUIDES[name] in text and text.startswith("You'll be repeatedly presented")
    assert GUIDES["hopper"] in instructions_for("Hopper-v5", "hopper")
    assert GUIDES["hopper"] not in instructions_for("Hopper-v5", "hopper-backflip")
