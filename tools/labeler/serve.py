"""The web labeler: a page for people to compare two clips, served over a LabelingService.

::

    python tools/labeler/serve.py --target HOST:PORT [--listen 127.0.0.1:8080] \\
        [--tls-ca CA.pem] [--tls-cert CERT.pem --tls-key KEY.pem] [--undo-seconds 5] \\
        [--insecure]
    python tools/labeler/serve.py --target a=HOST:PORT --target b=HOST:PORT ...  # several

The page is served over plain HTTP only on loopback; beyond it, HTTPS (``--tls-cert``,
``--tls-key``) or ``--insecure``, which warns at every start, as does a plaintext
``--target`` beyond loopback (no ``--tls-ca``).

It is a plain gRPC client of the public API (``proto/prefdist/v1/labeling.proto``) and holds
nothing of its own: every browser request carries the labeler's token in an
``Authorization: Bearer <token>`` header, and is forwarded as one LabelingService call with
that token as the call's bearer token. The server never stores a token and has none of its
own, so it can do exactly what the token's owner may do, and runs anywhere that can reach
the service (another machine than training). gRPC status codes become HTTP status codes,
with the service's message in the JSON body ``{"error": {"code": "NOT_FOUND", "message":
...}}``.

Endpoints (all but the static files need the header):

=======================  ==================  =================================================
``GET /``                                    the page (``static/``)
``GET /api/identity``    GetIdentity         ``{"labeler_id", "role"}``
``POST /api/lease``      LeaseQuery          body ``{"wait_s": 20}`` (a long poll, capped at
                                             25 s); ``{"query": {...} | null, ...}``
``GET /api/clip/ID``     GetClip             the clip's bytes, checked against its SHA-256
``POST /api/label``      SubmitLabel         body ``{"query_id", "choice", "request_id"}``,
                                             choice ``left|right|tie|incomparable``
``POST /api/release``    ReleaseLease        body ``{"query_id"}``
``GET /api/stats``       GetStatistics and   counts of the pool and of the caller's labels;
                         WatchQueries        ``available``: what the caller could lease now
``GET /admin``                                the team view (admin tokens): ``static/admin.*``
``GET /api/admin/team``  GetStatistics       every labeler's counts, rate and agreement
                                             (admin tokens only: 403 otherwise)
``GET /api/admin/history`` GetRunHistory     TrainerService's figures per policy update
``GET /api/policy_clip`` GetPolicyClip       the newest rendered clip of the agent
``GET /api/runs``        (each run)          several runs: what each has to label, and the
                                             one that most needs the caller's labels
``GET /api/run``         GetRunStatus        the run's progress (TrainerService; 501 where
                                             the target serves none)
=======================  ==================  =================================================

With several targets (``--target NAME=HOST:PORT`` repeated, or ``--targets FILE``) each
run's page and endpoints are under ``/run/NAME/`` and ``/`` is the run picker
(``static/runs.html``); one ``--target HOST:PORT`` serves as above.

A label is held on the page for ``--undo-seconds`` (default 5) before it is sent, so that
the labeler can take it back (Backspace): the service has no RPC to withdraw a stored label.
The page learns the window from ``<meta name="prefdist-undo-seconds">`` in ``index.html``,
filled in as it is served; 0 sends each label at once.

Only the Python standard library's ``http.server`` and ``grpcio``/``protobuf`` are needed,
with the generated code in ``prefdist/v1`` (imported from this checkout when ``prefdist`` is
not installed; it pulls in nothing else of prefdist).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import ipaddress
import json
import math
import re
import select
import signal
import socket
import ssl
import sys
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import grpc
from google.protobuf import duration_pb2

try:
    from prefdist.v1 import labeling_pb2 as pb
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc
    from prefdist.v1 import trainer_pb2 as trainer_pb
    from prefdist.v1 import trainer_pb2_grpc as trainer_grpc
except ImportError:  # run from a checkout without installing prefdist
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from prefdist.v1 import labeling_pb2 as pb
    from prefdist.v1 import labeling_pb2_grpc as pb_grpc
    from prefdist.v1 import trainer_pb2 as trainer_pb
    from prefdist.v1 import trainer_pb2_grpc as trainer_grpc

STATIC = Path(__file__).resolve().parent / "static"
PAGES = {"/": ("index.html", "text/html; charset=utf-8"),
         "/index.html": ("index.html", "text/html; charset=utf-8"),
         "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
         "/static/style.css": ("style.css", "text/css; charset=utf-8"),
         "/admin": ("admin.html", "text/html; charset=utf-8"),
         "/static/admin.js": ("admin.js", "text/javascript; charset=utf-8"),
         "/static/admin.css": ("admin.css", "text/css; charset=utf-8"),
         "/static/runs.js": ("runs.js", "text/javascript; charset=utf-8")}
MAX_MESSAGE_BYTES = 16 * 1024 * 1024  # the service's own limit
MAX_BODY_BYTES = 64 * 1024
MAX_LEASE_WAIT_S = 25.0  # below the service's 30 s cap and most proxies' idle timeouts
CALL_TIMEOUT_S = 15.0
CLIP_TIMEOUT_S = 60.0
UNDO_SECONDS = 5.0
UNDO_PLACEHOLDER = b"@UNDO_SECONDS@"  # in index.html
_SECURITY_HEADERS = {
    "Content-Security-Policy": ("default-src 'self'; media-src 'self' blob:; img-src 'self' "
                                "data:; object-src 'none'; base-uri 'none'; "
                                "frame-ancestors 'none'; form-action 'none'"),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
}
CHOICES = {"left": pb.CHOICE_LEFT, "right": pb.CHOICE_RIGHT, "tie": pb.CHOICE_TIE,
           "incomparable": pb.CHOICE_INCOMPARABLE}
CHOICE_NAMES = {v: k for k, v in CHOICES.items()}
ROLE_NAMES = {pb.ROLE_LABELER: "labeler", pb.ROLE_ORACLE: "oracle", pb.ROLE_ADMIN: "admin"}

# gRPC status -> HTTP status, as grpc-gateway maps them (google.rpc.Code's documented
# HTTP equivalents). The page decides on the gRPC code, which the body always carries.
HTTP_STATUS = {
    grpc.StatusCode.INVALID_ARGUMENT: 400,
    grpc.StatusCode.FAILED_PRECONDITION: 400,
    grpc.StatusCode.OUT_OF_RANGE: 400,
    grpc.StatusCode.UNAUTHENTICATED: 401,
    grpc.StatusCode.PERMISSION_DENIED: 403,
    grpc.StatusCode.NOT_FOUND: 404,
    grpc.StatusCode.ALREADY_EXISTS: 409,
    grpc.StatusCode.ABORTED: 409,
    grpc.StatusCode.RESOURCE_EXHAUSTED: 429,
    grpc.StatusCode.CANCELLED: 499,
    grpc.StatusCode.UNKNOWN: 500,
    grpc.StatusCode.INTERNAL: 500,
    grpc.StatusCode.DATA_LOSS: 500,
    grpc.StatusCode.UNIMPLEMENTED: 501,
    grpc.StatusCode.UNAVAILABLE: 503,
    grpc.StatusCode.DEADLINE_EXCEEDED: 504,
}
_PRINTABLE = re.compile(r"[\x20-\x7e]*")
RPC_OF = {"/api/identity": "GetIdentity", "/api/lease": "LeaseQuery", "/api/clip": "GetClip",
          "/api/label": "SubmitLabel", "/api/release": "ReleaseLease",
          "/api/stats": "GetStatistics", "/api/admin/team": "GetStatistics",
          "/api/admin/history": "GetRunHistory", "/api/policy_clip": "GetPolicyClip",
          "/api/runs": "GetStatistics",
          "/api/run": "GetRunStatus"}


def brief(value: str, limit: int = 64) -> str:
    """``value`` quoted for an error message, cut to its first ``limit`` characters (as the
    service quotes a caller's strings)."""
    if len(value) <= limit:
        return repr(value)
    return f"{value[:limit]!r}… ({len(value)} characters)"


class HttpError(Exception):
    """An answer of this server's own (bad HTTP request, bad upstream reply)."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


def open_channel(target: str, tls_ca: str | None = None) -> grpc.Channel:
    """A channel to the LabelingService: plaintext, or TLS checked against the CA in the
    PEM file ``tls_ca``. It carries no credentials of its own: tokens go on each call."""
    options = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_send_message_length", MAX_MESSAGE_BYTES)]
    if tls_ca is None:
        return grpc.insecure_channel(target, options=options)
    try:
        ca = Path(tls_ca).read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read the TLS CA certificate {tls_ca}: {e}") from None
    return grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=ca),
                               options=options)


def _seconds(d: duration_pb2.Duration) -> float:
    return d.ToNanoseconds() / 1e9


def clip_json(c: pb.Clip) -> dict[str, Any]:
    return {"clip_id": c.clip_id, "segment_id": c.segment_id, "media_type": c.media_type,
            "width": c.width, "height": c.height, "fps": c.fps, "frames": c.frames,
            "size_bytes": c.size_bytes, "sha256": c.sha256, "steps": c.steps}


def lease_json(r: pb.LeaseQueryResponse) -> dict[str, Any]:
    if not r.HasField("query"):
        return {"query": None, "retry_after_s": _seconds(r.retry_after)}
    q = r.query
    return {"query": {"query_id": q.query_id, "left": clip_json(q.left),
                      "right": clip_json(q.right),
                      "side_by_side": clip_json(q.side_by_side)
                      if q.HasField("side_by_side") else None,
                      "task": {"name": q.task.name, "env_id": q.task.env_id,
                               "instructions": q.task.instructions},
                      "create_time": q.create_time.ToNanoseconds() / 1e9},
            "lease_expire_time": r.lease_expire_time.ToNanoseconds() / 1e9}


def label_json(r: pb.SubmitLabelResponse) -> dict[str, Any]:
    lab = r.label
    return {"label": {"seq": lab.seq, "query_id": lab.query_id, "request_id": lab.request_id,
                      "choice": CHOICE_NAMES.get(lab.choice, str(lab.choice)),
                      "labeler_id": lab.labeler_id,
                      "create_time": lab.create_time.ToNanoseconds() / 1e9},
            "duplicate": r.duplicate}


class LabelerServer(ThreadingHTTPServer):
    """The HTTP server; ``stub`` is its only link to the service."""

    daemon_threads = True

    def __init__(self, listen: tuple[str, int], channel: grpc.Channel, target: str,
                 handler: type[BaseHTTPRequestHandler] | None = None,
                 ssl_context: ssl.SSLContext | None = None,
                 undo_seconds: float = UNDO_SECONDS) -> None:
        self.channel = channel
        self.target = target
        self.undo_seconds = undo_seconds
        self.stub = pb_grpc.LabelingServiceStub(channel)
        self.trainer = trainer_grpc.TrainerServiceStub(channel)
        self.runs: dict[str, RunView] = {}  # several runs (add_runs); empty: this one only
        self.ssl_context = ssl_context
        super().__init__(listen, handler or Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"{'https' if self.ssl_context else 'http'}://{host}:{port}/"

    def finish_request(self, request: Any, client_address: Any) -> None:
        # In the connection's own thread: a slow TLS handshake holds up nobody else.
        if self.ssl_context is not None:
            request.settimeout(Handler.timeout)
            request = self.ssl_context.wrap_socket(request, server_side=True)
        super().finish_request(request, client_address)

    def handle_error(self, request: Any, client_address: Any) -> None:
        error = sys.exc_info()[1]
        if isinstance(error, (ssl.SSLError, ConnectionError, TimeoutError)):
            # A failed handshake (e.g. plain HTTP sent to HTTPS), a client gone: one line.
            sys.stderr.write(f"{client_address[0]} - connection dropped: {error}\n")
            return
        super().handle_error(request, client_address)

    def server_close(self) -> None:
        super().server_close()
        self.channel.close()
        for run in self.runs.values():
            run.channel.close()

    def add_runs(self, targets: list[tuple[str, str]], tls_ca: str | None = None) -> None:
        """Serve several runs, ``(name, HOST:PORT)`` each: each run's page and API under
        ``/run/NAME/``, the run picker at ``/``. The server's own target is not one of them
        unless listed."""
        for name, target in targets:
            if name in self.runs:
                raise ValueError(f"two runs are named {name!r}: give each --target its own "
                                 "NAME=HOST:PORT")
            if not RUN_NAME.fullmatch(name):
                raise ValueError(f"run name {brief(name)} must be 1-64 letters, digits, "
                                 "'.', '_' or '-'")
            self.runs[name] = RunView(self, name, target, open_channel(target, tls_ca))


class Handler(BaseHTTPRequestHandler):
    server: LabelerServer
    protocol_version = "HTTP/1.1"
    server_version = "prefdist-labeler"
    sys_version = ""
    timeout = 120  # idle keep-alive connections close after this

    # -- plumbing ------------------------------------------------------------------------
    def log_message(self, format: str, *args: Any) -> None:
        # The request line and status only: never headers, so never a token.
        sys.stderr.write(f"{self.address_string()} - {format % args}\n")

    def _send(self, status: int, body: bytes, content_type: str,
              headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in {**_SECURITY_HEADERS, **(headers or {})}.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _error(self, status: int, code: str, message: str) -> None:
        self._json(status, {"error": {"code": code, "message": message}})

    def _rpc_error(self, method: str, e: grpc.RpcError) -> None:
        code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
        details = (e.details() if hasattr(e, "details") else None) or "(no message)"
        if code == grpc.StatusCode.UNAVAILABLE:
            details = (f"the labeling service at {self.server.target} is unavailable "
                       f"(shutting down or unreachable): {details}")
        self._error(HTTP_STATUS.get(code, 500), code.name, f"{method}: {details}")

    def _metadata(self) -> tuple[tuple[str, str], ...]:
        """The browser's Authorization header, forwarded as is (the service judges it)."""
        header = self.headers.get("Authorization")
        if header is None:
            return ()
        if not _PRINTABLE.fullmatch(header):
            raise HttpError(400, "INVALID_ARGUMENT",
                            "the Authorization header must be printable ASCII")
        return (("authorization", header),)

    def _body(self) -> dict[str, Any]:
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            raise HttpError(400, "INVALID_ARGUMENT", "bad Content-Length") from None
        if length > MAX_BODY_BYTES:
            raise HttpError(413, "RESOURCE_EXHAUSTED", "request body too large")
        raw = self.rfile.read(length) if length > 0 else b"{}"
        try:
            body = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise HttpError(400, "INVALID_ARGUMENT", "the request body is not JSON") from None
        if not isinstance(body, dict):
            raise HttpError(400, "INVALID_ARGUMENT", "the request body must be a JSON object")
        return body

    def _client_gone(self) -> bool:
        """Whether the browser closed the connection (during a long poll). While a request
        is outstanding a browser sends nothing more on its connection, so anything readable
        is the end of it."""
        sock = self.connection
        try:
            readable, _, _ = select.select([sock], [], [], 0)
            if not readable:
                return False
            if isinstance(sock, ssl.SSLSocket):
                return True
            return sock.recv(1, socket.MSG_PEEK) == b""
        except (OSError, ValueError):
            return True

    def _dispatch(self, routes: dict[str, Callable[..., None]]) -> None:
        if self.server.runs and not self._route_run():
            return
        path = urlsplit(self.path).path
        try:
            if path in PAGES and self.command in ("GET", "HEAD"):
                self.static(*PAGES[path])
                return
            if self.command == "GET" and path.startswith("/api/clip/"):
                path = "/api/clip"
                self.api_clip(unquote(urlsplit(self.path).path.removeprefix("/api/clip/")))
                return
            route = routes.get(path)
            if route is None:
                self.close_connection = True  # whatever body it has is unread
                self._error(404, "NOT_FOUND", f"no {self.command} {brief(path)} here")
                return
            route()
        except HttpError as e:
            self.close_connection = True  # its body may be unread
            self._error(e.status, e.code, e.message)
        except grpc.RpcError as e:
            self._rpc_error(RPC_OF.get(path, path), e)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True

    def do_GET(self) -> None:
        self._dispatch({"/api/identity": self.api_identity, "/api/stats": self.api_stats,
                        "/api/admin/team": self.api_admin_team,
                        "/api/admin/history": self.api_admin_history,
                        "/api/policy_clip": self.api_policy_clip, "/api/runs": self.api_runs,
                        "/api/run": self.api_run})

    def do_HEAD(self) -> None:
        self._dispatch({})

    def do_POST(self) -> None:
        self._dispatch({"/api/lease": self.api_lease, "/api/label": self.api_label,
                        "/api/release": self.api_release})

    # -- static files ----------------------------------------------------------------------
    def static(self, name: str, content_type: str) -> None:
        body = (STATIC / name).read_bytes()
        if name == "index.html":
            body = body.replace(UNDO_PLACEHOLDER, f"{self.server.undo_seconds:g}".encode())
        self._send(200, body, content_type)

    # -- API -------------------------------------------------------------------------------
    def api_identity(self) -> None:
        r = self.server.stub.GetIdentity(pb.GetIdentityRequest(), metadata=self._metadata(),
                                         timeout=CALL_TIMEOUT_S)
        self._json(200, {"labeler_id": r.labeler_id,
                         "role": ROLE_NAMES.get(r.role, str(r.role))})

    def api_lease(self) -> None:
        body = self._body()
        try:
            wait = float(body.get("wait_s", 0))
        except (TypeError, ValueError):
            raise HttpError(400, "INVALID_ARGUMENT", "wait_s must be a number") from None
        if not 0 <= wait < float("inf"):
            raise HttpError(400, "INVALID_ARGUMENT", "wait_s must be zero or positive")
        wait = min(wait, MAX_LEASE_WAIT_S)
        request = pb.LeaseQueryRequest()
        request.wait.FromNanoseconds(int(wait * 1e9))
        md = self._metadata()
        future = self.server.stub.LeaseQuery.future(request, metadata=md,
                                                    timeout=wait + CALL_TIMEOUT_S)
        # A long poll: if the browser goes away (a closed tab, a sign-out), cancel the call so
        # that no query is leased to nobody; one that was leased all the same goes back.
        while True:
            try:
                response = future.result(timeout=0.25)
                break
            except grpc.FutureTimeoutError:
                if self._client_gone():
                    if not future.cancel() and future.exception() is None:
                        self._release_quietly(future.result(), md)
                    self.close_connection = True
                    return
        # Leased just as the browser left, or the answer cannot be delivered: give it back.
        if self._client_gone():
            self._release_quietly(response, md)
            self.close_connection = True
            return
        try:
            self._json(200, lease_json(response))
        except (BrokenPipeError, ConnectionResetError):
            self._release_quietly(response, md)
            raise

    def _release_quietly(self, response: pb.LeaseQueryResponse,
                         md: tuple[tuple[str, str], ...]) -> None:
        if response.HasField("query"):
            with contextlib.suppress(grpc.RpcError):
                self.server.stub.ReleaseLease(
                    pb.ReleaseLeaseRequest(query_id=response.query.query_id), metadata=md,
                    timeout=CALL_TIMEOUT_S)

    def api_clip(self, clip_id: str) -> None:
        chunks: list[bytes] = []
        first: pb.Clip | None = None
        stream = self.server.stub.GetClip(pb.GetClipRequest(clip_id=clip_id),
                                          metadata=self._metadata(), timeout=CLIP_TIMEOUT_S)
        for message in stream:
            if first is None:
                first = message.clip
            chunks.append(message.data)
        data = b"".join(chunks)
        if first is None:
            raise HttpError(502, "DATA_LOSS", f"GetClip: the service sent nothing for clip "
                            f"{clip_id!r}")
        if first.sha256 and hashlib.sha256(data).hexdigest() != first.sha256.lower():
            raise HttpError(502, "DATA_LOSS", f"GetClip: clip {clip_id!r} arrived corrupt "
                            "(its bytes do not match its SHA-256); lease again")
        # The clip's media type with its codec, e.g. 'video/webm; codecs="vp8"', as the
        # Content-Type: the page plays the blob it makes of the reply.
        media = first.media_type or "application/octet-stream"
        if not (media.startswith("video/") and media.isascii() and media.isprintable()):
            media = "application/octet-stream"  # never let a reply be taken for a page
        self._send(200, data, media, {"X-Clip-Sha256": first.sha256})

    def api_label(self) -> None:
        body = self._body()
        choice = CHOICES.get(str(body.get("choice", "")))
        if choice is None:
            raise HttpError(400, "INVALID_ARGUMENT",
                            f"choice must be one of {', '.join(CHOICES)}, got "
                            f"{brief(str(body.get('choice')))}")
        request = pb.SubmitLabelRequest(query_id=str(body.get("query_id", "")), choice=choice,
                                        request_id=str(body.get("request_id", "")))
        r = self.server.stub.SubmitLabel(request, metadata=self._metadata(),
                                         timeout=CALL_TIMEOUT_S)
        self._json(200, label_json(r))

    def api_release(self) -> None:
        body = self._body()
        r = self.server.stub.ReleaseLease(
            pb.ReleaseLeaseRequest(query_id=str(body.get("query_id", ""))),
            metadata=self._metadata(), timeout=CALL_TIMEOUT_S)
        self._json(200, {"released": r.released})

    def api_stats(self) -> None:
        md = self._metadata()
        s = self.server.stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md,
                                           timeout=CALL_TIMEOUT_S)
        # WatchQueries' first message: the pool's counts as the caller sees them now (for a
        # labeler, `available` counts only queries with rendered clips).
        available = None
        watch = self.server.stub.WatchQueries(pb.WatchQueriesRequest(), metadata=md,
                                              timeout=CALL_TIMEOUT_S)
        try:
            first = next(watch, None)
            if first is not None:
                available = first.available
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.FAILED_PRECONDITION:  # no clips: leave it out
                raise
        finally:
            watch.cancel()
        self._json(200, {"pending": s.pending, "leased": s.leased, "labeled": s.labeled,
                         "offered": s.offered, "labels_per_second": s.labels_per_second,
                         "available": available,
                         "labelers": [{"labeler_id": x.labeler_id, "labels": x.labels,
                                        "leased": x.leased} for x in s.labelers]})

    def api_run(self) -> None:
        """The run's progress (TrainerService.GetRunStatus, served beside the
        LabelingService by ``prefdist train``): what the page's progress line shows. A
        standalone LabelingService has none: UNIMPLEMENTED, as 501."""
        r = trainer_grpc.TrainerServiceStub(self.server.channel).GetRunStatus(
            trainer_pb.GetRunStatusRequest(), metadata=self._metadata(), timeout=CALL_TIMEOUT_S)
        self._json(200, run_json(r))

    # -- the team view (admin page) and several runs -----------------------------------------
    def _route_run(self) -> bool:
        """With several runs: whether to go on dispatching, for the run named by the
        ``/run/NAME/`` prefix (``self.server`` becomes that run's view, ``self.path`` the
        rest) or for what is served at the root (the run picker, static files, /api/runs);
        False once this has answered (a redirect, an unknown run)."""
        parts = urlsplit(self.path)
        path = parts.path
        if path in ("/", "/index.html"):
            self._send(200, (STATIC / "runs.html").read_bytes(), "text/html; charset=utf-8")
            return False
        if path == "/api/runs" or (path.startswith("/static/") and path in PAGES):
            return True
        match = re.fullmatch(r"/run/([^/]+)(/.*)?", path)
        names = ", ".join(self.server.runs)
        if match is None:
            self.close_connection = True
            self._error(404, "NOT_FOUND", f"no {self.command} {brief(path)} here: this labeler "
                        f"serves several runs ({names}); pick one at / or use /run/NAME/")
            return False
        run = self.server.runs.get(unquote(match[1]))
        if run is None:
            self.close_connection = True
            self._error(404, "NOT_FOUND", f"no run named {brief(unquote(match[1]))} here; the "
                        f"runs are {names}")
            return False
        if match[2] is None:
            self._send(302, b"", "text/plain", {"Location": f"/run/{match[1]}/"})
            return False
        self.path = match[2] + (f"?{parts.query}" if parts.query else "")
        self.server = run  # type: ignore[assignment]  # a LabelerServer for this request
        return True

    def _require_admin(self, md: tuple[tuple[str, str], ...]) -> None:
        who = self.server.stub.GetIdentity(pb.GetIdentityRequest(), metadata=md,
                                           timeout=CALL_TIMEOUT_S)
        if who.role != pb.ROLE_ADMIN:
            raise HttpError(403, "PERMISSION_DENIED",
                            f"the admin page needs an admin-role token; {who.labeler_id!r} "
                            f"has the {ROLE_NAMES.get(who.role, str(who.role))} role")

    def api_admin_team(self) -> None:
        md = self._metadata()
        self._require_admin(md)
        s = self.server.stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md,
                                           timeout=CALL_TIMEOUT_S)
        self._json(200, {
            "pending": s.pending, "leased": s.leased, "labeled": s.labeled,
            "offered": s.offered, "labels_per_second": s.labels_per_second,
            "labels_per_query": s.labels_per_query,
            "agreement": s.agreement if s.HasField("agreement") else None,
            "labelers": [{
                "labeler_id": x.labeler_id, "labels": x.labels, "leased": x.leased,
                "first_label_time": _time(x, "first_label_time"),
                "last_label_time": _time(x, "last_label_time"),
                "labels_per_hour": x.labels_per_hour, "compared": x.compared,
                "agreement": x.agreement if x.HasField("agreement") else None,
            } for x in s.labelers]})

    def api_admin_history(self) -> None:
        md = self._metadata()
        try:
            h = self.server.trainer.GetRunHistory(trainer_pb.GetRunHistoryRequest(),
                                                  metadata=md, timeout=CALL_TIMEOUT_S)
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.UNIMPLEMENTED:
                raise
            # A server without TrainerService (the standalone one): no run to plot.
            self._json(200, {"task": "", "feedback": "", "points": [],
                             "unavailable": f"{self.server.target} serves no TrainerService "
                             "(not a training run): nothing to plot"})
            return
        self._json(200, {"task": h.task, "feedback": h.feedback, "points": [{
            "time": p.update_time.ToNanoseconds() / 1e9, "env_steps": p.env_steps,
            "labels": p.labels, "labels_answered": p.labels_answered,
            "heldout_accuracy": _finite(p.heldout_accuracy),
            "predicted_reward_mean": _finite(p.predicted_reward_mean),
            "true_return": _finite(p.true_return), "reward_pearson": _finite(p.reward_pearson),
            "policy_version": p.policy_version} for p in h.points]})

    def api_policy_clip(self) -> None:
        r = self.server.stub.GetPolicyClip(pb.GetPolicyClipRequest(),
                                           metadata=self._metadata(), timeout=CALL_TIMEOUT_S)
        self._json(200, {"clip": clip_json(r.clip), "query_id": r.query_id,
                         "create_time": r.create_time.ToNanoseconds() / 1e9})

    def api_runs(self) -> None:
        if not self.server.runs:
            raise HttpError(404, "NOT_FOUND", "this labeler serves one run (one --target): "
                            "there is no run to pick")
        md = self._metadata()
        runs = [self._run_summary(run, md) for run in self.server.runs.values()]
        self._json(200, {"runs": runs, "suggested": most_in_need(runs)})

    def _run_summary(self, run: RunView, md: tuple[tuple[str, str], ...]) -> dict[str, Any]:
        """What the run picker shows of ``run`` for the caller; ``error`` where the run
        cannot be asked (down, or the caller's token is not one of its tokens)."""
        out: dict[str, Any] = {"name": run.name, "target": run.target}
        try:
            s = run.stub.GetStatistics(pb.GetStatisticsRequest(), metadata=md,
                                       timeout=RUNS_TIMEOUT_S)
            out.update(pending=s.pending, labeled=s.labeled, offered=s.offered,
                       labels_per_second=s.labels_per_second,
                       mine=sum(x.labels for x in s.labelers))
            out["available"] = _available(run.stub, md)
        except grpc.RpcError as e:
            code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
            out["error"] = {"code": code.name, "message": e.details() or "(no message)"}
            return out
        with contextlib.suppress(grpc.RpcError):  # no TrainerService: no task or phase
            st = run.trainer.GetRunStatus(trainer_pb.GetRunStatusRequest(), metadata=md,
                                          timeout=RUNS_TIMEOUT_S)
            out.update(task=st.task, phase=trainer_pb.RunPhase.Name(st.phase)
                       .removeprefix("RUN_PHASE_").lower())
        return out


