"""The service against sitl-stub's autopilot profiles over UDP, as two processes (issue 15's acceptance):
PX4 main (GPS in UTC, DShot) and ArduPilot 4.5 (HIGHRES_IMU refused: RAW_IMU), each against PX4 1.14 with
PWM (the contract) on the same flight and seed. The estimator runs on the vehicle's clock, so the
accuracy does not depend on the machine's load; the rates are measured on the wall clock, at 2x."""

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _peer import free_port, wait_udp_bound  # noqa: E402

from companion.analysis.scoring import score  # noqa: E402
from companion.logs.reader import read_messages, stamp_s  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
SPEED = 2.0


def fly(tmp_path, autopilot, firmware, link=""):
    cfg = tmp_path / "service.toml"
    cfg.write_text(f"[link]\n{link}\n[estimator]\ngps_pos_noise_m = 0.1\ngps_alt_noise_m = 0.1\n"
                   "fusion_horizon_s = 0.02\n[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n")
    port = free_port()
    service = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                                f"udpin:127.0.0.1:{port}", "--log-dir", str(tmp_path / "logs")], env=ENV,
                               stderr=subprocess.PIPE, text=True)
    wait_udp_bound(port, service)
    truth = tmp_path / "truth.mcap"
    sitl = subprocess.run([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}",
                           "--scenario", "case3", "--duration", "20", "--speed", str(SPEED), "--seed", "3",
                           "--truth", str(truth), "--autopilot", autopilot, "--firmware", firmware],
                          env=ENV, capture_output=True, text=True, timeout=120)
    assert sitl.returncode == 0, sitl.stderr[-2000:]
    service.send_signal(signal.SIGTERM)
    _, err = service.communicate(timeout=30)
    assert service.returncode == 0 and "Traceback" not in err, err[-3000:]
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    events = [(stamp_s(p), p["text"]) for path in logs for _, _, p in read_messages(str(path), ("/events",))]
    health = [p for path in logs for _, _, p in read_messages(str(path), ("/health",))]
    return np.array(score(logs, truth)["rmse"]), events, health, err


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    return fly(tmp_path_factory.mktemp("px4-1.14"), "px4", "1.14")


@pytest.mark.parametrize("autopilot, firmware, link", [
    ("px4", "main", 'motor_encoding = "dshot"'),
    ("ardupilot", "4.5", ""),
])
def test_the_service_against_a_profile_over_udp(tmp_path, ideal, autopilot, firmware, link):
    rmse, events, health, err = fly(tmp_path, autopilot, firmware, link)
    ideal_rmse = ideal[0]
    first_fix = next(t for t, text in events if text.startswith("NED origin"))
    started = next(t for t, text in events if text.startswith("estimator started"))
    streams = health[-2]["streams"]
    print(f"\n{autopilot} {firmware} over UDP: estimator {started - first_fix:.2f} s after the first fix; RMSE "
          f"{np.round(rmse, 3)} against {np.round(ideal_rmse, 3)} (PX4 1.14); streams {streams}")
    assert started - first_fix <= 3.0
    assert np.all(rmse <= 1.3 * ideal_rmse), (rmse, ideal_rmse)
    for name in ("imu", "gps", "motors", "attitude"):
        assert streams[name]["state"] == "ok" and streams[name]["rate_hz"] > 0, streams
    assert health[-2]["profile"] == autopilot
    if autopilot == "ardupilot":
        assert streams["imu"]["message"] == "RAW_IMU" and streams["imu"]["request"] == "accepted"
        assert any("HIGHRES_IMU denied" in text for _, text in events)
    else:
        assert health[-2]["gps_time_base"] == "utc"
