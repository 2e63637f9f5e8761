"""Choosing which pairs of segments to ask about (Section 2.2.4).

Sample ``oversample`` times more candidate pairs than are needed, predict each member's
preference probability for every candidate, and keep the pairs whose predictions vary most
across members. All candidates' segments go through the ensemble in one batched forward pass,
so selection is cheap enough to run continuously.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prefdist.queries.segments import SegmentBuffer
from prefdist.reward.model import RewardModel

METHODS = ("disagreement", "random")


@dataclass(frozen=True)
class QueryPair:
    left_id: str
    right_id: str
    # Variance of the members' predicted P(left ≻ right); NaN for random selection.
    disagreement: float


def disagreement(model: RewardModel, left_obs: np.ndarray, left_acts: np.ndarray,
                 right_obs: np.ndarray, right_acts: np.ndarray) -> np.ndarray:
    """Variance across members of P(left ≻ right), for segment arrays ``(n, k, ...)``."""
    n = len(left_obs)
    ret = model.segment_returns(
        np.concatenate([left_obs, right_obs]), np.concatenate([left_acts, right_acts])
    )  # (members, 2n)
    diff = np.clip(ret[:, :n] - ret[:, n:], -50.0, 50.0)
    prob = 1.0 / (1.0 + np.exp(-diff))
    return prob.var(axis=0)


def select_queries(model: RewardModel, buffer: SegmentBuffer, n: int, rng: np.random.Generator,
                   *, oversample: int = 10, method: str = "disagreement",
                   exclude: set[frozenset[str]] | None = None) -> list[QueryPair]:
    """Pick ``n`` pairs from the buffer, most disagreed-upon first.

    ``method="random"`` is the paper's "random queries" ablation; a one-member model also
    queries at random, since it has no disagreement to measure ("no ensemble" ablation).
    ``exclude`` holds pairs already asked about, which are not asked again.
    """
    if method not in METHODS:
        raise ValueError(f"query selection method must be one of {METHODS}, got {method!r}")
    if n <= 0:
        return []
    if oversample < 1:
        raise ValueError(f"oversample must be at least 1, got {oversample}")
    use_random = method == "random" or model.members < 2
    candidates = buffer.sample_pairs(n if use_random else n * oversample, rng)
    seen: set[frozenset[str]] = set(exclude or ())
    unique: list[tuple[str, str]] = []
    for pair in candidates:
        key = frozenset(pair)
        if key not in seen:
            seen.add(key)
            unique.append(pair)
    if not unique:
        return []
    if use_random:
        return [QueryPair(a, b, float("nan")) for a, b in unique[:n]]
    left_ids = [a for a, _ in unique]
    right_ids = [b for _, b in unique]
    lo, la = buffer.arrays(left_ids)
    ro, ra = buffer.arrays(right_ids)
    var = disagreement(model, lo, la, ro, ra)
    top = np.argsort(-var, kind="stable")[:n]
    return [QueryPair(left_ids[i], right_ids[i], float(var[i])) for i in top]
