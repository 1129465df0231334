"""The SITL vehicle on a MAVLink link: it plays a PX4 quadrotor to the spec/vehicle-interface.md contract.

Each 5 ms step of vehicle time: the controller flies on the vehicle's own estimate (truth plus
Gauss-Markov errors, as an autopilot flies on its EKF), the plant flies the thrust of the PWM it
reports (motor saturation included), and the sensors sample. Then every stream that is due is sent,
incoming commands are answered, and the loop sleeps until ``start + t / speed`` on the monotonic clock,
so that pacing never drifts. Ground truth goes only to the truth MCAP file, never on the link.
"""

from __future__ import annotations

import math
import os
import struct
import time
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing, before pymavlink picks its dialect
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega  # noqa: E402

from companion.logs.writer import JsonMcapWriter, vector_schema  # noqa: E402
from companion.model import so3  # noqa: E402
from companion.model.state import RigidBodyState  # noqa: E402
from sitl_stub.parameters import param_value_message, vehicle_parameters  # noqa: E402
from sitl_stub.scenario import Fault, Scenario  # noqa: E402
from sitl_stub.sensors import LowPass2, MotorSpec, NormalDraws  # noqa: E402
from sitl_stub.simulation import Simulation  # noqa: E402

mavlink = mavutil.mavlink
MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_GPS_RAW_INT = mavlink.MAVLINK_MSG_ID_GPS_RAW_INT
MSG_SERVO_OUTPUT_RAW = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
MSG_ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_RAW_IMU = mavlink.MAVLINK_MSG_ID_RAW_IMU
MSG_SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
MSG_ESC_STATUS = 291  # common.xml's; not in the common.xml pymavlink 2.4.50 ships
MSG_ESC_TELEMETRY = ardupilotmega.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4
STREAMS = (MSG_HEARTBEAT, MSG_HIGHRES_IMU, MSG_GPS_RAW_INT, MSG_SERVO_OUTPUT_RAW, MSG_ATTITUDE_QUATERNION)
# The most the loop catches up in one go after falling behind its schedule (a loaded machine); beyond it
# the schedule moves on, see run().
MAX_CATCH_UP_S = 0.02
NAMES = {MSG_HEARTBEAT: "HEARTBEAT", MSG_HIGHRES_IMU: "HIGHRES_IMU", MSG_GPS_RAW_INT: "GPS_RAW_INT",
         MSG_SERVO_OUTPUT_RAW: "SERVO_OUTPUT_RAW", MSG_ATTITUDE_QUATERNION: "ATTITUDE_QUATERNION",
         MSG_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE", MSG_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
         MSG_RAW_IMU: "RAW_IMU", MSG_SYSTEM_TIME: "SYSTEM_TIME", MSG_ESC_STATUS: "ESC_STATUS",
         MSG_ESC_TELEMETRY: "ESC_TELEMETRY_1_TO_4"}
# the streams PX4 thins when a link's budget is exceeded (commands' answers and parameters are not)
THINNED = (MSG_HIGHRES_IMU, MSG_GPS_RAW_INT, MSG_SERVO_OUTPUT_RAW, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED,
           MSG_EXTENDED_SYS_STATE, MSG_SYSTEM_TIME, MSG_ESC_STATUS, MSG_ESC_TELEMETRY)
UTC_AT_BOOT_US = 1_797_000_000_000_000  # the time a "px4 main" vehicle has from its receiver (December 2026)
# the SITL's rotors, where the airframe gives no thrust_coeff_n_s2: T_max at this speed
ROTOR_RPM_AT_THRUST_MAX = 12000.0


class EscStatusMessage(mavlink.MAVLink_message):
    """ESC_STATUS (291) as MAVLink's common.xml defines it, packed for the link: uint64 time_usec, int32
    rpm[4], float voltage[4], float current[4], uint8 index, in that (wire) order; CRC_EXTRA 10."""

    def __init__(self, index: int, time_usec: int, rpm: list[int], voltage_v: float):
        super().__init__(MSG_ESC_STATUS, "ESC_STATUS")
        self.index, self.time_usec, self.rpm, self.voltage_v = index, time_usec, rpm, voltage_v

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, 10, struct.pack("<Q4i4f4fB", self.time_usec, *self.rpm, *[self.voltage_v] * 4,
                                               *[0.0] * 4, self.index), force_mavlink1=force_mavlink1)


