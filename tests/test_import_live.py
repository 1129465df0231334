"""An imported flight gives the same wind live and in replay: its frames sent over UDP to `companion run`,
at a multiple of the log's own pace, against `companion replay` of the same import (issue 14,
acceptance 3): the test-written ULog always, a real PX4 flight where ../shared/data/real-flights is."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _peer import free_port, udp_drops, wait_udp_bound, wait_udp_drained
from logwriters import write_ulog

from companion.importers import import_log
from companion.logs.reader import read_messages, read_metadata
from companion.logs.scan import topic_messages

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "MAVLINK20": "1"}
REAL_FLIGHT = ROOT.parent / "shared" / "data" / "real-flights" / "px4-quad" / \
    "ZweiterFlugtag__Geflogen__log_30_2023-6-7-12-11-06.ulg"


def send_paced(mcap: Path, port: int, speed: float) -> int:
    """Every frame of /mavlink/in to the port, one datagram each, at ``speed`` times the log's pace."""
    frames = list(topic_messages(str(mcap), "/mavlink/in"))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0_log, t0 = frames[0][0], time.monotonic()
    for log_ns, data in frames:
        due = t0 + (log_ns - t0_log) * 1e-9 / speed
        lag = due - time.monotonic()
        if lag > 0:
            time.sleep(lag)
        sock.sendto(data, ("127.0.0.1", port))
    sock.close()
    return len(frames)


def live_against_replay(mcap: Path, tmp: Path, speed: float) -> tuple[list, list]:
    meta = read_metadata(str(mcap))["import"]
    cfg = tmp / "svc.toml"
    outputs = meta.get("motor_outputs") or "[1, 2, 3, 4]"
    # the frames are played one way: nothing answers the service's parameter requests, so it is told not to ask
    # (a vehicle that never answers is held for 3 s, then read with the defaults: tests/test_vehicle_parameters.py)
    cfg.write_text(f"[link]\nvehicle_sysid = 0\nmotor_port = {meta.get('motor_port') or 0}\n"
                   f"motor_outputs = {outputs}\nread_parameters = \"off\"\n[estimator]\nfusion_horizon_s = 0.15\n")
    port = free_port()
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                            f"udpin:127.0.0.1:{port}", "--log-dir", str(tmp / "live")], env=ENV,
                           stderr=subprocess.PIPE, text=True)
    try:
        wait_udp_bound(port, svc)
        sent = send_paced(mcap, port, speed)
        wait_udp_drained(port)  # a service slower than the pace (a loaded machine) reads the rest first
        time.sleep(0.5)
        dropped = udp_drops(port)
    finally:
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=60)
    assert svc.returncode == 0 and "Traceback" not in err, err[-3000:]
    live = sorted((tmp / "live").glob("*.mcap"))
    received = sum(1 for path in live for _ in read_messages(str(path), ("/mavlink/in",)))
    # none lost on the way (else the two could not agree); a loaded machine's kernel may drop some at the
    # service's socket, which the live estimate then lacks: counted, and the comparison says so
    assert received + dropped == sent, (received, dropped, sent)
    if dropped:
        pytest.skip(f"the kernel dropped {dropped} of {sent} datagrams at the service's socket (a loaded "
                    "machine): live and replay saw different frames")
    out = tmp / "replayed.mcap"
    done = subprocess.run([sys.executable, "-m", "companion", "replay", str(mcap), "--config", str(cfg), "--out",
                           str(out)], env=ENV, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]

    def winds(paths):
        return [(p["timestamp"]["sec"], p["timestamp"]["nsec"], tuple(p["wind_ned_mps"]), tuple(p["covariance"]))
                for path in paths for _, _, p in read_messages(str(path), ("/wind",))]

    return winds(live), winds([out])


def test_an_imported_flight_gives_the_same_wind_live_and_in_replay(tmp_path):
    src = tmp_path / "flight.ulg"
    write_ulog(src)
    mcap = tmp_path / "flight.mcap"
    import_log(src, mcap)
    live, replayed = live_against_replay(mcap, tmp_path, speed=2.0)
    assert len(live) > 1000
    assert live == replayed  # the same floats, sample by sample


@pytest.mark.skipif(not REAL_FLIGHT.is_file(), reason=f"the real flights are not here ({REAL_FLIGHT.parent}); "
                                                      "they are never copied into the project")
def test_a_real_px4_flight_gives_the_same_wind_live_and_in_replay(tmp_path):
    mcap = tmp_path / "flight.mcap"
    import_log(REAL_FLIGHT, mcap)
    live, replayed = live_against_replay(mcap, tmp_path, speed=2.0)
    assert len(live) > 5000
    assert live == replayed
