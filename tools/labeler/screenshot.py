"""Remake ``docs/labeler.png`` and ``docs/labeler-waiting.png``: the page at 1280x720, in
Debian's headless chromium, labeling the clips a real training run renders.

::

    MUJOCO_GL=egl python tools/labeler/screenshot.py [--preset P] [--out docs/labeler.png]

Starts ``prefdist train PRESET --feedback human`` (in a temporary directory, with a labeler
token of its own) and the labeler's HTTP server on loopback, and signs in at once: while the
run renders its first clips the page waits, and says why (saved as ``--waiting-out``). Then
it answers one pair (so the confirmation and the counters show) and saves the page once the
next pair plays (``--out``). Needs ``/usr/bin/chromium``, ``/usr/bin/chromedriver`` and
selenium, as the browser tests do.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def wait_until(condition: Callable[[], object], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise SystemExit(f"screenshot: timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="half-cheetah")
    p.add_argument("--out", default=str(ROOT / "docs" / "labeler.png"))
    p.add_argument("--waiting-out", default=str(ROOT / "docs" / "labeler-waiting.png"))
    p.add_argument("--port", type=int, default=8093, help="the labeler page's port")
    args = p.parse_args(argv)

    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    work = Path(tempfile.mkdtemp(prefix="labeler-shot-"))
    token = secrets.token_hex(16)
    (work / "tokens.json").write_text(json.dumps(
        {"tokens": [{"token": token, "labeler": "ana", "role": "labeler"}]}))
    run_dir = work / "run"
    with open(work / "train.log", "w") as log:
        train = subprocess.Popen(
            [sys.executable, "-m", "prefdist", "train", args.preset, "--feedback", "human",
             "--listen", "127.0.0.1:0", "--tokens", str(work / "tokens.json"), "--run-dir",
             str(run_dir), "--steps", "100000", "--labels", "100"],
            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    web = driver = None
    try:
        wait_until(lambda: (run_dir / "services.json").exists() or train.poll() is not None,
                   120, "the run to serve")
        if train.poll() is not None:
            raise SystemExit(f"screenshot: the run exited; see {work / 'train.log'}")
        address = json.loads((run_dir / "services.json").read_text())["address"]
        web = subprocess.Popen([sys.executable, str(ROOT / "tools/labeler/serve.py"),
                                "--target", address, "--listen", f"127.0.0.1:{args.port}"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        options = Options()
        options.binary_location = "/usr/bin/chromium"  # never Selenium Manager's download
        for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                    "--disable-gpu", "--autoplay-policy=no-user-gesture-required",
                    "--mute-audio", "--window-size=1280,720"):
            options.add_argument(arg)
        driver = webdriver.Chrome(service=Service(executable_path="/usr/bin/chromedriver"),
                                  options=options)
        driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
            "width": 1280, "height": 720, "deviceScaleFactor": 1, "mobile": False})
        url = f"http://127.0.0.1:{args.port}/"
        for _ in range(50):  # the page server may still be starting
            try:
                driver.get(url)
                if driver.find_elements("id", "token"):
                    break
            except Exception:  # connection refused while it starts
                pass
            time.sleep(0.2)
        driver.find_element("id", "token").send_keys(token)
        driver.find_element("id", "signin-button").click()

        def ready() -> bool:
            return driver.execute_script("return document.body.dataset.state === 'ready' && "
                                         "document.body.dataset.armed === '1'")

        def waiting() -> bool:  # and saying why, with the run's progress
            return driver.execute_script(
                "return document.body.dataset.state === 'waiting' && "
                "['rendering', 'busy'].includes(document.body.dataset.wait) && "
                "document.getElementById('progress-main').textContent !== ''")

        wait_until(lambda: waiting() or ready(), 60, "the waiting screen")
        if waiting():
            time.sleep(0.5)
            driver.save_screenshot(args.waiting_out)
            print(f"saved {args.waiting_out}")
        else:
            print("screenshot: the first pair came before the waiting screen could be saved",
                  file=sys.stderr)
        wait_until(ready, 120, "the first pair")
        ActionChains(driver).send_keys(Keys.ARROW_LEFT).perform()
        wait_until(lambda: not driver.execute_script(
            "return document.body.dataset.heldQuery"), 20, "the label to be sent")
        wait_until(ready, 60, "the next pair")
        time.sleep(1.2)  # both clips well into playing
        driver.save_screenshot(args.out)
        print(f"saved {args.out}")
    finally:
        if driver is not None:
            driver.quit()
        if web is not None:
            web.terminate()
        train.terminate()
        train.wait(30)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
