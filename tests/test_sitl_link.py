"""sitl-stub on a real MAVLink link, driven by a plain pymavlink peer (issue 5)."""

import json
import os
import re
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from extras import INSTALL_COMMAND, MAVPROXY_ROUTER, have_mavproxy  # noqa: E402

os.environ.setdefault("MAVLINK20", "1")
from _peer import free_port, udp_drops, udp_listener, wait_forwarding  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from companion.link.framing import FrameParser  # noqa: E402
from companion.model.geo import GeoReference  # noqa: E402
from sitl_stub.scenario import DEFAULT_HOME  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), "MAVLINK20": "1"}


def start_sitl(connect, *args):
    return subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", connect, *args], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def collect(conn, until_quiet_s=1.5, max_s=60.0, on_message=None, first_within_s=30.0):
    """Every message until the link has been quiet for until_quiet_s; with its wall arrival time. The first
    may take up to first_within_s (the SITL's start-up, slow on a loaded machine)."""
    out = []
    t_end = time.monotonic() + max_s
    while time.monotonic() < t_end:
        m = conn.recv_match(blocking=True, timeout=until_quiet_s if out else first_within_s)
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            continue
        out.append((time.monotonic(), m))
        if on_message:
            on_message(m)
    return out


SO_TIMESTAMPNS = 35  # Linux's socket option (and its control message's type): the kernel's receive time of a datagram


