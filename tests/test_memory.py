"""Malloc keeps freed memory for reuse in role processes (prefdist.core.memory)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

CHECK = ("from prefdist.core.memory import reuse_freed_memory as r; "
         "print(r(), r())")


def _run(env: dict[str, str]) -> str:
    out = subprocess.run([sys.executable, "-c", CHECK], env={**os.environ, **env},
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt only")
def test_malloc_is_retuned_once_on_glibc_unless_turned_off() -> None:
    assert _run({}) == "True True"  # the second call is a no-op that reports it applied
    assert _run({"PREFDIST_MALLOC": "system"}) == "False False"
