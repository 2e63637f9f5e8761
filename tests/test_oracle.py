"""The synthetic oracle: which segment it prefers, and how its labeler noise behaves."""

from __future__ import annotations

import numpy as np
import pytest

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.labels.oracle import SyntheticOracle

K = 10  # steps per segment


def segment(rewards: float | np.ndarray, qvel: np.ndarray | None = None) -> Segment:
    rewards = np.broadcast_to(np.asarray(rewards, dtype=np.float32), (K,)).copy()
    render = {} if qvel is None else {"qvel": qvel}
    return Segment(
        obs=np.zeros((K, 3), np.float32),
        acts=np.zeros((K, 2), np.float32),
        truth=SegmentTruth(rewards, render),
    )


def backflip_score(seg: Segment) -> float:
    """Novel behaviour (Section 3.2): prefer clips where Hopper's torso rotates backwards.

    ``qvel[:, 2]`` is the torso's angular velocity; negative means rotating backwards, so the
    score is the total backward rotation over the clip (up to the timestep).
    """
    return -float(np.sum(seg.truth.render_state["qvel"][:, 2]))


def hopper_qvel(pitch_rate: float, forward_speed: float) -> np.ndarray:
    qvel = np.zeros((K, 6))
    qvel[:, 0] = forward_speed
    qvel[:, 2] = pitch_rate
    return qvel


def test_higher_true_return_wins_whichever_side_it_is_on() -> None:
    oracle = SyntheticOracle()
    good, bad = segment(1.0), segment(-0.5)
    assert oracle.label(good, bad) is Choice.LEFT
    assert oracle.label(bad, good) is Choice.RIGHT


def test_exact_tie_gives_tie() -> None:
    oracle = SyntheticOracle()
    assert oracle.label(segment(0.3), segment(0.3)) is Choice.TIE


def test_tie_tolerance_counts_close_scores_as_equal() -> None:
    oracle = SyntheticOracle(tie_tolerance=0.5)
    # Returns 10 * 1.00 vs 10 * 1.04: 0.4 apart, within tolerance.
    assert oracle.label(segment(1.0), segment(1.04)) is Choice.TIE
    assert oracle.label(segment(1.0), segment(1.1)) is Choice.RIGHT


def test_label_batch_matches_pairwise_preferences() -> None:
    oracle = SyntheticOracle()
    lefts = [segment(r) for r in (1.0, 0.0, 2.0, -1.0)]
    rights = [segment(r) for r in (0.0, 1.0, 2.0, -3.0)]
    assert oracle.label_batch(lefts, rights) == [
        Choice.LEFT,
        Choice.RIGHT,
        Choice.TIE,
        Choice.LEFT,
    ]
    assert oracle.label_batch([], []) == []


def test_preference_from_returns_is_the_core_path() -> None:
    oracle = SyntheticOracle()
    out = oracle.preference_from_returns([3.0, 1.0, 2.0], [1.0, 3.0, 2.0])
    assert out.dtype == np.int64
    assert out.tolist() == [Choice.LEFT, Choice.RIGHT, Choice.TIE]


def test_error_rate_one_answers_left_or_right_at_random_whatever_the_returns() -> None:
    oracle = SyntheticOracle(error_rate=1.0, seed=0)
    n = 20_000
    out = oracle.preference_from_returns(np.full(n, 100.0), np.full(n, -100.0))
    assert set(np.unique(out).tolist()) == {Choice.LEFT, Choice.RIGHT}
    assert np.mean(out == Choice.LEFT) == pytest.approx(0.5, abs=0.02)
    # Tied returns too get a random LEFT/RIGHT, never TIE.
    tied = oracle.preference_from_returns(np.zeros(n), np.zeros(n))
    assert np.mean(tied == Choice.LEFT) == pytest.approx(0.5, abs=0.02)
    assert not np.any(tied == Choice.TIE)


def test_partial_error_rate_flips_about_half_of_its_random_answers() -> None:
    # With error_rate e, the losing side is chosen with probability e / 2.
    oracle = SyntheticOracle(error_rate=0.1, seed=1)
    n = 20_000
    out = oracle.preference_from_returns(np.ones(n), np.zeros(n))
    assert np.mean(out == Choice.RIGHT) == pytest.approx(0.05, abs=0.01)


