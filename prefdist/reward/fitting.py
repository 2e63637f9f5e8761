"""Fitting the reward ensemble to comparisons, with every trick of Section 2.2.3.

* Bradley-Terry cross-entropy over summed segment rewards (Eq. 1), with a
  ``random_response`` chance (paper: 10%) that the labeler answered uniformly at random, so
  predicted probabilities stay within [ε/2, 1 - ε/2].
* Ties are μ = (0.5, 0.5); incomparable pairs never enter the data.
* Each member trains on |D| comparisons drawn with replacement. Labels arrive online, so the
  draw is the online bootstrap: every comparison gets a Poisson(1) count per member when it
  arrives (the limit of |D| draws with replacement). A count of zero, which happens with
  probability exactly 1/e, puts the comparison in that member's validation set: the paper's
  "1/e of the data held out per member" is this out-of-bag fraction. With ``bootstrap`` off,
  each member holds out an explicit random ``holdout_fraction`` instead.
* L2 regularisation whose coefficient, per member, rises when validation loss exceeds 1.5x
  the training loss and falls when it drops below 1.1x.
* Optional cap on how many recent labels are trained on (Atari: the last 3,000).
* Ablations: ``objective="target"`` regresses summed rewards on true segment returns (MSE);
  one member is "no ensemble"; ``adaptive_l2=False, l2=0`` with dropout is "no regularisation".
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from prefdist.core.devices import MixedPrecision, to_device
from prefdist.core.types import validate_mu
from prefdist.reward.model import RewardModel

OBJECTIVES = ("preference", "target")


@dataclass
class FitConfig:
    """Reward-fitting hyperparameters; every paper trick is on by default."""

    objective: str = "preference"
    random_response: float = 0.1
    bootstrap: bool = True
    holdout_fraction: float = 1 / math.e  # only used with bootstrap off
    adaptive_l2: bool = True
    l2: float = 1e-3  # initial coefficient (fixed when adaptive_l2 is off)
    l2_bounds: tuple[float, float] = (1.1, 1.5)  # target range of validation / training loss
    l2_step: float = 1.25  # multiplicative adjustment per fit round
    l2_limits: tuple[float, float] = (1e-7, 10.0)
    max_labels: int | None = None
    lr: float = 1e-3
    batch_size: int = 64
    eval_max: int = 2048  # comparisons per member used to estimate training/validation loss

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if not 0.0 <= self.random_response < 1.0:
            raise ValueError(f"random_response must be in [0, 1), got {self.random_response}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        lo, hi = self.l2_bounds
        if not 0 < lo < hi:
            raise ValueError(f"l2_bounds must satisfy 0 < low < high, got {self.l2_bounds}")
        if self.l2 < 0 or self.l2_step <= 1:
            raise ValueError(f"need l2 >= 0 and l2_step > 1, got {self.l2}, {self.l2_step}")
        if self.max_labels is not None and self.max_labels < 1:
            raise ValueError(f"max_labels must be positive or None, got {self.max_labels}")
        if self.batch_size < 1 or self.lr <= 0:
            raise ValueError("batch_size and lr must be positive")


@dataclass
class FitStats:
    """What one fit round did, per member where it says so."""

    comparisons: int
    steps: int
    seconds: float
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    val_accuracy: list[float] = field(default_factory=list)
    l2: list[float] = field(default_factory=list)

    @property
    def loss_ratio(self) -> list[float]:
        return [v / t if t > 0 else math.nan for v, t in zip(self.val_loss, self.train_loss,
                                                               strict=True)]

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "loss_ratio": self.loss_ratio}


def preference_probability(returns: torch.Tensor, random_response: float) -> torch.Tensor:
    """P̂[σ¹ ≻ σ²] and P̂[σ² ≻ σ¹] from summed rewards ``(..., 2)`` (Eq. 1), assuming the
    labeler answers uniformly at random with probability ``random_response``."""
    return (1.0 - random_response) * torch.softmax(returns, dim=-1) + random_response / 2.0


def adapt_l2(l2: float, train_loss: float, val_loss: float, config: FitConfig,
             fraction: float = 1.0) -> float:
    """One step of the paper's rule: keep validation loss within ``l2_bounds`` times the
    training loss by raising the coefficient when the model overfits and lowering it when
    it underfits. Undefined losses (an empty validation set) leave it unchanged.
    ``fraction``: the share of an epoch the round trained, which scales the step
    (``l2_step ** fraction``), so the coefficient moves per epoch of training, not per
    round, however small the rounds."""
    if not (train_loss > 0 and math.isfinite(val_loss)):
        return l2
    lo, hi = config.l2_bounds
    ratio = val_loss / train_loss
    step = config.l2_step ** float(np.clip(fraction, 0.0, 1.0))
    if ratio > hi:
        l2 *= step
    elif ratio < lo:
        l2 /= step
    return float(np.clip(l2, *config.l2_limits))


class _Growable:
    """An append-only array that doubles its storage, so adds are amortised O(1)."""

    def __init__(self, item_shape: tuple[int, ...], dtype: np.dtype) -> None:
        self.data = np.zeros((16, *item_shape), dtype=dtype)
        self.size = 0

    def append(self, item: np.ndarray) -> int:
        if self.size == len(self.data):
            bigger = np.zeros((2 * len(self.data), *self.data.shape[1:]), dtype=self.data.dtype)
            bigger[: self.size] = self.data[: self.size]
            self.data = bigger
        self.data[self.size] = item
        self.size += 1
        return self.size - 1

    def view(self) -> np.ndarray:
        return self.data[: self.size]

    def take(self, rows: np.ndarray) -> _Growable:
        """A new array of just these rows, in this order."""
        new = _Growable(self.data.shape[1:], self.data.dtype)
        new.data, new.size = self.view()[rows].copy(), len(rows)
        return new


def _is_frame_stack(obs: np.ndarray) -> bool:
    """Whether a segment's observations are stacks of frames, channel first, each step's
    stack the previous one shifted by a frame (the Atari stack): then only k + C - 1 of its
    k * C frames differ."""
    return (obs.ndim == 4 and obs.dtype == np.uint8 and len(obs) > 1
            and 1 < obs.shape[1] < obs.shape[2]
            and bool(np.array_equal(obs[1:, :-1], obs[:-1, 1:])))


def _unstack(obs: np.ndarray) -> np.ndarray:
    """(k, C, H, W) stacks -> the (k + C - 1, H, W) frames they are made of."""
    return np.concatenate([obs[0], obs[1:, -1]])


class ComparisonDataset:
    """Labeled comparisons with their segments, and each member's bootstrap counts.

    Segments are stored once however many comparisons use them; segments of frame stacks
    (Atari) as their distinct frames, a quarter of the memory, rebuilt on reading.
    ``weights`` holds, per member and comparison, how often the comparison appears in that
    member's training sample; zero means it is in that member's validation set.
    :meth:`forget_oldest` drops comparisons no longer trained on, with the segments only
    they used (``dropped`` counts them; ``total`` is every comparison ever added).
    """

    def __init__(self, members: int, bootstrap: bool, holdout_fraction: float,
                 rng: np.random.Generator) -> None:
        self.members = members
        self.bootstrap = bootstrap
        self.holdout_fraction = holdout_fraction
        self.rng = rng
        self._seg_index: dict[str, int] = {}
        self._obs: _Growable | None = None
        self._obs_shape: tuple[int, ...] = ()  # one segment's observations, as given
        self._stacked = False  # _obs holds frames (see _is_frame_stack), not stacks
        self._acts: _Growable | None = None
        self._returns = _Growable((), np.dtype(np.float64))
        self._left = _Growable((), np.dtype(np.int64))
        self._right = _Growable((), np.dtype(np.int64))
        self._mu = _Growable((2,), np.dtype(np.float32))
        self._weights = _Growable((members,), np.dtype(np.float32))
        self.new_obs: list[np.ndarray] = []  # segments' observations not yet in input stats
        self.dropped = 0  # comparisons forgotten by forget_oldest

    def __len__(self) -> int:
        return self._left.size

    @property
    def total(self) -> int:
        """Comparisons ever added, forgotten ones included."""
        return self.dropped + len(self)

    def forget_oldest(self, keep: int) -> None:
        """Keep only the latest ``keep`` comparisons, and drop the segments that only the
        others used (the rest keep their order); memory then stays bounded however long a
        run labels (the paper's Atari runs train on the latest 3,000 of up to 5,500)."""
        n = len(self)
        if n <= keep or self._obs is None or self._acts is None:
            return
        start = n - keep
        left, right = self._left.view(), self._right.view()
        # Segments only forgotten comparisons use go; those of kept comparisons stay, and so
        # do segments no comparison names yet (added ahead of their label).
        stays = np.ones(self._obs.size, dtype=bool)
        stays[left[:start]] = stays[right[:start]] = False
        stays[left[start:]] = stays[right[start:]] = True
        used = np.flatnonzero(stays)  # old segment indices, ascending
        renumber = np.full(self._obs.size, -1, dtype=np.int64)
        renumber[used] = np.arange(len(used))
        self._obs, self._acts = self._obs.take(used), self._acts.take(used)
        self._returns = self._returns.take(used)
        self._seg_index = {sid: int(renumber[i]) for sid, i in self._seg_index.items()
                           if renumber[i] >= 0}
        kept = np.arange(start, n)
        self._left, self._right = self._left.take(kept), self._right.take(kept)
        self._left.data, self._right.data = renumber[self._left.data], renumber[self._right.data]
        self._mu, self._weights = self._mu.take(kept), self._weights.take(kept)
        self.dropped += start

    def has_segment(self, segment_id: str) -> bool:
        return segment_id in self._seg_index

    def add_segment(self, segment_id: str, obs: np.ndarray, acts: np.ndarray,
                    true_return: float | None = None) -> None:
        """Keep a segment's observations and actions (and, for oracle labels, its true return,
        which only the "target" ablation trains on). Adding a known id is a no-op."""
        if segment_id in self._seg_index:
            return
        obs, acts = np.asarray(obs), np.asarray(acts)
        if self._obs is None or self._acts is None:
            self._stacked = _is_frame_stack(obs)
            self._obs_shape = obs.shape
            self._obs = _Growable(_unstack(obs).shape if self._stacked else obs.shape,
                                  obs.dtype)
            self._acts = _Growable(acts.shape, acts.dtype)
        if obs.shape != self._obs_shape or acts.shape != self._acts.data.shape[1:]:
            raise ValueError(
                f"segment {segment_id}: obs {obs.shape} / acts {acts.shape} differ from earlier "
                f"segments' {self._obs_shape} / {self._acts.data.shape[1:]}"
            )
        if self._stacked and not _is_frame_stack(obs):
            self._restack_all()  # a segment of other stacks: keep whole stacks from now on
        self._obs.append(_unstack(obs) if self._stacked else obs)
        self._acts.append(acts)
        self.new_obs.append(obs)
        self._returns.append(np.float64(math.nan if true_return is None else true_return))
        self._seg_index[segment_id] = self._obs.size - 1

    def add_comparison(self, left_id: str, right_id: str, mu: Sequence[float]) -> None:
        mu = validate_mu(mu)
        for side, sid in (("left", left_id), ("right", right_id)):
            if sid not in self._seg_index:
                raise KeyError(f"comparison names unknown {side} segment {sid!r}: add it first")
        if left_id == right_id:
            raise ValueError(f"a comparison needs two different segments, got {left_id!r} twice")
        if self.bootstrap:
            w = self.rng.poisson(1.0, size=self.members)
        else:
            w = (self.rng.random(self.members) >= self.holdout_fraction).astype(np.float32)
        self._append(left_id, right_id, mu, w)

    def _append(self, left_id: str, right_id: str, mu: Sequence[float], w: np.ndarray) -> None:
        self._left.append(np.int64(self._seg_index[left_id]))
        self._right.append(np.int64(self._seg_index[right_id]))
        self._mu.append(np.asarray(mu, dtype=np.float32))
        self._weights.append(np.asarray(w, dtype=np.float32))

    # Views of the stored arrays: index with comparison indices from ``active``.
    def active(self, max_labels: int | None) -> np.ndarray:
        n = len(self)
        start = 0 if max_labels is None else max(0, n - max_labels)
        return np.arange(start, n)

    @property
    def weights(self) -> np.ndarray:  # (n, members)
        return self._weights.view()

    @property
    def mu(self) -> np.ndarray:  # (n, 2)
        return self._mu.view()

    def pair_arrays(self, comp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For comparison indices of any shape ``s``: obs ``(*s, 2, k, ...)``, acts likewise,
        true returns ``(*s, 2)``."""
        assert self._obs is not None and self._acts is not None
        segs = np.stack([self._left.view()[comp], self._right.view()[comp]], axis=-1)
        obs = self._obs.view()[segs]
        if self._stacked:  # (..., k + C - 1, H, W) frames -> (..., k, C, H, W) stacks
            obs = obs[..., self._windows(), :, :]
        return obs, self._acts.view()[segs], self._returns.view()[segs]

    def _windows(self) -> np.ndarray:
        k, c = self._obs_shape[:2]
        return np.arange(k)[:, None] + np.arange(c)[None, :]

    def _restack_all(self) -> None:
        assert self._obs is not None
        frames = self._obs.view()
        full = _Growable(self._obs_shape, frames.dtype)
        for item in frames:
            full.append(item[self._windows()])
        self._obs, self._stacked = full, False

    @property
    def obs_bytes(self) -> int:
        """Memory held by the stored segments' observations."""
        return 0 if self._obs is None else int(self._obs.view().nbytes)

    def state(self) -> dict[str, Any]:
        return {
            "seg_ids": list(self._seg_index),
            "left": self._left.view().copy(),
            "right": self._right.view().copy(),
            "mu": self.mu.copy(),
            "weights": self.weights.copy(),
            "dropped": self.dropped,
        }


class RewardFitter:
    """Trains a :class:`RewardModel`'s members on a growing :class:`ComparisonDataset`, on
    the model's device (each batch crosses there; ``amp`` "bf16" / "fp16": mixed precision
    where that is CUDA)."""

    def __init__(self, model: RewardModel, config: FitConfig | None = None,
                 seed: int = 0, amp: str = "off") -> None:
        self.model = model
        self.config = config or FitConfig()
        self.precision = MixedPrecision(amp, model.device)  # off on the CPU
        self.data = ComparisonDataset(
            model.members, self.config.bootstrap, self.config.holdout_fraction,
            np.random.default_rng(seed),
        )
        self.l2 = np.full(model.members, self.config.l2, dtype=np.float64)
        self.optimizer = torch.optim.Adam(model.nets.parameters(), lr=self.config.lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.rounds = 0
        self.skipped_incomparable = 0
        # Per member, running sums over the evaluation passes: (training loss, training
        # count, validation loss, validation count, validation correct, decided count).
        self.eval_sums = np.zeros((model.members, 6))

    # -- data ---------------------------------------------------------------------------------
    def add_segment(self, segment_id: str, obs: np.ndarray, acts: np.ndarray,
                    true_return: float | None = None) -> None:
        self.data.add_segment(segment_id, obs, acts, true_return)

    def add_comparison(self, left_id: str, right_id: str, mu: Sequence[float] | None) -> bool:
        """Add a labeled pair; ``mu=None`` (incomparable) is dropped, as in the paper.
        Returns whether the comparison entered the data."""
        if mu is None:
            self.skipped_incomparable += 1
            return False
        self.data.add_comparison(left_id, right_id, mu)
        window = self.config.max_labels
        # Forget what is out of the training window now and then, not on every label: a
        # compaction copies every kept segment.
        if window is not None and len(self.data) >= window + max(64, window // 4):
            self.data.forget_oldest(window)
        return True

    # -- losses -------------------------------------------------------------------------------
    def _per_comparison_loss(self, comp: torch.Tensor | np.ndarray, per_member: bool
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """Loss and correctness of each comparison: shape ``(members, b)`` each.

        ``comp`` is ``(members, b)`` indices when ``per_member``, else ``(b,)`` shared."""
        comp_np = np.asarray(comp)
        obs, acts, true_ret = self.data.pair_arrays(comp_np)
        device = self.model.device
        ret = self.model.nets(
            to_device(obs, device), to_device(acts, device), per_member=per_member
        ).sum(dim=-1)  # (members, b, 2)
        mu = to_device(self.data.mu[comp_np], device)  # (members, b, 2) or (b, 2)
        if self.config.objective == "target":
            target = to_device(true_ret, device, torch.float32)
            if torch.isnan(target).any():
                raise ValueError(
                    "the 'target' objective needs true segment returns, which only oracle "
                    "labels carry; this data has comparisons without them"
                )
            loss = (ret - target).pow(2).mean(dim=-1)
        else:
            prob = preference_probability(ret, self.config.random_response)
            loss = -(mu * torch.log(prob)).sum(dim=-1)
        pred_left = ret[..., 0] > ret[..., 1]
        decided = mu[..., 0] != mu[..., 1]
        correct = torch.where(decided, (pred_left == (mu[..., 0] > mu[..., 1])).float(),
                              torch.full_like(loss, math.nan))
        return loss, correct

    # -- training -----------------------------------------------------------------------------
    def train(self, epochs: float = 1.0, minibatches: int | None = None) -> FitStats:
        """Train every member for ``epochs`` passes over its bootstrap sample of the current
        (capped) data, or for ``minibatches`` minibatches of ``batch_size`` comparisons
        where given, then adapt the L2 coefficients from training vs validation loss."""

        active = self.data.active(self.config.max_labels)
        if len(active) == 0:
            raise ValueError("no comparisons to fit: label some pairs first (incomparable "
                             "answers are not trained on)")
        start = time.perf_counter()
        if self.data.new_obs:
            self.model.nets.update_input_stats(torch.as_tensor(np.concatenate(self.data.new_obs)))
            self.data.new_obs.clear()
        weights = torch.as_tensor(self.data.weights[active].T.copy())  # (members, n)
        empty = weights.sum(dim=1) == 0
        weights[empty] = 1.0  # a member whose sample is empty trains on all (tiny data only)
        bs = self.config.batch_size
        steps = max(1, minibatches if minibatches is not None
                    else math.ceil(epochs * len(active) / bs))
        l2 = to_device(torch.as_tensor(self.l2, dtype=torch.float32), self.model.device)
        self.model.nets.train()
        for _ in range(steps):
            pick = torch.multinomial(weights, bs, replacement=True, generator=self.generator)
            with self.precision.autocast():
                loss, _ = self._per_comparison_loss(active[pick.numpy()], per_member=True)
                total = loss.mean(dim=1).sum() + (l2 * self.model.nets.l2_penalty()).sum()
            self.optimizer.zero_grad(set_to_none=True)
            self.precision.backward(total)
            self.precision.step(self.optimizer)
        self.model.nets.eval()
        stats = self._evaluate_members(active, trained=steps * bs)
        stats.steps, stats.seconds = steps, time.perf_counter() - start
        self.rounds += 1
        return stats

    @torch.no_grad()
    def _evaluate_members(self, active: np.ndarray, trained: int) -> FitStats:
        """Training and validation loss per member (no penalty, eval mode) and L2 update.

        The data evaluated on is all of it up to ``2 * eval_max`` comparisons, but a round
        that trained on fewer comparisons (``trained``) than that evaluates a random sample
        of as many: evaluating costs about a third of training per comparison, so it never
        takes most of a round (the Atari CNN's rounds train a minibatch or two). Such
        partial passes add into running sums that decay by the share of the data each
        sampled, so the figures and the L2 rule always rest on about one pass's worth of
        comparisons; a full pass replaces the sums. Every member is evaluated on the same
        sample in one pass, in chunks to bound memory, and each member's figures are read
        off its own training (count > 0) and validation (count 0) comparisons."""
        stats = FitStats(comparisons=len(active), steps=0, seconds=0.0)
        pool = min(len(active), 2 * self.config.eval_max)
        size = min(pool, max(trained, 1))
        sample = active
        if size < len(active):
            rng = np.random.default_rng(self.rounds)
            sample = rng.choice(active, size, replace=False)
        parts = [self._per_comparison_loss(sample[i:i + 256], per_member=False)
                 for i in range(0, len(sample), 256)]
        loss = torch.cat([p[0] for p in parts], dim=1).cpu().double()  # (members, s)
        correct = torch.cat([p[1] for p in parts], dim=1).cpu().double()
        in_train = torch.as_tensor(self.data.weights[sample].T > 0)  # (members, s)
        decided = ~torch.isnan(correct)
        new = torch.stack([
            (loss * in_train).sum(1), in_train.sum(1),
            (loss * ~in_train).sum(1), (~in_train).sum(1),
            torch.where(decided & ~in_train, correct, 0.0).sum(1), (decided & ~in_train).sum(1),
        ], dim=1).numpy()
        self.eval_sums = (1.0 - size / pool) * self.eval_sums + new
        fraction = trained / len(active)
        for m in range(self.model.members):
            t_sum, t_n, v_sum, v_n, c_sum, c_n = self.eval_sums[m]
            train_loss = t_sum / t_n if t_n > 0 else math.nan
            val_loss = v_sum / v_n if v_n > 0 else math.nan
            stats.train_loss.append(train_loss)
            stats.val_loss.append(val_loss)
            stats.val_accuracy.append(c_sum / c_n if c_n > 0 else math.nan)
            if self.config.adaptive_l2:
                self.l2[m] = adapt_l2(self.l2[m], train_loss, val_loss, self.config, fraction)
        stats.l2 = self.l2.tolist()
        return stats

    # -- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything a resume needs except the model's weights (:meth:`RewardModel.get_weights`)
        and the segments' arrays, which the label store already holds durably: the dataset is
        kept as segment ids, pairs, μ and every member's bootstrap counts, so that after a
        resume each member keeps its own training / validation split."""
        return {
            "l2": self.l2.copy(),
            # Deep copies: a background fit round keeps changing these in place.
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "generator": self.generator.get_state(),
            "rng": copy.deepcopy(self.data.rng.bit_generator.state),
            "rounds": self.rounds,
            "skipped_incomparable": self.skipped_incomparable,
            # Segments added since the last fit round, whose observations are not yet in the
            # nets' input statistics (always the most recently added ones).
            "pending_input_stats": len(self.data.new_obs),
            "data": self.data.state(),
            "grad_scaler": self.precision.state_dict(),  # {} unless fp16 on CUDA
            "eval_sums": self.eval_sums.copy(),
        }

    def load_state_dict(self, state: Mapping[str, Any],
                        segment: Callable[[str], tuple[np.ndarray, np.ndarray, float | None]]
                        ) -> None:
        """Restore :meth:`state_dict` onto a fresh fitter of the same configuration whose
        model already holds the checkpoint's weights. ``segment(id)`` gives a stored
        segment's (obs, acts, true return), e.g. from the label store; the comparisons come
        back in their original order with their saved bootstrap counts, not fresh draws."""
        if len(self.data) or self.data._seg_index:
            raise ValueError("load_state_dict needs a fresh fitter; this one already has data")
        data = state["data"]
        seg_ids = list(data["seg_ids"])
        left, right = np.asarray(data["left"]), np.asarray(data["right"])
        mu, weights = np.asarray(data["mu"]), np.asarray(data["weights"], dtype=np.float32)
        n, members = len(left), self.model.members
        if (len(right), len(mu)) != (n, n) or weights.shape != (n, members):
            raise ValueError(f"fitter state is inconsistent: {n} comparisons, {len(mu)} labels "
                             f"and bootstrap counts of shape {weights.shape} for {members} members")
        if n and (max(left.max(), right.max()) >= len(seg_ids) or min(left.min(), right.min()) < 0):
            raise ValueError("fitter state names segments it does not list")
        for sid in seg_ids:
            obs, acts, ret = segment(sid)
            self.data.add_segment(sid, obs, acts, ret)
        for i in range(n):
            self.data._append(seg_ids[left[i]], seg_ids[right[i]], mu[i], weights[i])
        self.data.dropped = int(data.get("dropped", 0))
        pending = min(int(state.get("pending_input_stats", len(seg_ids))), len(seg_ids))
        self.data.new_obs = self.data.new_obs[len(seg_ids) - pending:]
        self.data.rng.bit_generator.state = state["rng"]
        self.l2 = np.asarray(state["l2"], dtype=np.float64).copy()
        self.optimizer.load_state_dict(state["optimizer"])  # onto the model's device
        self.precision.load_state_dict(state.get("grad_scaler"))
        self.generator.set_state(state["generator"])
        self.rounds = int(state["rounds"])
        self.skipped_incomparable = int(state.get("skipped_incomparable", 0))
        if "eval_sums" in state:  # absent from checkpoints before the sized evaluation
            self.eval_sums = np.asarray(state["eval_sums"], dtype=np.float64).copy()


@torch.no_grad()
def preference_accuracy(model: RewardModel, left_obs: np.ndarray, left_acts: np.ndarray,
                        right_obs: np.ndarray, right_acts: np.ndarray,
                        mu: np.ndarray) -> float:
    """Fraction of decided comparisons (μ not a tie) on which r̂ summed over each segment
    prefers the segment the labeler preferred."""
    mu = np.asarray(mu, dtype=np.float64)
    left = model.predict(left_obs, left_acts).sum(axis=-1)
    right = model.predict(right_obs, right_acts).sum(axis=-1)
    decided = mu[:, 0] != mu[:, 1]
    if not decided.any():
        raise ValueError("no decided comparisons (all ties) to measure accuracy on")
    return float(np.mean((left > right)[decided] == (mu[:, 0] > mu[:, 1])[decided]))
