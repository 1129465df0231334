"""companion run: ingestion checks, and the whole chain against sitl-stub over UDP (issue 6)."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from extras import INSTALL_COMMAND, MAVPROXY_ROUTER, have_mavproxy  # noqa: E402

os.environ.setdefault("MAVLINK20", "1")
from _peer import free_port, udp_listener, wait_forwarding, wait_listening, wait_udp_bound  # noqa: E402
from _truth import EXACT_CALIBRATION_TOML  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.analysis.review import FlightLog, truth_figures, truth_series  # noqa: E402
from companion.analysis.scoring import score  # noqa: E402
from companion.config_tables import ConfigError, parse_toml  # noqa: E402
from companion.estimation.validity import ValidityConfig  # noqa: E402
from companion.logs.reader import read_messages  # noqa: E402
from companion.logs.recovery import recover  # noqa: E402
from companion.service.app import WindService  # noqa: E402
from companion.service.config import ServiceConfig, config_from_table  # noqa: E402
from sitl_stub.mavlink_vehicle import SitlVehicle  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
PAPER_UKF_CASE3 = np.array([0.6694, 0.4964, 1.2463])


class Capture:
    """A link that keeps what the SITL sends, as datagrams."""

    def __init__(self):
        self.mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.datagrams = []

    def write(self, b):
        self.datagrams.append(bytes(b))

    def recv_match(self, blocking=False):
        return None


def recorded_datagrams(seconds=4.0, scenario="case3"):
    cap = Capture()
    SitlVehicle(load_scenario(scenario), 0, cap).run(seconds, speed=1e9)
    return cap.datagrams


def frame(msg, sysid=1, compid=1, seq=0):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return bytes(msg.pack(mav))


def calibrated_config(**link):
    """The service told the SITL's own airframe and Delta1, as a perfect calibration gives them."""
    sc = load_scenario("case3")
    return ServiceConfig(airframe=sc.airframe.with_changes(disturbance_force_ned_n=sc.force_dist_ned_n).exactly_known())


def test_bad_frames_are_counted_by_reason_and_the_estimate_carries_on(tmp_path):
    svc = WindService(calibrated_config(), str(tmp_path))
    data = recorded_datagrams(6.0)
    half = len(data) // 2
    for d in data[:half]:
        svc.on_bytes(d)
    assert svc.estimator is not None and svc.estimator.wind_valid
    t_last = svc.reorder.newest_imu_s
    nan = float("nan")
    bad = [
        frame(mavlink.MAVLink_highres_imu_message(int((t_last + 0.001) * 1e6), nan, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                  0, 0x3F, 0)),
        frame(mavlink.MAVLink_highres_imu_message(int((t_last + 0.002) * 1e6), 500.0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0,
                                                  0, 0, 0x3F, 0)),
        frame(mavlink.MAVLink_highres_imu_message(int((t_last + 0.003) * 1e6), 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                  0x3F, 0), sysid=42),
        frame(mavlink.MAVLink_highres_imu_message(int((t_last - 0.5) * 1e6), 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                  0x3F, 0)),
        frame(mavlink.MAVLink_gps_raw_int_message(int(t_last * 1e6), 1, 0, 0, 0, 65535, 65535, 0, 0, 0)),
        frame(mavlink.MAVLink_servo_output_raw_message(int(t_last * 1e6) & 0xFFFFFFFF, 0, 5000, 1500, 1500, 1500,
                                                       0, 0, 0, 0)),
    ]
    corrupt = bytearray(bad[0])
    corrupt[-3] ^= 0xFF  # breaks the CRC
    for b in bad + [bytes(corrupt), b"\xfd\x09garbage-that-is-not-a-frame"]:
        svc.on_bytes(b)
    rej = svc.ingest.rejections
    for reason in ("imu_nonfinite", "imu_out_of_range", "wrong_source", "imu_time_not_increasing", "gps_no_fix",
                   "motor_out_of_range"):
        assert rej[reason] >= 1, (reason, dict(rej))
    assert rej["crc_error"] + rej["corrupt_frame"] >= 1
    for d in data[half:]:
        svc.on_bytes(d)
    assert svc.estimator.wind_valid
    assert np.all(np.isfinite(svc.estimator.mean.wind_ned))
    svc.log.close()


