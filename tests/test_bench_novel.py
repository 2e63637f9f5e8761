"""tools/bench/novel.py's parts that need no training: the behaviour measures on hand-built
trajectories (states and floor contacts written out, as a person would read them off a
clip) and the frame strip."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench" / "novel.py"


@pytest.fixture(scope="module")
def novel() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_novel", TOOL)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_novel"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


STAND = frozenset({"foot_geom"})
DOWN = frozenset({"torso_geom", "foot_geom"})


def hopper(novel: ModuleType, pitch: list[float], height: list[float],
           contacts: list[frozenset[str]]) -> object:
    """A Hopper trajectory with these pitch/height rows (T + 1) and contacts (T)."""
    qpos = np.zeros((len(pitch), 6))
    qpos[:, 1], qpos[:, 2] = height, pitch
    return novel.Trajectory(qpos, np.zeros_like(qpos), contacts, np.ones(len(contacts)))


def flight(turns: float, steps: int = 20) -> list[float]:
    """Pitch over a flight turning ``turns`` backward (positive) from upright."""
    return list(-2 * math.pi * turns * np.arange(1, steps + 1) / steps)


def test_backflip_measure_counts_landed_flips_only(novel: ModuleType) -> None:
    # stand, one backward flip in the air, stand, a second one, stand
    one = flight(1.0)
    pitch = [0.0] * 5 + one + [one[-1]] * 5 + [one[-1] + p for p in one] + [-4 * math.pi] * 5
    height = [1.25] * 5 + [1.8] * 20 + [1.25] * 5 + [1.8] * 20 + [1.25] * 5
    contacts = [STAND] * 4 + [frozenset()] * 20 + [STAND] * 5 + [frozenset()] * 20 + [STAND] * 5
    m = novel.backflip_measure(hopper(novel, pitch, height, contacts))
    assert m["flips_landed"] == 2 and m["backward_turns"] == pytest.approx(2.0)
    assert m["fallen"] == 0 and m["upright"] == pytest.approx(20 / 54)  # 14 standing, 6 in the air
    assert m["oracle_return"] == 54

    # the same turn ending on the back (torso down) lands no flip, though it turned once
    pitch = [0.0] * 5 + one + [one[-1]] * 5
    crashed = hopper(novel, pitch, [1.25] * 5 + [1.8] * 20 + [0.2] * 5,
                     [STAND] * 4 + [frozenset()] * 20 + [DOWN] * 5)
    m = novel.backflip_measure(crashed)
    assert m["flips_landed"] == 0 and m["backward_turns"] == pytest.approx(1.0)
    assert m["fallen"] == pytest.approx(5 / 29)

    # a forward flip, landed: turns count negative and no backflip is landed
    forward = hopper(novel, [0.0] * 5 + [-p for p in one] + [-one[-1]] * 5,
                     [1.25] * 5 + [1.8] * 20 + [1.25] * 5,
                     [STAND] * 4 + [frozenset()] * 20 + [STAND] * 5)
    m = novel.backflip_measure(forward)
    assert m["flips_landed"] == 0 and m["backward_turns"] == pytest.approx(-1.0)

    # half a turn and back: no flip either way
    half = flight(0.5, 10)
    wobble = hopper(novel, [0.0, *half, *half[::-1][1:], 0.0],
                    [1.25] * 21, [STAND] * 20)
    assert novel.backflip_measure(wobble)["flips_landed"] == 0


def test_one_leg_measure(novel: ModuleType) -> None:
    back, both, air = frozenset({"bfoot"}), frozenset({"bfoot", "ffoot"}), frozenset()
    contacts = [back, back, back, both, air, frozenset({"head"})]
    qpos, qvel = np.zeros((7, 9)), np.zeros((7, 9))
    qpos[:, 0] = np.arange(7) * 0.1
    qvel[1:, 0] = [1.0, 2.0, 3.0, 9.0, 4.0, 9.0]
    m = novel.one_leg_measure(novel.Trajectory(qpos, qvel, contacts, np.zeros(6)))
    assert m["one_leg"] == pytest.approx(4 / 6)
    assert m["back_foot_only"] == pytest.approx(3 / 6)
    assert m["speed_one_leg"] == pytest.approx((1 + 2 + 3 + 4) / 4)
    assert m["distance"] == pytest.approx(0.6)


def test_trajectory_rejects_mismatched_rows(novel: ModuleType) -> None:
    with pytest.raises(ValueError, match="needs 4 states"):
        novel.Trajectory(np.zeros((3, 6)), np.zeros((3, 6)), [STAND] * 3, np.zeros(3))


def test_frame_strip_picks_evenly_spaced_frames(novel: ModuleType) -> None:
    frames = [np.full((240, 320, 3), 10 * i, np.uint8) for i in range(10)]
    strip = novel.frame_strip(frames, 4, 60)
    assert strip.shape == (60, 4 * 80 + 3 * 2, 3) and strip.dtype == np.uint8
    starts = [i * 82 for i in range(4)]
    assert [int(strip[30, s + 40, 0]) for s in starts] == [0, 30, 60, 90]  # frames 0, 3, 6, 9
    assert (strip[:, 80:82] == 255).all()  # the gap
    with pytest.raises(ValueError, match="at least as many"):
        novel.frame_strip(frames[:3], 4, 60)
    with pytest.raises(ValueError, match="not an RGB image"):
        novel.frame_strip([np.zeros((4, 4))] * 4, 4, 2)


def test_write_png_round_trips(novel: ModuleType, tmp_path: Path) -> None:
    import cv2

    image = np.zeros((6, 9, 3), np.uint8)
    image[:, :, 0] = 200  # red in RGB
    novel.write_png(tmp_path / "s.png", image)
    back = cv2.cvtColor(cv2.imread(str(tmp_path / "s.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, image)


def test_train_command(novel: ModuleType) -> None:
    run = Path("runs/x")
    assert novel.train_command("hopper-backflip", "oracle", 900, 1000, 2, run) == [
        "prefdist", "train", "hopper-backflip", "--feedback", "oracle", "--labels", "900",
        "--steps", "1000", "--seed", "2", "--run-dir", "runs/x", "--quiet"]
    assert "--labels" not in novel.train_command("hopper-backflip", "true-reward", 900, 1000,
                                                 2, run)
    assert novel.train_command("enduro-even", "oracle", 500, 10, 0, run,
                               ["initial_labels=150", "pretrain_epochs=30"])[-4:] == [
        "--set", "initial_labels=150", "--set", "pretrain_epochs=30"]


def test_stay_even_measure(novel: ModuleType) -> None:
    level = np.array([False] * 10 + [True] * 30 + [False] * 60)
    passes = np.zeros(100, int)
    passes[[45, 70]] = 1
    rewards = 0.1 * level - passes
    m = novel.stay_even_measure(novel.ConsoleTrajectory(level, passes, rewards))
    assert m["level"] == pytest.approx(0.3) and m["passes_per_1k"] == pytest.approx(20.0)
    assert m["steps"] == 100 and m["oracle_return"] == pytest.approx(3.0 - 2.0)
    with pytest.raises(ValueError, match="one value per step"):
        novel.ConsoleTrajectory(level, passes[:-1], rewards)


def test_play_console_reads_passes_back_from_the_oracle(novel: ModuleType) -> None:
    """A real Enduro game at full throttle: what the measure counts matches what the oracle
    paid, step by step, and frames are the console's, twice its size."""
    from prefdist.envs.tasks import resolve_task

    task = resolve_task("enduro-even")
    (traj,) = novel.play_console(task, lambda obs: 1, 1, 0, record_frames=3,  # accelerate
                                 max_steps=800)
    assert len(traj.level) == 800
    assert np.allclose(0.1 * traj.level - traj.passes, traj.rewards)
    assert traj.passes.sum() > 0 and traj.level.any()  # at full speed it passes cars
    assert len(traj.frames) == 3 and traj.frames[0].shape == (420, 320, 3)
