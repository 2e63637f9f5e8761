"""Plain helpers that several test modules share (fixtures live in conftest.py, stand-ins
in fakes.py)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def load_labeler_serve() -> ModuleType:
    """``tools/labeler/serve.py`` (the web labeler, not a package module), executed afresh
    and registered as ``labeler_serve``."""
    spec = importlib.util.spec_from_file_location("labeler_serve",
                                                  ROOT / "tools" / "labeler" / "serve.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def metrics_rows(run_dir: Path, *, missing_ok: bool = False) -> list[dict[str, Any]]:
    """The rows of a run's ``metrics.jsonl``, one per policy update, in order.

    A finished run must have the file: without ``missing_ok`` its absence, or a line that
    is not JSON, is an error. Tests that poll a run still going pass ``missing_ok``: a run
    that has not written the file yet has no rows, and blank lines are skipped."""
    path = run_dir / "metrics.jsonl"
    if not missing_ok:
        return [json.loads(line) for line in path.read_text().splitlines()]
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def prefdist_command(*args: str) -> list[str]:
    """The argv of ``prefdist ARGS`` run by this interpreter, as a user runs the CLI, for
    tests that start it as a subprocess (and so need no installed ``prefdist`` script)."""
    return [sys.executable, "-m", "prefdist.cli", *args]


def wait_while_running(check: Callable[[], Any], proc: subprocess.Popen, what: str,
                       timeout: float = 120.0) -> None:
    """Poll ``check`` until it is true while ``proc`` (a training started by the test) runs.

    If the training exits first the test fails at once with its output, instead of waiting
    out the timeout with nothing to show why."""
    deadline = time.monotonic() + timeout
    while not check():
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"training exited ({proc.returncode}) before {what}:\n"
                                 f"{out}\n{err}")
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def self_signed(directory: Path, name: str = "server") -> tuple[Path, Path]:
    """A self-signed certificate for localhost and 127.0.0.1 and its key, made with the
    ``openssl`` command: ``(NAME.crt, NAME.key)`` in ``directory``."""
    cert, key = directory / f"{name}.crt", directory / f"{name}.key"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True, timeout=30)
    return cert, key


CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")


def chromium_driver(window_size: str = "1280,960") -> Any:
    """Debian's headless chromium under Selenium, pointed at /usr/bin/chromium and
    /usr/bin/chromedriver (never Selenium Manager's download); skips the test without them."""
    import pytest

    if not (CHROMIUM.is_file() and CHROMEDRIVER.is_file()):
        pytest.skip(f"the browser tests need Debian's chromium: {CHROMIUM} or {CHROMEDRIVER} "
                    "is missing (apt-get install chromium chromium-driver)")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("the browser tests need selenium (pip install selenium)")
    options = Options()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--autoplay-policy=no-user-gesture-required", "--mute-audio",
                f"--window-size={window_size}", "--no-first-run", "--disable-extensions",
                "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--disable-default-apps",
                "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                "--disable-backgrounding-occluded-windows"):
        options.add_argument(arg)
    service = Service(executable_path=str(CHROMEDRIVER), log_output=subprocess.DEVNULL)
    return webdriver.Chrome(service=service, options=options)


# The quick preset's end-to-end settings: 40k steps, 100 labels, fit rounds interleaved
# deterministically so that the figures do not depend on machine load.
PENDULUM_ORACLE = {"task": "pendulum", "feedback": "oracle", "seed": 0, "steps": 40_000,
                   "labels": 100, "pretrain_epochs": 30, "fit_rounds_per_update": 3}
