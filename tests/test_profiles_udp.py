"""The service against sitl-stub's autopilot profiles over UDP, as two processes (issue 15's acceptance):
PX4 1.14 with PWM, PX4 main (GPS in UTC, DShot), a PX4 hexacopter on DroneCAN ESCs, ArduPilot 4.5
(HIGHRES_IMU refused: RAW_IMU), ArduPilot 4.6 (HIGHRES_IMU, repeated fixes, port 1) and an ArduPilot
octocopter, each against PX4 1.14 with PWM (the contract) on the same airframe, flight and seed; ArduPilot
with its IMU's residual offset calibrated (uncalibrated: tests/test_sitl_profiles.py). Each with the GPS
fixes stamped as its firmware stamps them, beside the contract's sample-time stamps and the lag-blind
service (issue 25). The estimator runs on the vehicle's clock, so the accuracy does not depend on the
machine's load; the rates are measured on the wall clock, at 2x."""

import os
import signal
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _peer import free_port, wait_udp_bound  # noqa: E402
from _truth import EXACT_CALIBRATION_TOML  # noqa: E402

from companion.analysis.review import FlightLog, truth_figures, truth_series  # noqa: E402
from companion.logs.reader import read_messages, stamp_s  # noqa: E402
from companion.model.motors import symmetric_frame  # noqa: E402
from sitl_stub.mavlink_vehicle import ARDUPILOT_ACCEL_BIAS_MPS2  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
SPEED = 2.0


def layout_toml(rotors: int) -> str:
    """[airframe.motors] of a symmetric frame of ``rotors`` (nothing for the default quad X)."""
    if rotors == 4:
        return ""
    frame = symmetric_frame(rotors, 0.25, 0.0135, 180.0 / rotors)
    return "[airframe.motors]\n" + "".join(f"{k} = {list(v)}\n" for k, v in frame.items())


class Flight:
    """The service and the SITL as two processes over UDP, started at once: flights run side by side, each on
    its vehicle's clock. ``link``: [link] lines (the settings left out are read from the vehicle's parameters);
    ``gps_latency_s``: the receiver's latency; ``gps_stamp``: how the SITL stamps its fixes."""

    def __init__(self, tmp_path, autopilot, firmware, link="", rotors=4, outputs=None, gps_latency_s=0.0,
                 gps_stamp="sample"):
        self.tmp_path = tmp_path
        layout = layout_toml(rotors)
        cfg = tmp_path / "service.toml"
        # ArduPilot's IMU keeps what its calibration left of the accelerometer's offset (the SITL's
        # ARDUPILOT_ACCEL_BIAS_MPS2): the vehicle's offset as companion calibrate gives it, exactly here
        offset = f"[airframe.imu]\naccel_offset_body_mps2 = {list(ARDUPILOT_ACCEL_BIAS_MPS2)}\n" \
            if autopilot == "ardupilot" else ""
        horizon = max(0.02, gps_latency_s + 0.02)  # at least the receiver's latency
        cfg.write_text(f"[link]\n{link}\n[estimator]\ngps_pos_noise_m = 0.1\ngps_alt_noise_m = 0.1\n"
                       f"fusion_horizon_s = {horizon}\n[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n"
                       + EXACT_CALIBRATION_TOML
                       + layout + offset)
        # case 3 at the rates the service asks for (GPS 10 Hz, motors 50 Hz): a request then changes no rate,
        # and the flight does not depend on when it lands (the load)
        sc_text = (resources.files("sitl_stub") / "scenarios" / "case3.toml").read_text()
        sc_text = sc_text.replace("rate_hz = 200.0\npos_noise_m", "rate_hz = 10.0\npos_noise_m")
        sc_text = sc_text.replace('[sensors.motors]\nrate_hz = 200.0', '[sensors.motors]\nrate_hz = 50.0')
        sc_text = sc_text.replace("latency_s = 0.0", f"latency_s = {gps_latency_s}")
        scenario = tmp_path / "scenario.toml"
        scenario.write_text(sc_text + "\n" + layout)
        port = free_port()
        self.service = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                                         f"udpin:127.0.0.1:{port}", "--log-dir", str(tmp_path / "logs")], env=ENV,
                                        stderr=subprocess.PIPE, text=True)
        wait_udp_bound(port, self.service)
        self.truth = tmp_path / "truth.mcap"
        self.sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}",
                                      "--scenario", str(scenario), "--duration", "20", "--speed", str(SPEED),
                                      "--seed", "3", "--truth", str(self.truth), "--autopilot", autopilot,
                                      "--firmware", firmware] + (["--outputs", outputs] if outputs else [])
                                     + ["--gps-stamp", gps_stamp], env=ENV, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)

    def finish(self):
        """(RMSE of every logged estimator step against the truth, events, health records, the service's stderr)."""
        _, sitl_err = self.sitl.communicate(timeout=180)
        assert self.sitl.returncode == 0, sitl_err[-2000:]
        self.service.send_signal(signal.SIGTERM)
        _, err = self.service.communicate(timeout=30)
        assert self.service.returncode == 0 and "Traceback" not in err, err[-3000:]
        logs = sorted((self.tmp_path / "logs").glob("*.mcap"))
        events = [(stamp_s(p), p["text"]) for path in logs for _, _, p in read_messages(str(path), ("/events",))]
        health = [p for path in logs for _, _, p in read_messages(str(path), ("/health",))]
        # every estimator step the service logged, against the truth at its vehicle time (the streamed
        # WIND_COV samples it at wall-clock instants, which move with the load)
        figures = truth_figures(FlightLog.read([str(p) for p in logs]), truth_series(str(self.truth)))
        return np.array(figures["rmse"]), events, health, err


