"""The learner, the reward model and the env workers on each device present (the ``devices``
fixture: the CPU always, CUDA where torch sees a GPU, skipped with the reason otherwise).

Each case computes on its device and compares with the same seeded computation on the CPU:
on the CPU the two agree exactly, on CUDA within float tolerance (TF32 convolutions are
turned off for the comparison, so the tolerance measures the device, not TF32). Weights
cross from a role on one device to a role on another as numpy, and a checkpoint written on
one device resumes on another.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefdist.envs.tasks import make_env, resolve_task
from prefdist.reward.fitting import FitConfig, RewardFitter
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.rl.a2c import A2CConfig
from prefdist.rl.buffers import RolloutBatch
from prefdist.rl.policies import make_policy
from prefdist.rl.ppo import PPOConfig
from prefdist.rl.registry import LearnerConfig, RLPreset, make_learner
from prefdist.rl.trpo import TRPOConfig
from prefdist.runtime.checkpoint import load_checkpoint, numpy_globals
from prefdist.runtime.config import rl_preset_for
from prefdist.runtime.roles import EnvWorker, LearnerRole
from prefdist.runtime.run import Run, RunConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

IMAGES = gym.spaces.Box(0, 255, (44, 44, 4), np.uint8)  # the smallest the reward CNN takes
ACTIONS = gym.spaces.Discrete(6)
VECTORS = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
TORQUE = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

LEARNERS: dict[str, tuple[gym.Space, gym.Space, LearnerConfig, int, int]] = {
    # The paper's Atari learner on its 16 x 5 batch (smaller frames), PPO and TRPO on MuJoCo
    # shaped data: spaces, config, envs, steps.
    "a2c-cnn": (IMAGES, ACTIONS, A2CConfig(), 16, 5),
    "ppo": (VECTORS, TORQUE, PPOConfig(n_epochs=2, minibatch_size=32), 4, 32),
    "trpo": (VECTORS, TORQUE, TRPOConfig(vf_epochs=2), 4, 32),
}


def need(device: str) -> None:
    if device.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip("needs CUDA: " + ("this torch is a CPU-only build"
                                       if torch.version.cuda is None
                                       else "torch sees no CUDA device here"))


@pytest.fixture(autouse=True)
def no_tf32() -> Iterator[None]:
    """Convolutions in full float32 on CUDA too, for comparisons with the CPU."""
    before = torch.backends.cudnn.allow_tf32
    torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32 = before


def assert_close(actual: Any, expected: Any, device: str, where: str = "",
                 rtol: float = 1e-4, atol: float = 1e-5) -> None:
    """Equal on the CPU; within float tolerance on another device."""
    if device == "cpu":
        rtol = atol = 0.0
    np.testing.assert_allclose(np.asarray(actual, dtype=np.float64),
                               np.asarray(expected, dtype=np.float64),
                               rtol=rtol, atol=atol, err_msg=where)


def seeded_batch(obs_space: gym.Space, act_space: gym.Space, n_envs: int, n_steps: int,
                 seed: int = 0) -> RolloutBatch:
    """A batch as a collector would give it, drawn by a CPU policy (the same on every
    device): observations, the policy's actions and their log-probs and values."""
    rng = np.random.default_rng(seed)
    shape = (n_steps, n_envs, *obs_space.shape)
    if obs_space.dtype == np.uint8:
        obs = rng.integers(0, 256, shape, dtype=np.uint8)
    else:
        obs = rng.normal(size=shape).astype(np.float32)
    policy = make_policy(obs_space, act_space, seed=seed)
    actions, log_probs, values = policy.act(obs.reshape(-1, *obs_space.shape),
                                            generator=torch.Generator().manual_seed(seed))
    flat = (n_steps, n_envs)
    return RolloutBatch(
        obs=obs, actions=actions.reshape(*flat, *actions.shape[1:]),
        log_probs=log_probs.reshape(flat), values=values.reshape(flat),
        rewards=rng.normal(size=flat).astype(np.float32),
        dones=(rng.random(flat) < 0.05).astype(np.float32),
        truncation_values=np.zeros(flat, np.float32),
        last_values=rng.normal(size=n_envs).astype(np.float32))


