"""A synthetic labeler: answers preference queries from a score of each segment.

The paper's synthetic experiments label each pair by which segment has the higher true
return (Section 3.1); this oracle does that by default and adds the ways a real labeler
deviates, so that robustness can be studied without people:

* ``temperature`` > 0: Boltzmann-rational, ``P(left) = sigmoid((s_l - s_r) / temperature)``,
  the Bradley-Terry model the reward model itself assumes (Eq. 1).
* ``error_rate``: a chance of answering uniformly at random between LEFT and RIGHT, the
  constant error rate the paper folds into its likelihood (Section 2.2.3: "a 10% chance that
  the human responds uniformly at random"), which does not shrink as the gap grows.
* ``cant_tell_rate``: a chance of answering INCOMPARABLE (those pairs are never trained on).
* ``tie_tolerance``: scores this close count as equally good and get TIE (μ = (0.5, 0.5)).

The core works on arrays of scores (:meth:`SyntheticOracle.preference_from_returns`), because
an oracle behind the gRPC labeling API receives only the segments' true returns; labeling
:class:`~prefdist.core.types.Segment` objects just scores them first.

Novel behaviours (Section 3.2) need a score other than the task reward. For example, to
prefer Hopper clips that rotate backwards (a backflip), reading the torso's angular velocity
from the render state the segment keeps (negative = rotating backwards)::

    def backflip_score(seg: Segment) -> float:
        return -float(np.sum(seg.truth.render_state["qvel"][:, 2]))

    oracle = SyntheticOracle(backflip_score)
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from prefdist.core.types import Choice, Segment

SegmentScore = Callable[[Segment], float]


def true_return(seg: Segment) -> float:
    """The default score: the segment's undiscounted true return."""
    return seg.truth.ret


def _stable_sigmoid(x: np.ndarray) -> np.ndarray:
    # exp of a non-positive number never overflows, so large |x| (even ±inf) is exact.
    z = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + z), z / (1.0 + z))


class SyntheticOracle:
    """Labels pairs of segments by comparing a score of each, with optional labeler noise.

    Per pair, in order: with probability ``cant_tell_rate`` the answer is INCOMPARABLE;
    otherwise with probability ``error_rate`` it is LEFT or RIGHT uniformly at random;
    otherwise scores within ``tie_tolerance`` of each other give TIE, and the rest are decided
    by the higher score (``temperature == 0``) or by a Boltzmann draw (``temperature > 0``).
    Every pair consumes the same number of random draws whatever the parameters, so a seeded
    oracle gives the same answers labeling pairs one at a time or in batches.
    """

    def __init__(
        self,
        score: SegmentScore | None = None,
        *,
        temperature: float = 0.0,
        error_rate: float = 0.0,
        cant_tell_rate: float = 0.0,
        tie_tolerance: float = 0.0,
        seed: int | None = None,
    ) -> None:
        _check_finite("temperature", temperature, lower=0.0)
        _check_finite("error_rate", error_rate, lower=0.0, upper=1.0)
        _check_finite("cant_tell_rate", cant_tell_rate, lower=0.0, upper=1.0)
        _check_finite("tie_tolerance", tie_tolerance, lower=0.0)
        self.score: SegmentScore = true_return if score is None else score
        self.temperature = float(temperature)
        self.error_rate = float(error_rate)
        self.cant_tell_rate = float(cant_tell_rate)
        self.tie_tolerance = float(tie_tolerance)
        self._rng = np.random.default_rng(seed)

    def rng_state(self) -> dict[str, Any]:
        """Where the oracle's random draws stand (a copy), for a checkpoint."""
        return copy.deepcopy(self._rng.bit_generator.state)

    def set_rng_state(self, state: Mapping[str, Any]) -> None:
        self._rng.bit_generator.state = dict(state)

    def label(self, left: Segment, right: Segment) -> Choice:
        """The oracle's answer for one query."""
        return self.label_batch([left], [right])[0]

    def label_batch(self, lefts: Sequence[Segment], rights: Sequence[Segment]) -> list[Choice]:
        """Answers for ``len(lefts)`` queries, pair i being ``(lefts[i], rights[i])``."""
        if len(lefts) != len(rights):
            raise ValueError(f"got {len(lefts)} left segments but {len(rights)} right segments")
        left_scores = np.fromiter((self.score(s) for s in lefts), np.float64, len(lefts))
        right_scores = np.fromiter((self.score(s) for s in rights), np.float64, len(rights))
        return [Choice(v) for v in self.preference_from_returns(left_scores, right_scores).tolist()]

    def preference_from_returns(
        self,
        left_returns: np.ndarray | Sequence[float],
        right_returns: np.ndarray | Sequence[float],
    ) -> np.ndarray:
        """Answers (``Choice`` values, int64) for pairs known only by their returns or scores.

        This is the oracle's core: it is what a gRPC oracle client calls with the true returns
        the labeling service hands to oracle-role callers.
        """
        left = np.asarray(left_returns, dtype=np.float64)
        right = np.asarray(right_returns, dtype=np.float64)
        if left.ndim != 1 or left.shape != right.shape:
            raise ValueError(
                f"returns must be two 1-D arrays of equal length, got shapes {left.shape} "
                f"and {right.shape}"
            )
        with np.errstate(over="ignore", invalid="ignore"):
            diff = left - right  # finite scores far apart may overflow to ±inf: still ordered
        bad = np.flatnonzero(np.isnan(diff))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"pair {i}: scores {left[i]!r} and {right[i]!r} cannot be compared "
                f"({bad.size} such pair(s) in the batch)"
            )

        # Fixed draws per pair: cant-tell, random-response, coin for the random answer or the
        # Boltzmann draw. Drawing them whatever the parameters keeps seeded runs reproducible.
        u = self._rng.random((len(diff), 3))
        if self.temperature > 0.0:
            p_left = _stable_sigmoid(diff / self.temperature)
            decided = np.where(u[:, 2] < p_left, Choice.LEFT, Choice.RIGHT)
        else:
            decided = np.where(diff > 0, Choice.LEFT, Choice.RIGHT)
        decided = np.where(np.abs(diff) <= self.tie_tolerance, Choice.TIE, decided)
        random_answer = np.where(u[:, 2] < 0.5, Choice.LEFT, Choice.RIGHT)
        out = np.where(u[:, 1] < self.error_rate, random_answer, decided)
        out = np.where(u[:, 0] < self.cant_tell_rate, Choice.INCOMPARABLE, out)
        return out.astype(np.int64)


def _check_finite(name: str, value: float, *, lower: float, upper: float = math.inf) -> None:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (lower <= x <= upper) or math.isnan(x) or math.isinf(x):
        bounds = f"in [{lower:g}, {upper:g}]" if upper < math.inf else f">= {lower:g}"
        raise ValueError(f"{name} must be finite and {bounds}, got {value!r}")
