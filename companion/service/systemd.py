"""systemd's notify protocol, for ``Type=notify`` with ``WatchdogSec`` (sd_notify(3))."""

from __future__ import annotations

import contextlib
import os
import socket


def sd_notify(state: str) -> None:
    """Send ``state`` (``READY=1``, ``WATCHDOG=1``, ...) as a datagram to $NOTIFY_SOCKET, if it is set."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        s.sendall(state.encode())
