"""``prefdist report``: PNG plots of a run's ``metrics.jsonl``, each figure against env steps.

One PNG per measured quantity plus ``overview.png`` with all of them on one page. Panels
whose metric the run never logged (a true-reward run has no labels, no reward model and so
no accuracy, correlation or L2) are left out; NaN points (not measured yet at that update)
are skipped, not drawn as zeros.

With other runs to compare (``--compare``), ``comparison.png`` draws every run's true reward
per env step on one set of axes, each a moving mean over the same window of env steps, and
(``--random-steps``) the uniformly random policy's on the same task and envs as a line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefdist.runtime.metrics import read_metrics
from prefdist.runtime.run_dir import RunDir


@dataclass(frozen=True)
class Panel:
    key: str
    title: str
    ylabel: str
    log_y: bool = False
    # A target band to shade, e.g. the paper's 1.1x-1.5x validation/training loss ratio.
    band: tuple[float, float] | None = None
    hline: float | None = None
    # Draw the mean over this many rows instead (a per-update figure too noisy to read).
    smooth_rows: int | None = None


PANELS: tuple[Panel, ...] = (
    Panel("true_return", "True return (mean of episodes ended in the update)", "return"),
    # Atari agents play one endless game: the oracle's reward per step is their measure.
    Panel("true_reward_per_step", "True reward per env step (mean over 500 updates)",
          "reward / step", smooth_rows=500),
    Panel("predicted_reward_mean", "Predicted reward r̂ (mean per step)", "r̂"),
    Panel("labels", "Labels collected", "labels"),
    Panel("heldout_accuracy", "Held-out preference accuracy", "accuracy", hline=0.5),
    Panel("reward_pearson", "Learned vs true reward (Pearson r, per step)", "r", hline=0.0),
    Panel("val_train_loss_ratio", "Validation / training loss (target 1.1-1.5)", "ratio",
          band=(1.1, 1.5)),
    Panel("l2", "L2 coefficient of the reward model", "L2", log_y=True),
    Panel("steps_per_second", "Throughput", "env steps / s"),
)


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def series(rows: Sequence[dict[str, Any]], key: str) -> tuple[list[float], list[float]]:
    """(env_steps, value) for the rows where ``key`` holds a finite number."""
    xs, ys = [], []
    for row in rows:
        value, step = row.get(key), row.get("env_steps")
        if _finite(value) and _finite(step):
            xs.append(float(step))
            ys.append(float(value))
    return xs, ys


def _title(run_dir: Path) -> str:
    try:
        run = RunDir(run_dir).read_config().get("run", {})
        return (f"{run.get('task', '?')} · {run.get('feedback', '?')} feedback · "
                f"seed {run.get('seed', '?')} · {run_dir.name}")
    except (OSError, ValueError, AttributeError):  # FileNotFoundError is an OSError
        return run_dir.name


def _draw(ax: Any, panel: Panel, xs: list[float], ys: list[float]) -> None:
    if panel.band is not None:
        ax.axhspan(*panel.band, color="tab:green", alpha=0.12, lw=0)
    if panel.hline is not None:
        ax.axhline(panel.hline, color="0.6", lw=0.8, ls="--")
    if panel.smooth_rows is not None and len(ys) > 2 * panel.smooth_rows:
        import numpy as np

        k = panel.smooth_rows
        mean = np.convolve(np.asarray(ys), np.ones(k) / k, mode="valid")
        ax.plot(xs[k - 1:], mean, color="tab:blue", lw=2.0)
    else:
        ax.plot(xs, ys, color="tab:blue", lw=1.5, marker="o" if len(xs) <= 30 else None,
                ms=3)
    if panel.log_y and all(y > 0 for y in ys):
        ax.set_yscale("log")
    ax.set_title(panel.title, fontsize=10)
    ax.set_xlabel("env steps")
    ax.set_ylabel(panel.ylabel)
    ax.grid(True, alpha=0.3)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 5))


def _label(run_dir: Path) -> str:
    try:
        run = RunDir(run_dir).read_config().get("run", {})
        feedback = run.get("feedback", "?")
        labels = f", {run.get('labels')} labels" if feedback != "true-reward" else ""
        return f"{run_dir.name} ({feedback}{labels})"
    except (OSError, ValueError, AttributeError):
        return run_dir.name


def _run_task(run_dir: Path) -> str:
    run = RunDir(run_dir).read_config().get("run", {})
    if not isinstance(run, dict) or "task" not in run:
        raise ValueError(f"{run_dir} has no run config naming its task")
    return str(run["task"])


def moving_mean(xs: Sequence[float], ys: Sequence[float], window: float
                ) -> tuple[list[float], list[float]]:
    """At each x from ``window`` on, the mean of the ys whose x lies in ``(x - window, x]``."""
    import numpy as np

    x, y = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
    sums = np.concatenate([[0.0], np.cumsum(y)])
    lo = np.searchsorted(x, x - window, side="right")
    keep = x >= (x[0] if len(x) else 0) + window
    hi = np.arange(1, len(x) + 1)
    means = (sums[hi] - sums[lo]) / np.maximum(hi - lo, 1)
    return x[keep].tolist(), means[keep].tolist()


def write_comparison(run_dirs: Sequence[Path | str], out: Path | str,
                     window_steps: float = 40_000, random_steps: int = 0,
                     seed: int = 12345) -> Path:
    """``comparison.png`` in ``out``: the true reward per env step of each run (a moving mean
    over ``window_steps``), and with ``random_steps`` the random policy's over that many
    steps of the first run's task. The runs must share a task."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dirs = [Path(d) for d in run_dirs]
    tasks = {d: _run_task(d) for d in dirs}
    if len(set(tasks.values())) > 1:
        raise ValueError("runs to compare must share a task, got "
                         + ", ".join(f"{d.name}: {t}" for d, t in tasks.items()))
    fig = Figure(figsize=(7.5, 4.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for d in dirs:
        xs, ys = series(read_metrics(d), "true_reward_per_step")
        if not xs:
            raise ValueError(f"{d / 'metrics.jsonl'} has no true reward per step to plot")
        mx, my = moving_mean(xs, ys, window_steps)
        ax.plot(mx, my, lw=2.0, label=_label(d))
    if random_steps > 0:
        from prefdist.envs.tasks import resolve_task
        from prefdist.runtime.evaluate import random_policy_reward_per_step

        rate = random_policy_reward_per_step(resolve_task(tasks[dirs[0]]), random_steps, seed)
        ax.axhline(rate, color="0.4", lw=1.2, ls="--",
                   label=f"random policy ({random_steps:,} steps): {rate:.4f}")
    ax.set_title(f"{tasks[dirs[0]]}: true reward per env step "
                 f"(moving mean over {window_steps:,.0f} steps)", fontsize=10)
    ax.set_xlabel("env steps")
    ax.set_ylabel("reward / step")
    ax.grid(True, alpha=0.3)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 5))
    ax.legend(fontsize=8)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "comparison.png"
    fig.savefig(path)
    return path