RUN_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")
RUNS_TIMEOUT_S = 5.0


RUN_PHASES = {trainer_pb.RUN_PHASE_PRETRAINING: "pretraining",
              trainer_pb.RUN_PHASE_TRAINING: "training",
              trainer_pb.RUN_PHASE_FINISHED: "finished"}


def run_json(r: trainer_pb.GetRunStatusResponse) -> dict[str, Any]:
    """The counts of GetRunStatus a labeler's page shows; ``phase`` null when unreported."""
    return {"task": r.task, "phase": RUN_PHASES.get(r.phase),
            **{name: getattr(r, name) for name in (
                "env_steps", "total_steps", "labels", "labels_answered", "label_budget",
                "initial_labels", "next_label_target", "queries_pending")}}


class RunView:
    """One of several runs, standing in for the LabelerServer while a request for it is
    handled (``Handler.server``): its own target, channel and stubs; the rest is the
    server's."""

    def __init__(self, server: LabelerServer, name: str, target: str,
                 channel: grpc.Channel) -> None:
        self._server = server
        self.name, self.target, self.channel = name, target, channel
        self.stub = pb_grpc.LabelingServiceStub(channel)
        self.trainer = trainer_grpc.TrainerServiceStub(channel)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._server, name)


def most_in_need(runs: list[dict[str, Any]]) -> str | None:
    """The run that most needs the caller's labels: the most queries the caller could label
    now (``available``), then the most waiting (``pending``); the first listed on a tie.
    None when no run answered."""
    best = None
    for run in runs:
        if "error" in run:
            continue
        key = (run.get("available") or 0, run.get("pending") or 0)
        if best is None or key > best[0]:
            best = (key, run["name"])
    return None if best is None else best[1]


