"""Call budgets: how many calls each kind of caller may have in flight on one server.

A server takes at most ``max_concurrent_rpcs`` calls at once (:class:`ServerConfig`). Of those:

* **unauthenticated calls** have a small budget of their own (``unauthenticated_budget``, 64
  by default): health checking and reflection, which need no token, and calls without a token
  the server accepts (refused with UNAUTHENTICATED as soon as their request arrives; until
  then they hold a slot here). Long-lived streams (Health.Watch, reflection) may hold at most
  three quarters of it, so that health checks (Health.Check) still get through a flood of
  watchers;
* the rest is for **tokens**: each token may hold at most its share (:func:`token_share`: by
  default the rest divided by the number of tokens, at least 16), and all tokens together at
  most the rest.

So no number of unauthenticated calls takes a slot from a token, and one token cannot take
another's share. A call over its budget ends at once, before its handler runs, with
RESOURCE_EXHAUSTED and a retry hint in its trailing metadata: ``retry-after`` (whole seconds,
as in HTTP) and ``grpc-status-details-bin``, a ``google.rpc.Status`` carrying a
``google.rpc.RetryInfo``, which gRPC's status libraries read (``status.FromError`` in Go,
``grpc_status.rpc_status`` in Python).

The accounting is one server interceptor on the server's event loop (a few dict operations
per call, no lock: every call starts on that thread), counting a call from the moment it
arrives, before its request message is read, until its task ends. It replaces grpc's own
``maximum_concurrent_rpcs``, which counts every call alike.
"""

from __future__ import annotations

import asyncio
import functools
from collections.abc import Awaitable, Callable
from typing import Any

import grpc
from google.protobuf import any_pb2, duration_pb2

from prefdist.services.auth import TokenTable, bearer_token

# Each token's share never falls below this when there are many tokens (a web labeler holds
# about five calls at once: WatchQueries, a long-polling LeaseQuery, two GetClips, a submit);
# the tokens together are still held to the authenticated part of the budget.
MIN_TOKEN_SHARE = 16
RETRY_AFTER_S = 1
# Methods that need no token. Health.Check is the one unary among them.
_PUBLIC_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")
_HEALTH_CHECK = "/grpc.health.v1.Health/Check"
_RETRY_INFO_TYPE = "type.googleapis.com/google.rpc.RetryInfo"


def token_share(max_concurrent_rpcs: int, unauthenticated: int, per_token: int,
                tokens: int) -> int:
    """Calls one token may hold at once: ``per_token`` when set (non-zero), else the
    authenticated part of the budget divided among ``tokens`` (at least MIN_TOKEN_SHARE,
    at most the whole authenticated part)."""
    rest = max_concurrent_rpcs - unauthenticated
    if per_token:
        return min(per_token, rest)
    return min(rest, max(MIN_TOKEN_SHARE, rest // max(1, tokens)))


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field (tag, length, bytes)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)


def status_details(code: grpc.StatusCode, message: str, retry_after_s: float) -> bytes:
    """A serialized ``google.rpc.Status`` with one ``google.rpc.RetryInfo`` detail. Written
    field by field (code 1, message 2, details 3; RetryInfo.retry_delay 1) so that the server
    needs no googleapis protos for two tiny messages whose wire format never changes."""
    delay = duration_pb2.Duration()
    delay.FromNanoseconds(int(retry_after_s * 1e9))
    detail = any_pb2.Any(type_url=_RETRY_INFO_TYPE,
                         value=_field(1, delay.SerializeToString()))
    number = code.value[0]
    return (_varint(1 << 3) + _varint(number) + _field(2, message.encode())
            + _field(3, detail.SerializeToString()))


def retry_trailers(message: str) -> tuple[tuple[str, str | bytes], ...]:
    """Trailing metadata of a RESOURCE_EXHAUSTED refusal: when to try again."""
    return (("retry-after", str(RETRY_AFTER_S)),
            ("grpc-status-details-bin",
             status_details(grpc.StatusCode.RESOURCE_EXHAUSTED, message, RETRY_AFTER_S)))


def _refusal(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    """A handler of ``handler``'s kind that ends the call with RESOURCE_EXHAUSTED (the
    request is not even parsed)."""
    message = f"{message}; retry after {RETRY_AFTER_S} s"
    trailers = retry_trailers(message)

    async def refuse(request: Any, context: grpc.aio.ServicerContext) -> None:
        await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, message,
                            trailing_metadata=trailers)

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse)
    return grpc.unary_unary_rpc_method_handler(refuse)


