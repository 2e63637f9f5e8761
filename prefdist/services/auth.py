"""Who is calling: bearer tokens in call metadata, each mapped to a labeler id and a role.

Identity never comes from a request field. A server is given a :class:`TokenTable`, read from
a JSON file or the ``PREFDIST_TOKENS`` environment variable; a local run writes one with fresh
random tokens (:func:`generate_tokens`) and prints how to use them.

The file::

    {"tokens": [
      {"token": "0f3c...", "labeler": "alice", "role": "labeler"},
      {"token": "9a1b...", "labeler": "oracle", "role": "oracle"},
      {"token": "77de...", "labeler": "me", "role": "admin"}
    ]}

The environment variable holds the same as ``labeler:role:token`` entries separated by
commas. Tokens are at least 16 characters; generated ones are 32 random bytes in hex.
"""

from __future__ import annotations

import contextvars
import enum
import functools
import hashlib
import inspect
import json
import os
import secrets
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import grpc

TOKENS_ENV = "PREFDIST_TOKENS"
MIN_TOKEN_LENGTH = 16
_HEADER = "authorization"


class Role(enum.IntEnum):
    """Values match ``prefdist.v1.Role``."""

    LABELER = 1
    ORACLE = 2
    ADMIN = 3


@dataclass(frozen=True)
class Identity:
    labeler: str
    role: Role


class TokenTable:
    """Token -> identity, looked up by the token's SHA-256 so that the table holds no token."""

    def __init__(self, entries: Mapping[str, Identity]) -> None:
        if not entries:
            raise ValueError("the token table is empty: give at least one token")
        self._by_digest: dict[bytes, Identity] = {}
        for token, identity in entries.items():
            _check_token(token, identity.labeler)
            digest = _digest(token)
            if digest in self._by_digest:
                raise ValueError(f"token of {identity.labeler!r} is given twice")
            self._by_digest[digest] = identity

    def identify(self, token: str) -> Identity | None:
        return self._by_digest.get(_digest(token))

    def __len__(self) -> int:
        return len(self._by_digest)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> TokenTable:
        """Read the JSON token file; every problem is a ValueError naming the file and entry."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"token file {path} does not exist") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"token file {path} is not readable JSON: {e}") from None
        if not isinstance(data, dict) or not isinstance(data.get("tokens"), list):
            raise ValueError(f'token file {path} must hold {{"tokens": [...]}}')
        entries: dict[str, Identity] = {}
        for i, item in enumerate(data["tokens"]):
            where = f"token file {path}, entry {i}"
            if isinstance(item, dict) and "labeller" in item and "labeler" not in item:
                item = dict(item)  # as token files were written before the names were spelt
                item["labeler"] = item.pop("labeller")  # one way
            if not isinstance(item, dict) or set(item) != {"token", "labeler", "role"}:
                raise ValueError(f"{where}: needs exactly the keys token, labeler, role")
            if item["token"] in entries:
                raise ValueError(f"{where}: the same token is given twice")
            entries[item["token"]] = _identity(item["labeler"], item["role"], where)
        return cls(entries)

    @classmethod
    def from_env(cls, value: str | None = None) -> TokenTable:
        """Parse ``labeler:role:token,...`` (by default from ``$PREFDIST_TOKENS``)."""
        text = os.environ.get(TOKENS_ENV, "") if value is None else value
        entries: dict[str, Identity] = {}
        for i, part in enumerate(p for p in text.split(",") if p.strip()):
            fields = part.strip().split(":", 2)
            where = f"${TOKENS_ENV} entry {i}"
            if len(fields) != 3:
                raise ValueError(f"{where}: expected labeler:role:token")
            labeler, role, token = fields
            if token in entries:
                raise ValueError(f"{where}: the same token is given twice")
            entries[token] = _identity(labeler, role, where)
        if not entries:
            raise ValueError(f"${TOKENS_ENV} holds no tokens")
        return cls(entries)


# Token files and $PREFDIST_TOKENS written before the names were spelt one way.
_LEGACY_ROLES = {"labeller": "labeler"}


def _identity(labeler: Any, role: Any, where: str) -> Identity:
    if not isinstance(labeler, str) or not labeler.strip() or len(labeler) > 128:
        raise ValueError(f"{where}: labeler must be a non-empty string of at most 128 "
                         f"characters, got {labeler!r}")
    try:
        parsed = Role[_LEGACY_ROLES.get(str(role), str(role)).upper()]
    except KeyError:
        raise ValueError(f"{where}: role must be labeler, oracle or admin, got {role!r}"
                         ) from None
    return Identity(labeler, parsed)


def _check_token(token: Any, labeler: str) -> None:
    if not isinstance(token, str) or len(token) < MIN_TOKEN_LENGTH:
        raise ValueError(f"token of {labeler!r} must be a string of at least "
                         f"{MIN_TOKEN_LENGTH} characters")
    if any(c.isspace() or c == "," for c in token):
        raise ValueError(f"token of {labeler!r} must not contain spaces or commas")


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()


def generate_tokens(path: str | os.PathLike[str],
                    identities: list[Identity] | None = None) -> dict[str, str]:
    """Write a token file with a fresh token per identity (by default a ``local`` admin and
    an ``oracle``), readable by its owner only; returns labeler -> token. An existing file
    is kept and its tokens returned, so a resumed run's labelers keep theirs."""
    path = Path(path)
    if path.exists():
        table = json.loads(path.read_text())
        return {t.get("labeler", t.get("labeller")): t["token"] for t in table["tokens"]}
    identities = identities or [Identity("local", Role.ADMIN), Identity("oracle", Role.ORACLE)]
    tokens = {i.labeler: secrets.token_hex(32) for i in identities}
    data = {"tokens": [{"token": tokens[i.labeler], "labeler": i.labeler,
                        "role": i.role.name.lower()} for i in identities]}
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
    return tokens


