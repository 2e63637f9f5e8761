"""Bring your own RL: SB3 PPO under imitation's preference comparisons, against the same
PPO fed by prefdist (``prefdist serve`` + ``PreferenceVecEnv``), against PPO on the true
reward: one task, one budget, one machine, one arm at a time.

Arms (same SB3 PPO and rl-zoo hyperparameters in all three, see ``byo_common.TASKS``):

* ``imitation``: imitation 1.x ``PreferenceComparisons`` with its synthetic gatherer
  (``byo_imitation.py``, run in imitation's own venv; its settings are in its docstring);
* ``prefdist``: ``prefdist serve TASK`` (synthetic oracle, the run's defaults) in a
  subprocess, and PPO on ``PreferenceVecEnv(make_vec_env(...), target=, token=)``, which
  streams the agent's segments to the service and rewards it with r̂ from the local replica
  of the run's reward model;
* ``true``: PPO on the env's own reward.

For each it prints ``return`` (mean true return of the final policy, acting
deterministically, over ``--eval-episodes`` episodes with reset seeds 10,000+), wall-clock
seconds of training (eval excluded; for ``prefdist`` from the first step, after the service
is up; for ``imitation`` from building its reward net, after the imports), the CPU seconds
used meanwhile (for ``prefdist`` the agent's and the service's processes together: a figure
that moves less than wall-clock time on a loaded machine), env steps per second (PPO's
steps / wall-clock seconds) and labels used. Every arm takes the same number of PPO steps:
the budget rounded up to whole updates spread over imitation's training rounds
(``BenchTask.rl_steps``). The last line is ``key=value`` pairs: ``return_gap = prefdist -
imitation``, ``return_ratio = (prefdist - random) / (imitation - random)`` (``random``: the
uniformly random policy's mean return on the same eval episodes, so it reads the same for
negative rewards; nan while imitation's is not above random), ``sps_ratio = prefdist steps/s /
imitation steps/s``, and ``target_met`` (prefdist's return at least imitation's, at least
2x its steps/s).

imitation 1.0.1 pins gymnasium 0.29 and SB3 2.2, which conflict with this project's venv
(gymnasium 1.x), so it gets a venv of its own, with the CPU torch this machine already has
(check that the dry run lists no ``nvidia-*`` package and a ``+cpu`` torch)::

    python3 -m venv /work/venv-imitation
    /work/venv-imitation/bin/pip install --dry-run torch==2.13.0 imitation==1.0.1 \
        'numpy<2' 'mujoco<3.3' imageio
    /work/venv-imitation/bin/pip install torch==2.13.0 imitation==1.0.1 \
        'numpy<2' 'mujoco<3.3' imageio

(gymnasium 0.29 was released before numpy 2 and MuJoCo 3.3: the pins keep it on versions
it knew; its MuJoCo envs import imageio, which imitation does not pull in.) The
bench finds that interpreter by ``--imitation-python PATH`` (default
``$PREFDIST_IMITATION_PYTHON``, else ``/work/venv-imitation/bin/python``). In that venv
HalfCheetah is ``HalfCheetah-v4`` (gymnasium 0.29 has no v5): the same model, observation
and reward as the v5 the other arms use. This project's venv needs the ``sb3`` extra
(``pip install -e '.[sb3]'``).

Examples::

    python tools/bench/byo.py --task pendulum        # 200 labels, 100k steps
    python tools/bench/byo.py --task half-cheetah    # 700 labels, 200k steps
    python tools/bench/byo.py --smoke                # tiny budget: checks the arms run
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from byo_common import TASKS, BenchTask, evaluate, make_ppo

from prefdist.integrations.runs import ServedRun, labels_in, serve_run

HERE = Path(__file__).resolve().parent
DEFAULT_IMITATION_PYTHON = "/work/venv-imitation/bin/python"


def arm_imitation(task: BenchTask, args: argparse.Namespace) -> dict[str, Any]:
    python = args.imitation_python
    if not Path(python).exists():
        raise SystemExit(f"--imitation-python {python}: no such interpreter; make imitation's "
                         "venv as this file's docstring says")
    cmd = [python, str(HERE / "byo_imitation.py"), "--task", args.task, "--steps",
           str(args.steps), "--labels", str(args.labels), "--iterations", str(args.iterations),
           "--seed", str(args.seed), "--eval-episodes", str(args.eval_episodes)]
    env = {**os.environ, "TQDM_DISABLE": "1", "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)  # nothing of this project's venv in imitation's
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"imitation arm failed ({done.returncode}):\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _vec_env(task: BenchTask, seed: int) -> Any:
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env(task.env_id, n_envs=task.n_envs, seed=seed)


def _normalized(task: BenchTask, venv: Any) -> tuple[Any, Any]:
    """rl-zoo's ``normalize: true``: VecNormalize outermost, on what the agent is given."""
    if not task.normalize:
        return venv, None
    from stable_baselines3.common.vec_env import VecNormalize

    norm = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=task.ppo["gamma"])
    return norm, norm


def _finish(arm: str, task: BenchTask, model: Any, norm: Any, wall: float, cpu: float,
            labels: int, args: argparse.Namespace) -> dict[str, Any]:
    if norm is not None:
        norm.training = False
    return {"arm": arm, "return": evaluate(model, task.env_id, args.eval_episodes, 10_000, norm),
            "wall_s": wall, "cpu_s": cpu, "steps": int(model.num_timesteps), "labels": labels,
            "env_id": task.env_id}