class CallBudgets(grpc.aio.ServerInterceptor):
    """The budgets of the module docstring, over ``tokens`` (the live table the services
    authenticate with: a token added or revoked at run time changes every share)."""

    def __init__(self, tokens: TokenTable, max_concurrent_rpcs: int, unauthenticated: int,
                 per_token: int = 0) -> None:
        if not 0 < unauthenticated < max_concurrent_rpcs:
            raise ValueError(f"the unauthenticated budget ({unauthenticated}) must be "
                             f"positive and below max_concurrent_rpcs ({max_concurrent_rpcs})")
        self.tokens = tokens
        self.max_concurrent_rpcs = max_concurrent_rpcs
        self.unauthenticated = unauthenticated
        self.unauthenticated_streams = max(1, unauthenticated * 3 // 4)
        self.authenticated = max_concurrent_rpcs - unauthenticated
        self.per_token = per_token
        # In flight now.
        self.unauthenticated_calls = 0
        self.unauthenticated_stream_calls = 0  # of those, Watch and reflection streams
        self.token_calls = 0
        self.by_token: dict[bytes, int] = {}
        self._share_version = -1
        self._share = 0

    def share(self) -> int:
        """Calls each token may hold now (recomputed when the table changes)."""
        if self._share_version != self.tokens.version:
            self._share = token_share(self.max_concurrent_rpcs, self.unauthenticated,
                                      self.per_token, len(self.tokens))
            self._share_version = self.tokens.version
        return self._share

    async def intercept_service(
            self, continuation: Callable[[grpc.HandlerCallDetails],
                                         Awaitable[grpc.RpcMethodHandler]],
            details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        task = asyncio.current_task()
        if handler is None or task is None:  # UNIMPLEMENTED: nothing to count
            return handler
        method: str = details.method  # type: ignore[attr-defined]
        if method.startswith(_PUBLIC_PREFIXES):
            return self._unauthenticated(handler, task, stream=method != _HEALTH_CHECK)
        token = bearer_token(details.invocation_metadata)  # type: ignore[attr-defined]
        digest = self.tokens.live_digest(token) if token is not None else None
        if digest is None:  # refused by the handler, with the reason, once its request is in
            return self._unauthenticated(handler, task, stream=False)
        held = self.by_token.get(digest, 0)
        if held >= self.share():
            return _refusal(handler, f"this token already has {held} calls in flight, its "
                            f"share of the server's {self.authenticated} for tokens")
        if self.token_calls >= self.authenticated:
            return _refusal(handler, f"the server has {self.token_calls} calls in flight for "
                            "tokens, its limit")
        self.by_token[digest] = held + 1
        self.token_calls += 1
        task.add_done_callback(functools.partial(self._token_call_ended, digest))
        return handler

    def _unauthenticated(self, handler: grpc.RpcMethodHandler, task: asyncio.Task[Any],
                         stream: bool) -> grpc.RpcMethodHandler:
        if self.unauthenticated_calls >= self.unauthenticated:
            return _refusal(handler, f"the server has {self.unauthenticated_calls} "
                            "unauthenticated calls in flight (health checking, reflection, "
                            "calls without an accepted token), its limit")
        if stream and self.unauthenticated_stream_calls >= self.unauthenticated_streams:
            return _refusal(handler, f"the server has {self.unauthenticated_stream_calls} "
                            "unauthenticated streams open (Health.Watch, reflection), its "
                            "limit; Health.Check still answers")
        self.unauthenticated_calls += 1
        if stream:
            self.unauthenticated_stream_calls += 1
            task.add_done_callback(self._stream_ended)
        else:
            task.add_done_callback(self._call_ended)
        return handler

    def _call_ended(self, task: asyncio.Task[Any]) -> None:
        self.unauthenticated_calls -= 1

    def _stream_ended(self, task: asyncio.Task[Any]) -> None:
        self.unauthenticated_calls -= 1
        self.unauthenticated_stream_calls -= 1

    def _token_call_ended(self, digest: bytes, task: asyncio.Task[Any]) -> None:
        self.token_calls -= 1
        left = self.by_token[digest] - 1
        if left:
            self.by_token[digest] = left
        else:
            del self.by_token[digest]  # a revoked token leaves nothing behind
