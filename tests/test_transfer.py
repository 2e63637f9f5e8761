"""Labels and reward models that outlive a run: ``prefdist labels export`` writes the format of
docs/labels_format.md (checked here with numpy and json alone), a new run starts from an
export (``init_labels``) or another run's reward model (``init_reward``), and anything that
does not fit is one line naming what differs, with nothing written."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import zipfile
from dataclasses import asdict, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from helpers import metrics_rows

from prefdist.cli import main
from prefdist.core.types import Choice, Segment, SegmentTruth
from prefdist.envs.tasks import make_env, resolve_task
from prefdist.labels.export import read_labels
from prefdist.labels.store import LabelStore
from prefdist.queries.schedule import LabelSchedule
from prefdist.render.clip_store import ClipStore
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.runtime.builder import check_init_sources
from prefdist.runtime.checkpoint import load_checkpoint
from prefdist.runtime.reward_role import RewardModelRole, RewardRoleConfig
from prefdist.runtime.run import Run, RunConfig
from prefdist.runtime.transfer import export_labels, import_into

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SOURCE = RunConfig(task="pendulum", steps=1024, labels=20, pretrain_epochs=3,
                   fit_rounds_per_update=1)
CLIPPED = 2  # segments of the source run given a clip


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny finished run with 20 oracle labels; two of its labeled segments get clips (a
    human-feedback run's RUN_DIR/clips, written as its renderer does)."""
    run_dir = tmp_path_factory.mktemp("src") / "run"
    Run(SOURCE, run_dir).run()
    with LabelStore(run_dir / "labels.sqlite") as store:
        first = store.comparisons()[0]
    with ClipStore(run_dir / "clips") as clips:
        for sid in (first.left_id, first.right_id):
            clips.put(sid, f"webm bytes of {sid}".encode(), width=32, height=24, fps=30.0,
                      frames=30)
    return run_dir


