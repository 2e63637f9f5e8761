"""Clips: headless GL choice, replayed frames, WebM encoding, the clip store, the renderer."""

from __future__ import annotations

import ctypes.util
import hashlib
import os
import time
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.envs import RENDER_STATE_KEY, TRUE_REWARD_KEY
from prefdist.envs.recorder import SegmentRecorder
from prefdist.envs.tasks import resolve_task
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.render import gl
from prefdist.render.clip_store import ClipStore
from prefdist.render.encode import (
    SIDE_BY_SIDE_GAP,
    decode_webm,
    encode_side_by_side,
    encode_webm,
    plan_steps,
    side_by_side,
)
from prefdist.render.frames import (
    FrameRenderer,
    RenderSettings,
    close_render_env,
    fit_frames,
    make_render_env,
)
from prefdist.render.renderer import ClipRenderer

SMALL = RenderSettings(width=160, height=120)
TINY = RenderSettings(width=32, height=24)  # recorded test frames are shown as they are


@pytest.fixture(scope="module")
def gl_choice() -> gl.GLChoice:
    try:
        return gl.ensure_gl()
    except gl.GLUnavailable as e:
        pytest.skip(f"no headless GL here: {e}")


def _clean_environ(**extra: str) -> dict[str, str]:
    """This process's environment without a GL choice (as before anything imported mujoco)."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(extra)
    return env


# -- headless GL -----------------------------------------------------------------------------
def test_fallback_to_osmesa_when_egl_is_broken() -> None:
    # A real breakage: libglvnd finds no EGL vendor library, so no EGL display can be made.
    env = _clean_environ(__EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent/egl_vendor.json")
    if ctypes.util.find_library("OSMesa"):
        choice = gl.select_backend(env)
        assert choice.backend == "osmesa" and choice.source == "probe"
        assert "egl" in choice.failures and choice.software
    else:  # without libosmesa6 neither works, and the error says what to install
        with pytest.raises(gl.GLUnavailable) as err:
            gl.select_backend(env)
        message = str(err.value)
        assert "libosmesa6" in message and "libegl1" in message
        assert "EGL device display" in message  # the EGL probe's own error text
        assert "libOSMesa is not installed" in message


def _fake_probe(working: set[str], calls: list[str]) -> gl.ProbeFn:
    def probe(backend: str, environ: object) -> gl.ProbeResult:
        calls.append(backend)
        if backend in working:
            return gl.ProbeResult(backend, True, f"fake {backend} renderer")
        return gl.ProbeResult(backend, False, f"no {backend} here (fake)")
    return probe


def test_backend_order_and_errors() -> None:
    calls: list[str] = []
    choice = gl.select_backend(_clean_environ(), _fake_probe({"egl", "osmesa"}, calls))
    assert (choice.backend, calls) == ("egl", ["egl"])

    calls.clear()
    choice = gl.select_backend(_clean_environ(), _fake_probe({"osmesa"}, calls))
    assert (choice.backend, calls) == ("osmesa", ["egl", "osmesa"])
    assert choice.failures == {"egl": "no egl here (fake)"}

    with pytest.raises(gl.GLUnavailable) as err:
        gl.select_backend(_clean_environ(), _fake_probe(set(), []))
    message = str(err.value)
    for part in ("no egl here (fake)", "no osmesa here (fake)", "libegl1", "libosmesa6"):
        assert part in message

    # The user's MUJOCO_GL wins: nothing else is tried, even when it fails.
    calls.clear()
    choice = gl.select_backend(_clean_environ(MUJOCO_GL="osmesa"),
                               _fake_probe({"egl", "osmesa"}, calls))
    assert (choice.backend, choice.source, calls) == ("osmesa", "MUJOCO_GL", ["osmesa"])
    with pytest.raises(gl.GLUnavailable, match="MUJOCO_GL=glfw is set"):
        gl.select_backend(_clean_environ(MUJOCO_GL="glfw"), _fake_probe({"egl"}, []))


def test_ensure_gl_probes_once_and_exports_the_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    # ensure_gl sets MUJOCO_GL: setenv first, so that teardown restores the original state
    # (delenv alone records nothing to restore when the variable is unset).
    monkeypatch.setenv("MUJOCO_GL", "unset-by-test")
    monkeypatch.delenv("MUJOCO_GL")
    calls: list[int] = []

    def select() -> gl.GLChoice:
        calls.append(1)
        return gl.GLChoice("osmesa", "probe", "fake")

    monkeypatch.setattr(gl, "select_backend", select)
    gl.reset_cache()
    try:
        assert gl.ensure_gl().backend == "osmesa"
        assert gl.ensure_gl().backend == "osmesa"
        assert calls == [1] and os.environ["MUJOCO_GL"] == "osmesa"

        def fail() -> gl.GLChoice:
            calls.append(1)
            raise gl.GLUnavailable("install libosmesa6")

        monkeypatch.setattr(gl, "select_backend", fail)
        gl.reset_cache()
        for _ in range(2):
            with pytest.raises(gl.GLUnavailable, match="libosmesa6"):
                gl.ensure_gl()
        assert len(calls) == 2  # the failure is cached too
    finally:
        gl.reset_cache()


# -- frames ----------------------------------------------------------------------------------
def _record_live(spec_name: str, steps: int, seed: int, settings: RenderSettings
                 ) -> tuple[Segment, np.ndarray, gym.Env]:
    """A segment of random actions, with the frame of each observation rendered live."""
    import mujoco  # after ensure_gl (the gl_choice fixture)

    spec = resolve_task(spec_name, segment_steps=steps)
    env = make_render_env(spec, settings)
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    base = env.unwrapped
    recorder = SegmentRecorder(1, steps, hold=False)
    live = []
    segment = None
    while segment is None:
        # After mj_step the body poses are those of the state *before* its last integration;
        # a forward pass brings them to qpos, the state the observation (and the recorded
        # render state) describe. It changes no state, so the trajectory is unaffected.
        mujoco.mj_forward(base.model, base.data)
        live.append(env.render())
        act = env.action_space.sample()
        state = info[RENDER_STATE_KEY]
        obs_next, _, _, _, info = env.step(act)
        segment = recorder.record(0, obs, act, info[TRUE_REWARD_KEY], state)
        obs = obs_next
    return segment, np.stack(live), env


def test_stored_segment_rerenders_to_its_live_frames(gl_choice: gl.GLChoice,
                                                     tmp_path: Path) -> None:
    segment, live, live_env = _record_live("half-cheetah", 8, seed=3, settings=SMALL)
    try:
        with LabelStore(tmp_path / "labels.sqlite3") as store:
            store.put_segment(segment)
            stored = store.get_segment(segment.id)
        spec = resolve_task("half-cheetah", segment_steps=8)
        with FrameRenderer(spec, SMALL) as renderer:
            frames = renderer.frames(stored.truth.render_state)
            again = renderer.frames(stored.truth.render_state, steps=[5, 2])
        assert frames.shape == (8, 120, 160, 3) and frames.dtype == np.uint8
        assert live.std() > 10  # a real picture, not a blank buffer
        diff = np.abs(frames.astype(np.int16) - live.astype(np.int16))
        assert diff.max() <= 1, f"replay differs from live frames by up to {diff.max()}"
        np.testing.assert_array_equal(again, frames[[5, 2]])  # the same state, same pixels
        # The segment moved: consecutive frames differ (so the comparison means something).
        assert np.abs(np.diff(frames.astype(np.int16), axis=0)).max() > 50
    finally:
        close_render_env(live_env)


def test_pendulum_frames_from_state() -> None:
    spec = resolve_task("pendulum")
    state = {"state": np.array([[0.0, 0.0], [np.pi / 2, 0.0], [np.pi, 1.0]])}
    with FrameRenderer(spec) as renderer:
        frames = renderer.frames(state)
        np.testing.assert_array_equal(renderer.frames(state, [1]), frames[[1]])
    assert frames.shape == (3, 240, 240, 3)  # 500x500 fitted into the 320x240 box
    assert not np.array_equal(frames[0], frames[2])


def test_recorded_frames_masked_and_fitted() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(1, 255, size=(6, 210, 160, 3), dtype=np.uint8)
    state = {"frames": frames}
    out = FrameRenderer(None, RenderSettings(mask_top_rows=20)).frames(state, [0, 3, 5])
    assert out.shape == (3, 210, 160, 3)  # 2x would not fit 240 rows: shown as recorded
    assert (out[:, :20] == 0).all()
    np.testing.assert_array_equal(out[:, 20:], frames[[0, 3, 5], 20:])
    assert frames[:, :20].min() > 0  # the segment's own frames are untouched
    unmasked = FrameRenderer(None, RenderSettings(width=400, height=500)).frames(state, [1])
    np.testing.assert_array_equal(unmasked[0, ::2, ::2], frames[1])  # 2x nearest
    assert fit_frames(frames[:1], 80, 80).shape == (1, 80, 61, 3)  # shrunk, aspect kept
    with pytest.raises(ValueError, match="cannot be drawn"):
        FrameRenderer(None).frames({"other": frames})


# -- encoding --------------------------------------------------------------------------------
def test_plan_steps_subsamples_to_the_display_rate() -> None:
    steps, fps = plan_steps(188, 125.0, 30.0)  # Hopper: dt 0.008
    assert (steps[:3], len(steps), fps) == ([0, 4, 8], 47, 31.25)
    assert plan_steps(30, 20.0, 30.0) == (list(range(30)), 20.0)  # HalfCheetah: every step
    assert plan_steps(25, None, 30.0) == (list(range(25)), 30.0)


def _moving_square(n: int, w: int = 96, h: int = 64) -> np.ndarray:
    frames = np.full((n, h, w, 3), 60, dtype=np.uint8)
    for i in range(n):
        frames[i, 16:40, 4 + 3 * i:28 + 3 * i] = (250, 200, 40)
    return frames


def test_webm_decodes_with_frames_size_and_fps() -> None:
    frames = _moving_square(12)
    clip = encode_webm(frames, 31.25)
    assert clip.data[:4] == b"\x1a\x45\xdf\xa3"  # EBML: a Matroska/WebM file
    assert (clip.codec, clip.media_type) == ("VP80", 'video/webm; codecs="vp8"')  # the default
    decoded = decode_webm(clip.data)
    assert len(decoded.frames) == clip.frames == 12
    assert (decoded.width, decoded.height) == (clip.width, clip.height) == (96, 64)
    assert decoded.fps == pytest.approx(31.25, rel=1e-3)
    assert np.abs(decoded.frames.astype(float) - frames).mean() < 4

    vp9_clip = encode_webm(frames[:, :63, :95], 20.0, codecs=("VP90",))
    assert (vp9_clip.codec, vp9_clip.media_type) == ("VP90", 'video/webm; codecs="vp9"')
    vp9 = decode_webm(vp9_clip.data)
    assert (vp9.width, vp9.height, len(vp9.frames)) == (96, 64, 12)  # odd size padded
    assert vp9.fps == pytest.approx(20.0)
    assert np.abs(vp9.frames[:, :63, :95].astype(float) - frames[:, :63, :95]).mean() < 4


def test_webm_plays_in_another_decoder_and_writes_files(tmp_path: Path) -> None:
    import cv2

    from prefdist.render.encode import WebmWriter

    frames = _moving_square(15, w=160, h=120)
    path = tmp_path / "sub" / "clip.webm"
    with WebmWriter(path, 15.0, (160, 120)) as writer:  # prefdist eval --video writes so
        for frame in frames:
            writer.write(frame)
    # The same video as encode_webm's (bar the muxer's random segment id).
    np.testing.assert_array_equal(decode_webm(path.read_bytes()).frames,
                                  decode_webm(encode_webm(frames, 15.0).data).frames)
    # OpenCV's own FFmpeg build reads it: frame count, size and rate as written.
    cap = cv2.VideoCapture(str(path))
    try:
        assert cap.isOpened()
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(15.0)
        read = []
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            read.append(bgr[..., ::-1])
    finally:
        cap.release()
    assert np.stack(read).shape == frames.shape
    assert np.abs(np.stack(read).astype(float) - frames).mean() < 4

    with WebmWriter(tmp_path / "odd.webm", 15.0, (95, 63)) as writer:
        writer.write(frames[0, :63, :95])
    odd = decode_webm((tmp_path / "odd.webm").read_bytes())
    assert (odd.width, odd.height, len(odd.frames)) == (96, 64, 1)  # padded, as encode_webm
    with pytest.raises(ValueError, match="codecs must be some of"):
        encode_webm(frames, 15.0, codecs=("H264",))
    with pytest.raises(ValueError, match="bitrate"):
        encode_webm(frames, 15.0, bitrate=0)
    with pytest.raises(ValueError, match="fps"):
        encode_webm(frames, 0.0)
    with WebmWriter(tmp_path / "w.webm", 15.0, (160, 120)) as writer, \
            pytest.raises(ValueError, match="160x120"):
        writer.write(frames[0, :60])
    # A bigger bitrate buys a closer picture: the option reaches the encoder.
    noise = np.random.default_rng(0).integers(0, 255, (6, 64, 96, 3), dtype=np.uint8)
    small, large = (encode_webm(noise, 15.0, bitrate=b) for b in (100_000, 2_000_000))
    assert len(large.data) > 2 * len(small.data)


def test_side_by_side_plays_in_lockstep() -> None:
    left, right = _moving_square(10), _moving_square(6, w=80, h=48)
    both = side_by_side(left, right)
    assert both.shape == (10, 64, 96 + SIDE_BY_SIDE_GAP + 80, 3)
    np.testing.assert_array_equal(both[:, :, :96], left)
    np.testing.assert_array_equal(both[9, 8:56, 96 + SIDE_BY_SIDE_GAP:], right[5])  # held
    decoded = decode_webm(encode_side_by_side(left, right, 20.0).data)
    assert (len(decoded.frames), decoded.width, decoded.height) == (10, 184, 64)


# -- clip store ------------------------------------------------------------------------------
def _put(store: ClipStore, segment_id: str, data: bytes) -> None:
    store.put(segment_id, data, width=32, height=24, fps=20.0, frames=5)


def test_clip_store_round_trip_and_reopen(tmp_path: Path) -> None:
    root = tmp_path / "clips"
    data = os.urandom(3000)
    with ClipStore(root) as store:
        meta = store.put("seg-a", data, width=32, height=24, fps=20.0, frames=5)
        assert meta.clip_id == meta.sha256 == hashlib.sha256(data).hexdigest()
        assert (meta.segment_id, meta.size_bytes, meta.media_type) == ("seg-a", 3000,
                                                                       "video/webm")
        assert store.clip_for("seg-a") == meta and store.clip_for("nope") is None
        assert store.read(meta.clip_id) == (meta, data)
        with pytest.raises(KeyError):
            store.read("0" * 64)
        _put(store, "seg-b", data)  # the same bytes: one file for both
        assert store.total_bytes == 3000
        _put(store, "seg-c", b"other clip")
    with ClipStore(root) as store:
        assert store.clip_for("seg-a") == meta
        assert store.read(meta.clip_id)[1] == data
        assert store.segment_ids() == ["seg-a", "seg-b", "seg-c"]
        c = store.clip_for("seg-c")
        assert c is not None
    # A file deleted behind the store's back, and a stray file: both reconciled on opening.
    (root / c.clip_id[:2] / f"{c.clip_id}.webm").unlink()
    (root / "ab").mkdir(exist_ok=True)
    (root / "ab" / "stray.webm").write_bytes(b"x")
    with ClipStore(root) as store:
        assert store.clip_for("seg-c") is None and "seg-a" in store
        assert not (root / "ab" / "stray.webm").exists()


def test_clip_store_keeps_codec_media_types_and_serves_bare_ones_of_old_stores(
        tmp_path: Path) -> None:
    root = tmp_path / "clips"
    vp9, bare = os.urandom(2000), os.urandom(1000)
    with ClipStore(root) as store:
        new = store.put("seg-new", vp9, width=32, height=24, fps=20.0, frames=5,
                        media_type='video/webm; codecs="vp9"')
        # What a store written before media types named their codec holds.
        old = store.put("seg-old", bare, width=32, height=24, fps=20.0, frames=5,
                        media_type="video/webm")
    # Both are .webm files, and each is served with the type it was stored with.
    assert (root / new.clip_id[:2] / f"{new.clip_id}.webm").read_bytes() == vp9
    assert (root / old.clip_id[:2] / f"{old.clip_id}.webm").read_bytes() == bare
    with ClipStore(root) as store:
        assert store.read(new.clip_id) == (new, vp9)
        assert store.read(old.clip_id) == (old, bare)
        assert store.clip_for("seg-new").media_type == 'video/webm; codecs="vp9"'  # type: ignore[union-attr]
        assert store.clip_for("seg-old").media_type == "video/webm"  # type: ignore[union-attr]


def test_clip_store_detects_corruption(tmp_path: Path) -> None:
    root = tmp_path / "clips"
    dropped: list[list[str]] = []
    with ClipStore(root) as store:
        store.add_listener(dropped.append)
        meta = store.put("seg-a", b"a" * 500, width=32, height=24, fps=20.0, frames=5)
        path = root / meta.clip_id[:2] / f"{meta.clip_id}.webm"
        raw = bytearray(path.read_bytes())
        raw[100] ^= 0x01
        path.write_bytes(bytes(raw))
        with pytest.raises(ValueError, match="corrupt"):
            store.read(meta.clip_id)
        assert store.clip_for("seg-a") is None and dropped == [["seg-a"]]
        assert not path.exists()
        with pytest.raises(KeyError):  # now simply unknown
            store.read(meta.clip_id)
    with ClipStore(root) as store:  # the drop was durable
        assert len(store) == 0


def test_clip_store_prunes_oldest_unneeded_within_max_bytes(tmp_path: Path) -> None:
    with ClipStore(tmp_path / "clips", max_bytes=3500) as store:
        store.set_needed({"s0"})
        for i in range(5):
            _put(store, f"s{i}", bytes([i]) * 1000)
            assert store.total_bytes <= 3500 or i == 0
        # s0 is needed; s1 and s2 were the oldest of the rest.
        assert store.segment_ids() == ["s0", "s3", "s4"]
        assert store.total_bytes == 3000
    with ClipStore(tmp_path / "kept", max_bytes=2500, keep_labeled=True) as store:
        for i in range(2):
            _put(store, f"s{i}", bytes([i]) * 1000)
        store.mark_labeled(["s0"])
        _put(store, "s2", b"\x02" * 1000)
        assert store.segment_ids() == ["s0", "s2"]  # s1 went; labeled s0 is kept
    with ClipStore(tmp_path / "kept", max_bytes=2500, keep_labeled=False) as store:
        _put(store, "s3", b"\x03" * 1000)
        assert store.segment_ids() == ["s2", "s3"]  # labeled clips go first when not kept


# -- the renderer ----------------------------------------------------------------------------
def _frames_segment(i: int, steps: int = 5) -> Segment:
    rng = np.random.default_rng(i)
    frames = rng.integers(0, 255, size=(steps, 24, 32, 3), dtype=np.uint8)
    return Segment(obs=np.zeros((steps, 2), np.float32), acts=np.zeros((steps, 1), np.float32),
                   truth=SegmentTruth(np.full(steps, float(i), np.float32), {"frames": frames}))


Run = tuple[LabelStore, QueryQueue, ClipStore]


@pytest.fixture
def run(tmp_path: Path) -> Iterator[Run]:
    labels = LabelStore(tmp_path / "labels.sqlite3")
    queue = QueryQueue(labels)
    clips = ClipStore(tmp_path / "clips")
    yield labels, queue, clips
    queue.close()
    clips.close()
    labels.close()


def test_renderer_renders_only_offered_queries_up_to_depth(run: Run) -> None:
    labels, queue, clips = run
    segments = [_frames_segment(i) for i in range(10)]
    labels.put_segments(segments[8:])  # stored, but in no query: never rendered
    queries = [queue.offer(segments[2 * i], segments[2 * i + 1]) for i in range(4)]
    renderer = ClipRenderer(labels, clips, None, queue, depth=2, step_rate=10.0,
                            settings=TINY)
    assert renderer.render_pending() == 2
    assert renderer.render_pending() == 0  # two ready ahead already
    assert sorted(clips.segment_ids()) == sorted(s.id for s in segments[:4])
    assert queue.counts(ready_only=True).available == 2
    meta = clips.clip_for(segments[0].id)
    assert meta is not None and (meta.frames, meta.fps, meta.width) == (5, 10.0, 32)

    lease = queue.lease("alice", ready_only=True)
    assert lease is not None and lease.query.id == queries[0].id
    assert renderer.render_pending() == 1  # one more to stay two ahead
    assert queue.get(queries[2].id) is not None and clips.clip_for(segments[5].id) is not None
    queue.submit(queries[0].id, Choice.LEFT, "alice", "req-1", "human")
    renderer.render_pending()
    status = renderer.status()
    assert (status.state, status.clips_rendered, status.queries_ready) == ("idle", 6, 2)

    # A ready query's clip turns out corrupt: it is dropped, the query is unready at once
    # (nobody else is handed it), and it is drawn again and ready before anything new.
    victim = clips.clip_for(segments[4].id)
    assert victim is not None
    path = clips.root / victim.clip_id[:2] / f"{victim.clip_id}.webm"
    path.write_bytes(b"garbage")
    with pytest.raises(ValueError):
        clips.read(victim.clip_id)
    assert clips.clip_for(segments[4].id) is None
    assert queue.counts(ready_only=True).available == 1
    other = queue.lease("bob", ready_only=True)
    assert other is not None and other.query.id != queries[2].id
    queue.release(other.query.id, "bob")
    renderer.render_pending()
    again = clips.clip_for(segments[4].id)
    assert again is not None and clips.read(again.clip_id)[1]
    leased = [queue.lease("carol", ready_only=True) for _ in range(3)]
    assert queries[2].id in {lease.query.id for lease in leased if lease is not None}
    assert not (set(clips.segment_ids()) & {s.id for s in segments[8:]})
    renderer.close()


def test_renderer_skips_a_query_that_cannot_be_drawn(run: Run) -> None:
    labels, queue, clips = run
    blank = Segment(obs=np.zeros((5, 2), np.float32), acts=np.zeros((5, 1), np.float32),
                    truth=SegmentTruth(np.zeros(5, np.float32)))  # no render state
    bad = queue.offer(blank, _frames_segment(1))
    good = queue.offer(_frames_segment(2), _frames_segment(3))
    renderer = ClipRenderer(labels, clips, None, queue, depth=2, settings=TINY)
    for _ in range(4):
        renderer.render_pending()
    status = renderer.status()
    assert (status.queries_ready, status.queries_skipped) == (1, 1)
    assert bad.id in (status.error or "") and "no render state" in (status.error or "")
    lease = queue.lease("carol", ready_only=True)
    assert lease is not None and lease.query.id == good.id
    assert queue.lease("carol", ready_only=True) is None  # the bad one never became ready
    assert renderer.state == "idle"  # one bad query does not stop the renderer


def test_renderer_thread_keeps_up(run: Run) -> None:
    labels, queue, clips = run
    renderer = ClipRenderer(labels, clips, None, queue, depth=3, poll_seconds=0.2,
                            settings=TINY)
    renderer.start()
    try:
        assert renderer.state == "running"
        segments = [_frames_segment(i) for i in range(8)]
        for i in range(4):
            queue.offer(segments[2 * i], segments[2 * i + 1])
        deadline = time.monotonic() + 20
        while queue.counts(ready_only=True).available < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
        assert queue.counts(ready_only=True).available == 3  # depth, not all four
    finally:
        renderer.stop()
    assert renderer.state == "stopped"


def test_renderer_reports_missing_gl_instead_of_crashing(run: Run, monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    labels, queue, clips = run

    def no_gl() -> gl.GLChoice:
        raise gl.GLUnavailable("no headless OpenGL (install libosmesa6)")

    monkeypatch.setattr(gl, "ensure_gl", no_gl)  # where the render worker looks it up
    queue.offer(_frames_segment(0), _frames_segment(1))
    renderer = ClipRenderer(labels, clips, resolve_task("half-cheetah"), queue)
    assert renderer.render_pending() == 0
    renderer.start()  # no thread, no exception
    assert (renderer.state, renderer.available) == ("failed", False)
    assert "libosmesa6" in (renderer.error or "")
    assert renderer.status().state == "failed" and len(clips) == 0
    renderer.close()


def test_renderer_mujoco_clip_end_to_end(gl_choice: gl.GLChoice, run: Run) -> None:
    labels, queue, clips = run
    spec = resolve_task("half-cheetah", segment_steps=6)
    left, _, env_a = _record_live("half-cheetah", 6, seed=1, settings=SMALL)
    right, _, env_b = _record_live("half-cheetah", 6, seed=2, settings=SMALL)
    close_render_env(env_a)
    close_render_env(env_b)
    query = queue.offer(left, right)
    renderer = ClipRenderer(labels, clips, spec, queue, depth=1, settings=SMALL)
    assert renderer.render_pending() == 1
    lease = queue.lease("bob", ready_only=True)
    assert lease is not None and lease.query.id == query.id
    meta = clips.clip_for(left.id)
    assert meta is not None
    decoded = decode_webm(clips.read(meta.clip_id)[1])
    assert (len(decoded.frames), decoded.width, decoded.height) == (6, 160, 120)
    assert decoded.fps == pytest.approx(20.0)  # HalfCheetah's dt is 0.05 s
    assert renderer.status().gl == gl_choice.describe()
    renderer.close()


def test_renderer_draws_on_render_workers_as_on_its_own_thread(run: Run) -> None:
    from prefdist.render.encode import decode_webm
    from prefdist.render.worker import RenderWorker
    from prefdist.runtime.placement import Kind, LocalPlacement

    labels, queue, clips = run
    workers = [LocalPlacement().spawn(Kind.RENDER, RenderWorker, None, TINY) for _ in range(2)]
    renderer = ClipRenderer(labels, clips, None, queue, depth=2, step_rate=10.0,
                            settings=TINY, workers=workers)
    segments = [_frames_segment(i) for i in range(4)]
    for i in range(2):
        queue.offer(segments[2 * i], segments[2 * i + 1])
    assert renderer.render_pending() == 2
    status = renderer.status()
    assert status.clips_rendered == 4 and len(status.workers) == 2
    for seg in segments:
        meta = clips.clip_for(seg.id)
        assert meta is not None
        decoded = decode_webm(clips.read(meta.clip_id)[1])
        assert len(decoded.frames) == 5 and (decoded.width, decoded.height) == (32, 24)
    # A query the workers cannot draw is retried, then skipped, as on the thread.
    blank = Segment(obs=np.zeros((5, 2), np.float32), acts=np.zeros((5, 1), np.float32),
                    truth=SegmentTruth(np.zeros(5, np.float32)))
    queue.offer(blank, _frames_segment(9))
    queue.lease("dan", ready_only=True)
    queue.lease("dan", ready_only=True)
    for _ in range(3):
        renderer.render_pending()
    assert renderer.status().queries_skipped == 1 and renderer.state == "idle"
    renderer.close()
    for w in workers:
        w.ask(RenderWorker.close)


def test_a_corrupt_clip_on_disk_is_refused_withheld_and_drawn_again(run: Run) -> None:
    """Over gRPC: the labeler holding the query gets DATA_LOSS, nobody else is handed the
    query while its clip is gone, and once the renderer has drawn it again it is served
    with bytes matching its checksum."""
    import grpc

    from prefdist.services.auth import Identity, Role, TokenTable, metadata
    from prefdist.services.labeling import LabelingServicer, TaskDescription
    from prefdist.services.server import ServerConfig, ServiceHost
    from prefdist.v1 import labeling_pb2 as pb
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc

    labels, queue, clips = run
    tokens = TokenTable({"a" * 24: Identity("ann", Role.LABELER),
                         "b" * 24: Identity("ben", Role.LABELER)})
    ann, ben = metadata("a" * 24), metadata("b" * 24)
    renderer = ClipRenderer(labels, clips, None, queue, depth=1, step_rate=10.0,
                            settings=TINY)
    host = ServiceHost([LabelingServicer(queue, tokens, TaskDescription("t", "T-v0", ""),
                                         clips)], ServerConfig(listen="127.0.0.1:0"))
    channel = grpc.insecure_channel(host.address)
    stub = pb_grpc.LabelingServiceStub(channel)
    try:
        query = queue.offer(_frames_segment(1), _frames_segment(2))
        renderer.render_pending()
        held = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=ann, timeout=5).query
        assert held.query_id == query.id
        meta = clips.clip_for(query.left_id)
        assert meta is not None
        (clips.root / meta.clip_id[:2] / f"{meta.clip_id}.webm").write_bytes(b"not a clip")
        with pytest.raises(grpc.RpcError) as err:
            list(stub.GetClip(pb.GetClipRequest(clip_id=held.left.clip_id), metadata=ann,
                              timeout=5))
        assert err.value.code() == grpc.StatusCode.DATA_LOSS
        assert "re-rendered" in (err.value.details() or "")
        stub.ReleaseLease(pb.ReleaseLeaseRequest(query_id=held.query_id), metadata=ann,
                          timeout=5)
        assert not stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=ben,
                                   timeout=5).HasField("query")  # withheld meanwhile
        renderer.render_pending()
        again = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=ben, timeout=5).query
        assert again.query_id == query.id
        data = b"".join(m.data for m in stub.GetClip(
            pb.GetClipRequest(clip_id=again.left.clip_id), metadata=ben, timeout=5))
        assert hashlib.sha256(data).hexdigest() == again.left.sha256
    finally:
        channel.close()
        host.stop(grace=0.5)
        renderer.close()


def test_side_by_side_composites_are_drawn_with_the_pair_and_served(run: Run) -> None:
    import grpc

    from prefdist.core.types import pair_key
    from prefdist.render.encode import decode_webm, side_by_side
    from prefdist.services.auth import Identity, Role, TokenTable, metadata
    from prefdist.services.labeling import LabelingServicer, TaskDescription
    from prefdist.services.server import ServerConfig, ServiceHost
    from prefdist.v1 import labeling_pb2 as pb
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc

    labels, queue, clips = run
    left, right = _frames_segment(1), _frames_segment(2, steps=4)
    query = queue.offer(left, right)
    renderer = ClipRenderer(labels, clips, None, queue, depth=1, step_rate=10.0,
                            settings=TINY, side_by_side=True)
    assert renderer.render_pending() == 1
    meta = clips.clip_for(pair_key(left.id, right.id))
    assert meta is not None
    decoded = decode_webm(clips.read(meta.clip_id)[1])
    want = side_by_side(left.truth.render_state["frames"], right.truth.render_state["frames"])
    assert decoded.frames.shape == want.shape  # 5 frames (the shorter holds), both widths
    # Lossy (and these frames are noise, VP8's worst case), but the same picture, frame for
    # frame: far nearer to it than to its frames one step out.
    error = np.abs(decoded.frames.astype(int) - want).mean()
    shifted = np.abs(decoded.frames.astype(int) - np.roll(want, 1, axis=0)).mean()
    assert error < 60 and error < 0.7 * shifted

    tokens = TokenTable({"c" * 24: Identity("cat", Role.LABELER)})
    host = ServiceHost([LabelingServicer(queue, tokens, TaskDescription("t", "T-v0", ""),
                                         clips)], ServerConfig(listen="127.0.0.1:0"))
    channel = grpc.insecure_channel(host.address)
    try:
        stub = pb_grpc.LabelingServiceStub(channel)
        md = metadata("c" * 24)
        q = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md, timeout=5).query
        assert q.query_id == query.id and q.left.clip_id and q.right.clip_id
        assert q.side_by_side.clip_id == meta.clip_id and not q.side_by_side.segment_id
        assert (q.side_by_side.width, q.side_by_side.frames) == (meta.width, 5)
        data = b"".join(m.data for m in stub.GetClip(
            pb.GetClipRequest(clip_id=q.side_by_side.clip_id), metadata=md, timeout=5))
        assert hashlib.sha256(data).hexdigest() == q.side_by_side.sha256
        # A lost composite unreadies the query like a lost clip, and is drawn again.
        (clips.root / meta.clip_id[:2] / f"{meta.clip_id}.webm").write_bytes(b"x")
        with pytest.raises(ValueError):
            clips.read(meta.clip_id)
        stub.ReleaseLease(pb.ReleaseLeaseRequest(query_id=q.query_id), metadata=md, timeout=5)
        assert not stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md,
                                   timeout=5).HasField("query")
        renderer.render_pending()
        assert stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=md,
                               timeout=5).query.side_by_side.clip_id
    finally:
        channel.close()
        host.stop(grace=0.5)
        renderer.close()
