"""Register a servicer with a grpc.aio server, decoding requests ourselves.

grpcio's generated ``add_XServicer_to_server`` hands each request to the message class's
``FromString``; when that fails (corrupt protobuf bytes, invalid UTF-8 in a string field)
grpc.aio ends the call with UNKNOWN and the text "Unexpected <class 'DecodeError'>: ...",
before any code of ours runs. :func:`add_servicer` registers the same methods from the
service's descriptor with a deserializer that never raises: bytes that are no valid request
become a :class:`Malformed` value, and the handler wrapped around the servicer's method
ends such a call with INVALID_ARGUMENT naming the message type. The wrapper also keeps an
unexpected exception's text from the client: the server logs it, the client gets INTERNAL.

Only ``async`` methods (coroutines and async generators) are wrapped; a plain method (a
generated base class's UNIMPLEMENTED stub) is registered as grpcio would.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf import message_factory
from google.protobuf.descriptor import MethodDescriptor, ServiceDescriptor

from prefdist.services.checks import ECHO_CHARS

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Malformed:
    """A request whose bytes do not decode as its message type."""

    message: str  # what to tell the client


def _deserializer(cls: Any) -> Callable[[bytes], Any]:
    name = cls.DESCRIPTOR.full_name

    def decode(raw: bytes) -> Any:
        try:
            return cls.FromString(raw)
        except Exception as e:  # DecodeError; RecursionError for absurd nesting
            reason = str(e).rpartition(": ")[2][:ECHO_CHARS] or type(e).__name__
            return Malformed(f"the request is not a valid {name} message ({reason}): "
                             "send it encoded as its .proto file defines it")
    return decode


def _is_grpc_signal(error: BaseException) -> bool:
    """An exception grpc.aio raises through a handler to end the call (an abort, a stopped
    server), which must reach it unchanged."""
    return type(error).__module__.startswith("grpc")


async def _internal(context: grpc.aio.ServicerContext, method: str, error: Exception) -> None:
    log.error("%s failed", method, exc_info=error)
    await context.abort(grpc.StatusCode.INTERNAL,
                        f"{method} failed inside the server ({type(error).__name__}); the "
                        "server logged it and keeps serving; please report it")


async def _checked(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext
                   ) -> AsyncIterator[Any]:
    async for request in requests:
        if isinstance(request, Malformed):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
        yield request


def _wrap(behavior: Callable[..., Any], method: MethodDescriptor) -> Callable[..., Any]:
    name = method.name
    streaming_in = method.client_streaming

    async def first(request: Any, context: grpc.aio.ServicerContext) -> Any:
        if streaming_in:
            return _checked(request, context)
        if isinstance(request, Malformed):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
        return request

    if inspect.isasyncgenfunction(behavior):
        async def stream(request: Any, context: grpc.aio.ServicerContext) -> Any:
            request = await first(request, context)
            try:
                async for item in behavior(request, context):
                    yield item
            except Exception as e:
                if _is_grpc_signal(e):
                    raise
                await _internal(context, name, e)
        return stream

    async def call(request: Any, context: grpc.aio.ServicerContext) -> Any:
        request = await first(request, context)
        try:
            return await behavior(request, context)
        except Exception as e:
            if _is_grpc_signal(e):
                raise
            await _internal(context, name, e)
    return call


_HANDLER = {(False, False): grpc.unary_unary_rpc_method_handler,
            (False, True): grpc.unary_stream_rpc_method_handler,
            (True, False): grpc.stream_unary_rpc_method_handler,
            (True, True): grpc.stream_stream_rpc_method_handler}


def method_handlers(servicer: Any, service: ServiceDescriptor) -> dict[str, grpc.RpcMethodHandler]:
    """The method handlers of ``servicer`` for ``service``, as the generated code builds
    them but with the decoding and wrapping described in the module docstring."""
    handlers = {}
    for method in service.methods:
        behavior = getattr(servicer, method.name)
        request_class = message_factory.GetMessageClass(method.input_type)
        response_class = message_factory.GetMessageClass(method.output_type)
        make = _HANDLER[(method.client_streaming, method.server_streaming)]
        if inspect.iscoroutinefunction(behavior) or inspect.isasyncgenfunction(behavior):
            handlers[method.name] = make(_wrap(behavior, method),
                                         request_deserializer=_deserializer(request_class),
                                         response_serializer=response_class.SerializeToString)
        else:
            handlers[method.name] = make(behavior,
                                         request_deserializer=request_class.FromString,
                                         response_serializer=response_class.SerializeToString)
    return handlers


def add_servicer(server: grpc.aio.Server, servicer: Any, service: ServiceDescriptor,
                 name: str | None = None) -> None:
    """Register ``servicer``'s methods for ``service`` (under ``name``, by default the
    service's full name) with ``server``, as generated ``add_XServicer_to_server`` does."""
    name = name or service.full_name
    handlers = method_handlers(servicer, service)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(name, handlers),))
    server.add_registered_method_handlers(name, handlers)
