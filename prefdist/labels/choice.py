"""A labeller's answer to a query, and the preference distribution μ it stands for."""

from __future__ import annotations

import enum


class Choice(enum.IntEnum):
    """Values match ``prefdist.v1.Choice`` in the public protocol (0 is UNSPECIFIED there)."""

    LEFT = 1
    RIGHT = 2
    TIE = 3
    INCOMPARABLE = 4

    @property
    def mu(self) -> tuple[float, float] | None:
        """μ over (left, right) as in Section 2.2.2; ``None`` for incomparable pairs, which
        are kept in the store but never trained on."""
        return _MU[self]


_MU: dict[Choice, tuple[float, float] | None] = {
    Choice.LEFT: (1.0, 0.0),
    Choice.RIGHT: (0.0, 1.0),
    Choice.TIE: (0.5, 0.5),
    Choice.INCOMPARABLE: None,
}


def validate_mu(mu: tuple[float, float] | list[float]) -> tuple[float, float]:
    """Check that ``mu`` is a distribution over two outcomes; return it as floats."""
    try:
        left, right = (float(x) for x in mu)
    except (TypeError, ValueError):
        raise ValueError(f"μ must be two numbers (left, right), got {mu!r}") from None
    if not (0.0 <= left <= 1.0 and 0.0 <= right <= 1.0) or abs(left + right - 1.0) > 1e-6:
        raise ValueError(f"μ must lie on the simplex (both in [0, 1], summing to 1), got {mu!r}")
    return left, right
