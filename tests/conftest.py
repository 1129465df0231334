"""Fixtures shared by the test modules."""

import os
import subprocess
import sys
import tempfile

# Each test worker is one of several processes on the machine's cores (pytest-xdist's workers, and a flight's SITL
# and service processes, which inherit this): BLAS threads of their own would only contend with the others (OpenBLAS
# spins its threads between calls: the calibration's fit in wind took 0.61 CPU s with two, 0.13 with one, and no
# less wall time). Dask's nanny sets the same for its workers. Set before anything imports numpy.
for _blas_threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_blas_threads, "1")
# Hypothesis keeps its caches and example database in the working directory's .hypothesis/ unless told otherwise
# (read at its first use of them): tests write only to temporary directories, the checkout's root stays clean.
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", os.path.join(tempfile.gettempdir(), "companion-wind-hypothesis"))

import pytest  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from extras import INSTALL_COMMAND, missing  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}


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
    line = next(ln for ln in done.stdout.splitlines() if ln.strip().startswith("RMSE where claimed"))
    rmse = [float(x) for x in line.split("(")[0].split()[-3:]]
    logged = next(ln for ln in done.stdout.splitlines() if ln.strip().startswith("logged, every step"))
    logged_rmse = [float(x) for x in logged.split("(")[0].split()[-3:]]
    return {"rmse": rmse, "logged_rmse": logged_rmse, "logs": sorted((out / "logs").glob("*.mcap")),
            "truth": out / "truth.mcap", "dir": out}
