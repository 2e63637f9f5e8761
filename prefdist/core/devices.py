"""Where networks compute: device settings, moving batches there, state back to the CPU,
and mixed precision on CUDA.

A device setting (``learner_device``, ``reward_device``, ``worker_device`` of a run) is one
of ``auto``, ``cpu``, ``cuda`` or ``cuda:N``. It is resolved in the process that computes
(:func:`resolve_device`): ``auto`` is CUDA where torch sees a CUDA device, else the CPU. A
setting that asks for CUDA where there is none fails with one line naming the setting
(:class:`DeviceUnavailable`), never with a traceback from deep inside torch.

What crosses between roles and what a checkpoint holds is device-free: :func:`to_cpu` brings
any nest of tensors back to the CPU, and a role moves what it loads to its own device
(``Module.load_state_dict`` copies into the module's tensors wherever they are; optimisers
move their state to their parameters' device).

Mixed precision (:class:`MixedPrecision`, the ``amp`` setting: ``off``, ``bf16``, ``fp16``)
applies only where a role computes on CUDA; on the CPU it is off whatever the setting says,
so one run configuration works on a GPU machine and, resumed, on a CPU-only one.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

__all__ = ["AMP_MODES", "DeviceUnavailable", "MixedPrecision", "cuda_device_count",
           "parse_amp", "parse_device", "resolve_device", "to_cpu", "to_device"]

AMP_MODES = ("off", "bf16", "fp16")
_HALF = {"bf16": torch.bfloat16, "fp16": torch.float16}


class DeviceUnavailable(ValueError):
    """A setting asks for a device that this process (or cluster) does not have."""


def parse_device(text: str, setting: str = "device") -> str:
    """``text`` as a canonical device setting (``auto``, ``cpu``, ``cuda``, ``cuda:N``);
    ValueError naming ``setting`` for anything else. Checks the spelling only."""
    value = str(text).strip().lower()
    if value in ("auto", "cpu", "cuda"):
        return value
    head, sep, index = value.partition(":")
    if head == "cuda" and sep and index.isdigit():
        return f"cuda:{int(index)}"
    raise ValueError(f"{setting} must be auto, cpu, cuda or cuda:N (N a GPU index), got {text!r}")


def parse_amp(text: str, setting: str = "amp") -> str:
    """``text`` as one of :data:`AMP_MODES`; ValueError naming ``setting`` otherwise."""
    value = str(text).strip().lower()
    if value not in AMP_MODES:
        raise ValueError(f"{setting} must be one of {', '.join(AMP_MODES)}, got {text!r}")
    return value


def cuda_device_count() -> int:
    """CUDA devices torch sees in this process (0 with a CPU-only torch build)."""
    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _no_cuda_reason() -> str:
    if torch.version.cuda is None:
        return "this torch is a CPU-only build"
    return "torch sees no CUDA device in this process"


def resolve_device(device: str | torch.device, setting: str = "device") -> torch.device:
    """The device a setting means in this process. ``auto``: ``cuda:0`` where torch sees a
    CUDA device, else the CPU; ``cuda`` is ``cuda:0``. Raises :class:`DeviceUnavailable`
    (one line, naming ``setting`` and the fix) where CUDA, or GPU N, is not there."""
    if isinstance(device, torch.device):
        device = str(device)
    value = parse_device(device, setting)
    if value == "cpu":
        return torch.device("cpu")
    count = cuda_device_count()
    if value == "auto":
        return torch.device("cuda", 0) if count else torch.device("cpu")
    if not count:
        raise DeviceUnavailable(f"{setting}={value} asks for CUDA but {_no_cuda_reason()}; set "
                                f"{setting}=cpu, or auto to use a GPU only where there is one")
    index = int(value.partition(":")[2] or 0)
    if index >= count:
        raise DeviceUnavailable(f"{setting}={value} names GPU {index} but torch sees {count} "
                                f"CUDA device{'s' if count != 1 else ''} (cuda:0 to "
                                f"cuda:{count - 1}); pick one of those, or set {setting}=cuda")
    return torch.device("cuda", index)


def to_device(array: np.ndarray | torch.Tensor, device: torch.device,
              dtype: torch.dtype | None = None) -> torch.Tensor:
    """``array`` as a tensor on ``device`` (converted to ``dtype`` there, so uint8 frames
    cross to a GPU 4x smaller than as floats). To CUDA it goes through pinned host memory
    without blocking; on the CPU it shares ``array``'s memory where it can."""
    tensor = array if isinstance(array, torch.Tensor) else torch.as_tensor(np.asarray(array))
    if device.type == "cuda" and tensor.device.type == "cpu":
        if not tensor.is_pinned():
            tensor = tensor.pin_memory()
        return tensor.to(device, dtype=dtype, non_blocking=True)
    return tensor.to(device, dtype=dtype)


