"""Device settings: spelling, resolution in this process, the run settings that carry them,
moving tensors there and back, and mixed precision's switch.

What needs a GPU is parametrised over ``devices`` (tests/conftest.py): CPU always, CUDA
where torch sees one, skipped with the reason otherwise.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
import torch

from prefdist.core.devices import (
    DeviceUnavailable,
    MixedPrecision,
    cuda_device_count,
    parse_amp,
    parse_device,
    resolve_device,
    to_cpu,
    to_device,
)
from prefdist.runtime.config import RESUME_SETTINGS, RunConfig, override, upgrade_settings

HAS_CUDA = cuda_device_count() > 0


@pytest.mark.parametrize(("text", "canonical"), [
    ("auto", "auto"), ("cpu", "cpu"), ("CUDA", "cuda"), (" cuda:1 ", "cuda:1"),
    ("cuda:01", "cuda:1"),
])
def test_device_settings_are_spelled_canonically(text: str, canonical: str) -> None:
    assert parse_device(text) == canonical


@pytest.mark.parametrize("text", ["gpu", "cuda:", "cuda:-1", "cuda:x", "mps", ""])
def test_a_misspelled_device_names_the_setting_and_the_choices(text: str) -> None:
    with pytest.raises(ValueError, match=r"^learner_device must be auto, cpu, cuda or cuda:N"):
        parse_device(text, "learner_device")


def test_auto_is_cuda_exactly_where_torch_sees_one() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    expected = torch.device("cuda", 0) if HAS_CUDA else torch.device("cpu")
    assert resolve_device("auto") == expected
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")


@pytest.mark.skipif(HAS_CUDA, reason="needs a machine without CUDA")
@pytest.mark.parametrize("text", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_where_there_is_none_is_one_line_naming_the_setting(text: str) -> None:
    with pytest.raises(DeviceUnavailable) as info:
        resolve_device(text, "reward_device")
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"reward_device={text} asks for CUDA but ")
    assert "set reward_device=cpu" in message


@pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device (torch sees none here)")
def test_a_gpu_index_beyond_the_count_is_refused() -> None:
    count = cuda_device_count()
    with pytest.raises(DeviceUnavailable, match=rf"learner_device=cuda:{count} names GPU "
                                                rf"{count} but torch sees {count} CUDA"):
        resolve_device(f"cuda:{count}", "learner_device")
    assert resolve_device(f"cuda:{count - 1}") == torch.device("cuda", count - 1)


def test_to_device_and_back(devices: str) -> None:
    device = resolve_device(devices)
    frames = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    moved = to_device(frames, device, torch.float32)
    assert moved.device.type == device.type and moved.dtype == torch.float32
    back = to_cpu({"a": [moved, (moved.long(),)], "n": 3, "s": "x"})
    assert back["a"][0].device.type == "cpu" and back["a"][1][0].dtype == torch.int64
    assert back["n"] == 3 and back["s"] == "x"
    np.testing.assert_array_equal(back["a"][0].numpy(), frames.astype(np.float32))


def test_on_the_cpu_to_device_shares_memory() -> None:
    array = np.zeros(4, dtype=np.float32)
    tensor = to_device(array, torch.device("cpu"))
    array[0] = 5.0
    assert float(tensor[0]) == 5.0


@pytest.mark.parametrize("amp", ["off", "bf16", "fp16"])
def test_mixed_precision_is_off_on_the_cpu_whatever_the_setting(amp: str) -> None:
    precision = MixedPrecision(amp, torch.device("cpu"))
    assert not precision.enabled and precision.scaler is None
    with precision.autocast():
        x = torch.ones(2, 2) @ torch.ones(2, 2)
    assert x.dtype == torch.float32
    assert precision.state_dict() == {}


def test_amp_settings_are_checked() -> None:
    assert parse_amp("BF16") == "bf16"
    with pytest.raises(ValueError, match="amp must be one of off, bf16, fp16, got 'fp8'"):
        parse_amp("fp8")


# -- the run's settings ---------------------------------------------------------------------
def test_run_settings_default_to_auto_for_learner_and_reward_and_cpu_for_workers() -> None:
    config = RunConfig()
    assert (config.learner_device, config.reward_device, config.worker_device) == (
        "auto", "auto", "cpu")
    assert config.amp == "off" and config.role_gpus == 0.5 and config.worker_gpus == 0.0


def test_set_normalises_and_checks_device_settings() -> None:
    config = override(RunConfig(), ["learner_device=CUDA:0", "reward_device=cpu", "amp=fp16"])
    assert (config.learner_device, config.reward_device, config.amp) == ("cuda:0", "cpu", "fp16")
    with pytest.raises(ValueError, match="worker_device must be auto, cpu, cuda or cuda:N"):
        override(RunConfig(), ["worker_device=tpu"])
    with pytest.raises(ValueError, match="role_gpus is the share of one GPU"):
        override(RunConfig(), ["role_gpus=0"])
    with pytest.raises(ValueError, match="worker_gpus is a share of one GPU"):
        override(RunConfig(), ["worker_gpus=2"])


def test_devices_may_change_on_resume_and_old_runs_get_the_defaults() -> None:
    for setting in ("learner_device", "reward_device", "worker_device", "role_gpus",
                    "worker_gpus", "amp"):
        assert setting in RESUME_SETTINGS
    old = {k: v for k, v in asdict(RunConfig()).items()
           if k not in ("learner_device", "reward_device", "worker_device", "amp")}
    upgraded = RunConfig(**upgrade_settings(old))
    assert upgraded.learner_device == "auto" and upgraded.amp == "off"


# -- placement: where the roles of a run compute ----------------------------------------------
def test_in_one_process_auto_follows_this_machine() -> None:
    from prefdist.runtime.placement import LocalPlacement

    devices = LocalPlacement().place_devices("auto", "auto", "cpu")
    expected = "cuda:0" if HAS_CUDA else "cpu"
    assert (devices.learner, devices.reward, devices.worker) == (expected, expected, "cpu")
    assert LocalPlacement().place_devices("cpu", None, "cpu").reward == "cpu"


def plan(learner: str = "auto", reward: str | None = "auto", worker: str = "cpu", *,
         nodes: tuple[float, ...] = (0.0,), driver: float = 0.0, worker_gpus: float = 0.0):
    from prefdist.runtime.placement import cluster_devices

    return cluster_devices(learner, reward, worker, node_gpus=list(nodes), driver_gpus=driver,
                           role_gpus=0.5, worker_gpus=worker_gpus)


def test_on_a_cluster_auto_is_cuda_where_the_role_can_have_a_gpu() -> None:
    assert plan() == plan("cpu", "cpu")  # no GPU anywhere: all on CPUs
    on_gpu_worker = plan(nodes=(0.0, 1.0), driver=0.0)
    # The learner may go to the GPU node; the reward model stays with the run directory.
    assert (on_gpu_worker.learner, on_gpu_worker.reward) == ("cuda", "cpu")
    on_gpu_head = plan(nodes=(1.0,), driver=1.0)
    assert (on_gpu_head.learner, on_gpu_head.reward, on_gpu_head.worker) == (
        "cuda", "cuda", "cpu")
    assert on_gpu_head.gpu_roles == ["learner", "reward"]


def test_on_a_cluster_cuda_without_a_gpu_is_refused_in_one_line() -> None:
    from prefdist.runtime.placement import NotEnoughCapacity

    with pytest.raises(NotEnoughCapacity, match=r"^learner_device=cuda needs 0.5 GPU on a "
                                                r"node of the Ray cluster, but it has 0: add"):
        plan("cuda", None)
    with pytest.raises(NotEnoughCapacity, match=r"^reward_device=cuda needs 0.5 GPU on the "
                                                r"driver's node"):
        plan("auto", "cuda", nodes=(0.0, 4.0))
    with pytest.raises(DeviceUnavailable, match=r"under Ray each role sees only the GPU"):
        plan("cuda:1", None, nodes=(4.0,))
    with pytest.raises(DeviceUnavailable, match=r"worker_device=cuda under Ray needs a GPU share"):
        plan(worker="cuda", nodes=(4.0,))
    assert plan(worker="cuda", nodes=(4.0,), worker_gpus=0.25).worker == "cuda"
    assert plan(worker="auto", nodes=(4.0,)).worker == "cpu"  # its process sees no GPU


class FakeRay:
    """What RayPlacement asks of Ray about the cluster: its resources and nodes."""

    def __init__(self, nodes: list[tuple[str, float, float]]) -> None:
        self._nodes = [{"NodeID": node, "Alive": True, "Resources": {"CPU": cpus, "GPU": gpus}}
                       for node, cpus, gpus in nodes]

    def nodes(self) -> list[dict]:
        return self._nodes

    def cluster_resources(self) -> dict[str, float]:
        return {"CPU": sum(n["Resources"]["CPU"] for n in self._nodes),
                "GPU": sum(n["Resources"]["GPU"] for n in self._nodes)}


def fake_placement(nodes: list[tuple[str, float, float]], monkeypatch: pytest.MonkeyPatch,
                   **settings: float):
    from prefdist.runtime import placement as module

    placement = object.__new__(module.RayPlacement)  # no Ray session: only its arithmetic
    placement._ray = FakeRay(nodes)
    placement.worker_cpus = 1.0
    placement.render_gpus = 0.0
    placement.role_gpus = settings.get("role_gpus", 0.5)
    placement.worker_gpus = settings.get("worker_gpus", 0.0)
    placement.devices = module.Devices()
    monkeypatch.setattr(module, "current_node", lambda: "head")
    return placement


def test_ray_placement_counts_every_gpu_ask_against_the_cluster(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from prefdist.runtime.placement import NotEnoughCapacity

    placement = fake_placement([("head", 8, 1.0)], monkeypatch)
    devices = placement.place_devices("auto", "auto", "cpu")
    assert devices.gpu_roles == ["learner", "reward"]
    placement.check_capacity(workers=4)  # 0.5 + 0.5 of one GPU
    with pytest.raises(NotEnoughCapacity, match=r"^the learner \+ the reward model \+ 2 render "
                                                r"workers x 0.5 GPU need 2 GPUs but the Ray "
                                                r"cluster has 1: add a GPU node"):
        placement.check_capacity(workers=4, render_workers=2, render_gpus=0.5)
    busy = fake_placement([("head", 8, 1.0)], monkeypatch, worker_gpus=0.25)
    busy.place_devices("cpu", "cpu", "cuda")
    with pytest.raises(NotEnoughCapacity, match=r"^8 env workers x 0.25 GPU need 2 GPUs"):
        busy.check_capacity(workers=8)
    # auto takes only what the workers leave: here half a GPU, for the reward model.
    shared = fake_placement([("head", 8, 1.0)], monkeypatch)
    devices = shared.place_devices("auto", "auto", "cpu", other_gpus=0.5)
    assert (devices.learner, devices.reward) == ("cpu", "cuda")
    shared.check_capacity(workers=4, render_workers=1, render_gpus=0.5)
    assert shared.place_devices("auto", "auto", "cpu", other_gpus=1.0).gpu_roles == []
    assert shared.place_devices("cuda", "auto", "cpu", other_gpus=1.0).gpu_roles == ["learner"]
    none = fake_placement([("head", 8, 0.0)], monkeypatch)
    assert none.place_devices("auto", "auto", "cpu").gpu_roles == []
    none.check_capacity(workers=4)
