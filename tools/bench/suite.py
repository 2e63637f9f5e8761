"""The reproduction suite: the paper's robotics tasks, label counts, ablations and fresh
queries, each run through the real CLI, with the results in ``docs/reproduction.md``.

Sections (``--only SECTION``), every run at the same steps and seeds as its comparison:

* ``tasks``: the eight robotics tasks (hopper, walker2d, swimmer, half-cheetah, ant,
  reacher, inverted-pendulum, inverted-double-pendulum) at 700 synthetic labels, against
  RL on the true reward (the paper's Figure 1);
* ``labels``: 350 / 700 / 1,400 labels on half-cheetah and reacher (Figure 2's label
  counts);
* ``ablations``: the six ablations of Section 3.3 (``--set ablation=...``) at 700 labels on
  the same two tasks (Figure 5);
* ``fresh``: fresh queries (``--set fresh_queries=true``, beyond the paper) on and off at
  350 and 700 labels on the same two tasks.

Reacher is the second task because it is the cheapest robotics task that learns visibly at
small budgets: 50-step (1 s) episodes give a return every 50 steps, so even a short run has
hundreds of episodes to average; its reward (minus the fingertip's distance) is dense and
separates a random arm from a reaching one at once; its clips are whole episodes, so the
label counts and ablations change what the reward model sees and not how a clip is cut
(only ``no-segments`` shortens it, which is that ablation's point).

A run shared between sections (the 700-label run, the true-reward run, the 350-label run)
runs once. Each run is ``prefdist train`` in a fresh process, then ``prefdist eval``
(10 episodes, reset seeds 10,000+); when it finishes, its result (summary, eval return,
command, settings) goes atomically to ``OUT/results/<run-key>.json``. A rerun skips each
run whose result holds the same settings (task, feedback, labels, seed, steps, ``--set``
strings), resumes one that was interrupted after its first checkpoint (``prefdist train
--resume``), and starts again from scratch one that was interrupted before it. SIGINT or
SIGTERM stops every running child (each stops at its next safe point with a checkpoint)
and exits; rerun the same command to go on.

The report (written at the end, or alone with ``--report``) is ``docs/reproduction.md``
with its curves in ``docs/reproduction/``: it covers the whole plan for the given steps
and seeds, whatever ``--only`` ran, and marks what has no result yet "not run".
Hand-written paragraphs live between ``<!-- notes:ID -->`` and ``<!-- /notes:ID -->``
markers in that file and are kept across regenerations; each task whose return ratio is
under 0.9 gets such a block (a placeholder until someone writes it).

Examples::

    # a tiny try on one task
    python tools/bench/suite.py --steps 4000 --seeds 1 --only inverted-pendulum --out /tmp/s
    # this machine: 2 seeds, a longer budget for half-cheetah
    python tools/bench/suite.py --steps 100000 --task-steps half-cheetah=300000
    # a cluster at the paper's scale (5 seeds, 2M steps each); RAY_ADDRESS names the head
    RAY_ADDRESS=head:6379 python tools/bench/suite.py --paper --placement ray --jobs 32

With ``--placement ray`` each run's driver joins the cluster ``--address`` (default
``$RAY_ADDRESS``) names, and its roles run there as actors; the suite itself, the drivers
and ``prefdist eval`` stay on the machine it is started on. Without an address each run
starts a private Ray of its own, so on one machine ``--placement local`` is the cheaper
way to run ``--jobs`` runs side by side.

``--paper`` is 5 seeds ("all curves are the average of 5 runs") and 2,000,000 steps per
run: the paper's text gives no MuJoCo step count (its figures' axes are not in the tex),
and 2·10⁶ is the time scale of its MuJoCo label schedule, 2·10⁶ / (T + 2·10⁶); give
``--steps`` or ``--task-steps`` beside it for another budget.

``--list`` prints the plan (``done`` / ``todo`` per run) without running anything. The last
line printed is ``key=value`` pairs: runs done, skipped, failed, left (not
started, when stopped), wall seconds.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

TASKS = ("hopper", "walker2d", "swimmer", "half-cheetah", "ant", "reacher",
         "inverted-pendulum", "inverted-double-pendulum")
SECOND_TASKS = ("half-cheetah", "reacher")
ABLATIONS = ("random-queries", "no-ensemble", "no-online-queries", "no-regularization",
             "no-segments", "target")
SECTIONS = ("tasks", "labels", "ablations", "fresh")
LABEL_COUNTS = (350, 700, 1400)
FRESH_LABELS = (350, 700)
BASE_LABELS = 700
FRESH_SET = "fresh_queries=true"
# The fresh-queries section's in-process oracle answers each query once it has waited this
# fraction of the run's steps (both arms): queries wait, as they do for people, which is
# what fresh queries acts on (without a lag the oracle answers each as it is offered).
FRESH_LAG_FRACTION = 0.05
DEFAULT_STEPS = 100_000
PAPER_STEPS = 2_000_000
PAPER_SEEDS = 5
EVAL_EPISODES = 10
EVAL_SEED = 10_000
RATIO_NOTE_BELOW = 0.9
RANDOM_CURVE_STEPS = 16_000  # the random policy's reward per step drawn in each figure
SUITE_FILE = "suite.json"  # in each run directory: the settings it was started with


@dataclass(frozen=True)
class RunSpec:
    """One ``prefdist train`` run: the settings a stored result must match to be reused."""

    task: str
    feedback: str  # "oracle" | "true-reward"
    labels: int  # 0 for the true reward
    seed: int
    steps: int
    sets: tuple[str, ...] = ()

    @property
    def variant(self) -> str:
        """``true``, ``pref700``, ``pref700-no-ensemble``, ``pref350-fresh``, ..."""
        if self.feedback == "true-reward":
            return "true"
        parts = [f"pref{self.labels}"]
        for kv in self.sets:
            key, _, value = kv.partition("=")
            if key == "ablation":
                parts.append(value)
            elif kv == FRESH_SET:
                parts.append("fresh")
            elif key == "oracle_lag":
                parts.append("lag")
            else:
                parts.append(re.sub(r"[^A-Za-z0-9.]+", "_", kv))
        return "-".join(parts)

    @property
    def key(self) -> str:
        return f"{self.task}-{self.variant}-s{self.seed}"

    def settings(self) -> dict[str, Any]:
        return {**asdict(self), "sets": list(self.sets)}

    def train_args(self) -> list[str]:
        """``prefdist train`` arguments, without the run directory and placement."""
        args = [self.task, "--feedback", self.feedback, "--seed", str(self.seed),
                "--steps", str(self.steps)]
        if self.feedback != "true-reward":
            args += ["--labels", str(self.labels)]
        for kv in self.sets:
            args += ["--set", kv]
        return args

    def command(self) -> str:
        return "prefdist train " + " ".join(self.train_args())


@dataclass(frozen=True)
class Entry:
    """A run as one section uses it (the same spec may appear in several sections)."""

    section: str
    spec: RunSpec


def build_plan(steps_for: Callable[[str], int], seeds: int) -> list[Entry]:
    """Every section's runs, in run order (cheap comparisons first within a task)."""
    entries: list[Entry] = []

    def add(section: str, task: str, labels: int, sets: tuple[str, ...] = ()) -> None:
        for seed in range(seeds):
            entries.append(Entry(section, RunSpec(task, "oracle", labels, seed, steps_for(task),
                                                  sets)))

    def true(section: str, task: str) -> None:
        for seed in range(seeds):
            entries.append(Entry(section, RunSpec(task, "true-reward", 0, seed,
                                                  steps_for(task))))

    for task in TASKS:
        add("tasks", task, BASE_LABELS)
        true("tasks", task)
    for task in SECOND_TASKS:
        for labels in LABEL_COUNTS:
            add("labels", task, labels)
        true("labels", task)
    for task in SECOND_TASKS:
        add("ablations", task, BASE_LABELS)
        for ablation in ABLATIONS:
            add("ablations", task, BASE_LABELS, (f"ablation={ablation}",))
        true("ablations", task)
    for task in SECOND_TASKS:
        lag = f"oracle_lag={fresh_lag(steps_for(task))}"
        for labels in FRESH_LABELS:
            add("fresh", task, labels, (lag,))
            add("fresh", task, labels, (lag, FRESH_SET))
    return entries


