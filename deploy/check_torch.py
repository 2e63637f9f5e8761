"""Run while the image is built (deploy/Dockerfile): torch must be the build that TORCH_INDEX
asked for, so that a CUDA image cannot quietly come out CPU-only (or the reverse).

    TORCH_INDEX unset           PyPI's wheel (on Linux x86-64 a CUDA build; either passes)
    .../whl/cpu                 a CPU-only build
    .../whl/cuNNN (e.g. cu126)  a build for CUDA N.NN (12.6)

Prints one line saying what was installed. tests/test_deploy.py runs ``check`` on the
variants the README documents.
"""

from __future__ import annotations

import os
import re
import sys


def expected_cuda(index: str) -> str | None:
    """The CUDA version (``"12.6"``) a PyTorch index is for, ``"cpu"`` for the CPU index, or
    None for any other index (PyPI's, a mirror)."""
    name = index.rstrip("/").rsplit("/", 1)[-1]
    if name == "cpu":
        return "cpu"
    match = re.fullmatch(r"cu(\d+)(\d)", name)
    return f"{match[1]}.{match[2]}" if match else None


def check(index: str, version: str, cuda: str | None, pinned: str) -> str:
    """One line on what is installed; ValueError where it is not what ``index`` and the
    pinned torch version ``pinned`` ask for."""
    if version.split("+", 1)[0] != pinned:
        raise ValueError(f"torch {version} is installed, the image pins {pinned}")
    wanted = expected_cuda(index)
    if wanted == "cpu" and cuda is not None:
        raise ValueError(f"TORCH_INDEX={index} should give a CPU-only torch, got CUDA {cuda}")
    if wanted not in (None, "cpu") and cuda != wanted:
        raise ValueError(f"TORCH_INDEX={index} should give torch for CUDA {wanted}, got "
                         f"{'a CPU-only build' if cuda is None else f'CUDA {cuda}'}")
    return f"torch {version}: " + (f"CUDA {cuda} build" if cuda else "CPU-only build")


if __name__ == "__main__":
    import torch

    try:
        print(check(os.environ.get("TORCH_INDEX", ""), torch.__version__, torch.version.cuda,
                    sys.argv[1]))
    except ValueError as e:
        sys.exit(f"deploy/check_torch.py: {e}")
