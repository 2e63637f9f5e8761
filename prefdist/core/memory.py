"""Keeping freed memory for reuse: what makes large CPU tensors cheap to allocate again.

glibc's malloc serves every block over 32 MiB (a minibatch of Atari frames as floats is
hundreds) with a fresh ``mmap`` and returns it to the kernel on ``free``, so each reward-CNN
fit step and each large inference batch page-faults (and the kernel zeroes) all of its
activations again: on this project's CPU that was a third of a fit step's time
(``tools/bench/reward_cnn.py``). :func:`reuse_freed_memory` tells malloc to take every block
from its heap and to keep up to ``keep_bytes`` of freed memory at the heap's top, so the
next step's tensors land on pages already mapped. PyTorch's own performance guide suggests
the same end with jemalloc or tcmalloc; this needs no library preloaded.

A no-op where the C library is not glibc (macOS, musl) or when ``PREFDIST_MALLOC=system``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4

_applied = False


def reuse_freed_memory(keep_bytes: int = 2 << 30) -> bool:
    """Serve large blocks from the heap and keep freed memory mapped (once per process).
    Returns whether malloc was retuned (False off glibc or when turned off)."""
    global _applied
    if _applied:
        return True
    if os.environ.get("PREFDIST_MALLOC", "") == "system":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    if not (mallopt(_M_MMAP_MAX, 0) and mallopt(_M_TRIM_THRESHOLD, min(keep_bytes, 2**31 - 1))):
        return False
    _applied = True
    return True
