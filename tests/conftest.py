"""Fixtures shared by the test modules."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}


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
