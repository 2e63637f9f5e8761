"""Labels and reward models that outlive a run.

- ``prefdist labels export RUN_DIR`` (:func:`export_labels`): the run's comparisons with
  their segments (and, with ``--clips``, the clips labelers were shown) in the open format of
  ``docs/labels_format.md`` (:mod:`prefdist.labels.export`).
- ``--set init_labels=EXPORT``: a new run imports an export into its label store before its
  reward model fits (:func:`import_into`); the imported labels count toward its label
  schedule as labels it already has.
- ``--set init_reward=RUN_DIR``: a new run's reward model starts from the weights and
  normalisation of RUN_DIR's latest checkpoint, and skips pretraining.

:func:`check_init` checks both against the new run's task, spaces and reward nets before the
run writes anything; every mismatch is a ValueError naming what differs.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from prefdist import __version__
from prefdist.envs.tasks import TaskSpec, make_env
from prefdist.labels.export import (
    ExportedComparison,
    LabelFormatError,
    check_labels,
    read_labels,
    write_labels,
)
from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.render.clip_store import read_clip_index
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.runtime.checkpoint import load_checkpoint
from prefdist.runtime.config import RunConfig
from prefdist.runtime.run_dir import LABELS_FILE, RunDir

__all__ = ["InitError", "InitSources", "check_init", "default_export_path", "describe_space",
           "export_labels", "import_into", "pretrains"]


class InitError(ValueError):
    """``init_labels`` or ``init_reward`` cannot start this run (missing, corrupt, or made
    for another task, spaces or reward nets); the message names the setting and what
    differs."""


# ------------------------------------------------------------------------------------ spaces

def _bound(values: np.ndarray) -> Any:
    """A Box bound as JSON: one number when every entry is the same, else nested lists."""
    flat = np.asarray(values, dtype=np.float64).ravel()
    if flat.size and np.all(flat == flat[0]):
        return float(flat[0])
    return np.asarray(values, dtype=np.float64).tolist()


def describe_space(space: gym.Space) -> dict[str, Any]:
    """A Gymnasium space as the export's manifest records it (docs/labels_format.md)."""
    if isinstance(space, gym.spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype),
                "low": _bound(space.low), "high": _bound(space.high)}
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, gym.spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist(),
                "dtype": str(space.dtype)}
    return {"type": type(space).__name__, "repr": repr(space)}


def _space_differences(what: str, ours: dict[str, Any], theirs: Any) -> list[str]:
    if not isinstance(theirs, dict):
        return [f"{what} space: not recorded there"]
    if all(_same(ours.get(key), theirs.get(key)) for key in set(ours) | set(theirs)):
        return []
    return [f"{what} space {_short(theirs)} there, {_short(ours)} here"]


def _short(space: dict[str, Any]) -> str:
    fields = ", ".join(f"{k} {v}" for k, v in space.items() if k != "type")
    return f"{space.get('type')}({fields})"


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def _spaces(task: TaskSpec) -> tuple[gym.Space, gym.Space]:
    env = make_env(task)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _task_differences(env_id: Any, env_kwargs: Any, segment_length: Any, spaces: Any,
                      task: TaskSpec, obs_space: gym.Space, act_space: gym.Space) -> list[str]:
    """What differs between a task recorded elsewhere and this run's (``segment_length``
    None: not compared). The task's name may differ: a preset and its env id alike."""
    problems = []
    if env_id != task.env_id:
        problems.append(f"env {env_id!r} there, {task.env_id!r} here")
    elif (env_kwargs or {}) != dict(task.env_kwargs):
        problems.append(f"env_kwargs {env_kwargs!r} there, {dict(task.env_kwargs)!r} here")
    if segment_length is not None and segment_length != task.segment_length:
        problems.append(f"segment length {segment_length!r} there, {task.segment_length} here")
    spaces = spaces if isinstance(spaces, dict) else {}
    problems += _space_differences("observation", describe_space(obs_space),
                                   spaces.get("observation"))
    problems += _space_differences("action", describe_space(act_space), spaces.get("action"))
    return problems


# ------------------------------------------------------------------------------------ export

def default_export_path(run_dir: Path | str) -> Path:
    """Where ``prefdist labels export RUN_DIR`` writes without ``--out``: ``RUN_DIR-labels``
    beside the run directory."""
    run_dir = Path(run_dir)
    return run_dir.with_name(run_dir.name + "-labels")


