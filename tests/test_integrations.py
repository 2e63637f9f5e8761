"""The client side of "bring your own RL": ExperienceClient, PreferenceEnv and the SB3
PreferenceVecEnv against the real ExperienceServicer and RewardModelServicer, over real
gRPC on 127.0.0.1 (one ServiceHost, the ledger in tmp_path)."""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from fakes import IdentityOnly

from prefdist.core.types import Segment
from prefdist.envs import RENDER_STATE_KEY
from prefdist.envs.tasks import resolve_task
from prefdist.integrations import PreferenceEnv
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.runtime.builder import experience_settings
from prefdist.runtime.config import RunConfig
from prefdist.runtime.run_dir import RunDir
from prefdist.services.auth import Identity, Role, TokenTable
from prefdist.services.client import ENV_REWARD_KEY, VERSION_KEY
from prefdist.services.experience import ChunkLedger, ExperienceServicer
from prefdist.services.experience_client import ExperienceClient
from prefdist.services.reward_model import PublishedModel, RewardModelServicer
from prefdist.services.server import MAX_MESSAGE_BYTES, ServerConfig, ServiceHost

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # r̂ per step on a busy machine

AGENT = "integrations-test-agent-0123456789"
ORACLE = "integrations-test-oracle-012345678"
K = 30  # pendulum's segment length
FAST = {"backoff": (0.05, 0.2), "wait": 10.0}


def pendulum_model(version: int) -> RewardModel:
    env = gym.make("Pendulum-v1")
    model = RewardModel(RewardNetSpec(env.observation_space, env.action_space), seed=version)
    rng = np.random.default_rng(version)
    model.update_normalisation(rng.normal(size=(64, 3)).astype(np.float32),
                               rng.uniform(-2, 2, size=(64, 1)).astype(np.float32))
    model.version = version
    return model


@dataclass
class Run:
    """A serving run's services on one port, as external agents see them (the labeling
    service only says who is calling)."""

    ledger_path: Path
    feedback: str = "oracle"
    task: str = "pendulum"
    port: int = 0
    total_steps: int | None = None  # the run's step budget (prefdist serve's --steps)
    hold: threading.Event = field(default_factory=threading.Event)  # set: chunks go in
    stored: list[Segment] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.hold.set()
        config = RunConfig(task=self.task, feedback=self.feedback)
        self.settings = experience_settings(config, resolve_task(self.task),
                                            RunDir(self.ledger_path.parent), MAX_MESSAGE_BYTES)
        self.published = PublishedModel(pendulum_model(1).spec)
        self.start()

    def _add(self, segments: list[Segment]) -> None:
        self.hold.wait()
        self.stored.extend(segments)

    def start(self) -> None:
        table = TokenTable({AGENT: Identity("agent", Role.AGENT),
                            ORACLE: Identity("oracle", Role.ORACLE)})
        self.ledger = ChunkLedger(self.ledger_path)
        self.experience = ExperienceServicer(self.settings.spec, self.ledger, self._add, table,
                                             version=lambda: self.published.version,
                                             total_steps=self.total_steps)
        self.host = ServiceHost([self.experience, RewardModelServicer(self.published, table),
                                 IdentityOnly(table)],
                                ServerConfig(listen=f"127.0.0.1:{self.port}", reflection=False,
                                             grace_seconds=0.1))
        self.port = self.host.port

    def stop(self) -> None:
        self.hold.set()
        self.host.stop(grace=0)
        self.ledger.close()

    @property
    def address(self) -> str:
        return self.host.address

    def publish(self, version: int) -> RewardModel:
        model = pendulum_model(version)
        assert self.published.publish(model.get_weights(), labels=10, heldout_accuracy=0.7)
        return model

    def steps_in_ledger(self) -> int:
        with ChunkLedger(self.ledger_path) as ledger:
            return ledger.env_steps


