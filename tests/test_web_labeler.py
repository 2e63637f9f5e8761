"""The web labeler (tools/labeler) end to end: a real LabelingService on loopback, with real
WebM clips from an in-test ClipSource, the labeler's HTTP server, and Debian's chromium
(headless, driven by Selenium) as the labeler.

The browser tests skip when /usr/bin/chromium, /usr/bin/chromedriver or selenium is missing
(``apt-get install chromium chromium-driver``, ``pip install selenium``); Selenium is pointed
at both explicitly, so it never downloads a browser or a driver. The HTTP-level test needs no
browser. (``tools/labeler/screenshot.py`` makes the README's screenshot, from a real run.)
"""

from __future__ import annotations

import hashlib
import json
import shutil
import ssl
import subprocess
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http.client import HTTPConnection
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fakes import fake_segment
from helpers import chromium_driver, load_labeler_serve

from prefdist.core.types import WEBM_MEDIA_TYPES, Choice, ClipMeta, pair_key
from prefdist.envs.instructions import instructions_for
from prefdist.labels.store import ComparisonRecord, LabelStore
from prefdist.queries.queue import QueryQueue, QueueCounts
from prefdist.services.auth import Identity, Role, TokenTable
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.services.trainer import RunStatusBoard, TrainerServicer

ROOT = Path(__file__).resolve().parent.parent
ALICE = "alice-web-token-0123456789"
BOB = "bob-web-token-0123456789ab"
ORACLE = "oracle-web-token-012345678"
CAROL = "carol-web-token-0123456789a"
TOKENS = TokenTable({ALICE: Identity("alice", Role.LABELER),
                     BOB: Identity("bob", Role.LABELER),
                     CAROL: Identity("carol", Role.LABELER),
                     ORACLE: Identity("oracle", Role.ORACLE)})
TASK = TaskDescription("pendulum", "Pendulum-v1", instructions_for("Pendulum-v1"))
FPS = 20.0
FRAMES = (16, 20)  # left and right: 0.8 s and 1 s, so the pair restarts when the right ends
WIDTH, HEIGHT = 160, 120
GAP = 8  # a side-by-side composite's white gap between its halves (as the renderer's)
UNDO_S = 4  # the undo test's window: the module's server sends each label at once


serve = load_labeler_serve()


# -- clips -------------------------------------------------------------------------------------

