"""Remake ``docs/labeler_admin.png``: the team view (``/admin``) at 1280x720, in Debian's
headless chromium, over a real training run.

::

    MUJOCO_GL=egl python tools/labeler/screenshot_admin.py [--preset pendulum] [--out PNG]

Starts ``prefdist train PRESET --feedback human --set labels_per_query=2`` (in a temporary
directory, with tokens of its own) and the labeler's HTTP server on loopback. Two scripted
stand-ins for people answer over gRPC: "ana" (an oracle-role token) answers every pair by
the true return, and "ben" (a labeler-role token, so offered rendered pairs only, as a person
is) answers at random, so the page shows what a careless labeller's agreement looks like
(about 50%). Once the run has reported a few policy updates, an admin token signs in
to the page and the screenshot is saved. Needs ``/usr/bin/chromium``,
``/usr/bin/chromedriver`` and selenium, as the browser tests do.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import grpc  # noqa: E402
from screenshot import wait_until  # noqa: E402  (beside this file: the labeling page's)

from prefdist.v1 import labeling_pb2 as pb  # noqa: E402
from prefdist.v1 import labeling_pb2_grpc as pb_grpc  # noqa: E402
from prefdist.v1 import trainer_pb2, trainer_pb2_grpc  # noqa: E402

WIDTH, HEIGHT = 1280, 720  # the screenshot size


def stand_in(address: str, token: str, by_return: bool, stop: threading.Event) -> None:
    """A scripted labeller. ``by_return`` (an oracle-role token): answers every pair, the
    clip with the higher true return being better. Otherwise (a labeler-role token, offered
    only rendered pairs, as a person is): answers at random (seeded)."""
    stub = pb_grpc.LabelingServiceStub(grpc.insecure_channel(address))
    md = (("authorization", f"Bearer {token}"),)
    rng = random.Random(0)
    while not stop.is_set():
        try:
            r = stub.LeaseQuery(pb.LeaseQueryRequest(wait={"seconds": 2}), metadata=md,
                                timeout=10)
            if not r.HasField("query"):
                continue
            q = r.query
            left = (q.left.true_return > q.right.true_return if by_return
                    else rng.random() < 0.5)
            stub.SubmitLabel(pb.SubmitLabelRequest(
                query_id=q.query_id, choice=pb.CHOICE_LEFT if left else pb.CHOICE_RIGHT,
                request_id=secrets.token_hex(8)), metadata=md, timeout=10)
            time.sleep(0.2)
        except grpc.RpcError:
            time.sleep(0.5)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="pendulum")
    p.add_argument("--out", default=str(ROOT / "docs" / "labeler_admin.png"))
    p.add_argument("--port", type=int, default=8094, help="the labeler page's port")
    p.add_argument("--updates", type=int, default=6,
                   help="policy updates to wait for before the screenshot")
    args = p.parse_args(argv)

    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    work = Path(tempfile.mkdtemp(prefix="labeler-admin-shot-"))
    tokens = {name: secrets.token_hex(16) for name in ("lead", "ana", "ben")}
    (work / "tokens.json").write_text(json.dumps({"tokens": [
        {"token": tokens["lead"], "labeler": "lead", "role": "admin"},
        {"token": tokens["ana"], "labeler": "ana", "role": "oracle"},
        {"token": tokens["ben"], "labeler": "ben", "role": "labeler"}]}))
    run_dir = work / "run"
    with open(work / "train.log", "w") as log:
        train = subprocess.Popen(
            [sys.executable, "-m", "prefdist", "train", args.preset, "--feedback", "human",
             "--listen", "127.0.0.1:0", "--tokens", str(work / "tokens.json"), "--run-dir",
             str(run_dir), "--steps", "200000", "--labels", "400",
             "--set", "labels_per_query=2", "--set", "render_workers=1"],
            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    web = driver = None
    stop = threading.Event()
    try:
        wait_until(lambda: (run_dir / "services.json").exists() or train.poll() is not None,
                   120, "the run to serve")
        if train.poll() is not None:
            raise SystemExit(f"screenshot: the run exited; see {work / 'train.log'}")
        address = json.loads((run_dir / "services.json").read_text())["address"]
        for name, by_return in (("ana", True), ("ben", False)):
            threading.Thread(target=stand_in, args=(address, tokens[name], by_return, stop),
                             daemon=True).start()
        trainer = trainer_pb2_grpc.TrainerServiceStub(grpc.insecure_channel(address))
        admin = (("authorization", f"Bearer {tokens['lead']}"),)

        def updated() -> bool:
            h = trainer.GetRunHistory(trainer_pb2.GetRunHistoryRequest(), metadata=admin,
                                      timeout=10)
            return sum(p.policy_version > 0 for p in h.points) >= args.updates

        wait_until(updated, 900, f"{args.updates} policy updates")
        web = subprocess.Popen([sys.executable, str(ROOT / "tools/labeler/serve.py"),
                                "--target", address, "--listen", f"127.0.0.1:{args.port}"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        options = Options()
        options.binary_location = "/usr/bin/chromium"  # never Selenium Manager's download
        for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                    "--disable-gpu", "--autoplay-policy=no-user-gesture-required",
                    "--mute-audio", f"--window-size={WIDTH},{HEIGHT}", "--hide-scrollbars"):
            options.add_argument(arg)
        driver = webdriver.Chrome(service=Service(executable_path="/usr/bin/chromedriver"),
                                  options=options)
        # The window's size is not the page's (headless chromium keeps some for its own
        # frame): set the viewport itself.
        driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
            "width": WIDTH, "height": HEIGHT, "deviceScaleFactor": 1, "mobile": False})
        url = f"http://127.0.0.1:{args.port}/admin"
        for _ in range(50):  # the page server may still be starting
            try:
                driver.get(url)
                if driver.find_elements("id", "token"):
                    break
            except Exception:  # connection refused while it starts
                pass
            time.sleep(0.2)
        driver.find_element("id", "token").send_keys(tokens["lead"])
        driver.find_element("id", "signin-button").click()
        wait_until(lambda: driver.execute_script(
            "return document.querySelectorAll('#team tbody tr').length >= 2 && "
            "document.getElementById('policy-video').readyState >= 2 && "
            "document.getElementById('plot-accuracy').dataset.points > 0"), 60,
            "the team, the plots and the clip")
        time.sleep(1.0)
        size = driver.execute_script("const e = document.documentElement; "
                                     "return [e.scrollWidth, e.scrollHeight]")
        if size[0] > WIDTH or size[1] > HEIGHT:
            raise SystemExit(f"screenshot: the page is {size[0]}x{size[1]}, more than "
                             f"{WIDTH}x{HEIGHT}: part of it would be cut off")
        driver.save_screenshot(args.out)
        height, width = cv2.imread(args.out).shape[:2]
        if (width, height) != (WIDTH, HEIGHT):
            raise SystemExit(f"screenshot: {args.out} is {width}x{height}, not {WIDTH}x{HEIGHT}")
        print(f"saved {args.out} ({WIDTH}x{HEIGHT})")
    finally:
        stop.set()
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
