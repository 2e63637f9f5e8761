"""A run's metrics: one JSON row per policy update in ``metrics.jsonl``, mirrored to TensorBoard.

``metrics.jsonl`` is the record (``prefdist report`` plots it, :func:`read_metrics` reads
it); the TensorBoard events under ``tensorboard/`` are a convenience for watching a run live
(``tensorboard --logdir RUN_DIR``). Every numeric key becomes a scalar of the same name,
stepped by ``env_steps``; NaNs (a figure not measured yet, e.g. held-out accuracy before the
first fit) are left out rather than drawn as gaps or zeros.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from prefdist.rl.buffers import RolloutBatch
from prefdist.runtime.config import RunConfig
from prefdist.runtime.placement import current_node
from prefdist.runtime.roles import Rollout
from prefdist.runtime.run_dir import METRICS_FILE, TENSORBOARD_DIR
from prefdist.runtime.workers import WorkerGroup

# The summary's true_reward_per_step_final averages the updates of this many last env steps.
RATE_WINDOW_STEPS = 10_000


def _finite_number(value: Any) -> float | None:
    """``value`` as a float if it is a finite int/float (numpy scalars included), else None."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.number):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


class MetricsLog:
    """Append-only metrics for one run directory; each :meth:`write` is flushed at once."""

    def __init__(self, run_dir: Path | str, tensorboard: bool = True,
                 purge_step: int | None = None) -> None:
        """``purge_step``: on a resume, the first env step not covered by the checkpoint;
        TensorBoard hides events the dead run logged from there on (they are redone), as
        the driver drops those rows from ``metrics.jsonl``."""
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / METRICS_FILE
        self._file = self.path.open("a")
        self._writer: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard not installed: metrics.jsonl still has it all
                pass
            else:
                self._writer = SummaryWriter(str(self.run_dir / TENSORBOARD_DIR),
                                             purge_step=purge_step)

    def write(self, row: dict[str, Any]) -> None:
        """One row: a JSON line (non-JSON numbers such as numpy floats become floats) and a
        scalar per finite numeric value at step ``row["env_steps"]`` (0 if absent)."""
        self._file.write(json.dumps(row, default=float) + "\n")
        self._file.flush()
        if self._writer is None:
            return
        step = int(row.get("env_steps", 0))
        for key, value in row.items():
            number = _finite_number(value)
            if number is not None and key != "env_steps":
                self._writer.add_scalar(key, number, global_step=step)
        self._writer.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def read_metrics(run_dir: Path | str) -> list[dict[str, Any]]:
    """The rows of ``run_dir/metrics.jsonl`` in order (NaN comes back as ``float('nan')``).

    Raises FileNotFoundError if the run directory or its metrics file is missing. A torn last
    line (a run killed mid-write) is skipped; a malformed line elsewhere is a ValueError.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory {run_dir} does not exist")
    path = run_dir / METRICS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no {METRICS_FILE}; is it a prefdist run "
                                "directory, and has its first policy update finished?")
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    rows: list[dict[str, Any]] = []
    for i, line in enumerate(lines):
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}:{i + 1} is not valid JSON ({e})") from None
        if not isinstance(row, dict):
            raise ValueError(f"{path}:{i + 1} is not a JSON object")
        rows.append(row)
    return rows


def mean(xs: list[float]) -> float:
    return float(np.mean(xs)) if xs else math.nan


def update_row(update: int, env_steps: int, rollouts: list[Rollout], batch: RolloutBatch,
               stats: dict[str, float], timings: dict[str, float], worker_restarts: int,
               workers_live: int) -> dict[str, Any]:
    """The metrics row of one policy update: progress, true return and reward per step (the
    oracle's, never given to the learner), where the round's time went, the learner's
    figures and, where the rewards were r̂, how r̂ compares with the true reward."""
    episodes = [e.true_return for r in rollouts for e in r.episodes]
    row: dict[str, Any] = {
        "update": update,
        "env_steps": env_steps,
        "wall_seconds": round(timings["wall"], 2),
        "true_return": mean(episodes),
        # The oracle's reward per env step: the measure where episodes never end (Atari: the
        # agent plays one endless game), and comparable across runs.
        "true_reward_per_step": float(np.mean([r.true_rewards.mean() for r in rollouts])),
        "policy_version": min(r.policy_version for r in rollouts),
        "worker_restarts": worker_restarts,
        "workers_live": workers_live,
        # Where a round's time goes (tools/bench/scaling.py): waiting for the rollouts, of
        # that the slowest worker's own time and its r̂ inference, and the learner's update
        # with the weights fetch.
        "time/gather": round(timings["gather"], 4),
        "time/worker": round(max(r.seconds for r in rollouts), 4),
        "time/reward_inference": round(max(r.reward_seconds for r in rollouts), 4),
        "time/update": round(timings["update"], 4),
        **{f"rl/{k}": v for k, v in stats.items()},
        "steps_per_second": round(timings["steps_per_second"], 1),
    }
    if min(r.reward_version for r in rollouts) >= 0:  # rewards from r̂
        pred = batch.rewards.ravel()
        true = np.concatenate([r.true_rewards for r in rollouts], axis=1).ravel()
        row["reward_version_used"] = min(r.reward_version for r in rollouts)
        row["predicted_reward_mean"] = float(pred.mean())
        row["reward_pearson"] = (float(np.corrcoef(pred, true)[0, 1])
                                 if pred.std() > 0 and true.std() > 0 else math.nan)
    return row


def run_summary(config: RunConfig, task: str, placement: str, workers: WorkerGroup,
                identities: dict[str, dict[str, Any]], row: dict[str, Any],
                returns: list[float], rates: Iterable[float], wall: float) -> dict[str, Any]:
    """``summary.json``: the run's final figures (``row``: the last update's metrics row) and
    where its roles ran."""
    return {
        "task": task, "feedback": config.feedback, "placement": placement,
        "workers": config.workers, "seed": config.seed, "env_steps": row.get("env_steps", 0),
        "labels": row.get("labels", 0),
        "true_return_final": mean(returns[-16:]),
        "true_reward_per_step_final": mean(list(rates)),
        "heldout_accuracy": row.get("heldout_accuracy", math.nan),
        "reward_pearson": row.get("reward_pearson", math.nan),
        "wall_seconds": round(wall, 1),
        "steps_per_second": row.get("steps_per_second", math.nan),
        "worker_restarts": workers.restarts,
        "worker_nodes": sorted(workers.nodes),
        # Where the learner and reward model ran: the driver's node (the head).
        "role_nodes": {"driver": current_node(), **{
            name: who["node"] for name, who in identities.items()}},
        # And the devices they, and the env workers, computed on.
        "role_devices": {name: who.get("device", "cpu") for name, who in identities.items()},
        "worker_devices": sorted({str(w.get("device", "cpu")) for w in workers.identities}),
    }