def write_report(run_dir: Path | str, out_dir: Path | str | None = None) -> list[Path]:
    """Write the PNGs for ``run_dir`` into ``out_dir`` (default ``run_dir/report``) and
    return their paths, ``overview.png`` last.

    Raises FileNotFoundError for a missing run directory or metrics file and ValueError for
    a metrics file with no rows.
    """
    # Figure without pyplot: no global backend state, no display needed (Agg canvas).
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    run_dir = Path(run_dir)
    rows = read_metrics(run_dir)
    if not rows:
        raise ValueError(f"{run_dir / 'metrics.jsonl'} has no rows yet; wait for the run's "
                         "first policy update")
    drawn = [(p, *series(rows, p.key)) for p in PANELS]
    drawn = [(p, xs, ys) for p, xs, ys in drawn if xs]
    if not drawn:
        raise ValueError(f"{run_dir / 'metrics.jsonl'} has no finite values to plot")
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    title = _title(run_dir)
    paths: list[Path] = []
    for panel, xs, ys in drawn:
        fig = Figure(figsize=(6.4, 4.0), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        _draw(fig.add_subplot(), panel, xs, ys)
        fig.suptitle(title, fontsize=8, color="0.4")
        path = out / f"{panel.key}.png"
        fig.savefig(path)
        paths.append(path)
    cols = 2 if len(drawn) > 1 else 1
    n_rows = math.ceil(len(drawn) / cols)
    fig = Figure(figsize=(6.0 * cols, 3.4 * n_rows), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    for i, (panel, xs, ys) in enumerate(drawn):
        _draw(fig.add_subplot(n_rows, cols, i + 1), panel, xs, ys)
    fig.suptitle(title, fontsize=12)
    path = out / "overview.png"
    fig.savefig(path)
    paths.append(path)
    return paths
