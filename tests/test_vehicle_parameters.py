"""Issue 25, point 17 (and point 1's per-profile default): with no config the service reads the link's
settings from the autopilot's parameters at start, as companion setup does; the vehicle's measurements
wait for them; a vehicle that does not answer is given up on, said, with the profile's GPS delay."""

import os
import sys

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_sitl_profiles import fly, ideal  # noqa: E402

from companion.analysis.replay import replay  # noqa: E402
from companion.logs.reader import read_messages  # noqa: E402
from companion.service.app import WindService  # noqa: E402
from companion.service.config import PARAMETER_SETTINGS, config_from_table  # noqa: E402
from companion.service.vehicle_parameters import (  # noqa: E402
    ANSWER_TIMEOUT_S,
    ASKS,
    ParameterReader,
    settings_from_parameters,
)

EVERY_SETTING = frozenset(PARAMETER_SETTINGS)


def phase_events(svc) -> list[str]:
    return [e for e in svc.events if "no wind while on the ground" in e or "the wind estimate starts" in e]


def test_px4_dshot_vehicle_read_as_dshot_with_no_config(tmp_path):
    """PX4 main on DShot with no [link] motor settings: read as PWM (the defaults) its outputs are out of range
    or wrong (the issue saw take-off and touchdown flip; on this flight no wind at all); with the parameters
    read, one take-off and the configured accuracy."""
    blind, _, _, _, blind_n = fly(tmp_path / "blind", "px4", "main")
    svc, _, start_s, rmse, n = fly(tmp_path / "read", "px4", "main", from_parameters=EVERY_SETTING)
    _, _, _, ideal_rmse, _ = ideal(tmp_path / "ideal", 4)
    print(f"\nPX4 main DShot, no config: read as PWM {blind_n} valid steps, {len(phase_events(blind))} phase "
          f"changes, {blind.ingest.rejections['motor_out_of_range']} motor reports out of range; parameters read: "
          f"{phase_events(svc)}, RMSE {np.round(rmse, 3)} against {np.round(ideal_rmse, 3)} (PX4 1.14)")
    assert blind_n == 0 or len(phase_events(blind)) > 3
    assert svc.ingest.motor_encoding == "dshot" and svc.ingest.dshot_min == pytest.approx(0.055)
    assert any(e.startswith("from the vehicle's") and "motor_encoding = dshot" in e for e in svc.events)
    assert len(phase_events(svc)) == 1 and "no wind while on the ground" not in phase_events(svc)[0]
    assert svc.ingest.rejections["motor_out_of_range"] == 0
    assert n > 0 and np.all(rmse <= 1.3 * ideal_rmse)


def test_ardupilot_filters_and_gps_delay_from_its_parameters(tmp_path):
    """ArduPilot 4.5: INS_ACCEL_FILTER and GPS_DELAY_MS read; the config's own imu_filter_hz is kept."""
    svc, _, _, rmse, n = fly(tmp_path / "read", "ardupilot", "4.5", from_parameters=EVERY_SETTING)
    assert svc.ingest.imu_filter_hz == 20.0 and svc.ingest.motor_encoding == "pwm"
    assert svc.ingest.gps_delay_s == pytest.approx(0.001)  # the SITL's receiver has none: GPS_DELAY_MS = 1
    assert n > 0 and np.all(np.isfinite(rmse))
    # a setting the config gives is kept: only the ones it leaves out are taken from the parameters
    params = svc.parameter_reader._params.values
    taken, _ = settings_from_parameters(params, "ardupilot", EVERY_SETTING - {"imu_filter_hz"}, 4, svc.cfg.link)
    assert "imu_filter_hz" not in taken and taken["gps_delay_s"] == pytest.approx(0.001)


def heartbeat(autopilot=mavlink.MAV_AUTOPILOT_PX4) -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return bytes(enc.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, autopilot, 0, 0, mavlink.MAV_STATE_STANDBY)
                 .pack(enc))


def highres_imu(t_us: int) -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return bytes(enc.highres_imu_encode(t_us, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20.0, 0x1FFF).pack(enc))


@pytest.mark.parametrize("autopilot, default_delay_s", [(mavlink.MAV_AUTOPILOT_PX4, 0.11),
                                                        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0.1)])
