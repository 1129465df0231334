"""``companion setup``: the service's [link], [estimator] and [airframe.motors] settings from the autopilot's
own parameters (read over MAVLink, or from an imported log's ``parameters`` record), and each vehicle
setting that would starve or hide the service, with the value to set.

What each parameter holds, from the autopilots' sources and docs (docs/autopilots.md):
- PX4: CA_ROTOR_COUNT; CA_ROTORn_PX, _PY (m, body FRD), _KM (yaw moment per thrust, m; positive for a
  CCW rotor), _CT (thrust at full command, N) for rotor n = 0..; PWM_MAIN_FUNCn / PWM_AUX_FUNCn (101 is
  motor 1); PWM_MAIN_TIMn / PWM_AUX_TIMn (-5..-2: DShot150..1200); PWM_MAIN_MINn/MAXn; UAVCAN_EC_FUNCn
  (DroneCAN ESCs); THR_MDL_FAC; MPC_THR_HOVER (the collective thrust that hovers, 0..1 of the rotors'
  full thrust, in thrust space: THR_MDL_FAC maps it to the signal); IMU_INTEG_RATE (Hz; HIGHRES_IMU
  cannot be faster); EKF2_GPS_DELAY (ms);
  MAV_n_CONFIG, MAV_n_MODE (2: onboard), MAV_n_RATE (B/s, 0: half the link's), MAV_n_FORWARD;
  DSHOT_BIDIR_EN, DSHOT_TEL_CFG (the ESCs' speed over DShot: ESC_STATUS).
- ArduPilot: FRAME_CLASS (1 quad, 2 hexa, 3 octa, 4 octaquad), FRAME_TYPE (0 plus, 1 X, 13 DJI X, 14
  clockwise X); SERVOn_FUNCTION (33 is motor 1); MOT_PWM_MIN/MAX (0: RC3_MIN/MAX); MOT_SPIN_MIN/MAX (the
  share of the PWM range where the thrust curve starts and ends); MOT_THST_EXPO (the curve, PX4's
  THR_MDL_FAC form); MOT_THST_HOVER (the thrust that hovers, 0..1 of the full thrust after the curve's
  linearisation; learnt in flight where MOT_HOVER_LEARN is 1 or 2); SCHED_LOOP_RATE (Hz; intervals
  faster than 0.8 x it are refused); GPS_DELAY_MS /
  GPS1_DELAY_MS (ms); SERVO_BLH_BDMASK, SERIALn_PROTOCOL = 16 (ESC telemetry: ESC_TELEMETRY_1_TO_4).

PX4 gives any layout rotor by rotor (CA_ROTORn_*), written as the motor model's rotor_px_m, rotor_py_m and
rotor_km_m (the quad X in PX4 order as arm_length_m and yaw_moment_coeff_m). ArduPilot names its layout
(FRAME_CLASS, FRAME_TYPE) without positions: its rotors' directions and spins are AP_MotorsMatrix's
(companion.model.motors.ARDUPILOT_FRAMES), at the motor model's arm length, said; a frame not in that
table is said and left out rather than written wrong. Where the ESCs report their speed,
``thrust_source = "esc_rpm"`` is written.

The rotors' full thrust (``thrust_max_n``) comes from the hover: with the vehicle's take-off mass m (no
parameter holds it: ``--mass-kg``), N rotors and the hover thrust fraction h (MPC_THR_HOVER, MOT_THST_HOVER),
``thrust_max_n = m g / (N h)``, so that the motor model at the autopilot's hover command carries the weight.
Not from PX4's CA_ROTORn_CT: the allocator uses it only relative to the others, its 6.5 N default is what
users keep, and a 2 kg quad then read 13 N at half thrust against 19.6 N of weight (issue 25).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.link.profiles import ARDUPILOT, PX4_AUX_STREAM_HINT
from companion.model.airframe import Airframe
from companion.model.motors import (
    ARDUPILOT_FRAMES,
    ROTOR_COUNT,
    ROTOR_SPIN,
    MotorModel,
    ardupilot_frame,
    rotor_positions,
)
from companion.service.config import LinkConfig

# What the service asks for, in bytes per second of MAVLink 2 (payload + 12 bytes of framing):
# HIGHRES_IMU 62 B at 200 Hz, SERVO_OUTPUT_RAW 37 B at 50 Hz, GPS_RAW_INT 52 B at 10 Hz,
# ATTITUDE_QUATERNION 48 B at 50 Hz, EXTENDED_SYS_STATE and SYSTEM_TIME at 1 Hz.
SERVICE_LINK_BPS = 74 * 200 + 49 * 50 + 64 * 10 + 60 * 50 + 14 + 24
PX4_MOTOR_FUNCTION = 101  # PWM_*_FUNCn: Motor 1
ARDUPILOT_MOTOR_FUNCTION = 33  # SERVOn_FUNCTION: Motor 1
ARDUPILOT_ESC_TELEMETRY_PROTOCOL = 16  # SERIALn_PROTOCOL: ESC telemetry (BLHeli's serial telemetry)
# ArduPilot has no parameter for the rotors' distance and yaw moment: the motor model's defaults
ARDUPILOT_ARM_M, ARDUPILOT_KM_M = MotorModel().arm_length_m, MotorModel().yaw_moment_coeff_m
GEOMETRY_TOLERANCE = 1e-3  # relative: a rotor position or coefficient that differs by more is not the quad X
ARDUPILOT_GPS_LAG_S = ARDUPILOT.gps_delay_default_s  # AP_GPS::get_lag where GPS_DELAY_MS is 0


@dataclass
class Setup:
    autopilot: str  # "px4" or "ardupilot"
    link: dict = field(default_factory=dict)
    estimator: dict = field(default_factory=dict)
    motors: dict = field(default_factory=dict)
    airframe: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # what was read, and from which parameter
    warnings: list[str] = field(default_factory=list)  # settings that starve or hide the service

    def toml(self, source: str) -> str:
        lines = [f"# companion-wind configuration from the {self.autopilot} parameters of {source}",
                 "# (companion setup). Check the [airframe] mass, inertia and drag: parameters do not hold them.", ""]
        for section, values in (("link", self.link), ("estimator", self.estimator), ("airframe", self.airframe),
                                ("airframe.motors", self.motors)):
            if not values:
                continue
            lines.append(f"[{section}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
            lines.append("")
        if self.warnings:
            lines.append("# settings on the vehicle to change:")
            lines += [f"#   {w}" for w in self.warnings]
        return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def setup_from_parameters(params: dict, autopilot: str, link: LinkConfig | None = None,
                          mass_kg: float | None = None) -> Setup:
    """The settings for a vehicle with these parameters (``autopilot`` "px4" or "ardupilot"); ``link``: the
    rates the service will ask for (the defaults without one); ``mass_kg``: the vehicle's take-off mass, for
    the rotors' full thrust from the hover (module docstring)."""
    link = link or LinkConfig()
    if mass_kg is not None and not (math.isfinite(mass_kg) and mass_kg > 0.0):
        raise ValueError(f"--mass-kg {mass_kg}: the vehicle's take-off mass, in kg, above 0")
    if autopilot == "px4":
        s = _px4(params, link)
        hover_name = "MPC_THR_HOVER"
        rotors = int(params.get("CA_ROTOR_COUNT", 0)) or len(s.link.get("motor_outputs", []))
    elif autopilot == "ardupilot":
        s = _ardupilot(params, link)
        hover_name = "MOT_THST_HOVER"
        rotors = len(s.link.get("motor_outputs", [])) or len(s.motors.get("rotor_px_m", [])) or ROTOR_COUNT
        if hover_name in params and not int(params.get("MOT_HOVER_LEARN", 2)):
            s.warnings.append("MOT_HOVER_LEARN = 0: MOT_THST_HOVER is not learnt in flight, and the thrust the "
                              "service derives from it is only as good as its setting")
    else:
        raise ValueError(f"autopilot {autopilot!r}: setup knows px4 and ardupilot")
    _hover_thrust(params, hover_name, rotors, mass_kg, s)
    return s


