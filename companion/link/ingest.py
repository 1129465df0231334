"""From MAVLink frames to checked, timestamped measurements on the vehicle clock.

Every frame is checked before anything reaches an estimator, and every rejection is counted under
its reason (``Ingest.rejections``):

- framing: corrupt bytes and CRC errors (pymavlink's robust parser);
- source: only the vehicle's system id (learned from its HEARTBEAT when not configured) and component;
- values: finite and in range in every field the service reads;
- time: per-stream timestamps must increase, except that a sample a little older than its stream's
  newest (within the reorder window: the link reordered it) is let through for the window to put in
  place; a repeat of a recent timestamp is a duplicate (GPS: a stream faster than its receiver repeats
  its last fix; counted in ``repeated``, not an error). SERVO_OUTPUT_RAW's uint32 is unwrapped against
  the newer of the motor and IMU clocks already accepted, so a late frame at the wrap cannot move it; the vehicle
  clock going back by more than a second is a reboot, reported as an event;
- GPS: fix_type >= 3 for a position. Its time base is told by magnitude, as the MAVLink definition
  says: boot time, or UTC (current PX4 main stamps fixes in UTC once it knows the time). A UTC fix is
  mapped onto the vehicle clock with SYSTEM_TIME's offset (time_unix_usec - time_boot_ms, the least of the
  last ten) where it is streamed, else with the largest (UTC - newest IMU time) of the last 20 fixes at
  their arrival, which is short of the true offset by the fixes' least latency; each fix is told apart on
  its own, so a switch mid-flight is seamless. SYSTEM_TIME is the autopilot's system clock, not the GPS's:
  PX4 steps it only when it is 5 s off the receiver's time, and a board clock that survives power-off
  starts seconds off. So its offset is held against the fixes' own (their arrival): where SYSTEM_TIME
  would put the fixes before they could have been made, or later than any receiver's latency
  (SYSTEM_TIME_SLACK_S, GPS_LATENCY_MAX_S), the fixes are mapped by their arrival, and that is said.
"""

from __future__ import annotations

import math
import os
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.config_tables import ConfigError  # noqa: E402
from companion.link.dialect import ESC_TELEMETRY_MESSAGES  # noqa: E402  (registers the ESC messages)
from companion.link.framing import FrameParser  # noqa: E402,F401  (the service and the analyses take it from here)
from companion.model.geo import GeoReference  # noqa: E402
from companion.model.measurements import (  # noqa: E402
    AttitudeMeasurement,
    FlightStateReport,
    GpsMeasurement,
    ImuMeasurement,
    MotorMeasurement,
    VelocityMeasurement,
)
from companion.model.motors import MotorModel  # noqa: E402

# How each motor output encoding reads: (stop, low, high), the output at stop, zero and full throttle; a
# value outside [stop, high] is refused. PX4's driver units (vehicle-interface.md, "Real autopilots
# differ"): DShot 0 stop, DSHOT_MIN x 1999 at zero throttle (the driver's minimum), 1999 full; DroneCAN ESC
# raw command 0..8191, and UINT16_MAX while disarmed (PX4 uavcan/actuators/esc.hpp, DISARMED_OUTPUT_VALUE: the
# ESCs are sent no command): a stopped motor, not an error; "range" is [link] motor_range (Gazebo 150..1000).
DSHOT_MAX = 1999.0
DRONECAN_MAX = 8191.0
DRONECAN_DISARMED = 65535
IMU_MESSAGES = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
MOTOR_MESSAGES = ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS", "ESC_STATUS") + ESC_TELEMETRY_MESSAGES
ESC_GROUP = 4  # ESCs a telemetry message carries
# PX4 before PR #23596 (2024-08-22; releases before v1.16) sent ESCs 1-4 again in every ESC_STATUS batch
# (streams/ESC_STATUS.hpp copied esc[0..3]): after this many sets with the batches the same, the ESCs past
# the fourth are not known, said once
ESC_REPEATS_TO_TELL = 5
# PX4 sent ESC_STATUS in the order of its outputs (actuators) before PR #25849 (2025-10-31, in v1.17), in motor
# order since
PX4_ESC_MOTOR_ORDER_SINCE = (1, 17)
RPM_LIMIT = 100_000.0  # a rotor's speed beyond this is not a reading
G_MPS2 = 9.80665  # ArduPilot's GRAVITY_MSS: its mG are of this g
ACCEL_LIMIT_MPS2 = 160.0  # 16 g
GYRO_LIMIT_RPS = 35.0  # 2000 deg/s
PWM_RANGE_US = (800, 2200)
REBOOT_BACKSTEP_S = 1.0
# A forward step longer than this needs the next sample to confirm it (per stream: a few of its intervals
# at the lowest rate the service asks for, so an ordinary dropout is not one).
JUMP_CONFIRM_S = {"imu": 0.5, "gps": 2.0, "motors": 1.0, "velocity": 1.0}
RECENT_TIMES = 256  # per stream, the accepted timestamps kept to tell a duplicate (over a second at 200 Hz)
VELOCITY_LIMIT_MPS = 100.0
_U32 = 1 << 32
# A GPS_RAW_INT time_usec above this is UTC (2001-09-09), below it boot time (31 years of uptime).
UTC_THRESHOLD_US = 1_000_000_000_000_000
# AUTOPILOT_VERSION's flight_sw_version, its last byte (FIRMWARE_VERSION_TYPE)
FIRMWARE_TYPES = {0: " dev", 64: " alpha", 128: " beta", 192: " rc", 255: ""}
SYSTEM_TIME_SLACK_S = 0.05  # SYSTEM_TIME may put a fix this much before its arrival (time_boot_ms truncation)
GPS_LATENCY_MAX_S = 0.5  # a fix older than this at its arrival: SYSTEM_TIME's clock is not the GPS's
UTC_RETRUST_FIXES = 5  # fixes heard at their arrival before a refused SYSTEM_TIME is taken back
# By arrival, the offset is the largest (UTC - newest IMU time) of this many recent fixes: short of the
# truth by the fix's least latency; a fix that came while the IMU stalled ages out
UTC_ARRIVAL_FIXES = 20


