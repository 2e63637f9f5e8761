"""Throughput of the learner, the reward model and both pipelines on each device present:
what a GPU buys, part by part.

For each device (the CPU, and CUDA where torch sees one; ``--devices`` to choose), with
torch on one thread, as the roles of a run use it:

* ``a2c_updates_per_s``: A2C updates per second of the paper's CNN policy on its batch of
  16 envs x 5 steps, Pong-shaped frames ((4, 84, 84) uint8, 6 actions);
* ``fit_frames_per_s``: frames per second through reward-CNN training steps (the paper's
  ensemble of 3, 25-step segments, ``--fit-batch`` comparisons per member and step: each
  step is members x batch x 2 x 25 frames forward and backward);
* ``infer_frames_per_s``: r̂ inference (eval mode) in batches of ``--infer-batch`` frames;
* ``atari_sps``: the Atari pipeline, ``prefdist train pong`` with the synthetic oracle, its
  16 workers of 1 env as Ray actors (``--atari-workers``), the learner and the reward
  model on the device: RL env steps per second (pretraining excluded), as
  tools/bench/atari.py measures it;
* ``mujoco_sps``: the same for ``prefdist train half-cheetah`` (TRPO, the paper's MLP
  ensemble), as tools/bench/learning.py measures it.

Each run is a ``prefdist train`` subprocess on a fresh private Ray (``RAY_ADDRESS=local``).
Env workers stay on CPUs (``worker_device=cpu``): the device is the learner's and the
reward model's. The last line is ``key=value`` pairs, keys prefixed by the device. On one
GPU and 16 cores the defaults take about 5 minutes::

    python tools/bench/device.py

A smoke test on a small machine (about 2 minutes on 2 cores; 2 Atari workers)::

    python tools/bench/device.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

# Pong's observations as the project's Atari stack gives them, and its action count.
FRAMES = (4, 84, 84)
ACTIONS = 6
SEGMENT = 25  # the paper's Atari clip length
PARTS = ("a2c", "fit", "infer", "atari", "mujoco")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def rate(step: Callable[[], Any], device: torch.device, min_repeats: int,
         min_seconds: float) -> float:
    """Calls of ``step`` per second: one warm-up call, then at least ``min_repeats`` calls
    and ``min_seconds`` seconds."""
    step()
    _sync(device)
    started, calls = time.perf_counter(), 0
    while calls < min_repeats or time.perf_counter() - started < min_seconds:
        step()
        calls += 1
    _sync(device)
    return calls / (time.perf_counter() - started)


def spaces() -> tuple[Any, Any]:
    import gymnasium as gym

    return gym.spaces.Box(0, 255, FRAMES, np.uint8), gym.spaces.Discrete(ACTIONS)


def a2c_updates_per_s(device: torch.device, min_seconds: float, amp: str) -> float:
    """A2C steps of the CNN policy on one random 16 x 5 batch."""
    from prefdist.rl.a2c import A2CConfig
    from prefdist.rl.buffers import RolloutBatch
    from prefdist.rl.policies import make_policy
    from prefdist.rl.registry import make_learner

    obs_space, act_space = spaces()
    rng = np.random.default_rng(0)
    n_steps, n_envs = 5, 16
    policy = make_policy(obs_space, act_space, seed=0).to(device)
    learner = make_learner(policy, A2CConfig(), amp=amp)
    flat = (n_steps, n_envs)
    batch = RolloutBatch(
        obs=rng.integers(0, 256, (*flat, *FRAMES), dtype=np.uint8),
        actions=rng.integers(0, ACTIONS, flat), log_probs=np.zeros(flat, np.float32),
        values=np.zeros(flat, np.float32), rewards=rng.normal(size=flat).astype(np.float32),
        dones=np.zeros(flat, np.float32), truncation_values=np.zeros(flat, np.float32),
        last_values=np.zeros(n_envs, np.float32))
    return rate(lambda: learner.update(batch), device, 3, min_seconds)


def reward_model(device: torch.device) -> Any:
    from prefdist.reward.model import RewardModel, RewardNetSpec

    obs_space, act_space = spaces()
    return RewardModel(RewardNetSpec(obs_space, act_space, members=3, target_std=0.05),
                       seed=0, device=device)


def fit_frames_per_s(device: torch.device, batch: int, min_seconds: float, amp: str) -> float:
    """Training steps of the reward CNN ensemble, in frames per second. The data is
    ``batch`` comparisons of random segments, so one round of one epoch is one step; each
    round's evaluation is cut to 2 comparisons (``eval_max=1``) so it barely counts."""
    from prefdist.reward.fitting import FitConfig, RewardFitter

    model = reward_model(device)
    fitter = RewardFitter(model, FitConfig(batch_size=batch, eval_max=1), seed=0, amp=amp)
    rng = np.random.default_rng(0)
    segments = max(4, batch // 2)
    for i in range(segments):
        fitter.add_segment(f"s{i}", rng.integers(0, 256, (SEGMENT, *FRAMES), dtype=np.uint8),
                           rng.integers(0, ACTIONS, SEGMENT))
    for k in range(batch):
        left, right = rng.choice(segments, 2, replace=False)
        fitter.add_comparison(f"s{left}", f"s{right}", (1.0, 0.0) if k % 2 else (0.0, 1.0))
    frames = model.members * batch * 2 * SEGMENT
    return frames * rate(lambda: fitter.train(epochs=1.0), device, 2, min_seconds)


def infer_frames_per_s(device: torch.device, batch: int, min_seconds: float) -> float:
    model = reward_model(device)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (batch, *FRAMES), dtype=np.uint8)
    acts = rng.integers(0, ACTIONS, batch)
    return batch * rate(lambda: model.predict(obs, acts), device, 3, min_seconds)


