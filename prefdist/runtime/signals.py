"""Signals: what SIGTERM (as schedulers, ``ray job stop``, Kubernetes and systemd send) and
SIGINT (Ctrl-C) do.

A command that owns state stops gracefully on the first of them: :class:`GracefulStop`
turns it into a request that the work polls at its next safe point (``prefdist train``:
after the update in progress, then a checkpoint), and a second signal interrupts at once
(KeyboardInterrupt), as Ctrl-C always did.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def exit_status(signum: int) -> int:
    """The shell's status for a process stopped by ``signum``: 128 + its number (130 for
    SIGINT, 143 for SIGTERM), which a graceful stop keeps so scripts can tell it from a
    finished run."""
    return 128 + int(signum)


class GracefulStop:
    """While entered (in the main thread), the first SIGTERM or SIGINT sets :attr:`event`
    and calls ``on_request`` (once); any later one raises KeyboardInterrupt. Outside the main
    thread (where Python cannot take signals) entering does nothing.

    :meth:`reassert` puts the handlers back if a library replaced them meanwhile (Ray's
    start-up, SDL), so that nothing a dependency installs can swallow the signal."""

    def __init__(self, on_request: Callable[[int], None] = lambda signum: None) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._on_request = on_request
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.event.is_set()

    def request(self, signum: int = signal.SIGTERM) -> None:
        """What the first signal does (also callable directly, e.g. by an embedding app)."""
        if self.event.is_set():
            return
        self.signum = signum
        self.event.set()
        self._on_request(signum)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt
        self.request(signum)

    def reassert(self) -> None:
        if not self._previous:
            return
        for sig in STOP_SIGNALS:
            if signal.getsignal(sig) != self._handle:
                signal.signal(sig, self._handle)

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()
