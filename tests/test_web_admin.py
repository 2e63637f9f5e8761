"""The team view (tools/labeler's admin page) and a labeler serving several runs, end to end:
real LabelingServices (and a TrainerService) on loopback, the labeler's HTTP server, and
Debian's headless chromium under Selenium.

Run "a" collects two labels per query (so agreement exists), has rendered WebM clips and a
TrainerService with a few reported updates; run "b" takes one label per query and serves no
TrainerService (as the standalone server). alice and bob answer a's queries over gRPC before
the page looks: both answer q1-q3 (agreeing on q1 and q3), alice alone q4.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import grpc
import numpy as np
import pytest
from fakes import fake_segment
from helpers import chromium_driver, load_labeler_serve

from prefdist.core.types import WEBM_MEDIA_TYPES, ClipMeta
from prefdist.labels.store import LabelStore
from prefdist.queries.queue import QueryQueue
from prefdist.services.auth import Identity, Role, TokenTable
from prefdist.services.labeling import LabelingServicer, TaskDescription
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.services.trainer import MAX_HISTORY, RunStatusBoard, TrainerServicer
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc
from prefdist.v1 import trainer_pb2, trainer_pb2_grpc

ADMIN = "admin-team-token-0123456789"
ALICE = "alice-team-token-012345678"
BOB = "bob-team-token-0123456789a"
CAROL = "carol-team-token-01234567"  # a labeler of run a only
TOKENS_A = TokenTable({ADMIN: Identity("boss", Role.ADMIN),
                       ALICE: Identity("alice", Role.LABELER),
                       BOB: Identity("bob", Role.LABELER),
                       CAROL: Identity("carol", Role.LABELER)})
TOKENS_B = TokenTable({ADMIN: Identity("boss", Role.ADMIN),
                       ALICE: Identity("alice", Role.LABELER),
                       BOB: Identity("bob", Role.LABELER)})
TASK = TaskDescription("pendulum", "Pendulum-v1", "Keep the pendulum upright.")
TIMEOUT = 10.0
# Run a's answers: (query, alice's, bob's or None). Both agree on q1 and q3.
ANSWERS = [("q1", pb.CHOICE_LEFT, pb.CHOICE_LEFT), ("q2", pb.CHOICE_LEFT, pb.CHOICE_RIGHT),
           ("q3", pb.CHOICE_TIE, pb.CHOICE_TIE), ("q4", pb.CHOICE_RIGHT, None)]

serve = load_labeler_serve()


def make_webm(path: Path, seed: int, frames: int = 16) -> bytes:
    """A real WebM clip (VP8, else VP9): a dot moving across 96x72 frames at 20 fps."""
    for fourcc in ("VP80", "VP90"):
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 20.0, (96, 72))
        if writer.isOpened():
            break
    else:
        pytest.skip("this OpenCV build cannot write WebM (VP8 or VP9)")
    for i in range(frames):
        img = np.full((72, 96, 3), (40 + 20 * (seed % 5), 36, 30), np.uint8)
        cv2.circle(img, (8 + 5 * i, 36), 6, (255, 255, 255), -1)
        writer.write(img)
    writer.release()
    return path.read_bytes()


class Clips:
    """A ClipSource of real WebM clips in memory."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.meta: dict[str, ClipMeta] = {}
        self.data: dict[str, bytes] = {}

    def render(self, segment_id: str) -> ClipMeta:
        data = make_webm(self.workdir / f"{segment_id}.webm", len(self.meta))
        digest = hashlib.sha256(data).hexdigest()
        codec = "VP90" if b"V_VP9" in data[:4096] else "VP80"
        meta = ClipMeta(clip_id=digest, segment_id=segment_id,
                        media_type=WEBM_MEDIA_TYPES[codec], width=96, height=72, fps=20.0,
                        frames=16, size_bytes=len(data), sha256=digest)
        self.meta[segment_id], self.data[digest] = meta, data
        return meta

    def clip_for(self, segment_id: str) -> ClipMeta | None:
        return self.meta.get(segment_id)

    def read(self, clip_id: str) -> tuple[ClipMeta, bytes]:
        data = self.data[clip_id]  # KeyError: NOT_FOUND
        return self.meta[next(s for s, m in self.meta.items() if m.clip_id == clip_id)], data