def process_cpu(pid: int) -> float:
    """CPU seconds (user + system, all threads) that process ``pid`` has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def arm_true(task: BenchTask, args: argparse.Namespace) -> dict[str, Any]:
    venv, norm = _normalized(task, _vec_env(task, args.seed))
    started, cpu = time.perf_counter(), time.process_time()
    model = make_ppo(venv, task, args.seed)
    model.learn(total_timesteps=args.steps)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    result = _finish("true", task, model, norm, wall, cpu, 0, args)
    venv.close()
    return result


def serving(task: BenchTask, run_dir: Path, args: argparse.Namespace
            ) -> AbstractContextManager[ServedRun]:
    """``prefdist serve`` on a free port of 127.0.0.1 until the block ends (its output in
    ``serve.log`` beside the run directory)."""
    serve_args = ["--steps", str(args.steps), "--labels", str(args.labels),
                  "--seed", str(args.seed)]
    for kv in args.set:
        serve_args += ["--set", kv]
    return serve_run(task.preset, run_dir, *serve_args, log=run_dir.parent / "serve.log")


def arm_prefdist(task: BenchTask, args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    from prefdist.integrations import PreferenceVecEnv

    run_dir = workdir / "prefdist-run"
    with serving(task, run_dir, args) as run:
        address, token, pid = run.address, run.token, run.process.pid
        started = time.perf_counter()
        cpu = time.process_time() + process_cpu(pid)
        pref = PreferenceVecEnv(_vec_env(task, args.seed), target=address, token=token)
        venv, norm = _normalized(task, pref)
        model = make_ppo(venv, task, args.seed)
        model.learn(total_timesteps=args.steps)
        wall = time.perf_counter() - started
        cpu = time.process_time() + process_cpu(pid) - cpu  # the agent's and the service's
        venv.close()
    return _finish("prefdist", task, model, norm, wall, cpu, labels_in(run_dir), args)


def random_return(task: BenchTask, episodes: int, seed: int) -> float:
    env = gym.make(task.env_id)
    env.action_space.seed(seed)
    returns = []
    for i in range(episodes):
        env.reset(seed=10_000 + i)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=sorted(TASKS), default="pendulum")
    p.add_argument("--steps", type=int, help="PPO env steps (default: the task's)")
    p.add_argument("--labels", type=int, help="label budget (default: the task's)")
    p.add_argument("--iterations", type=int,
                   help="imitation's num_iterations (default: the task's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--arms", default="imitation,prefdist,true",
                   help="comma-separated subset of imitation,prefdist,true")
    p.add_argument("--imitation-python",
                   default=os.environ.get("PREFDIST_IMITATION_PYTHON", DEFAULT_IMITATION_PYTHON),
                   help="the python of imitation's venv (see the docstring)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra settings for `prefdist serve`")
    p.add_argument("--smoke", action="store_true",
                   help="tiny budget (Pendulum, 2 PPO updates, 10 labels, 2 eval episodes)")
    p.add_argument("--keep", help="keep prefdist's run directory under this folder")
    args = p.parse_args(argv)
    if args.smoke:
        args.task, args.steps, args.labels, args.iterations = "pendulum", 1, 10, 1
        args.eval_episodes = 2
    task = TASKS[args.task]
    args.labels = task.labels if args.labels is None else args.labels
    args.iterations = task.iterations if args.iterations is None else args.iterations
    args.steps = task.rl_steps(task.steps if args.steps is None else args.steps,
                               args.iterations)
    arms = args.arms.split(",")
    unknown = set(arms) - {"imitation", "prefdist", "true"}
    if unknown:
        raise SystemExit(f"--arms: unknown arm(s) {sorted(unknown)}")
    print(f"{task.env_id}: {args.steps} PPO steps, {args.labels} labels, seed {args.seed}, "
          f"imitation iterations {args.iterations}, load {os.getloadavg()[0]:.1f}", flush=True)

    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(args.keep or tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        for arm in arms:
            if arm == "imitation":
                r = arm_imitation(task, args)
            elif arm == "prefdist":
                r = arm_prefdist(task, args, workdir)
            else:
                r = arm_true(task, args)
            r["sps"] = r["steps"] / r["wall_s"]
            results[arm] = r
            print(f"{arm:>9}: return {r['return']:9.1f}  wall {r['wall_s']:7.1f} s  "
                  f"cpu {r['cpu_s']:7.1f} s  "
                  f"{r['sps']:7.0f} steps/s  steps {r['steps']}  labels {r['labels']}  "
                  f"({r['env_id']}, load {os.getloadavg()[0]:.1f})", flush=True)

    out: dict[str, float] = {}
    for arm, r in results.items():
        out[f"{arm}_return"] = r["return"]
        out[f"{arm}_sps"] = r["sps"]
    if "imitation" in results and "prefdist" in results:
        base = random_return(task, args.eval_episodes, args.seed)
        imit, pref = results["imitation"], results["prefdist"]
        out["random_return"] = base
        out["return_gap"] = pref["return"] - imit["return"]
        out["return_ratio"] = ((pref["return"] - base) / (imit["return"] - base)
                               if imit["return"] > base else float("nan"))
        out["sps_ratio"] = pref["sps"] / imit["sps"]
        out["target_met"] = float(pref["return"] >= imit["return"] and out["sps_ratio"] >= 2)
    print(" ".join(f"{k}={v:.3f}" if k != "target_met" else f"{k}={bool(v)}"
                   for k, v in out.items()), flush=True)
    return out


if __name__ == "__main__":
    main()
