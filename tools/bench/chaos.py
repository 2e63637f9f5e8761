"""Chaos benchmark: a human-feedback run labeled by scripted labelers while it is killed.

Setup: ``prefdist train PRESET --feedback human`` (a MuJoCo preset, Ray placement with env
workers as actors) serving on 127.0.0.1, and ``--labelers`` scripted labelers (default 8)
that do what a person does: lease a query, fetch both clips, think, answer. Half of them
talk gRPC, half go through the web labeler's HTTP API (``tools/labeler/serve.py``). A
labeler that loses the server keeps its answer and retries it with the same request id
until the service answers.

Faults: ``--kills`` times, at random moments of the run, one of

* ``run``: SIGKILL of the whole training process group, then ``prefdist train --resume``
  on the same port;
* ``worker``: SIGKILL of one env-worker actor process (Ray restarts it);
* ``web``: SIGKILL of the web labeler, then a new one on the same port.

It prints, last, one line of ``key=value`` figures: answers ``acknowledged``, labels
``stored``, ``lost`` (acknowledged, not stored), ``duplicated`` (stored twice), ``refused``
(answers the service turned down after a kill: NOT_FOUND, ALREADY_EXISTS or
FAILED_PRECONDITION for a pair the labeler had been given), ``seconds_lost`` (labeler time
on the refused pairs, lease to refusal), ``finished`` and ``labels`` (the run's final
count). Targets: 0 lost, 0 duplicated, 0 refused, 0 seconds lost, and the run finishes.
Example (about 10 minutes on 2 cores)::

    python tools/bench/chaos.py --kills 5
"""

from __future__ import annotations

import argparse
import json
import os
import random
import secrets
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from prefdist.services.auth import metadata  # noqa: E402
from prefdist.v1 import labeling_pb2 as pb  # noqa: E402
from prefdist.v1 import labeling_pb2_grpc as pb_grpc  # noqa: E402

