"""Clips first: render workers draw with a short GIL switch interval, and the continuous
fitter waits while the clip renderer owes clips (bounded, so it keeps fitting)."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.calls import LocalHandle
from prefdist.core.types import Segment, SegmentTruth
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.render import worker as worker_module
from prefdist.render.clip_store import ClipStore
from prefdist.render.frames import RenderSettings
from prefdist.render.renderer import ClipRenderer
from prefdist.render.worker import DRAWING_SWITCH_INTERVAL, RenderWorker, gil_priority
from prefdist.reward.fitting import FitConfig
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.runtime import continuous_fitter
from prefdist.runtime.continuous_fitter import ContinuousFitter


def test_gil_priority_shortens_the_switch_interval_while_any_block_draws() -> None:
    before = sys.getswitchinterval()
    assert before > DRAWING_SWITCH_INTERVAL  # the interpreter's default, 5 ms
    inside, release = threading.Event(), threading.Event()

    def other() -> None:
        with gil_priority():
            inside.set()
            release.wait(5)

    thread = threading.Thread(target=other)
    with gil_priority():
        assert sys.getswitchinterval() == DRAWING_SWITCH_INTERVAL
        thread.start()
        assert inside.wait(5)
        with gil_priority():  # nested
            assert sys.getswitchinterval() == DRAWING_SWITCH_INTERVAL
    # This thread's blocks are done, the other's is not: still short.
    assert sys.getswitchinterval() == DRAWING_SWITCH_INTERVAL
    release.set()
    thread.join(5)
    assert sys.getswitchinterval() == before
    with pytest.raises(RuntimeError), gil_priority():
        raise RuntimeError("a failed drawing restores it too")
    assert sys.getswitchinterval() == before and worker_module._drawing == 0


def _frames_segment(i: int) -> Segment:
    frames = np.random.default_rng(i).integers(0, 255, size=(4, 24, 32, 3), dtype=np.uint8)
    return Segment(obs=np.zeros((4, 2), np.float32), acts=np.zeros((4, 1), np.float32),
                   truth=SegmentTruth(np.zeros(4, np.float32), {"frames": frames}))


def test_the_renderer_owes_clips_while_it_draws_them(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    labels = LabelStore(tmp_path / "labels.sqlite3")
    queue = QueryQueue(labels)
    clips = ClipStore(tmp_path / "clips")
    renderer = ClipRenderer(labels, clips, None, queue, depth=1, step_rate=10.0,
                            workers=[LocalHandle(RenderWorker(None, RenderSettings(32, 24)))])
    seen: list[tuple[bool, float]] = []
    draw = worker_module.draw_clip

    def observed(*args: Any) -> Any:  # what the renderer and the interpreter say meanwhile
        seen.append((renderer.owes_clips, sys.getswitchinterval()))
        return draw(*args)

    monkeypatch.setattr(worker_module, "draw_clip", observed)
    try:
        queue.offer(_frames_segment(1), _frames_segment(2))
        assert not renderer.owes_clips
        assert renderer.render_pending() == 1
        assert seen == [(True, DRAWING_SWITCH_INTERVAL)] * 2
        assert not renderer.owes_clips and sys.getswitchinterval() > DRAWING_SWITCH_INTERVAL
    finally:
        renderer.close()
        queue.close()
        clips.close()
        labels.close()


def test_the_fitter_waits_while_clips_are_owed_but_not_for_ever(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(continuous_fitter, "MAX_YIELD_SECONDS", 0.4)
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    store = LabelStore(tmp_path / "labels.sqlite3")
    fitter = ContinuousFitter(RewardModel(RewardNetSpec(space, space, members=1), seed=0),
                              FitConfig(), store, seed=0, recent_steps=lambda n: None,
                              norm_steps=0)
    rounds: list[float] = []

    def fit_round(epochs: float = 1.0, minibatches: int | None = None) -> None:
        # no labels fitted: the loop polls every 50 ms
        rounds.append(time.monotonic())

    fitter.fit_round = fit_round  # type: ignore[method-assign]
    fitter._trainable = lambda: 1  # type: ignore[method-assign]  # as if there were labels
    owed = threading.Event()
    fitter.yield_while(owed.is_set)
    try:
        owed.set()
        began = time.monotonic()
        fitter.start(1.0)
        fitter.progress(FitConfig().batch_size)  # a round's credit, never spent by the stub
        time.sleep(1.0)
        # While clips are owed a round starts only once each MAX_YIELD_SECONDS.
        assert rounds and rounds[0] - began >= 0.39
        assert 1 <= len(rounds) <= 3
        owed.clear()
        cleared, count = time.monotonic(), len(rounds)
        time.sleep(0.5)
        assert len(rounds) - count >= 4 and rounds[count] - cleared < 0.15
    finally:
        fitter.stop()
        store.close()
