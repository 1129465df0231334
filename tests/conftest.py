"""Fixtures shared by the test modules."""

import os
import subprocess
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from extras import INSTALL_COMMAND, missing  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}


# The modules that take longest (session 16's --durations, beside the real flights), longest first. With -n,
# pytest-xdist hands out whole modules (--dist loadscope) in collection order (--no-loadscope-reorder, in
# pyproject.toml: its own reorder, by the number of tests a module has, sent the few long flights of
# test_batch, the profiles and the calibrations last, where one of them held the last worker while the others
# sat idle). Longest first is the classic way to shorten that tail; a module not listed keeps its place after
# these.
LONGEST_FIRST = ("test_profiles_udp.py", "test_sitl_profiles.py", "test_batch.py", "faults/test_faults.py",
                 "test_paper_estimators.py", "test_calibrate_fleet.py", "test_import_live.py",
                 "test_vehicle_parameters.py", "test_mast_flight.py", "test_calibrate_wind.py",
                 "test_esc_telemetry.py", "test_calibrate.py", "test_real_vehicle_sitl.py")


def pytest_collection_modifyitems(session, config, items):
    """The modules of LONGEST_FIRST first, in that order; every module's own tests in their order."""
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    tests_dir = os.path.dirname(os.path.abspath(__file__))

    def key(indexed):
        position, item = indexed
        module = os.path.relpath(str(item.path), tests_dir).replace(os.sep, "/")
        return rank.get(module, len(rank)), position

    items[:] = [item for _, item in sorted(enumerate(items), key=key)]


def pytest_collection_finish(session):
    """Before the run (even with -q): the tests that will be skipped for want of a tool, and the command
    that brings the tools in."""
    skipped = [(item.nodeid, mark.kwargs.get("reason", "")) for item in session.items
               for mark in item.iter_markers("skipif") if mark.args and mark.args[0] is True]
    gone = missing()
    if not skipped and not gone:
        return
    tr = session.config.pluginmanager.get_plugin("terminalreporter")
    if tr is None:
        return
    tr.write_line(f"{len(skipped)} test(s) will be skipped for want of a tool:", yellow=True)
    for nodeid, reason in skipped:
        tr.write_line(f"  {nodeid}: {reason}", yellow=True)
    for g in gone:
        tr.write_line(f"  missing: {g}", yellow=True)
    tr.write_line(f"  bring them in with: {INSTALL_COMMAND}", yellow=True)


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker more than the CPUs this process may use. A third of the suite's time is flights that
    run on the wall clock (SITL and service processes at real time or 2x, over UDP) and leave a core mostly
    idle; the extra worker fills it (measured on 2 cores: 88% of the CPU busy with 2 workers, 96% with 3).
    PYTEST_XDIST_AUTO_NUM_WORKERS, where set, decides instead, as in pytest-xdist."""
    env = os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS")
    if env is not None and env.strip().isdigit():
        return int(env)
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return cpus + 1


@pytest.fixture(scope="session")
def demo_flight(tmp_path_factory):
    """A 6 s case-3 `companion demo` flight: its printed RMSEs (streamed, logged), its service log, its truth."""
    out = tmp_path_factory.mktemp("demo")
    done = subprocess.run([sys.executable, "-m", "companion", "demo", "--scenario", "case3", "--speed", "2",
                           "--duration", "6", "--out", str(out)], env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    line = next(ln for ln in done.stdout.splitlines() if ln.strip().startswith("RMSE, m/s"))
    rmse = [float(x) for x in line.split()[-3:]]
    logged = next(ln for ln in done.stdout.splitlines() if ln.strip().startswith("logged estimate RMSE"))
    logged_rmse = [float(x) for x in logged.split("(")[0].split()[-3:]]
    return {"rmse": rmse, "logged_rmse": logged_rmse, "logs": sorted((out / "logs").glob("*.mcap")),
            "truth": out / "truth.mcap", "dir": out}
