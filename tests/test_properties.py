"""Property-based tests (hypothesis): whatever arrives on the link and whatever an operator writes in a
config file is either taken or refused with a counted reason or a message; nothing escapes."""

import math
import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.config_tables import ConfigError, parse_toml  # noqa: E402
from companion.link.ingest import FrameParser, Ingest, VehicleEvent  # noqa: E402
from companion.model.measurements import (  # noqa: E402
    AttitudeMeasurement,
    GpsMeasurement,
    ImuMeasurement,
    MotorMeasurement,
)
from companion.model.motors import MotorModel  # noqa: E402
from companion.service.config import DEFAULT_CONFIG_TOML, ServiceConfig, config_from_table  # noqa: E402

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_SENDER = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
_HEARTBEAT = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def _frame(msg) -> bytes:
    return bytes(msg.pack(_SENDER))


def _ingest() -> tuple[FrameParser, Ingest]:
    parser, ingest = FrameParser(), Ingest(MotorModel())
    for m in parser.feed(_frame(_HEARTBEAT)):
        ingest.handle(m)
    assert ingest.sysid == 1
    return parser, ingest


def _check(items) -> None:
    """What ingestion lets through is finite and of the kinds the service knows."""
    for item in items:
        if isinstance(item, ImuMeasurement):
            assert np.all(np.isfinite(item.accel_body_mps2)) and np.all(np.isfinite(item.gyro_body_rps))
            assert math.isfinite(item.t_s)
        elif isinstance(item, GpsMeasurement):
            assert np.all(np.isfinite(item.pos_ned_m)) and math.isfinite(item.t_s)
        elif isinstance(item, MotorMeasurement):
            assert math.isfinite(item.thrust_n) and np.all(np.isfinite(item.moment_body_nm))
        elif isinstance(item, AttitudeMeasurement):
            assert np.all(np.isfinite(item.quat_wxyz)) and abs(np.linalg.norm(item.quat_wxyz) - 1.0) < 1e-9
        else:
            assert isinstance(item, VehicleEvent)


def _run(parser, ingest, data: bytes) -> int:
    """Feed bytes; return how many frames came out (each was either used or counted)."""
    frames = parser.feed(data)
    before = sum(ingest.rejections.values()) + sum(ingest.accepted.values())
    for m in frames:
        _check(ingest.handle(m))
    after = sum(ingest.rejections.values()) + sum(ingest.accepted.values())
    assert after >= before
    return len(frames)


@SETTINGS
@given(st.binary(max_size=600))
def test_any_bytes_are_parsed_or_counted_never_raised(data):
    parser, ingest = _ingest()
    _run(parser, ingest, data)


floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
u64 = st.integers(0, 2**64 - 1)
u32 = st.integers(0, 2**32 - 1)
u16 = st.integers(0, 2**16 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)

messages = st.one_of(
    st.builds(lambda t, a, b, c, d, e, f, upd: mavlink.MAVLink_highres_imu_message(
        t, a, b, c, d, e, f, 0, 0, 0, 0, 0, 0, 0, upd, 0), u64, floats, floats, floats, floats, floats, floats,
        st.sampled_from([0x3F, 0x1FFF, 0x07, 0])),
    st.builds(lambda t, fix, lat, lon, alt, vel, cog: mavlink.MAVLink_gps_raw_int_message(
        t, fix, lat, lon, alt, 65535, 65535, vel, cog, 10), u64, st.integers(0, 8), i32, i32, i32, u16, u16),
    st.builds(lambda t, s1, s2, s3, s4: mavlink.MAVLink_servo_output_raw_message(
        t, 0, s1, s2, s3, s4, 0, 0, 0, 0), u32, u16, u16, u16, u16),
    st.builds(lambda t, q1, q2, q3, q4: mavlink.MAVLink_attitude_quaternion_message(
        t, q1, q2, q3, q4, 0.0, 0.0, 0.0), u32, floats, floats, floats, floats),
)


@SETTINGS
@given(st.lists(messages, min_size=1, max_size=20))
def test_any_field_values_are_taken_finite_or_counted(msgs):
    parser, ingest = _ingest()
    n = _run(parser, ingest, b"".join(_frame(m) for m in msgs))
    assert n == len(msgs)
    handled = (sum(ingest.accepted.values()) - 1 + sum(ingest.rejections.values())  # less the HEARTBEAT
               + sum(ingest.repeated.values()))  # a GPS fix sent again: counted, not an error
    assert handled == len(msgs)  # every frame was used or its rejection counted, none vanished


@SETTINGS
@given(st.lists(messages, min_size=1, max_size=8), st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)),
                                                             max_size=8))
def test_corrupted_frames_are_parsed_or_counted(msgs, flips):
    data = bytearray(b"".join(_frame(m) for m in msgs))
    for pos, value in flips:
        data[pos % len(data)] = value
    parser, ingest = _ingest()
    _run(parser, ingest, bytes(data))


# ---------------------------------------------------------------------------------------------- config
DEFAULT = parse_toml(DEFAULT_CONFIG_TOML)
toml_scalars = st.one_of(st.integers(-(2**40), 2**40), st.floats(allow_nan=True, allow_infinity=True),
                         st.booleans(), st.text(max_size=20))
toml_values = st.recursive(toml_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                                st.dictionaries(st.text(max_size=8), inner,
                                                                                max_size=3)), max_leaves=8)


@st.composite
def config_tables(draw):
    """The default config with some keys given random values, some removed, some unknown ones added."""
    table = {sec: dict(v) if isinstance(v, dict) else v for sec, v in DEFAULT.items()}
    for sec in draw(st.lists(st.sampled_from(sorted(table)), max_size=4)):
        keys = sorted(table[sec]) if isinstance(table[sec], dict) else []
        if not keys:
            continue
        for key in draw(st.lists(st.sampled_from(keys), max_size=3)):
            action = draw(st.sampled_from(["replace", "delete"]))
            if action == "delete":
                table[sec].pop(key, None)
            else:
                table[sec][key] = draw(toml_values)
    if draw(st.booleans()):
        table[draw(st.text(max_size=6))] = draw(toml_values)
    return table


@SETTINGS
@given(config_tables())
def test_any_config_table_gives_a_config_or_a_config_error(table):
    try:
        cfg = config_from_table(table, "fuzz.toml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.toml")  # the message names the file
        return
    assert isinstance(cfg, ServiceConfig)
    assert cfg.airframe.mass_kg > 0 and np.all(np.isfinite(cfg.airframe.drag_quadratic_m2))
    assert cfg.output.wind_cov_rate_hz > 0 and math.isfinite(cfg.estimator.fusion_horizon_s)


@SETTINGS
@given(st.text(max_size=300))
def test_any_text_is_toml_or_a_config_error(text):
    try:
        table = parse_toml(text, "fuzz.toml")
    except ConfigError as exc:
        assert "fuzz.toml" in str(exc)
        return
    try:
        config_from_table(table, "fuzz.toml")
    except ConfigError:
        pass
