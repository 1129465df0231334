"""Stream supervision: the service asks the vehicle for its streams, watches that each keeps coming,
and asks again when one goes quiet, saying so once per outage.

The freshness of a stream is kept on the wall clock (``time.monotonic``): with the IMU gone the
vehicle clock the estimator runs on stops, so only the wall clock shows it.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.model.measurements import (  # noqa: E402
    AttitudeMeasurement,
    FlightStateReport,
    GpsMeasurement,
    ImuMeasurement,
    MotorMeasurement,
    VelocityMeasurement,
)
from companion.service.config import LinkConfig  # noqa: E402

STREAMS = {"imu": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, "gps": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
           "motors": mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, "attitude": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}
_STREAM_OF = {ImuMeasurement: "imu", GpsMeasurement: "gps", MotorMeasurement: "motors",
              AttitudeMeasurement: "attitude", FlightStateReport: "state", VelocityMeasurement: "velocity"}
# The estimate is not vouched for when the IMU is this old on the wall clock (live only).
IMU_STALE_WALL_S = 0.25


class StreamSupervisor:
    def __init__(self, link: LinkConfig, send: Callable, encoder, event: Callable[[str, int], None],
                 velocity_rate_hz: float = 0.0):
        """``send(msg)`` puts a message on the link; ``encoder`` is the MAVLink encoder it packs with;
        ``velocity_rate_hz``: LOCAL_POSITION_NED is requested at this rate too (0: not at all)."""
        self.cfg = link
        self.velocity_rate_hz = velocity_rate_hz
        self._send = send
        self._encoder = encoder
        self._event = event
        self.last_data_wall: dict[str, float] = {}
        self._quiet: set[str] = set()

    def heard(self, item) -> None:
        """A measurement of one of the streams came in (wall clock)."""
        self.last_data_wall[_STREAM_OF[type(item)]] = time.monotonic()

    def imu_fresh(self) -> bool:
        return time.monotonic() - self.last_data_wall.get("imu", -math.inf) <= IMU_STALE_WALL_S

    def request_streams(self, sysid: int) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each stream at its configured rate."""
        if sysid == 0:
            return
        lc = self.cfg
        rates = {"imu": lc.imu_rate_hz, "gps": lc.gps_rate_hz, "motors": lc.motor_rate_hz,
                 "attitude": lc.attitude_rate_hz}
        for name, mid in STREAMS.items():
            self._send(self._encoder.command_long_encode(sysid, lc.vehicle_compid,
                                                         mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
                                                         1e6 / rates[name], 0, 0, 0, 0, 0))
        # the land detector's state (service.phase), at 1 Hz; optional: a vehicle without it is not "lost"
        self._send(self._encoder.command_long_encode(sysid, lc.vehicle_compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                     0, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e6, 0, 0, 0, 0, 0))
        # the vehicle's UTC against its boot time, at 1 Hz: maps fixes stamped in UTC (link.ingest); optional
        self._send(self._encoder.command_long_encode(sysid, lc.vehicle_compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                     0, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6, 0, 0, 0, 0, 0))
        if self.velocity_rate_hz > 0.0:  # the autopilot's velocity, where the estimator is aided by it
            self._send(self._encoder.command_long_encode(
                sysid, lc.vehicle_compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / self.velocity_rate_hz, 0, 0, 0, 0, 0))

    def check(self, sysid: int) -> None:
        """Every half second: say which streams went quiet or came back, and request them again."""
        if sysid == 0:
            return
        now = time.monotonic()
        timeout = self.cfg.stream_timeout_s
        gone = {k for k in STREAMS if now - self.last_data_wall.get(k, -math.inf) > timeout}
        for name in gone - self._quiet:
            self._event(f"stream {name} lost", mavlink.MAV_SEVERITY_WARNING)
        for name in self._quiet - gone:
            self._event(f"stream {name} back", mavlink.MAV_SEVERITY_INFO)
        if gone:
            self.request_streams(sysid)
        self._quiet = gone
