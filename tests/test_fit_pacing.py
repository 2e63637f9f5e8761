"""The continuous fitter's pacing: RL's env steps grant fit_ratio comparisons each, rounds
spend that credit, and there is no fitting without it (continuous_fitter.ContinuousFitter)."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.labels.store import LabelStore
from prefdist.reward.fitting import FitConfig
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.runtime.config import RunConfig, upgrade_settings
from prefdist.runtime.continuous_fitter import ContinuousFitter

BATCH = 16


@pytest.fixture
def paced(tmp_path: Path) -> Iterator[tuple[ContinuousFitter, LabelStore]]:
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    store = LabelStore(tmp_path / "labels.sqlite3")
    model = RewardModel(RewardNetSpec(space, space, members=2), seed=0)
    fitter = ContinuousFitter(model, FitConfig(batch_size=BATCH), store, seed=0,
                              recent_steps=lambda n: None, norm_steps=0)
    try:
        yield fitter, store
    finally:
        fitter.stop()
        store.close()


def _label(fitter: ContinuousFitter, store: LabelStore, rng: np.random.Generator,
           n: int) -> None:
    """``n`` stored labels, each handed to the fitter as the queue would."""
    segments = [Segment(obs=rng.normal(size=(5, 2)).astype(np.float32),
                        acts=rng.normal(size=(5, 2)).astype(np.float32),
                        truth=SegmentTruth(rng.normal(size=5).astype(np.float32)))
                for _ in range(2 * n)]
    store.put_segments(segments)
    for record, _ in store.add_comparisons([
            {"left_id": left.id, "right_id": right.id, "choice": Choice.LEFT,
             "labeler": "test", "source": "test", "request_id": uuid.uuid4().hex}
            for left, right in zip(segments[::2], segments[1::2], strict=True)]):
        fitter.on_label(record)


def _settled(fitter: ContinuousFitter, timeout: float = 10.0) -> None:
    """Wait until the credit left is under a minibatch (the round spending it has ended)."""
    deadline = time.monotonic() + timeout
    while fitter.credit >= BATCH:
        assert time.monotonic() < deadline, f"credit {fitter.credit} left unspent"
        time.sleep(0.005)


def test_n_steps_at_ratio_r_fit_n_times_r_comparisons(paced: tuple) -> None:
    fitter, store = paced
    _label(fitter, store, np.random.default_rng(0), 64)
    fitter.progress(5_000)  # before start: no credit
    fitter.start(0.5, env_steps=5_000)
    steps = 5_000
    for _ in range(6):  # 100 steps a report: 50 comparisons, under the bank's one epoch
        steps += 100
        fitter.progress(steps)
        _settled(fitter)
    granted = 0.5 * (steps - 5_000)  # 300
    assert fitter.fitted == BATCH * int(granted // BATCH)  # all but a part-minibatch
    assert fitter.fitted <= granted < fitter.fitted + BATCH
    assert fitter.credit == pytest.approx(granted - fitter.fitted)
    assert fitter.figures()["fit_comparisons"] == fitter.fitted
    assert fitter.model.version == fitter.fitter.rounds >= 1


def test_no_fitting_without_credit(paced: tuple) -> None:
    fitter, store = paced
    _label(fitter, store, np.random.default_rng(1), 50)
    fitter.start(0.1, env_steps=1_000)
    fitter.progress(1_000)  # no new steps
    fitter.progress(1_000 + BATCH * 10 - 1)  # a part-minibatch of credit
    fitter.progress(500)  # steps never go back
    time.sleep(0.3)
    assert fitter.fitted == 0 and fitter.model.version == 0
    assert fitter.credit == pytest.approx(BATCH - 0.1)
    fitter.progress(1_000 + BATCH * 10)
    _settled(fitter)
    assert fitter.fitted == BATCH and fitter.model.version == 1
    with pytest.raises(ValueError, match="fit_ratio"):
        ContinuousFitter.start(fitter, 0.0)
    with pytest.raises(ValueError, match="fit_ratio"):
        RunConfig(fit_ratio=-1)


def test_credit_earned_without_labels_is_capped_not_banked(paced: tuple) -> None:
    fitter, store = paced
    fitter.start(0.1)
    fitter.progress(100_000)  # 10,000 comparisons' worth, and nothing to fit
    time.sleep(0.1)
    assert fitter.fitted == 0 and fitter.credit == BATCH  # a minibatch at most
    _label(fitter, store, np.random.default_rng(2), 40)  # the labels come late
    _settled(fitter)
    assert fitter.fitted == BATCH
    fitter.progress(200_000)  # a burst: banked up to one pass over the 40 labels
    held = threading.Event()

    def select() -> None:  # query selection waits on the fitter's lock meanwhile
        with fitter.holding_model():
            held.set()

    threading.Thread(target=select).start()
    assert held.wait(2.0)
    _settled(fitter)
    assert fitter.fitted == BATCH + 32  # 40 of credit: two minibatches, 8 left


def test_stop_ends_a_fitter_waiting_for_credit(paced: tuple) -> None:
    fitter, store = paced
    _label(fitter, store, np.random.default_rng(3), 20)
    fitter.start(0.1)
    time.sleep(0.05)
    began = time.monotonic()
    fitter.stop()
    assert time.monotonic() - began < 1.0
    fitter.progress(1_000_000)
    time.sleep(0.1)
    assert fitter.fitted == 0
    fitter.stop()  # twice is fine


def test_a_stored_duty_cycle_override_is_dropped_on_resume() -> None:
    """Run directories written before the pacing overrode task.fit_duty_cycle (the Atari
    runs in docs/atari.md): they still resume."""
    stored = {"task": "qbert", "task_overrides": {"fit_duty_cycle": 0.4, "fit_batch_size": 16}}
    assert upgrade_settings(stored)["task_overrides"] == {"fit_batch_size": 16}