def _available(stub: pb_grpc.LabelingServiceStub, md: tuple[tuple[str, str], ...]
               ) -> int | None:
    """WatchQueries' first count: what the caller could lease now (None: no clips)."""
    watch = stub.WatchQueries(pb.WatchQueriesRequest(), metadata=md, timeout=RUNS_TIMEOUT_S)
    try:
        first = next(watch, None)
        return None if first is None else first.available
    except grpc.RpcError as e:
        if e.code() != grpc.StatusCode.FAILED_PRECONDITION:
            raise
        return None
    finally:
        watch.cancel()


def _finite(x: float) -> float | None:
    """JSON has no NaN: a figure not measured yet is null."""
    return x if math.isfinite(x) else None


def _time(message: Any, field: str) -> float | None:
    return getattr(message, field).ToNanoseconds() / 1e9 if message.HasField(field) else None


def parse_targets(targets: list[str], targets_file: str | None = None) -> list[tuple[str, str]]:
    """``[NAME=]HOST:PORT`` from ``--target`` (repeated) and the lines of ``--targets FILE``
    (blank lines and ``#`` comments skipped), as ``(name, target)``; unnamed runs are
    ``run1``, ``run2``, ... in order."""
    specs = list(targets)
    if targets_file is not None:
        try:
            lines = Path(targets_file).read_text().splitlines()
        except OSError as e:
            raise ValueError(f"cannot read --targets {targets_file}: {e}") from None
        specs += [line.split("#", 1)[0].strip() for line in lines]
        specs = [spec for spec in specs if spec]
    out = []
    for i, spec in enumerate(specs, 1):
        name, sep, target = spec.rpartition("=")
        if not sep:
            name = f"run{i}"
        host, colon, port = target.rpartition(":")
        if not (colon and host and port.isdigit()):
            raise ValueError(f"a target must be [NAME=]HOST:PORT, got {spec!r}")
        out.append((name, target))
    if not out:
        raise ValueError("give at least one --target HOST:PORT (or --targets FILE)")
    return out


