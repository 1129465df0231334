"""A pytest plugin for bench/bench_suite.py: each test's CPU time (its process's and its finished children's, user
and system) and wall time, written per worker as JSON into $SUITE_CPU_DIR when the session ends.

    python -m pytest -p suite_cpu_plugin ...   (with bench/ on PYTHONPATH and SUITE_CPU_DIR set)
"""

from __future__ import annotations

import json
import os
import resource
import time

import pytest

_RECORDS: list[tuple[str, float, float]] = []


def _cpu_s() -> float:
    """User and system time of this process and of the children it has waited for."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    cpu0, wall0 = _cpu_s(), time.monotonic()
    yield
    _RECORDS.append((item.nodeid, _cpu_s() - cpu0, time.monotonic() - wall0))


def pytest_sessionfinish(session):
    out = os.environ.get("SUITE_CPU_DIR")
    if not out:
        return
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(os.path.join(out, f"{worker}.json"), "w") as f:
        json.dump(_RECORDS, f)
