"""The service's threads named for the operating system too, so that ``top -H``, ``htop`` and ``ps -L`` show which
is which: Python before 3.14 names its threads for itself only, and Linux shows every one of them by the process's
name."""

from __future__ import annotations

import ctypes
import sys
import threading

_PR_SET_NAME = 15  # linux/prctl.h: the calling thread's name, 15 bytes and a NUL at most
_libc = None


def name_this_thread(name: str | None = None) -> bool:
    """Give the calling thread ``name`` (default: its threading name) where the OS keeps one (Linux); True where it
    did. Never raises: a name is a convenience."""
    global _libc
    if not sys.platform.startswith("linux"):
        return False
    name = name or threading.current_thread().name
    try:
        if _libc is None:
            _libc = ctypes.CDLL(None, use_errno=True)
        return _libc.prctl(_PR_SET_NAME, name.encode("ascii", "replace")[:15], 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