def metadata(token: str) -> tuple[tuple[str, str]]:
    """Call metadata carrying ``token``, for clients."""
    return ((_HEADER, f"Bearer {token}"),)


# The caller of the RPC being served, set by :func:`requires` for the handler's duration.
_caller: contextvars.ContextVar[Identity] = contextvars.ContextVar("prefdist_caller")


def caller() -> Identity:
    """The authenticated caller of the RPC this code serves."""
    return _caller.get()


F = TypeVar("F", bound=Callable[..., Any])


def requires(*roles: Role) -> Callable[[F], F]:
    """Decorate an async servicer method (unary or server-streaming): the call's bearer
    token must map to one of ``roles`` (any role when none are given), else the call ends
    with UNAUTHENTICATED or PERMISSION_DENIED before the method runs. The servicer needs a
    ``tokens`` attribute (a :class:`TokenTable`)."""
    allowed = frozenset(roles) or frozenset(Role)

    def check(servicer: Any, context: grpc.aio.ServicerContext, name: str
              ) -> tuple[Identity | None, grpc.StatusCode | None, str]:
        header = dict(context.invocation_metadata() or ()).get(_HEADER)
        if header is None:
            return None, grpc.StatusCode.UNAUTHENTICATED, (
                "no bearer token: send metadata 'authorization: Bearer <token>'")
        scheme, _, token = str(header).partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            return None, grpc.StatusCode.UNAUTHENTICATED, (
                "malformed authorization metadata: expected 'Bearer <token>'")
        identity = servicer.tokens.identify(token.strip())
        if identity is None:
            return None, grpc.StatusCode.UNAUTHENTICATED, "unknown token"
        if identity.role not in allowed:
            need = " or ".join(sorted(r.name.lower() for r in allowed))
            return None, grpc.StatusCode.PERMISSION_DENIED, (
                f"{name} needs the {need} role; {identity.labeler!r} has the "
                f"{identity.role.name.lower()} role")
        return identity, None, ""

    def decorate(method: F) -> F:
        name = method.__name__
        if inspect.isasyncgenfunction(method):
            @functools.wraps(method)
            async def stream(self: Any, request: Any, context: grpc.aio.ServicerContext
                             ) -> Any:
                identity, code, message = check(self, context, name)
                if identity is None:
                    assert code is not None
                    await context.abort(code, message)
                # Each RPC is served in a task of its own, with its own copy of the context:
                # the value is the caller's for this call only.
                _caller.set(identity)  # type: ignore[arg-type]
                async for item in method(self, request, context):
                    yield item
            return stream  # type: ignore[return-value]

        @functools.wraps(method)
        async def unary(self: Any, request: Any, context: grpc.aio.ServicerContext) -> Any:
            identity, code, message = check(self, context, name)
            if identity is None:
                assert code is not None
                await context.abort(code, message)
            _caller.set(identity)  # type: ignore[arg-type]
            return await method(self, request, context)
        return unary  # type: ignore[return-value]

    return decorate