def stamped_listener(port: int) -> socket.socket:
    """A UDP socket on ``port`` whose datagrams carry the kernel's receive time, with a 4 MB receive buffer."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.bind(("127.0.0.1", port))
    return sock


def collect_stamped(sock, until_quiet_s=1.5, max_s=60.0, first_within_s=30.0):
    """collect() on a stamped_listener: each message with the time its datagram reached the socket, so that a
    reader slowed by a loaded machine (the datagrams wait in the buffer) does not stretch the pace it measures."""
    parser = FrameParser()
    out = []
    t_end = time.monotonic() + max_s
    while time.monotonic() < t_end:
        sock.settimeout(until_quiet_s if out else first_within_s)
        try:
            data, ancillary, _, _ = sock.recvmsg(65535, 64)
        except TimeoutError:
            break
        stamp = next(struct.unpack("qq", d[:16]) for level, kind, d in ancillary
                     if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS)
        t = stamp[0] + stamp[1] * 1e-9
        out += [(t, m) for m in parser.feed(data) if m.get_type() != "BAD_DATA"]
    return out


def read_truth(path):
    topics = {}
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            topics.setdefault(channel.topic, []).append(json.loads(message.data))
    return topics


def by_type(msgs, name):
    return [(t, m) for t, m in msgs if m.get_type() == name]


def sitl_max_lag_s(stderr: str) -> float:
    """The most the SITL fell behind its schedule, as it reports it at the end."""
    m = re.search(r"late steps \(max lag ([\d.]+) ms\)", stderr)
    assert m, stderr[-2000:]
    return float(m.group(1)) * 1e-3


def check_rates(msgs, speed, tol=0.05, max_lag_s=0.0):
    """Rates per vehicle second (from the IMU clock) and pacing against the wall clock. A SITL that fell
    behind by more than ``tol`` of the flight's wall time (a loaded machine) says so (``max_lag_s``); its
    pace is then only held to never exceed ``speed``."""
    imu = by_type(msgs, "HIGHRES_IMU")
    vt = (imu[-1][1].time_usec - imu[0][1].time_usec) * 1e-6
    wall = imu[-1][0] - imu[0][0]
    if max_lag_s > tol * wall:
        print(f"the SITL fell {max_lag_s:.2f} s behind over {wall:.1f} s: pace {vt / wall:.2f}x of {speed:g}x")
        assert vt / wall <= speed * (1 + tol), (vt, wall)
    else:
        assert vt / wall == pytest.approx(speed, rel=tol), (vt, wall, max_lag_s)
    expected = {"HIGHRES_IMU": 200.0, "GPS_RAW_INT": 200.0, "SERVO_OUTPUT_RAW": 200.0, "ATTITUDE_QUATERNION": 50.0,
                "HEARTBEAT": 1.0}
    for name, rate in expected.items():
        n = len(by_type(msgs, name))
        # over the IMU's span, +/- one message at each end
        assert abs(n - rate * vt) <= tol * rate * vt + 1.5, (name, n, rate * vt)


@pytest.fixture(scope="module")
def realtime_flight(tmp_path_factory):
    truth = tmp_path_factory.mktemp("sitl") / "truth.mcap"
    port = free_port()
    sock = stamped_listener(port)
    proc = start_sitl(f"udpout:127.0.0.1:{port}", "--scenario", "case3", "--duration", "10.5", "--speed", "1",
                      "--truth", str(truth), "--seed", "3")
    msgs = collect_stamped(sock)
    _, err = proc.communicate(timeout=30)
    sock.close()
    proc.max_lag_s = sitl_max_lag_s(err)
    return msgs, read_truth(truth), proc


def test_rates_at_realtime(realtime_flight):
    msgs, _, proc = realtime_flight
    assert proc.returncode == 0
    check_rates(msgs, 1.0, max_lag_s=proc.max_lag_s)


def test_rates_at_five_times_realtime(tmp_path):
    port = free_port()
    sock = stamped_listener(port)
    proc = start_sitl(f"udpout:127.0.0.1:{port}", "--scenario", "case1", "--duration", "30.5", "--speed", "5")
    msgs = collect_stamped(sock)
    _, err = proc.communicate(timeout=30)
    sock.close()
    check_rates(msgs, 5.0, max_lag_s=sitl_max_lag_s(err))


def test_decoded_messages_match_the_truth_file(realtime_flight):
    msgs, truth, _ = realtime_flight
    imu_truth = {r["boot_us"]: r for r in truth["/truth/imu"]}
    imu = by_type(msgs, "HIGHRES_IMU")
    assert len(imu) > 2000 and all(m.fields_updated & 0x3F == 0x3F for _, m in imu)
    for _, m in imu:
        r = imu_truth[m.time_usec]
        np.testing.assert_allclose([m.xacc, m.yacc, m.zacc], r["accel_body"], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose([m.xgyro, m.ygyro, m.zgyro], r["gyro_body"], rtol=1e-6, atol=1e-7)
    gps_truth = {r["boot_us"]: r for r in truth["/truth/gps"]}
    home = GeoReference(DEFAULT_HOME.lat_deg, DEFAULT_HOME.lon_deg, DEFAULT_HOME.alt_m)
    gps = by_type(msgs, "GPS_RAW_INT")
    assert len(gps) > 1900
    for _, m in gps:
        r = gps_truth[m.time_usec]
        assert m.fix_type == 3
        assert m.lat == round(r["lat_deg"] * 1e7) and m.lon == round(r["lon_deg"] * 1e7)
        assert m.alt == round(r["alt_m"] * 1000)
        # and the position decodes back to the NED the SITL generated, within the 1e-7 deg quantum
        n, e, d = home.to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
        np.testing.assert_allclose([n, e, d], r["pos_ned"], atol=0.012)
        assert m.vel == round(np.hypot(*r["vel_ned"][:2]) * 100)
    motors_truth = {r["boot_us"] & 0xFFFFFFFF: r for r in truth["/truth/motors"]}
    servo = by_type(msgs, "SERVO_OUTPUT_RAW")
    assert len(servo) > 1900
    for _, m in servo:
        r = motors_truth[m.time_usec]
        assert [m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw] == [int(p) for p in r["pwm_us"]]
    # the truth is never on the link: only the contract's messages arrive, and the vehicle's own estimate of
    # its velocity (LOCAL_POSITION_NED, as PX4 streams it: truth plus the estimate's error, not the truth)
    assert {m.get_type() for _, m in msgs} <= {"HEARTBEAT", "HIGHRES_IMU", "GPS_RAW_INT", "SERVO_OUTPUT_RAW",
                                               "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"}
    state_truth = {r["boot_us"] // 1000: r for r in truth["/truth/state"]}
    local = by_type(msgs, "LOCAL_POSITION_NED")
    assert len(local) > 90
    diffs = np.array([[m.vx, m.vy, m.vz] for _, m in local]) - \
        np.array([state_truth[m.time_boot_ms]["vel_ned"] for _, m in local])
    assert 0.0 < np.abs(diffs).max() < 0.15
    hb = by_type(msgs, "HEARTBEAT")[0][1]
    assert hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_set_message_interval_changes_a_rate_and_is_acknowledged():
    port = free_port()
    conn = udp_listener(port, source_system=255, source_component=191)
    proc = start_sitl(f"udpout:127.0.0.1:{port}", "--scenario", "case3", "--duration", "8", "--speed", "2")
    sent = {"done": False}

    def on_message(m):
        if not sent["done"] and m.get_type() == "HEARTBEAT":
            conn.mav.command_long_send(1, 1, mutil.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       mutil.MAVLINK_MSG_ID_HIGHRES_IMU, 20000, 0, 0, 0, 0, 0)
            conn.mav.command_long_send(1, 1, mutil.MAV_CMD_REQUEST_MESSAGE, 0,
                                       mutil.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)
            conn.mav.command_long_send(1, 1, mutil.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 99999, 1000, 0, 0, 0, 0, 0)
            conn.mav.command_long_send(1, 1, mutil.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
            conn.mav.named_value_float_send(0, b"junk", 1.0)  # not understood: ignored
            sent["done"] = True

    mutil = mavutil.mavlink
    msgs = collect(conn, on_message=on_message)
    proc.wait(timeout=30)
    acks = [m for _, m in by_type(msgs, "COMMAND_ACK")]
    results = {(a.command, a.result) for a in acks}
    assert (mutil.MAV_CMD_SET_MESSAGE_INTERVAL, mutil.MAV_RESULT_ACCEPTED) in results
    assert (mutil.MAV_CMD_SET_MESSAGE_INTERVAL, mutil.MAV_RESULT_DENIED) in results  # unknown message id
    assert (mutil.MAV_CMD_REQUEST_MESSAGE, mutil.MAV_RESULT_ACCEPTED) in results
    assert (mutil.MAV_CMD_COMPONENT_ARM_DISARM, mutil.MAV_RESULT_UNSUPPORTED) in results
    assert all(a.target_system == 255 and a.target_component == 191 for a in acks)
    # after the change the IMU streams at 50 Hz of vehicle time
    t_ack = next(t for t, m in msgs if m.get_type() == "COMMAND_ACK")
    after = [m for t, m in by_type(msgs, "HIGHRES_IMU") if t > t_ack + 0.2]
    vt = (after[-1].time_usec - after[0].time_usec) * 1e-6
    assert (len(after) - 1) / vt == pytest.approx(50.0, rel=0.05)
    assert proc.poll() == 0


def test_faults_reboot_gps_loss_and_corruption():
    port = free_port()
    conn = udp_listener(port)
    proc = start_sitl(f"udpout:127.0.0.1:{port}", "--scenario", "case2", "--duration", "6", "--speed", "4",
                      "--fault", "reboot:start_s=3", "--fault", "gps_fix_loss:start_s=1,duration_s=1",
                      "--fault", "drop_stream:message=SERVO_OUTPUT_RAW,start_s=4,duration_s=1",
                      "--fault", "corrupt:rate=0.001,start_s=5")
    msgs = collect(conn)
    proc.wait(timeout=30)
    imu_t = [m.time_usec for _, m in by_type(msgs, "HIGHRES_IMU")]
    jumps = [b - a for a, b in zip(imu_t, imu_t[1:], strict=False) if b < a]
    assert len(jumps) == 1  # the reboot: the clock went back once, to near 0
    restart = imu_t[imu_t.index(min(t for t in imu_t[len(imu_t) // 3:]))]
    assert restart < 20000
    fix = [m.fix_type for _, m in by_type(msgs, "GPS_RAW_INT")]
    assert fix.count(1) == pytest.approx(200, abs=3) and fix.count(3) > 600
    # no servo output during vehicle time [4, 5) s, i.e. boot time [1, 2) s after the reboot at 3 s
    types = [m.get_type() for _, m in msgs]
    first_after = next(i for i, (_, m) in enumerate(msgs) if m.get_type() == "HIGHRES_IMU" and m.time_usec < 20000
                       and i > len(msgs) // 4)
    servo_after = [m.time_usec for _, m in msgs[first_after:] if m.get_type() == "SERVO_OUTPUT_RAW"]
    assert servo_after and not [t for t in servo_after if 1.0e6 + 5000 < t < 2.0e6 - 5000]
    assert types.count("SERVO_OUTPUT_RAW") > 900
    # corruption from t = 5 s: the parser saw bad frames (pymavlink counts them)
    assert conn.mav.total_receive_errors > 0


def test_serial_over_a_pty_pair():
    import pty
    import tty

    master, slave = pty.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    proc = start_sitl(f"{path}:115200", "--scenario", "case3", "--duration", "3", "--speed", "1")
    parser = mavutil.mavlink.MAVLink(None)
    parser.robust_parsing = True
    got = {}
    t_end = time.monotonic() + 15
    os.set_blocking(master, False)
    while time.monotonic() < t_end and proc.poll() is None or time.monotonic() < t_end and not got:
        try:
            data = os.read(master, 4096)
        except BlockingIOError:
            time.sleep(0.01)
            continue
        except OSError:
            break
        for m in parser.parse_buffer(data) or []:
            got[m.get_type()] = got.get(m.get_type(), 0) + 1
    proc.wait(timeout=15)
    os.close(master)
    os.close(slave)
    assert got.get("HIGHRES_IMU", 0) > 500 and got.get("GPS_RAW_INT", 0) > 500 and got.get("HEARTBEAT", 0) >= 2


@pytest.mark.skipif(not have_mavproxy(), reason=f"MAVProxy is not installed ({INSTALL_COMMAND})")
def test_stream_arrives_intact_through_mavproxy(tmp_path):
    truth = tmp_path / "truth.mcap"
    a, b = free_port(), free_port()
    conn = udp_listener(b)
    router = subprocess.Popen(["mavproxy.py", "--master", f"udpin:127.0.0.1:{a}", "--out", f"udpout:127.0.0.1:{b}",
                               *MAVPROXY_ROUTER],
                              env={**ENV, "HOME": str(tmp_path)}, cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    print(f"MAVProxy forwarding after {wait_forwarding(a, conn, router):.1f} s")  # before the SITL sends
    proc = start_sitl(f"udpout:127.0.0.1:{a}", "--scenario", "case3", "--duration", "5", "--speed", "1",
                      "--truth", str(truth))
    msgs = collect(conn, until_quiet_s=2.5)
    proc.wait(timeout=30)
    # what the kernel dropped because a reader fell behind: MAVProxy (a Python loop of its own), and us
    router_drops, our_drops = udp_drops(a), udp_drops(b)
    router.terminate()
    router.wait(timeout=10)
    t = read_truth(truth)
    imu_truth = {r["boot_us"]: r for r in t["/truth/imu"]}
    imu = by_type(msgs, "HIGHRES_IMU")
    lost = len(imu_truth) - len(imu) + len(t["/truth/gps"]) - len(by_type(msgs, "GPS_RAW_INT"))
    print(f"through MAVProxy: {len(imu)} of {len(imu_truth)} IMU frames; {lost} IMU and GPS frames lost; the "
          f"kernel dropped {router_drops} datagrams at MAVProxy's socket, {our_drops} at ours")
    assert our_drops == 0
    # loopback UDP through a router: nothing lost but what the kernel says the router could not take in
    # (none on an idle machine; a loaded one starves MAVProxy)
    assert lost <= router_drops + 0.02 * (len(imu_truth) + len(t["/truth/gps"])), (lost, router_drops)
    assert len(imu) >= 0.5 * len(imu_truth)
    for _, m in imu:
        np.testing.assert_allclose([m.xacc, m.yacc, m.zacc], imu_truth[m.time_usec]["accel_body"], rtol=1e-6, atol=1e-6)
