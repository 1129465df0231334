"""MAVLink 2 signing: the key file, verification before a timestamp is trusted, and the service end to end."""

import os
import struct
import subprocess
import sys

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.config_tables import ConfigError  # noqa: E402
from companion.link.ingest import FrameParser  # noqa: E402
from companion.link.signing import (  # noqa: E402
    SignatureVerifier,
    enable_outgoing,
    key_from_passphrase,
    load_key,
    signing_timestamp,
    write_key,
)
from companion.service.config import ServiceConfig, load_config  # noqa: E402

KEY = key_from_passphrase("correct horse battery staple")
NOW_S = 1_765_000_000.0  # a fixed wall clock for the verifier (2025)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sender(key=KEY, sysid=1, unix_s=NOW_S):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        enable_outgoing(mav, key, unix_s=unix_s)
    return mav


def imu(mav, t_us):
    return bytes(mavlink.MAVLink_highres_imu_message(t_us, 0.0, 0.0, -9.81, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F,
                                                     0).pack(mav))


def forged(genuine: bytes, timestamp: int) -> bytes:
    """A copy of a genuine frame with another timestamp and a made-up signature (no key needed)."""
    return genuine[:-12] + struct.pack("<Q", timestamp)[:6] + b"\x00" * 6


def test_key_file_must_be_32_bytes_and_private(tmp_path):
    good = tmp_path / "good.key"
    write_key(good, KEY)
    assert (good.stat().st_mode & 0o777) == 0o600
    assert load_key(good) == KEY
    loose = tmp_path / "loose.key"
    loose.write_bytes(KEY)
    loose.chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        load_key(loose)
    short = tmp_path / "short.key"
    write_key(tmp_path / "tmp.key", KEY)
    short.write_bytes(KEY[:16])
    short.chmod(0o600)
    with pytest.raises(ConfigError, match="32 bytes"):
        load_key(short)
    with pytest.raises(ConfigError, match="cannot read"):
        load_key(tmp_path / "missing.key")
    # the config loader refuses the same files, naming the file
    cfg = tmp_path / "svc.toml"
    cfg.write_text(f'[link]\nsigning_key_file = "{loose}"\n')
    with pytest.raises(ConfigError, match="svc.toml.*chmod 600"):
        load_config(cfg)


def test_verifier_accepts_signed_frames_and_counts_each_kind_of_refusal():
    v = SignatureVerifier(KEY, clock_s=lambda: NOW_S)
    mav = sender()
    a, b = imu(mav, 1000), imu(mav, 2000)
    assert v.check(a, 1, 1) is None and v.check(b, 1, 1) is None
    assert v.check(a, 1, 1) == "replayed_timestamp"  # a recorded frame sent again
    assert v.check(imu(sender(key=None), 3000), 1, 1) == "unsigned"
    assert v.check(imu(sender(key=key_from_passphrase("wrong")), 4000), 1, 1) == "bad_signature"
    tampered = bytearray(imu(mav, 5000))
    tampered[12] ^= 0x01  # one payload bit
    assert v.check(bytes(tampered), 1, 1) == "bad_signature"
    old = imu(sender(sysid=2, unix_s=NOW_S - 3600), 6000)  # a new stream, an hour old: a replayed recording
    assert v.check(old, 2, 1) == "stale_timestamp"


def test_a_forged_frame_with_a_huge_timestamp_changes_nothing():
    mav = sender()
    first = imu(mav, 1000)
    huge = signing_timestamp(NOW_S) + 10**12  # decades ahead
    attack = forged(imu(mav, 2000), huge)
    later = imu(mav, 3000)

    ours = SignatureVerifier(KEY, clock_s=lambda: NOW_S)
    assert ours.check(first, 1, 1) is None
    assert ours.check(attack, 1, 1) == "bad_signature"
    assert ours.check(later, 1, 1) is None  # the genuine stream goes on
    assert max(ours.streams.values()) < huge

    # pymavlink's own check records the forged timestamp before it checks the signature: the same
    # three frames lock the genuine stream out (why the service does not use it)
    theirs = mavlink.MAVLink(None)
    theirs.signing.secret_key = KEY
    theirs.signing.timestamp = signing_timestamp(NOW_S)
    assert theirs.check_signature(bytearray(first), 1, 1)
    assert not theirs.check_signature(bytearray(attack), 1, 1)
    assert not theirs.check_signature(bytearray(later), 1, 1)


def _service(tmp_path, clock):
    from dataclasses import replace

    from companion.service.app import WindService

    key_file = tmp_path / "mavlink.key"
    write_key(key_file, KEY)
    cfg = ServiceConfig()
    cfg = replace(cfg, link=replace(cfg.link, signing_key_file=str(key_file)))
    return WindService(cfg, log_file=str(tmp_path / "log.mcap"), clock_ns=lambda: clock[0])