def learner_updates(algo: str, device: str, updates: int = 2, amp: str = "off"
                    ) -> tuple[list[dict[str, float]], dict[str, Any]]:
    obs_space, act_space, config, n_envs, n_steps = LEARNERS[algo]
    batch = seeded_batch(obs_space, act_space, n_envs, n_steps)
    policy = make_policy(obs_space, act_space, seed=0).to(device)
    learner = make_learner(policy, config, amp=amp)
    stats = [learner.update(batch) for _ in range(updates)]
    weights = policy.get_weights()
    weights["grad_scaler"] = learner.state_dict().get("grad_scaler", {})
    return stats, weights


@pytest.mark.parametrize("algo", sorted(LEARNERS))
def test_a_learner_update_on_each_device_agrees_with_the_cpu(devices: str, algo: str) -> None:
    stats, weights = learner_updates(algo, devices)
    assert weights["version"] == 2
    # What leaves the learner is numpy: nothing device-bound in a broadcast.
    assert all(isinstance(v, np.ndarray) for v in weights["state"].values())
    cpu_stats, cpu_weights = learner_updates(algo, "cpu")
    for name, value in cpu_weights["state"].items():
        assert_close(weights["state"][name], value, devices, f"{algo} {name}")
    for mine, theirs in zip(stats, cpu_stats, strict=True):
        assert mine.keys() == theirs.keys()
        for key in theirs:
            assert_close(mine[key], theirs[key], devices, f"{algo} {key}", rtol=1e-3,
                         atol=1e-4)


# -- the reward model -------------------------------------------------------------------------
REWARD_SPECS = {
    "mlp": RewardNetSpec(VECTORS, TORQUE, members=3),
    # No dropout: its masks come from each device's own RNG, which no comparison survives.
    "cnn": RewardNetSpec(IMAGES, ACTIONS, members=2, dropout=0.0, target_std=0.05),
}


def segments(spec: RewardNetSpec, n: int = 6, steps: int = 5) -> list[tuple[np.ndarray,
                                                                             np.ndarray]]:
    rng = np.random.default_rng(1)
    shape = (steps, *spec.obs_space.shape)
    out = []
    for _ in range(n):
        if spec.obs_space.dtype == np.uint8:
            obs = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            obs = rng.normal(size=shape).astype(np.float32)
        if isinstance(spec.act_space, gym.spaces.Discrete):
            acts = rng.integers(0, spec.act_space.n, steps)
        else:
            acts = rng.normal(size=(steps, *spec.act_space.shape)).astype(np.float32)
        out.append((obs, acts))
    return out


def fit_and_predict(kind: str, device: str, amp: str = "off"
                    ) -> tuple[dict[str, Any], np.ndarray, dict[str, Any]]:
    spec = REWARD_SPECS[kind]
    model = RewardModel(spec, seed=3, device=device)
    fitter = RewardFitter(model, FitConfig(batch_size=8), seed=3, amp=amp)
    segs = segments(spec)
    for i, (obs, acts) in enumerate(segs):
        fitter.add_segment(f"s{i}", obs, acts)
    for i in range(len(segs)):
        for j in range(i + 1, len(segs)):
            fitter.add_comparison(f"s{i}", f"s{j}", (1.0, 0.0) if (i + j) % 3 else (0.0, 1.0))
    stats = fitter.train(epochs=2.0)
    all_obs = np.stack([o for o, _ in segs])
    all_acts = np.stack([a for _, a in segs])
    model.update_normalisation(all_obs, all_acts)
    figures = {"train_loss": stats.train_loss, "val_loss": stats.val_loss, "l2": stats.l2}
    return figures, model.predict(all_obs, all_acts), model.get_weights()


