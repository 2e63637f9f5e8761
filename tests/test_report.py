"""The run directory as a user reads it: metrics.jsonl and TensorBoard events written by a
real (tiny) run, ``prefdist report`` PNGs, and ``prefdist eval`` returns and videos."""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from prefdist.cli import main
from prefdist.envs.tasks import make_env, resolve_task
from prefdist.rl.policies import GaussianMlpPolicy
from prefdist.runtime.config import rl_preset_for
from prefdist.runtime.evaluate import CHECKPOINT_FILE, evaluate
from prefdist.runtime.metrics import MetricsLog, read_metrics
from prefdist.runtime.report import PANELS, write_report
from prefdist.runtime.run import Run, RunConfig

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PREFERENCE_KEYS = ("predicted_reward_mean", "labels", "heldout_accuracy", "reward_pearson",
                   "val_train_loss_ratio", "l2")


def write_fresh_checkpoint(run_dir: Path, task_name: str, **overrides: Any) -> dict[str, Any]:
    """A checkpoint.pt in the layout the driver writes, from an untrained policy."""
    task = resolve_task(task_name, **overrides)
    env = make_env(task)
    rl = rl_preset_for(task)
    policy = GaussianMlpPolicy(env.observation_space, env.action_space, rl.hidden_sizes,
                               rl.log_std_init, seed=0)
    env.close()
    weights = policy.get_weights()
    torch.save({"policy": weights}, run_dir / CHECKPOINT_FILE)
    return weights


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("report") / "run"
    Run(RunConfig(task="pendulum", steps=2048, labels=10, pretrain_epochs=2,
                  fit_rounds_per_update=1), path).run()
    if not (path / CHECKPOINT_FILE).exists():  # until the driver checkpoints
        write_fresh_checkpoint(path, "pendulum")
    return path


@pytest.fixture(scope="module")
def video_run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A MuJoCo run directory (config and checkpoint only): MuJoCo renders headless via
    EGL, while Pendulum's renderer needs pygame."""
    path = tmp_path_factory.mktemp("video")
    overrides = {"episode_steps": 15}
    (path / "config.json").write_text(json.dumps(
        {"run": {"task": "inverted-pendulum", "task_overrides": overrides}}))
    write_fresh_checkpoint(path, "inverted-pendulum", **overrides)
    return path


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *fragments: str) -> None:
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("prefdist: "), err
    for fragment in fragments:
        assert fragment in lines[0]


# --- metrics.jsonl and TensorBoard -------------------------------------------------------


def test_metrics_has_one_row_per_update(run_dir: Path) -> None:
    rows = read_metrics(run_dir)
    assert [r["update"] for r in rows] == list(range(1, len(rows) + 1))
    assert rows[-1]["env_steps"] >= 2048
    assert all(a["env_steps"] < b["env_steps"] for a, b in itertools.pairwise(rows))
    for key in ("true_return", "steps_per_second", *PREFERENCE_KEYS):
        assert key in rows[-1]
    assert any(k.startswith("rl/") for k in rows[-1])