@dataclass(frozen=True)
class AutopilotProfile:
    """How the SITL's MAVLink differs from the contract, as a real autopilot's does (vehicle-interface.md,
    "Real autopilots differ"); the default is the contract itself (PX4 1.14 with PWM outputs)."""

    autopilot: str = "px4"  # px4 or ardupilot: the HEARTBEAT's autopilot field
    firmware: str = "1.14"
    gps_utc: bool = False  # GPS_RAW_INT stamped in UTC (PX4 main), with SYSTEM_TIME at 1 Hz
    motor_encoding: str = "pwm"  # pwm, dshot (PX4: 0 stop, 1..1999) or dronecan (PX4's ESC command 0..8191)
    highres_imu: bool = True  # ArduPilot 4.5: no HIGHRES_IMU (the request is DENIED), RAW_IMU instead
    # ArduPilot: GPS_RAW_INT on the vehicle's clock at the requested rate, repeating the last fix when the
    # receiver is slower, stamped with the fix's boot time in whole ms; SERVO_OUTPUT_RAW of port 1 too
    gps_clocked: bool = False
    servo_port1: bool = False
    imu_lowpass_hz: float = 0.0  # ArduPilot: its IMU messages low-passed (INS_ACCEL_FILTER, INS_GYRO_FILTER)
    # ArduPilot: its IMU messages carry what its calibration left of the sensors' offsets (its EKF's bias
    # estimate is not taken out: GCS_Common.cpp send_raw_imu); PX4's HIGHRES_IMU has EKF2's biases taken out
    imu_accel_bias_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_gyro_bias_rps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # ESC telemetry, sent when asked for (PX4: ESC_STATUS from bidirectional DShot or DroneCAN ESCs; ArduPilot:
    # ESC_TELEMETRY_1_TO_4 ...): each rotor's speed as it turns (battery sag included); else the request is
    # DENIED, as from a vehicle on PWM ESCs
    esc_telemetry: bool = False
    # GPS_RAW_INT stamped as the firmware stamps a fix on its own clock: PX4 with gps.timestamp (the driver's
    # publish time: streams/GPS_RAW_INT.hpp), ArduPilot with last_fix_time_ms (its arrival: AP_GPS
    # send_mavlink_gps_raw), the receiver's latency in both; a fix in UTC (PX4 main) is the receiver's time
    # of the fix. False: the fix's sample time (the contract: sitl-stub --gps-stamp sample)
    gps_stamp_arrival: bool = True

    @property
    def version(self) -> tuple[int, int, int, int]:
        """AUTOPILOT_VERSION's (major, minor, patch, FIRMWARE_VERSION_TYPE): "main" is PX4's development line
        after v1.17 (type 0: dev), a numbered firmware its official release."""
        if self.firmware == "main":
            return (1, 18, 0, 0)
        major, minor = (int(x) for x in self.firmware.split(".")[:2])
        return (major, minor, 0, 255)

    @property
    def gps_stamped_late(self) -> bool:
        """A fix's stamp carries the receiver's latency (on the boot clock, as the firmware stamps it)."""
        return self.gps_stamp_arrival and not self.gps_utc


# what an accelerometer calibration (INS_ACCOFFS) leaves, and the gyros a while after their calibration at boot
# (INS_GYR_CAL) with the vehicle still
ARDUPILOT_ACCEL_BIAS_MPS2 = (0.10, -0.08, 0.12)
ARDUPILOT_GYRO_BIAS_RPS = (0.0005, -0.0004, 0.0003)
SITL_PROFILES = {("px4", "1.14"): AutopilotProfile(), ("px4", "main"): AutopilotProfile(firmware="main", gps_utc=True,
                                                                                       motor_encoding="dshot",
                                                                                       esc_telemetry=True),
                 ("ardupilot", "4.5"): AutopilotProfile("ardupilot", "4.5", highres_imu=False, gps_clocked=True,
                                                        servo_port1=True, imu_lowpass_hz=20.0,
                                                        imu_accel_bias_mps2=ARDUPILOT_ACCEL_BIAS_MPS2,
                                                        imu_gyro_bias_rps=ARDUPILOT_GYRO_BIAS_RPS),
                 ("ardupilot", "4.6"): AutopilotProfile("ardupilot", "4.6", gps_clocked=True, servo_port1=True,
                                                        imu_lowpass_hz=20.0, esc_telemetry=True,
                                                        imu_accel_bias_mps2=ARDUPILOT_ACCEL_BIAS_MPS2,
                                                        imu_gyro_bias_rps=ARDUPILOT_GYRO_BIAS_RPS)}


def open_link(url: str, sysid: int):
    """A pymavlink connection for a mavutil-style URL, or ``/dev/ttyX:BAUD`` for a serial device."""
    baud = 57600
    device = url
    if url.startswith("/dev/") and ":" in url:
        device, baud_text = url.rsplit(":", 1)
        baud = int(baud_text)
    return mavutil.mavlink_connection(device, baud=baud, source_system=sysid, source_component=1,
                                      dialect="common", autoreconnect=True)


@dataclass
class Stream:
    default_interval_s: float | None  # None: one message per sample as it is produced
    interval_s: float | None = None
    next_due_s: float = 0.0
    enabled: bool = True


