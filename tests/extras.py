"""What some tests need beyond the test extra of pyproject.toml, one check each. Without a tool its
tests are skipped; the run says so before it starts (conftest's report header), with the command that
brings them all in: ``sh tests/install-extras.sh`` (what .ci/run does)."""

from __future__ import annotations

import os
import shutil

INSTALL_COMMAND = "sh tests/install-extras.sh"
_READER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "foxglove_reader")


# MAVProxy as a router: no console, no waiting for a heartbeat, and none of its ground-station modules (waypoints,
# fences, parameters, terrain, ...), whose handlers each message also passes through. With them, three busy
# processes beside it left MAVProxy a third of a 200 Hz stream (the kernel dropping the rest at its socket); without
# them, all of it, in two runs each.
MAVPROXY_ROUTER = ("--daemon", "--non-interactive", "--nowait", "--dialect", "common", "--default-modules", "output")


def have_mavproxy() -> bool:
    return shutil.which("mavproxy.py") is not None


def have_chromium() -> bool:
    return shutil.which("chromium") is not None


def have_foxglove_reader() -> bool:
    return shutil.which("node") is not None and os.path.isdir(os.path.join(_READER, "node_modules", "@mcap", "core"))


def have_foxglove_client() -> bool:
    return shutil.which("node") is not None and \
        os.path.isdir(os.path.join(_READER, "node_modules", "@foxglove", "ws-protocol"))


def have_systemd_analyze() -> bool:
    return shutil.which("systemd-analyze") is not None


# name: (check, what it is, the tests that need it)
EXTRAS = {
    "MAVProxy": (have_mavproxy, "pip, no deps", "the MAVProxy router tests (test_service, test_sitl_link)"),
    "chromium": (have_chromium, "Debian's package", "the review report in a real browser (test_review)"),
    "@mcap/core": (have_foxglove_reader, "npm, tests/foxglove_reader", "Foxglove's own reader (test_foxglove_reader)"),
    "@foxglove/ws-protocol": (have_foxglove_client, "npm, tests/foxglove_reader",
                              "Foxglove's own WebSocket client (test_live_view)"),
    "systemd-analyze": (have_systemd_analyze, "Debian's systemd", "the unit's security check (test_systemd_unit)"),
}


def missing() -> list[str]:
    return [f"{name} ({how}): {tests}" for name, (check, how, tests) in EXTRAS.items() if not check()]