def test_tensorboard_events_mirror_numeric_metrics(run_dir: Path) -> None:
    event_accumulator = pytest.importorskip(
        "tensorboard.backend.event_processing.event_accumulator")
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    acc = event_accumulator.EventAccumulator(str(run_dir / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"true_return", "heldout_accuracy", "reward_pearson", "labels"} <= tags
    rows = read_metrics(run_dir)
    for key in ("true_return", "heldout_accuracy", "labels"):
        expected = [(r["env_steps"], r[key]) for r in rows if math.isfinite(r[key])]
        got = [(s.step, s.value) for s in acc.Scalars(key)]
        assert [s for s, _ in got] == [s for s, _ in expected]  # NaN rows left out
        np.testing.assert_allclose([v for _, v in got], [v for _, v in expected], rtol=1e-5)


def test_metrics_log_appends_and_reads_back(tmp_path: Path) -> None:
    with MetricsLog(tmp_path, tensorboard=False) as log:
        log.write({"env_steps": 10, "x": np.float32(0.5), "y": math.nan})
        # Flushed per row: a reader sees it while the run is still going.
        assert read_metrics(tmp_path)[0]["x"] == 0.5
        log.write({"env_steps": 20, "x": 1.0, "y": 2.0})
    rows = read_metrics(tmp_path)
    assert [r["env_steps"] for r in rows] == [10, 20]
    assert math.isnan(rows[0]["y"])
    with (tmp_path / "metrics.jsonl").open("a") as f:
        f.write('{"env_steps": 30, "x"')  # a run killed mid-write
    assert len(read_metrics(tmp_path)) == 2


def test_read_metrics_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_metrics(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match=r"no metrics\.jsonl"):
        read_metrics(tmp_path)
    (tmp_path / "metrics.jsonl").write_text('{"env_steps": 1}\nnot json\n{"env_steps": 2}\n')
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2"):
        read_metrics(tmp_path)


# --- report -------------------------------------------------------------------------------


def test_report_writes_readable_pngs(run_dir: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = cli(["report", str(run_dir), "--out", str(tmp_path)], capsys)
    assert code == 0
    paths = [Path(line) for line in out.split()]
    assert {p.name for p in paths} == {f"{p.key}.png" for p in PANELS} | {"overview.png"}
    for path in paths:
        assert path.parent == tmp_path
        assert path.read_bytes()[:8] == PNG_MAGIC
        assert path.stat().st_size > 10_000
        image = cv2.imread(str(path))
        assert image is not None and image.shape[0] >= 300 and image.shape[1] >= 400
        assert image.std() > 10  # something was drawn on the white canvas


def test_report_skips_preference_panels_for_true_reward_runs(tmp_path: Path) -> None:
    with MetricsLog(tmp_path, tensorboard=False) as log:
        for i in range(1, 6):
            log.write({"update": i, "env_steps": 1000 * i, "true_return": -100.0 + i,
                       "steps_per_second": 900.0})
    paths = write_report(tmp_path)
    assert paths[-1] == tmp_path / "report" / "overview.png"  # default place, overview last
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in paths)
    names = {p.name for p in paths}
    assert names == {"true_return.png", "steps_per_second.png", "overview.png"}


def test_report_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = cli(["report", str(tmp_path / "missing")], capsys)
    assert_one_line_error(code, err, "does not exist")
    code, _, err = cli(["report", str(tmp_path)], capsys)
    assert_one_line_error(code, err, "metrics.jsonl")
    (tmp_path / "metrics.jsonl").write_text("")
    code, _, err = cli(["report", str(tmp_path)], capsys)
    assert_one_line_error(code, err, "no rows")
    assert not (tmp_path / "report").exists()


# --- eval ---------------------------------------------------------------------------------


def test_eval_reports_true_return(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = cli(["eval", str(run_dir), "--episodes", "2", "--seed", "3"], capsys)
    assert code == 0
    line, blob = out.strip().splitlines()
    fields = dict(part.split("=", 1) for part in line.split())
    result = json.loads(blob)
    assert fields["task"] == "pendulum" and fields["episodes"] == "2"
    assert math.isfinite(result["mean_return"])
    assert float(fields["mean_return"]) == pytest.approx(result["mean_return"], abs=1e-3)
    assert result["lengths"] == [200, 200]
    # Pendulum's reward is at most 0 per step and at least about -16.3.
    assert all(-16.3 * 200 <= r <= 0 for r in result["returns"])
    # Deterministic policy, seeded resets: the same numbers again.
    assert evaluate(run_dir, episodes=2, seed=3).returns == result["returns"]
    assert evaluate(run_dir, episodes=2, seed=4).returns != result["returns"]


def test_eval_video_decodes(video_run_dir: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    video = tmp_path / "clips" / "episode.webm"
    code, out, err = cli(["eval", str(video_run_dir), "--episodes", "2", "--video", str(video)],
                         capsys)
    assert code == 0, err
    result = json.loads(out.strip().splitlines()[1])
    assert result["lengths"] == [15, 15] and result["video_frames"] == 16
    assert video.read_bytes()[:4] == b"\x1a\x45\xdf\xa3"  # EBML header: Matroska/WebM
    capture = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    assert len(frames) == 16  # the frame after reset and one per step
    assert frames[0].shape == (240, 320, 3)  # filmed as clips are drawn (their size, camera)
    assert frames[0].std() > 5  # a rendered scene, not a blank frame
    # Filming changes nothing the policy sees: the same episodes as without a video.
    assert evaluate(video_run_dir, episodes=2, seed=0).returns == result["returns"]


def test_eval_video_of_pendulum_renders_headless(
        run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    video = tmp_path / "p.webm"
    code, _, err = cli(["eval", str(run_dir), "--episodes", "1", "--video", str(video)],
                         capsys)
    assert code == 0, err
    capture = cv2.VideoCapture(str(video))
    count = 0
    while capture.read()[0]:
        count += 1
    capture.release()
    assert count == 201  # the frame after reset and one per step


def test_eval_errors(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = cli(["eval", str(tmp_path / "missing")], capsys)
    assert_one_line_error(code, err, "does not exist")
    code, _, err = cli(["eval", str(tmp_path)], capsys)
    assert_one_line_error(code, err, "config.json")
    code, _, err = cli(["eval", str(run_dir), "--episodes", "0"], capsys)
    assert_one_line_error(code, err, "episodes")
    code, _, err = cli(["eval", str(run_dir), "--video", str(tmp_path / "x.mp4")], capsys)
    assert_one_line_error(code, err, ".webm")

    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run_dir / "config.json", bare / "config.json")
    code, _, err = cli(["eval", str(bare)], capsys)
    assert_one_line_error(code, err, "checkpoint.pt")
    (bare / CHECKPOINT_FILE).write_bytes(b"not a checkpoint")
    code, _, err = cli(["eval", str(bare)], capsys)
    assert_one_line_error(code, err, "cannot be read")
    torch.save({"learner": {}}, bare / CHECKPOINT_FILE)
    code, _, err = cli(["eval", str(bare)], capsys)
    assert_one_line_error(code, err, "no policy weights")
    write_fresh_checkpoint(bare, "inverted-pendulum")  # another task's observation size
    code, _, err = cli(["eval", str(bare)], capsys)
    assert_one_line_error(code, err, "does not fit task 'pendulum'")


def test_tensorboard_resume_hides_steps_past_the_checkpoint(tmp_path: Path) -> None:
    event_accumulator = pytest.importorskip(
        "tensorboard.backend.event_processing.event_accumulator")
    with MetricsLog(tmp_path) as log:
        for step in (100, 200, 300):
            log.write({"env_steps": step, "true_return": float(step)})
    # Resumed from a checkpoint at step 200: the dead run's step 300 is redone.
    with MetricsLog(tmp_path, purge_step=201) as log:
        log.write({"env_steps": 300, "true_return": -1.0})
    acc = event_accumulator.EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    assert [(s.step, s.value) for s in acc.Scalars("true_return")] == [
        (100, 100.0), (200, 200.0), (300, -1.0)]


def test_noisy_per_update_figures_are_drawn_as_their_running_mean() -> None:
    from matplotlib.figure import Figure

    from prefdist.runtime.report import Panel, _draw

    rng = np.random.default_rng(0)
    ys = list(-0.02 + 0.05 * rng.standard_normal(3000) + np.linspace(0, 0.01, 3000))
    xs = [80.0 * (i + 1) for i in range(3000)]
    ax = Figure().add_subplot()
    _draw(ax, Panel("true_reward_per_step", "t", "r", smooth_rows=500), xs, ys)
    (line,) = ax.lines
    drawn = np.asarray(line.get_ydata())
    assert len(drawn) == 3000 - 500 + 1 and list(line.get_xdata()) == xs[499:]
    assert np.isclose(drawn[0], np.mean(ys[:500])) and np.isclose(drawn[-1], np.mean(ys[-500:]))
    ax = Figure().add_subplot()  # too few rows to average: drawn as they are
    _draw(ax, Panel("true_reward_per_step", "t", "r", smooth_rows=500), xs[:900], ys[:900])
    assert len(ax.lines[0].get_ydata()) == 900


def _fake_run(path: Path, task: str, feedback: str, rate: float) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"run": {"task": task, "feedback": feedback,
                                                          "labels": 10}}))
    with MetricsLog(path, tensorboard=False) as log:
        for i in range(1, 201):
            log.write({"update": i, "env_steps": 100 * i, "true_reward_per_step": rate})
    return path


def test_comparison_draws_runs_of_one_task_with_the_random_policy(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pref = _fake_run(tmp_path / "pref", "pendulum", "oracle", -1.0)
    base = _fake_run(tmp_path / "base", "pendulum", "true-reward", -0.5)
    code, out, err = cli(["report", str(pref), "--compare", str(base), "--random-steps", "64",
                          "--window-steps", "1000", "--out", str(tmp_path / "out")], capsys)
    assert code == 0, err
    comparison = tmp_path / "out" / "comparison.png"
    assert str(comparison) in out.splitlines()
    assert comparison.read_bytes()[:8] == PNG_MAGIC
    other = _fake_run(tmp_path / "other", "swimmer", "oracle", 0.0)
    code, _, err = cli(["report", str(pref), "--compare", str(other)], capsys)
    assert_one_line_error(code, err, "must share a task", "pendulum", "swimmer")


def test_moving_mean_averages_a_window_of_env_steps() -> None:
    from prefdist.runtime.report import moving_mean

    xs, ys = moving_mean([100, 200, 300, 400, 500], [0, 1, 2, 3, 4], window=200)
    assert xs == [300, 400, 500]  # from the first full window on
    assert ys == [1.5, 2.5, 3.5]  # the steps in (100, 300], (200, 400], (300, 500]


def test_random_policy_reward_per_step_on_atari_counts_the_oracles_reward() -> None:
    from prefdist.runtime.evaluate import random_policy_reward_per_step

    rate = random_policy_reward_per_step(resolve_task("breakout"), 400, envs=2)
    assert -1.0 < rate < 0.0  # random Breakout loses lives (-3 each) faster than it scores