def test_several_frames_in_one_datagram_and_frames_split_across_reads(tmp_path):
    data = recorded_datagrams(2.0)
    joined = b"".join(data)
    a = WindService(calibrated_config(), str(tmp_path / "a"))
    for d in data:
        a.on_bytes(d)
    b = WindService(calibrated_config(), str(tmp_path / "b"))
    for i in range(0, len(joined), 777):  # arbitrary cuts through frames
        b.on_bytes(joined[i : i + 777])
    assert a.frames_in == b.frames_in > 1000
    np.testing.assert_array_equal(a.estimator.mean.wind_ned, b.estimator.mean.wind_ned)
    a.log.close()
    b.log.close()


def test_wind_cov_is_filled_as_the_contract_says(tmp_path):
    svc = WindService(calibrated_config(), str(tmp_path))
    data = recorded_datagrams(10.0)
    for d in data[: len(data) // 40]:
        svc.on_bytes(d)
    m = svc.wind_cov_message()  # still settling: NaN wind, zero accuracies
    assert math.isnan(m.wind_x) and math.isnan(m.var_horiz) and m.horiz_accuracy == 0.0
    for d in data[len(data) // 40 :]:  # the judge's NIS window fills
        svc.on_bytes(d)
    m = svc.wind_cov_message()
    est = svc.estimator
    assert svc.wind_trusted() and m.time_usec == round(est.t_s * 1e6)
    np.testing.assert_allclose([m.wind_x, m.wind_y], est.mean.wind_ned[:2], rtol=1e-6)
    P = np.array(svc.flight.reported_wind_cov).reshape(3, 3)  # the filter's, and the model's error (none here)
    np.testing.assert_allclose(P, est.cov[9:12, 9:12], rtol=1e-12)
    assert m.horiz_accuracy == pytest.approx(math.sqrt(P[0, 0] + P[1, 1]), rel=1e-6)
    # the thrust from the outputs does not separate the vertical: not claimed (service.config.vertical_observability)
    assert math.isnan(m.wind_z) and math.isnan(m.var_vert) and m.vert_accuracy == 0.0
    assert m.wind_alt == pytest.approx(svc.ingest.origin.alt_m - est.mean.pos_ned[2], abs=1e-3)
    svc.log.close()


def test_config_rejects_bad_values_naming_the_key():
    for text, key in [("[link]\nconnect = 3", "link.connect"), ("[output]\nwind_cov_rate_hz = 500", "output.wind_cov"),
                      ("[estimator]\nname = 'kalman'", "estimator.name"), ("[logging]\nrotate_mb = -1", "logging"),
                      ("[airframe]\nmass_kg = 0", "airframe.mass_kg"), ("[wind]\nx = 1", "wind")]:
        with pytest.raises(ConfigError) as info:
            config_from_table(parse_toml(text), "svc.toml")
        assert str(info.value).startswith(f"svc.toml: {key}"), str(info.value)


def test_end_to_end_case3_realistic_rates_through_udp(tmp_path):
    """sitl-stub (case 3, GPS 10 Hz, motors 50 Hz) -> companion run -> a plain pymavlink listener."""
    from importlib import resources

    sc_text = (resources.files("sitl_stub") / "scenarios" / "case3.toml").read_text()
    sc_text = sc_text.replace("rate_hz = 200.0\npos_noise_m", "rate_hz = 10.0\npos_noise_m")
    sc_text = sc_text.replace('[sensors.motors]\nrate_hz = 200.0', '[sensors.motors]\nrate_hz = 50.0')
    scenario = tmp_path / "case3-realistic.toml"
    scenario.write_text(sc_text)
    cfg = tmp_path / "service.toml"
    cfg.write_text('[estimator]\ngps_pos_noise_m = 0.1\ngps_alt_noise_m = 0.1\nfusion_horizon_s = 0.02\n'
                   '[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n' + EXACT_CALIBRATION_TOML)
    p_vehicle, p_ground = free_port(), free_port()
    listener = udp_listener(p_ground)
    service = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                                f"udpin:127.0.0.1:{p_vehicle}", "--log-dir", str(tmp_path / "logs"), "--out",
                                f"udpout:127.0.0.1:{p_ground}"], env=ENV, stderr=subprocess.PIPE, text=True)
    wait_udp_bound(p_vehicle, service)
    truth = tmp_path / "truth.mcap"
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{p_vehicle}",
                             "--config", str(scenario), "--speed", "2", "--truth", str(truth)], env=ENV,
                            stderr=subprocess.PIPE, text=True)
    got = []
    t_end = time.monotonic() + 40
    while time.monotonic() < t_end and (sitl.poll() is None or len(got) == 0):
        m = listener.recv_match(type="WIND_COV", blocking=True, timeout=1.0)
        if m is not None:
            got.append((time.monotonic(), m))
    sitl.wait(timeout=30)
    sitl_err = sitl.stderr.read()
    time.sleep(0.5)
    service.send_signal(signal.SIGTERM)
    service.wait(timeout=20)
    assert service.returncode == 0, service.stderr.read()[-3000:]

    # WIND_COV at 10 Hz of wall time, within 5%, over the middle of the flight
    t = np.array([g[0] for g in got])
    mid = (t > t[0] + 1.0) & (t < t[-1] - 1.0)
    rate = (mid.sum() - 1) / (t[mid][-1] - t[mid][0])
    assert rate == pytest.approx(10.0, rel=0.05)
    # nothing valid before the judge's NIS window has filled; a second after that, all of it
    fill_s = ValidityConfig().nis_min_span_s
    valid = [m for _, m in got if math.isfinite(m.wind_x)]
    assert valid and min(m.time_usec for m in valid) >= (fill_s - 0.1) * 1e6
    late = [m for _, m in got if m.time_usec > (fill_s + 1.5) * 1e6]
    # (a fix the filter gates takes the validity for the 2 s return delay: 55 of 58 on a loaded CI run)
    assert sum(math.isfinite(m.wind_x) for m in late) >= 0.85 * len(late)
    for m in valid:  # the vertical is not claimed: the thrust from the outputs does not separate it
        assert m.horiz_accuracy > 0 and m.vert_accuracy == 0 and math.isnan(m.wind_z) and 400 < m.wind_alt < 600
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    res = score(logs, truth)
    # absolute bounds, measured x 1.25: 0.254 / 0.268 m/s where claimed (companion demo --scenario case3
    # --speed 2, this session; sessions before 0.257-0.269 / 0.313-0.323 over all three axes)
    assert np.all(np.array(res["rmse"][:2]) <= [0.34, 0.40]), res
    assert res["valid_vertical"] == 0, res
    logged = truth_figures(FlightLog.read([str(p) for p in logs]), truth_series(str(truth)))
    assert logged["rmse"][2] <= 0.71, logged["rmse"]  # the vertical, every step (measured 0.52-0.57)
    assert np.all(np.array(res["rmse"][:2]) <= PAPER_UKF_CASE3[:2]), res

    # after SIGTERM the MCAP is complete: every frame the SITL sent was received and logged
    sent = sum(int(n) for n in __import__("re").findall(r"(?:HIGHRES_IMU|GPS_RAW_INT|SERVO_OUTPUT_RAW|"
                                                         r"ATTITUDE_QUATERNION|HEARTBEAT) (\d+)", sitl_err))
    logged = sum(1 for _ in read_messages(str(logs[0]), ("/mavlink/in",)))
    acks = sum(1 for line in sitl_err.splitlines() if "COMMAND_ACK" in line)
    assert sent > 4500 and logged >= sent - acks, (sent, logged)
    topics = {t for t, _, _ in read_messages(str(logs[0]))}
    assert {"/mavlink/in", "/mavlink/out", "/imu", "/gps", "/motors", "/wind", "/estimator", "/health"} <= topics
    # the SITL sends no landed state and is armed with its rotors carrying it: in the air (service.phase)
    assert "in air" in {p["phase"] for _, _, p in read_messages(str(logs[0]), ("/health",))}