@dataclass
class Run:
    name: str
    store: LabelStore
    queue: QueryQueue
    clips: Clips
    host: ServiceHost
    board: RunStatusBoard | None
    queries: dict[str, str] = field(default_factory=dict)  # our name -> query id

    @property
    def stub(self) -> pb_grpc.LabelingServiceStub:
        return pb_grpc.LabelingServiceStub(grpc.insecure_channel(self.host.address))

    def offer(self, name: str, rendered: bool = True) -> str:
        left, right = f"{self.name}-{name}-L", f"{self.name}-{name}-R"
        if rendered:
            self.clips.render(left)
            self.clips.render(right)
        query = self.queue.offer(fake_segment(left, 0.5), fake_segment(right, -0.5))
        if rendered:
            self.queue.mark_ready(query.id)
        self.queries[name] = query.id
        return query.id

    def close(self) -> None:
        self.host.stop(grace=0.5)
        self.queue.close()
        self.store.close()


def start_run(tmp: Path, name: str, tokens: TokenTable, labels_per_query: int,
              trainer: bool, clips: bool = True) -> Run:
    store = LabelStore(tmp / f"{name}.sqlite")
    queue = QueryQueue(store, labels_per_query=labels_per_query)
    source = Clips(tmp)
    servicers: list[Any] = [LabelingServicer(queue, tokens, TASK, source if clips else None,
                                             no_clips_reason="the test renders none")]
    board = None
    if trainer:
        board = RunStatusBoard(task="pendulum", feedback="human")
        servicers.append(TrainerServicer(board, tokens))
    host = ServiceHost(servicers, ServerConfig(listen="127.0.0.1:0"))
    return Run(name, store, queue, source, host, board)


def md(token: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),)


@dataclass
class Env:
    a: Run
    b: Run
    single: Any  # the labeler over run a alone (the admin page at /admin)
    several: Any  # the labeler over runs a and b


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("web_admin")
    a = start_run(tmp, "a", TOKENS_A, labels_per_query=2, trainer=True)
    b = start_run(tmp, "b", TOKENS_B, labels_per_query=1, trainer=False)
    stub = a.stub
    for name, alice, bob in ANSWERS:
        qid = a.offer(name)
        for token, choice in ((ALICE, alice), (BOB, bob)):
            if choice is not None:
                stub.SubmitLabel(pb.SubmitLabelRequest(query_id=qid, choice=choice,
                                                       request_id=f"{token[:5]}-{name}"),
                                 metadata=md(token), timeout=TIMEOUT)
    a.offer("q5")  # the newest rendered query: GetPolicyClip's
    assert a.board is not None
    # A narrow true-return range (as Pendulum's): its ticks must still read apart.
    for i, (accuracy, true_return) in enumerate([(0.6, math.nan), (0.7, -1262.0),
                                                  (0.8, -1221.0)], 1):
        a.board.update(env_steps=1000 * i, labels=3 * i, labels_answered=3 * i,
                       heldout_accuracy=accuracy, predicted_reward_mean=0.1 * i,
                       true_return=true_return, policy_version=i)
    for name in ("b1", "b2", "b3"):
        b.offer(name)
    servers = []
    single = serve.make_server(a.host.address, "127.0.0.1:0", handler=QuietHandler)
    several = serve.make_server(a.host.address, "127.0.0.1:0", handler=QuietHandler)
    several.add_runs([("a", a.host.address), ("b", b.host.address)])
    for server in (single, several):
        servers.append(threading.Thread(target=server.serve_forever, daemon=True))
        servers[-1].start()
    yield Env(a, b, single, several)
    for server in (single, several):
        server.shutdown()
        server.server_close()
    a.close()
    b.close()