def pipeline_sps(preset: str, device: str, steps: int, labels: int, sets: list[str],
                 workdir: Path, timeout: float) -> dict[str, Any]:
    """``prefdist train PRESET`` with the oracle, learner and reward model on ``device``, in
    a subprocess on a fresh private Ray; the RL phase's steps per second from its summary."""
    run_dir = workdir / f"{preset}-{device.replace(':', '')}"
    cmd = [sys.executable, "-m", "prefdist", "train", preset, "--feedback", "oracle",
           "--steps", str(steps), "--labels", str(labels), "--run-dir", str(run_dir),
           "--quiet", "--set", "pretrain_epochs=1", "--set", "checkpoint_every=0",
           "--set", f"learner_device={device}", "--set", f"reward_device={device}"]
    for s in sets:
        cmd += ["--set", s]
    env = {**os.environ, "RAY_ADDRESS": "local"}
    started = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{tail}")
    summary = json.loads((run_dir / "summary.json").read_text())
    return {"sps": float(summary["steps_per_second"]), "wall": time.perf_counter() - started,
            "devices": summary.get("role_devices", {})}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--devices", default="",
                   help="comma-separated device settings (default: cpu, and cuda if present)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"any of {', '.join(PARTS)}")
    p.add_argument("--quick", action="store_true",
                   help="small sizes for a smoke test on a small machine (~2 minutes)")
    p.add_argument("--seconds", type=float, default=None,
                   help="least time per micro-benchmark (default 5; --quick 1)")
    p.add_argument("--fit-batch", type=int, default=None,
                   help="comparisons per member and fit step (default 64; --quick 8)")
    p.add_argument("--infer-batch", type=int, default=None,
                   help="frames per r̂ inference batch (default 1024; --quick 256)")
    p.add_argument("--atari-workers", type=int, default=None,
                   help="env workers of 1 env each (default the paper's 16; --quick 2)")
    p.add_argument("--atari-steps", type=int, default=None, help="default 8000; --quick 800")
    p.add_argument("--mujoco-steps", type=int, default=None, help="default 8192; --quick 2048")
    p.add_argument("--amp", default="off", help="mixed precision on CUDA: off, bf16, fp16")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per pipeline run")
    args = p.parse_args(argv)
    quick = args.quick
    seconds = args.seconds if args.seconds is not None else (1.0 if quick else 5.0)
    fit_batch = args.fit_batch or (8 if quick else 64)
    infer_batch = args.infer_batch or (256 if quick else 1024)
    atari_workers = args.atari_workers or (2 if quick else 16)
    atari_steps = args.atari_steps or (800 if quick else 8000)
    mujoco_steps = args.mujoco_steps or (2048 if quick else 8192)
    parts = [x for x in args.parts.split(",") if x]
    unknown = set(parts) - set(PARTS)
    if unknown:
        p.error(f"unknown parts {sorted(unknown)}; choose from {', '.join(PARTS)}")

    from prefdist.core.devices import resolve_device

    names = [d for d in args.devices.split(",") if d] or (
        ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    devices = {name: resolve_device(name, "--devices") for name in names}
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}, torch "
          f"{torch.__version__}, " + ", ".join(
              f"{n}: {torch.cuda.get_device_name(d) if d.type == 'cuda' else 'CPU'}"
              for n, d in devices.items()), flush=True)
    torch.set_num_threads(1)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-device-") as tmp:
        for name, device in devices.items():
            row: dict[str, float] = {}
            if "a2c" in parts:
                row["a2c_updates_per_s"] = a2c_updates_per_s(device, seconds, args.amp)
            if "fit" in parts:
                row["fit_frames_per_s"] = fit_frames_per_s(device, fit_batch, seconds,
                                                           args.amp)
            if "infer" in parts:
                row["infer_frames_per_s"] = infer_frames_per_s(device, infer_batch, seconds)
            sets = [f"amp={args.amp}"]
            if "atari" in parts:
                atari = pipeline_sps(
                    "pong", str(device), atari_steps, 10,
                    [*sets, "placement=ray", f"workers={atari_workers}", "envs_per_worker=1",
                     f"worker_cpus={min(1.0, (os.cpu_count() or 1) / atari_workers):g}"],
                    Path(tmp), args.timeout)
                row["atari_sps"] = atari["sps"]
                print(f"{name}: pong, {atari_workers} workers: {atari['sps']:.0f} steps/s "
                      f"(roles on {atari['devices']}; {atari['wall']:.0f} s)", flush=True)
            if "mujoco" in parts:
                mujoco = pipeline_sps("half-cheetah", str(device), mujoco_steps, 20, sets,
                                      Path(tmp), args.timeout)
                row["mujoco_sps"] = mujoco["sps"]
                print(f"{name}: half-cheetah: {mujoco['sps']:.0f} steps/s (roles on "
                      f"{mujoco['devices']}; {mujoco['wall']:.0f} s)", flush=True)
            print(f"{name}: " + "  ".join(f"{k} {v:.1f}" for k, v in row.items()), flush=True)
            results.update({f"{name.replace(':', '')}_{k}": round(v, 1) for k, v in row.items()})
    results.update(quick=quick, atari_workers=atari_workers, fit_batch=fit_batch,
                   infer_batch=infer_batch, amp=args.amp,
                   load_avg=round(os.getloadavg()[0], 2))
    print(" ".join(f"{k}={v}" for k, v in results.items()), flush=True)
    return results


if __name__ == "__main__":
    main()
    sys.exit(0)