def _hover_thrust(p: dict, name: str, rotors: int, mass_kg: float | None, s: Setup) -> None:
    """``thrust_max_n = m g / (N h)`` from the hover thrust fraction h (module docstring)."""
    hover = float(p[name]) if name in p else math.nan
    if mass_kg is None:
        s.motors.pop("thrust_max_n", None)
        s.warnings.append(f"the rotors' full thrust needs the vehicle's take-off mass: give --mass-kg and setup "
                          f"derives it from {name} (thrust_max_n not written)")
        return
    s.airframe["mass_kg"] = round(float(mass_kg), 6)
    if not (0.0 < hover < 1.0) or rotors <= 0:
        s.motors.pop("thrust_max_n", None)
        s.warnings.append(f"{name} {'missing' if name not in p else f'= {hover:g}'}: the rotors' full thrust "
                          "cannot be derived from the hover (thrust_max_n not written)")
        return
    thrust_max = mass_kg * Airframe.gravity_mps2 / (rotors * hover)  # the weight the service's model flies
    s.motors["thrust_max_n"] = round(thrust_max, 4)
    s.notes.append(f"{name} = {hover:g} with {rotors} rotors and {mass_kg:g} kg: thrust_max_n = "
                   f"{thrust_max:.3f} N a rotor (m g / (N h))")


