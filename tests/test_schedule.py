"""The label schedule of Appendix A: how many labels a run owes after T env steps."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from prefdist.queries.schedule import LabelSchedule


def test_mujoco_defaults_follow_the_paper() -> None:
    s = LabelSchedule.mujoco(700, 1e6)
    assert (s.mode, s.initial_fraction, s.initial_labels) == ("anneal", 0.25, None)
    assert (s.horizon, s.update_every) == (2e6, None)
    assert s.initial() == 175
    assert s.target(0) == 175.0
    assert s.target(1e6) == 700.0
    assert s.owed(0, 0) == 175
    assert s.owed(1e6, 0) == 700


def test_due_is_the_floored_target_that_owed_counts_from() -> None:
    s = LabelSchedule.mujoco(700, 1e6)
    assert (s.due(0), s.due(1e6), s.due(5e6)) == (175, 700, 700)
    for steps in (0, 1, 12_345, 5e5, 999_999):
        assert s.due(steps) == math.floor(s.target(steps) + 1e-9)
        assert s.owed(steps, 100) == max(0, s.due(steps) - 100)
    assert LabelSchedule(12, 6000).due(0) == 3


def test_atari_defaults_follow_the_paper() -> None:
    s = LabelSchedule.atari(5500, 5e7)
    assert (s.initial_labels, s.horizon, s.update_every) == (500, 5e6, 5e6)
    assert s.initial() == 500
    assert s.target(5e7) == 5500.0


def test_atari_preset_with_a_budget_under_500_takes_it_all_up_front() -> None:
    s = LabelSchedule.atari(50, 1e6)
    assert s.initial() == 50
    assert s.owed(0, 0) == 50
    assert s.owed(5e5, 50) == 0


def test_anneal_rate_halves_after_one_horizon() -> None:
    s = LabelSchedule.mujoco(700, 1e7)
    assert s.rate(2e6) == pytest.approx(s.rate(0) / 2, rel=1e-12)
    assert s.rate(6e6) == pytest.approx(s.rate(0) / 4, rel=1e-12)


def test_anneal_target_increments_are_proportional_to_log_of_steps() -> None:
    s = LabelSchedule.mujoco(1400, 5e6)
    ts = np.array([1e5, 7e5, 2e6, 3.3e6, 5e6])
    increments = np.array([s.target(t) for t in ts]) - s.initial()
    logs = np.log1p(ts / 2e6)
    np.testing.assert_allclose(increments / logs, (1400 - 350) / math.log1p(5e6 / 2e6))


def test_rate_is_the_derivative_of_target() -> None:
    for s in (
        LabelSchedule.mujoco(700, 1e7),
        LabelSchedule.atari(5500, 5e7),
        LabelSchedule(100, 1e6, mode="constant"),
    ):
        for t in (1e5, 2.2e6, 7.3e6):
            if t >= s.total_steps:
                continue
            dt = 10.0
            numeric = (s.target(t + dt) - s.target(t - dt)) / (2 * dt)
            assert s.rate(t) == pytest.approx(numeric, rel=1e-5), (s, t)


def test_atari_rate_is_constant_within_a_block_and_drops_at_its_boundary() -> None:
    s = LabelSchedule.atari(5500, 5e7)
    r0 = s.rate(0)
    assert s.rate(1) == s.rate(2.5e6) == s.rate(5e6 - 1) == r0
    assert s.rate(5e6) == pytest.approx(r0 * 5e6 / (5e6 + 5e6))
    assert s.rate(9.9e6) == s.rate(5e6)
    for block in range(1, 10):
        t = block * 5e6
        assert s.rate(t) == pytest.approx(r0 * 5e6 / (t + 5e6)), block
        # Within a block the target is linear.
        mid = s.target(t + 2.5e6)
        assert mid == pytest.approx((s.target(t) + s.target(t + 5e6)) / 2)


def test_piecewise_integral_matches_a_direct_sum_over_blocks() -> None:
    # The closed form must agree with summing the block rates directly, also when the last
    # block is cut short by total_steps and when there are many blocks.
    for u, h, total in ((5e6, 5e6, 4.7e7), (1e4, 2e6, 3e6), (3e6, 1e6, 1e7)):
        s = LabelSchedule(1000, total, initial_labels=100, horizon=h, update_every=u)

        def direct(t: float, u: float = u, h: float = h) -> float:
            k = math.floor(t / u)
            j = np.arange(k)
            return float(np.sum(u * h / (j * u + h))) + (t - k * u) * h / (k * u + h)

        for t in (0.4 * total, 0.77 * total):
            expected = 100 + 900 * direct(t) / direct(total)
            assert s.target(t) == pytest.approx(expected, rel=1e-10), (u, h, t)


def test_constant_mode_is_linear() -> None:
    s = LabelSchedule(1000, 1e6, mode="constant", initial_fraction=0.2)
    assert s.initial() == 200
    for frac in (0.1, 0.25, 0.5, 0.9):
        assert s.target(frac * 1e6) == pytest.approx(200 + 800 * frac)
    assert s.rate(0) == s.rate(9e5) == pytest.approx(800 / 1e6)


def test_offline_owes_the_whole_budget_at_step_zero() -> None:
    s = LabelSchedule.mujoco(700, 1e6, mode="offline")
    assert s.initial() == 700
    assert s.owed(0, 0) == 700
    assert s.target(3e5) == 700.0
    assert s.rate(0) == 0.0
    assert s.owed(5e5, 700) == 0


def test_target_is_monotone_clipped_and_ends_at_budget() -> None:
    s = LabelSchedule.atari(5500, 5e7)
    ts = np.linspace(0, 6e7, 601)
    targets = np.array([s.target(t) for t in ts])
    assert np.all(np.diff(targets) >= 0)
    assert targets.min() == 500.0 and targets.max() == 5500.0
    assert s.target(1e9) == 5500.0
    assert s.rate(5e7) == 0.0


def test_owed_is_never_negative_and_never_exceeds_the_budget() -> None:
    s = LabelSchedule.mujoco(700, 1e6)
    assert s.owed(1e5, 10_000) == 0  # far ahead of schedule: wait, don't go negative
    assert s.owed(2e6, 0) == 700  # past the end: the rest of the budget, no more
    labels = 0
    for t in np.linspace(0, 1.5e6, 997):
        n = s.owed(float(t), labels)
        assert n >= 0
        labels += n
        assert labels <= 700
    assert labels == 700


def test_owed_accepts_numpy_counters_and_floors_the_target() -> None:
    s = LabelSchedule.mujoco(np.int64(700), 1e6)
    t = 3e5
    n = s.owed(np.int64(t), np.int64(0))
    assert type(n) is int
    assert n == math.floor(s.target(t))


def test_explicit_initial_labels_take_precedence_over_the_fraction() -> None:
    s = dataclasses.replace(LabelSchedule.mujoco(700, 1e6), initial_labels=100)
    assert s.initial() == 100
    assert s.target(1e6) == 700.0


def test_initial_fraction_rounds_to_nearest() -> None:
    # 0.29 * 100 is 28.999999999999996 in floating point.
    assert LabelSchedule(100, 1e6, initial_fraction=0.29).initial() == 29


def test_zero_budget_owes_nothing() -> None:
    s = LabelSchedule.mujoco(0, 1e6)
    assert s.initial() == 0
    assert s.owed(5e5, 0) == 0
    assert s.rate(0) == 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"budget": -1}, "budget"),
        ({"budget": 10.5}, "budget"),
        ({"total_steps": 0}, "total_steps"),
        ({"total_steps": math.inf}, "total_steps"),
        ({"mode": "online"}, "mode"),
        ({"initial_fraction": 1.5}, "initial_fraction"),
        ({"initial_fraction": -0.1}, "initial_fraction"),
        ({"initial_labels": 101}, "initial_labels"),
        ({"initial_labels": -1}, "initial_labels"),
        ({"initial_fraction": None}, "initial_fraction"),
        ({"horizon": 0.0}, "horizon"),
        ({"update_every": -5.0}, "update_every"),
    ],
)
def test_bad_fields_raise_naming_the_field(kwargs: dict[str, object], field: str) -> None:
    args: dict[str, object] = {"budget": 100, "total_steps": 1e6, **kwargs}
    with pytest.raises(ValueError, match=field):
        LabelSchedule(**args)  # type: ignore[arg-type]


def test_bad_progress_arguments_raise() -> None:
    s = LabelSchedule.mujoco(700, 1e6)
    with pytest.raises(ValueError, match="steps"):
        s.target(-1)
    with pytest.raises(ValueError, match="steps"):
        s.rate(math.nan)
    with pytest.raises(ValueError, match="labels_so_far"):
        s.owed(0, -3)


def test_atari_schedule_in_agent_steps_is_the_frame_schedule() -> None:
    """Runs count agent steps of 4 frames; the paper's schedule counts frames."""
    frames = LabelSchedule.atari(3300, 50e6)
    steps = LabelSchedule.atari(3300, 50e6 / 4, frames_per_step=4)
    for s in (0, 1e5, 1.25e6, 3e6, 12.5e6):
        assert steps.target(s) == pytest.approx(frames.target(4 * s))