@dataclass(frozen=True)
class VehicleEvent:
    kind: str  # "sysid", "reboot", "origin", "version", "esc_unusable", ...
    text: str


def _lowpass_lag_s(cutoff_hz: float) -> float:
    """The group delay at low frequency of a second-order Butterworth low-pass, ``sqrt(2) / (2 pi f_c)``
    (ArduPilot's LowPassFilter2p on its IMU; project model); 0 for no filter."""
    return math.sqrt(2.0) / (2.0 * math.pi * cutoff_hz) if cutoff_hz > 0 else 0.0


# The GPS stamp's convention, measured (issue 37, point 5): how far behind the newest IMU sample a boot-time fix's
# stamp is when it arrives. A stamp at the fix's publication (PX4) or arrival (ArduPilot) arrives within a few
# milliseconds of the IMU of that moment; one that arrives later than STAMP_AT_FIX_MIN_LAG_S after it is the
# fix's own time (the contract's convention, vehicle-interface.md), its receiver latency already in it, so a
# gps_delay_s taken out of it again would make every fix that much older than it is.
STAMP_LAG_SAMPLES = 10  # messages a measurement takes (a GPS's: 1-2 s at 5-10 Hz)
STAMP_AT_FIX_MIN_LAG_S = 0.03


class StampLag:
    """The lag of a stream's boot-time stamps behind the newest IMU sample at their arrival: its median over
    the last STAMP_LAG_SAMPLES messages, kept up to date (``lag_s``, NaN until there are that many). For the GPS
    it decides the stamp's convention; for the motors it is reported (``/health``)."""

    def __init__(self):
        self._recent: deque[float] = deque(maxlen=STAMP_LAG_SAMPLES)
        self.lag_s = math.nan

    def add(self, lag_s: float) -> None:
        self._recent.append(lag_s)
        if len(self._recent) == STAMP_LAG_SAMPLES:
            self.lag_s = float(np.median(self._recent))


