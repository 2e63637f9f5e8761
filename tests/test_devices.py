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