def export_labels(run_dir: Path | str, out: Path | str | None = None,
                  clips: bool = False) -> dict[str, Any]:
    """Write every comparison stored in ``run_dir`` with the segments it compares (and with
    ``clips``, their rendered clips) to ``out`` (default :func:`default_export_path`).
    Nothing in the run directory changes, so a live run can be exported. Returns what was
    written (path and counts). FileNotFoundError / FileExistsError / ValueError name what is
    wrong, and then nothing is written."""
    from prefdist.runtime.evaluate import load_task

    rd = RunDir(run_dir)
    out = Path(out) if out is not None else default_export_path(rd.path)
    resolved = rd.read_config()  # no directory, no config.json: FileNotFoundError
    if not rd.labels.is_file():
        raise FileNotFoundError(f"{rd.path} has no label store ({LABELS_FILE}); a run with "
                                "--feedback true-reward stores no labels")
    if out.exists() or out.is_symlink():
        raise FileExistsError(f"{out} already exists; pass another --out (an export never "
                              "replaces anything)")
    if clips and not rd.clips.is_dir():
        raise FileNotFoundError(f"{rd.path} has no clips ({rd.clips.name}/); only a run with "
                                "--feedback human renders them: export without --clips")
    task = load_task(rd.path)
    obs_space, act_space = _spaces(task)
    run = resolved.get("run") if isinstance(resolved.get("run"), dict) else {}
    header = {
        "prefdist_version": __version__, "exported_at": round(time.time(), 3),
        "run": {"dir": str(rd.path.resolve()),
                **{k: run.get(k) for k in ("task", "feedback", "seed", "labels", "steps")}},
        "task": asdict(task), "env_id": task.env_id, "segment_length": task.segment_length,
        "spaces": {"observation": describe_space(obs_space),
                   "action": describe_space(act_space)},
    }
    # Not migrated: an export reads the store as it is and changes nothing.
    with LabelStore(rd.labels, migrate=False) as store:
        records = store.comparisons()
        if not records:
            raise ValueError(f"{rd.labels} holds no labels yet; nothing to export")
        imported = store.imported_seqs()
        order = list(dict.fromkeys(sid for r in records for sid in (r.left_id, r.right_id)))
        index = read_clip_index(rd.clips) if clips else {}
        chosen = {sid: index[sid] for sid in order if sid in index}
        comparisons = [ExportedComparison(**asdict(r), imported=r.seq in imported)
                       for r in records]
        path = write_labels(out, header, order, store.get_segment, comparisons, chosen)
    return {"out": str(path), "comparisons": len(comparisons), "segments": len(order),
            "clips": len(chosen)}


# ------------------------------------------------------------------- starting a run from them

@dataclass(frozen=True)
class InitSources:
    """What a new run starts from, checked against it (:func:`check_init`)."""

    labels: Path | None = None  # the export directory (init_labels)
    label_count: int = 0  # comparisons in it
    reward: dict[str, Any] | None = None  # RewardModel.get_weights() (init_reward)
    reward_from: Path | None = None  # the run directory they came from


def pretrains(config: RunConfig) -> bool:
    """Whether a new run with ``config`` pretrains its reward model before RL: not on the
    true reward, and not from a trained reward model (``init_reward``), which RL starts on
    at once (the initial labels the schedule owes are still asked for, and fitted on as they
    arrive)."""
    return config.feedback != "true-reward" and not config.init_reward


