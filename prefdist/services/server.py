"""One gRPC server for a run's public services, on an asyncio loop of its own thread.

Every server gets standard health checking (``grpc.health.v1``), server reflection (v1 and
v1alpha; on by default, ``reflection=False`` to turn it off), a message-size limit (larger
requests end with RESOURCE_EXHAUSTED before reaching a handler), call budgets (a cap on
concurrent calls, with a small part of it for unauthenticated calls and a share of the rest
for each token: :mod:`prefdist.services.budgets`; RESOURCE_EXHAUSTED beyond) and TLS when a
certificate and key are given. The default listen address is 127.0.0.1; an address beyond
loopback without TLS is refused (bearer tokens would cross the network in clear text) unless
``insecure=True`` says so. :meth:`ServiceHost.stop` is graceful: health flips to
NOT_SERVING, watch streams end with UNAVAILABLE, new calls are still taken for
``drain_seconds`` (so that health checkers polling Check see NOT_SERVING), and then calls in
flight get ``grace_seconds`` to finish.

The host runs in whatever process owns the state it serves (the reward-model role), so
lease and submit never cross a process boundary.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import socket
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import grpc
from grpc_health.v1 import health_pb2
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection, reflection_pb2

from prefdist.services.auth import TokenTable
from prefdist.services.budgets import CallBudgets, token_share
from prefdist.services.handlers import add_servicer

DEFAULT_HOST = "127.0.0.1"
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
MIN_MESSAGE_BYTES = 256 * 1024
# grpcurl and buf curl ask for reflection v1 first; grpcio-reflection implements v1alpha only.
REFLECTION_V1 = "grpc.reflection.v1.ServerReflection"


class PortInUse(ValueError):
    """The address the services are to listen on is taken."""


class InsecureListen(ValueError):
    """A listen address beyond loopback without TLS, and no explicit ``insecure``."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` (the host part of HOST:PORT, IPv6 in brackets or not) reaches only
    this machine: ``localhost``, 127.0.0.0/8 or ::1. Any other name counts as beyond
    loopback, whatever it resolves to today."""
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


@dataclass(frozen=True)
class ServerConfig:
    listen: str = f"{DEFAULT_HOST}:0"  # port 0: any free port (see ServiceHost.port)
    tls_cert: str | None = None  # PEM files; both or neither
    tls_key: str | None = None
    # Serve in plaintext beyond loopback all the same (check_transport); warn when it does.
    insecure: bool = False
    reflection: bool = True
    max_message_bytes: int = MAX_MESSAGE_BYTES
    # Calls in flight at once, in all. Of them, unauthenticated calls (health, reflection,
    # calls without an accepted token) may hold `unauthenticated_rpcs` (None: an eighth, at
    # most 64), and each token its share of the rest: `per_token_rpcs`, or with 0 the rest
    # divided among the tokens (see prefdist.services.budgets).
    max_concurrent_rpcs: int = 1024
    unauthenticated_rpcs: int | None = None
    per_token_rpcs: int = 0
    grace_seconds: float = 5.0
    # How long stop() keeps taking calls after health turns NOT_SERVING, before the grace
    # begins: health checkers polling Check (load balancers, probes) see NOT_SERVING and
    # move traffic away. From the grace on, the server takes no new call at all.
    drain_seconds: float = 0.0

    def __post_init__(self) -> None:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("TLS needs both a certificate and a key (--tls-cert, --tls-key)")
        host, sep, port = self.listen.rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise ValueError(f"listen address must be HOST:PORT, got {self.listen!r}")
        if self.max_message_bytes < MIN_MESSAGE_BYTES:
            # Replies are capped too: below a clip chunk plus its metadata GetClip would fail.
            raise ValueError(f"max_message_bytes must be at least {MIN_MESSAGE_BYTES} (one "
                             f"clip chunk and its metadata), got {self.max_message_bytes}")
        if self.max_concurrent_rpcs < 2:
            raise ValueError("max_concurrent_rpcs must be at least 2 (room for one "
                             f"unauthenticated call and one with a token), got "
                             f"{self.max_concurrent_rpcs}")
        if not 0 < self.unauthenticated_budget < self.max_concurrent_rpcs:
            raise ValueError(f"unauthenticated_rpcs must be at least 1 and below "
                             f"max_concurrent_rpcs ({self.max_concurrent_rpcs}), got "
                             f"{self.unauthenticated_rpcs}")
        if self.per_token_rpcs < 0:
            raise ValueError(f"per_token_rpcs must be zero (a fair share) or positive, got "
                             f"{self.per_token_rpcs}")
        if not (self.grace_seconds >= 0 and self.drain_seconds >= 0):
            raise ValueError("grace_seconds and drain_seconds must be zero or positive")

    @property
    def plaintext_beyond_loopback(self) -> bool:
        """Whether calls (and their bearer tokens) would cross a network unencrypted."""
        return self.tls_cert is None and not is_loopback(self.listen.rpartition(":")[0])

    def check_transport(self) -> None:
        """Refuse (InsecureListen) plaintext beyond loopback unless ``insecure`` is set."""
        if self.plaintext_beyond_loopback and not self.insecure:
            raise InsecureListen(
                f"refusing to listen on {self.listen} without TLS: bearer tokens and labels "
                "would cross the network in clear text. Give --tls-cert PEM --tls-key PEM, "
                "listen on 127.0.0.1 (an SSH tunnel reaches it), or pass --insecure to serve "
                "plaintext anyway")

    def insecure_warning(self) -> str | None:
        """The warning to print at every start that serves plaintext beyond loopback."""
        if not self.plaintext_beyond_loopback:
            return None
        return (f"warning: serving on {self.listen} without TLS (--insecure): bearer tokens "
                "and labels cross the network in clear text; anyone on the path can read "
                "them and act as their owners")

    @property
    def unauthenticated_budget(self) -> int:
        """Unauthenticated calls in flight at once (``unauthenticated_rpcs`` resolved)."""
        if self.unauthenticated_rpcs is not None:
            return self.unauthenticated_rpcs
        return max(1, min(64, self.max_concurrent_rpcs // 8))

    def token_share(self, tokens: int) -> int:
        """Calls one token may hold at once on a server with ``tokens`` tokens."""
        return token_share(self.max_concurrent_rpcs, self.unauthenticated_budget,
                           self.per_token_rpcs, tokens)

    def check_port_free(self) -> None:
        """Refuse, before a run starts anything, a ``listen`` address that this machine cannot
        bind because something holds it (another run, say); port 0 (any free port) always
        passes. Bound as gRPC binds: with SO_REUSEADDR, so a port in TIME_WAIT is free."""
        host, _, port = self.listen.rpartition(":")
        if int(port) == 0:
            return
        host = host.strip("[]")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((host, int(port)))
            except OSError as e:
                raise PortInUse(
                    f"cannot serve on {self.listen}: {e.strerror or e}; another run or "
                    "program holds the port. Stop it, or pick a free port with --listen "
                    "HOST:PORT (port 0: any free one, named in the run's services.json)"
                ) from None


class Service(Protocol):
    """A servicer with its registration: ``add(server)`` and its full proto name."""

    name: str

    def add_to(self, server: grpc.aio.Server) -> None: ...

    async def close(self) -> None:
        """End long-lived streams (the server is shutting down)."""


def _credentials(config: ServerConfig) -> grpc.ServerCredentials | None:
    if config.tls_cert is None:
        return None
    try:
        cert = Path(config.tls_cert).read_bytes()
        key = Path(config.tls_key or "").read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read the TLS certificate or key: {e}") from None
    # grpc only says "Failed to bind to address" for a bad PEM file: name the file instead.
    if b"-----BEGIN CERTIFICATE-----" not in cert:
        raise ValueError(f"TLS certificate {config.tls_cert} is not a PEM certificate")
    if b"PRIVATE KEY-----" not in key:
        raise ValueError(f"TLS key {config.tls_key} is not a PEM private key")
    return grpc.ssl_server_credentials([(key, cert)])


def _serve_reflection(server: grpc.aio.Server, names: list[str]) -> None:
    """Server reflection as ``grpc.reflection.v1`` and ``v1alpha``. v1 is v1alpha under a new
    package name, message for message and field for field, so grpcio-reflection's v1alpha
    servicer answers both (one servicer, registered under both service names)."""
    servicer = reflection.aio.ReflectionServicer(
        [*names, reflection.SERVICE_NAME, REFLECTION_V1])
    descriptor = reflection_pb2.DESCRIPTOR.services_by_name["ServerReflection"]
    for service in (reflection.SERVICE_NAME, REFLECTION_V1):
        add_servicer(server, servicer, descriptor, name=service)


def _shared_tokens(services: Sequence[Service]) -> TokenTable | None:
    """The one token table ``services`` authenticate with (None: they take no tokens)."""
    tables = {id(t): t for s in services if (t := getattr(s, "tokens", None)) is not None}
    if len(tables) > 1:
        raise ValueError("the services of one server must share one TokenTable (the call "
                         "budgets count each token across all of them)")
    return next(iter(tables.values()), None)


class ServiceHost:
    """Serve ``services`` until :meth:`stop`. Construction binds the port (so a busy port
    or a bad certificate fails here, in the caller's thread); the loop runs in a daemon
    thread. The call budgets count tokens of the services' (shared) ``tokens`` table;
    services without one get grpc's plain cap of ``max_concurrent_rpcs`` calls."""

    def __init__(self, services: Sequence[Service], config: ServerConfig | None = None) -> None:
        self.config = config or ServerConfig()
        self.config.check_transport()
        self.services = list(services)
        tokens = _shared_tokens(self.services)
        self.budgets = None if tokens is None else CallBudgets(
            tokens, self.config.max_concurrent_rpcs, self.config.unauthenticated_budget,
            self.config.per_token_rpcs)
        credentials = _credentials(self.config)
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True,
                                        name="grpc-services")
        self._thread.start()
        self._stopped = False
        try:
            self.port = self.call(self._start(credentials))
        except BaseException:
            for service in self.services:  # unsubscribe from the state they were given
                with contextlib.suppress(Exception):
                    self.call(service.close(), timeout=5)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join()
            self.loop.close()
            raise

    @property
    def address(self) -> str:
        host = self.config.listen.rpartition(":")[0]
        return f"{host}:{self.port}"

    def call(self, coro: Any, timeout: float | None = None) -> Any:
        """Run a coroutine on the server's loop from another thread and wait for it."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def call_soon(self, fn: Callable[..., Any], *args: Any) -> None:
        """Schedule ``fn(*args)`` on the server's loop (thread-safe, non-blocking)."""
        if not self.loop.is_closed():
            self.loop.call_soon_threadsafe(fn, *args)

    async def _start(self, credentials: grpc.ServerCredentials | None) -> int:
        cfg = self.config
        options = [
            ("grpc.max_receive_message_length", cfg.max_message_bytes),
            ("grpc.max_send_message_length", cfg.max_message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on the same port must fail
        ]
        if self.budgets is not None:  # they count every call: grpc's own cap would too
            self.server = grpc.aio.server(options=options, interceptors=[self.budgets])
        else:
            self.server = grpc.aio.server(options=options,
                                          maximum_concurrent_rpcs=cfg.max_concurrent_rpcs)
        self.health = HealthServicer()
        add_servicer(self.server, self.health, health_pb2.DESCRIPTOR.services_by_name["Health"])
        for service in self.services:
            service.add_to(self.server)
        names = [s.name for s in self.services]
        if cfg.reflection:
            _serve_reflection(self.server, [
                *names, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name])
        try:
            if credentials is None:
                port = self.server.add_insecure_port(cfg.listen)
            else:
                port = self.server.add_secure_port(cfg.listen, credentials)
        except RuntimeError as e:
            if credentials is not None:  # a malformed or mismatched certificate fails here too
                raise ValueError(f"cannot listen on {cfg.listen} with TLS (port in use, or "
                                 f"certificate {cfg.tls_cert} and key {cfg.tls_key} are not a "
                                 f"valid matching pair): {e}") from None
            raise ValueError(f"cannot listen on {cfg.listen}: {e}") from None
        if port == 0:
            raise ValueError(f"cannot listen on {cfg.listen} (in use, or not an address "
                             "of this machine)")
        await self.server.start()
        await self.health.set("", health_pb2.HealthCheckResponse.SERVING)
        for name in names:
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        return port

    async def _stop(self, grace: float) -> None:
        await self.health.enter_graceful_shutdown()  # NOT_SERVING for every service
        for service in self.services:
            await service.close()
        if self.config.drain_seconds > 0:  # still serving: Check answers NOT_SERVING
            await asyncio.sleep(self.config.drain_seconds)
        await self.server.stop(grace)

    def stop(self, grace: float | None = None) -> None:
        """Drain and stop; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        try:
            self.call(self._stop(self.config.grace_seconds if grace is None else grace))
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join()
            self.loop.close()

    def wait(self) -> None:
        """Block until the server terminates (for a process that only serves)."""
        self._thread.join()