def _geometry(px, py, km, ct, s: Setup, source: str) -> None:
    """The motor model's layout from rotor positions (body FRD, m), yaw moments per thrust (m, positive
    CCW) and full thrusts (N): the quad X as arm length and yaw coefficient when it is one (PX4 order),
    else rotor by rotor."""
    n = len(px)
    pos = np.column_stack([px, py])
    arm = float(np.mean(np.hypot(pos[:, 0], pos[:, 1])))
    km_abs = float(np.mean(np.abs(km)))
    quad_x = n == ROTOR_COUNT and arm > 0 and \
        np.max(np.abs(pos - rotor_positions(arm)[:, :2])) <= GEOMETRY_TOLERANCE * arm and \
        np.all(np.sign(km) == ROTOR_SPIN) and np.max(np.abs(np.abs(km) - km_abs)) <= GEOMETRY_TOLERANCE * km_abs
    if quad_x:
        s.motors["arm_length_m"] = round(arm, 6)
        s.motors["yaw_moment_coeff_m"] = round(km_abs, 6)
        s.notes.append(f"quad X from {source}: arm {arm:.4f} m, yaw moment {km_abs:.4f} m")
    else:
        s.motors["rotor_px_m"] = [float(v) for v in px]
        s.motors["rotor_py_m"] = [float(v) for v in py]
        s.motors["rotor_km_m"] = [float(v) for v in km]
        s.notes.append(f"{n} rotors from {source}, rotor by rotor")
    if ct is not None and np.max(np.abs(np.asarray(ct) - ct[0])) > GEOMETRY_TOLERANCE * abs(ct[0]):
        s.warnings.append(f"{source}: rotors of different thrust ({list(ct)}): the motor model gives them one "
                          "thrust_max_n")


def _px4(p: dict, link: LinkConfig) -> Setup:
    s = Setup("px4")
    s.link["autopilot"] = "px4"
    count = int(p.get("CA_ROTOR_COUNT", 0))
    if count:
        rotors = range(count)
        ct = [float(p[f"CA_ROTOR{i}_CT"]) for i in rotors] if all(f"CA_ROTOR{i}_CT" in p for i in rotors) else None
        _geometry([float(p.get(f"CA_ROTOR{i}_PX", 0.0)) for i in rotors],
                [float(p.get(f"CA_ROTOR{i}_PY", 0.0)) for i in rotors],
                np.array([float(p.get(f"CA_ROTOR{i}_KM", 0.0)) for i in rotors]), ct, s,
                f"CA_ROTOR_COUNT = {count}, CA_ROTORn_PX/PY/KM/CT")
    else:
        s.warnings.append("no CA_ROTOR_COUNT: not a PX4 multicopter with control allocation (v1.13+)")
    if "THR_MDL_FAC" in p:
        s.motors["thrust_curve_fac"] = round(float(p["THR_MDL_FAC"]), 6)
    _px4_outputs(p, s)
    encoding = s.link.get("motor_encoding")
    if encoding == "dshot" and (int(p.get("DSHOT_BIDIR_EN", 0)) or int(p.get("DSHOT_TEL_CFG", 0))):
        _esc_telemetry(s, "DShot telemetry (DSHOT_BIDIR_EN / DSHOT_TEL_CFG): ESC_STATUS")
    elif encoding == "dronecan":
        _esc_telemetry(s, "DroneCAN ESCs report their speed: ESC_STATUS")
    rate = float(p.get("IMU_INTEG_RATE", 200))
    if rate < link.imu_rate_hz:
        s.warnings.append(f"IMU_INTEG_RATE = {rate:g}: HIGHRES_IMU cannot be faster; set IMU_INTEG_RATE = "
                          f"{link.imu_rate_hz:g}")
    if "EKF2_GPS_DELAY" in p:
        delay_s = float(p["EKF2_GPS_DELAY"]) * 1e-3
        s.estimator["fusion_horizon_s"] = round(max(0.12, delay_s + 0.02), 3)
        s.link["gps_delay_s"] = round(delay_s, 4)
        s.notes.append(f"EKF2_GPS_DELAY = {p['EKF2_GPS_DELAY']:g} ms: PX4 stamps a fix with its publish time, so "
                       "gps_delay_s takes it out of the fix's time (not of a fix in UTC); the fusion horizon covers it")
    _px4_mavlink_instances(p, s)
    return s