def fresh_lag(steps: int) -> int:
    """The fresh-queries section's oracle lag, in env steps, for a run of ``steps``."""
    return max(1, int(steps * FRESH_LAG_FRACTION))


def select(entries: Iterable[Entry], only: Sequence[str]) -> list[Entry]:
    """The entries ``--only`` keeps: each value a section or a task; sections are or-ed,
    tasks are or-ed, and the two kinds and-ed (``--only ablations --only reacher``)."""
    sections = [o for o in only if o in SECTIONS]
    tasks = [o for o in only if o in TASKS]
    unknown = [o for o in only if o not in SECTIONS and o not in TASKS]
    if unknown:
        raise ValueError(f"--only {unknown[0]!r} is neither a section ({', '.join(SECTIONS)}) "
                         f"nor a task ({', '.join(TASKS)})")
    return [e for e in entries if (not sections or e.section in sections)
            and (not tasks or e.spec.task in tasks)]


def unique_runs(entries: Iterable[Entry]) -> list[RunSpec]:
    """The distinct runs, first appearance first: a run shared between sections once."""
    seen: dict[str, RunSpec] = {}
    for entry in entries:
        other = seen.setdefault(entry.spec.key, entry.spec)
        if other != entry.spec:
            raise ValueError(f"two different runs share the key {entry.spec.key}: {other} and "
                             f"{entry.spec}")
    return list(seen.values())


