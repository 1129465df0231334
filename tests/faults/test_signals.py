"""SIGTERM and SIGKILL at random moments (fixed seed): a clean stop with a complete log, or a log that
recovers up to about the last second. The moments fall anywhere: during the service's start-up, before
the vehicle is heard, while the estimator starts, in steady flight."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _peer import wait_udp_bound  # noqa: E402
from flights import ENV, free_udp_port  # noqa: E402

from companion.logs.reader import read_messages  # noqa: E402
from companion.logs.recovery import recover  # noqa: E402

MOMENTS_S = np.random.default_rng(2026).uniform(0.2, 6.0, size=4).round(2).tolist()


def _start(tmp_path):
    port = free_udp_port()
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{port}",
                            "--log-dir", str(tmp_path / "logs")], env=ENV, stderr=subprocess.PIPE, text=True)
    wait_udp_bound(port, svc)  # its log is open from here; its start-up has its own test (below)
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario",
                             "case3", "--duration", "20", "--speed", "2"], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    return svc, sitl


@pytest.mark.parametrize("moment_s", MOMENTS_S[:2])
def test_sigterm_at_a_random_moment_stops_cleanly_with_a_complete_log(tmp_path, moment_s):
    svc, sitl = _start(tmp_path)
    time.sleep(moment_s)
    svc.send_signal(signal.SIGTERM)
    _, err = svc.communicate(timeout=30)
    sitl.kill()
    sitl.wait(timeout=10)
    assert svc.returncode == 0 and "Traceback" not in err, err[-2000:]
    for log in sorted((tmp_path / "logs").glob("*.mcap")):
        with log.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics is not None  # finished, with its index
        n = sum(1 for _ in read_messages(str(log)))
        assert n == summary.statistics.message_count


@pytest.mark.parametrize("moment_s", MOMENTS_S[2:])
def test_sigkill_at_a_random_moment_leaves_a_log_that_recovers(tmp_path, moment_s):
    svc, sitl = _start(tmp_path)
    time.sleep(moment_s)
    t_kill = time.time_ns()
    svc.send_signal(signal.SIGKILL)
    svc.wait(timeout=10)
    sitl.kill()
    sitl.wait(timeout=10)
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert logs
    res = recover(str(logs[0]))
    times = [t for _, t, _ in read_messages(res["path"])]
    if moment_s > 2.5:  # by then a flush has happened: all but about the last second is there
        assert times and (t_kill - max(times)) / 1e9 < 2.0


def _catches(pid: int, sig: int) -> bool:
    """The process has a handler for ``sig`` (Linux: SigCgt in /proc/PID/status)."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


def _complete(logs) -> None:
    for log in logs:
        with log.open("rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics is not None


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux's /proc to see the handler")
@pytest.mark.parametrize("after_s", [0.0, 0.1, 0.4])
def test_sigterm_during_start_up_is_a_clean_stop(tmp_path, after_s):
    """From the moment the process catches SIGTERM (its first step, before numpy and scipy are imported)
    a SIGTERM is a clean stop, whatever the start-up is doing then: importing, reading the config,
    opening the log and the link. Timed from the handler, not from the process start, so a loaded
    machine (a slow interpreter start) moves the moment, not the outcome."""
    port = free_udp_port()
    t0 = time.monotonic()
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{port}",
                            "--log-dir", str(tmp_path / "logs")], env=ENV, stderr=subprocess.PIPE, text=True)
    while not _catches(svc.pid, signal.SIGTERM):
        assert svc.poll() is None and time.monotonic() - t0 < 60, "the service never installed its handler"
        time.sleep(0.002)
    print(f"SIGTERM handler installed {time.monotonic() - t0:.3f} s after the process started")
    time.sleep(after_s)
    svc.send_signal(signal.SIGTERM)
    _, err = svc.communicate(timeout=60)
    assert svc.returncode == 0 and "Traceback" not in err, err[-2000:]
    assert "stopped" in err, err[-2000:]
    if after_s == 0.0:  # milliseconds after the handler: the imports are far from done
        assert "stopped during start-up" in err and "started on" not in err, err[-2000:]
    _complete(sorted((tmp_path / "logs").glob("*.mcap")))