def test_recover_a_log_cut_short(tmp_path):
    svc = WindService(calibrated_config(), str(tmp_path / "logs"))
    for d in recorded_datagrams(3.0):
        svc.on_bytes(d)
    time.sleep(1.5)  # the logbook flushes every second
    path = svc.log.files[0]
    size = path.stat().st_size
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: size])  # a copy taken while the writer still runs: no footer
    svc.log.close()
    res = recover(str(cut))
    assert res["messages"] > 1000
    n = sum(1 for _ in read_messages(res["path"]))
    assert n == res["messages"]
    full = sum(1 for _ in read_messages(str(path)))
    assert res["messages"] >= 0.5 * full
    json.dumps(res)


def _sitl_and_service(tmp_path, service_connect, sitl_connect, duration="6", speed="2", extra=()):
    """sitl-stub (case 3) and companion run, the service told the SITL's own airframe and Delta1 as a perfect
    calibration gives them (without it the wind's sigma carries a prior's uncertainty and nothing is valid)."""
    cfg = tmp_path / "exact.toml"
    cfg.write_text("[airframe.disturbance]\nforce_ned_n = [0.5, 0.8, -1.0]\n" + EXACT_CALIBRATION_TOML)
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg), "--connect",
                            service_connect, "--log-dir", str(tmp_path / "logs"), *extra], env=ENV,
                           stderr=subprocess.PIPE, text=True)
    wait_listening(service_connect, svc)
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", sitl_connect, "--scenario", "case3",
                             "--duration", duration, "--speed", speed], env=ENV, stderr=subprocess.PIPE, text=True)
    return svc, sitl


