"""Checks of request fields that several servicers share, and how client strings are quoted.

A client's string goes into an error message as :func:`brief` quotes it: at most
:data:`ECHO_CHARS` characters and an ellipsis. The message travels back in the call's
trailing metadata, which clients cap (grpcio at 16 KiB): a long id echoed in full would turn
NOT_FOUND into the client's own RESOURCE_EXHAUSTED, and a page of someone's bytes is no help
to anyone reading the error.

Integer fields are checked against the range the server can act on (INVALID_ARGUMENT naming
the field otherwise): protobuf hands Python any uint64 or int64, and the store, SQLite and
numpy hold at most int64.
"""

from __future__ import annotations

from google.protobuf import duration_pb2

ECHO_CHARS = 64
INT64_MAX = 2**63 - 1
# google.protobuf.Duration's documented range: +-10,000 years.
_DURATION_MAX_SECONDS = 315_576_000_000
_NANOS_PER_SECOND = 1_000_000_000


def brief(value: str, limit: int = ECHO_CHARS) -> str:
    """``value`` quoted for an error message: its repr if it is at most ``limit``
    characters, else the repr of its first ``limit`` characters followed by an ellipsis and
    its length, e.g. ``'aaaa…' (20000 characters)``."""
    if len(value) <= limit:
        return repr(value)
    return f"{value[:limit]!r}… ({len(value)} characters)"


def scrub(message: str, *values: str) -> str:
    """``message`` with each long ``value`` it quotes (as ``repr``) cut down to
    :func:`brief`'s form: for messages written by code that quotes client strings in full."""
    for value in values:
        if len(value) > ECHO_CHARS:
            message = message.replace(repr(value), brief(value)).replace(value, brief(value))
    return message


def duration_seconds(name: str, d: duration_pb2.Duration) -> float:
    """A Duration field in seconds; ValueError naming ``name`` for one outside what
    google.protobuf.Duration allows (seconds beyond +-315,576,000,000, nanos beyond
    +-999,999,999, or nanos of the other sign than seconds)."""
    seconds, nanos = d.seconds, d.nanos
    if not -_DURATION_MAX_SECONDS <= seconds <= _DURATION_MAX_SECONDS:
        raise ValueError(f"{name} is not a valid Duration: seconds must be within "
                         f"+-{_DURATION_MAX_SECONDS}, got {seconds}")
    if not -_NANOS_PER_SECOND < nanos < _NANOS_PER_SECOND:
        raise ValueError(f"{name} is not a valid Duration: nanos must be within "
                         f"+-999999999, got {nanos}")
    if (seconds > 0 > nanos) or (seconds < 0 < nanos):
        raise ValueError(f"{name} is not a valid Duration: seconds ({seconds}) and nanos "
                         f"({nanos}) must have the same sign")
    return seconds + nanos / _NANOS_PER_SECOND