def make_webm(path: Path, seed: int, frames: int, width: int = WIDTH) -> bytes:
    """A real WebM clip (VP8, or VP9) of a ball moving over a floor, ``width``x120 at 20 fps;
    a wider one stands in for a side-by-side composite, with its white gap in the middle."""
    w, h = width, HEIGHT
    rng = np.random.default_rng(seed)
    colour = tuple(int(c) for c in rng.integers(80, 256, 3))
    speed = float(rng.uniform(0.5, 1.5))
    for fourcc in ("VP80", "VP90"):
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), FPS, (w, h))
        if writer.isOpened():
            break
    else:
        pytest.skip("this OpenCV build cannot write WebM (VP8 or VP9)")
    for i in range(frames):
        img = np.full((h, w, 3), (48, 36, 30), np.uint8)
        cv2.rectangle(img, (0, h - 18), (w, h), (70, 110, 70), -1)
        x = int(12 + (w - 24) * ((speed * i / frames) % 1.0))
        y = int(h - 30 - 50 * abs(np.sin(np.pi * 2.5 * i / frames)))
        cv2.circle(img, (x, y), 10, colour, -1)
        if w > WIDTH:
            cv2.rectangle(img, ((w - GAP) // 2, 0), ((w + GAP) // 2 - 1, h), (255, 255, 255), -1)
        cv2.putText(img, f"{seed}:{i}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1)
        writer.write(img)
    writer.release()
    return path.read_bytes()


class WebmClips:
    """A ClipSource of real WebM clips held in memory, checked by SHA-256 on read.
    ``forget`` makes a clip unreadable (NOT_FOUND) while its query stays offered."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self._meta: dict[str, ClipMeta] = {}
        self._data: dict[str, tuple[ClipMeta, bytes]] = {}
        self._forgotten: dict[str, tuple[ClipMeta, bytes]] = {}
        self._lock = threading.Lock()
        self._n = 0

    def render(self, segment_id: str, frames: int, width: int = WIDTH) -> ClipMeta:
        with self._lock:
            self._n += 1
            n = self._n
        data = make_webm(self.workdir / f"clip{n}.webm", n, frames, width)
        digest = hashlib.sha256(data).hexdigest()
        # The type a renderer gives it: with its codec (the WebM header's CodecID says which).
        codec = "VP90" if b"V_VP9" in data[:4096] else "VP80"
        meta = ClipMeta(clip_id=digest, segment_id=segment_id,
                        media_type=WEBM_MEDIA_TYPES[codec],
                        width=width, height=HEIGHT, fps=FPS, frames=frames,
                        size_bytes=len(data), sha256=digest)
        with self._lock:
            self._meta[segment_id] = meta
            self._data[digest] = (meta, data)
        return meta

    def forget(self, clip_id: str) -> None:
        with self._lock:
            self._forgotten[clip_id] = self._data.pop(clip_id)

    def restore(self, clip_id: str) -> None:
        with self._lock:
            self._data[clip_id] = self._forgotten.pop(clip_id)

    def clip_for(self, segment_id: str) -> ClipMeta | None:
        with self._lock:
            return self._meta.get(segment_id)

    def read(self, clip_id: str) -> tuple[ClipMeta, bytes]:
        with self._lock:
            meta, data = self._data[clip_id]  # KeyError: NOT_FOUND
        if hashlib.sha256(data).hexdigest() != meta.sha256:
            raise ValueError(f"sha256 mismatch for {clip_id}")
        return meta, data


# -- the service and the labeler's HTTP server --------------------------------------------------

class QuietHandler(serve.Handler):
    """The labeler's handler, silent, and able to lose the replies of SubmitLabel calls it
    has forwarded: the label is stored, and the browser sees the connection close before
    the reply ("empty") or in the middle of it ("cut")."""

    lose_label_replies: list[str] = []  # noqa: RUF012 (one list for the module's server)
    label_requests: list[dict[str, Any]] = []  # noqa: RUF012

    def log_message(self, format: str, *args: Any) -> None:
        pass

    def _body(self) -> dict[str, Any]:
        body = super()._body()
        if self.path == "/api/label":
            QuietHandler.label_requests.append(body)
        return body

    def api_label(self) -> None:
        if QuietHandler.lose_label_replies:
            how = QuietHandler.lose_label_replies.pop(0)

            def lose(status: int, obj: Any) -> None:
                self.close_connection = True
                if how == "cut":
                    self.wfile.write(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                                     b"Content-Length: 500\r\n\r\n{\"label\": {")

            self._json = lose  # type: ignore[method-assign]
        super().api_label()


class Clock:
    """The queue's clock: monotonic time, which a test may move on (to end leases)."""

    def __init__(self) -> None:
        self.offset = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.offset


@dataclass
class Env:
    store: LabelStore
    queue: QueryQueue
    clips: WebmClips
    host: ServiceHost
    web: Any
    board: RunStatusBoard
    clock: Clock
    n: int = 0
    offered: list[str] = field(default_factory=list)

    @property
    def url(self) -> str:
        return self.web.url

    def offer(self, k: int = 1, side_by_side: bool = False) -> list[str]:
        """Offer ``k`` queries with both clips rendered (so labelers may lease them), and
        with a side-by-side composite of the two if ``side_by_side``."""
        return [self.offer_one(side_by_side)[0] for _ in range(k)]

    def offer_one(self, side_by_side: bool = False, broken: str | None = None
                  ) -> tuple[str, dict[str, str]]:
        """Offer one query, rendered; its id and its clips' ids ("left", "right" and
        "side_by_side"). ``broken`` names one of them to make unreadable before it is offered."""
        self.n += 1
        left, right = f"L{self.n}", f"R{self.n}"
        clip_ids = {"left": self.clips.render(left, FRAMES[0]).clip_id,
                    "right": self.clips.render(right, FRAMES[1]).clip_id}
        if side_by_side:  # as the renderer's: as long as the longer clip, with a gap
            clip_ids["side_by_side"] = self.clips.render(
                pair_key(left, right), max(FRAMES), width=2 * WIDTH + GAP).clip_id
        if broken is not None:
            self.clips.forget(clip_ids[broken])
        query = self.queue.offer(fake_segment(left, 0.1 * self.n),
                                 fake_segment(right, -0.1 * self.n))
        self.queue.mark_ready(query.id)
        self.offered.append(query.id)
        return query.id, clip_ids

    def labels(self) -> dict[str, ComparisonRecord]:
        return {r.query_id: r for r in self.store.comparisons() if r.query_id}

    def wait_labeled(self, query_ids: list[str], timeout: float = 10.0
                      ) -> dict[str, ComparisonRecord]:
        wait_for(lambda: set(query_ids) <= set(self.labels()), timeout,
                 f"labels for {query_ids}")
        labels = self.labels()
        return {q: labels[q] for q in query_ids}


def wait_for(condition: Callable[[], Any], timeout: float = 10.0, what: str = "it") -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("web_labeler")
    store = LabelStore(tmp / "labels.sqlite")
    clock = Clock()
    queue = QueryQueue(store, lease_seconds=60.0, clock=clock)
    clips = WebmClips(tmp)
    servicer = LabelingServicer(queue, TOKENS, TASK, clips)
    # The run's progress, as `prefdist train` serves it beside the LabelingService.
    board = RunStatusBoard(lambda: {"labels_answered": queue.statistics().labeled,
                                    "queries_pending": queue.pending()},
                           task="pendulum", feedback="human", phase="training",
                           env_steps=1000, total_steps=100_000, label_budget=500)
    host = ServiceHost([servicer, TrainerServicer(board, TOKENS)],
                       ServerConfig(listen="127.0.0.1:0"))
    web = serve.make_server(host.address, "127.0.0.1:0", handler=QuietHandler, undo_seconds=0)
    thread = threading.Thread(target=web.serve_forever, daemon=True)
    thread.start()
    yield Env(store, queue, clips, host, web, board, clock)
    web.shutdown()
    web.server_close()
    host.stop(grace=0.5)
    queue.close()
    store.close()


# -- the HTTP API, without a browser ---------------------------------------------------------------

def http(url: str, method: str = "GET", token: str | None = None,
         body: dict[str, Any] | None = None, context: ssl.SSLContext | None = None
         ) -> tuple[int, dict[str, str], bytes]:
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    data = None
    if body is not None:
        headers["Content-Type"] = "application/json"
        data = json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=15, context=context) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def error_of(reply: tuple[int, dict[str, str], bytes]) -> tuple[int, str, str]:
    status, _, body = reply
    err = json.loads(body)["error"]
    return status, err["code"], err["message"]


def test_http_api_forwards_the_token_and_maps_status_codes(env: Env) -> None:
    base = env.url.rstrip("/")
    status, headers, page = http(base + "/")
    assert status == 200 and b"prefdist labeler" in page
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    assert http(base + "/static/app.js")[0] == 200
    assert http(base + "/static/../serve.py")[0] == 404

    # The service's answers, with its messages: the server itself knows no token.
    assert error_of(http(base + "/api/identity")) == (
        401, "UNAUTHENTICATED",
        "GetIdentity: no bearer token: send metadata 'authorization: Bearer <token>'")
    assert error_of(http(base + "/api/identity", token="x" * 20))[:2] == (401, "UNAUTHENTICATED")
    status, _, body = http(base + "/api/identity", token=ALICE)
    assert (status, json.loads(body)) == (200, {"labeler_id": "alice", "role": "labeler"})
    status, _, body = http(base + "/api/identity", token=ORACLE)
    assert json.loads(body)["role"] == "oracle"

    code = error_of(http(base + "/api/clip/" + "0" * 64, token=ALICE))
    assert code[:2] == (404, "NOT_FOUND") and "does not exist" in code[2]
    assert error_of(http(base + "/api/label", "POST", ALICE,
                         {"query_id": "q", "choice": "best", "request_id": "r"}))[:2] == (
        400, "INVALID_ARGUMENT")
    assert error_of(http(base + "/api/label", "POST", ALICE,
                         {"query_id": "nope", "choice": "left", "request_id": "r1"}))[:2] == (
        404, "NOT_FOUND")
    assert error_of(http(base + "/api/release", "POST", ALICE, {"query_id": ""}))[:2] == (
        400, "INVALID_ARGUMENT")
    assert error_of(http(base + "/api/lease", "POST", ALICE, {"wait_s": -1}))[:2] == (
        400, "INVALID_ARGUMENT")
    status, _, body = http(base + "/api/lease", "POST", ALICE, {"wait_s": 0})
    assert status == 200 and json.loads(body)["query"] is None
    status, _, body = http(base + "/api/stats", token=ALICE)
    stats = json.loads(body)
    assert status == 200 and stats["available"] == 0
    assert stats["labelers"] == [{"labeler_id": "alice", "labels": 0, "leased": 0}]
    status, _, body = http(base + "/api/run", token=ALICE)
    run = json.loads(body)
    assert status == 200 and (run["phase"], run["env_steps"], run["total_steps"]) == (
        "training", 1000, 100_000)
    assert run["labels_answered"] == 0 and run["queries_pending"] == 0
    assert error_of(http(base + "/api/run"))[:2] == (401, "UNAUTHENTICATED")

    # The whole cycle over HTTP, and a retried label with the same request id.
    (qid,) = env.offer(1)
    status, _, body = http(base + "/api/lease", "POST", ALICE, {"wait_s": 1})
    query = json.loads(body)["query"]
    assert query["query_id"] == qid and query["task"]["instructions"] == TASK.instructions
    status, headers, clip = http(base + "/api/clip/" + query["left"]["clip_id"], token=ALICE)
    assert status == 200 and headers["Content-Type"] == query["left"]["media_type"]
    assert query["left"]["media_type"] in ('video/webm; codecs="vp8"', 'video/webm; codecs="vp9"')
    assert hashlib.sha256(clip).hexdigest() == query["left"]["sha256"]
    assert clip[:4] == b"\x1a\x45\xdf\xa3"  # EBML: a Matroska/WebM file
    assert error_of(http(base + "/api/label", "POST", BOB,
                         {"query_id": qid, "choice": "left", "request_id": "bob-1"}))[:2] == (
        400, "FAILED_PRECONDITION")  # alice holds the lease
    for duplicate in (False, True):
        status, _, body = http(base + "/api/label", "POST", ALICE,
                               {"query_id": qid, "choice": "tie", "request_id": "alice-1"})
        reply = json.loads(body)
        assert status == 200 and reply["duplicate"] is duplicate
        assert reply["label"]["choice"] == "tie" and reply["label"]["labeler_id"] == "alice"
    assert env.labels()[qid].choice == Choice.TIE

    # A long poll whose browser went away is cancelled: nothing is leased to nobody.
    host, port = env.url.removeprefix("http://").rstrip("/").split(":")
    gone = HTTPConnection(host, int(port), timeout=5)
    gone.request("POST", "/api/lease", body=json.dumps({"wait_s": 20}),
                 headers={"Authorization": f"Bearer {ALICE}",
                          "Content-Type": "application/json"})
    time.sleep(0.3)
    gone.close()
    time.sleep(0.5)
    (qid,) = env.offer(1)
    time.sleep(0.5)
    assert env.queue.counts() == QueueCounts(pending=1, leased=0, available=1)
    status, _, body = http(base + "/api/lease", "POST", BOB, {"wait_s": 1})
    assert json.loads(body)["query"]["query_id"] == qid
    assert http(base + "/api/label", "POST", BOB,
                {"query_id": qid, "choice": "left", "request_id": "bob-2"})[0] == 200

    # No service behind it: UNAVAILABLE, as 503, saying where it looked.
    dead = serve.make_server("127.0.0.1:1", "127.0.0.1:0", handler=QuietHandler)
    threading.Thread(target=dead.serve_forever, daemon=True).start()
    try:
        status, code, message = error_of(http(dead.url + "api/identity", token=ALICE))
        assert (status, code) == (503, "UNAVAILABLE") and "127.0.0.1:1" in message
        assert error_of(http(dead.url + "api/run", token=ALICE))[:2] == (503, "UNAVAILABLE")
    finally:
        dead.shutdown()
        dead.server_close()


def undo_meta(seconds: str) -> bytes:
    return f'<meta name="prefdist-undo-seconds" content="{seconds}">'.encode()


def test_the_page_is_served_with_its_undo_window(env: Env) -> None:
    assert undo_meta("0") in http(env.url)[2]
    for kwargs, shown in (({}, "5"), ({"undo_seconds": 2.5}, "2.5")):
        web = serve.make_server(env.host.address, "127.0.0.1:0", handler=QuietHandler, **kwargs)
        threading.Thread(target=web.serve_forever, daemon=True).start()
        try:
            assert undo_meta(shown) in http(web.url + "index.html")[2]
        finally:
            web.shutdown()
            web.server_close()
    with pytest.raises(ValueError, match="undo-seconds"):
        serve.make_server(env.host.address, "127.0.0.1:0", undo_seconds=-1)


def test_tls_to_the_service_and_https_to_the_browser(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj",
         "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True, timeout=30)
    store = LabelStore(tmp_path / "labels.sqlite")
    queue = QueryQueue(store)
    host = ServiceHost([LabelingServicer(queue, TOKENS, TASK, WebmClips(tmp_path))],
                       ServerConfig(listen="127.0.0.1:0", tls_cert=str(cert), tls_key=str(key)))
    web = serve.make_server(host.address, "127.0.0.1:0", tls_ca=str(cert), tls_cert=str(cert),
                            tls_key=str(key), handler=QuietHandler)
    threading.Thread(target=web.serve_forever, daemon=True).start()
    try:
        assert web.url.startswith("https://127.0.0.1:")
        trusted = ssl.create_default_context(cafile=str(cert))
        status, _, body = http(web.url + "api/identity", token=BOB, context=trusted)
        assert (status, json.loads(body)["labeler_id"]) == (200, "bob")
        with pytest.raises(OSError):  # plain HTTP is not served
            urllib.request.urlopen(web.url.replace("https", "http") + "api/identity", timeout=5)
        with pytest.raises(ValueError, match="both"):
            serve.make_server(host.address, "127.0.0.1:0", tls_cert=str(cert))
    finally:
        web.shutdown()
        web.server_close()
        host.stop(grace=0.5)
        queue.close()
        store.close()


# -- the page, in chromium -------------------------------------------------------------------------

class Page:
    """One browser signed in (or not) to the labeler."""

    def __init__(self, driver: Any, url: str) -> None:
        self.driver = driver
        self.url = url
        self.shown: list[str] = []  # every query id this page presented

    def js(self, script: str, *args: Any) -> Any:
        return self.driver.execute_script(script, *args)

    def el(self, element_id: str) -> Any:
        from selenium.webdriver.common.by import By

        return self.driver.find_element(By.ID, element_id)

    def text(self, element_id: str) -> str:
        return self.js("return document.getElementById(arguments[0]).textContent",
                       element_id)

    def visible(self, element_id: str) -> bool:
        return bool(self.el(element_id).is_displayed())

    @property
    def state(self) -> str:
        return self.js("return document.body.dataset.state")

    def ready_query(self) -> str | None:
        """The query shown with both clips loaded and played through (so that an answer
        counts), or None."""
        q = self.js("return document.body.dataset.state === 'ready' && "
                    "document.body.dataset.armed === '1' ? document.body.dataset.queryId : null")
        if q and q not in self.shown:
            self.shown.append(q)
        return q

    def wait_query(self, timeout: float = 20.0, other_than: str | None = None) -> str:
        # Generous: under load (CI beside a training run) fetching and decoding a pair has
        # taken over 10 s.
        return wait_for(lambda: (q := self.ready_query()) and q != other_than and q,
                        timeout, "a pair of clips to be shown")

    @property
    def layout(self) -> str | None:
        return self.js("return document.body.dataset.layout || null")

    def shown_videos(self) -> list[str]:
        """The ids of the videos on screen."""
        return self.js("return [...document.querySelectorAll('#pair video')]"
                       ".filter(v => v.checkVisibility()).map(v => v.id)")

    def times(self) -> list[float]:
        return self.js("return [...document.querySelectorAll('#pair video')]"
                       ".filter(v => v.checkVisibility()).map(v => v.currentTime)")

    def assert_playing(self, timeout: float = 8.0) -> None:
        """The shown videos' currentTime advances (they play, not just show a frame): both
        clips', or the one composite's."""
        seen: list[set[float]] = [set() for _ in self.times()]
        assert len(seen) == (1 if self.layout == "side-by-side" else 2), self.shown_videos()

        def advanced() -> bool:
            for s, t in zip(seen, self.times(), strict=True):
                s.add(round(t, 3))
            return all(len(s) >= 4 and max(s) > 0.2 for s in seen)

        wait_for(advanced, timeout, "the videos to play")

    def log(self) -> str:
        """The Details panel's log: the service's codes and messages."""
        return self.text("tech-log")

    def loops(self) -> int:
        return int(self.js("return document.body.dataset.loops") or 0)

    def press(self, key: str) -> None:
        from selenium.webdriver.common.action_chains import ActionChains

        ActionChains(self.driver).send_keys(key).perform()

    def park(self) -> None:
        """Leave the labeler (giving back what the page holds), so that it leases nothing."""
        self.driver.get("about:blank")

    def sign_in(self, token: str) -> None:
        self.driver.get(self.url)
        wait_for(lambda: self.visible("signin"), 10, "the sign-in form")
        box = self.el("token")
        box.clear()
        box.send_keys(token)
        self.el("signin-button").click()


def keys() -> dict[str, tuple[str, Choice]]:
    from selenium.webdriver.common.keys import Keys

    return {"left": (Keys.ARROW_LEFT, Choice.LEFT), "right": (Keys.ARROW_RIGHT, Choice.RIGHT),
            "up": (Keys.ARROW_UP, Choice.TIE), "down": (Keys.ARROW_DOWN, Choice.INCOMPARABLE)}


@pytest.fixture(scope="module")
def browsers() -> Iterator[Callable[[], Any]]:
    made: list[Any] = []

    def make() -> Any:
        made.append(chromium_driver())
        return made[-1]

    yield make
    for driver in made:
        driver.quit()


@pytest.fixture(scope="module")
def alice(env: Env, browsers: Callable[[], Any]) -> Page:
    return Page(browsers(), env.url)


def signed_in(page: Page, token: str, name: str) -> Page:
    if page.state in (None, "signin") or name not in page.text("who"):
        page.sign_in(token)
        wait_for(lambda: name in page.text("who"), 10, f"{name} to be signed in")
    return page


def test_sign_in_play_and_label_with_each_key(env: Env, alice: Page) -> None:
    alice.sign_in("not-a-token-of-this-run")
    wait_for(lambda: alice.visible("signin-error"), 10, "the sign-in error")
    assert "doesn't accept that token" in alice.text("signin-error")
    assert "UNAUTHENTICATED" not in alice.text("signin-error")  # the service's words: in its title
    detail = alice.js("return document.getElementById('signin-error').dataset.detail")
    assert "UNAUTHENTICATED" in detail and "unknown token" in detail
    alice.sign_in(ORACLE)
    wait_for(lambda: "oracle-role" in alice.text("signin-error"), 10, "the oracle refusal")

    alice.sign_in(ALICE)
    wait_for(lambda: "alice" in alice.text("who"), 10, "alice to be signed in")
    assert alice.js("return sessionStorage.getItem('prefdist.labeler.token')") == ALICE
    offered = env.offer(4)
    expected: dict[str, Choice] = {}
    for i, (key, choice) in enumerate(keys().values()):
        qid = alice.wait_query()
        assert qid == offered[i]  # oldest first
        # The task's criterion first, in view; the general text below it, folded after the
        # first answer.
        general, criterion = TASK.instructions.rsplit("\n\n", 1)
        assert alice.text("criterion-text") == criterion and alice.visible("criterion-text")
        assert criterion.startswith("Pendulum:")
        assert alice.text("task-text") == general
        assert alice.js("return document.getElementById('instructions').open") is (i == 0)
        assert "pendulum" in alice.text("task-name")
        assert qid not in alice.driver.find_element("tag name", "main").text  # no ids shown
        alice.assert_playing()
        if i == 0:
            # Both start together and restart together once the longer clip has ended.
            wait_for(lambda: int(alice.js("return document.body.dataset.loops") or 0) >= 1,
                     8, "the pair to loop")
            alice.assert_playing()
        alice.press(key)
        expected[qid] = choice
        env.wait_labeled([qid])
        wait_for(lambda: "Saved" in alice.text("message"), 5, "the confirmation")
    labels = env.wait_labeled(offered)
    assert {q: r.choice for q, r in labels.items()} == expected
    assert {r.labeler for r in labels.values()} == {"alice"}
    assert {r.source for r in labels.values()} == {"human"}
    assert len({r.request_id for r in labels.values()}) == 4
    # Progress: this session's labels, and the service's count of hers.
    # The page counts a label when its reply arrives, which may be just after the commit.
    wait_for(lambda: alice.text("session-count") == "4", 5, "this session's count")
    wait_for(lambda: alice.text("my-count") == str(sum(
        r.labeler == "alice" for r in env.store.comparisons())), 5, "her label count")
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")


def test_a_lost_reply_is_retried_with_the_same_request_id(env: Env, alice: Page) -> None:
    signed_in(alice, ALICE, "alice")
    QuietHandler.label_requests.clear()
    # Chromium itself may resend a request whose reused connection closed with no reply,
    # but never one with a reply cut short: the page must retry at least once.
    QuietHandler.lose_label_replies[:] = ["empty", "cut"]
    (qid,) = env.offer(1)
    assert alice.wait_query() == qid
    alice.press(keys()["right"][0])
    wait_for(lambda: "already stored" in alice.text("message"), 15, "the retried label")
    label = env.wait_labeled([qid])[qid]
    assert label.choice == Choice.RIGHT
    sent = [r for r in QuietHandler.label_requests if r["query_id"] == qid]
    assert len(sent) == 3 and not QuietHandler.lose_label_replies
    assert {r["request_id"] for r in sent} == {label.request_id}
    assert sum(r.query_id == qid for r in env.store.comparisons()) == 1
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")


def test_waiting_state_clears_by_itself_when_a_query_is_offered(env: Env, alice: Page) -> None:
    signed_in(alice, ALICE, "alice")
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")
    assert alice.visible("waiting") and not alice.visible("pair")
    wait_for(lambda: alice.js("return document.body.dataset.wait") == "busy", 5, "busy")
    assert "busy practising" in alice.text("waiting")
    # A query whose clips are still being rendered: the page says so.
    left, right = f"R-L{env.n}", f"R-R{env.n}"
    rendering = env.queue.offer(fake_segment(left, 0.5), fake_segment(right, -0.5))
    wait_for(lambda: alice.js("return document.body.dataset.wait") == "rendering", 5,
             "the rendering notice")
    assert "1 pair is being made into videos" in alice.text("waiting")
    env.clips.render(left, FRAMES[0])
    env.clips.render(right, FRAMES[1])
    env.queue.mark_ready(rendering.id)
    assert alice.wait_query(timeout=5) == rendering.id
    alice.press(keys()["up"][0])
    env.wait_labeled([rendering.id])
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")
    alice.js("window.__noReload = true")
    time.sleep(0.5)
    assert alice.state == "waiting"
    (qid,) = env.offer(1)
    assert alice.wait_query(timeout=5) == qid  # the long poll wakes up
    assert not alice.visible("waiting") and alice.visible("pair")
    assert alice.js("return window.__noReload") is True
    alice.assert_playing()
    alice.press(keys()["down"][0])
    assert env.wait_labeled([qid])[qid].choice == Choice.INCOMPARABLE
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")


def test_a_reload_keeps_the_sign_in_and_gives_the_pair_back(env: Env, alice: Page) -> None:
    signed_in(alice, ALICE, "alice")
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")
    (qid,) = env.offer(1)
    assert alice.wait_query(timeout=5) == qid
    alice.driver.refresh()
    # Signed in still, and shown the same pair: its lease went back when the page went away.
    assert alice.wait_query(timeout=10) == qid
    assert "alice" in alice.text("who")
    alice.press(keys()["left"][0])
    assert env.wait_labeled([qid])[qid].choice == Choice.LEFT
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")


def test_a_side_by_side_composite_plays_in_one_video(env: Env, alice: Page) -> None:
    signed_in(alice, ALICE, "alice")
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")
    (composite,) = env.offer(1, side_by_side=True)
    assert alice.wait_query(timeout=5) == composite
    # Only the composite is fetched and shown, in one video across the pair's area.
    assert alice.layout == "side-by-side" and alice.shown_videos() == ["both-video"]
    assert alice.js("return [document.getElementById('left-video').getAttribute('src'), "
                    "document.getElementById('right-video').getAttribute('src')]") == [None] * 2
    assert alice.js("return document.getElementById('both-video').videoWidth") == 2 * WIDTH + GAP
    # "Left" and "Right" stay under the halves: each caption is centred under its clip.
    box = alice.js("""const r = (id) => document.getElementById(id).getBoundingClientRect();
        return [r('both-video'), r('both-left-caption'), r('both-right-caption'),
                r('pair')].map((b) => [b.left, b.right, b.top, b.bottom]);""")
    video, left, right, pair = box
    scale = (video[1] - video[0]) / (2 * WIDTH + GAP)
    for caption, centre in ((left, WIDTH / 2), (right, WIDTH + GAP + WIDTH / 2)):
        assert abs((caption[0] + caption[1]) / 2 - (video[0] + centre * scale)) < 3, box
        assert caption[2] >= video[3] - 1, box  # under the video
    assert video[1] - video[0] > (pair[1] - pair[0]) / 2  # wider than one half of the area
    assert alice.text("both-left-caption") == "Left" and alice.visible("both-left-caption")
    assert alice.text("both-right-caption") == "Right" and alice.visible("both-right-caption")
    # It plays, and loops.
    alice.assert_playing()
    wait_for(lambda: alice.loops() >= 2, 8, "the composite to loop")
    alice.assert_playing()
    # The label names the query's sides, as without a composite.
    alice.press(keys()["right"][0])
    assert env.wait_labeled([composite])[composite].choice == Choice.RIGHT
    # A query without one is shown as two clips again.
    (separate,) = env.offer(1)
    assert alice.wait_query(timeout=5, other_than=composite) == separate
    assert alice.layout == "separate"
    assert alice.shown_videos() == ["left-video", "right-video"]
    alice.assert_playing()
    alice.press(keys()["left"][0])
    assert env.wait_labeled([separate])[separate].choice == Choice.LEFT
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")


@pytest.mark.parametrize("which", ["left", "side_by_side"])
def test_a_clip_that_cannot_be_fetched_is_shown_released_and_skipped(env: Env, alice: Page,
                                                                    which: str) -> None:
    """A query whose clip, or whose side-by-side composite, cannot be fetched."""
    signed_in(alice, ALICE, "alice")
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")
    # Offered while the page waits: the page leases the broken one (the oldest) first.
    composite = which == "side_by_side"
    broken, clip_ids = env.offer_one(side_by_side=composite, broken=which)
    wait_for(lambda: broken in alice.log(), 10, "the clip error")
    assert alice.text("error") == "A clip of this pair is missing: skipped that pair for now."
    assert "NOT_FOUND" in alice.log() and "does not exist" in alice.log()
    assert f"the {which.replace('_', '-')} clip" in alice.log()
    (good,) = env.offer(1)
    assert alice.wait_query(timeout=15) == good
    assert alice.layout == "separate"
    # The broken query went back to the pool: only the shown one is leased.
    wait_for(lambda: env.queue.counts().leased == 1, 5, "the broken query to be released")
    env.clips.restore(clip_ids[which])
    alice.press(keys()["left"][0])
    env.wait_labeled([good])
    # Once its clip is back, the skipped query comes round again.
    assert alice.wait_query(timeout=15, other_than=good) == broken
    assert alice.layout == ("side-by-side" if composite else "separate")
    alice.assert_playing()
    alice.press(keys()["up"][0])
    assert env.wait_labeled([broken])[broken].labeler == "alice"
    wait_for(lambda: alice.state == "waiting", 10, "the waiting state")


def test_two_labelers_never_get_the_same_query(env: Env, alice: Page,
                                                browsers: Callable[[], Any]) -> None:
    signed_in(alice, ALICE, "alice")
    bob = signed_in(Page(browsers(), env.url), BOB, "bob")
    for page in (alice, bob):
        wait_for(lambda p=page: p.state == "waiting", 10, "the waiting state")
        page.shown.clear()
    offered = env.offer(8)
    errors: list[BaseException] = []

    def label(page: Page, key: str) -> None:
        try:
            pressed: set[str] = set()
            deadline = time.monotonic() + 40
            while not set(offered) <= set(env.labels()) and time.monotonic() < deadline:
                q = page.ready_query()
                if q and q not in pressed:
                    pressed.add(q)
                    page.press(key)
                time.sleep(0.05)
        except BaseException as e:  # reported by the test's thread
            errors.append(e)

    k = keys()
    threads = [threading.Thread(target=label, args=(alice, k["left"][0])),
               threading.Thread(target=label, args=(bob, k["right"][0]))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    labels = env.wait_labeled(offered, timeout=1)
    by = {name: {q for q, r in labels.items() if r.labeler == name} for name in ("alice", "bob")}
    assert by["alice"] and by["bob"], by
    assert by["alice"].isdisjoint(by["bob"]) and by["alice"] | by["bob"] == set(offered)
    assert set(alice.shown).isdisjoint(bob.shown)  # never even shown to both
    assert all(labels[q].choice == Choice.LEFT for q in by["alice"])
    assert all(labels[q].choice == Choice.RIGHT for q in by["bob"])
    assert sum(r.query_id in offered for r in env.store.comparisons()) == len(offered)
    bob.park()


def test_a_label_waits_out_its_undo_window(env: Env, alice: Page,
                                           browsers: Callable[[], Any]) -> None:
    from selenium.webdriver.common.keys import Keys

    assert not signed_in(alice, ALICE, "alice").visible("undo-hint")  # undo_seconds=0
    alice.park()  # or she would lease this test's queries
    web = serve.make_server(env.host.address, "127.0.0.1:0", handler=QuietHandler,
                            undo_seconds=UNDO_S)
    threading.Thread(target=web.serve_forever, daemon=True).start()
    page = None
    try:
        assert undo_meta(str(UNDO_S)) in http(web.url)[2]
        page = signed_in(Page(browsers(), web.url), BOB, "bob")
        assert page.visible("undo-hint") and "Backspace" in page.text("undo-hint")
        wait_for(lambda: page.state == "waiting", 10, "the waiting state")
        QuietHandler.label_requests.clear()

        def sent(qid: str) -> list[dict[str, Any]]:
            return [r for r in QuietHandler.label_requests if r["query_id"] == qid]

        def held() -> str | None:
            return page.js("return document.body.dataset.heldQuery || null")

        k = keys()
        (first,) = env.offer(1, side_by_side=True)
        (second,) = env.offer(1)

        # A choice is held, with its countdown, while the next pair is shown; nothing is sent.
        assert page.wait_query() == first
        assert page.layout == "side-by-side"
        page.press(k["left"][0])
        assert page.wait_query(other_than=first) == second
        assert page.layout == "separate"
        assert held() == first and page.visible("undo")
        shown = page.text("undo-text")
        assert shown.startswith("Left is better — saving in") and "Undo" in page.text("undo")
        wait_for(lambda: page.text("undo-text") != shown, 1.5, "the countdown to move")
        # Backspace takes it back: the same pair is shown again, and the other one goes back.
        page.press(Keys.BACKSPACE)
        assert page.wait_query(other_than=second) == first
        assert held() is None and not page.visible("undo")
        assert page.layout == "side-by-side"  # with its composite, playing again
        page.assert_playing()
        wait_for(lambda: env.queue.counts().leased == 1, 5, "the second pair to go back")
        assert not sent(first) and first not in env.labels()

        # The next choice is sent once its window has run out.
        chosen = time.monotonic()
        page.press(k["up"][0])
        assert page.wait_query(other_than=first) == second
        time.sleep(max(0.0, chosen + UNDO_S - 0.5 - time.monotonic()))
        assert held() == first and not sent(first)
        label = env.wait_labeled([first], timeout=5)[first]
        assert time.monotonic() - chosen >= UNDO_S - 0.2
        assert (label.query_id, label.choice, label.labeler) == (first, Choice.TIE, "bob")
        assert [r["request_id"] for r in sent(first)] == [label.request_id]
        wait_for(lambda: "Saved" in page.text("message"), 5, "the confirmation")
        assert page.text("session-count") == "1" and held() is None

        # Choosing while a label is held sends the held one at once.
        (third,) = env.offer(1)
        chosen = time.monotonic()
        page.press(k["right"][0])
        assert page.wait_query(other_than=second) == third
        assert held() == second and not sent(second)
        assert time.monotonic() - chosen < UNDO_S - 1  # its window is still open
        page.press(k["left"][0])
        assert env.wait_labeled([second], timeout=UNDO_S)[second].choice == Choice.RIGHT
        assert time.monotonic() - chosen < UNDO_S
        assert held() == third and not sent(third)

        # A reload within the window sends the held label; the page gives back the rest.
        (fourth,) = env.offer(1)
        assert page.wait_query(other_than=third) == fourth
        chosen = time.monotonic()
        page.press(k["down"][0])
        assert env.wait_labeled([third], timeout=UNDO_S)[third].choice == Choice.LEFT
        wait_for(lambda: held() == fourth, 5, "the fourth label to be held")
        wait_for(lambda: page.text("session-count") == "3", 5, "three labels counted")
        page.driver.refresh()
        assert env.wait_labeled([fourth], timeout=UNDO_S)[fourth].choice == Choice.INCOMPARABLE
        assert time.monotonic() - chosen < UNDO_S
        wait_for(lambda: "bob" in page.text("who") and page.state == "waiting", 10,
                 "the reloaded page to wait")
        # ...and counts it: sent again with its request id, it is stored once.
        wait_for(lambda: page.text("session-count") == "4", 5, "the reloaded count")
        assert page.text("hour-count") == "4"
        assert env.queue.counts().leased == 0

        # So does a sign-out.
        (fifth,) = env.offer(1)
        assert page.wait_query() == fifth
        chosen = time.monotonic()
        page.press(k["up"][0])
        wait_for(lambda: held() == fifth, 5, "the fifth label to be held")
        page.el("signout").click()
        assert env.wait_labeled([fifth], timeout=UNDO_S)[fifth].choice == Choice.TIE
        assert time.monotonic() - chosen < UNDO_S
        wait_for(lambda: env.queue.counts().leased == 0, 5, "every lease to be given back")
        queries = (first, second, third, fourth, fifth)
        labels = env.labels()
        assert {labels[q].labeler for q in queries} == {"bob"}
        assert all(sum(r.query_id == q for r in env.store.comparisons()) == 1 for q in queries)
    finally:
        if page is not None:
            page.park()
        web.shutdown()
        web.server_close()


def test_a_run_that_cannot_render_says_why_and_keeps_asking(tmp_path: Path,
                                                            browsers: Callable[[], Any]) -> None:
    """A service whose renderer could not start (no headless GL) refuses labeler leases
    with the reason; the page shows it, keeps the labeler signed in and asks again."""
    store = LabelStore(tmp_path / "labels.sqlite")
    queue = QueryQueue(store)
    reason = "clips cannot be rendered: no headless GL (install libegl1 or libosmesa6)"
    servicer = LabelingServicer(queue, TOKENS, TASK, clips=None, no_clips_reason=reason)
    host = ServiceHost([servicer], ServerConfig(listen="127.0.0.1:0"))
    web = serve.make_server(host.address, "127.0.0.1:0", handler=QuietHandler, undo_seconds=0)
    thread = threading.Thread(target=web.serve_forever, daemon=True)
    thread.start()
    try:
        queue.offer(fake_segment("A", 1.0), fake_segment("B", 0.0))
        page = Page(browsers(), web.url)
        page.sign_in(ALICE)
        wait_for(lambda: "libosmesa6" in page.log(), 15, "the renderer's error")
        assert "FAILED_PRECONDITION" in page.log()
        assert page.js("return document.body.dataset.wait") == "norender"
        assert "can't make videos" in page.text("waiting")
        assert "Trying again" in page.text("waiting") and "try 2 of 8" in page.text("waiting")
        assert "alice" in page.text("who") and not page.visible("signin")
        assert queue.counts().leased == 0  # nothing was handed out without clips
        # The run goes away: the page says it is not answering, in plain words.
        host.stop(grace=0.5)
        wait_for(lambda: page.js("return document.body.dataset.wait") == "unreachable", 15,
                 "the unreachable notice")
        assert "The run isn't answering" in page.text("waiting")
        assert "UNAVAILABLE" not in page.el("app").text and "UNAVAILABLE" in page.log()
        page.park()
    finally:
        web.shutdown()
        web.server_close()
        host.stop(grace=0.5)
        queue.close()
        store.close()


def in_view(page: Page) -> list[str]:
    """What of the pair and the answer buttons lies outside the window (empty: all in view,
    none of it scrolled away or cut)."""
    return page.js("""const out = [];
        const ids = [...document.querySelectorAll('#pair video, #controls button')]
            .filter((e) => e.checkVisibility());
        for (const e of ids) {
            const r = e.getBoundingClientRect();
            if (r.top < 0 || r.left < 0 || r.bottom > innerHeight || r.right > innerWidth
                || r.height < 30) out.push(`${e.id || e.textContent} ${JSON.stringify(r)}`);
        }
        if (document.scrollingElement.scrollHeight > innerHeight + 1) out.push('page scrolls');
        return out;""")


def view(page: Page, width: int, height: int, mobile: bool = False) -> None:
    page.driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
        "width": width, "height": height, "deviceScaleFactor": 1, "mobile": mobile})


def test_a_long_session_by_keyboard(env: Env, alice: Page) -> None:
    """Thirty answers by keyboard in a 1280x720 window, undo on: no pair twice, not even
    after a lease ran out; the buttons always in view; answers before a pair has played
    ignored; playback speed changes both clips together; the progress line rises to the
    initial-label target; and the finished run says so."""
    alice.park()
    web = serve.make_server(env.host.address, "127.0.0.1:0", handler=QuietHandler,
                            undo_seconds=1)
    threading.Thread(target=web.serve_forever, daemon=True).start()
    page = Page(alice.driver, web.url)
    n = 30
    answered = env.queue.statistics().labeled
    env.board.update(phase="pretraining", env_steps=0, initial_labels=answered + n,
                     next_label_target=answered + n)
    view(page, 1280, 720)
    try:
        offered = env.offer(n + 1)
        signed_in(page, CAROL, "carol")
        k = keys()
        order = [k[name][0] for name in ("left", "right", "up", "down")]
        shown: list[str] = []
        progress: list[int] = []
        tops: set[float] = set()
        for i in range(n):
            # Not yet played through: the answer is ignored, the buttons disabled.
            q = wait_for(lambda: page.state == "ready" and page.js(
                "return document.body.dataset.queryId"), 20, "a pair")
            if i == 0:
                assert page.js("return [document.body.dataset.armed, [...document.querySelectorAll("
                               "'#controls button')].map((b) => b.disabled)]") == ["", [True] * 4]
                page.press(order[i % 4])
                time.sleep(0.2)
                assert page.js("return document.body.dataset.heldQuery || null") is None
                assert page.js("return document.body.dataset.queryId") == q
            qid = page.wait_query()
            assert qid == q and qid not in shown, (qid, shown)
            shown.append(qid)
            assert not in_view(page), in_view(page)
            # ...and never moved by a notice coming or going, or the instructions folding.
            tops.add(page.js("return document.getElementById('controls')"
                             ".getBoundingClientRect().top"))
            assert len(tops) == 1, tops
            if i == 0:
                # Speed: both clips together, in step; kept for the pairs after.
                scrub = page.js("return document.getElementById('scrubber').max")
                assert abs(float(scrub) - max(FRAMES) / FPS) < 0.06, scrub  # the longer clip
                page.press("[")
                rates = page.js("return [...document.querySelectorAll('#pair video')]"
                                ".map((v) => v.playbackRate)")
                assert rates == [0.5, 0.5, 0.5], rates
                wait_for(lambda: 0.05 < max(page.times()) < 0.7, 5, "the pair mid-way")
                t = page.times()
                assert abs(t[0] - t[1]) < 0.1, t
                page.press("]")
                page.press("]")
                assert page.js("return document.body.dataset.speed") == "2"
                # A frame step pauses both and moves both by one frame.
                page.press(".")
                assert page.js("return document.body.dataset.paused") == "1"
                t0 = page.times()
                page.press(".")
                t1 = page.times()
                ends = [f / FPS for f in FRAMES]  # the shorter holds its last frame
                want = [min(max(t0) + 1 / FPS, end) for end in ends]
                assert all(abs(b - w) < 0.01 for b, w in zip(t1, want, strict=True)), (t0, t1)
                page.press(" ")
                assert page.js("return document.body.dataset.paused") == ""
            if i == 5:
                # Its lease runs out while it is open; the answer, held for undo, is not
                # offered back (nor is it refused).
                env.clock.offset += 61
            page.press(order[i % 4])
            if i == 7:
                # A double tap: the second press finds the next pair unseen, and is ignored;
                # the first answer can still be undone.
                time.sleep(0.35)
                page.press(order[i % 4])
                time.sleep(0.2)
                assert page.js("return document.body.dataset.heldQuery") == qid
            progress.append(int(page.text("progress-main").split(" / ")[0].replace(",", "")))
        labels = env.wait_labeled(shown, timeout=10)
        assert {r.labeler for r in labels.values()} == {"carol"}
        assert set(shown) <= set(offered) and len(set(shown)) == n
        assert "ALREADY_EXISTS" not in page.log() and not page.visible("error")
        wait_for(lambda: page.text("progress-main") == f"{answered + n} / {answered + n} "
                 "until training starts", 5, "the progress at its target")
        assert progress == sorted(progress) and progress[-1] > progress[0], progress
        assert page.text("session-count") == str(n) and page.text("hour-count") == str(n)

        # On a phone held sideways, the pair and the buttons fit too.
        qid = page.wait_query()
        view(page, 844, 390, mobile=True)
        time.sleep(0.3)
        assert not in_view(page), in_view(page)
        view(page, 1280, 720)
        page.press(k["left"][0])
        env.wait_labeled([qid], timeout=5)

        # The run finishes: the page says so, and stops asking.
        env.board.update(phase="finished", env_steps=100_000)
        wait_for(lambda: page.js("return document.body.dataset.wait") == "finished", 10,
                 "the finished screen")
        assert "This run has finished" in page.text("waiting") and page.visible("waiting")
        assert f"You gave {n + 1} labels" in page.text("waiting")
    finally:
        env.board.update(phase="training", env_steps=1000, initial_labels=0)
        page.driver.execute_cdp_cmd("Emulation.clearDeviceMetricsOverride", {})
        page.park()
        web.shutdown()
        web.server_close()