def test_after_sigkill_the_log_up_to_the_last_second_reads_back(tmp_path):
    p = free_port()
    svc, sitl = _sitl_and_service(tmp_path, f"udpin:127.0.0.1:{p}", f"udpout:127.0.0.1:{p}", duration="8", speed="1")
    time.sleep(5.0)
    t_kill = time.time_ns()
    svc.send_signal(signal.SIGKILL)
    svc.wait(timeout=10)
    sitl.kill()
    sitl.wait(timeout=10)
    log = sorted((tmp_path / "logs").glob("*.mcap"))[0]
    res = recover(str(log))
    assert res["messages"] > 1000, res
    times = [t for _, t, _ in read_messages(res["path"])]
    # chunks are flushed every second: what was logged up to about a second before the kill is there
    assert (t_kill - max(times)) / 1e9 < 2.0
    assert {"/mavlink/in", "/imu", "/wind"} <= {t for t, _, _ in read_messages(res["path"])}


def _wind_cov_through(listener, sitl, seconds=25):
    got = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end and (sitl.poll() is None or not got):
        m = listener.recv_match(type="WIND_COV", blocking=True, timeout=1.0)
        if m is not None:
            got.append(m)
    return got


@pytest.mark.skipif(not have_mavproxy(), reason=f"MAVProxy is not installed ({INSTALL_COMMAND})")
def test_service_behind_mavproxy_router(tmp_path):
    """sitl-stub -> MAVProxy -> companion run; MAVProxy also carries WIND_COV back out to a listener."""
    a, b, c = free_port(), free_port(), free_port()
    router = subprocess.Popen(["mavproxy.py", "--master", f"udpin:127.0.0.1:{a}", "--out", f"udpout:127.0.0.1:{b}",
                               "--out", f"udpout:127.0.0.1:{c}", *MAVPROXY_ROUTER], env={**ENV, "HOME": str(tmp_path)},
                              cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    listener = udp_listener(c)
    wait_forwarding(a, listener, router)
    svc, sitl = _sitl_and_service(tmp_path, f"udpin:127.0.0.1:{b}", f"udpout:127.0.0.1:{a}", duration="8",
                                  extra=("--out", f"udpout:127.0.0.1:{c}"))
    got = _wind_cov_through(listener, sitl)
    sitl.wait(timeout=30)
    svc.send_signal(signal.SIGTERM)
    svc.wait(timeout=20)
    router.terminate()
    router.wait(timeout=10)
    valid = [m for m in got if math.isfinite(m.wind_x)]
    assert len(got) > 20 and len(valid) > 5, (len(got), len(valid))


def test_service_over_a_pty_serial_link(tmp_path):
    """sitl-stub on one end of a pty pair, the service on the other (a relay joins the two masters)."""
    import pty
    import select
    import threading

    m1, s1 = pty.openpty()
    m2, s2 = pty.openpty()
    for fd in (m1, m2):
        __import__("tty").setraw(fd)
    stop = threading.Event()

    def relay():
        while not stop.is_set():
            r, _, _ = select.select([m1, m2], [], [], 0.1)
            for fd in r:
                try:
                    data = os.read(fd, 65536)
                except OSError:
                    continue
                os.write(m2 if fd == m1 else m1, data)

    th = threading.Thread(target=relay, daemon=True)
    th.start()
    svc, sitl = _sitl_and_service(tmp_path, f"{os.ttyname(s2)}:921600", f"{os.ttyname(s1)}:921600", duration="6")
    sitl.wait(timeout=40)
    time.sleep(0.5)
    svc.send_signal(signal.SIGTERM)
    svc.wait(timeout=20)
    stop.set()
    th.join(timeout=2)
    err = svc.stderr.read()
    assert "estimator started" in err, err[-2000:]
    log = sorted((tmp_path / "logs").glob("*.mcap"))[0]
    wind = [p for _, _, p in read_messages(str(log), ("/wind",))]
    assert len(wind) > 500 and any(w["valid"] for w in wind)


def test_shipped_example_configs_load():
    from importlib import resources

    from companion.service.config import DEFAULT_CONFIG_TOML, load_config

    for name in ("sitl.toml", "px4-quad.toml"):
        cfg = load_config(str(resources.files("companion") / "data" / name))
        assert cfg.estimator.name == "ukf"
    printed, default = config_from_table(parse_toml(DEFAULT_CONFIG_TOML)), config_from_table({})
    for section in ("link", "estimator", "output", "logging"):
        assert getattr(printed, section) == getattr(default, section)  # the printed defaults are the defaults
    np.testing.assert_array_equal(printed.airframe.drag_quadratic_m2, default.airframe.drag_quadratic_m2)
    assert printed.airframe.motors == default.airframe.motors


def test_with_the_motor_stream_gone_the_held_thrust_ages_and_the_vertical_wind_is_not_vouched_for(tmp_path):
    """The service tells the filter how old the held thrust is: with SERVO_OUTPUT_RAW gone the vertical
    wind's sigma grows (the filter no longer believes the thrust), the accelerometer is still fused, and
    the wind is not trusted."""
    svc = WindService(calibrated_config(), str(tmp_path))
    imu_frames = 0
    sigma_d = {}
    for d in recorded_datagrams(13.0):
        msgid = int.from_bytes(d[7:10], "little") if d[0] == 0xFD else -1
        imu_frames += msgid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
        t = imu_frames / 200.0
        if msgid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW and t > 10.0:
            continue  # the motor stream is gone after 10 s (the judge's window has filled by then)
        svc.on_bytes(d)
        if svc.estimator is not None and msgid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU and imu_frames in (2000, 2600):
            sigma_d[imu_frames] = math.sqrt(svc.estimator.wind_cov[2, 2])
            if imu_frames == 2000:
                assert svc.wind_trusted()
    assert sigma_d[2600] > 3.0 * sigma_d[2000], sigma_d
    # the accelerometer is still fused (it carries the velocity); a filter that took the held thrust for
    # a fresh one would find the samples inconsistent with it and gate them out (hundreds here)
    assert svc.estimator.counters["accel_gate"] < 10, dict(svc.estimator.counters)
    assert not svc.wind_trusted()
    svc.log.close()


def test_an_estimator_reset_is_told_as_an_event(tmp_path):
    """The contract promises STATUSTEXT on a reset: the flight's estimator says each one, with its reason,
    once (an event is printed, logged on /events, and sent as STATUSTEXT where there is a link)."""
    from companion.logs.scan import topic_messages
    from companion.service.app import WindService

    clock = [0]
    svc = WindService(ServiceConfig(), log_file=str(tmp_path / "out.mcap"), clock_ns=lambda: clock[0])
    frames = list(topic_messages(str(Path(__file__).with_name("data") / "replay-case3.mcap"), "/mavlink/in"))
    for log_ns, data in frames[:1500]:
        clock[0] = log_ns
        svc.on_bytes(data)
    assert svc.estimator is not None and not any("reset" in e for e in svc.events)
    svc.estimator.reset("divergence")
    for log_ns, data in frames[1500:1600]:
        clock[0] = log_ns
        svc.on_bytes(data)
    told = [e for e in svc.events if e.startswith("estimator reset")]
    assert len(told) == 1 and "(divergence)" in told[0] and "1 reset(s)" in told[0], svc.events
    svc.log.close()
    logged = [p["text"] for _, _, p in read_messages(str(tmp_path / "out.mcap"), ("/events",))]
    assert told[0] in logged


def test_the_vehicles_first_heartbeat_is_answered_at_once(tmp_path):
    """Issue 25, point 16: the service's first HEARTBEAT reached the vehicle on the next 1 Hz tick (1.4-1.8 s
    after start); a link that listens learns its peer only from the vehicle's frames. It answers the frame
    that makes the vehicle known, before any stream request."""
    svc = WindService(calibrated_config(), str(tmp_path))
    sent = []
    svc.outputs.links = [type("Link", (), {"send": lambda self, b: sent.append(b)})()]
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    svc.on_bytes(bytes(vehicle.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                mavlink.MAV_STATE_STANDBY).pack(vehicle)))
    parser = mavlink.MAVLink(None)
    kinds = [m.get_type() for b in sent for m in parser.parse_buffer(b) or []]
    assert kinds and kinds[0] == "HEARTBEAT", kinds
    svc.log.close()