class QuietHandler(serve.Handler):
    def log_message(self, format: str, *args: Any) -> None:
        pass


def http(url: str, token: str | None = None) -> tuple[int, dict[str, str], bytes]:
    request = urllib.request.Request(
        url, headers={} if token is None else {"Authorization": f"Bearer {token}"})
    opener = urllib.request.build_opener(NoRedirect)
    try:
        with opener.open(request, timeout=TIMEOUT) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


class NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any) -> None:
        return None


def api(url: str, token: str | None = None) -> tuple[int, Any]:
    status, _, body = http(url, token)
    return status, json.loads(body)


# -- the API: GetStatistics' per-labeler figures, GetPolicyClip, GetRunHistory ---------------

def test_statistics_give_each_labelers_rate_and_agreement(env: Env) -> None:
    stats = env.a.stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md(ADMIN),
                                     timeout=TIMEOUT)
    by = {x.labeler_id: x for x in stats.labelers}
    assert set(by) == {"alice", "bob"} and stats.labels_per_query == 2
    assert (by["alice"].labels, by["bob"].labels) == (4, 3)
    for x in by.values():  # three pairs both answered, two of them alike
        assert x.compared == 3 and x.HasField("agreement")
        assert x.agreement == pytest.approx(2 / 3)
        # All within a second: the rate is over the minimum span of a minute.
        assert x.labels_per_hour == pytest.approx(60 * x.labels)
        first, last = x.first_label_time.ToSeconds(), x.last_label_time.ToSeconds()
        assert time.time() - 60 < first <= last <= time.time() + 1
    assert stats.agreement == pytest.approx(2 / 3)
    # A labeler sees their own figures only.
    own = env.a.stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md(BOB),
                                   timeout=TIMEOUT)
    assert [(x.labeler_id, x.labels, x.compared) for x in own.labelers] == [("bob", 3, 3)]
    # One label per query (run b): nothing compared, agreement unset; before a label, no times.
    lone = env.b.stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md(ALICE),
                                    timeout=TIMEOUT).labelers
    assert len(lone) == 1 and lone[0].compared == 0 and not lone[0].HasField("agreement")
    assert not lone[0].HasField("first_label_time") and lone[0].labels_per_hour == 0


def test_policy_clip_is_the_newest_rendered_query_and_errors_say_why(
        env: Env, tmp_path: Path) -> None:
    stub = env.a.stub
    r = stub.GetPolicyClip(pb.GetPolicyClipRequest(), metadata=md(ALICE), timeout=TIMEOUT)
    newest = env.a.queue.get(env.a.queries["q5"])
    assert newest is not None and r.query_id == newest.id
    assert r.clip.clip_id == env.a.clips.meta[newest.left_id].clip_id
    assert not r.clip.HasField("true_return")
    assert abs(r.create_time.ToNanoseconds() / 1e9 - newest.created_at) < 1e-3
    data = b"".join(m.data for m in stub.GetClip(pb.GetClipRequest(clip_id=r.clip.clip_id),
                                                 metadata=md(ALICE), timeout=TIMEOUT))
    assert hashlib.sha256(data).hexdigest() == r.clip.sha256
    # A run with nothing rendered yet, and one that renders no clips at all.
    empty = start_run(tmp_path, "empty", TOKENS_B, 1, trainer=False)
    bare = start_run(tmp_path, "bare", TOKENS_B, 1, trainer=False, clips=False)
    try:
        empty.offer("unrendered", rendered=False)
        for run, code, words in ((empty, grpc.StatusCode.NOT_FOUND, "no clip is rendered"),
                                 (bare, grpc.StatusCode.FAILED_PRECONDITION,
                                  "the test renders none")):
            with pytest.raises(grpc.RpcError) as e:
                run.stub.GetPolicyClip(pb.GetPolicyClipRequest(), metadata=md(ADMIN),
                                       timeout=TIMEOUT)
            assert e.value.code() == code and words in e.value.details()
        with pytest.raises(grpc.RpcError) as e:
            stub.GetPolicyClip(pb.GetPolicyClipRequest(), metadata=md("not-a-token-at-all"),
                               timeout=TIMEOUT)
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    finally:
        empty.close()
        bare.close()