CALL_TIMEOUT_S = 10.0
REFUSALS = {"NOT_FOUND", "ALREADY_EXISTS", "FAILED_PRECONDITION"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Unreachable(Exception):
    """The service (or the web labeler) did not answer: retry later."""


class Refused(Exception):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


@dataclass
class Tally:
    lock: threading.Lock = field(default_factory=threading.Lock)
    acked: dict[str, tuple[str, str, int]] = field(default_factory=dict)  # rid -> (who, q, seq)
    refused: list[tuple[str, str, str, float]] = field(default_factory=list)
    leases: int = 0


class GrpcClient:
    def __init__(self, address: str, token: str) -> None:
        self.address, self.md = address, metadata(token)
        self.channel = grpc.insecure_channel(address)
        self.stub = pb_grpc.LabelingServiceStub(self.channel)

    def _call(self, fn: Any, request: Any, **kw: Any) -> Any:
        try:
            return fn(request, metadata=self.md, timeout=CALL_TIMEOUT_S, **kw)
        except grpc.RpcError as e:
            code = e.code().name
            if code in ("UNAVAILABLE", "DEADLINE_EXCEEDED", "CANCELLED", "UNKNOWN"):
                raise Unreachable(code) from None
            raise Refused(code, e.details() or "") from None

    def lease(self) -> tuple[str, str, str] | None:
        request = pb.LeaseQueryRequest()
        request.wait.FromSeconds(2)
        r = self._call(self.stub.LeaseQuery, request)
        if not r.HasField("query"):
            return None
        return r.query.query_id, r.query.left.clip_id, r.query.right.clip_id

    def clip(self, clip_id: str) -> int:
        try:
            return sum(len(m.data) for m in self.stub.GetClip(
                pb.GetClipRequest(clip_id=clip_id), metadata=self.md, timeout=CALL_TIMEOUT_S))
        except grpc.RpcError as e:
            raise Unreachable(e.code().name) from None

    def submit(self, query_id: str, choice: str, request_id: str) -> tuple[int, bool]:
        r = self._call(self.stub.SubmitLabel, pb.SubmitLabelRequest(
            query_id=query_id, choice=pb.Choice.Value(f"CHOICE_{choice.upper()}"),
            request_id=request_id))
        return r.label.seq, r.duplicate

    def close(self) -> None:
        self.channel.close()


class WebClient:
    """The same calls through the web labeler's HTTP API, as its page makes them."""

    def __init__(self, url: str, token: str) -> None:
        self.url, self.token = url.rstrip("/"), token

    def _http(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        data = json.dumps(body).encode() if body is not None else None
        request = urllib.request.Request(self.url + path, data=data, method=method, headers={
            "Authorization": f"Bearer {self.token}", "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=CALL_TIMEOUT_S + 5) as reply:
                raw = reply.read()
                kind = reply.headers.get("Content-Type", "")
        except urllib.error.HTTPError as e:
            try:
                error = json.loads(e.read())["error"]
            except (ValueError, KeyError):
                raise Unreachable(f"HTTP {e.code}") from None
            if error["code"] in REFUSALS or e.code in (400, 401, 403):
                raise Refused(error["code"], error.get("message", "")) from None
            raise Unreachable(error["code"]) from None
        except (urllib.error.URLError, OSError) as e:
            raise Unreachable(str(e)) from None
        return json.loads(raw) if kind.startswith("application/json") else raw

    def lease(self) -> tuple[str, str, str] | None:
        q = self._http("POST", "/api/lease", {"wait_s": 2})["query"]
        return None if q is None else (q["query_id"], q["left"]["clip_id"],
                                       q["right"]["clip_id"])

    def clip(self, clip_id: str) -> int:
        return len(self._http("GET", f"/api/clip/{clip_id}"))

    def submit(self, query_id: str, choice: str, request_id: str) -> tuple[int, bool]:
        r = self._http("POST", "/api/label", {"query_id": query_id, "choice": choice,
                                               "request_id": request_id})
        return int(r["label"]["seq"]), bool(r["duplicate"])

    def close(self) -> None:
        pass


def labeler(name: str, client: GrpcClient | WebClient, think: tuple[float, float],
            tally: Tally, stop: threading.Event, seed: int) -> None:
    rng = random.Random(seed)
    while not stop.is_set():
        try:
            leased = client.lease()
        except (Unreachable, Refused):
            stop.wait(0.5)
            continue
        if leased is None:
            continue
        started = time.monotonic()
        query_id, left, right = leased
        with tally.lock:
            tally.leases += 1
        try:
            client.clip(left)
            client.clip(right)
        except (Unreachable, Refused):
            continue  # no clips, no answer: the pair comes back to someone
        stop.wait(rng.uniform(*think))
        choice, request_id = rng.choice(["left", "right", "tie"]), uuid.uuid4().hex
        while True:  # the answer is given: retry it until the service says what became of it
            try:
                seq, _ = client.submit(query_id, choice, request_id)
            except Unreachable:
                if stop.is_set():
                    break
                time.sleep(0.5)
                continue
            except Refused as e:
                with tally.lock:
                    tally.refused.append((name, query_id, e.code,
                                          time.monotonic() - started))
                break
            with tally.lock:
                tally.acked[request_id] = (name, query_id, seq)
            break


class Chaos:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args, self.work = args, work
        self.run_dir = work / "run"
        self.port, self.web_port = free_port(), free_port()
        self.names = [f"labeler{i}" for i in range(args.labelers)]
        self.tokens = {n: secrets.token_hex(16) for n in self.names}
        self.tokens_file = work / "tokens.json"
        self.tokens_file.write_text(json.dumps({"tokens": [
            *({"token": t, "labeler": n, "role": "labeler"} for n, t in self.tokens.items()),
            {"token": secrets.token_hex(16), "labeler": "ops", "role": "admin"}]}))
        os.chmod(self.tokens_file, 0o600)
        self.train: subprocess.Popen | None = None
        self.web: subprocess.Popen | None = None
        self.log = open(work / "train.log", "ab")  # noqa: SIM115 (closed in close())

    def start_train(self, resume: bool) -> None:
        cmd = [sys.executable, "-m", "prefdist.cli", "train"]
        if resume:
            cmd += ["--resume", str(self.run_dir)]
        else:
            a = self.args
            cmd += [a.preset, "--feedback", "human", "--steps", str(a.steps), "--labels",
                    str(a.labels), "--run-dir", str(self.run_dir), "--tokens",
                    str(self.tokens_file), "--listen", f"127.0.0.1:{self.port}",
                    "--seed", str(a.seed), "--set", "placement=ray", "--set", "workers=2",
                    "--set", "worker_cpus=0.5", "--set", "render_workers=1",
                    "--set", "clip_size=96x72", "--set", "clip_fps=15",
                    "--set", "pretrain_epochs=5", "--set", "checkpoint_every=2"]
        self.train = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT,
                                      cwd=self.work, start_new_session=True,
                                      env={**os.environ, "PYTHONPATH": str(REPO)})

    def start_web(self) -> None:
        self.web = subprocess.Popen(
            [sys.executable, str(REPO / "tools" / "labeler" / "serve.py"), "--target",
             f"127.0.0.1:{self.port}", "--listen", f"127.0.0.1:{self.web_port}",
             "--undo-seconds", "0"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def kill(self, what: str) -> str:
        if what == "run" and self.train is not None:
            os.killpg(self.train.pid, signal.SIGKILL)
            self.train.wait()  # Ray's processes die with it (they share its fate on Linux)
            self.start_train(resume=True)
            return "run"
        if what == "worker":  # once there is one (a resumed run may be starting its own)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not self.finished():
                pids = subprocess.run(["pgrep", "-f", "ray::EnvWorker"], capture_output=True,
                                      text=True).stdout.split()
                if pids:
                    os.kill(int(random.choice(pids)), signal.SIGKILL)
                    return "worker"
                time.sleep(0.5)
            return "worker (none found)"
        if self.web is not None:
            self.web.kill()
            self.web.wait()
            self.start_web()
        return "web"

    def finished(self) -> bool:
        return (self.run_dir / "summary.json").exists()

    def close(self) -> None:
        for proc in (self.web, self.train):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
        self.log.close()


def stored(store: Path) -> list[tuple[str, str, str]]:
    conn = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    try:
        return conn.execute("SELECT request_id, query_id, labeller FROM comparisons").fetchall()
    finally:
        conn.close()


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=5)
    p.add_argument("--labelers", type=int, default=8)
    p.add_argument("--preset", default="half-cheetah")
    p.add_argument("--steps", type=int, default=150_000)
    p.add_argument("--labels", type=int, default=200)
    p.add_argument("--think", type=float, nargs=2, default=(0.5, 3.0), metavar=("LO", "HI"),
                   help="seconds a labeler thinks before answering (uniform)")
    p.add_argument("--faults", default="run,worker,web", help="kinds of kill to draw from")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=1800.0)
    args = p.parse_args(argv)
    rng = random.Random(args.seed)
    kinds = args.faults.split(",")
    with tempfile.TemporaryDirectory(prefix="prefdist-chaos-") as tmp:
        chaos = Chaos(args, Path(tmp))
        tally, stop = Tally(), threading.Event()
        threads: list[threading.Thread] = []
        events: list[str] = []
        started = time.monotonic()
        try:
            chaos.start_train(resume=False)
            chaos.start_web()
            while not (chaos.run_dir / "services.json").exists():
                if time.monotonic() - started > 300:
                    raise SystemExit("the run did not start serving in 300 s")
                time.sleep(0.2)
            for i, name in enumerate(chaos.names):
                client: GrpcClient | WebClient = (
                    GrpcClient(f"127.0.0.1:{chaos.port}", chaos.tokens[name]) if i % 2 == 0
                    else WebClient(f"http://127.0.0.1:{chaos.web_port}", chaos.tokens[name]))
                t = threading.Thread(target=labeler, args=(
                    name, client, tuple(args.think), tally, stop, args.seed * 1000 + i),
                    daemon=True)
                t.start()
                threads.append(t)
            # Kill at random moments spread over the run (its length is unknown in advance:
            # each kill comes after a random wait of 15-45 s), every kind in turn, in a
            # random order.
            order = [kinds[i % len(kinds)] for i in range(args.kills)]
            rng.shuffle(order)
            for what in order:
                wait = rng.uniform(15, 45)
                deadline = time.monotonic() + wait
                while time.monotonic() < deadline and not chaos.finished():
                    time.sleep(0.5)
                if chaos.finished():
                    break
                events.append(chaos.kill(what))
                print(f"chaos: {time.monotonic() - started:.0f} s: killed {events[-1]}",
                      flush=True)
            while not chaos.finished() and time.monotonic() - started < args.timeout:
                if chaos.train is not None and chaos.train.poll() not in (None, 0):
                    break  # died by itself
                time.sleep(1.0)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=30)
            chaos.close()
        finished = chaos.finished()
        summary = json.loads((chaos.run_dir / "summary.json").read_text()) if finished else {}
        rows = stored(chaos.run_dir / "labels.sqlite")
        by_request: dict[str, int] = {}
        for request_id, _, _ in rows:
            by_request[request_id] = by_request.get(request_id, 0) + 1
        pairs = {(q, who) for _, q, who in rows}
        figures = {
            "kills": len(events), "faults": "+".join(events) or "-",
            "acknowledged": len(tally.acked), "stored": len(rows),
            "lost": sum(1 for rid in tally.acked if rid not in by_request),
            # A request id stored twice, or one labeler's answer to a query stored twice.
            "duplicated": max(len(rows) - len(by_request), len(rows) - len(pairs)),
            "refused": len(tally.refused),
            "seconds_lost": round(sum(r[3] for r in tally.refused), 1),
            "finished": finished, "labels": summary.get("labels", len(rows)),
            "leases": tally.leases, "seconds": round(time.monotonic() - started),
        }
        for name, query_id, code, _ in tally.refused:
            print(f"chaos: refused {name} {query_id[:12]} {code}")
        print(" ".join(f"{k}={v}" for k, v in figures.items()), flush=True)
        return figures


if __name__ == "__main__":
    main()
