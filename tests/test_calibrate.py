"""companion calibrate on the SITL's windless identification flight, from a wrong prior airframe, then
the service on case 3 with the calibrated file against the true parameters (issue 7's acceptance)."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _peer import free_port, wait_udp_bound
from _truth import EXACT_CALIBRATION_TOML

from companion.analysis.review import FlightLog, truth_figures, truth_series
from companion.model.airframe import load_airframe

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
TRUE_DELTA1 = np.array([0.5, 0.8, -1.0])  # sitl_stub/scenarios/identification.toml and case3.toml
TRUE_CD = np.array([0.03265, 0.03265, 0.01633])  # the SITL's airframe (paper Table I), k_lin = 0
TRUE_THRUST_MAX = 12.0
SENSORS = "[estimator]\nfusion_horizon_s = 0.12\ngps_pos_noise_m = 0.3\ngps_alt_noise_m = 0.5\n"
PRIOR = """
[airframe.drag]
quadratic_m2 = [0.0424, 0.0424, 0.0212]   # 30% high
[airframe.motors]
thrust_max_n = 11.4                       # 5% low
"""


def fly(tmp: Path, scenario: str, config_text: str, speed: float) -> tuple[list[Path], Path]:
    """sitl-stub flies the scenario to `companion run` over UDP; returns the service log and the truth."""
    port = free_port()
    cfg = tmp / f"{scenario}.toml"
    cfg.write_text(config_text)
    logs = tmp / f"{scenario}-logs"
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                            f"udpin:127.0.0.1:{port}", "--log-dir", str(logs)], env=ENV, stderr=subprocess.PIPE,
                           text=True)
    wait_udp_bound(port, svc)
    truth = tmp / f"{scenario}-truth.mcap"
    subprocess.run([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario",
                    scenario, "--speed", str(speed), "--truth", str(truth)], env=ENV, check=True, capture_output=True)
    time.sleep(0.5)
    svc.send_signal(signal.SIGTERM)
    svc.wait(timeout=30)
    return sorted(logs.glob("*.mcap")), truth


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("calibrate")
    # a calibration flight streams the motor outputs at the IMU rate
    logs, _ = fly(tmp, "identification", "[link]\nmotor_rate_hz = 200.0\n" + SENSORS + PRIOR, speed=4.0)
    prior = tmp / "prior.toml"
    prior.write_text(SENSORS + PRIOR)
    out = tmp / "airframe.toml"
    done = subprocess.run([sys.executable, "-m", "companion", "calibrate", *map(str, logs), "--config", str(prior),
                           "--method", "still-air", "--out", str(out)], env=ENV, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return {"airframe": load_airframe(out), "stdout": done.stdout, "file": out, "tmp": tmp}


def test_calibrate_recovers_delta1_drag_and_thrust_scale_within_10_percent(calibrated):
    af = calibrated["airframe"]
    print(calibrated["stdout"])
    np.testing.assert_allclose(af.disturbance_force_ned_n, TRUE_DELTA1, rtol=0.10)
    np.testing.assert_allclose(af.drag_quadratic_m2, TRUE_CD, rtol=0.10)
    # the thrust scale, applied to the prior's 11.4 N: the SITL's rotors give 12 N
    assert af.motors.thrust_max_n == pytest.approx(TRUE_THRUST_MAX, rel=0.10)
    scale = float(re.search(r"thrust scale\s+([+-][0-9.]+)", calibrated["stdout"]).group(1))
    assert scale == pytest.approx(TRUE_THRUST_MAX / 11.4, rel=0.10)
    # the true linear drag is zero, so "within 10%" is taken on the force it adds at 2.5 m/s (about the
    # flight's RMS airspeed): at most a tenth of the true drag force there
    true_force = 0.5 * 1.225 * TRUE_CD * 2.5**2
    assert np.all(np.abs(af.drag_linear_kgps) * 2.5 <= 0.10 * true_force)
    assert "1-sigma" in calibrated["file"].read_text()  # uncertainties go into the file


def test_the_calibrated_file_says_what_it_identified_and_the_report_what_stays_a_prior(calibrated):
    """[airframe.calibration] identified is what the service leans on (estimation.model_error, the vertical's
    observability): the still-air flight identifies the thrust and the drag on every axis, not the
    accelerometer's offset (no yaw to separate it), and the report says how to fly what is missing."""
    af = calibrated["airframe"]
    assert {"thrust", "drag_xy", "drag_z"} <= af.identified and "accel_offset" not in af.identified
    assert "[airframe.calibration]" in calibrated["file"].read_text()
    out = calibrated["stdout"]
    assert "identified on this vehicle: thrust, drag_z, drag_xy" in out
    assert "still priors: accel_offset (yaw through 360 deg in a hover)" in out


def test_service_with_the_calibrated_airframe_is_within_10_percent_of_the_true_one_on_case3(calibrated):
    tmp = calibrated["tmp"]
    true_cfg = SENSORS + "[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n" + EXACT_CALIBRATION_TOML
    logs, truth = fly(tmp, "case3", true_cfg, speed=2.0)
    (tmp / "true.toml").write_text(true_cfg)
    (tmp / "sensors.toml").write_text(SENSORS)
    rmse = {}
    for name, extra in (("true", ["--config", str(tmp / "true.toml")]),
                        ("calibrated", ["--config", str(tmp / "sensors.toml"), "--airframe", str(calibrated["file"])])):
        out = tmp / f"case3-{name}.mcap"
        done = subprocess.run([sys.executable, "-m", "companion", "replay", str(logs[0]), *extra, "--out", str(out)],
                              env=ENV, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        # every estimator step, valid or not: the still-air calibration does not identify the accelerometer's
        # offset (no yaw to separate it), so the calibrated wind's sigma carries the offset's prior and it is
        # not vouched for where the true airframe's is (estimation.model_error); the estimate itself is compared
        rmse[name] = np.array(truth_figures(FlightLog.read([str(out)]), truth_series(str(truth)))["rmse"])
    print(rmse)
    assert np.all(rmse["calibrated"] <= 1.10 * rmse["true"])


def test_calibrate_refuses_a_log_with_too_little_in_it(tmp_path):
    from companion.logs.channels import CHANNELS
    from companion.logs.logbook import Logbook

    log = Logbook(tmp_path, CHANNELS, {}, file_path=tmp_path / "short.mcap", synchronous=True)
    log.put("/imu", 1, {"timestamp": {"sec": 0, "nsec": 0}, "accel_body_mps2": [0, 0, -9.81],
                        "gyro_body_rps": [0, 0, 0]})
    log.close()
    done = subprocess.run([sys.executable, "-m", "companion", "calibrate", str(tmp_path / "short.mcap"), "--out",
                           str(tmp_path / "a.toml")], env=ENV, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "too little to calibrate" in done.stderr and "Traceback" not in done.stderr