def test_service_acts_only_on_verified_frames_and_signs_what_it_sends(tmp_path):
    clock = [int(NOW_S * 1e9)]
    svc = _service(tmp_path, clock)
    vehicle = sender()
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
    svc.on_bytes(bytes(mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3).pack(sender(key=None))))
    assert svc.ingest.sysid == 0 and svc.ingest.rejections["unsigned"] == 1  # an unsigned vehicle is not learnt
    svc.on_bytes(bytes(hb.pack(vehicle)))
    assert svc.ingest.sysid == 1
    for k in range(5):
        svc.on_bytes(imu(vehicle, 10_000 + 5000 * k))
    huge = signing_timestamp(NOW_S) + 10**12
    svc.on_bytes(forged(imu(vehicle, 40_000), huge))
    for k in range(5):
        svc.on_bytes(imu(vehicle, 50_000 + 5000 * k))
    svc.on_bytes(imu(sender(key=None), 80_000))
    assert svc.ingest.accepted["HIGHRES_IMU"] == 10  # the forgery stopped nothing after it
    assert svc.ingest.rejections["bad_signature"] == 1 and svc.ingest.rejections["unsigned"] == 2
    # what the service sends is signed with the same key (the vehicle can verify it)
    svc.send(svc.outputs.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                              0, 0, 3))
    svc.log.close()
    from companion.logs.reader import read_messages

    out = [raw for _, _, raw in read_messages(str(tmp_path / "log.mcap"), ("/mavlink/out",))]
    vehicle_side = SignatureVerifier(KEY, clock_s=lambda: NOW_S)
    parsed = [m for raw in out for m in FrameParser().feed(raw)]
    assert out and all(vehicle_side.check(raw, m.get_srcSystem(), m.get_srcComponent()) is None
                       for raw, m in zip(out, parsed, strict=True))
    n_in = sum(1 for _ in read_messages(str(tmp_path / "log.mcap"), ("/mavlink/in",)))
    assert n_in == 14  # every frame is logged, refused or not


def test_keygen_writes_a_private_key_the_config_accepts(tmp_path):
    out = tmp_path / "k.key"
    env = {**os.environ, "PYTHONPATH": ROOT}
    done = subprocess.run([sys.executable, "-m", "companion", "signing", "keygen", "--out", str(out)], env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert len(load_key(out)) == 32
    again = subprocess.run([sys.executable, "-m", "companion", "signing", "keygen", "--out", str(out)], env=env,
                           capture_output=True, text=True)
    assert again.returncode == 2 and "not overwritten" in again.stderr


def test_commands_from_the_link_are_not_acted_on(tmp_path):
    """The service needs no command from the link: a COMMAND_LONG, even a reboot from the vehicle's own
    sysid and correctly signed, changes nothing."""
    clock = [int(NOW_S * 1e9)]
    svc = _service(tmp_path, clock)
    vehicle = sender()
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
    svc.on_bytes(bytes(hb.pack(vehicle)))
    before = (svc.status, dict(svc.ingest.accepted), list(svc.events))
    for cmd in (mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                mavlink.MAV_CMD_COMPONENT_ARM_DISARM):
        svc.on_bytes(bytes(mavlink.MAVLink_command_long_message(1, 191, cmd, 0, 1, 0, 0, 0, 0, 0, 0).pack(vehicle)))
    assert (svc.status, dict(svc.ingest.accepted), list(svc.events)) == before
    svc.log.close()


def test_the_services_signing_timestamp_follows_the_clock_so_a_rebooted_autopilot_takes_it():
    """Issue 25, point 6: pymavlink adds one per frame to the outgoing timestamp; an hour later it was an hour
    behind, and an autopilot that rebooted (a new stream: accepted within a minute of its own time) dropped
    every signed frame from us. The service's sender brings it up to its clock before each frame."""
    from companion.service.config import OutputConfig
    from companion.service.outputs import Outputs

    clock = [int(NOW_S * 1e9)]
    out = Outputs(OutputConfig(), 1, lambda *a: None, lambda: clock[0])
    enable_outgoing(out.mav, KEY, unix_s=NOW_S)
    sent = []
    out.links.append(type("Link", (), {"send": lambda self, b: sent.append(b)})())
    out.send(out.mav.heartbeat_encode(18, 8, 0, 0, 0))
    clock[0] += int(3600e9)  # an hour of a few frames a second would add only ~10^4 ticks
    out.send(out.mav.heartbeat_encode(18, 8, 0, 0, 0))
    stamps = [int.from_bytes(b[-12:-6], "little") for b in sent]
    assert stamps[1] >= signing_timestamp(NOW_S + 3600.0) > stamps[0]
    rebooted = SignatureVerifier(KEY, clock_s=lambda: NOW_S + 3600.0)  # the autopilot, a new stream
    assert rebooted.check(sent[1], 1, 191) is None
    clock[0] -= int(10e9)  # the clock stepped back: the timestamp still only grows
    out.send(out.mav.heartbeat_encode(18, 8, 0, 0, 0))
    assert int.from_bytes(sent[2][-12:-6], "little") > stamps[1]