def check_init(config: RunConfig, task: TaskSpec, spec: RewardNetSpec) -> InitSources | None:
    """Check ``init_labels`` and ``init_reward`` against the new run (its task, and its
    reward nets ``spec`` with their spaces), reading nothing into it; None when it has
    neither. Every problem is an :class:`InitError` naming the setting and what differs."""
    if not config.init_labels and not config.init_reward:
        return None
    obs_space, act_space = spec.obs_space, spec.act_space
    labels, count = None, 0
    if config.init_labels:
        try:
            labels, manifest, headers = check_labels(config.init_labels)
        except (LabelFormatError, FileNotFoundError) as e:
            raise InitError(f"init_labels: {e}") from None
        problems = _task_differences(manifest["env_id"], manifest["task"].get("env_kwargs"),
                                     manifest["segment_length"],
                                     manifest["spaces"], task, obs_space, act_space)
        for key, space in (("obs", obs_space), ("acts", act_space)):
            shape = list(headers[key][0][2:])
            if not problems and space.shape is not None and shape != list(space.shape):
                problems.append(f"{key} arrays of shape {shape} per step, {list(space.shape)} "
                                "here")
        if problems:
            raise InitError(f"init_labels: {labels} does not fit this run's task "
                             f"{task.name!r}: {'; '.join(problems)}")
        labels = labels.resolve()  # the reward model's process may have another cwd
        count = len(manifest["comparisons"])
    weights, source = None, None
    if config.init_reward:
        source = Path(config.init_reward).resolve()
        weights = _reward_weights(source, task, obs_space, act_space, spec)
    return InitSources(labels, count, weights, source)


def _reward_weights(source: Path, task: TaskSpec, obs_space: gym.Space, act_space: gym.Space,
                    spec: RewardNetSpec) -> dict[str, Any]:
    from prefdist.runtime.evaluate import load_task

    where = f"init_reward: {source}"
    try:
        RunDir(source).read_config()
        theirs = load_task(source)
    except (FileNotFoundError, ValueError) as e:
        raise InitError(f"init_reward: {e}") from None
    their_obs, their_acts = _spaces(theirs)
    # Not the segment length: r̂ is per step, whatever length of clips it was fitted on.
    problems = _task_differences(theirs.env_id, dict(theirs.env_kwargs), None,
                                 {"observation": describe_space(their_obs),
                                  "action": describe_space(their_acts)},
                                 task, obs_space, act_space)
    if problems:
        raise InitError(f"{where} was trained on task {theirs.name!r}, which does not fit "
                         f"this run's {task.name!r}: {'; '.join(problems)}")
    try:
        state = load_checkpoint(RunDir(source).checkpoint)
    except ValueError as e:
        raise InitError(f"init_reward: {e}") from None
    reward = state.get("reward")
    if not isinstance(reward, dict) or "model" not in reward:
        raise InitError(f"{where} has no reward model (a --feedback true-reward run)")
    weights = reward["model"]
    if int(weights.get("version", 0)) == 0:
        raise InitError(f"{where}: its checkpoint holds a reward model not fitted yet "
                         "(written before pretraining ended); let it train further first")
    members = len(np.asarray(weights["norm_mean"]))
    if members != spec.members:
        raise InitError(f"{where} has an ensemble of {members} members, this run "
                         f"{spec.members}: pass --set members={members}")
    expected = {k: tuple(v.shape) for k, v in RewardModel(spec).nets.state_dict().items()}
    got = {k: tuple(np.shape(v)) for k, v in weights["nets"].items()}
    differ = [f"{k} {list(got[k]) if k in got else 'absent'} there, {list(shape)} here"
              for k, shape in expected.items() if got.get(k) != shape]
    differ += [f"{k} there, absent here" for k in got if k not in expected]
    if differ:
        raise InitError(f"{where}: its reward nets differ from this run's (another "
                         f"architecture): {'; '.join(differ[:4])}")
    # The new run's first version: receivers of its weights stream take it at once.
    return {**weights, "version": 1}


def import_into(store: LabelStore, path: Path | str) -> list[ComparisonRecord]:
    """Import the export at ``path`` into ``store`` (see :meth:`LabelStore.import_labels`:
    segments, comparisons with their ids, labelers, sources and times, and a record of the
    import under the meta key ``imported``); returns the comparisons as stored."""
    try:
        export = read_labels(path)
    except LabelFormatError as e:
        raise ValueError(f"init_labels: {e}") from None
    provenance = {"from": str(export.path.resolve()),
                  "run": export.manifest.get("run"),
                  "format_version": export.manifest["format_version"],
                  "imported_at": round(time.time(), 3)}
    items = [{"left_id": c.left_id, "right_id": c.right_id, "choice": c.choice,
              "labeler": c.labeler, "source": c.source, "request_id": c.request_id,
              "query_id": c.query_id, "mu": c.mu, "created_at": c.created_at}
             for c in export.comparisons]
    return store.import_labels(export.segments, items, provenance)

