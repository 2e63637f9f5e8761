"""SegmentRecorder: exact, contiguous, within-episode segments with aligned hidden truth."""

from __future__ import annotations

import numpy as np
import pytest

from prefdist.envs import RENDER_STATE_KEY, TRUE_REWARD_KEY
from prefdist.envs.recorder import SegmentRecorder
from prefdist.envs.tasks import make_env, resolve_task


def feed(rec: SegmentRecorder, env_index: int, start: int, n: int) -> None:
    """n steps whose obs, action, reward and render state all encode the step number."""
    for t in range(start, start + n):
        rec.record(
            env_index,
            np.array([t, env_index], dtype=np.float64),
            np.array([t], dtype=np.float64),
            float(t),
            {"qpos": np.array([t, t], dtype=np.float64)},
        )


def test_segments_are_exactly_k_contiguous_steps_and_drop_the_tail() -> None:
    rec = SegmentRecorder(num_envs=1, segment_length=4)
    feed(rec, 0, 0, 10)  # episode 0: steps 0..9 -> [0..3], [4..7]; 8, 9 dropped
    rec.episode_end(0)
    feed(rec, 0, 100, 5)  # episode 1: [100..103]; 104 dropped
    rec.episode_end(0)
    segs = rec.pop()
    starts = [int(s.obs[0, 0]) for s in segs]
    assert starts == [0, 4, 100]
    for s in segs:
        assert len(s) == 4
        t0 = s.obs[0, 0]
        np.testing.assert_array_equal(s.obs[:, 0], t0 + np.arange(4))
        np.testing.assert_array_equal(s.acts[:, 0], s.obs[:, 0])
        np.testing.assert_array_equal(s.truth.rewards, s.obs[:, 0])
        np.testing.assert_array_equal(s.truth.render_state["qpos"][:, 0], s.obs[:, 0])
    assert [dict(s.info) for s in segs] == [
        {"env_index": 0, "episode": 0, "episode_step": 0},
        {"env_index": 0, "episode": 0, "episode_step": 4},
        {"env_index": 0, "episode": 1, "episode_step": 0},
    ]
    assert rec.pop() == []


def test_segments_never_straddle_an_episode_end() -> None:
    rec = SegmentRecorder(num_envs=1, segment_length=4)
    feed(rec, 0, 0, 3)
    rec.episode_end(0)
    feed(rec, 0, 10, 3)  # 3 + 3 steps, but in two episodes: no segment
    assert rec.pop() == []
    assert rec.pending_steps(0) == 3


def test_envs_are_cut_independently_when_interleaved() -> None:
    rec = SegmentRecorder(num_envs=2, segment_length=3)
    for t in range(7):
        feed(rec, 0, t, 1)
        feed(rec, 1, 50 + t, 1)
    segs = rec.pop()
    assert sorted((int(s.obs[0, 1]), int(s.obs[0, 0])) for s in segs) == [
        (0, 0),
        (0, 3),
        (1, 50),
        (1, 53),
    ]
    for s in segs:
        assert np.all(s.obs[:, 1] == s.info["env_index"])


def test_record_returns_the_completed_segment() -> None:
    rec = SegmentRecorder(num_envs=1, segment_length=2, hold=False)
    assert rec.record(0, [0.0], [0.0], 0.0, {}) is None
    seg = rec.record(0, [1.0], [1.0], 1.0, {})
    assert seg is not None and len(seg) == 2 and seg.truth.render_state == {}
    with pytest.raises(RuntimeError, match="hold=False"):
        rec.pop()


def test_dtypes_and_copies() -> None:
    rec = SegmentRecorder(num_envs=1, segment_length=2)
    frame = np.zeros((4, 4), dtype=np.uint8)
    rec.record(0, frame, 3, 1.5, None)
    frame[:] = 7  # a vector env overwriting its buffer must not change the recording
    rec.record(0, frame, 1, 2.5, None)
    (seg,) = rec.pop()
    assert seg.obs.dtype == np.uint8 and seg.obs[0].max() == 0 and seg.obs[1].min() == 7
    assert seg.acts.dtype == np.int64
    assert seg.truth.rewards.dtype == np.float32
    assert seg.truth.ret == pytest.approx(4.0)
    rec.record(0, np.ones(3), np.ones(2), 0.0, None)
    rec.record(0, np.ones(3), np.ones(2), 0.0, None)
    (seg,) = rec.pop()
    assert seg.obs.dtype == np.float32 and seg.acts.dtype == np.float32


def test_max_segments_per_episode() -> None:
    rec = SegmentRecorder(num_envs=1, segment_length=2, max_segments_per_episode=2)
    feed(rec, 0, 0, 10)
    rec.episode_end(0)
    feed(rec, 0, 20, 2)
    assert [int(s.obs[0, 0]) for s in rec.pop()] == [0, 2, 20]


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="segment_length"):
        SegmentRecorder(num_envs=1, segment_length=0)
    with pytest.raises(ValueError, match="num_envs"):
        SegmentRecorder(num_envs=0, segment_length=2)
    rec = SegmentRecorder(num_envs=2, segment_length=2)
    with pytest.raises(ValueError, match=r"env_index must be in \[0, 2\)"):
        rec.record(2, [0.0], [0.0], 0.0, {})
    rec.record(0, [0.0], [0.0], 0.0, {"qpos": np.zeros(2)})
    with pytest.raises(ValueError, match="render state keys changed"):
        rec.record(0, [0.0], [0.0], 0.0, {})


def test_real_env_truth_is_aligned_with_observations() -> None:
    """Collector-style loop on Hopper: qpos at step t is the env's state when obs_t was seen."""
    spec = resolve_task("hopper", segment_steps=20, episode_steps=70)
    env = make_env(spec, seed=0)
    rec = SegmentRecorder(num_envs=1, segment_length=spec.segment_length)
    seen_qpos, seen_rewards = [], []
    obs, info = env.reset()
    for _ in range(2):  # two episodes: 70 steps -> 3 segments each, 10-step tail dropped
        while True:
            seen_qpos.append(env.unwrapped.data.qpos.copy())
            render = info[RENDER_STATE_KEY]
            act = env.action_space.sample()
            next_obs, reward, terminated, truncated, info = env.step(act)
            assert reward == 0.0
            seen_rewards.append(info[TRUE_REWARD_KEY])
            rec.record(0, obs, act, info[TRUE_REWARD_KEY], render)
            obs = next_obs
            if terminated or truncated:
                rec.episode_end(0)
                obs, info = env.reset()
                break
    segs = rec.pop()
    assert len(segs) == 6
    for seg in segs:
        t0 = seg.info["episode"] * 70 + seg.info["episode_step"]
        qpos = seg.truth.render_state["qpos"]
        assert qpos.shape == (20, 6) and qpos.dtype == np.float64
        np.testing.assert_array_equal(qpos, np.stack(seen_qpos[t0 : t0 + 20]))
        np.testing.assert_allclose(seg.obs[:, :5], qpos[:, 1:], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(seg.truth.rewards, seen_rewards[t0 : t0 + 20], rtol=1e-6)
        assert seg.truth.render_state["qvel"].shape == (20, 6)