@dataclass
class LinkStats:
    sent: dict[str, int] = field(default_factory=dict)
    bytes_sent: int = 0
    received: int = 0
    commands: int = 0
    late_steps: int = 0
    thinned: int = 0  # stream messages left out to keep within the link budget (PX4's MAV_n_RATE)
    max_lag_s: float = 0.0


class SitlVehicle:
    def __init__(self, scenario: Scenario, seed: int, link, sysid: int = 1, truth_path: str | None = None,
                 extra_faults: tuple[Fault, ...] = (), profile: AutopilotProfile = AutopilotProfile(),
                 parameter_overrides: dict | None = None):
        """``parameter_overrides``: parameters of the vehicle's set changed or added (sitl-stub --param)."""
        # the SITL's plant is physical: it flies the thrust of the PWM it reports
        scenario = scenario.copy(duration_s=math.inf,
                                 motors=MotorSpec(rate_hz=scenario.motors.rate_hz, realisation="pwm"))
        self.scenario = scenario
        self.profile = profile
        af = scenario.airframe
        hover = af.mass_kg * af.gravity_mps2 / (af.motors.rotor_count * af.motors.thrust_max_n)
        # the delay of a fix at its stamp: the receiver's latency where the SITL stamps as the firmware does
        stamp_delay_s = scenario.gps.latency_s if profile.gps_stamped_late else 0.0
        params = vehicle_parameters(profile.autopilot, af.motors, stamp_delay_s, profile.motor_encoding,
                                    parameter_overrides, profile.esc_telemetry, hover)
        self.parameters = list(params.items())
        # PX4: HIGHRES_IMU is the box-car mean over 1/IMU_INTEG_RATE, and cannot come faster
        integ_rate = params.get("IMU_INTEG_RATE", (1.0 / scenario.dt_s, 0))[0] if profile.autopilot == "px4" \
            else 1.0 / scenario.dt_s
        self._imu_box = max(1, int(round(1.0 / (max(float(integ_rate), 1.0) * scenario.dt_s))))
        self._imu_sum: list = [np.zeros(3), np.zeros(3), 0]
        # PX4: a MAVLink instance's whole budget (MAV_0_RATE, B/s; 0: none here); the streams are thinned
        # to fit it (a bucket of 0.1 s), the rest answered as ever
        self._budget_bps = float(params.get("MAV_0_RATE", (0, 0))[0]) if profile.autopilot == "px4" else 0.0
        self._budget_bytes = 0.1 * self._budget_bps
        self._dshot_min = float(params.get("DSHOT_MIN", (0.055, 0))[0])
        self._accel_bias = np.array(profile.imu_accel_bias_mps2)
        self._gyro_bias = np.array(profile.imu_gyro_bias_rps)
        self._imu_filter = LowPass2(profile.imu_lowpass_hz, 1.0 / scenario.dt_s, 6) if profile.imu_lowpass_hz \
            else None
        self.sim = Simulation(scenario, seed, record=False)
        self.controller = self.sim.make_controller()
        self.link = link
        self.mav = link.mav
        self.sysid = sysid
        self.faults = tuple(scenario.faults) + tuple(extra_faults)
        self.rng = np.random.default_rng([seed, 0xFA17])
        self.nav_rng = np.random.default_rng([seed, 0x5A7E])
        self.nav_err = [0.0] * 9
        e = scenario.nav_error  # the errors' first-order Gauss-Markov step over the vehicle's dt
        phi = math.exp(-self.sim.dt / e.tau_s)
        self._nav_gm = (phi, tuple((np.repeat([e.pos_m, e.vel_mps, e.att_rad], 3) * math.sqrt(1 - phi * phi)).tolist()))
        self._nav_draws = NormalDraws(self.nav_rng, 9)
        self.stats = LinkStats()
        self.boot_origin_s = 0.0
        self._held: bytes | None = None
        self._last_fix = None
        self._last_pwm = np.full(scenario.airframe.motors.rotor_count, scenario.airframe.motors.pwm_min_us)
        self._last_imu = None
        self._said_landed_state: int | None = None
        self._last_nav: RigidBodyState | None = None
        gps_period = 1.0 / scenario.gps.rate_hz
        motor_period = 1.0 / scenario.motors.rate_hz
        self.streams = {
            MSG_HEARTBEAT: Stream(1.0),
            MSG_HIGHRES_IMU: Stream(None),
            MSG_GPS_RAW_INT: Stream(None),
            MSG_SERVO_OUTPUT_RAW: Stream(None),
            MSG_ATTITUDE_QUATERNION: Stream(0.02),
            MSG_LOCAL_POSITION_NED: Stream(0.1),  # the vehicle's own estimate, as PX4 streams it (10 Hz)
        }
        if not profile.highres_imu:  # ArduPilot 4.5: RAW_IMU (asked for, it comes at the IMU's rate)
            del self.streams[MSG_HIGHRES_IMU]
            self.streams[MSG_RAW_IMU] = Stream(None, enabled=False)
        if profile.gps_utc:
            self.streams[MSG_SYSTEM_TIME] = Stream(1.0)
        mm = scenario.airframe.motors
        self._esc_k = mm.thrust_coeff_n_s2 or mm.thrust_max_n / (ROTOR_RPM_AT_THRUST_MAX * math.pi / 30.0) ** 2
        self._esc_message = MSG_ESC_TELEMETRY if profile.autopilot == "ardupilot" else MSG_ESC_STATUS
        if profile.esc_telemetry:  # PX4's onboard mode streams ESC_STATUS at 10 Hz; ArduPilot's SRn_EXTRA3 is 0
            self.streams[self._esc_message] = Stream(None, interval_s=0.1) if profile.autopilot == "px4" else \
                Stream(None, enabled=False)
        if scenario.ground is not None:
            # a vehicle with a ground phase has a land detector (PX4's vehicle_land_detected); one that
            # starts in the air has none to stream, and refuses the request, as before
            self.streams[MSG_EXTENDED_SYS_STATE] = Stream(1.0)
        self._native_period = {MSG_HIGHRES_IMU: scenario.dt_s * self._imu_box, MSG_RAW_IMU: scenario.dt_s,
                               MSG_GPS_RAW_INT: gps_period, MSG_SERVO_OUTPUT_RAW: motor_period,
                               MSG_ESC_STATUS: motor_period, MSG_ESC_TELEMETRY: motor_period}
        if profile.gps_clocked:  # sent at whatever rate is asked, the last fix again if no new one
            del self._native_period[MSG_GPS_RAW_INT]
            self.streams[MSG_GPS_RAW_INT] = Stream(gps_period)  # until asked otherwise, at the receiver's rate
        self.truth = JsonMcapWriter(truth_path, profile="sitl-truth") if truth_path else None
        if self.truth:
            self._open_truth()

    # ------------------------------------------------------------------ truth
    def _open_truth(self) -> None:
        w = self.truth
        w.add_channel("/truth/state", "sitl.TruthState", vector_schema("TruthState", {
            "t_s": "number", "boot_us": "number", "pos_ned": "array", "vel_ned": "array", "quat_wxyz": "array",
            "rate_body": "array", "wind_ned": "array", "thrust_n": "number", "moment_body_nm": "array",
            "rotor_thrust_n": "array", "specific_force_body": "array"}))
        w.add_channel("/truth/imu", "sitl.ImuSample", vector_schema("ImuSample", {
            "t_s": "number", "boot_us": "number", "accel_body": "array", "gyro_body": "array"}))
        w.add_channel("/truth/gps", "sitl.GpsFix", vector_schema("GpsFix", {
            "t_sample_s": "number", "t_arrival_s": "number", "boot_us": "number", "pos_ned": "array",
            "vel_ned": "array", "lat_deg": "number", "lon_deg": "number", "alt_m": "number"}))
        w.add_channel("/truth/motors", "sitl.MotorOutput", vector_schema("MotorOutput", {
            "t_s": "number", "boot_us": "number", "pwm_us": "array"}))
        w.add_channel("/truth/disturbance", "sitl.Disturbance", vector_schema("Disturbance", {
            "force_ned_n": "array", "torque_body_nm": "array"}))
        w.add_metadata("scenario", {"name": self.scenario.name, "description": self.scenario.description,
                                    "home": f"{self.scenario.home}", "sysid": str(self.sysid)})
        w.write("/truth/disturbance", 0, {"force_ned_n": self.sim.delta1.tolist(),
                                          "torque_body_nm": self.sim.delta2.tolist()})

    # ------------------------------------------------------------------ time
    def boot_us(self, t_s: float) -> int:
        return int(round((t_s - self.boot_origin_s) * 1e6))

    # ------------------------------------------------------------------ the loop
    def run(self, duration_s: float, speed: float = 1.0) -> LinkStats:
        sim, dt = self.sim, self.sim.dt
        n = math.inf if not math.isfinite(duration_s) else int(round(duration_s / dt))
        wall0 = time.monotonic()
        rebased_s = 0.0
        k = 0
        try:
            while k < n:
                self.step()
                k += 1
                self._poll()
                target = wall0 + sim.t_s / speed
                lag = time.monotonic() - target
                if lag < 0:
                    time.sleep(-lag)
                elif lag > dt:
                    self.stats.late_steps += 1
                    self.stats.max_lag_s = max(self.stats.max_lag_s, rebased_s + lag)
                    if lag > MAX_CATCH_UP_S:
                        # A vehicle keeps its pace: one that fell behind goes on late rather than send a
                        # burst, which would squeeze a stream's gap (a dropped stream, say) in wall time.
                        wall0 += lag
                        rebased_s += lag
        finally:
            if self._held is not None:
                self._write(self._held)
                self._held = None
            if self.truth:
                self.truth.close()
        return self.stats

    def _nav_state(self) -> RigidBodyState:
        """Truth plus first-order Gauss-Markov errors, ``e+ = phi e + sqrt(1 - phi^2) sigma n``, with the
        attitude's on the right, ``R exp(hat(e_att))``: what the vehicle's own EKF would give (in floats: a
        handful of numpy calls on 3-vectors cost more than the arithmetic)."""
        phi, gain = self._nav_gm
        draw = self._nav_draws.next()
        e = self.nav_err = [phi * a + g * n for a, g, n in zip(self.nav_err, gain, draw, strict=True)]
        x = self.sim.state_list()
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = x[6:15]
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = so3.exp_entries(e[6], e[7], e[8])
        rot = np.array([r00 * e00 + r01 * e10 + r02 * e20, r00 * e01 + r01 * e11 + r02 * e21,
                        r00 * e02 + r01 * e12 + r02 * e22, r10 * e00 + r11 * e10 + r12 * e20,
                        r10 * e01 + r11 * e11 + r12 * e21, r10 * e02 + r11 * e12 + r12 * e22,
                        r20 * e00 + r21 * e10 + r22 * e20, r20 * e01 + r21 * e11 + r22 * e21,
                        r20 * e02 + r21 * e12 + r22 * e22]).reshape(3, 3)
        return RigidBodyState(np.array([x[0] + e[0], x[1] + e[1], x[2] + e[2]]),
                              np.array([x[3] + e[3], x[4] + e[4], x[5] + e[5]]), rot, np.array(x[15:18]))

    def step(self) -> None:
        """One step of vehicle time: control, plant, sensors, and every stream that is due."""
        sim = self.sim
        self._last_nav = nav = self._nav_state()
        cmd = self.controller.update(nav, sim.reference(), sim.dt)
        samples = sim.step(cmd.thrust_n, cmd.moment_body_nm)
        t = samples.t_s
        for f in self.faults:
            if f.kind == "reboot" and f.start_s <= t < f.start_s + sim.dt - 1e-9:
                self.boot_origin_s = t  # the boot clock restarts at 0
        boot = self.boot_us(t)
        if self._budget_bps:
            self._budget_bytes = min(self._budget_bytes + self._budget_bps * self.sim.dt, 0.1 * self._budget_bps)
        accel = samples.accel_body_mps2 + self._accel_bias
        gyro = samples.gyro_body_rps + self._gyro_bias
        box = self._imu_sum
        box[0] = box[0] + accel
        box[1] = box[1] + gyro
        box[2] += 1
        imu_ready = box[2] == self._imu_box
        if self._imu_filter is not None:  # ArduPilot filters every sample, whatever it sends
            filtered = self._imu_filter.step(np.concatenate([accel, gyro]))
            box[0], box[1] = filtered[:3], filtered[3:]
        if imu_ready:
            self._last_imu = (boot, box[0] / box[2], box[1] / box[2])
            self._imu_sum = [np.zeros(3), np.zeros(3), 0]
        if samples.pwm_us is not None:
            self._last_pwm = samples.pwm_us
        truth = self.truth
        if truth:
            x = sim.state
            q = so3.to_quaternion_wxyz(x[6:15].reshape(3, 3))
            ns = int(round(t * 1e9))
            truth.write("/truth/state", ns, {
                "t_s": t, "boot_us": boot, "pos_ned": x[0:3].tolist(), "vel_ned": x[3:6].tolist(), "quat_wxyz": q,
                "rate_body": x[15:18].tolist(), "wind_ned": sim.wind_ned.tolist(), "thrust_n": float(sim.thrust_n),
                "moment_body_nm": np.asarray(sim.moment_nm).tolist(), "rotor_thrust_n": np.asarray(
                    sim.rotor_thrust_n).tolist(), "specific_force_body": sim.specific_force.tolist()})
            truth.write("/truth/imu", ns, {"t_s": t, "boot_us": boot, "accel_body": samples.accel_body_mps2.tolist(),
                                           "gyro_body": samples.gyro_body_rps.tolist()})
            if samples.pwm_us is not None:
                truth.write("/truth/motors", ns, {"t_s": t, "boot_us": boot, "pwm_us": samples.pwm_us.tolist()})
        for t_fix, t_arr, pos, vel in samples.gps:
            lat, lon, alt = self.scenario.home.to_geodetic(*pos)
            stamp = t_arr if self.profile.gps_stamped_late else t_fix
            self._last_fix = (self.boot_us(stamp), pos, vel, lat, lon, alt)
            if truth:
                truth.write("/truth/gps", int(round(t * 1e9)), {
                    "t_sample_s": t_fix, "t_arrival_s": t_arr, "boot_us": self.boot_us(t_fix), "pos_ned": pos.tolist(),
                    "vel_ned": vel.tolist(), "lat_deg": lat, "lon_deg": lon, "alt_m": alt})
            if not self.profile.gps_clocked:
                self._send_sampled(MSG_GPS_RAW_INT, t)
        self._send_due(t, samples, imu_ready)

    # ------------------------------------------------------------------ streams
    def _send_sampled(self, mid: int, t: float) -> None:
        """A sensor stream sends each sample as it is produced, decimated to the requested interval
        (never a stale sample on a clock of its own: that would add latency)."""
        st = self.streams.get(mid)
        if st is None or not st.enabled:
            return
        if st.interval_s is not None and t + 0.5 * self.sim.dt < st.next_due_s:
            return
        if st.interval_s is not None:
            st.next_due_s = max(st.next_due_s + st.interval_s, t + 0.5 * self.sim.dt)
        self._send_now(mid)

    def _send_due(self, t: float, samples, imu_ready: bool = True) -> None:
        tol = 0.5 * self.sim.dt
        if imu_ready:
            self._send_sampled(MSG_HIGHRES_IMU, t)
            self._send_sampled(MSG_RAW_IMU, t)
        if samples.pwm_us is not None:
            self._send_sampled(MSG_SERVO_OUTPUT_RAW, t)
            self._send_sampled(self._esc_message, t)
        clocked = (MSG_HEARTBEAT, MSG_ATTITUDE_QUATERNION, MSG_EXTENDED_SYS_STATE, MSG_LOCAL_POSITION_NED,
                   MSG_SYSTEM_TIME) + ((MSG_GPS_RAW_INT,) if self.profile.gps_clocked else ())
        for mid in clocked:  # on the vehicle's clock
            st = self.streams.get(mid)
            if st is None:
                continue
            if not st.enabled:
                continue
            if mid == MSG_EXTENDED_SYS_STATE and self.sim.landed_state != self._said_landed_state:
                st.next_due_s = t  # a land detector's change goes out at once, as PX4 publishes it
            interval = st.interval_s if st.interval_s is not None else st.default_interval_s
            if t + tol >= st.next_due_s:
                self._send_now(mid)
                st.next_due_s += interval
                if st.next_due_s <= t + tol:  # fell behind (a rate change): restart the schedule
                    st.next_due_s = t + interval

    def _send_now(self, mid: int) -> bool:
        if mid == MSG_HEARTBEAT:
            armed = self.sim.armed
            self._send(self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA if self.profile.autopilot == "ardupilot"
                else mavlink.MAV_AUTOPILOT_PX4,
                (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0) | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY), mid)
        elif mid == MSG_LOCAL_POSITION_NED:
            x = self._last_nav  # what the controller flies on: truth plus the estimate's errors
            if x is None:
                return False
            self._send(self.mav.local_position_ned_encode(
                self.boot_us(self.sim.t_s) // 1000 & 0xFFFFFFFF, *x.pos_ned.tolist(), *x.vel_ned.tolist()), mid)
        elif mid == MSG_EXTENDED_SYS_STATE:
            if mid not in self.streams:
                return False
            self._said_landed_state = self.sim.landed_state
            self._send(self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                          self._said_landed_state), mid)
        elif mid == MSG_HIGHRES_IMU:
            self._send_imu()
        elif mid == MSG_RAW_IMU:
            self._send_raw_imu()
        elif mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            major, minor, patch, kind = self.profile.version
            self._send(self.mav.autopilot_version_encode(
                mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                major << 24 | minor << 16 | patch << 8 | kind, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0), mid)
        elif mid == MSG_SYSTEM_TIME:
            boot = self.boot_us(self.sim.t_s)
            self._send(self.mav.system_time_encode(UTC_AT_BOOT_US + boot, boot // 1000 & 0xFFFFFFFF), mid)
        elif mid == MSG_GPS_RAW_INT:
            self._send_gps()
        elif mid == MSG_SERVO_OUTPUT_RAW:
            self._send_servo()
        elif mid in (MSG_ESC_STATUS, MSG_ESC_TELEMETRY):
            self._send_esc()
        elif mid == MSG_ATTITUDE_QUATERNION:
            x = self.sim.truth()
            q = so3.to_quaternion_wxyz(x.rot_body_to_ned)
            w = x.rate_body
            self._send(self.mav.attitude_quaternion_encode(
                self.boot_us(self.sim.t_s) // 1000 & 0xFFFFFFFF, q[0], q[1], q[2], q[3], w[0], w[1], w[2]), mid)
        else:
            return False
        return True

    def _send_imu(self) -> None:
        if self._last_imu is None:
            return
        boot, a, g = self._last_imu
        self._send(self.mav.highres_imu_encode(boot, a[0], a[1], a[2], g[0], g[1], g[2], 0.0, 0.0, 0.0,
                                               1013.25, 0.0, 0.0, 20.0, 0x3F), MSG_HIGHRES_IMU)

    def _send_raw_imu(self) -> None:
        """RAW_IMU as ArduPilot fills it: int16 mG (of 9.80665) and mrad/s, time in us."""
        if self._last_imu is None:
            return
        boot, a, g = self._last_imu
        mg = [min(max(round(v / 9.80665e-3), -32768), 32767) for v in a]
        mrad = [min(max(round(v * 1e3), -32768), 32767) for v in g]
        self._send(self.mav.raw_imu_encode(boot, *mg, *mrad, 0, 0, 0), MSG_RAW_IMU)

    def _send_servo(self) -> None:
        # the outputs at the instant of the stamp, as an autopilot reports them (not the last sample's)
        p = [int(v) for v in getattr(self.sim, "pwm_us", self._last_pwm)]
        if self.profile.motor_encoding != "pwm":  # the same throttle in the driver's units
            lo, hi = self.scenario.airframe.motors.pwm_min_us, self.scenario.airframe.motors.pwm_max_us
            throttle = [min(max((v - lo) / (hi - lo), 0.0), 1.0) for v in p]
            if self.profile.motor_encoding == "dshot":  # PX4: 0 stopped, DSHOT_MIN x 1999 at zero, 1999 full
                low = self._dshot_min * 1999.0
                p = [0 if v <= lo else int(round(low + u * (1999.0 - low))) for v, u in zip(p, throttle, strict=True)]
            else:  # DroneCAN ESC command 0..8191
                p = [int(round(u * 8191)) for u in throttle]
        p = (p + [0] * 16)[:16]
        t_us = self.boot_us(self.sim.t_s) & 0xFFFFFFFF
        self._send(self.mav.servo_output_raw_encode(t_us, 0, *p[:8], *p[8:16]), MSG_SERVO_OUTPUT_RAW)
        if self.profile.servo_port1:  # a large ArduPilot board's outputs 17-32: servos, not motors
            self._send(self.mav.servo_output_raw_encode(t_us, 1, *([1500] * 16)), MSG_SERVO_OUTPUT_RAW)

    def rotor_rpm(self) -> np.ndarray:
        """Each rotor's speed now, from the thrust it makes: rpm = 30 / pi sqrt(T / k)."""
        return np.sqrt(np.maximum(np.asarray(self.sim.rotor_thrust_n, float), 0.0) / self._esc_k) * (30.0 / math.pi)

    def _send_esc(self) -> None:
        """The ESCs' telemetry, four a message, ESC n on output n: PX4's ESC_STATUS (the ESC report's boot time),
        ArduPilot's ESC_TELEMETRY_1_TO_4, _5_TO_8 (no time; rpm in uint16)."""
        rpm = [int(round(v)) for v in self.rotor_rpm()]
        boot = self.boot_us(self.sim.t_s)
        # PX4 before v1.16 (PR #23596) copied ESCs 1-4 into every batch (streams/ESC_STATUS.hpp)
        repeats = self.profile.autopilot == "px4" and self.profile.version[:2] < (1, 16)
        for g in range(0, len(rpm), 4):
            four = (rpm[(0 if repeats else g):(4 if repeats else g + 4)] + [0] * 4)[:4]
            if self.profile.autopilot == "ardupilot":
                cls = (ardupilotmega.MAVLink_esc_telemetry_1_to_4_message,
                       ardupilotmega.MAVLink_esc_telemetry_5_to_8_message,
                       ardupilotmega.MAVLink_esc_telemetry_9_to_12_message)[g // 4]
                msg = cls([35] * 4, [1580] * 4, [900] * 4, [0] * 4, [min(v, 65535) for v in four], [0] * 4)
            else:
                msg = EscStatusMessage(g, boot, four, 15.8)
            self._send(msg, self._esc_message)

    def _send_gps(self) -> None:
        if self._last_fix is None:
            return
        boot, pos, vel, lat, lon, alt = self._last_fix
        if self.profile.gps_clocked:
            boot = boot // 1000 * 1000  # ArduPilot: the fix's time in ms
        if self.profile.gps_utc:
            boot += UTC_AT_BOOT_US  # PX4 main: the fix's UTC
        t = self.sim.t_s
        if any(f.kind == "gps_fix_loss" and f.active(t) for f in self.faults):
            msg = self.mav.gps_raw_int_encode(boot, mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 0, 0)
        else:
            ground = math.hypot(vel[0], vel[1])
            cog = (math.degrees(math.atan2(vel[1], vel[0])) % 360.0) * 100.0
            gps = self.scenario.gps
            msg = self.mav.gps_raw_int_encode(
                boot, mavlink.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round(alt * 1000.0)), 80, 120, int(round(ground * 100.0)), int(round(cog)) % 36000, 14,
                alt_ellipsoid=int(round(alt * 1000.0)), h_acc=int(round(gps.pos_noise_m * 1000)),
                v_acc=int(round(gps.alt_noise_m * 1000)), vel_acc=int(round(gps.vel_noise_mps * 1000)))
        self._send(msg, MSG_GPS_RAW_INT)

    # ------------------------------------------------------------------ sending, with faults
    def _send(self, msg, mid: int) -> None:
        t = self.sim.t_s
        name = NAMES.get(mid, str(mid))
        for f in self.faults:
            if f.kind == "drop_stream" and f.active(t) and f.message in ("ALL", name):
                return
        buf = bytearray(msg.pack(self.mav))
        if self._budget_bps and mid in THINNED:
            if len(buf) > self._budget_bytes:
                self.stats.thinned += 1
                return
            self._budget_bytes -= len(buf)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats.sent[name] = self.stats.sent.get(name, 0) + 1
        for f in self.faults:
            if not f.active(t):
                continue
            if f.kind == "corrupt":
                flips = self.rng.random(len(buf)) < f.rate
                for i in np.flatnonzero(flips):
                    buf[i] ^= int(self.rng.integers(1, 256))
            elif f.kind == "duplicate" and self.rng.random() < f.rate:
                self._write(bytes(buf))
            elif f.kind == "reorder" and self._held is None and self.rng.random() < f.rate:
                self._held = bytes(buf)
                return
        self._write(bytes(buf))
        if self._held is not None:
            self._write(self._held)
            self._held = None

    def _write(self, data: bytes) -> None:
        try:
            self.link.write(data)
            self.stats.bytes_sent += len(data)
        except OSError:
            pass  # a peer that is not there yet (udpin before the first datagram), or a link that dropped

    # ------------------------------------------------------------------ incoming
    def _poll(self) -> None:
        for _ in range(20):
            try:
                msg = self.link.recv_match(blocking=False)
            except (OSError, ValueError):
                return
            if msg is None:
                return
            self.stats.received += 1
            if msg.get_type() == "COMMAND_LONG":
                self._on_command(msg)
            elif msg.get_type() in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ"):
                self._on_parameter_request(msg)

    def _on_parameter_request(self, m) -> None:
        """The parameter protocol, read only: the whole list, or one by index or name."""
        if m.target_system not in (0, self.sysid) or m.target_component not in (0, 1):
            return
        n = len(self.parameters)
        if m.get_type() == "PARAM_REQUEST_LIST":
            wanted = range(n)
        else:
            name = m.param_id.rstrip("\0") if isinstance(m.param_id, str) else m.param_id.decode().rstrip("\0")
            by_name = [i for i, (k, _) in enumerate(self.parameters) if k == name]
            wanted = by_name if m.param_index < 0 else [m.param_index] if m.param_index < n else []
        bytewise = self.profile.autopilot == "px4"
        for i in wanted:
            name, (value, kind) = self.parameters[i]
            self._send(param_value_message(name, value, kind, i, n, bytewise), mavlink.MAVLINK_MSG_ID_PARAM_VALUE)

    def _too_fast(self, interval_us: float) -> bool:
        """ArduPilot refuses an interval its main loop cannot keep (GCS_Common.cpp cap_message_interval: the
        interval in whole ms times 800 under the loop period in us, SCHED_LOOP_RATE)."""
        if self.profile.autopilot != "ardupilot" or interval_us <= 0:
            return False
        loop_hz = next((float(v) for k, (v, _) in self.parameters if k == "SCHED_LOOP_RATE"), 400.0)
        return int(interval_us // 1000) * 800 < 1e6 / loop_hz

    def _on_command(self, m) -> None:
        if m.target_system not in (0, self.sysid) or m.target_component not in (0, 1):
            return
        self.stats.commands += 1
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(m.param1), m.param2
            st = self.streams.get(mid)
            if st is None or self._too_fast(interval_us):
                result = mavlink.MAV_RESULT_DENIED
            else:
                if interval_us < 0:
                    st.enabled = False
                elif interval_us == 0:
                    st.enabled, st.interval_s = True, None
                else:
                    native = self._native_period.get(mid, 0.0)
                    st.enabled = True
                    # a sensor cannot stream faster than it samples; at its own rate it sends every sample
                    interval = None if interval_us * 1e-6 <= native + 1e-9 and mid in self._native_period \
                        else max(interval_us * 1e-6, native)
                    effective = st.interval_s if st.interval_s is not None else st.default_interval_s
                    wanted = interval if interval is not None else st.default_interval_s
                    if wanted is None or effective is None or abs(wanted - effective) > 1e-9:
                        st.next_due_s = self.sim.t_s  # a new rate starts now; the same rate keeps its schedule
                    st.interval_s = interval
                result = mavlink.MAV_RESULT_ACCEPTED
        elif m.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result = mavlink.MAV_RESULT_ACCEPTED if self._send_now(int(m.param1)) else mavlink.MAV_RESULT_DENIED
        ack = self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self._send(ack, mavlink.MAVLINK_MSG_ID_COMMAND_ACK)
