"""How many preference labels a run should have asked for by a given point in training.

The paper (Appendix A) front-loads part of the label budget on segments from the untrained
policy, then "anneals" the label rate: after T env steps labels arrive at a rate proportional
to ``horizon / (T + horizon)``, so twice the steps means about half the rate. Annealing
balances having a usable reward model from the start with adapting it as the policy reaches
new states. MuJoCo uses 25% of the budget up front and ``horizon = 2e6``; Atari uses 500 labels
up front and ``horizon = 5e6``, with the rate only re-evaluated every 5e6 frames.

The schedule is a pure function of progress, so the query process can ask it "how many labels
are owed now?" at any moment (``owed``) without keeping state of its own, and a resumed run
picks up exactly where it was. The rate's constant of proportionality is fixed by requiring the
whole budget to be used by ``total_steps``.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Literal

ScheduleMode = Literal["anneal", "constant", "offline"]
_MODES: tuple[str, ...] = ("anneal", "constant", "offline")

# Allowance for floating-point error when flooring the target, so that e.g. a target that is
# mathematically 176 but computes as 175.99999999999997 still owes the 176th label.
_FLOOR_SLACK = 1e-9


def _digamma(x: float) -> float:
    """ψ(x) for x > 0 (recurrence up to x >= 10, then the asymptotic series; error < 1e-13).

    Used for the closed form of the piecewise-constant schedule's integral, so that its cost
    does not grow with the number of rate blocks.
    """
    result = 0.0
    while x < 10.0:
        result -= 1.0 / x
        x += 1.0
    f = 1.0 / (x * x)
    series = f * (1 / 12 - f * (1 / 120 - f * (1 / 252 - f * (1 / 240 - f / 132))))
    return result + math.log(x) - 0.5 / x - series


@dataclass(frozen=True)
class LabelSchedule:
    """The cumulative number of labels a run should have after a given number of env steps.

    ``mode``:
      * ``"anneal"`` (the paper): the initial labels, then a rate ∝ horizon / (T + horizon);
        with ``update_every`` set, the rate is held constant within each block of that many
        steps at its value at the block's start (the paper's Atari schedule).
      * ``"constant"``: the initial labels, then a constant rate (``horizon`` and
        ``update_every`` are unused).
      * ``"offline"``: the paper's "no online queries" ablation: the whole budget up front.

    The initial labels are ``initial_labels`` when it is set, otherwise
    ``round(initial_fraction * budget)``; one of the two must be set. ``initial_labels`` wins
    so that ``dataclasses.replace(schedule, initial_labels=n)`` works on a fraction-based one.
    ``total_steps`` is the run's planned length in env steps (frames for Atari): the budget is
    spread so that it is exhausted exactly then.
    """

    budget: int
    total_steps: float
    mode: ScheduleMode = "anneal"
    initial_fraction: float | None = 0.25
    initial_labels: int | None = None
    horizon: float = 2e6
    update_every: float | None = None

    def __post_init__(self) -> None:
        if not _is_int(self.budget) or self.budget < 0:
            raise ValueError(f"budget must be a non-negative integer, got {self.budget!r}")
        # Normalise numpy scalars so that initial()/owed() return plain ints.
        object.__setattr__(self, "budget", int(self.budget))
        if not _is_positive_finite(self.total_steps):
            raise ValueError(
                f"total_steps must be a positive finite number, got {self.total_steps!r}"
            )
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {', '.join(_MODES)}; got {self.mode!r}")
        if self.initial_labels is not None:
            n = self.initial_labels
            if not _is_int(n) or not 0 <= n <= self.budget:
                raise ValueError(
                    f"initial_labels must be an integer in [0, budget={self.budget}], got {n!r}"
                )
            object.__setattr__(self, "initial_labels", int(n))
        elif self.initial_fraction is None:
            raise ValueError("initial_fraction and initial_labels are both None; set one of them")
        if self.initial_fraction is not None and not (
            _is_real(self.initial_fraction) and 0.0 <= self.initial_fraction <= 1.0
        ):
            raise ValueError(f"initial_fraction must lie in [0, 1], got {self.initial_fraction!r}")
        if not _is_positive_finite(self.horizon):
            raise ValueError(f"horizon must be a positive finite number, got {self.horizon!r}")
        if self.update_every is not None and not _is_positive_finite(self.update_every):
            raise ValueError(
                f"update_every must be a positive finite number or None, got {self.update_every!r}"
            )

    @classmethod
    def mujoco(
        cls, budget: int, total_steps: float, *, mode: ScheduleMode = "anneal"
    ) -> LabelSchedule:
        """Appendix A.1: 25% of the budget from the random policy, then rate ∝ 2e6/(T+2e6)."""
        return cls(budget, total_steps, mode=mode, initial_fraction=0.25, horizon=2e6)

    @classmethod
    def atari(
        cls, budget: int, total_steps: float, *, mode: ScheduleMode = "anneal",
        frames_per_step: int = 1,
    ) -> LabelSchedule:
        """Appendix A.2: 500 labels from the random policy, then a rate ∝ 5e6/(T+5e6) that is
        re-evaluated every 5e6 frames. Budgets under 500 (tiny test presets) are taken whole
        up front rather than rejected. ``frames_per_step``: count ``total_steps`` and the
        steps later asked about in agent steps of that many frames (4 with frameskip)."""
        return cls(
            budget,
            total_steps,
            mode=mode,
            initial_fraction=None,
            initial_labels=min(500, budget),
            horizon=5e6 / frames_per_step,
            update_every=5e6 / frames_per_step,
        )

    def initial(self) -> int:
        """Labels owed before RL starts (collected on segments from the untrained policy)."""
        if self.mode == "offline":
            return self.budget
        if self.initial_labels is not None:
            return self.initial_labels
        assert self.initial_fraction is not None  # guaranteed by __post_init__
        # Round half up, robust to 0.29 * 100 == 28.999999999999996.
        return min(self.budget, math.floor(self.budget * self.initial_fraction + 0.5))

    def target(self, steps: float) -> float:
        """Cumulative labels that should exist after ``steps`` env steps (not floored).

        ``initial + remaining * F(steps) / F(total_steps)``, where F is the integral of the
        (unnormalised) rate; clipped to ``[initial, budget]`` and exactly ``budget`` from
        ``total_steps`` on.
        """
        steps = _check_steps(steps)
        initial = self.initial()
        if self.mode == "offline" or steps >= self.total_steps:
            return float(self.budget)
        remaining = self.budget - initial
        if remaining == 0 or steps == 0:
            return float(initial)
        value = initial + remaining * self._integral(steps) / self._integral(self.total_steps)
        return min(float(self.budget), max(float(initial), value))

    def rate(self, steps: float) -> float:
        """Labels per env step owed at ``steps``: the derivative of :meth:`target` (0 once the
        budget is spent, and always 0 offline)."""
        steps = _check_steps(steps)
        if self.mode == "offline" or steps >= self.total_steps:
            return 0.0
        remaining = self.budget - self.initial()
        return remaining * self._unnormalised_rate(steps) / self._integral(self.total_steps)

    def due(self, steps: float) -> int:
        """Labels that should have been asked for by ``steps``: :meth:`target` floored (with
        slack for floating-point error), never above the budget."""
        return min(self.budget, math.floor(self.target(steps) + _FLOOR_SLACK))

    def owed(self, steps: float, labels_so_far: int) -> int:
        """How many more labels to ask for now, given ``labels_so_far`` already collected.

        Never negative (a run ahead of schedule just waits) and never takes the total beyond
        the budget.
        """
        if not _is_int(labels_so_far):
            raise ValueError(f"labels_so_far must be an integer, got {labels_so_far!r}")
        if labels_so_far < 0:
            raise ValueError(f"labels_so_far must be non-negative, got {labels_so_far}")
        return max(0, self.due(steps) - int(labels_so_far))

    def _unnormalised_rate(self, t: float) -> float:
        if self.mode == "constant":
            return 1.0
        if self.update_every is not None:
            t = math.floor(t / self.update_every) * self.update_every  # block start
        return self.horizon / (t + self.horizon)

    def _integral(self, t: float) -> float:
        """F(t) = ∫₀ᵗ of the unnormalised rate."""
        if self.mode == "constant":
            return t
        h = self.horizon
        if self.update_every is None:
            return h * math.log1p(t / h)
        u = self.update_every
        k = math.floor(t / u)  # complete blocks before t
        # Block j contributes u * h / (j*u + h) = h / (j + a) with a = h/u; the sum over
        # j < k is h * (ψ(k + a) - ψ(a)), so the cost is independent of the block count.
        a = h / u
        full = h * (_digamma(k + a) - _digamma(a)) if k > 0 else 0.0
        return full + (t - k * u) * h / (k * u + h)


def _is_int(x: object) -> bool:
    # numbers.Integral admits numpy integers (step counters often are); bool is rejected.
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _is_real(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _is_positive_finite(x: object) -> bool:
    if not isinstance(x, numbers.Real) or isinstance(x, bool):
        return False
    return math.isfinite(float(x)) and float(x) > 0


def _check_steps(steps: float) -> float:
    if not _is_real(steps) or not steps >= 0:
        raise ValueError(f"steps must be a non-negative number, got {steps!r}")
    return float(steps)