@pytest.mark.parametrize("kind", sorted(REWARD_SPECS))
def test_a_reward_fit_round_and_predict_on_each_device_agree_with_the_cpu(
        devices: str, kind: str) -> None:
    figures, predicted, weights = fit_and_predict(kind, devices)
    assert predicted.dtype == np.float32 and predicted.shape == (6, 5)
    assert all(isinstance(v, np.ndarray) for v in weights["nets"].values())
    cpu_figures, cpu_predicted, cpu_weights = fit_and_predict(kind, "cpu")
    for key, value in cpu_figures.items():
        assert_close(figures[key], value, devices, key, rtol=1e-3, atol=1e-5)
    assert_close(predicted, cpu_predicted, devices, "r̂", rtol=1e-3, atol=1e-4)
    for name, value in cpu_weights["nets"].items():
        assert_close(weights["nets"][name], value, devices, name, atol=1e-4)


# -- mixed precision --------------------------------------------------------------------------
@pytest.mark.parametrize("amp", ["bf16", "fp16"])
@pytest.mark.parametrize("algo", ["a2c-cnn", "ppo"])
def test_mixed_precision_updates_are_float32_on_the_cpu_and_close_on_cuda(
        devices: str, algo: str, amp: str) -> None:
    stats, weights = learner_updates(algo, devices, amp=amp)
    full_stats, full = learner_updates(algo, devices)  # amp off, same device
    if devices == "cpu":  # a no-op: exactly the float32 update
        assert weights["grad_scaler"] == {}
    else:
        assert bool(weights["grad_scaler"]) == (amp == "fp16")  # fp16's loss scale is kept
    # Half-precision gradients differ by ~1%; Adam's normalised steps (PPO: 16 of lr 3e-4
    # here) can move a weight whose gradient is near 0 the other way each time.
    tolerance = ({"rtol": 5e-2, "atol": 5e-3 if algo == "a2c-cnn" else 1e-2}
                 if devices != "cpu" else {})
    for name, value in full["state"].items():
        assert_close(weights["state"][name], value, devices, f"{amp} {name}", **tolerance)
    for mine, theirs in zip(stats, full_stats, strict=True):
        for key in ("policy_loss", "value_loss", "entropy"):
            assert np.isfinite(mine[key])
            assert_close(mine[key], theirs[key], devices, f"{amp} {key}", rtol=5e-2, atol=5e-2)


@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_a_mixed_precision_reward_fit_is_float32_on_the_cpu_and_close_on_cuda(
        devices: str, amp: str) -> None:
    figures, predicted, _ = fit_and_predict("cnn", devices, amp=amp)
    full_figures, full_predicted, _ = fit_and_predict("cnn", devices)
    for key, value in full_figures.items():
        assert_close(figures[key], value, devices, key, rtol=5e-2, atol=5e-3)
    assert_close(predicted, full_predicted, devices, "r̂", rtol=5e-2, atol=5e-3)


# -- weights from one device to a worker on another ------------------------------------------
PAIRS = [("cpu", "cpu"), ("cuda", "cpu"), ("cpu", "cuda")]


@pytest.mark.parametrize(("source", "target"), PAIRS,
                         ids=[f"{s}-to-{t}" for s, t in PAIRS])
