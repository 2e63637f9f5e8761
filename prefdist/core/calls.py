"""Typed calls on roles, wherever they run: the one interface the run's wiring is written to.

A placement (:mod:`prefdist.runtime.placement`) turns a role class into a :class:`Handle`;
``handle.call(Role.method, *args)`` names the method itself, not a string, so a type checker
sees the arguments and the result, and returns a :class:`Future` of that result.
:func:`gather` waits for many futures at once (in parallel where the roles are remote). A
role that holds handles of another (the clip renderer and its render workers) needs only this
module, not the placement that made them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Concatenate, Generic, ParamSpec, TypeVar

T = TypeVar("T")
R = TypeVar("R")
P = ParamSpec("P")


class WorkerLost(RuntimeError):
    """A role's process (or its node) died during a call. Restartable roles (env and render
    workers) come back in a fresh process; the caller decides whether to go on without."""


class Future(Generic[R]):
    """The result of one role call. Wait for it with :func:`gather` (many at once) or
    :meth:`result`."""

    def done(self) -> bool:
        """Whether the result (or the error) is there now, without waiting."""
        raise NotImplementedError

    def result(self) -> R:
        return gather([self])[0]

    @classmethod
    def wait_all(cls, futures: Sequence[Future[Any]]) -> list[Any]:
        """The results of ``futures``, all of this class, in order (an error raises)."""
        raise NotImplementedError


class Done(Future[R]):
    """A call that already ran, in this process: its value or the error it raised."""

    def __init__(self, value: Any = None, error: BaseException | None = None) -> None:
        self.value = value
        self.error = error

    def done(self) -> bool:
        return True

    @classmethod
    def wait_all(cls, futures: Sequence[Future[Any]]) -> list[Any]:
        for f in futures:
            assert isinstance(f, Done)
            if f.error is not None:
                raise f.error
        return [f.value for f in futures]  # type: ignore[attr-defined]


def gather(futures: Sequence[Future[R]]) -> list[R]:
    """The results of ``futures`` in order, from any placement (mixed ones too). The first
    error raises; :class:`WorkerLost` where a role's process died."""
    kinds: dict[type[Future[Any]], list[int]] = {}
    for i, f in enumerate(futures):
        kinds.setdefault(type(f), []).append(i)
    results: list[Any] = [None] * len(futures)
    for kind, where in kinds.items():
        for i, value in zip(where, kind.wait_all([futures[i] for i in where]), strict=True):
            results[i] = value
    return results


class Handle(Generic[T]):
    """A role of class ``T``, in this process or elsewhere."""

    role: type[T]

    def call(self, method: Callable[Concatenate[T, P], R], *args: P.args,
             **kwargs: P.kwargs) -> Future[R]:
        """Call ``method`` (a function of the role's class, e.g. ``LearnerRole.update``) on
        the role; the future has its result."""
        raise NotImplementedError

    def ask(self, method: Callable[Concatenate[T, P], R], *args: P.args,
            **kwargs: P.kwargs) -> R:
        """:meth:`call` and wait for the result."""
        return self.call(method, *args, **kwargs).result()

    def _method_name(self, method: Callable[..., Any]) -> str:
        name = getattr(method, "__name__", "")
        if getattr(self.role, name, None) is not method:
            raise TypeError(f"{getattr(method, '__qualname__', method)!r} is not a method of "
                            f"{self.role.__name__}")
        return name


class LocalHandle(Handle[T]):
    """A role that is an ordinary object of this process: calls run at once, in order, and
    errors surface when the future is waited for, as they would from a remote call."""

    def __init__(self, obj: T) -> None:
        self.obj = obj
        self.role = type(obj)

    def call(self, method: Callable[Concatenate[T, P], R], *args: P.args,
             **kwargs: P.kwargs) -> Future[R]:
        self._method_name(method)
        try:
            return Done(method(self.obj, *args, **kwargs))
        except Exception as e:
            return Done(error=e)
