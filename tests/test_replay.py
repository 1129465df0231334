"""companion replay: a live log replayed with the live config reproduces the live estimates exactly."""

import os
import signal
import subprocess
import sys
import time

from _peer import free_port

from companion.logtools import read_messages

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}


def test_replay_reproduces_the_live_wind_estimates_exactly(tmp_path):
    port = free_port()
    cfg = tmp_path / "svc.toml"
    cfg.write_text("[estimator]\nfusion_horizon_s = 0.12\n[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n")
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                            f"udpin:127.0.0.1:{port}", "--log-dir", str(tmp_path / "live")], env=ENV,
                           stderr=subprocess.PIPE, text=True)
    time.sleep(1.5)
    subprocess.run([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario",
                    "gusty-figure8", "--duration", "8", "--speed", "2"], env=ENV, check=True, capture_output=True)
    time.sleep(0.5)
    svc.send_signal(signal.SIGTERM)
    svc.wait(timeout=20)
    live = sorted((tmp_path / "live").glob("*.mcap"))[0]
    out = tmp_path / "replayed.mcap"
    done = subprocess.run([sys.executable, "-m", "companion", "replay", str(live), "--config", str(cfg), "--out",
                           str(out)], env=ENV, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]

    def winds(path):
        return [(p["timestamp"]["sec"], p["timestamp"]["nsec"], tuple(p["wind_ned_mps"]), tuple(p["covariance"]))
                for _, _, p in read_messages(str(path), ("/wind",))]

    a, b = winds(live), winds(out)
    assert len(a) > 1000
    assert a == b  # the same floats, sample by sample
    topics_live = {t for t, _, _ in read_messages(str(live))}
    topics_replay = {t for t, _, _ in read_messages(str(out))}
    assert {"/mavlink/in", "/mavlink/out", "/imu", "/gps", "/motors", "/wind", "/estimator"} <= topics_replay
    assert topics_replay <= topics_live | {"/health"}