class Ingest:
    def __init__(self, motors: MotorModel, vehicle_sysid: int = 0, vehicle_compid: int = 1, motor_port: int = 0,
                 motor_outputs: tuple[int, ...] = (), reorder_window_s: float = 0.0,
                 motor_encoding: str = "pwm", motor_range: tuple[float, float] = (1000.0, 2000.0),
                 imu_filter_hz: float = 0.0, dshot_min: float = 0.055, gyro_filter_hz: float = -1.0,
                 gps_delay_s: float = 0.0):
        """``motor_port``, ``motor_outputs``: the SERVO_OUTPUT_RAW port that carries the motors and the
        1-based output channel of motor 1, 2, ... (default 1..n for the motor model's n rotors; frames of
        other ports are not motors: not ours).
        ``reorder_window_s``: how much older than its stream's newest a sample may be and still be passed
        on (the service's reorder window puts it back in place). ``motor_encoding``: "pwm" (us, within the
        motor model's PWM range), "dshot", "dronecan", or "range" (``motor_range`` = zero and full
        throttle): read into the motor model's PWM range. ``imu_filter_hz``: the cut-off of the autopilot's
        second-order Butterworth low-pass on its IMU messages (ArduPilot's INS_ACCEL_FILTER); its delay at
        low frequency, ``sqrt(2) / (2 pi f_c)`` (11.3 ms at 20 Hz), is taken out of each sample's time, so
        that the specific force lines up with the motors and the fixes. ``gyro_filter_hz``: the gyro's own
        (ArduPilot's INS_GYRO_FILTER; negative: the same); where it differs, the gyro is interpolated
        between its recent samples to the accelerometer's time (at 80 Hz against 20 Hz it leads by 8 ms).
        ``gps_delay_s``: how old a fix is at its boot-time stamp (PX4's publish time, ArduPilot's arrival:
        the receiver's latency), taken out of its time; a fix in UTC carries the receiver's time of fix."""
        self.motors = motors
        self.esc_status_order = "motor"  # PX4's ESC_STATUS: set_esc_status_order
        self.set_motor_reading(motor_port, motor_outputs, motor_encoding, dshot_min, motor_range)
        # the messages that carry the IMU and the motors (the stream negotiation may fall back to others);
        # frames of the others are not ours
        self.imu_message = "HIGHRES_IMU"
        self.motor_message = "SERVO_OUTPUT_RAW"
        self._motor_handlers = {"SERVO_OUTPUT_RAW": self._servo_output_raw,
                                "ACTUATOR_OUTPUT_STATUS": self._actuator_output_status, "ESC_STATUS": self._esc_status}
        self.autopilot: int | None = None  # the vehicle HEARTBEAT's autopilot field
        self.set_imu_filters(imu_filter_hz, gyro_filter_hz)
        self.gps_delay_s = gps_delay_s
        self.gps_arrival_lag = StampLag()
        self.motor_arrival_lag = StampLag()
        self.gps_stamp_convention = ""  # "fix" (the stamp is the fix's time) or "late" (publication, arrival), measured
        self.firmware_version: tuple[int, int, int, int] | None = None  # AUTOPILOT_VERSION: major, minor, patch, type
        self._esc_batch0: tuple[int, tuple] | None = None  # the newest ESC_STATUS of ESCs 1-4: (time, rpm)
        self._esc_repeats = 0  # sets in a row whose ESCs 5-8 repeated 1-4
        self.esc_batches_repeat = False
        # the vehicle's parameters are being read (service.vehicle_parameters): its measurements wait, counted,
        # rather than be read with settings the parameters are about to change
        self.awaiting_parameters = False
        self._gyro_recent: deque[tuple[float, np.ndarray]] = deque(maxlen=4)  # (sample time, gyro)
        self.sysid = vehicle_sysid
        self.compid = vehicle_compid
        self.rejections: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.origin: GeoReference | None = None
        self.last_gps_alt_m = math.nan
        self._last_t: dict[str, float] = {}
        self._pending_t: dict[str, float] = {}  # a suspicious timestamp, waiting for the next to confirm it
        self.reorder_window_s = reorder_window_s
        self._recent_t: dict[str, deque] = {}  # each stream's latest accepted timestamps: duplicates
        self.repeated: Counter[str] = Counter()  # GPS fixes sent again unchanged: not errors
        self.gps_time_base = "boot"  # of the newest fix: "boot" or "utc"
        self.utc_offset_source = ""  # "SYSTEM_TIME" or "arrival": how a UTC fix is put on the vehicle clock
        self._utc_offset_us: float | None = None  # UTC minus vehicle boot time, us
        self._utc_by_arrival: deque = deque(maxlen=UTC_ARRIVAL_FIXES)  # (UTC - newest IMU) at recent fixes
        self._utc_by_system_time: deque = deque(maxlen=10)  # time_unix_usec - time_boot_ms of recent SYSTEM_TIMEs
        self.system_time_off_s: float | None = None  # SYSTEM_TIME's offset against the fixes', where refused

    def set_motor_reading(self, motor_port: int, motor_outputs: tuple[int, ...], motor_encoding: str,
                          dshot_min: float, motor_range: tuple[float, float] = (1000.0, 2000.0)) -> None:
        """How the motors are read (the constructor's arguments of the same names); raises ConfigError for
        outputs that are not one per rotor."""
        motors = self.motors
        motor_outputs = tuple(motor_outputs) or tuple(range(1, motors.rotor_count + 1))
        if len(motor_outputs) != motors.rotor_count:
            raise ConfigError(f"link.motor_outputs: {len(motor_outputs)} outputs for {motors.rotor_count} rotors")
        self.motor_port = motor_port
        self.motor_outputs = motor_outputs
        self._motor_fields = tuple(f"servo{c}_raw" for c in motor_outputs)
        self._motor_index = tuple(c - 1 for c in motor_outputs)
        # ESC telemetry: each rotor's ESC (PX4's ESC_STATUS in motor or output order by its version:
        # set_esc_status_order; ArduPilot's ESC_TELEMETRY by output channel, AP_ESC_Telem), the newest speed of each
        # ESC, and the group (of four) whose arrival completes a set of the motors' speeds
        self._esc_of_rotor = {"ESC_TELEMETRY": self._motor_index}
        self.set_esc_status_order(self.esc_status_order)
        self._esc_rpm = np.full(max(motors.rotor_count, max(self._motor_index) + 1), np.nan)
        self.motor_encoding = motor_encoding
        self.dshot_min = dshot_min
        self._motor_disarmed = DRONECAN_DISARMED if motor_encoding == "dronecan" else None  # read as stopped
        if motor_encoding == "pwm":
            self._motor_code = None
        elif motor_encoding == "dshot":
            self._motor_code = (0.0, dshot_min * DSHOT_MAX, DSHOT_MAX)
        elif motor_encoding == "dronecan":
            self._motor_code = (0.0, 0.0, DRONECAN_MAX)
        else:  # "range"
            self._motor_code = (motor_range[0], motor_range[0], motor_range[1])

    def set_esc_status_order(self, order: str) -> None:
        """How PX4's ESC_STATUS orders its ESCs: "motor" (ESC n is motor n: PX4 v1.17 on) or "actuator" (ESC n is
        output channel n, as ArduPilot's ESC_TELEMETRY: before PX4 PR #25849)."""
        self.esc_status_order = order
        self._esc_of_rotor["ESC_STATUS"] = tuple(range(self.motors.rotor_count)) if order == "motor" \
            else self._motor_index

    def set_imu_filters(self, imu_filter_hz: float, gyro_filter_hz: float = -1.0) -> None:
        """The autopilot's low-pass on its IMU and on its gyro (the constructor's arguments of the same names)."""
        self.imu_filter_hz, self.gyro_filter_hz = imu_filter_hz, gyro_filter_hz
        self.imu_lag_s = _lowpass_lag_s(imu_filter_hz)
        self.gyro_lag_s = self.imu_lag_s if gyro_filter_hz < 0 else _lowpass_lag_s(gyro_filter_hz)

    def reject(self, reason: str) -> list:
        self.rejections[reason] += 1
        return []

    def handle(self, msg) -> list:
        """Measurements and events from one decoded frame (possibly none)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            return self.reject("crc_error" if "CRC" in reason else "corrupt_frame")
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        out: list = []
        if kind == "HEARTBEAT":
            if self.sysid == 0 and src_comp == self.compid and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID \
                    and msg.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                self.sysid = src_sys
                self.autopilot = int(msg.autopilot)
                out.append(VehicleEvent("sysid", f"vehicle is system {src_sys}"))
            elif self.autopilot is None and src_sys == self.sysid and src_comp == self.compid and \
                    msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                # a configured system id: its autopilot is still learnt from its first HEARTBEAT (the profile:
                # ArduPilot's RAW_IMU fallback, its WIND; issue 25, point 4)
                self.autopilot = int(msg.autopilot)
                out.append(VehicleEvent("sysid", f"vehicle is system {src_sys} (configured)"))
            if src_sys != self.sysid:
                return self.reject("wrong_source")
            self.accepted[kind] += 1
            if src_comp == self.compid:
                armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                out.append(FlightStateReport(self._last_t.get("imu", 0.0), armed=armed))
            return out
        if kind == "EXTENDED_SYS_STATE":
            if src_sys != self.sysid or src_comp != self.compid:
                return self.reject("wrong_source")
            self.accepted[kind] += 1
            return [FlightStateReport(self._last_t.get("imu", 0.0), landed_state=int(msg.landed_state))]
        if kind == "SYSTEM_TIME":
            if self.sysid == 0:
                return self.reject("before_vehicle_heartbeat")
            if src_sys != self.sysid or src_comp != self.compid:
                return self.reject("wrong_source")
            self.accepted[kind] += 1
            unix_us = int(msg.time_unix_usec)  # 0 until the vehicle knows the time
            if unix_us > UTC_THRESHOLD_US:
                # time_boot_ms truncates: each offset is too large by up to 1 ms, the least of a few is the best
                self._utc_by_system_time.append(float(unix_us - int(msg.time_boot_ms) * 1000))
                if self.system_time_off_s is not None:
                    return out  # its clock is not the GPS's (_gps_time_s decides again at each fix)
                self._utc_offset_us = min(self._utc_by_system_time)
                if self.utc_offset_source != "SYSTEM_TIME":
                    self.utc_offset_source = "SYSTEM_TIME"
                    if self.gps_time_base == "utc":
                        out.append(VehicleEvent("gps_time", "GPS fixes in UTC now mapped onto the vehicle clock "
                                                            "by SYSTEM_TIME"))
            return out
        if kind == "AUTOPILOT_VERSION":
            if src_sys != self.sysid or src_comp != self.compid:
                return self.reject("wrong_source")
            self.accepted[kind] += 1
            v = int(msg.flight_sw_version)
            version = (v >> 24 & 0xFF, v >> 16 & 0xFF, v >> 8 & 0xFF, v & 0xFF)
            if version != self.firmware_version:
                self.firmware_version = version
                out.append(VehicleEvent("version", f"firmware {version[0]}.{version[1]}.{version[2]}"
                                                   f"{FIRMWARE_TYPES.get(version[3], '')}"))
            return out
        if kind in IMU_MESSAGES:
            if kind != self.imu_message:
                return out  # another IMU message than the one the IMU stream is read from
            handler = self._highres_imu if kind == "HIGHRES_IMU" else self._scaled_imu
        elif kind in MOTOR_MESSAGES:
            if kind != self.motor_message and not (kind in ESC_TELEMETRY_MESSAGES
                                                   and self.motor_message in ESC_TELEMETRY_MESSAGES):
                return out
            handler = self._motor_handlers.get(kind, self._esc_telemetry)
        elif kind in ("GPS_RAW_INT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
            handler = getattr(self, "_" + kind.lower())
        else:
            return out  # not ours to act on
        if self.sysid == 0:
            return self.reject("before_vehicle_heartbeat")
        if src_sys != self.sysid or src_comp != self.compid:
            return self.reject("wrong_source")
        if self.awaiting_parameters:
            return self.reject("awaiting_parameters")
        try:
            out.extend(handler(msg))
        except (TypeError, ValueError, OverflowError):
            return self.reject("bad_value")
        return out

    # -------------------------------------------------------------- time
    def _check_time(self, stream: str, t_s: float) -> tuple[bool, list]:
        """(accept, events). Time must increase. A step of more than JUMP_CONFIRM_S[stream] forward, or
        more than REBOOT_BACKSTEP_S back on the IMU (a reboot: the clocks restart), is believed only when
        the next sample continues from it: one glitched or forged timestamp is dropped and counted
        instead of moving the clock (which would lock out every genuine sample after it)."""
        last = self._last_t.get(stream)
        if last is None:
            self._accept_time(stream, t_s)
            return True, []
        jump = JUMP_CONFIRM_S[stream]
        step_back = last - t_s
        suspicious = t_s - last > jump or (stream == "imu" and step_back > REBOOT_BACKSTEP_S)
        if suspicious:
            pending = self._pending_t.get(stream)
            self._pending_t[stream] = t_s
            if pending is None or not 0.0 < t_s - pending <= jump:
                self.rejections[f"{stream}_time_jump"] += 1
                return False, []
            # confirmed: the clock really moved
            self._pending_t.pop(stream, None)
            if step_back > REBOOT_BACKSTEP_S:
                self._last_t.clear()
                self._recent_t.clear()
                self._utc_offset_us, self.utc_offset_source = None, ""  # boot time restarted
                self._utc_by_arrival.clear()
                self._utc_by_system_time.clear()
                self.system_time_off_s = None
                self._accept_time(stream, t_s)
                return True, [VehicleEvent("reboot", f"vehicle clock went back {step_back:.1f} s: reboot")]
            self._accept_time(stream, t_s)
            return True, [VehicleEvent("time_jump", f"{stream} clock jumped {t_s - last:+.1f} s")]
        self._pending_t.pop(stream, None)
        if t_s <= last:
            recent = self._recent_t[stream]
            if t_s in recent:
                if stream == "gps":
                    self.repeated[stream] += 1  # a fix sent twice (ArduPilot's stream faster than the receiver)
                else:
                    self.rejections[f"{stream}_time_not_increasing"] += 1  # a duplicated frame
                return False, []
            if last - t_s < self.reorder_window_s:
                recent.append(t_s)  # reordered on the link: the reorder window puts it back in place
                return True, []
            self.rejections[f"{stream}_time_not_increasing"] += 1
            return False, []
        self._accept_time(stream, t_s)
        return True, []

    def _accept_time(self, stream: str, t_s: float) -> None:
        self._last_t[stream] = t_s
        self._recent_t.setdefault(stream, deque(maxlen=RECENT_TIMES)).append(t_s)

    def _unwrap_u32_us(self, t32_us: int) -> float:
        """A uint32 microsecond time (wraps every 71.6 min) as seconds on the vehicle clock: the wrap count
        that puts it nearest the newer of the motor and IMU clocks already accepted (none before either).
        Nothing is stored here: only an accepted sample moves the clock."""
        clocks = [self._last_t[k] for k in ("motors", "imu") if k in self._last_t]
        ref_s = max(clocks) if clocks else None  # the newer: a motor clock quiet for half an hour is stale
        if ref_s is None:
            return t32_us * 1e-6
        wraps = round((ref_s * 1e6 - t32_us) / _U32)
        return (t32_us + wraps * _U32) * 1e-6

    # -------------------------------------------------------------- messages
    def _highres_imu(self, m) -> list:
        acc = [float(m.xacc), float(m.yacc), float(m.zacc)]
        gyro = [float(m.xgyro), float(m.ygyro), float(m.zgyro)]
        if not math.isfinite(sum(acc) + sum(gyro)):
            return self.reject("imu_nonfinite")
        if max(map(abs, acc)) > ACCEL_LIMIT_MPS2 or max(map(abs, gyro)) > GYRO_LIMIT_RPS:
            return self.reject("imu_out_of_range")
        if m.fields_updated & 0x3F != 0x3F:
            return self.reject("imu_fields_missing")
        return self._imu_at(m.time_usec * 1e-6, acc, gyro, "HIGHRES_IMU")

    def _scaled_imu(self, m) -> list:
        """RAW_IMU and SCALED_IMU/2/3 as ArduPilot fills them (GCS_Common.cpp send_raw_imu, send_scaled_imu):
        int16 mG and mrad/s, body FRD; RAW_IMU stamped in us, SCALED_IMU* in ms since boot."""
        acc = [m.xacc * (G_MPS2 * 1e-3), m.yacc * (G_MPS2 * 1e-3), m.zacc * (G_MPS2 * 1e-3)]
        gyro = [m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3]
        if max(map(abs, acc)) > ACCEL_LIMIT_MPS2 or max(map(abs, gyro)) > GYRO_LIMIT_RPS:
            return self.reject("imu_out_of_range")
        kind = m.get_type()
        return self._imu_at(m.time_usec * 1e-6 if kind == "RAW_IMU" else m.time_boot_ms * 1e-3, acc, gyro, kind)

    def _imu_at(self, stamp_s: float, acc: list, gyro: list, kind: str) -> list:
        """An IMU sample stamped ``stamp_s``, its time less the autopilot's low-pass delay; the gyro at the
        accelerometer's time where their filters differ (``_gyro_at``)."""
        t = stamp_s - self.imu_lag_s
        ok, events = self._check_time("imu", t)
        if not ok:
            return []
        self.accepted[kind] += 1
        rate = np.array(gyro)
        if self.gyro_lag_s != self.imu_lag_s:
            rate = self._gyro_at(t, stamp_s - self.gyro_lag_s, rate)
        return events + [ImuMeasurement(t, np.array(acc), rate)]

    def _gyro_at(self, t_s: float, own_t_s: float, gyro: np.ndarray) -> np.ndarray:
        """The gyro at ``t_s`` from its samples at their own times (``own_t_s``: the stamp less the gyro's
        filter delay): linear between the two that bracket it (beyond them, from the nearest two); as sent
        across a gap and before there are two."""
        recent = self._gyro_recent
        if recent and own_t_s <= recent[-1][0]:
            recent.clear()  # the clock went back (a reboot)
        recent.append((own_t_s, gyro))
        if len(recent) < 2:
            return gyro
        n = len(recent)
        k = next((i for i in range(1, n) if recent[i][0] >= t_s), n - 1)
        (t0, g0), (t1, g1) = recent[k - 1], recent[k]
        if t1 - t0 > 0.05 or min(abs(t_s - t0), abs(t_s - t1)) > 0.05:
            return gyro  # a gap: nothing to interpolate over
        return g0 + (g1 - g0) * ((t_s - t0) / (t1 - t0))

    def _lag_behind_imu(self, stamp_s: float) -> float | None:
        """How far a boot-time stamp is behind the newest IMU sample as it arrives (None before an IMU sample,
        or across a clock jump, which the time checks handle)."""
        imu_t = self._last_t.get("imu")
        return imu_t - stamp_s if imu_t is not None and abs(imu_t - stamp_s) < 5.0 else None

    def _gps_stamp_lag(self, lag_s: float) -> list:
        """One boot-time fix's stamp lag behind the IMU at its arrival (StampLag). Once measured, and
        whenever the convention it shows changes: a lag beyond STAMP_AT_FIX_MIN_LAG_S is a stamp at the fix's
        time, and a gps_delay_s (the config's, the parameters' or the profile's: a prior, not a gate) is not
        taken out of it again; the event names the measured lag (kind "gps_lag": the owner sees that the
        fusion horizon covers it)."""
        tracker = self.gps_arrival_lag
        tracker.add(lag_s)
        lag = tracker.lag_s
        if not math.isfinite(lag):
            return []
        convention = "fix" if lag > STAMP_AT_FIX_MIN_LAG_S else "late"
        if convention == self.gps_stamp_convention:
            return []
        self.gps_stamp_convention = convention
        if convention == "fix":
            text = (f"GPS_RAW_INT's stamp is {lag * 1e3:.0f} ms older than the newest IMU sample when it arrives "
                    f"(median of {STAMP_LAG_SAMPLES} fixes): the stamp is the fix's own time")
            if self.gps_delay_s > 0.0:
                text += f", so gps_delay_s {self.gps_delay_s:g} s is not taken out of it again (now 0)"
                self.gps_delay_s = 0.0
        else:
            text = (f"GPS_RAW_INT's stamp is {lag * 1e3:+.0f} ms from the newest IMU sample when it arrives "
                    f"(median of {STAMP_LAG_SAMPLES} fixes): stamped at its publication or arrival, the receiver's "
                    f"latency taken as gps_delay_s = {self.gps_delay_s:g} s")
        return [VehicleEvent("gps_lag", text)]

    def _gps_raw_int(self, m) -> list:
        if m.fix_type < mavlink.GPS_FIX_TYPE_3D_FIX:
            return self.reject("gps_no_fix")
        lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 20000.0) or \
                (m.lat == 0 and m.lon == 0):
            return self.reject("gps_out_of_range")
        t, events = self._gps_time_s(int(m.time_usec))
        if t is None:
            return self.reject("gps_utc_unmapped")
        ok, more = self._check_time("gps", t)
        events += more
        if not ok:
            return events  # the fix is not taken; what was learnt on the way is still said
        if self.origin is None:
            self.origin = GeoReference(lat, lon, alt)
            events.append(VehicleEvent("origin", f"NED origin at {lat:.7f}, {lon:.7f}, {alt:.1f} m"))
        self.last_gps_alt_m = alt
        n, e, d = self.origin.to_ned(lat, lon, alt)
        vel = None
        if m.vel != 65535 and m.cog != 65535:
            speed, course = m.vel * 0.01, math.radians(m.cog * 0.01)
            vel = np.array([speed * math.cos(course), speed * math.sin(course), math.nan])
        std = None
        h_acc, v_acc = getattr(m, "h_acc", 0), getattr(m, "v_acc", 0)  # MAVLink 2 extensions, mm; 0: unknown
        if h_acc and v_acc:
            std = (h_acc * 1e-3, v_acc * 1e-3)
        self.accepted["GPS_RAW_INT"] += 1
        return events + [GpsMeasurement(t, np.array([n, e, d]), vel, std)]

    def _gps_time_s(self, time_us: int) -> tuple[float | None, list]:
        """A fix's time on the vehicle clock (s), from boot time as is or from UTC through the offset
        (None while there is nothing to map UTC with: no SYSTEM_TIME and no IMU sample yet)."""
        events = []
        if time_us <= UTC_THRESHOLD_US:
            if self.gps_time_base != "boot":
                self.gps_time_base = "boot"
                events.append(VehicleEvent("gps_time", "GPS fixes stamped in boot time again"))
            stamp_s = time_us * 1e-6
            lag = self._lag_behind_imu(stamp_s)
            if lag is not None:
                events += self._gps_stamp_lag(lag)
            return stamp_s - self.gps_delay_s, events
        if self.gps_time_base != "utc":
            self.gps_time_base = "utc"
            events.append(VehicleEvent("gps_time", "GPS fixes stamped in UTC: mapped onto the vehicle clock by "
                                       + ("SYSTEM_TIME" if self.utc_offset_source == "SYSTEM_TIME"
                                          else "their arrival (until SYSTEM_TIME is heard)")))
        imu_t = self._last_t.get("imu")
        if imu_t is not None:
            self._utc_by_arrival.append(time_us - imu_t * 1e6)  # short of the true offset by the fix's latency
        arrival = max(self._utc_by_arrival) if self._utc_by_arrival else None
        system = min(self._utc_by_system_time) if self._utc_by_system_time else None
        if system is not None and arrival is not None:
            # the fixes' least latency, where SYSTEM_TIME is the GPS's clock; held from the first fix, so that
            # a refused clock never maps a fix (a switch later would step the fixes' time)
            gap_s = (system - arrival) * 1e-6
            trusted = -SYSTEM_TIME_SLACK_S <= gap_s <= GPS_LATENCY_MAX_S
            if trusted and self.system_time_off_s is not None and len(self._utc_by_arrival) >= UTC_RETRUST_FIXES:
                events.append(VehicleEvent("gps_time", "SYSTEM_TIME agrees with the GPS fixes again: they are "
                                                       "mapped onto the vehicle clock by it"))
                self.system_time_off_s = None
            elif not trusted and self.system_time_off_s is None:
                events.append(VehicleEvent("gps_time", f"SYSTEM_TIME's clock is {gap_s:+.2f} s off the GPS fixes' "
                                                       "own (the autopilot's clock is not the receiver's): fixes "
                                                       "mapped onto the vehicle clock by their arrival"))
                self.system_time_off_s = gap_s
        if system is not None and self.system_time_off_s is None:
            self._utc_offset_us, self.utc_offset_source = system, "SYSTEM_TIME"
        elif arrival is not None:
            self._utc_offset_us, self.utc_offset_source = arrival, "arrival"
        else:
            return None, events
        return (time_us - self._utc_offset_us) * 1e-6, events

    def _servo_output_raw(self, m) -> list:
        if m.port != self.motor_port:
            return []  # another bank of outputs (servos, or PX4's other port): not the motors
        pwm = self._motor_pwm([getattr(m, f) for f in self._motor_fields])
        if pwm is None:
            return self.reject("motor_out_of_range")
        return self._motors_at(self._unwrap_u32_us(int(m.time_usec)), self.motors.pwm_to_rotor_thrust(pwm),
                               "SERVO_OUTPUT_RAW", pwm)

    def _actuator_output_status(self, m) -> list:
        """ACTUATOR_OUTPUT_STATUS (375): PX4's outputs 1..32 in the driver's units, with a uint64 time, of
        output instance 0 only (PX4's stream): motors on another port are not in it."""
        if self.motor_port != 0:
            return self.reject("motor_port_not_in_actuator_output_status")
        values = [m.actuator[i] for i in self._motor_index]
        if not math.isfinite(sum(values)):
            return self.reject("motor_out_of_range")
        pwm = self._motor_pwm(values)
        if pwm is None:
            return self.reject("motor_out_of_range")
        return self._motors_at(m.time_usec * 1e-6, self.motors.pwm_to_rotor_thrust(pwm), "ACTUATOR_OUTPUT_STATUS", pwm)

    def _esc_status(self, m) -> list:
        """ESC_STATUS (291, PX4): the speeds of four ESCs from ``index``, rpm (negative in reverse), with the
        time of the ESC report (boot time, or UTC by magnitude as GPS_RAW_INT's)."""
        time_us = int(m.time_usec)
        if time_us > UTC_THRESHOLD_US:
            if self._utc_offset_us is None:
                return self.reject("esc_utc_unmapped")
            time_us -= int(self._utc_offset_us)
        group = int(m.index) // ESC_GROUP
        if self.motors.rotor_count > ESC_GROUP:
            rpm = tuple(int(v) for v in m.rpm)
            if group == 0:
                self._esc_batch0 = (time_us, rpm)
            elif group == 1:
                repeated = self._esc_batch0 == (time_us, rpm) and any(rpm)
                self._esc_repeats = self._esc_repeats + 1 if repeated else 0
                if repeated:  # ESCs 5-8 are not known: the set is not read, and the stream is said unusable once
                    self._esc_rpm[:] = np.nan
                    self.reject("esc_batch_repeated")
                    if self._esc_repeats == ESC_REPEATS_TO_TELL and not self.esc_batches_repeat:
                        self.esc_batches_repeat = True
                        return [VehicleEvent("esc_unusable", "ESC_STATUS repeats ESCs 1-4 as 5-8 (PX4 before v1.16, "
                                                             "PR #23596): the ESCs past the fourth are not known")]
                    return []
        return self._esc_group(group, m.rpm, time_us * 1e-6, "ESC_STATUS", "ESC_STATUS")

    def _esc_telemetry(self, m) -> list:
        """ArduPilot's ESC_TELEMETRY_1_TO_4, _5_TO_8, ... (AP_ESC_Telem): the motors' mechanical rpm (SERVO_BLH_POLES
        applied), uint16, of ESCs indexed by output channel. The message has no time: it is put at the newest
        IMU sample's (it left the autopilot after it), late by up to a link latency."""
        imu_t = self._last_t.get("imu")
        if imu_t is None:
            return self.reject("esc_before_imu")
        kind = m.get_type()
        return self._esc_group(ESC_TELEMETRY_MESSAGES.index(kind), m.rpm, imu_t, kind, "ESC_TELEMETRY")

    def _esc_group(self, group: int, rpm, t: float, kind: str, order: str) -> list:
        """One message's four ESC speeds; a MotorMeasurement once the group holding the last motor's ESC
        arrives with every motor's speed known."""
        values = np.asarray(rpm, dtype=float)
        if len(values) != ESC_GROUP or not np.all(np.isfinite(values)) or np.max(np.abs(values)) > RPM_LIMIT:
            return self.reject("esc_rpm_out_of_range")
        lo = group * ESC_GROUP
        n = len(self._esc_rpm)
        if lo >= n:
            return []  # ESCs no motor is on
        self._esc_rpm[lo:lo + ESC_GROUP] = values[:n - lo]
        escs = self._esc_of_rotor[order]
        if group != max(escs) // ESC_GROUP:
            return []
        rotor_rpm = self._esc_rpm[list(escs)]
        if np.isnan(rotor_rpm).any():
            return []  # a group not heard yet
        out = self._motors_at(t, self.motors.rpm_to_rotor_thrust(rotor_rpm), kind, rotor_rpm=rotor_rpm)
        if out:
            self._esc_rpm[:] = np.nan  # each set from messages of one report
        return out

    def _motor_pwm(self, raw: list) -> np.ndarray | None:
        """The outputs as PWM in the motor model's range (None when one is out of its encoding's range)."""
        if self._motor_code is None:
            if min(raw) < PWM_RANGE_US[0] or max(raw) > PWM_RANGE_US[1]:
                return None
            return np.array(raw, dtype=float)
        stop, low, high = self._motor_code
        v = np.array(raw, dtype=float)
        if self._motor_disarmed is not None:
            v[v == self._motor_disarmed] = stop
        if v.min() < stop or v.max() > high:
            return None
        throttle = np.clip((v - low) / (high - low), 0.0, 1.0)
        mm = self.motors
        return mm.pwm_min_us + (mm.pwm_max_us - mm.pwm_min_us) * throttle

    def _motors_at(self, t: float, rotor_thrust_n: np.ndarray, kind: str, pwm: np.ndarray | None = None,
                   rotor_rpm: np.ndarray | None = None) -> list:
        """The motors at ``t`` (time-checked as a stream) from their rotor thrusts: the outputs' ``pwm``, or
        ESC telemetry's ``rotor_rpm``."""
        ok, events = self._check_time("motors", t)
        if not ok:
            return []
        lag = self._lag_behind_imu(t)
        if lag is not None:
            self.motor_arrival_lag.add(lag)
        f, M = self.motors.rotor_thrust_to_wrench(rotor_thrust_n)
        self.accepted[kind] += 1
        return events + [MotorMeasurement(t, np.empty(0) if pwm is None else pwm, float(f), np.asarray(M),
                                          rotor_rpm)]

    def _local_position_ned(self, m) -> list:
        """The autopilot's velocity; its position is in the autopilot's own local frame, not ours: unused."""
        v = [float(m.vx), float(m.vy), float(m.vz)]
        if not math.isfinite(sum(v)) or max(map(abs, v)) > VELOCITY_LIMIT_MPS:
            return self.reject("velocity_invalid")
        t = m.time_boot_ms * 1e-3
        ok, events = self._check_time("velocity", t)
        if not ok:
            return []
        self.accepted["LOCAL_POSITION_NED"] += 1
        return events + [VelocityMeasurement(t, np.array(v))]

    def _attitude_quaternion(self, m) -> list:
        q = np.array([m.q1, m.q2, m.q3, m.q4], dtype=float)
        if not np.all(np.isfinite(q)) or abs(float(q @ q) - 1.0) > 0.1:
            return self.reject("attitude_invalid")
        self.accepted["ATTITUDE_QUATERNION"] += 1
        return [AttitudeMeasurement(m.time_boot_ms * 1e-3, q / math.sqrt(float(q @ q)))]