@pytest.fixture(scope="module")
def export(source: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "labels"
    assert main(["labels", "export", str(source), "--out", str(out), "--clips"]) == 0
    return out


def tree(path: Path) -> dict[str, str]:
    """Every file under ``path`` with the SHA-256 of its bytes."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def test_the_export_is_the_documented_format(source: Path, export: Path) -> None:
    # Read as a third party would: json and numpy only.
    manifest = json.loads((export / "labels.json").read_text())
    assert manifest["format"] == "prefdist-labels" and manifest["format_version"] == 1
    for key in ("prefdist_version", "exported_at", "run", "task", "env_id", "segment_length",
                "spaces", "arrays", "segments", "comparisons"):
        assert key in manifest, key
    k = manifest["segment_length"]
    assert manifest["env_id"] == "Pendulum-v1" and k == resolve_task("pendulum").segment_length
    assert manifest["spaces"]["observation"] == {"type": "Box", "shape": [3],
                                                 "dtype": "float32", "low": [-1.0, -1.0, -8.0],
                                                 "high": [1.0, 1.0, 8.0]}
    assert manifest["spaces"]["action"] == {"type": "Box", "shape": [1], "dtype": "float32",
                                            "low": -2.0, "high": 2.0}
    assert manifest["run"]["dir"] == str(source.resolve())
    arrays = np.load(export / manifest["arrays"], allow_pickle=False)
    segments, comparisons = manifest["segments"], manifest["comparisons"]
    n = len(segments)
    assert arrays["obs"].shape == (n, k, 3) and arrays["acts"].shape == (n, k, 1)
    assert arrays["true_rewards"].shape == (n, k)
    assert sorted(arrays.files) == ["acts", "obs", "render_state.state",
                                    "render_state_rows.state", "true_rewards"]
    assert arrays["render_state_rows.state"].tolist() == list(range(n))  # all have it
    row = {seg["id"]: i for i, seg in enumerate(segments)}
    with LabelStore(source / "labels.sqlite") as store:
        stored = store.comparisons()
        # Exactly the labeled segments, bit for bit.
        assert set(row) == {sid for r in stored for sid in (r.left_id, r.right_id)}
        for sid, i in row.items():
            seg = store.get_segment(sid)
            assert arrays["obs"][i].tobytes() == seg.obs.tobytes()
            assert arrays["acts"][i].tobytes() == seg.acts.tobytes()
            assert arrays["true_rewards"][i].tobytes() == seg.truth.rewards.tobytes()
            assert np.array_equal(arrays["render_state.state"][i], seg.truth.render_state["state"])
            assert segments[i]["info"] == dict(seg.info)
    assert len(comparisons) == len(stored) == SOURCE.labels
    names = {1: "left", 2: "right", 3: "tie", 4: "incomparable"}
    for c, r in zip(comparisons, stored, strict=True):
        assert c == {"seq": r.seq, "request_id": r.request_id, "query_id": r.query_id,
                     "left_id": r.left_id, "right_id": r.right_id,
                     "choice": names[int(r.choice)], "mu": list(r.mu) if r.mu else None,
                     "labeler": "oracle", "source": "oracle", "created_at": r.created_at,
                     "imported": False}
    # The clips asked for, as files the manifest names and hashes.
    clipped = [seg for seg in segments if seg["clip"] is not None]
    assert len(clipped) == CLIPPED
    for seg in clipped:
        data = (export / seg["clip"]["file"]).read_bytes()
        assert data == f"webm bytes of {seg['id']}".encode()
        assert seg["clip"]["file"] == f"clips/{seg['id']}.webm"
        assert hashlib.sha256(data).hexdigest() == seg["clip"]["sha256"]
    assert sorted(p.name for p in export.iterdir()) == ["clips", "labels.json", "segments.npz"]
    # The reading example of docs/labels_format.md runs as written.
    doc = (Path(__file__).resolve().parent.parent / "docs" / "labels_format.md").read_text()
    example = re.search(r"## Reading it with numpy and json\n\n```python\n(.*?)```", doc, re.S)
    assert example is not None
    scope: dict[str, object] = {}
    exec(example.group(1).replace("DIR/", f"{export}/"), scope)
    assert scope["p_left"] in (0.0, 0.5, 1.0) and np.shape(scope["left"]) == (k, 3)


def test_a_new_run_starts_from_the_exported_labels_and_the_trained_reward(
        source: Path, export: Path, tmp_path: Path) -> None:
    """init_labels + init_reward: the labels are in the new store as they were (marked
    imported) and fitted on from the first update, which runs on the loaded r̂ without
    pretraining; the schedule asks only for what the imported labels leave."""
    run_dir = tmp_path / "new"
    config = replace(SOURCE, labels=30, seed=1, init_labels=str(export),
                     init_reward=str(source))
    Run(config, run_dir).run()
    first = metrics_rows(run_dir)[0]
    # Loaded as version 1, then one fit round: no pretraining rounds (they would be 3 more).
    assert first["reward_version"] == 2
    assert first["labels"] >= SOURCE.labels and np.isfinite(first["heldout_accuracy"])
    with LabelStore(source / "labels.sqlite") as old, LabelStore(run_dir / "labels.sqlite") as new:
        before, after = old.comparisons(), new.comparisons()
        assert len(after) == config.labels  # 20 imported and 10 asked for: the budget
        for a, b in zip(before, after, strict=False):
            assert replace(a, seq=0) == replace(b, seq=0)
        assert new.imported_seqs() == set(range(1, SOURCE.labels + 1))
        (entry,) = new.imports()
        assert entry["from"] == str(export.resolve()) and entry["count"] == SOURCE.labels
    # Exported again, the imported labels say so.
    again = tmp_path / "again"
    assert main(["labels", "export", str(run_dir), "--out", str(again)]) == 0
    flags = [c["imported"] for c in json.loads((again / "labels.json").read_text())["comparisons"]]
    assert flags == [True] * SOURCE.labels + [False] * (config.labels - SOURCE.labels)


def test_init_reward_loads_the_weights_and_init_labels_count_toward_the_schedule(
        source: Path, export: Path, tmp_path: Path) -> None:
    """Before any fit the new role predicts what the source run's checkpointed model does,
    and already trains on the imported labels; they count as offered queries."""
    config = replace(SOURCE, labels=100, init_labels=str(export), init_reward=str(source))
    task = resolve_task("pendulum")
    init = check_init_sources(config, task)
    assert init is not None and init.label_count == SOURCE.labels and init.reward is not None
    trained = RewardModel(RewardNetSpec(*_spaces(), members=3))
    trained.set_weights(load_checkpoint(source / "checkpoint.pt")["reward"]["model"])
    spec = trained.spec
    schedule = LabelSchedule(budget=100, total_steps=1000, initial_fraction=0.25)
    role = RewardModelRole(spec, RewardRoleConfig(), schedule, str(tmp_path / "l.sqlite"),
                           seed=7, init_labels=str(init.labels), init_weights=init.reward)
    try:
        rng = np.random.default_rng(0)
        obs = rng.uniform(-1, 1, size=(64, 3)).astype(np.float32)
        acts = rng.uniform(-2, 2, size=(64, 1)).astype(np.float32)
        fresh = RewardModel(spec)
        fresh.set_weights(role.weights())
        assert np.array_equal(fresh.predict(obs, acts), trained.predict(obs, acts))
        assert role.weights()["version"] == 1
        assert role.status()["labels"] == SOURCE.labels  # in the fitter before any fit
        # 25 initial labels owed, 20 imported: 5 new queries, on new segments only.
        segments = [Segment(rng.normal(size=(30, 3)).astype(np.float32),
                            rng.normal(size=(30, 1)).astype(np.float32),
                            SegmentTruth(rng.normal(size=30).astype(np.float32)))
                    for _ in range(12)]
        role.add_segments(segments)
        assert role.request_labels(0) == 5
        assert role.fit_round() is not None and np.isfinite(role.status()["heldout_accuracy"])
    finally:
        role.close()


def _spaces() -> tuple[gym.Space, gym.Space]:
    env = make_env(resolve_task("pendulum"))
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def test_an_import_is_all_or_nothing_and_once(export: Path, tmp_path: Path) -> None:
    labels = read_labels(export)
    items = [{"left_id": c.left_id, "right_id": c.right_id, "choice": c.choice,
              "labeler": c.labeler, "source": c.source, "request_id": c.request_id,
              "query_id": c.query_id, "mu": c.mu, "created_at": c.created_at}
             for c in labels.comparisons]
    with LabelStore(tmp_path / "a.sqlite") as store:
        clash = labels.segments[0]
        store.put_segment(Segment(clash.obs + 1, clash.acts, clash.truth, id=clash.id))
        with pytest.raises(ValueError, match="already stored with different content"):
            store.import_labels(labels.segments, items, {"from": "x"})
        assert store.comparison_count() == 0 and store.segment_count() == 1
        assert store.imports() == []
    with LabelStore(tmp_path / "b.sqlite") as store:
        first = store.import_labels(labels.segments, items, {"from": "x"})
        again = store.import_labels(labels.segments, items, {"from": "x"})
        assert first == again and store.comparison_count() == len(items)
        assert len(store.imports()) == 1  # the second stored nothing


def _corrupt_npz(path: Path) -> None:
    """Flip a byte in the middle of obs.npy's compressed data."""
    data = bytearray((path / "segments.npz").read_bytes())
    with zipfile.ZipFile(path / "segments.npz") as zf:
        info = zf.getinfo("obs.npy")
    start = info.header_offset + 30 + len(info.filename) + int.from_bytes(
        data[info.header_offset + 28:info.header_offset + 30], "little")
    data[start + info.compress_size // 2] ^= 0xFF
    (path / "segments.npz").write_bytes(bytes(data))


@pytest.mark.parametrize("case", [
    "wrong-task", "missing", "corrupt-npz", "truncated-npz", "bad-json", "bad-choice",
    "reward-members", "reward-wrong-task", "reward-missing"])
def test_a_start_that_does_not_fit_is_one_line_and_writes_nothing(
        case: str, source: Path, export: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(export, bad)
    preset, changes = "pendulum", [f"init_labels={bad}"]
    expected = {
        "wrong-task": "env 'Pendulum-v1' there, 'InvertedPendulum-v5' here",
        "missing": "no label export at",
        "corrupt-npz": "corrupt",
        "truncated-npz": "not a readable NPZ archive",
        "bad-json": "is not readable JSON",
        "bad-choice": r"comparisons\[3\]\.choice must be one of",
        "reward-members": "ensemble of 3 members, this run 5: pass --set members=3",
        "reward-wrong-task": "env 'Pendulum-v1' there, 'InvertedPendulum-v5' here",
        "reward-missing": "run directory .* does not exist",
    }[case]
    if case == "wrong-task":
        preset = "inverted-pendulum"
    elif case == "missing":
        changes = [f"init_labels={tmp_path / 'nowhere'}"]
    elif case == "corrupt-npz":
        _corrupt_npz(bad)
    elif case == "truncated-npz":
        data = (bad / "segments.npz").read_bytes()
        (bad / "segments.npz").write_bytes(data[:len(data) // 2])
    elif case == "bad-json":
        (bad / "labels.json").write_text((bad / "labels.json").read_text()[:-20])
    elif case == "bad-choice":
        manifest = json.loads((bad / "labels.json").read_text())
        manifest["comparisons"][3]["choice"] = "both"
        (bad / "labels.json").write_text(json.dumps(manifest))
    elif case == "reward-members":
        changes = [f"init_reward={source}", "members=5"]
    elif case == "reward-wrong-task":
        preset, changes = "inverted-pendulum", [f"init_reward={source}"]
    elif case == "reward-missing":
        changes = [f"init_reward={tmp_path / 'nowhere'}"]
    run_dir = tmp_path / "run"
    # Tiny settings all the same, so that a start wrongly let through ends soon.
    argv = ["train", preset, "--steps", "512", "--labels", "20", "--run-dir", str(run_dir),
            "--quiet", "--set", "pretrain_epochs=1", "--set", "fit_rounds_per_update=1"]
    assert main(argv + [a for c in changes for a in ("--set", c)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("prefdist: init_")
    assert re.search(expected, err), err
    assert not run_dir.exists()


def test_bad_exports_are_one_line_and_write_nothing(source: Path, export: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    before = tree(source)
    true_reward = tmp_path / "true-reward"
    true_reward.mkdir()
    (true_reward / "config.json").write_text(json.dumps({"run": {"task": "pendulum"}}))
    no_clips = tmp_path / "no-clips"
    shutil.copytree(source, no_clips, ignore=shutil.ignore_patterns("clips"))
    for argv, message in (
            ([str(tmp_path / "nowhere")], "does not exist"),
            ([str(true_reward)], "has no label store"),
            ([str(source), "--out", str(export)], "already exists"),
            ([str(no_clips), "--out", str(tmp_path / "o"), "--clips"], "has no clips")):
        assert main(["labels", "export", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "nowhere-labels").exists()
    assert tree(source) == before  # exports read the run directory, never write it


def test_every_kind_of_label_and_a_partial_render_state_round_trip(tmp_path: Path) -> None:
    """A store built by hand (as an external agent's segments may be: some without render
    state): ties, soft labels, incomparable answers and a label with no query survive
    export, read-back and import exactly."""
    task = resolve_task("pendulum")
    k, rng = task.segment_length, np.random.default_rng(3)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"run": {"task": "pendulum"},
                                                     "task": asdict(task)}))
    segments = [Segment(rng.normal(size=(k, 3)).astype(np.float32),
                        rng.normal(size=(k, 1)).astype(np.float32),
                        SegmentTruth(rng.normal(size=k).astype(np.float32),
                                     {"state": rng.normal(size=(k, 2))} if i % 2 else {}),
                        info={"worker": i})
                for i in range(5)]
    labels = [(0, 1, Choice.TIE, None), (1, 2, Choice.LEFT, (0.7, 0.3)),
              (2, 3, Choice.INCOMPARABLE, None), (3, 4, Choice.RIGHT, None)]
    with LabelStore(run_dir / "labels.sqlite") as store:
        store.put_segments(segments)
        for n, (a, b, choice, mu) in enumerate(labels):
            store.add_comparison(left_id=segments[a].id, right_id=segments[b].id, choice=choice,
                                 labeler=f"person{n}", source="human", request_id=f"r{n}",
                                 query_id=None if n == 3 else f"q{n}", mu=mu)
        stored = store.comparisons()
    out = tmp_path / "out"
    assert export_labels(run_dir, out)["comparisons"] == len(labels)
    arrays = np.load(out / "segments.npz", allow_pickle=False)
    assert arrays["render_state_rows.state"].tolist() == [1, 3]  # the segments that have it
    back = read_labels(out)
    for seg in segments:
        (got,) = [s for s in back.segments if s.id == seg.id]
        assert got.obs.tobytes() == seg.obs.tobytes() and dict(got.info) == dict(seg.info)
        assert got.truth.render_state.keys() == seg.truth.render_state.keys()
        for key in seg.truth.render_state:
            assert np.array_equal(got.truth.render_state[key], seg.truth.render_state[key])
    with LabelStore(tmp_path / "new.sqlite") as store:
        imported = import_into(store, out / "labels.json")  # the manifest's path works too
        assert [replace(r, seq=0) for r in imported] == [replace(r, seq=0) for r in stored]
        assert [r.mu for r in imported] == [(0.5, 0.5), (0.7, 0.3), None, (0.0, 1.0)]
