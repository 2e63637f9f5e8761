"""tools/bench/device.py runs and ends with its key=value line (micro-benchmarks only, at
the smallest sizes: a smoke test of the tool, not a measurement)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench" / "device.py"


def test_device_benchmark_smoke() -> None:
    done = subprocess.run([sys.executable, str(TOOL), "--quick", "--parts", "a2c,fit,infer",
                           "--seconds", "0", "--fit-batch", "2", "--infer-batch", "8",
                           "--devices", "cpu"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    last = dict(pair.split("=", 1) for pair in done.stdout.strip().splitlines()[-1].split())
    for key in ("cpu_a2c_updates_per_s", "cpu_fit_frames_per_s", "cpu_infer_frames_per_s"):
        assert float(last[key]) > 0, key
    assert last["quick"] == "True"
