"""Who is calling: bearer tokens in call metadata, each mapped to a labeler id and a role.

Identity never comes from a request field. A server is given a :class:`TokenTable`, read from
a JSON file or the ``PREFDIST_TOKENS`` environment variable; a local run writes one with fresh
random tokens (:func:`generate_tokens`) and prints how to use them.

The file (``--tokens FILE``; ``proto/README.md`` documents it for users)::

    {"tokens": [
      {"token": "0f3c...", "labeler": "alice", "role": "labeler",
       "expires": "2027-01-31T18:00:00Z"},
      {"token": "9a1b...", "labeler": "oracle", "role": "oracle"},
      {"token": "77de...", "labeler": "me", "role": "admin"}
    ]}

``expires`` is optional: an RFC 3339 time with its zone (``Z`` or an offset), after which the
token is refused with UNAUTHENTICATED and a message saying so. The environment variable holds
``labeler:role:token`` entries separated by commas (no expiry). Tokens are at least 16
characters; generated ones are 32 random bytes in hex.

A table is live: :meth:`TokenTable.update` replaces its tokens while servers use it (a server
rereads its token file on SIGHUP, see :class:`TokenFileReloader`). A call that starts later
sees the new tokens; a server stream already open (WatchQueries, GetClip, WatchWeights...)
whose token is removed, expires or loses the role the RPC needs ends with UNAUTHENTICATED or
PERMISSION_DENIED; a unary call already running finishes.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import enum
import functools
import hashlib
import inspect
import json
import os
import secrets
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import grpc

TOKENS_ENV = "PREFDIST_TOKENS"
MIN_TOKEN_LENGTH = 16
_HEADER = "authorization"
_FILE_KEYS = frozenset({"token", "labeler", "role"})
_OPTIONAL_FILE_KEYS = frozenset({"expires"})


class Role(enum.IntEnum):
    """Values match ``prefdist.v1.Role``."""

    LABELER = 1
    ORACLE = 2
    ADMIN = 3
    AGENT = 4  # RL code outside the run: streams experience, reads the reward model


# Who may lease queries, fetch clips and label: everyone but agents.
LABELING_ROLES = (Role.LABELER, Role.ORACLE, Role.ADMIN)


@dataclass(frozen=True)
class Identity:
    labeler: str
    role: Role


@dataclass(frozen=True)
class TokenEntry:
    """What a token stands for, and until when (POSIX seconds; None: no expiry)."""

    identity: Identity
    expires: float | None = None


class Authenticated(NamedTuple):
    """A token the table accepts now: its digest (the table's key) and entry."""

    digest: bytes
    identity: Identity
    expires: float | None


@dataclass(frozen=True)
class TokenChanges:
    """What :meth:`TokenTable.update` changed."""

    tokens: int  # in the table now
    added: int
    revoked: int
    changed: int  # the same token with another labeler, role or expiry

    def __str__(self) -> str:
        return (f"{self.tokens} tokens ({self.added} added, {self.revoked} revoked, "
                f"{self.changed} changed)")


def format_time(posix: float) -> str:
    """``posix`` as RFC 3339 in UTC, to the second."""
    return datetime.fromtimestamp(posix, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


class TokenTable:
    """Token -> identity, looked up by the token's SHA-256 so that the table holds no token.

    Thread-safe: servers read it on their event loops while :meth:`update` may come from any
    thread. It pickles (for a role in another process) without its open streams."""

    def __init__(self, entries: Mapping[str, Identity | TokenEntry]) -> None:
        self._by_digest = _digests(entries)
        self._revoked: frozenset[bytes] = frozenset()  # removed by an update, for messages
        self._init_runtime()

    def _init_runtime(self) -> None:
        self._lock = threading.Lock()
        self._streams: set[OpenStream] = set()
        # Bumped by every update: the call budgets recompute each token's share from it.
        self.version = 0

    def __getstate__(self) -> dict[str, Any]:
        return {"by_digest": self._by_digest, "revoked": self._revoked}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._by_digest = state["by_digest"]
        self._revoked = state["revoked"]
        self._init_runtime()

    def identify(self, token: str) -> Identity | None:
        """The identity of a token accepted now (None: unknown, revoked or expired)."""
        found = self.authenticate(token)
        return None if isinstance(found, str) else found.identity

    def authenticate(self, token: str) -> Authenticated | str:
        """The token's digest and identity if the table accepts it now, else why not (a
        message for the caller)."""
        digest = _digest(token)
        entry = self._by_digest.get(digest)
        if entry is None:
            if digest in self._revoked:
                return "token was revoked: it is no longer in the server's token file"
            return "unknown token"
        if entry.expires is not None and time.time() >= entry.expires:
            return (f"token of {entry.identity.labeler!r} expired at "
                    f"{format_time(entry.expires)}; ask the run's admin for a new one")
        return Authenticated(digest, entry.identity, entry.expires)

    def live_digest(self, token: str) -> bytes | None:
        """The digest of a token accepted now, else None (for the call budgets)."""
        digest = _digest(token)
        entry = self._by_digest.get(digest)
        if entry is None or (entry.expires is not None and time.time() >= entry.expires):
            return None
        return digest

    def __len__(self) -> int:
        return len(self._by_digest)

    def update(self, other: TokenTable) -> TokenChanges:
        """Take ``other``'s tokens from now on (in place: every server sharing this table sees
        them). Open streams whose token is gone, expired or no longer has a role their RPC
        needs are ended (see the module docstring)."""
        with self._lock:
            old, new = self._by_digest, dict(other._by_digest)
            removed = old.keys() - new.keys()
            changes = TokenChanges(
                tokens=len(new), added=len(new.keys() - old.keys()), revoked=len(removed),
                changed=sum(1 for d in new.keys() & old.keys() if new[d] != old[d]))
            self._revoked = frozenset((self._revoked | removed) - new.keys())
            self._by_digest = new
            self.version += 1
            streams = list(self._streams)
        for stream in streams:
            stream.recheck_soon()
        return changes

    # -- open streams (the loop's thread) ------------------------------------------------------
    def open_stream(self, caller: Authenticated, allowed: frozenset[Role],
                    name: str = "this RPC") -> OpenStream:
        """Register the server stream being served (the current task) for ``caller``; the
        RPC ``name`` needs one of the roles ``allowed``."""
        stream = OpenStream(self, caller, allowed, name)
        with self._lock:
            self._streams.add(stream)
        stream.recheck()  # the table may have changed since the call was authenticated
        return stream

    def _close_stream(self, stream: OpenStream) -> None:
        with self._lock:
            self._streams.discard(stream)

    def _stream_refusal(self, stream: OpenStream) -> tuple[grpc.StatusCode, str, float | None]:
        """Why ``stream`` must end now (a code and message), or (OK, "", its token's expiry)."""
        entry = self._by_digest.get(stream.caller.digest)
        unauthenticated = grpc.StatusCode.UNAUTHENTICATED
        if entry is None:
            return unauthenticated, ("token was revoked: it is no longer in the server's "
                                     "token file"), None
        if entry.expires is not None and time.time() >= entry.expires:
            return unauthenticated, (f"token of {entry.identity.labeler!r} expired at "
                                     f"{format_time(entry.expires)}; ask the run's admin "
                                     "for a new one"), None
        was = stream.caller.identity
        if entry.identity.labeler != was.labeler:
            return unauthenticated, (f"token now names labeler {entry.identity.labeler!r}, "
                                     f"not {was.labeler!r}: call again"), None
        if entry.identity.role not in stream.allowed:
            return grpc.StatusCode.PERMISSION_DENIED, (
                f"the token's role is now {entry.identity.role.name.lower()}, and "
                f"{stream.name} needs the {_role_names(stream.allowed)} role"), None
        return grpc.StatusCode.OK, "", entry.expires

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
        entries: dict[str, TokenEntry] = {}
        for i, item in enumerate(data["tokens"]):
            where = f"token file {path}, entry {i}"
            if isinstance(item, dict) and "labeller" in item and "labeler" not in item:
                item = dict(item)  # as token files were written before the names were spelt
                item["labeler"] = item.pop("labeller")  # one way
            if not isinstance(item, dict) or not _FILE_KEYS.issubset(item) or \
                    set(item) - _FILE_KEYS - _OPTIONAL_FILE_KEYS:
                raise ValueError(f"{where}: needs exactly the keys token, labeler, role "
                                 "(and optionally expires)")
            if item["token"] in entries:
                raise ValueError(f"{where}: the same token is given twice")
            identity = _identity(item["labeler"], item["role"], where)
            expires = _expiry(item["expires"], where) if "expires" in item else None
            entries[item["token"]] = TokenEntry(identity, expires)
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


class OpenStream:
    """A server stream being served for a token: ended (its task cancelled while it waits in
    the RPC's own code, or at its next message) once its token is no longer good for it."""

    def __init__(self, table: TokenTable, caller: Authenticated, allowed: frozenset[Role],
                 name: str = "this RPC") -> None:
        self.table = table
        self.caller = caller
        self.allowed = allowed
        self.name = name
        self.loop = asyncio.get_running_loop()
        self.task = asyncio.current_task()
        self.ended: tuple[grpc.StatusCode, str] | None = None
        self.inside = False  # the task is running (or waiting in) the RPC's own code
        self._timer: asyncio.TimerHandle | None = None

    def recheck_soon(self) -> None:  # any thread
        with contextlib.suppress(RuntimeError):  # the loop closed: the stream is gone
            self.loop.call_soon_threadsafe(self.recheck)

    def recheck(self) -> None:  # the loop's thread
        if self.ended is not None:
            return
        code, message, expires = self.table._stream_refusal(self)
        if code != grpc.StatusCode.OK:
            self.end(code, message)
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if expires is not None:  # look again when it runs out (the clock may have moved)
            self._timer = self.loop.call_later(max(0.0, expires - time.time()) + 0.01,
                                               self.recheck)

    def end(self, code: grpc.StatusCode, message: str) -> None:  # the loop's thread
        self.ended = (code, message)
        if self.inside and self.task is not None:
            self.task.cancel()

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self.table._close_stream(self)


# Token files and $PREFDIST_TOKENS written before the names were spelt one way.
_LEGACY_ROLES = {"labeller": "labeler"}


def _digests(entries: Mapping[str, Identity | TokenEntry]) -> dict[bytes, TokenEntry]:
    if not entries:
        raise ValueError("the token table is empty: give at least one token")
    by_digest: dict[bytes, TokenEntry] = {}
    for token, value in entries.items():
        entry = value if isinstance(value, TokenEntry) else TokenEntry(value)
        _check_token(token, entry.identity.labeler)
        digest = _digest(token)
        if digest in by_digest:
            raise ValueError(f"token of {entry.identity.labeler!r} is given twice")
        by_digest[digest] = entry
    return by_digest


def _identity(labeler: Any, role: Any, where: str) -> Identity:
    if not isinstance(labeler, str) or not labeler.strip() or len(labeler) > 128:
        raise ValueError(f"{where}: labeler must be a non-empty string of at most 128 "
                         f"characters, got {labeler!r}")
    try:
        parsed = Role[_LEGACY_ROLES.get(str(role), str(role)).upper()]
    except KeyError:
        raise ValueError(f"{where}: role must be labeler, oracle, admin or agent, got {role!r}"
                         ) from None
    return Identity(labeler, parsed)


def _expiry(value: Any, where: str) -> float:
    """An RFC 3339 time with its zone, as POSIX seconds."""
    example = "e.g. 2027-01-31T18:00:00Z or 2027-01-31T19:00:00+01:00"
    if not isinstance(value, str):
        raise ValueError(f"{where}: expires must be an RFC 3339 time string ({example}), "
                         f"got {value!r}")
    text = value.strip()
    if text[-1:] in ("Z", "z"):  # fromisoformat takes Z only from Python 3.11 on
        text = text[:-1] + "+00:00"
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(f"{where}: expires {value[:64]!r} is not an RFC 3339 time "
                         f"({example})") from None
    if when.tzinfo is None:
        raise ValueError(f"{where}: expires {value!r} names no time zone: end it with Z "
                         "(UTC) or an offset such as +01:00")
    return when.timestamp()


def _check_token(token: Any, labeler: str) -> None:
    if not isinstance(token, str) or len(token) < MIN_TOKEN_LENGTH:
        raise ValueError(f"token of {labeler!r} must be a string of at least "
                         f"{MIN_TOKEN_LENGTH} characters")
    if any(c.isspace() or c == "," for c in token):
        raise ValueError(f"token of {labeler!r} must not contain spaces or commas")


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()


def _role_names(roles: frozenset[Role]) -> str:
    return " or ".join(sorted(r.name.lower() for r in roles))


def generate_tokens(path: str | os.PathLike[str],
                    identities: list[Identity] | None = None) -> dict[str, str]:
    """Write a token file with a fresh token per identity (by default a ``local`` admin and
    an ``oracle``), readable by its owner only; returns labeler -> token. An existing file
    is kept and its tokens returned, so a resumed run's labelers keep theirs (and a token
    its admin removed stays removed)."""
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


class TokenFileReloader:
    """Rereads a token file into a live table when asked: :meth:`request` (safe from a signal
    handler) wakes a thread of its own that rereads, so a SIGHUP never runs server code in
    the middle of whatever the main thread was doing. A file that does not parse leaves the
    tokens as they were: ``log`` says why, and the servers keep serving with the old ones.

    ``apply`` installs a parsed table (``TokenTable.update`` of the table the servers use,
    or a call into the process that serves) and returns what changed."""

    def __init__(self, path: str | os.PathLike[str],
                 apply: Callable[[TokenTable], TokenChanges],
                 log: Callable[[str], None]) -> None:
        self.path = Path(path)
        self.apply = apply
        self.log = log
        self._wanted = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="token-reload")
        self._thread.start()

    def reload(self) -> bool:
        """Reread now (in the caller's thread); whether the new tokens are in force."""
        try:
            table = TokenTable.from_file(self.path)
        except ValueError as e:
            self.log(f"tokens not reread, the previous ones stay in force: {e}")
            return False
        try:
            changes = self.apply(table)
        except Exception as e:  # the serving process is gone or stopping
            self.log(f"tokens reread from {self.path} but not installed: {e!r}")
            return False
        self.log(f"tokens reread from {self.path}: {changes}")
        return True

    def request(self) -> None:
        """Ask for a reread (returns at once; signal-safe)."""
        self._wanted.set()

    def _run(self) -> None:
        while True:
            self._wanted.wait()
            self._wanted.clear()
            if self._closing:
                return
            self.reload()

    def close(self) -> None:
        self._closing = True
        self._wanted.set()
        self._thread.join(timeout=10)


@contextlib.contextmanager
def reload_on_sighup(reloader: TokenFileReloader) -> Iterator[bool]:
    """SIGHUP asks ``reloader`` for a reread meanwhile; yields whether the handler is in
    place (only the main thread can install one, and not on Windows)."""
    sighup = getattr(signal, "SIGHUP", None)
    try:
        previous = signal.signal(sighup, lambda signum, frame: reloader.request()) \
            if sighup is not None else None
    except ValueError:  # not the main thread
        previous = None
        sighup = None
    try:
        yield sighup is not None
    finally:
        if sighup is not None:
            signal.signal(sighup, previous)


def metadata(token: str) -> tuple[tuple[str, str]]:
    """Call metadata carrying ``token``, for clients."""
    return ((_HEADER, f"Bearer {token}"),)


# The caller of the RPC being served, set by :func:`requires` for the handler's duration.
_caller: contextvars.ContextVar[Identity] = contextvars.ContextVar("prefdist_caller")


def caller() -> Identity:
    """The authenticated caller of the RPC this code serves."""
    return _caller.get()


F = TypeVar("F", bound=Callable[..., Any])


def bearer_token(metadata: Any) -> str | None:
    """The token of ``authorization: Bearer <token>`` in call metadata (the last such
    header), or None."""
    header = None
    for key, value in metadata or ():
        if key == _HEADER:
            header = value
    if header is None:
        return None
    scheme, _, token = str(header).partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token else None


def requires(*roles: Role) -> Callable[[F], F]:
    """Decorate an async servicer method (unary or server-streaming): the call's bearer
    token must map to one of ``roles`` (any role when none are given), else the call ends
    with UNAUTHENTICATED or PERMISSION_DENIED before the method runs. A server stream ends
    the same way later if its token is revoked, expires or loses the role meanwhile (see
    :meth:`TokenTable.update`). The servicer needs a ``tokens`` attribute (a
    :class:`TokenTable`)."""
    allowed = frozenset(roles) or frozenset(Role)

    def check(servicer: Any, context: grpc.aio.ServicerContext, name: str
              ) -> tuple[Authenticated | None, grpc.StatusCode | None, str]:
        header = dict(context.invocation_metadata() or ()).get(_HEADER)
        if header is None:
            return None, grpc.StatusCode.UNAUTHENTICATED, (
                "no bearer token: send metadata 'authorization: Bearer <token>'")
        scheme, _, token = str(header).partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            return None, grpc.StatusCode.UNAUTHENTICATED, (
                "malformed authorization metadata: expected 'Bearer <token>'")
        found = servicer.tokens.authenticate(token.strip())
        if isinstance(found, str):
            return None, grpc.StatusCode.UNAUTHENTICATED, found
        identity = found.identity
        if identity.role not in allowed:
            return None, grpc.StatusCode.PERMISSION_DENIED, (
                f"{name} needs the {_role_names(allowed)} role; {identity.labeler!r} has the "
                f"{identity.role.name.lower()} role")
        return found, None, ""

    def decorate(method: F) -> F:
        name = method.__name__
        if inspect.isasyncgenfunction(method):
            @functools.wraps(method)
            async def stream(self: Any, request: Any, context: grpc.aio.ServicerContext
                             ) -> Any:
                found, code, message = check(self, context, name)
                if found is None:
                    assert code is not None
                    await context.abort(code, message)
                assert found is not None
                # Each RPC is served in a task of its own, with its own copy of the context:
                # the value is the caller's for this call only.
                _caller.set(found.identity)
                watch = self.tokens.open_stream(found, allowed, name)
                items = method(self, request, context)
                try:
                    while True:
                        if watch.ended is not None:
                            await context.abort(*watch.ended)
                        watch.inside = True
                        try:
                            item = await items.__anext__()
                        except StopAsyncIteration:
                            return
                        except asyncio.CancelledError:
                            if watch.ended is None:  # the client went away, or shutdown
                                raise
                            _uncancel()  # ours: the token is no longer good (see above)
                            continue
                        finally:
                            watch.inside = False
                        yield item
                finally:
                    watch.close()
                    await items.aclose()
            return stream  # type: ignore[return-value]

        @functools.wraps(method)
        async def unary(self: Any, request: Any, context: grpc.aio.ServicerContext) -> Any:
            found, code, message = check(self, context, name)
            if found is None:
                assert code is not None
                await context.abort(code, message)
            _caller.set(found.identity)  # type: ignore[union-attr]
            return await method(self, request, context)
        return unary  # type: ignore[return-value]

    return decorate


def _uncancel() -> None:
    """Forget a cancellation that was handled (Python 3.11+ counts them per task)."""
    task = asyncio.current_task()
    uncancel = getattr(task, "uncancel", None)
    if uncancel is not None:
        uncancel()