def test_cant_tell_rate_one_answers_incomparable() -> None:
    oracle = SyntheticOracle(cant_tell_rate=1.0, error_rate=0.5, seed=0)
    out = oracle.preference_from_returns(np.arange(1000.0), np.zeros(1000))
    assert np.all(out == Choice.INCOMPARABLE)
    assert oracle.label(segment(1.0), segment(0.0)) is Choice.INCOMPARABLE


@pytest.mark.parametrize("temperature", [0.5, 2.0])
def test_boltzmann_frequency_matches_the_sigmoid(temperature: float) -> None:
    oracle = SyntheticOracle(temperature=temperature, seed=123)
    n = 20_000
    for diff in (-3.0, -0.5, 0.25, 1.0, 4.0):
        out = oracle.preference_from_returns(np.full(n, diff), np.zeros(n))
        expected = 1.0 / (1.0 + np.exp(-diff / temperature))
        # 4 standard errors of a binomial proportion.
        tol = 4 * np.sqrt(expected * (1 - expected) / n)
        assert np.mean(out == Choice.LEFT) == pytest.approx(expected, abs=tol), diff
        assert np.all((out == Choice.LEFT) | (out == Choice.RIGHT))


def test_boltzmann_is_stable_for_huge_score_gaps() -> None:
    oracle = SyntheticOracle(temperature=1e-3, seed=0)
    out = oracle.preference_from_returns([1e300, -1e300, 1e308], [-1e300, 1e300, -1e308])
    assert out.tolist() == [Choice.LEFT, Choice.RIGHT, Choice.LEFT]


def test_incomparable_scores_raise() -> None:
    oracle = SyntheticOracle()
    with pytest.raises(ValueError, match="pair 1"):
        oracle.preference_from_returns([0.0, np.nan], [1.0, 1.0])
    with pytest.raises(ValueError, match="pair 0"):
        oracle.preference_from_returns([np.inf], [np.inf])


def test_mismatched_batches_raise() -> None:
    oracle = SyntheticOracle()
    with pytest.raises(ValueError, match="2 left segments but 1 right"):
        oracle.label_batch([segment(0.0), segment(1.0)], [segment(0.0)])
    with pytest.raises(ValueError, match="equal length"):
        oracle.preference_from_returns([0.0, 1.0], [0.0])


def test_seeded_oracles_are_reproducible_singly_or_batched() -> None:
    kwargs = {"temperature": 1.0, "error_rate": 0.2, "cant_tell_rate": 0.1}
    lefts = [segment(r) for r in np.linspace(-1, 1, 50)]
    rights = [segment(r) for r in np.linspace(1, -1, 50)]
    a = SyntheticOracle(seed=7, **kwargs).label_batch(lefts, rights)
    b = SyntheticOracle(seed=7, **kwargs).label_batch(lefts, rights)
    single = SyntheticOracle(seed=7, **kwargs)
    c = [single.label(lt, rt) for lt, rt in zip(lefts, rights, strict=True)]
    assert a == b == c
    d = SyntheticOracle(seed=8, **kwargs).label_batch(lefts, rights)
    assert a != d


def test_custom_score_drives_the_choice_over_true_return() -> None:
    oracle = SyntheticOracle(backflip_score)
    # Flipping backwards while earning less task reward (running forward) than the other clip.
    flipping = segment(0.1, hopper_qvel(pitch_rate=-4.0, forward_speed=-0.2))
    running = segment(3.0, hopper_qvel(pitch_rate=0.1, forward_speed=2.0))
    assert SyntheticOracle().label(flipping, running) is Choice.RIGHT
    assert oracle.label(flipping, running) is Choice.LEFT
    assert oracle.label(running, flipping) is Choice.RIGHT
    # A forward flip is not a backflip.
    forward_flip = segment(0.1, hopper_qvel(pitch_rate=4.0, forward_speed=0.0))
    assert oracle.label(forward_flip, flipping) is Choice.RIGHT


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"temperature": -0.1}, "temperature"),
        ({"temperature": float("nan")}, "temperature"),
        ({"error_rate": 1.1}, "error_rate"),
        ({"error_rate": -0.01}, "error_rate"),
        ({"cant_tell_rate": 2.0}, "cant_tell_rate"),
        ({"tie_tolerance": -1.0}, "tie_tolerance"),
        ({"error_rate": "often"}, "error_rate"),
    ],
)
def test_bad_parameters_raise_naming_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SyntheticOracle(**kwargs)  # type: ignore[arg-type]