def to_cpu(value: Any) -> Any:
    """``value`` with every tensor in it (through dicts, lists and tuples) on the CPU: what
    crosses between roles and what a checkpoint holds, so it loads on any machine."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu() if value.device.type != "cpu" else value
    if isinstance(value, dict):
        return {k: to_cpu(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_cpu(v) for v in value]
    if isinstance(value, tuple) and not hasattr(value, "_fields"):
        return tuple(to_cpu(v) for v in value)
    return value


class MixedPrecision:
    """Autocast and (for fp16) gradient scaling for one optimiser's updates on ``device``.

    ``amp`` is ``off``, ``bf16`` or ``fp16``; it is on only where ``device`` is CUDA (the
    CPU always computes in float32). A learner or fitter runs its forward pass and loss
    inside :meth:`autocast`, then ``backward``, ``unscale`` (before gradient clipping) and
    ``step`` through this object instead of calling the optimiser itself::

        with precision.autocast():
            loss = ...
        optimizer.zero_grad()
        precision.backward(loss)
        precision.unscale(optimizer)
        clip_grad_norm_(...)
        precision.step(optimizer)
    """

    def __init__(self, amp: str = "off", device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        requested = parse_amp(amp)
        self.mode = requested if self.device.type == "cuda" else "off"
        self.dtype: torch.dtype | None = _HALF.get(self.mode)
        if self.mode == "bf16" and not torch.cuda.is_bf16_supported():
            raise DeviceUnavailable(
                f"amp=bf16 needs a GPU with bfloat16 support (Ampere or newer); "
                f"{torch.cuda.get_device_name(self.device)} has none: set amp=fp16 or amp=off")
        self.scaler: torch.amp.GradScaler | None = (
            torch.amp.GradScaler("cuda") if self.mode == "fp16" else None)

    @property
    def enabled(self) -> bool:
        return self.mode != "off"

    @contextlib.contextmanager
    def autocast(self) -> Iterator[None]:
        """Mixed precision inside (when enabled); a no-op otherwise."""
        if self.dtype is None:
            yield
            return
        with torch.autocast(device_type="cuda", dtype=self.dtype):
            yield

    def backward(self, loss: torch.Tensor) -> None:
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()

    def unscale(self, optimizer: torch.optim.Optimizer) -> None:
        """Gradients back at their true scale (fp16), e.g. before clipping their norm."""
        if self.scaler is not None:
            self.scaler.unscale_(optimizer)

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        """The optimiser's step; with fp16, skipped when the gradients overflowed, and the
        loss scale adapted."""
        if self.scaler is None:
            optimizer.step()
            return
        self.scaler.step(optimizer)
        self.scaler.update()

    def state_dict(self) -> dict[str, Any]:
        """The fp16 loss scale and its growth counter ({} otherwise)."""
        return dict(self.scaler.state_dict()) if self.scaler is not None else {}

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        """Restore :meth:`state_dict`; a state from a run without fp16 leaves a fresh scale."""
        if self.scaler is not None and state:
            self.scaler.load_state_dict(state)
