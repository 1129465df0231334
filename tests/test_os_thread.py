"""The service's threads carry their names at the OS level (top -H, htop, ps -L), not only in Python."""

import sys
import threading
import time

import pytest

from companion.logs.channels import CHANNELS
from companion.logs.logbook import Logbook
from companion.os_thread import name_this_thread

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a thread's OS name is Linux's here")


def os_name(thread: threading.Thread) -> str:
    with open(f"/proc/self/task/{thread.native_id}/comm") as f:
        return f.read().strip()


def test_the_log_writers_thread_is_named_logbook(tmp_path):
    book = Logbook(tmp_path, CHANNELS, {}, file_path=tmp_path / "x.mcap")
    try:
        deadline = time.monotonic() + 10.0  # it names itself as it starts
        while os_name(book._thread) != "logbook" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert os_name(book._thread) == "logbook"
    finally:
        book.close()


def test_a_name_is_cut_to_what_linux_keeps_and_never_raises():
    seen = {}

    def work():
        seen["ok"] = name_this_thread("a-name-longer-than-fifteen")
        with open(f"/proc/self/task/{threading.get_native_id()}/comm") as f:
            seen["comm"] = f.read().strip()

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert seen == {"ok": True, "comm": "a-name-longer-t"}
