"""SIGTERM and SIGINT as a request to stop, honoured at any moment of the process's life.

systemd (or a user) may stop the service while it is still starting: importing numpy and scipy,
reading its config, opening its log. The handlers are installed before any of that (``companion run``
installs them first, and this module imports only the standard library), and a request that comes
before the event loop runs is kept and honoured as soon as it does. One handler serves the whole life of
the process, so there is no moment at which the default action (death by the signal) is back.
"""

from __future__ import annotations

import asyncio
import signal

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopSignals:
    def __init__(self):
        self.requested: int | None = None  # the signal that asked
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None

    def install(self) -> StopSignals:
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum, _frame) -> None:
        self.requested = signum
        loop = self._loop
        if loop is not None:
            try:
                loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # the loop closed under us: ``requested`` says it all
                pass

    def attach(self, loop: asyncio.AbstractEventLoop, stop: asyncio.Event) -> None:
        """From now on a stop request sets ``stop`` on ``loop``; one that came before sets it at once."""
        self._stop, self._loop = stop, loop
        if self.requested is not None:
            stop.set()

    def detach(self) -> None:
        self._loop = None