def is_loopback(host: str) -> bool:
    """Whether ``host`` reaches only this machine (``localhost``, 127.0.0.0/8, ::1); any other
    name counts as beyond loopback. (As prefdist.services.server.is_loopback, which this
    file does not import: it needs nothing of prefdist but the generated code.)"""
    host = host.strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return False
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def plaintext_warnings(target: str, listen: str, tls_ca: str | None,
                       tls_cert: str | None) -> list[str]:
    """What crosses a network in clear text with these settings, one line each."""
    warnings = []
    if tls_cert is None and not is_loopback(parse_listen(listen)[0]):
        warnings.append(f"warning: serving the page on {listen} over plain HTTP (--insecure): "
                        "labelers' tokens cross the network in clear text")
    if tls_ca is None and not is_loopback(target.rpartition(":")[0] or target):
        warnings.append(f"warning: talking to {target} without TLS (no --tls-ca): labelers' "
                        "tokens cross the network in clear text")
    return warnings


def parse_listen(listen: str) -> tuple[str, int]:
    host, sep, port = listen.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"listen address must be HOST:PORT, got {listen!r}")
    return host.strip("[]"), int(port)


def make_server(target: str, listen: str = "127.0.0.1:8080", tls_ca: str | None = None,
                tls_cert: str | None = None, tls_key: str | None = None,
                handler: type[BaseHTTPRequestHandler] | None = None,
                undo_seconds: float = UNDO_SECONDS, insecure: bool = False) -> LabelerServer:
    """Bind the HTTP server (port 0: any free port; see ``server.url``). The page holds each
    label for ``undo_seconds`` before sending it (0: at once). Plain HTTP beyond loopback is
    refused unless ``insecure``."""
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("HTTPS needs both --tls-cert and --tls-key")
    host, _ = parse_listen(listen)
    if tls_cert is None and not is_loopback(host) and not insecure:
        raise ValueError(f"refusing to serve the page on {listen} over plain HTTP: labelers' "
                         "tokens would cross the network in clear text. Give --tls-cert PEM "
                         "--tls-key PEM, listen on 127.0.0.1, or pass --insecure to serve "
                         "plain HTTP anyway")
    if not 0 <= undo_seconds < float("inf"):
        raise ValueError(f"--undo-seconds must be zero or positive, got {undo_seconds}")
    context = None
    if tls_cert is not None:
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            context.load_cert_chain(tls_cert, tls_key)
        except (OSError, ssl.SSLError) as e:
            raise ValueError(f"cannot load the HTTPS certificate {tls_cert} and key "
                             f"{tls_key}: {e}") from None
    address = parse_listen(listen)
    channel = open_channel(target, tls_ca)
    try:
        return LabelerServer(address, channel, target, handler, context, undo_seconds)
    except OSError as e:
        channel.close()
        raise ValueError(f"cannot listen on {listen}: {e}") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Serve the web labeler: a page where people compare pairs of clips, "
                    "backed by a run's LabelingService (gRPC).")
    p.add_argument("--target", action="append", default=[], metavar="[NAME=]HOST:PORT",
                   help="HOST:PORT of the run's LabelingService, e.g. 127.0.0.1:50051; "
                        "repeat it (optionally as NAME=HOST:PORT) to serve several runs, "
                        "each under /run/NAME/, with a run picker at /")
    p.add_argument("--targets", metavar="FILE",
                   help="several runs, one [NAME=]HOST:PORT a line (# comments)")
    p.add_argument("--listen", default="127.0.0.1:8080",
                   help="HOST:PORT for the page (default 127.0.0.1:8080; port 0: any)")
    p.add_argument("--tls-ca", help="PEM CA certificate: talk TLS to the service, checked "
                                    "against it (default: plaintext)")
    p.add_argument("--tls-cert", help="PEM certificate to serve the page over HTTPS")
    p.add_argument("--tls-key", help="PEM private key for --tls-cert")
    p.add_argument("--insecure", action="store_true",
                   help="allow plain HTTP on an address beyond loopback (refused otherwise: "
                        "tokens would travel in clear text); warns at every start")
    p.add_argument("--undo-seconds", type=float, default=UNDO_SECONDS, metavar="S",
                   help="hold each label on the page for S seconds before sending it, so that "
                        f"Backspace can take it back (default {UNDO_SECONDS:g}; 0: send at "
                        "once, no undo)")
    args = p.parse_args(argv)
    try:
        targets = parse_targets(args.target, args.targets)
        several = len(targets) > 1 or args.targets is not None or "=" in args.target[0]
        server = make_server(targets[0][1], args.listen, args.tls_ca, args.tls_cert,
                             args.tls_key, undo_seconds=args.undo_seconds,
                             insecure=args.insecure)
        if several:
            server.add_runs(targets, args.tls_ca)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for warning in dict.fromkeys(w for _, target in targets
                                 for w in plaintext_warnings(target, args.listen,
                                                             args.tls_ca, args.tls_cert)):
        print(warning, file=sys.stderr, flush=True)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    print(f"web labeler on {server.url} for the LabelingService at "
          f"{', '.join(f'{n}={t}' if several else t for n, t in targets)}; sign in with your "
          f"labeler token (the team view, for admin tokens: {server.url}"
          f"{'run/NAME/' if several else ''}admin)", flush=True)
    while not stop.wait(1.0):
        pass
    server.shutdown()
    server.server_close()
    thread.join(timeout=5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