def test_run_history_lists_each_update_and_stays_bounded(env: Env) -> None:
    trainer = trainer_pb2_grpc.TrainerServiceStub(grpc.insecure_channel(env.a.host.address))
    h = trainer.GetRunHistory(trainer_pb2.GetRunHistoryRequest(), metadata=md(BOB),
                              timeout=TIMEOUT)
    assert (h.task, h.feedback) == ("pendulum", "human")
    # The board's first point (the run's start), then the three updates.
    assert [p.env_steps for p in h.points] == [0, 1000, 2000, 3000]
    assert [round(p.heldout_accuracy, 3) for p in h.points[1:]] == [0.6, 0.7, 0.8]
    assert math.isnan(h.points[1].true_return) and h.points[3].true_return == -1221.0
    times = [p.update_time.ToNanoseconds() for p in h.points]
    assert times == sorted(times)
    with pytest.raises(grpc.RpcError) as e:
        trainer.GetRunHistory(trainer_pb2.GetRunHistoryRequest(), metadata=md("x" * 20),
                              timeout=TIMEOUT)
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    # A long run: every other point is dropped past MAX_HISTORY, spanning the whole run.
    board = RunStatusBoard()
    for step in range(1, 2 * MAX_HISTORY + 500):
        board.update(env_steps=step)
    steps = [p["env_steps"] for p in board.history()]
    assert MAX_HISTORY // 2 <= len(steps) <= MAX_HISTORY and steps[0] == 1
    gaps = {b - a for a, b in itertools.pairwise(steps)}
    assert gaps == {4} and steps[-1] > 2 * MAX_HISTORY + 490


# -- the HTTP endpoints -----------------------------------------------------------------------

def test_admin_endpoints_need_an_admin_token_and_say_so(env: Env) -> None:
    url = env.single.url
    status, body = api(f"{url}api/admin/team", ALICE)
    assert status == 403 and body["error"]["code"] == "PERMISSION_DENIED"
    assert "admin-role token" in body["error"]["message"] and "labeler" in body["error"]["message"]
    status, body = api(f"{url}api/admin/team")
    assert status == 401 and body["error"]["code"] == "UNAUTHENTICATED"
    status, team = api(f"{url}api/admin/team", ADMIN)
    assert status == 200 and {x["labeler_id"]: x["labels"] for x in team["labelers"]} == {
        "alice": 4, "bob": 3}
    status, history = api(f"{url}api/admin/history", ADMIN)
    assert status == 200 and len(history["points"]) == 4
    assert history["points"][1]["true_return"] is None  # NaN is not JSON: null
    # A server without TrainerService (run b, as the standalone server) has nothing to plot.
    status, history = api(f"{env.several.url}run/b/api/admin/history", ADMIN)
    assert status == 200 and history["points"] == [] and "TrainerService" in \
        history["unavailable"]
    status, body = api(f"{url}api/runs", ALICE)
    assert status == 404 and "one run" in body["error"]["message"]