@pytest.fixture
def run(tmp_path: Path) -> Iterator[Run]:
    r = Run(tmp_path / "experience.sqlite")
    yield r
    r.stop()


def wait_until(predicate, timeout: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_env_records_segments_and_scores_with_the_replica(run: Run) -> None:
    env = PreferenceEnv(gym.make("Pendulum-v1"), run.address, ORACLE, **FAST)
    assert env.feedback.send_true_reward  # the run's oracle judges by them
    rng = np.random.default_rng(0)
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = []  # obs, act, state, r
    obs, _ = env.reset(seed=1)
    state = np.array(env.unwrapped.state)
    for t in range(200 + 45):  # a full episode (6 segments and a 20-step tail), then 45 steps
        action = rng.uniform(-3, 3, size=1).astype(np.float32)  # beyond the bounds: clipped
        next_obs, reward, terminated, truncated, info = env.step(action)
        assert (reward, info[VERSION_KEY]) == (0.0, 0)  # no weights yet
        seen.append((obs, np.clip(action, -2, 2), state, info[ENV_REWARD_KEY]))
        obs, state = next_obs, np.array(env.unwrapped.state)
        if terminated or truncated:
            assert t == 199
            obs, _ = env.reset()
            state = np.array(env.unwrapped.state)
    env.close()
    assert env.stats.acked == env.stats.sent and env.stats.dropped == 0
    stored = sorted(run.stored, key=lambda s: (s.info["episode_id"] != run.stored[0]
                                               .info["episode_id"], s.info["start_step"]))
    assert [s.info["start_step"] for s in stored] == [0, 30, 60, 90, 120, 150, 0]
    assert len({s.info["episode_id"] for s in stored}) == 2
    starts = [0, 30, 60, 90, 120, 150, 200]
    for segment, start in zip(stored, starts, strict=True):
        steps = seen[start:start + K]
        np.testing.assert_allclose(segment.obs, [s[0] for s in steps], rtol=1e-6)
        np.testing.assert_allclose(segment.acts, [s[1] for s in steps])
        np.testing.assert_allclose(segment.truth.render_state["state"], [s[2] for s in steps])
        np.testing.assert_allclose(segment.truth.rewards, [s[3] for s in steps], rtol=1e-5)
    assert run.steps_in_ledger() == 245  # the tail's and the open segment's steps too


def test_atari_frames_are_taken_from_the_envs_infos(tmp_path: Path) -> None:
    """An Atari run's clips are drawn from recorded frames: the wrapper sends the
    preprocessed frames prefdist's env puts in its infos (what the run's own workers record),
    which the run then draws as a clip."""
    from prefdist.envs.tasks import make_env
    from prefdist.render.frames import FrameRenderer

    run = Run(tmp_path / "experience.sqlite", task="pong")
    try:
        assert [k.key for k in run.settings.spec.render_state] == ["frames"]
        env = PreferenceEnv(make_env(resolve_task("pong")), run.address, ORACLE, **FAST)
        _, info = env.reset(seed=3)
        frames = [info[RENDER_STATE_KEY]["frames"]]
        for _ in range(2 * 25):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            frames.append(info[RENDER_STATE_KEY]["frames"])
            assert not (terminated or truncated)
        env.close()
    finally:
        run.stop()
    assert [s.info["start_step"] for s in run.stored] == [0, 25]
    for segment in run.stored:
        start = segment.info["start_step"]
        recorded = segment.truth.render_state["frames"]
        assert recorded.shape == (25, 84, 84) and recorded.dtype == np.uint8
        np.testing.assert_array_equal(recorded, frames[start:start + 25])
    clip = FrameRenderer(None).frames(run.stored[1].truth.render_state)
    assert clip.shape[0] == 25 and clip.shape[-1] == 3 and clip.std() > 0


def test_env_rewards_follow_the_weight_stream(tmp_path: Path) -> None:
    run = Run(tmp_path / "experience.sqlite", feedback="human")
    run.publish(1)
    env = PreferenceEnv(gym.make("Pendulum-v1"), run.address, AGENT, **FAST)
    assert not env.feedback.send_true_reward  # an agent's token sends none
    env.feedback.reward.wait_for(1, 10)
    obs, _ = env.reset(seed=2)
    action = np.array([0.5], np.float32)
    _, reward, _, _, info = env.step(action)
    model = run.publish(2)
    env.feedback.reward.wait_for(2, 10)
    obs, _ = env.reset(seed=3)
    _, reward, _, _, info = env.step(action)
    assert info[VERSION_KEY] == 2
    assert reward == pytest.approx(float(model.predict(obs[None], action[None])[0]), rel=1e-5)
    env.close()
    run.stop()


def test_reward_hold_takes_new_weights_up_every_n_steps(run: Run) -> None:
    env = PreferenceEnv(gym.make("Pendulum-v1"), run.address, ORACLE, reward_hold=4, **FAST)
    env.reset(seed=0)
    versions = []
    for t in range(10):
        if t == 1:
            run.publish(1)
            env.feedback.reward.wait_for(1, 10)
        if t == 2:
            run.publish(2)
            env.feedback.reward.wait_for(2, 10)
        versions.append(env.step(env.action_space.sample())[4][VERSION_KEY])
    env.close()
    # The first weights at once; then a newer version only at steps 4, 8, ...
    assert versions == [0, 1, 1, 1, 2, 2, 2, 2, 2, 2]


def test_true_rewards_need_an_oracle_token(run: Run) -> None:
    with pytest.raises(ValueError, match="only an oracle-role token may send them"):
        PreferenceEnv(gym.make("Pendulum-v1"), run.address, AGENT, **FAST)
    with pytest.raises(ValueError, match="synthetic oracle, which needs true rewards"):
        PreferenceEnv(gym.make("Pendulum-v1"), run.address, ORACLE, send_true_reward=False,
                      **FAST)
    with pytest.raises(ValueError, match="Pendulum-v1"):
        PreferenceEnv(gym.make("MountainCarContinuous-v0"), run.address, ORACLE, **FAST)


def test_step_never_waits_for_the_service(run: Run) -> None:
    """The server takes nothing in: the chunks in flight fill up, then the local queue,
    whose oldest segments go; stepping stays fast. Once the server takes chunks again every
    step taken is counted, the dropped segments' included."""
    run.hold.clear()
    env = PreferenceEnv(gym.make("Pendulum-v1"), run.address, ORACLE, queue_segments=4,
                        **FAST)
    env.reset(seed=0)
    started = time.monotonic()
    for _ in range(3000):  # 100 segments: 4 chunks in flight, 4 queued, the rest dropped
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    elapsed = time.monotonic() - started
    stats = env.stats
    assert stats.dropped > 0 and stats.acked == 0
    assert elapsed < 15, f"3000 steps took {elapsed:.1f} s"
    run.hold.set()
    env.close()
    assert env.stats.acked == env.stats.sent
    assert run.steps_in_ledger() == 3000
    assert len(run.stored) + env.stats.dropped == 3000 // 200 * 6


def test_a_killed_service_is_reconnected_and_nothing_is_stored_twice(
        run: Run, caplog: pytest.LogCaptureFixture) -> None:
    run.publish(1)
    env = PreferenceEnv(gym.make("Pendulum-v1"), run.address, ORACLE, **FAST)
    env.feedback.reward.wait_for(1, 10)
    env.reset(seed=0)
    before: list[Segment] = []
    steps = 0

    def step(n: int) -> None:
        nonlocal steps
        for _ in range(n):
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert info[VERSION_KEY] == 1 and reward != 0.0  # the last weights, throughout
            steps += 1
            if terminated or truncated:
                env.reset()

    step(600)
    wait_until(lambda: env.stats.acked >= 1)
    # Mid-stream, and at the worst moment: a chunk is in the ledger but not answered.
    run.hold.clear()
    step(60)
    wait_until(lambda: run.ledger.chunks > env.stats.acked)
    with caplog.at_level(logging.WARNING, logger="prefdist.services.experience_client"):
        run.host.stop(grace=0)  # killed: the chunks in flight are never answered
        before = run.stored  # (the one being taken in lands here)
        run.stop()
        step(900)  # the service is down: stepping goes on
        run.stored = []
        run.start()  # the same port and ledger
        step(300)
        env.close()
    assert env.stats.reconnects >= 1 and env.stats.refused == env.stats.dropped == 0
    assert env.stats.duplicates >= 1  # the stored, unanswered chunk was sent again
    broke = [r for r in caplog.records if "broke" in r.getMessage()]
    assert 1 <= len(broke) <= 2, [r.getMessage() for r in broke]  # once per outage
    keys = [(s.info["episode_id"], s.info["start_step"]) for s in before + run.stored]
    expected = steps // 200 * 6 + steps % 200 // K  # every segment, each once
    assert len(keys) == len(set(keys)) == expected
    assert run.steps_in_ledger() == steps


def test_a_refused_chunk_is_dropped_and_streaming_goes_on(
        run: Run, caplog: pytest.LogCaptureFixture) -> None:
    client = ExperienceClient(run.address, ORACLE, flush_seconds=0.05, **FAST)
    rng = np.random.default_rng(0)

    def put(actions: np.ndarray) -> None:
        client.put(client.new_id("e"), 0, rng.normal(size=(K, 3)), actions,
                   {"state": rng.normal(size=(K, 2))}, np.zeros(K))
        assert client.flush(10) or client.stats().refused

    with caplog.at_level(logging.ERROR, logger="prefdist.services.experience_client"):
        put(np.full((K, 1), 5.0))  # outside the action space: the server refuses the chunk
        wait_until(lambda: client.stats().refused == 1)
        put(np.zeros((K, 1)))
    client.close()
    assert len(run.stored) == 1 and client.stats().refused == 1
    assert any("segments[0].actions" in r.getMessage() for r in caplog.records)


def test_a_finished_run_takes_no_more_and_stepping_goes_on(tmp_path: Path) -> None:
    run = Run(tmp_path / "experience.sqlite", total_steps=400)
    env = PreferenceEnv(gym.make("Pendulum-v1"), run.address, ORACLE, **FAST)
    env.reset(seed=0)
    for t in range(1200):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
        if t == 399:
            assert env.feedback.experience.flush(10)
            wait_until(lambda: env.stats.finished)
    started = time.monotonic()
    env.close()
    assert time.monotonic() - started < 2  # nothing left to wait for
    assert env.stats.finished and env.stats.reconnects == 0
    assert run.steps_in_ledger() == 400 and len(run.stored) == 12
    run.stop()


def test_the_package_imports_without_sb3(monkeypatch: pytest.MonkeyPatch) -> None:
    import prefdist.integrations as integrations

    monkeypatch.delitem(sys.modules, "prefdist.integrations.sb3", raising=False)
    for name in [m for m in sys.modules if m.split(".")[0] == "stable_baselines3"] + [
            "stable_baselines3"]:
        monkeypatch.setitem(sys.modules, name, None)  # importing it fails
    with pytest.raises(ImportError, match=r"prefdist\[sb3\]"):
        integrations.PreferenceVecEnv  # noqa: B018


def _render_state_pendulum() -> gym.Env:
    """A SubprocVecEnv's env (module level: pickled into the env's process)."""
    from prefdist.integrations import RenderStateInfo

    return RenderStateInfo(gym.make("Pendulum-v1"))


@pytest.mark.parametrize("state_from", ["envs", "infos"])
def test_vec_env_handles_auto_reset_and_batches_rewards(run: Run, state_from: str) -> None:
    """Render state read from the sub-envs (DummyVecEnv), or from their infos where the envs
    run in other processes (a real SubprocVecEnv with RenderStateInfo), where after an
    auto-reset it comes from the reset's info."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from prefdist.integrations import PreferenceVecEnv

    if state_from == "infos":  # real env processes (forkserver, SB3's default here)
        venv = PreferenceVecEnv(SubprocVecEnv([_render_state_pendulum] * 2), run.address,
                                ORACLE, **FAST)
        assert venv._envs is None
    else:
        venv = PreferenceVecEnv(DummyVecEnv([lambda: gym.make("Pendulum-v1")] * 2),
                                run.address, ORACLE, **FAST)
    venv.seed(4)
    obs = venv.reset()
    firsts = [obs.copy()]
    for t in range(230):
        actions = np.random.default_rng(t).uniform(-2, 2, size=(2, 1)).astype(np.float32)
        obs, rewards, dones, infos = venv.step(actions)
        assert rewards.shape == (2,) and all(i[VERSION_KEY] == 0 for i in infos)
        if t == 199:
            assert dones.all() and "terminal_observation" in infos[0]
            firsts.append(obs.copy())
    model = run.publish(1)
    venv.feedback.reward.wait_for(1, 10)
    actions = np.array([[0.3], [-1.0]], np.float32)
    before = obs.copy()
    _, rewards, _, infos = venv.step(actions)
    np.testing.assert_allclose(rewards, model.predict(before, actions), rtol=1e-5)
    assert [i[VERSION_KEY] for i in infos] == [1, 1]
    venv.close()
    assert len(run.stored) == 2 * 7  # each env: 6 segments of episode 1, 1 of episode 2
    assert len({s.info["episode_id"] for s in run.stored}) == 4
    # An episode's first segment starts at its reset's observation (after the auto-reset
    # too, not at the terminal observation).
    starts = sorted(s.obs[0].tolist() for s in run.stored if s.info["start_step"] == 0)
    assert starts == sorted(f[i].tolist() for f in firsts for i in range(2))
    for segment in run.stored:  # each step's render state (θ, θ') is its observation's
        theta, speed = segment.truth.render_state["state"].T
        np.testing.assert_allclose(np.cos(theta), segment.obs[:, 0], atol=1e-5)
        np.testing.assert_allclose(np.sin(theta), segment.obs[:, 1], atol=1e-5)
        np.testing.assert_allclose(speed, segment.obs[:, 2], atol=1e-5)
    assert run.steps_in_ledger() == 2 * 231


def test_join_run_reads_the_run_directory_and_names_what_is_missing(tmp_path: Path) -> None:
    import json
    import subprocess

    from prefdist.integrations import runs
    from prefdist.integrations.runs import join_run
    from prefdist.runtime import run_dir

    assert (runs.SERVICES_FILE, runs.TOKENS_FILE) == (run_dir.SERVICES_FILE,
                                                      run_dir.TOKENS_FILE)

    with pytest.raises(RuntimeError, match=r"no run serves from .* no services.json"):
        join_run(tmp_path, timeout=0.2)
    exited = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    exited.wait()
    with pytest.raises(RuntimeError, match="exited with status 3 before serving"):
        join_run(tmp_path, timeout=30, process=exited)
    (tmp_path / "services.json").write_text(json.dumps({"address": "127.0.0.1:5"}))
    (tmp_path / "tokens.json").write_text(json.dumps({"tokens": [
        {"token": "a" * 32, "labeler": "agent", "role": "agent"}]}))
    assert join_run(tmp_path, role="agent").token == "a" * 32
    assert join_run(tmp_path, role="agent").address == "127.0.0.1:5"
    with pytest.raises(RuntimeError, match=r"no 'oracle' token \(it has \['agent'\]\)"):
        join_run(tmp_path)
