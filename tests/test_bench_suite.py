"""tools/bench/suite.py without training: its run plan, the skipping and resuming of runs
(with a fake run function, and with a fake ``python`` standing in for the CLI), stopping
its children on a signal, and the report generator on made-up results."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench" / "suite.py"
_spec = importlib.util.spec_from_file_location("bench_suite", TOOL)
assert _spec is not None and _spec.loader is not None
suite = importlib.util.module_from_spec(_spec)
sys.modules["bench_suite"] = suite
_spec.loader.exec_module(suite)


def plan(seeds: int = 2, steps: int = 1000, **per_task: int) -> list:
    return suite.build_plan(lambda t: per_task.get(t.replace("-", "_"), steps), seeds)


def test_plan_runs_shared_runs_once_and_filters() -> None:
    entries = plan(seeds=2, half_cheetah=5000)
    runs = suite.unique_runs(entries)
    # Per seed: 8 tasks x (700 labels, true reward), and on the two tasks 350 and 1,400
    # labels, six ablations and four fresh-queries runs (on and off at 350 and 700 labels,
    # with the oracle's lag): 16 + 2 x (2 + 6 + 4) = 40.
    assert len(runs) == 80
    assert len({r.key for r in runs}) == 80
    shared = [e.section for e in entries if e.spec.key == "half-cheetah-pref700-s0"]
    assert shared == ["tasks", "labels", "ablations"]
    assert {r.steps for r in runs if r.task == "half-cheetah"} == {5000}
    assert {r.steps for r in runs if r.task != "half-cheetah"} == {1000}
    reacher_ablations = suite.unique_runs(suite.select(entries, ["ablations", "reacher"]))
    assert sorted({r.variant for r in reacher_ablations}) == sorted(
        ["true", "pref700"] + [f"pref700-{a}" for a in suite.ABLATIONS])
    assert {r.seed for r in reacher_ablations} == {0, 1}
    assert {e.spec.task for e in suite.select(entries, ["swimmer", "ant"])} == {"swimmer", "ant"}
    fresh = suite.unique_runs(suite.select(entries, ["fresh"]))
    assert {r.sets for r in fresh if r.task == "reacher"} == {
        ("oracle_lag=50",), ("oracle_lag=50", suite.FRESH_SET)}  # 5% of 1,000 steps
    assert {r.variant for r in fresh} == {"pref350-lag", "pref350-lag-fresh", "pref700-lag",
                                          "pref700-lag-fresh"}
    with pytest.raises(ValueError, match="neither a section"):
        suite.select(entries, ["humanoid"])
    assert suite._task_steps(["reacher=50000"]) == {"reacher": 50000}
    with pytest.raises(ValueError, match="TASK=STEPS"):
        suite._task_steps(["reacher:50000"])
    ablated = next(r for r in runs if r.variant == "pref700-target")
    assert ablated.command().endswith("--labels 700 --set ablation=target")


def fake_run(calls: list[str], stop_at: str | None = None):
    def run(spec, run_dir: Path, children) -> dict | None:
        calls.append(spec.key)
        if spec.key == stop_at:
            return None  # as a run stopped by a signal
        if spec.variant == "pref700-target":
            raise suite.RunFailed("prefdist train exited 1")
        return {"summary": {"true_return_final": float(spec.labels + spec.seed)},
                "eval_return": float(spec.labels), "eval_returns": [float(spec.labels)],
                "resumed": False}
    return run


def test_execute_skips_finished_runs_and_redoes_stopped_or_changed_ones(tmp_path: Path) -> None:
    runs = suite.unique_runs(suite.select(plan(seeds=1), ["reacher", "ablations"]))
    calls: list[str] = []
    first = suite.execute(runs, tmp_path, fake_run(calls, stop_at="reacher-true-s0"),
                          log=lambda m: None)
    assert (first.done, first.skipped, first.failed, first.left) == (6, 0, 1, 1)
    assert len(calls) == 8
    stopped = next(r for r in runs if r.key == "reacher-true-s0")
    assert not suite.result_path(tmp_path, stopped).exists()  # stopped: no result
    stored = json.loads(suite.result_path(tmp_path, runs[0]).read_text())
    assert stored["settings"] == runs[0].settings()
    assert stored["command"] == runs[0].command() and stored["eval_return"] == 700.0
    calls.clear()
    again = suite.execute(runs, tmp_path, fake_run(calls), jobs=3, log=lambda m: None)
    assert sorted(calls) == ["reacher-pref700-target-s0", "reacher-true-s0"]
    assert (again.done, again.skipped, again.failed) == (1, 6, 1)
    calls.clear()
    longer = [suite.RunSpec(**{**r.settings(), "sets": r.sets, "steps": 2000}) for r in runs]
    suite.execute(longer, tmp_path, fake_run(calls), log=lambda m: None)
    assert len(calls) == 8  # other steps: every result is stale


FAKE_PYTHON = """\
#!{python}
# Stands in for `python -m prefdist.cli ...`: logs its arguments, trains by writing summary.json
import json, pathlib, sys
args = sys.argv[3:]
with open({log!r}, "a") as f:
    f.write(" ".join(args) + "\\n")