def test_a_vehicle_that_never_answers_is_given_up_on_with_the_profiles_defaults(tmp_path, autopilot,
                                                                               default_delay_s):
    clock = [0]
    cfg = config_from_table({})
    assert cfg.link.from_parameters == EVERY_SETTING
    svc = WindService(cfg, log_file=str(tmp_path / "log.mcap"), clock_ns=lambda: clock[0])
    sent = []
    svc.outputs.send = lambda msg: sent.append(msg.get_type())
    svc.parameter_reader._send = svc.outputs.send
    svc.on_bytes(heartbeat(autopilot))
    assert svc.ingest.awaiting_parameters and svc.ingest.gps_delay_s == default_delay_s
    t_s = 0.0
    while t_s < ANSWER_TIMEOUT_S + 2.0:
        t_s += 0.01
        clock[0] = int(t_s * 1e9)
        svc.on_bytes(highres_imu(int(t_s * 1e6)))
    assert sent.count("PARAM_REQUEST_LIST") == ASKS
    assert not svc.ingest.awaiting_parameters and svc.parameter_reader.state == "failed"
    assert svc.ingest.rejections["awaiting_parameters"] == pytest.approx(ANSWER_TIMEOUT_S / 0.01, abs=2)
    assert svc.ingest.accepted["HIGHRES_IMU"] > 100  # read after it, with the defaults
    assert any(e.startswith("vehicle parameters not read (no parameter answered") for e in svc.events)
    svc.log.close()
    (record,) = [p for _, _, p in read_messages(str(tmp_path / "log.mcap"), ("/vehicle/parameters",))]
    assert record["parameters"] == {} and record["failure"].startswith("no parameter answered")


def test_a_configured_link_reads_nothing_and_a_replay_decides_as_the_service(tmp_path):
    cfg = config_from_table({"link": {k: v for k, v in (("motor_port", 0), ("motor_outputs", [1, 2, 3, 4]),
                                                          ("motor_encoding", "pwm"), ("dshot_min", 0.05),
                                                          ("imu_filter_hz", 0.0), ("gyro_filter_hz", -1.0),
                                                          ("gps_delay_s", 0.0))}})
    assert cfg.link.from_parameters == frozenset()
    assert config_from_table({"link": {"read_parameters": "off"}}).link.from_parameters == frozenset()
    # the service's log of a flight that read them, replayed with a file's defaults: the same outcome, from the
    # logged PARAM_VALUE frames, at the same frame
    log = tmp_path / "flight.mcap"
    live, _, _, _, _ = fly(tmp_path, "px4", "main", from_parameters=EVERY_SETTING, log_file=str(log))
    out = tmp_path / "replay.mcap"
    result = replay(str(log), str(out), config_from_table({}), progress=False)
    records = [[p["settings"] for _, _, p in read_messages(str(path), ("/vehicle/parameters",))]
               for path in (log, out)]
    assert records[0] == records[1] and records[0][0]["motor_encoding"] == "dshot"
    assert result["rejections"]["awaiting_parameters"] == live.ingest.rejections["awaiting_parameters"] > 0


def param_value(name: str, value: float, index: int, count: int):
    """A PARAM_VALUE as it comes off the link, from system 1."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    buf = enc.param_value_encode(name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32, count, index).pack(enc)
    return mavlink.MAVLink(None).parse_buffer(bytes(buf))[0]


def test_reader_asks_again_for_the_missing_indices_only():
    sent, done = [], []
    reader = ParameterReader(sent.append, mavlink.MAVLink(None, 255, 191), lambda p, why: done.append((p, why)))
    reader.start(1, 1, False, 0.0)
    for i in (0, 2):
        reader.on_param_value(param_value(f"P{i}", float(i), i, 3), 0.1)
    reader.poll(0.5)
    assert len(sent) == 1  # a value came 0.4 s ago: not asked yet
    reader.poll(1.2)
    assert [m.get_type() for m in sent] == ["PARAM_REQUEST_LIST", "PARAM_REQUEST_READ"]
    assert sent[-1].param_index == 1
    reader.on_param_value(param_value("P1", 1.0, 1, 3), 1.3)
    assert done == [({"P0": 0.0, "P1": 1.0, "P2": 2.0}, "")] and reader.state == "complete"