def test_several_runs_route_to_the_one_most_in_need_and_each_can_be_picked(env: Env) -> None:
    url = env.several.url
    status, r = api(f"{url}api/runs", ALICE)
    runs = {x["name"]: x for x in r["runs"]}
    # a: q5 ready for alice (q4 she answered); b: three ready.
    assert status == 200 and (runs["a"]["available"], runs["b"]["available"]) == (1, 3)
    assert runs["a"]["task"] == "pendulum" and runs["a"]["phase"] == "unspecified"
    assert "task" not in runs["b"]  # no TrainerService there
    assert r["suggested"] == "b"
    # carol is known to run a only: b says so, and a is where she is sent.
    status, r = api(f"{url}api/runs", CAROL)
    runs = {x["name"]: x for x in r["runs"]}
    assert runs["b"]["error"]["code"] == "UNAUTHENTICATED" and r["suggested"] == "a"
    # Each run's API and page under /run/NAME/.
    for name, run in (("a", env.a), ("b", env.b)):
        status, stats = api(f"{url}run/{name}/api/stats", ADMIN)
        assert status == 200 and stats["pending"] == run.queue.counts().pending
        status, _, page = http(f"{url}run/{name}/")
        assert status == 200 and b"/static/app.js" in page
    assert api(f"{url}run/a/api/stats", ADMIN)[1]["pending"] != \
        api(f"{url}run/b/api/stats", ADMIN)[1]["pending"]
    status, headers, _ = http(f"{url}run/b")
    assert status == 302 and headers["Location"] == "/run/b/"
    status, body = api(f"{url}run/nope/api/stats", ADMIN)
    assert status == 404 and "no run named 'nope'" in body["error"]["message"] and \
        "a, b" in body["error"]["message"]
    status, body = api(f"{url}api/stats", ADMIN)
    assert status == 404 and "several runs" in body["error"]["message"]
    status, _, page = http(url)
    assert status == 200 and b"/static/runs.js" in page
    # Bad --target / --targets input is refused with what is wrong.
    with pytest.raises(ValueError, match="NAME=HOST:PORT"):
        env.several.add_runs([("a", "127.0.0.1:1")])
    with pytest.raises(ValueError, match=r"\[NAME=\]HOST:PORT"):
        serve.parse_targets(["a=nonsense"])
    assert serve.parse_targets(["h:1", "x=h:2"]) == [("run1", "h:1"), ("x", "h:2")]


# -- the pages, in chromium -----------------------------------------------------------------

@pytest.fixture(scope="module")
def driver() -> Iterator[Any]:
    d = chromium_driver()
    yield d
    d.quit()


def wait_for(condition: Callable[[], Any], timeout: float = 15.0, what: str = "it") -> Any:
    deadline = time.monotonic() + timeout
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)
    return value


def sign_in(driver: Any, token: str) -> None:
    from selenium.webdriver.common.by import By

    wait_for(lambda: driver.find_element(By.ID, "signin").is_displayed(), what="sign-in")
    box = driver.find_element(By.ID, "token")
    box.clear()
    box.send_keys(token)
    driver.find_element(By.ID, "signin-button").click()