def fly(tmp_path, *args, **kwargs):
    return Flight(tmp_path, *args, **kwargs).finish()


IDEAL: dict = {}  # rotors: RMSE of PX4 1.14 with PWM (the contract) on the same airframe, flight and seed

# the firmware's default receiver latency: PX4's EKF2_GPS_DELAY (110 ms), ArduPilot's AP_GPS::get_lag (0.1 s)
FIRMWARE_GPS_LATENCY_S = {"px4": 0.11, "ardupilot": 0.1}


@pytest.mark.parametrize("autopilot, firmware, rotors, outputs, link", [
    # the [link] settings companion setup writes for each (ArduPilot low-passes its IMU at INS_ACCEL_FILTER = 20 Hz)
    ("px4", "1.14", 4, None, ""),
    ("px4", "main", 4, None, 'motor_encoding = "dshot"'),
    ("px4", "1.14", 6, "dronecan", 'motor_encoding = "dronecan"'),
    ("ardupilot", "4.5", 4, None, "imu_filter_hz = 20.0"),
    ("ardupilot", "4.6", 4, None, "imu_filter_hz = 20.0"),
    ("ardupilot", "4.6", 8, None, "imu_filter_hz = 20.0"),
])
def test_the_service_against_a_profile_over_udp(tmp_path_factory, autopilot, firmware, rotors, outputs, link):
    """Each profile with its receiver's default latency, three flights (issue 25's acceptance):
    - fixes stamped at their sample time (the contract): against PX4 1.14 with PWM, as issue 15 asked;
    - stamped as the firmware stamps them (PX4: the publish time, PX4 main: the receiver's UTC of the fix,
      ArduPilot: the arrival) with no [link] settings at all: the service reads them, the GPS delay included,
      from the vehicle's parameters (point 17), and is within 1.15 x of the sample-time stamps;
    - the same stamps with the lag-blind service (gps_delay_s = 0, the handling before): worse, where the stamp
      carries the lag (a UTC stamp is the fix's own time: there is no lag to be blind to)."""
    lag = FIRMWARE_GPS_LATENCY_S[autopilot]
    contract = (autopilot, firmware, outputs) == ("px4", "1.14", None)

    def start(name, stamp, lines, vehicle=(autopilot, firmware, outputs)):
        a, f, o = vehicle
        return Flight(tmp_path_factory.mktemp(f"{a}-{f}-{rotors}-{name}"), a, f, lines, rotors, o, lag, stamp)

    # the contract's flight alone (its streams' rates are measured on the wall clock), the others side by side
    runs = {"sample": start("sample", "sample", f"{link}\ngps_delay_s = 0.0").finish()}
    flights = {"aware": start("aware", "firmware", ""),
               "blind": start("blind", "firmware", f"{link}\ngps_delay_s = 0.0")}
    if rotors not in IDEAL and not contract:
        flights["ideal"] = start("ideal", "sample", "gps_delay_s = 0.0", ("px4", "1.14", None))
    runs.update({name: flight.finish() for name, flight in flights.items()})
    if "ideal" in runs or contract:
        IDEAL[rotors] = runs["ideal" if "ideal" in runs else "sample"][0]
    rmse, events, health, err = runs["sample"]
    aware, blind = runs["aware"][0], runs["blind"][0]
    first_fix = next(t for t, text in events if text.startswith("NED origin"))
    started = next(t for t, text in events if text.startswith("estimator started"))
    streams = health[-2]["streams"]
    utc = (autopilot, firmware) == ("px4", "main")
    print(f"\n{autopilot} {firmware} {rotors} rotors {outputs or ''} over UDP, GPS latency {lag:g} s: estimator "
          f"{started - first_fix:.2f} s after the first fix; RMSE sample stamps {np.round(rmse, 3)} against "
          f"{np.round(IDEAL[rotors], 3)} (PX4 1.14); firmware stamps, settings read from the vehicle "
          f"{np.round(aware, 3)}, lag-blind {np.round(blind, 3)}; streams {streams}")
    assert started - first_fix <= 3.0
    assert np.all(rmse <= 1.3 * IDEAL[rotors]), (rmse, IDEAL[rotors])
    for name in ("imu", "gps", "motors", "attitude"):
        assert streams[name]["state"] == "ok" and streams[name]["rate_hz"] > 0, streams
    assert health[-2]["profile"] == autopilot
    if (autopilot, firmware) == ("ardupilot", "4.5"):
        assert streams["imu"]["message"] == "RAW_IMU" and streams["imu"]["request"] == "accepted"
        assert any("HIGHRES_IMU denied" in text for _, text in events)
    if utc:
        assert health[-2]["gps_time_base"] == "utc"
    read = [text for _, text in runs["aware"][1] if text.startswith("from the vehicle's")]
    assert len(read) == 1 and (utc or f"gps_delay_s = {lag:g}" in read[0]), read
    assert np.all(aware <= 1.15 * rmse), (aware, rmse)
    if utc:
        assert np.all(blind <= 1.15 * rmse), (blind, rmse)
    else:
        assert np.linalg.norm(blind) > np.linalg.norm(aware), (blind, aware)