# -- results ---------------------------------------------------------------------------------

def write_json_atomic(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


def result_path(out: Path, spec: RunSpec) -> Path:
    return out / "results" / f"{spec.key}.json"


def load_result(out: Path, spec: RunSpec) -> dict[str, Any] | None:
    """The stored result of ``spec``; None when there is none, it is unreadable, or it was
    made with other settings (another step count, say)."""
    path = result_path(out, spec)
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(result, dict) or result.get("settings") != spec.settings():
        return None
    return result


class RunFailed(RuntimeError):
    """A run's child process failed (not stopped by us); the message says where to look."""


class Children:
    """The child processes running now, so that a signal can stop each of them once."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self._live: set[subprocess.Popen] = set()

    def run(self, cmd: Sequence[str], log: Path) -> int | None:
        """Run ``cmd`` (output appended to ``log``) and return its exit status; None when
        the suite was asked to stop, before or while it ran."""
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a") as out:
            out.write(f"$ {' '.join(cmd)}\n")
            out.flush()
            with self._lock:
                if self.stop.is_set():
                    return None
                # Its own session: a Ctrl-C at the terminal reaches the suite alone, which
                # then sends each child one SIGTERM (a second signal would hurry it).
                proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
                self._live.add(proc)
            try:
                rc = proc.wait()
            finally:
                with self._lock:
                    self._live.discard(proc)
        return None if self.stop.is_set() else rc

    def request_stop(self) -> None:
        with self._lock:
            if self.stop.is_set():
                return
            self.stop.set()
            for proc in self._live:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)


@dataclass
class Runner:
    """The real run function: ``prefdist train`` (or ``--resume``), then ``prefdist eval``."""

    placement: str = "local"
    address: str = ""
    python: str = sys.executable

    def __call__(self, spec: RunSpec, run_dir: Path, children: Children
                 ) -> dict[str, Any] | None:
        log = run_dir.parent.parent / "logs" / f"{spec.key}.log"
        where = ["--set", f"placement={self.placement}"]
        if self.placement == "ray" and self.address:
            where += ["--set", f"address={self.address}"]
        cli = [self.python, "-m", "prefdist.cli"]
        resumed = False
        started = _read_json(run_dir / SUITE_FILE) == spec.settings()
        if started and (run_dir / "summary.json").is_file():
            pass  # trained; the eval was interrupted
        elif started and (run_dir / "checkpoint.pt").is_file():
            resumed = True
            cmd = [*cli, "train", "--resume", str(run_dir), "--quiet", *where]
        else:
            shutil.rmtree(run_dir, ignore_errors=True)
            run_dir.mkdir(parents=True)
            write_json_atomic(run_dir / SUITE_FILE, spec.settings())
            cmd = [*cli, "train", *spec.train_args(), "--run-dir", str(run_dir), "--quiet",
                   *where]
        if not (run_dir / "summary.json").is_file():
            rc = children.run(cmd, log)
            if rc is None:
                return None
            if rc != 0:
                raise RunFailed(f"prefdist train exited {rc}; see {log}")
        eval_out = run_dir / "eval.json"
        rc = children.run([*cli, "eval", str(run_dir), "--episodes", str(EVAL_EPISODES),
                           "--seed", str(EVAL_SEED)], eval_out)
        if rc is None:
            return None
        if rc != 0:
            raise RunFailed(f"prefdist eval exited {rc}; see {eval_out}")
        evaluated = json.loads(eval_out.read_text().strip().splitlines()[-1])
        return {"summary": json.loads((run_dir / "summary.json").read_text()),
                "eval_return": evaluated["mean_return"], "eval_returns": evaluated["returns"],
                "resumed": resumed}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


RunFn = Callable[[RunSpec, Path, Children], "dict[str, Any] | None"]


@dataclass
class Counts:
    done: int = 0
    skipped: int = 0
    failed: int = 0
    left: int = 0
    failures: list[str] = field(default_factory=list)


def execute(runs: Sequence[RunSpec], out: Path, run_fn: RunFn, jobs: int = 1,
            children: Children | None = None, log: Callable[[str], None] = print) -> Counts:
    """Run each of ``runs`` that has no matching result, ``jobs`` at a time, writing each
    result when its run finishes. ``children.request_stop()`` (the signal handlers) stops
    the running ones and starts no more."""
    children = children or Children()
    counts = Counts()
    todo = []
    for spec in runs:
        if load_result(out, spec) is not None:
            counts.skipped += 1
        else:
            todo.append(spec)
    log(f"suite: {len(runs)} runs, {counts.skipped} already done, {len(todo)} to run "
        f"({jobs} at a time) -> {out}")
    lock = threading.Lock()

    def one(spec: RunSpec) -> None:
        if children.stop.is_set():
            with lock:
                counts.left += 1
            return
        started = time.monotonic()
        log(f"start {spec.key}: {spec.command()}")
        try:
            body = run_fn(spec, out / "runs" / spec.key, children)
        except Exception as e:  # one failed run must not end the others
            with lock:
                counts.failed += 1
                counts.failures.append(f"{spec.key}: {e}")
            log(f"FAILED {spec.key}: {e}")
            return
        if body is None:
            with lock:
                counts.left += 1
            log(f"stopped {spec.key}")
            return
        wall = time.monotonic() - started
        write_json_atomic(result_path(out, spec), {
            "key": spec.key, "settings": spec.settings(), "command": spec.command(),
            "wall_s": round(wall, 1),
            "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            **body})
        with lock:
            counts.done += 1
        summary = body.get("summary", {})
        log(f"done {spec.key} in {wall:.0f} s: eval {body.get('eval_return', math.nan):.1f}, "
            f"train {summary.get('true_return_final', math.nan):.1f}")

    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = [pool.submit(one, spec) for spec in todo]
        pending = set(futures)
        while pending:  # short waits, so the main thread's signal handlers run promptly
            _, pending = concurrent.futures.wait(pending, timeout=0.5)
        for f in futures:
            f.result()
    return counts


# -- report ----------------------------------------------------------------------------------

NOTES_RE = re.compile(r"<!-- notes:(?P<id>[\w.-]+) -->\n(?P<body>.*?)<!-- /notes:(?P=id) -->",
                      re.S)
NOTE_PLACEHOLDER = "_Not written yet: what bounds this task's ratio, and what would lift it._\n"


def read_notes(path: Path) -> dict[str, str]:
    """The hand-written blocks of an earlier report, by id."""
    try:
        text = path.read_text()
    except OSError:
        return {}
    return {m["id"]: m["body"] for m in NOTES_RE.finditer(text)}


def _notes_block(note_id: str, notes: dict[str, str], default: str) -> str:
    body = notes.get(note_id, default)
    if body and not body.endswith("\n"):
        body += "\n"
    return f"<!-- notes:{note_id} -->\n{body}<!-- /notes:{note_id} -->\n"


@dataclass
class Cell:
    """A mean over seeds of the stored results of one variant."""

    train: float  # mean of summary.true_return_final (the paper's measure)
    eval: float  # mean of the deterministic policy's eval return
    seeds: int
    of: int  # seeds planned

    def show(self) -> str:
        s = f"{self.train:.1f}"
        if self.seeds < self.of:
            s += f" ({self.seeds}/{self.of} seeds)"
        return s


def gather(specs: Sequence[RunSpec], results: dict[str, dict[str, Any]]) -> Cell | None:
    got = [results[s.key] for s in specs if s.key in results]
    if not got:
        return None
    train = [float(r["summary"]["true_return_final"]) for r in got]
    ev = [float(r["eval_return"]) for r in got]
    return Cell(sum(train) / len(train), sum(ev) / len(ev), len(got), len(specs))


def ratio(pref: float, true: float, random: float) -> float:
    """(pref − random) / (true − random): 1 where preferences match the true reward."""
    return (pref - random) / (true - random) if true != random else math.nan


def _ratio(pref: float, true: float, random: float) -> str:
    """The ratio, marked † where the true-reward run did not beat the random policy (the
    ratio then says nothing: the budget is too small for the task)."""
    q = ratio(pref, true, random)
    return _fmt(q, 3) + ("†" if true <= random else "")


def _fmt(x: float | None, digits: int = 1) -> str:
    return "not run" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


@dataclass
class ReportInput:
    entries: list[Entry]
    results: dict[str, dict[str, Any]]  # by run key, matching settings only
    random_returns: dict[str, float]
    seeds: int
    suite_command: str  # how the results were made, e.g. "python tools/bench/suite.py ..."


def _variants(entries: Iterable[Entry], section: str, task: str) -> dict[str, list[RunSpec]]:
    out: dict[str, list[RunSpec]] = {}
    for e in entries:
        if e.section == section and e.spec.task == task:
            out.setdefault(e.spec.variant, []).append(e.spec)
    return out


def render_report(data: ReportInput, notes: dict[str, str],
                  figures: dict[str, str]) -> str:
    """The Markdown of docs/reproduction.md. ``figures``: figure id → path relative to the
    report (only those drawn)."""
    r, rnd = data.results, data.random_returns
    steps = {e.spec.task: e.spec.steps for e in data.entries}
    lines = [
        "# Reproduction: the paper's robotics tasks, label counts, ablations and fresh "
        "queries",
        "",
        "<!-- Generated by tools/bench/suite.py (--report regenerates it from OUT/results). "
        "Edit only between notes markers: those blocks are kept. -->",
        "",
        f"Results of `{data.suite_command}` (runs not finished yet read \"not run\"). "
        "Returns are the true return of the last 16 "
        "training episodes (the measure of the paper's learning curves), mean over seeds; "
        "*eval* is the final policy acting deterministically (`prefdist eval`, "
        f"{EVAL_EPISODES} episodes); *random* is the uniformly random policy "
        "(`random_policy_return`, 10 episodes); ratio = (pref − random) / (true − random).",
        "",
        _notes_block("intro", notes, ""),
        "## How to run",
        "",
        "```sh",
        "# this machine: every section, 2 seeds (results in runs/suite/results, resumable:",
        "# rerun the same command after an interruption; --only SECTION|TASK for a part)",
        f"{data.suite_command}",
        "# the report alone, from the results there are",
        f"{data.suite_command} --report",
        f"# a Ray cluster at the paper's scale ({PAPER_SEEDS} seeds, {PAPER_STEPS:,} steps "
        "per run), 32 runs at a time",
        "RAY_ADDRESS=HEAD:6379 python tools/bench/suite.py --paper --placement ray --jobs 32",
        "```",
        "",
        "The paper's text gives no MuJoCo step count; `--paper` takes 2·10⁶, the time scale "
        "of its label schedule 2·10⁶ / (T + 2·10⁶). The fresh-queries runs pass "
        f"`--set oracle_lag=N` (and `--set {FRESH_SET}` in one arm).",
        "",
        "## The eight robotics tasks at 700 labels",
        "",
        "| task | preference return | true-reward return | random return | ratio | eval ratio "
        "| steps | seeds | command |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    below: list[str] = []
    for task in TASKS:
        v = _variants(data.entries, "tasks", task)
        if not v:
            continue
        pref, true = gather(v[f"pref{BASE_LABELS}"], r), gather(v["true"], r)
        base = rnd.get(task)
        cmd = f"`{data.suite_command} --only tasks --only {task}`"
        if pref and true and base is not None:
            q = ratio(pref.train, true.train, base)
            if math.isfinite(q) and q < RATIO_NOTE_BELOW:
                below.append(task)
            seeds = f"{min(pref.seeds, true.seeds)}"
            lines.append(f"| {task} | {pref.show()} | {true.show()} | {base:.1f} | "
                         f"{_ratio(pref.train, true.train, base)} | "
                         f"{_ratio(pref.eval, true.eval, base)} | {steps[task]:,} | {seeds} | "
                         f"{cmd} |")
        else:
            lines.append(f"| {task} | {pref.show() if pref else 'not run'} | "
                         f"{true.show() if true else 'not run'} | {_fmt(base)} | not run | "
                         f"not run | {steps[task]:,} | {data.seeds} | {cmd} |")
    lines += ["", "Each row is `prefdist train TASK --labels 700` (synthetic oracle) and "
              "`prefdist train TASK --feedback true-reward` at the steps shown, "
              + (f"seeds 0 to {data.seeds - 1}" if data.seeds > 1 else "seed 0")
              + "; every run's own command is in its result file. † the true-reward run "
              "did not beat the random policy, so the ratio says nothing (too few steps).",
              ""]
    lines += [f"![{t}]({figures[f'tasks-{t}']})" for t in TASKS if f"tasks-{t}" in figures]
    lines += ["", "## Label counts (Figure 2: 350, 700 and 1,400 labels)", "",
              "| task | " + " | ".join(f"{n:,} labels" for n in LABEL_COUNTS)
              + " | true reward | random |",
              "|---|" + "---:|" * (len(LABEL_COUNTS) + 2)]
    for task in SECOND_TASKS:
        v = _variants(data.entries, "labels", task)
        true, base = gather(v["true"], r), rnd.get(task)
        cells = []
        for n in LABEL_COUNTS:
            c = gather(v[f"pref{n}"], r)
            cells.append(_with_ratio(c, true, base))
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {true.show() if true else 'not run'}"
                     f" | {_fmt(base)} |")
    lines += ["", "Cells: return (ratio), mean over seeds; curves: seed 0.", ""]
    lines += [f"![{t}]({figures[f'labels-{t}']})" for t in SECOND_TASKS
              if f"labels-{t}" in figures]
    lines += ["", "## Ablations (Figure 5) at 700 labels", "",
              "| task | full method | " + " | ".join(ABLATIONS) + " |",
              "|---|" + "---:|" * (len(ABLATIONS) + 1)]
    for task in SECOND_TASKS:
        v = _variants(data.entries, "ablations", task)
        true, base = gather(v["true"], r), rnd.get(task)
        cells = [_with_ratio(gather(v[f"pref{BASE_LABELS}"], r), true, base)]
        cells += [_with_ratio(gather(v[f"pref{BASE_LABELS}-{a}"], r), true, base)
                  for a in ABLATIONS]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += ["", "Cells: return (ratio against the true-reward runs of the tasks table), mean "
              "over seeds; curves: seed 0. What each ablation sets: docs/fidelity.md.", ""]
    lines += [f"![{t}]({figures[f'ablations-{t}']})" for t in SECOND_TASKS
              if f"ablations-{t}" in figures]
    lines += ["", "## Fresh queries (beyond the paper)", "",
              "Queries waiting in the queue re-scored with each new ensemble "
              f"(`--set {FRESH_SET}`) against the plain method. In both arms the "
              "in-process oracle answers a query only once it has waited "
              f"{FRESH_LAG_FRACTION:.0%} of the run's steps (`--set oracle_lag=N`), as "
              "people's answers lag behind; without a lag nothing waits and the switch "
              "has nothing to act on.", "",
              "| task | labels | fresh queries off | fresh queries on | on − off |",
              "|---|---:|---:|---:|---:|"]
    for task in SECOND_TASKS:
        v = _variants(data.entries, "fresh", task)
        for n in FRESH_LABELS:
            off, on = gather(v[f"pref{n}-lag"], r), gather(v[f"pref{n}-lag-fresh"], r)
            diff = _fmt(on.train - off.train) if on and off else "not run"
            lines.append(f"| {task} | {n:,} | {off.show() if off else 'not run'} | "
                         f"{on.show() if on else 'not run'} | {diff} |")
    lines += ["", "## What bounds the ratio (tasks under 0.9)", ""]
    if not below:
        lines += ["No task with results has a ratio under 0.9.", ""]
    for task in below:
        lines += [f"### {task}", "", _notes_block(task, notes, NOTE_PLACEHOLDER)]
    kept = [k for k in notes if k != "intro" and k not in below]
    if kept:
        lines += ["## Earlier notes", ""]
        for k in kept:
            lines += [f"### {k}", "", _notes_block(k, notes, "")]
    return "\n".join(lines).rstrip() + "\n"


def _with_ratio(cell: Cell | None, true: Cell | None, base: float | None) -> str:
    if cell is None:
        return "not run"
    if true is None or base is None:
        return cell.show()
    return f"{cell.show()} ({_ratio(cell.train, true.train, base)})"


def draw_figures(data: ReportInput, out: Path, fig_dir: Path, report_dir: Path
                 ) -> dict[str, str]:
    """One comparison PNG per group (``prefdist report --compare``'s figure): the tasks
    section per task (every seed), and the other sections per task (seed 0 only, so the
    lines stay readable). Groups with no finished run are left out."""
    from prefdist.runtime.report import write_comparison

    groups: dict[str, list[RunSpec]] = {}
    for e in data.entries:
        if e.section != "tasks" and e.spec.seed != 0:
            continue
        specs = groups.setdefault(f"{e.section}-{e.spec.task}", [])
        if e.spec not in specs:
            specs.append(e.spec)
    drawn: dict[str, str] = {}
    for group, specs in groups.items():
        dirs = [out / "runs" / s.key for s in specs if s.key in data.results]
        if not dirs:
            continue
        window = max(1.0, min(40_000.0, specs[0].steps / 10))
        try:
            path = write_comparison(dirs, fig_dir / group, window_steps=window,
                                    random_steps=RANDOM_CURVE_STEPS)
        except (FileNotFoundError, ValueError) as e:
            print(f"suite: no figure for {group}: {e}", file=sys.stderr)
            continue
        final = fig_dir / f"{group}.png"
        os.replace(path, final)
        (fig_dir / group).rmdir()
        drawn[group] = os.path.relpath(final, report_dir)
    return drawn


def random_returns(tasks: Iterable[str], cache: Path) -> dict[str, float]:
    """``random_policy_return`` per task, cached in ``cache`` (it does not depend on the
    runs)."""
    from prefdist.envs.tasks import resolve_task
    from prefdist.runtime.evaluate import random_policy_return

    known = _read_json(cache) or {}
    for task in tasks:
        if task not in known:
            known[task] = random_policy_return(resolve_task(task))
    write_json_atomic(cache, known)
    return known


def write_report(entries: list[Entry], out: Path, report: Path, seeds: int,
                 suite_command: str, figures: bool = True,
                 randoms: dict[str, float] | None = None) -> Path:
    results = {}
    for spec in unique_runs(entries):
        got = load_result(out, spec)
        if got is not None:
            results[spec.key] = got
    tasks = sorted({e.spec.task for e in entries})
    data = ReportInput(entries, results,
                       randoms if randoms is not None else random_returns(
                           tasks, out / "random_returns.json"),
                       seeds, suite_command)
    fig_dir = report.parent / report.stem
    drawn = draw_figures(data, out, fig_dir, report.parent) if figures and results else {}
    text = render_report(data, read_notes(report), drawn)
    report.parent.mkdir(parents=True, exist_ok=True)
    tmp = report.with_name(f".{report.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, report)
    return report


# -- command line ----------------------------------------------------------------------------

def _task_steps(values: Sequence[str]) -> dict[str, int]:
    out = {}
    for kv in values:
        task, sep, n = kv.partition("=")
        if not sep or task not in TASKS or not n.isdigit() or int(n) < 1:
            raise ValueError(f"--task-steps {kv!r}: give TASK=STEPS with TASK one of "
                             f"{', '.join(TASKS)} and STEPS a positive integer")
        out[task] = int(n)
    return out


def main(argv: list[str] | None = None, run_fn: RunFn | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, help=f"env steps of every run (default {DEFAULT_STEPS:,};"
                   f" --paper: {PAPER_STEPS:,})")
    p.add_argument("--task-steps", action="append", default=[], metavar="TASK=STEPS",
                   help="steps for one task, over --steps")
    p.add_argument("--seeds", type=int, help=f"seeds 0..N-1 per run (default 2; --paper: "
                   f"{PAPER_SEEDS})")
    p.add_argument("--paper", action="store_true",
                   help=f"the paper's scale: {PAPER_SEEDS} seeds, {PAPER_STEPS:,} steps")
    p.add_argument("--only", action="append", default=[], metavar="SECTION|TASK",
                   help=f"run only these (sections: {', '.join(SECTIONS)}; or a task); "
                   "repeatable")
    p.add_argument("--placement", choices=("local", "ray"), default="local")
    p.add_argument("--address", default=os.environ.get("RAY_ADDRESS", ""),
                   help="Ray cluster for --placement ray (default $RAY_ADDRESS; none: a "
                   "private Ray per run)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (default 1)")
    p.add_argument("--out", type=Path, default=Path("runs/suite"),
                   help="results, run directories and logs (default runs/suite)")
    p.add_argument("--report", action="store_true",
                   help="only write the report from the results there are")
    p.add_argument("--report-path", type=Path, default=Path("docs/reproduction.md"))
    p.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    p.add_argument("--list", action="store_true", help="print the runs it would do and stop")
    args = p.parse_args(argv)
    started = time.monotonic()
    try:
        per_task = _task_steps(args.task_steps)
        steps = args.steps or (PAPER_STEPS if args.paper else DEFAULT_STEPS)
        seeds = args.seeds or (PAPER_SEEDS if args.paper else 2)
        if steps < 1 or seeds < 1 or args.jobs < 1:
            raise ValueError("--steps, --seeds and --jobs must be positive")
        plan = build_plan(lambda t: per_task.get(t, steps), seeds)
        runs = unique_runs(select(plan, args.only))
    except ValueError as e:
        print(f"suite: {e}", file=sys.stderr)
        return 2
    flags = [f"--steps {steps}", f"--seeds {seeds}"]
    flags += [f"--task-steps {kv}" for kv in args.task_steps]
    if args.out != Path("runs/suite"):
        flags.append(f"--out {args.out}")
    suite_command = "python tools/bench/suite.py " + " ".join(flags)
    if args.list:
        for spec in runs:
            done = load_result(args.out, spec) is not None
            print(f"{'done' if done else 'todo'}  {spec.key:<45} {spec.command()}")
        return 0
    counts = Counts()
    stopped = False
    if not args.report:
        children = Children()

        def on_signal(signum: int, _frame: Any) -> None:
            print(f"suite: {signal.Signals(signum).name}: stopping the running runs",
                  file=sys.stderr, flush=True)
            children.request_stop()

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            counts = execute(runs, args.out,
                             run_fn or Runner(args.placement, args.address), args.jobs,
                             children, log=lambda m: print(m, flush=True))
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        stopped = children.stop.is_set()
        for failure in counts.failures:
            print(f"suite: failed {failure}", file=sys.stderr)
    if args.report or not (args.no_report or stopped):
        path = write_report(plan, args.out, args.report_path, seeds, suite_command)
        print(f"suite: report -> {path}")
    print(f"runs_done={counts.done} runs_skipped={counts.skipped} runs_failed={counts.failed} "
          f"runs_left={counts.left} stopped={str(stopped).lower()} "
          f"wall_s={time.monotonic() - started:.1f}", flush=True)
    if stopped:
        return 130
    return 1 if counts.failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