def test_admin_page_shows_the_team_the_plots_and_the_agent(env: Env, driver: Any) -> None:
    js = driver.execute_script
    driver.get(f"{env.single.url}admin")
    sign_in(driver, ALICE)
    wait_for(lambda: "needs an admin token" in js(
        "return document.getElementById('signin-error').textContent"), what="the refusal")
    sign_in(driver, ADMIN)
    rows = wait_for(lambda: js(
        "return [...document.querySelectorAll('#team tbody tr')].map(r => "
        "[r.dataset.labeler, ...[...r.cells].map(c => c.textContent)])"), what="the team")
    by = {r[0]: r[1:] for r in rows}
    assert set(by) == {"alice", "bob"}
    # labeller, labels, labels/hour, holding, last label, agreement
    assert by["alice"][1:4] == ["4", "240", "0"] and by["bob"][1:4] == ["3", "180", "0"]
    assert by["alice"][5] == by["bob"][5] == "67% of 3"
    assert js("return document.getElementById('agreement').textContent") == "67%"
    # labels: 4 updates and the live count; accuracy and r̂: 3 updates; true return: 2.
    wait_for(lambda: js("return [...document.querySelectorAll('#plot-grid svg')]"
                        ".map(s => s.dataset.points)") == ["5", "3", "3", "2"],
             what="the plots")
    newest = env.a.queue.get(env.a.queries["q5"])
    assert newest is not None
    clip = env.a.clips.meta[newest.left_id].clip_id
    wait_for(lambda: js("const v = document.getElementById('policy-video'); "
                        "return v.dataset.clipId === arguments[0] && v.readyState >= 2", clip),
             what="the agent's latest clip to load")
    # At 1280x720 (the page redraws its plots to the new size) everything fits unscrolled,
    # each plot's labels within it, and no two ticks of a plot read alike.
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
        "width": 1280, "height": 720, "deviceScaleFactor": 1, "mobile": False})
    try:
        wait_for(lambda: js("return innerWidth === 1280 && innerHeight === 720 && "
                            "document.getElementById('plot-true').viewBox.baseVal.width === "
                            "document.getElementById('plot-true').clientWidth"),
                 what="the plots redrawn at 1280x720")
        layout = js("""
            const box = (e) => { const r = e.getBoundingClientRect();
              return [r.left, r.top, r.right, r.bottom]; };
            const root = document.documentElement;
            return {scroll: [root.scrollWidth, root.scrollHeight],
              boxes: [...document.querySelectorAll('#team, #policy-video, #plot-grid svg')]
                .map((e) => [e.id, box(e)]),
              plots: [...document.querySelectorAll('#plot-grid svg')].map((s) => ({
                id: s.id, box: box(s),
                texts: [...s.querySelectorAll('text')].map((t) => [t.textContent, box(t)]),
                ticks: [...s.querySelectorAll('text.tick.y')].map((t) => t.textContent),
                ends: [...s.querySelectorAll('text.tick.x')].map((t) => t.textContent)}))};""")
    finally:
        driver.execute_cdp_cmd("Emulation.clearDeviceMetricsOverride", {})
    assert layout["scroll"][0] <= 1280 and layout["scroll"][1] <= 720, layout["scroll"]
    def inside(box: list[float], outer: tuple[float, float, float, float]) -> bool:
        return outer[0] <= box[0] and outer[1] <= box[1] and box[2] <= outer[2] and \
            box[3] <= outer[3]

    for name, box in layout["boxes"]:
        assert inside(box, (0, 0, 1280, 720)), (name, box)
    for plot in layout["plots"]:
        for text, box in plot["texts"]:
            assert inside(box, tuple(plot["box"])), (plot["id"], text, box, plot["box"])
        assert len(plot["ticks"]) >= 3 and len(set(plot["ticks"])) == len(plot["ticks"]), plot
        assert len(plot["ends"]) == 2 and plot["ends"][0] != plot["ends"][1], plot
    ticks = {plot["id"]: plot["ticks"] for plot in layout["plots"]}
    # Round steps, with the decimals they need: -1262 to -1221 in steps of 10.
    assert ticks["plot-true"] == ["-1.27k", "-1.26k", "-1.25k", "-1.24k", "-1.23k", "-1.22k"]
    assert ticks["plot-accuracy"] == ["0.60", "0.65", "0.70", "0.75", "0.80"]


def test_run_picker_sends_a_labeller_where_labels_are_needed(env: Env, driver: Any) -> None:
    js = driver.execute_script
    driver.execute_script("sessionStorage.clear()")
    driver.get(env.several.url)
    sign_in(driver, ALICE)
    wait_for(lambda: driver.current_url.endswith("/run/b/"), what="the run most in need")

    def shown() -> str | None:
        return js("return document.body.dataset.state === 'ready' ? "
                  "document.body.dataset.queryId : null")

    b_query = wait_for(shown, what="a pair of run b")
    assert b_query in {env.b.queries[name] for name in ("b1", "b2", "b3")}
    # Picking the other run from the list (signed in already: the tab keeps the token).
    driver.get(env.several.url)
    wait_for(lambda: js("return document.querySelector('#runs tr[data-run=a] a')"),
             what="the run list")
    js("document.querySelector('#runs tr[data-run=a] a').click()")
    wait_for(lambda: driver.current_url.endswith("/run/a/"), what="run a's page")
    assert wait_for(shown, what="a pair of run a") == env.a.queries["q5"]
    driver.get("about:blank")  # give the pair back