def _px4_outputs(p: dict, s: Setup) -> None:
    """The motors' output bank, channels and encoding from the output functions and timers."""
    for group, port, timers in (("PWM_MAIN", 0, "PWM_MAIN_TIM"), ("PWM_AUX", 1, "PWM_AUX_TIM")):
        motors = {int(v) - PX4_MOTOR_FUNCTION + 1: int(k[len(group) + 5:]) for k, v in p.items()
                  if k.startswith(group + "_FUNC") and k[len(group) + 5:].isdigit()
                  and PX4_MOTOR_FUNCTION <= int(v) < PX4_MOTOR_FUNCTION + 12}
        if not motors:
            continue
        s.link["motor_port"] = port
        s.link["motor_outputs"] = [motors[m] for m in sorted(motors)]
        rotors = int(p.get("CA_ROTOR_COUNT", len(motors)))
        if len(motors) != rotors:
            s.warnings.append(f"{group}_FUNCn hold {len(motors)} of the {rotors} motors: the service reads one "
                              "SERVO_OUTPUT_RAW port; put every motor on one bank")
        s.notes.append(f"motors on {group} outputs {s.link['motor_outputs']} ({group}_FUNCn = 101..)")
        if port == 1:
            s.warnings.append(f"motors on PX4's AUX outputs: {PX4_AUX_STREAM_HINT}")
        protocols = {int(v) for k, v in p.items() if k.startswith(timers) and k[len(timers):].isdigit()}
        dshot = {v for v in protocols if -5 <= v <= -2}
        if dshot:
            s.link["motor_encoding"] = "dshot"
            if "DSHOT_MIN" in p:
                s.link["dshot_min"] = round(float(p["DSHOT_MIN"]), 6)
            if protocols - dshot:
                s.warnings.append(f"{timers}n mix DShot and other protocols: check that the motors' timer "
                                  "groups are the DShot ones")
        else:
            s.link["motor_encoding"] = "pwm"
            mins = [float(p[f"{group}_MIN{c}"]) for c in s.link["motor_outputs"] if f"{group}_MIN{c}" in p]
            maxs = [float(p[f"{group}_MAX{c}"]) for c in s.link["motor_outputs"] if f"{group}_MAX{c}" in p]
            if mins and maxs:
                s.motors["pwm_min_us"] = float(np.median(mins))
                s.motors["pwm_max_us"] = float(np.median(maxs))
        return
    can = {int(v) - PX4_MOTOR_FUNCTION + 1: int(k[len("UAVCAN_EC_FUNC"):]) for k, v in p.items()
           if k.startswith("UAVCAN_EC_FUNC") and PX4_MOTOR_FUNCTION <= int(v) < PX4_MOTOR_FUNCTION + 12}
    if can:
        s.link["motor_encoding"] = "dronecan"
        s.link["motor_outputs"] = [can[m] for m in sorted(can)]
        s.warnings.append("motors on DroneCAN ESCs (UAVCAN_EC_FUNCn): check [link] motor_port, the "
                          "SERVO_OUTPUT_RAW port of the UAVCAN outputs")
        return
    s.warnings.append("no output function is a motor (PWM_MAIN_FUNCn, PWM_AUX_FUNCn, UAVCAN_EC_FUNCn = 101..)")


def _px4_mavlink_instances(p: dict, s: Setup) -> None:
    onboard = [n for n in range(4) if int(p.get(f"MAV_{n}_CONFIG", 0)) and int(p.get(f"MAV_{n}_MODE", -1)) == 2]
    if not onboard:
        s.warnings.append("no MAVLink instance in onboard mode (MAV_n_MODE = 2): set one on the companion's port")
    for n in onboard:
        budget = float(p.get(f"MAV_{n}_RATE", 0))
        if 0 < budget < 1.5 * SERVICE_LINK_BPS:
            s.warnings.append(f"MAV_{n}_RATE = {budget:g} B/s: the streams the service asks for need about "
                              f"{SERVICE_LINK_BPS} B/s besides PX4's own; set MAV_{n}_RATE = 0 (half the link's) "
                              f"or at least {int(math.ceil(2 * SERVICE_LINK_BPS / 1000.0) * 1000)}")
        if not int(p.get(f"MAV_{n}_FORWARD", 0)):
            s.notes.append(f"MAV_{n}_FORWARD = 0: QGroundControl sees our WIND_COV only on a link of its own "
                           "(companion run --out); set 1 to forward it through the autopilot")