if args[0] == "train":
    run_dir = pathlib.Path(args[args.index("--resume") + 1] if "--resume" in args
                           else args[args.index("--run-dir") + 1])
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "summary.json").write_text(json.dumps({{"true_return_final": 5.0}}))
else:
    print("task=x mean_return=3.0")
    print(json.dumps({{"mean_return": 3.0, "returns": [3.0]}}))
"""


def test_runner_starts_resumes_or_only_evaluates(tmp_path: Path) -> None:
    log = tmp_path / "argv.log"
    python = tmp_path / "python"
    python.write_text(FAKE_PYTHON.format(python=sys.executable, log=str(log)))
    python.chmod(0o755)
    runner = suite.Runner(placement="ray", address="head:6379", python=str(python))
    spec = suite.RunSpec("hopper", "oracle", 700, 1, 3000, ("ablation=no-ensemble",))
    run_dir = tmp_path / "out" / "runs" / spec.key
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint.pt").write_text("from a run of other settings")
    body = runner(spec, run_dir, suite.Children())
    assert body == {"summary": {"true_return_final": 5.0}, "eval_return": 3.0,
                    "eval_returns": [3.0], "resumed": False}
    train, evaluate = log.read_text().splitlines()
    assert train.startswith("train hopper --feedback oracle --seed 1 --steps 3000 --labels 700"
                            " --set ablation=no-ensemble --run-dir ")
    assert train.endswith("--set placement=ray --set address=head:6379")
    assert not (run_dir / "checkpoint.pt").exists()  # started afresh
    assert evaluate == f"eval {run_dir} --episodes 10 --seed 10000"
    # Interrupted after a checkpoint: resumed. Trained, eval interrupted: only evaluated.
    (run_dir / "summary.json").unlink()
    (run_dir / "checkpoint.pt").write_text("")
    log.unlink()
    assert runner(spec, run_dir, suite.Children())["resumed"] is True
    assert log.read_text().splitlines()[0] == (f"train --resume {run_dir} --quiet --set "
                                               "placement=ray --set address=head:6379")
    log.unlink()
    runner(spec, run_dir, suite.Children())
    assert log.read_text().splitlines() == [evaluate]


def test_children_stop_sends_one_sigterm_and_reports_stopped(tmp_path: Path) -> None:
    marker = tmp_path / "got"
    child = textwrap.dedent(f"""
        import pathlib, signal, sys, time
        def stop(signum, frame):
            pathlib.Path({str(marker)!r}).write_text(signal.Signals(signum).name)
            sys.exit(143)
        signal.signal(signal.SIGTERM, stop)
        pathlib.Path({str(marker)!r} + ".up").write_text("")
        time.sleep(30)
    """)
    children = suite.Children()
    got: list = []
    thread = threading.Thread(target=lambda: got.append(
        children.run([sys.executable, "-c", child], tmp_path / "log")))
    thread.start()
    deadline = time.monotonic() + 20
    while not Path(str(marker) + ".up").exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    children.request_stop()
    thread.join(20)
    assert got == [None] and marker.read_text() == "SIGTERM"
    assert children.run([sys.executable, "-c", "pass"], tmp_path / "log") is None  # no more


def fake_results(out: Path, entries: list, returns: dict[str, float]) -> None:
    """A result for each run whose variant key (task-variant) is in ``returns``."""
    for spec in suite.unique_runs(entries):
        value = returns.get(f"{spec.task}-{spec.variant}")
        if value is not None:
            suite.write_json_atomic(suite.result_path(out, spec), {
                "key": spec.key, "settings": spec.settings(), "command": spec.command(),
                "summary": {"true_return_final": value + spec.seed},
                "eval_return": value * 2, "eval_returns": [value * 2]})


def test_report_tables_not_run_marks_and_kept_notes(tmp_path: Path) -> None:
    entries = plan(seeds=2)
    out, report = tmp_path / "out", tmp_path / "docs" / "reproduction.md"
    fake_results(out, entries, {
        "hopper-pref700": 500.0, "hopper-true": 1000.0,  # ratio (500.5-0)/(1000.5-0) < 0.9
        "swimmer-pref700": 95.0, "swimmer-true": 100.0,
        "walker2d-pref700": 4.5, "walker2d-true": -5.5,  # true reward below random
        "reacher-pref700": -10.0, "reacher-true": -5.0, "reacher-pref350": -20.0,
        "reacher-pref700-no-ensemble": -30.0, "reacher-pref700-lag": -9.0,
        "reacher-pref700-lag-fresh": -8.0})
    randoms = {t: 0.0 for t in suite.TASKS} | {"reacher": -45.0}
    suite.write_report(entries, out, report, 2, "python tools/bench/suite.py --steps 1000",
                       figures=False, randoms=randoms)
    text = report.read_text()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines()
            if line.startswith("| ")}
    assert "| hopper | 500.5 | 1000.5 | 0.0 | 0.500 | 0.500 | 1,000 | 2 |" in text
    assert "| swimmer | 95.5 | 100.5 | 0.0 | 0.950 |" in text
    assert "| ant | not run | not run | 0.0 | not run |" in text
    assert "| walker2d | 5.0 | -5.0 | 0.0 | -1.000† | -0.818† |" in text
    # reacher: (-9.5 + 45) / (-4.5 + 45) = 0.877 in the tasks table, and the label counts'
    # 350 and 700 columns, 1,400 not run.
    assert "| reacher | -9.5 | -4.5 | -45.0 | 0.877 |" in text
    assert "| reacher | -19.5 (0.630) | -9.5 (0.877) | not run | -4.5 | -45.0 |" in text
    assert "| reacher | -9.5 (0.877) | not run | -29.5 (0.383) | not run |" in text
    assert "| reacher | 700 | -8.5 | -7.5 | 1.0 |" in text
    assert "| half-cheetah | 350 | not run | not run | not run |" in text
    assert rows["half-cheetah"]  # rows for the tasks with no results too
    assert "### hopper" in text and "### reacher" in text and "### swimmer" not in text
    assert text.count(suite.NOTE_PLACEHOLDER) == 3  # hopper, walker2d, reacher
    # Hand-written notes survive a regeneration, also once their task is no longer below 0.9.
    report.write_text(text.replace(
        "<!-- notes:hopper -->\n" + suite.NOTE_PLACEHOLDER,
        "<!-- notes:hopper -->\nHopper falls; see the curves.\n").replace(
        "<!-- notes:intro -->\n", "<!-- notes:intro -->\nRun on 2 cores.\n"))
    suite.write_report(entries, out, report, 2, "python tools/bench/suite.py --steps 1000",
                       figures=False, randoms=randoms)
    again = report.read_text()
    assert "<!-- notes:hopper -->\nHopper falls; see the curves.\n<!-- /notes:hopper -->" in again
    assert "<!-- notes:intro -->\nRun on 2 cores.\n<!-- /notes:intro -->" in again
    fake_results(out, entries, {"hopper-pref700": 990.0})
    suite.write_report(entries, out, report, 2, "python tools/bench/suite.py --steps 1000",
                       figures=False, randoms=randoms)
    third = report.read_text()
    assert "## Earlier notes" in third and "Hopper falls; see the curves." in third


def test_main_runs_reports_with_curves_and_resumes(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(suite, "RANDOM_CURVE_STEPS", 0)  # no MuJoCo stepping here
    out, report = tmp_path / "out", tmp_path / "docs" / "reproduction.md"
    out.mkdir()
    (out / "random_returns.json").write_text(json.dumps({t: -1.0 for t in suite.TASKS}))

    def run(spec, run_dir: Path, children) -> dict:
        run_dir.mkdir(parents=True)
        (run_dir / "config.json").write_text(json.dumps({"run": {
            "task": spec.task, "feedback": spec.feedback, "labels": spec.labels}}))
        rows = [{"env_steps": s, "true_reward_per_step": s / 1000} for s in range(50, 1001, 50)]
        (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        return {"summary": {"true_return_final": 2.0 if spec.labels else 3.0},
                "eval_return": 1.0, "eval_returns": [1.0]}

    argv = ["--steps", "1000", "--seeds", "1", "--only", "inverted-pendulum", "--out", str(out),
            "--report-path", str(report)]
    assert suite.main(argv, run_fn=run) == 0
    assert "| inverted-pendulum | 2.0 | 3.0 | -1.0 | 0.750 |" in report.read_text()
    figure = report.parent / "reproduction" / "tasks-inverted-pendulum.png"
    assert figure.stat().st_size > 1000
    assert "(reproduction/tasks-inverted-pendulum.png)" in report.read_text()
    assert suite.main(argv, run_fn=lambda *a: pytest.fail("ran a finished run")) == 0


def test_signal_stops_the_suite(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """SIGTERM to the suite: the running child is told to stop, no run starts after it, the
    suite exits 130 and says so on its last line."""

    def run(spec, run_dir: Path, children) -> dict | None:
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGTERM)).start()
        return children.run([sys.executable, "-c", "import time; time.sleep(30)"],
                            tmp_path / "log")

    before = signal.getsignal(signal.SIGTERM)
    started = time.monotonic()
    assert suite.main(["--steps", "10", "--seeds", "1", "--only", "swimmer", "--out",
                       str(tmp_path), "--no-report"], run_fn=run) == 130
    assert time.monotonic() - started < 10
    assert signal.getsignal(signal.SIGTERM) is before
    lines = capsys.readouterr().out.strip().splitlines()
    assert "stopped swimmer-pref700-s0" in lines
    last = dict(kv.split("=") for kv in lines[-1].split())
    assert last["runs_done"] == "0" and last["runs_left"] == "2" and last["stopped"] == "true"