def test_weights_published_on_one_device_drive_a_worker_on_another(
        source: str, target: str) -> None:
    need(source)
    need(target)
    task = resolve_task("pendulum")
    env = make_env(task)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    rl = RLPreset(n_envs=2, n_steps=16, learner=rl_preset_for(task).learner)
    spec = RewardNetSpec(obs_space, act_space, members=2, target_std=task.reward_std)
    learner = LearnerRole(obs_space, act_space, rl, seed=0, device=source)
    learner.update(seeded_batch(obs_space, act_space, 2, 16))
    policy_weights = learner.weights()
    reward = RewardModel(spec, seed=5, device=source)
    reward.new_version()
    reward_weights = reward.get_weights()

    rollouts = {}
    for device in {target, "cpu"}:
        worker = EnvWorker(task, rl, spec, seed=0, device=device)
        try:
            rollouts[device] = worker.sync_and_rollout(policy_weights, reward_weights)
        finally:
            worker.close()
    rollout, cpu = rollouts[target], rollouts["cpu"]
    assert rollout.worker["device"].startswith(target)
    assert rollout.policy_version == 1 and rollout.reward_version == 1
    # The same envs and action noise: the same actions and r̂ up to float tolerance.
    assert_close(rollout.batch.actions, cpu.batch.actions, target, "actions")
    assert_close(rollout.batch.rewards, cpu.batch.rewards, target, "r̂", rtol=1e-3, atol=1e-5)


# -- checkpoints ------------------------------------------------------------------------------
def other(device: str) -> str:
    """The device a checkpoint written on ``device`` is resumed on: the CPU after CUDA, and
    after the CPU whatever "auto" finds (CUDA where there is one; the CPU again here)."""
    return "cpu" if device.startswith("cuda") else "auto"


def test_learner_state_from_one_device_loads_exactly_on_another(devices: str) -> None:
    obs_space, act_space, config, n_envs, n_steps = LEARNERS["a2c-cnn"]
    rl = RLPreset(n_envs=n_envs, n_steps=n_steps, learner=config)
    first = LearnerRole(obs_space, act_space, rl, seed=0, device=devices)
    first.update(seeded_batch(obs_space, act_space, n_envs, n_steps))
    state = first.state_dict()
    tensors = [v for v in _leaves(state) if isinstance(v, torch.Tensor)]
    assert tensors and all(t.device.type == "cpu" for t in tensors)
    second = LearnerRole(obs_space, act_space, rl, seed=1, device=other(devices))
    second.load_state_dict(state)
    again = second.state_dict()
    for mine, theirs in zip(_leaves(again), _leaves(state), strict=True):
        if isinstance(theirs, torch.Tensor):
            assert torch.equal(mine, theirs)
    assert second.weights()["version"] == 1


def _leaves(value: Any) -> list[Any]:
    if isinstance(value, dict):
        return [leaf for k in sorted(value, key=str) for leaf in _leaves(value[k])]
    if isinstance(value, list | tuple):
        return [leaf for v in value for leaf in _leaves(v)]
    return [value]


@pytest.mark.slow
def test_a_run_checkpointed_on_one_device_resumes_on_another(devices: str,
                                                             tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    first = RunConfig(task="pendulum", steps=2048, labels=12, pretrain_epochs=2,
                      fit_rounds_per_update=1, learner_device=devices, reward_device=devices)
    summary = Run(first, run_dir).run()
    assert set(summary["role_devices"].values()) == {
        "cpu" if devices == "cpu" else "cuda:0"}
    assert load_checkpoint(run_dir / "checkpoint.pt")["update"] == 2
    # Every tensor was written from the CPU: loaded as saved (no map_location), the file
    # needs no CUDA.
    with torch.serialization.safe_globals(numpy_globals()):
        raw = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    tensors = [v for v in _leaves(raw) if isinstance(v, torch.Tensor)]
    assert tensors and {t.device.type for t in tensors} == {"cpu"}

    second = other(devices)
    run = Run.resume(run_dir, ["steps=3072", "labels=16", f"learner_device={second}",
                               f"reward_device={second}"])
    resumed = run.run()
    assert resumed["env_steps"] == 3072 and resumed["labels"] == 16
    where = "cuda:0" if second == "auto" and torch.cuda.is_available() else "cpu"
    assert set(resumed["role_devices"].values()) == {where}
    config = json.loads((run_dir / "config.json").read_text())
    assert config["resumes"][-1]["changes"]["learner_device"] == second