def _esc_telemetry(s: Setup, source: str) -> None:
    """The ESCs report their rotors' speed: the thrust from it (docs/autopilots.md, "ESC telemetry")."""
    s.link["thrust_source"] = "esc_rpm"
    s.notes.append(f"{source}: thrust_source = \"esc_rpm\"; until [airframe.motors] thrust_coeff_n_s2 is known "
                   "the thrust is the outputs' and the telemetry is logged: run companion calibrate on a flight")


def _ardupilot_motor(function: int) -> int:
    """The motor number of an ArduPilot SERVOn_FUNCTION (33-40: motors 1-8, 82-85: motors 9-12), else 0."""
    if ARDUPILOT_MOTOR_FUNCTION <= function < ARDUPILOT_MOTOR_FUNCTION + 8:
        return function - ARDUPILOT_MOTOR_FUNCTION + 1
    if 82 <= function <= 85:
        return function - 82 + 9
    return 0


def _ardupilot(p: dict, link: LinkConfig) -> Setup:
    s = Setup("ardupilot")
    s.link["autopilot"] = "ardupilot"
    s.notes.append("RAW_IMU, SCALED_IMU and HIGHRES_IMU are not bias-corrected: [estimator] estimate_accel_bias "
                   "= \"auto\" estimates the offset (not the default: docs/autopilots.md); or calibrate it")
    frame_class, frame_type = int(p.get("FRAME_CLASS", 0)), int(p.get("FRAME_TYPE", 0))
    motors = {_ardupilot_motor(int(v)): int(k[5:-9]) for k, v in p.items()
              if k.startswith("SERVO") and k.endswith("_FUNCTION") and k[5:-9].isdigit() and _ardupilot_motor(int(v))}
    layout = ardupilot_frame(frame_class, frame_type, ARDUPILOT_ARM_M, ARDUPILOT_KM_M)
    if layout is None:
        known = ", ".join(f"{c}/{t}" for c, t in ARDUPILOT_FRAMES)
        s.warnings.append(f"FRAME_CLASS = {frame_class}, FRAME_TYPE = {frame_type}: not a frame setup knows "
                          f"(FRAME_CLASS/FRAME_TYPE {known}); give [airframe.motors] rotor_px_m, rotor_py_m, "
                          "rotor_km_m and [link] motor_outputs by hand")
    elif sorted(motors) != list(range(1, len(layout["rotor_px_m"]) + 1)):
        s.warnings.append(f"FRAME_CLASS = {frame_class}, FRAME_TYPE = {frame_type} has {len(layout['rotor_px_m'])} "
                          f"motors, SERVOn_FUNCTION assigns motors {sorted(motors)}: [link] motor_outputs not written")
    else:
        if (frame_class, frame_type) != (1, 1):  # the quad X is the motor model's default layout
            s.motors.update({k: list(v) for k, v in layout.items()})
            s.warnings.append(f"FRAME_CLASS = {frame_class}, FRAME_TYPE = {frame_type}: the rotors' directions and "
                              f"spins are ArduPilot's, their distance {ARDUPILOT_ARM_M} m and yaw moment "
                              f"{ARDUPILOT_KM_M} m are not parameters: scale rotor_px_m, rotor_py_m to the arm "
                              "you measure and rotor_km_m to the props'")
        outputs = [motors[m] for m in sorted(motors)]
        ports = {(c - 1) // 16 for c in outputs}
        if len(ports) != 1:
            s.warnings.append(f"motors on outputs {outputs}: across SERVO_OUTPUT_RAW ports 0 and 1, which the "
                              "service cannot read as one report")
        s.link["motor_port"] = ports.pop()
        s.link["motor_outputs"] = [(c - 1) % 16 + 1 for c in outputs]
        s.link["motor_encoding"] = "pwm"  # ArduPilot reports PWM us even with DShot ESCs
        s.notes.append(f"motors on outputs {outputs} (SERVOn_FUNCTION = 33..)")
    telemetry_ports = [k for k, v in p.items() if k.startswith("SERIAL") and k.endswith("_PROTOCOL")
                       and int(v) == ARDUPILOT_ESC_TELEMETRY_PROTOCOL]
    if int(p.get("SERVO_BLH_BDMASK", 0)) or telemetry_ports:
        _esc_telemetry(s, "ESC telemetry (SERVO_BLH_BDMASK bidirectional DShot, or SERIALn_PROTOCOL = 16): "
                          "ESC_TELEMETRY_1_TO_4")
    lo = float(p.get("MOT_PWM_MIN", 0)) or float(p.get("RC3_MIN", 1000))
    hi = float(p.get("MOT_PWM_MAX", 0)) or float(p.get("RC3_MAX", 2000))
    spin_min, spin_max = float(p.get("MOT_SPIN_MIN", 0.15)), float(p.get("MOT_SPIN_MAX", 0.95))
    s.motors["pwm_min_us"] = round(lo + spin_min * (hi - lo), 3)
    s.motors["pwm_max_us"] = round(lo + spin_max * (hi - lo), 3)
    s.notes.append(f"PWM range {lo:g}..{hi:g} us with MOT_SPIN_MIN/MAX {spin_min:g}/{spin_max:g}: the thrust "
                   "curve spans the spin range")
    if "MOT_THST_EXPO" in p:
        s.motors["thrust_curve_fac"] = round(float(p["MOT_THST_EXPO"]), 6)
    if "INS_ACCEL_FILTER" in p:
        s.link["imu_filter_hz"] = float(p["INS_ACCEL_FILTER"])
        s.notes.append(f"INS_ACCEL_FILTER = {p['INS_ACCEL_FILTER']:g} Hz: the IMU is low-passed; its delay is taken "
                       "out of the IMU's time")
    if "INS_GYRO_FILTER" in p and float(p["INS_GYRO_FILTER"]) != float(p.get("INS_ACCEL_FILTER", -1)):
        s.link["gyro_filter_hz"] = float(p["INS_GYRO_FILTER"])
        s.notes.append(f"INS_GYRO_FILTER = {p['INS_GYRO_FILTER']:g} Hz: the gyro's own low-pass; it is put at the "
                       "accelerometer's time (its notch filters are not modelled)")
    loop = float(p.get("SCHED_LOOP_RATE", 400))
    if 0.8 * loop < link.imu_rate_hz:
        s.warnings.append(f"SCHED_LOOP_RATE = {loop:g}: ArduPilot refuses intervals faster than 0.8 x it "
                          f"({0.8 * loop:g} Hz), the IMU is asked at {link.imu_rate_hz:g} Hz; "
                          "set SCHED_LOOP_RATE = 400")
    for name in ("GPS1_DELAY_MS", "GPS_DELAY_MS"):
        if name in p:
            # 0 is the driver's own lag (AP_GPS::get_lag: 0.1 s where it knows none; u-blox drivers say more)
            delay_s = float(p[name]) * 1e-3 or ARDUPILOT_GPS_LAG_S
            s.estimator["fusion_horizon_s"] = round(max(0.12, delay_s + 0.02), 3)
            s.link["gps_delay_s"] = round(delay_s, 4)
            s.notes.append(f"{name} = {p[name]:g} ms: ArduPilot stamps a fix with its arrival, so gps_delay_s = "
                           f"{delay_s:g} s takes it out; the fusion horizon covers it")
            break
    return s


def parameters_of_log(path: str) -> tuple[str, dict]:
    """(autopilot, parameters) of a log made by ``companion import`` (its import and parameters records)."""
    from companion.logs.reader import read_metadata

    meta = read_metadata(path)
    if "parameters" not in meta or "import" not in meta:
        raise ValueError(f"{path}: no parameters record (a log made by `companion import` has one)")
    autopilot = meta["import"].get("autopilot", "").lower()
    autopilot = "px4" if "px4" in autopilot else "ardupilot" if "ardupilot" in autopilot else autopilot
    return autopilot, {k: float(v) for k, v in meta["parameters"].items() if _is_number(v)}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def write_setup(path: str, text: str) -> None:
    """The configuration, checked by the service's own reader before it is written."""
    from companion.config_tables import parse_toml
    from companion.service.config import config_from_table

    config_from_table(parse_toml(text), path)
    with open(path, "w") as fh:
        fh.write(text)
