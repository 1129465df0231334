"""``companion calibrate``: an airframe file from a windless (or low-wind) flight's service log.

The log's IMU, motor outputs and GPS go through the identification of
companion.estimation.identification (a kinematic GPS-aided INS, smoothed, then least squares on the
accelerometer model): Delta1, Delta2, the quadratic and linear drag per body axis and a thrust scale,
each with its standard deviation. The attitude in the fit is the autopilot's own (ATTITUDE_QUATERNION,
logged raw on ``/mavlink/in``, interpolated to each IMU sample) when the log has it: the INS's
attitude error is small (0.1-0.2 deg) but follows the manoeuvre, and that biased Delta1 by 2-3% on the
SITL's calibration flight, against 0.6% with the autopilot's. ``attitude="ins"`` uses the INS's.
Thrust and moments are recomputed from the logged PWM with the prior
airframe's motor model, so the thrust scale is relative to the airframe the file is written for. A
parameter the flight did not excite keeps its prior value and is reported as such. The output is a
TOML file with one [airframe] table: ``companion run --airframe FILE`` loads it, and it is also a valid
service config on its own.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.analysis.frames import logged_frames
from companion.estimation.identification import (
    FlightData,
    IdentificationResult,
    identify_airframe,
    states_for_identification,
)
from companion.estimation.identification_wind import (
    WindFitData,
    WindFitResult,
    fit_airframe_with_wind,
    fit_blocks,
    runs,
)
from companion.estimation.model_error import horizontal_priors
from companion.estimation.nav_models import NavNoise
from companion.link.dialect import ESC_TELEMETRY_MESSAGES, message_id
from companion.link.ingest import IMU_MESSAGES, Ingest
from companion.logs.reader import read_messages, stamp_s
from companion.model import so3
from companion.model.airframe import CALIBRATED_PARTS, Airframe
from companion.model.geo import GeoReference
from companion.model.measurements import MotorMeasurement
from companion.model.motors import MotorModel, signed_speed_squared
from companion.model.state import RigidBodyState
from companion.service.config import LinkConfig


def logged_measurements(paths: list[str], motors: MotorModel, link: LinkConfig, outputs: bool = False):
    """Every measurement the log's raw frames make, read as the service reads them (link.ingest: the same
    checks, motor order and times), the IMU message and the ESC telemetry the vehicle streamed learnt from
    the frames; ``outputs``: the motor outputs too where there is no ESC telemetry."""
    ingest = Ingest(motors, link.vehicle_sysid, link.vehicle_compid, link.motor_port,
                    link.motor_outputs, 0.0, link.motor_encoding, link.motor_range, link.imu_filter_hz, link.dshot_min,
                    link.gyro_filter_hz, link.gps_delay_s)
    ingest.imu_message = ingest.motor_message = ""
    for _, m in logged_frames(paths):
        kind = m.get_type()
        if not ingest.imu_message and kind in IMU_MESSAGES:
            ingest.imu_message = kind  # the IMU message the vehicle streamed
        if not ingest.motor_message and kind in ("ESC_STATUS",) + ESC_TELEMETRY_MESSAGES:
            ingest.motor_message = "ESC_STATUS" if kind == "ESC_STATUS" else ESC_TELEMETRY_MESSAGES[0]
        if outputs and not ingest.motor_message and kind in ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS"):
            ingest.motor_message = kind
        yield from ingest.handle(m)


def raw_measurements(paths: list[str], motors: MotorModel, link: LinkConfig):
    """One pass over the log's raw frames, read as the service reads them: ((vehicle time s, (K, rotors) rpm) of
    the ESC telemetry, None where the log has none: logged whether or not the service used it for the thrust),
    and (stamp s, (K, 3) NED m) of the GPS fixes at their stamps (no delay taken out: analysis.gps_lag)."""
    from companion.model.measurements import GpsMeasurement

    esc_t, rpm, gps_t, gps_ned = [], [], [], []
    for item in logged_measurements(paths, motors, replace(link, gps_delay_s=0.0)):
        if isinstance(item, MotorMeasurement):
            esc_t.append(item.t_s)
            rpm.append(item.rotor_rpm)
        elif isinstance(item, GpsMeasurement) and (not gps_t or item.t_s > gps_t[-1]):
            gps_t.append(item.t_s)
            gps_ned.append(item.pos_ned_m)
    esc = (np.array(esc_t), np.array(rpm)) if len(esc_t) >= 10 else None
    return esc, (np.array(gps_t), np.array(gps_ned).reshape(-1, 3))


def flight_data_from_log(paths: list[str], prior: Airframe, link: LinkConfig | None = None
                         ) -> tuple[FlightData, RigidBodyState]:
    """The flight on the IMU grid, and the state to start the INS from (first estimator record).

    With ESC telemetry in the log (and ``link``, the service's link settings, to read it with), the thrust
    behind each sample is the rotors' T = k0 w^2 instead of the outputs' thrust curve: k0 the airframe's
    ``thrust_coeff_n_s2``, or where it has none the median of (outputs' thrust / sum w^2) in the air; the fit's
    thrust scale then gives k (``data.rpm_k0_n_s2``)."""
    imu_t, accel, gyro, mot_t, pwm, gps_t, geo = [], [], [], [], [], [], []
    first_state = None
    est_t = []
    for path in paths:
        for topic, _, p in read_messages(str(path), ("/imu", "/motors", "/gps", "/estimator")):
            if topic == "/imu":
                imu_t.append(stamp_s(p))
                accel.append(p["accel_body_mps2"])
                gyro.append(p["gyro_body_rps"])
            elif topic == "/motors":
                if p["pwm_us"]:  # from ESC telemetry (rotor_rpm) there are no outputs: read raw below
                    mot_t.append(stamp_s(p))
                    pwm.append(p["pwm_us"])
            elif topic == "/gps":
                gps_t.append(stamp_s(p))
                geo.append((p["latitude"], p["longitude"], p["altitude"]))
            else:
                est_t.append(stamp_s(p))
                if first_state is None:
                    first_state = p
    if not imu_t and not est_t and any(True for _ in read_messages(str(paths[0]), ("/mavlink/in",))):
        raise ValueError(f"{paths[0]}: only the vehicle's raw frames (a `companion import`, or a log whose records "
                         "were not written): run `companion replay LOG --config ... --out REPLAYED.mcap` first, "
                         "then calibrate REPLAYED.mcap")
    mot = prior.motors
    esc, raw_gps = raw_measurements(paths, mot, link) if link is not None else (None, None)
    motor_reports = len(mot_t) if len(mot_t) else (len(esc[0]) if esc is not None else 0)
    if len(imu_t) < 1000 or motor_reports < 10 or len(gps_t) < 10 or first_state is None:
        raise ValueError(f"{', '.join(map(str, paths))}: too little to calibrate from ({len(imu_t)} IMU samples, "
                         f"{len(mot_t)} motor outputs and {len(esc[0]) if esc is not None else 0} ESC reports, "
                         f"{len(gps_t)} GPS fixes, estimator {'running' if first_state else 'never started'}); "
                         "fly at least 20 s")
    imu_t, mot_t, gps_t = np.array(imu_t), np.array(mot_t), np.array(gps_t)
    warnings = []
    report_t = mot_t if len(mot_t) else esc[0]
    motor_hz = (len(report_t) - 1) / max(report_t[-1] - report_t[0], 1e-9)
    imu_hz = (len(imu_t) - 1) / max(imu_t[-1] - imu_t[0], 1e-9)
    if motor_hz < 0.5 * imu_hz:
        warnings.append(f"motor outputs at {motor_hz:.0f} Hz against IMU at {imu_hz:.0f} Hz: the thrust between "
                        f"reports is interpolated, which costs accuracy (Delta1 by a few percent); fly calibration "
                        f"flights with [link] motor_rate_hz = {imu_hz:.0f}")
    ref = GeoReference(*geo[0])
    gps_ned = np.array([ref.to_ned(*g) for g in geo])
    # The thrust behind each IMU sample. A motor report carries the PWM that produced the sample of the
    # same timestamp; between reports (50 Hz against 200 Hz) the thrust is interpolated. Offline this is
    # better than holding the last report, which lags by about half a report interval, and a lag in
    # thrust fits as a spurious vertical linear drag.
    k0 = 0.0
    if esc is not None:
        esc_t, rpm = esc
        w2 = signed_speed_squared(rpm)
        k0 = mot.thrust_coeff_n_s2
        if k0 <= 0.0 and not len(mot_t):
            # no outputs to start k from (a vehicle that reports its ESCs only): the rotors carry the weight
            # in the air (where the estimator ran), k0 = m g / median(sum w^2); the fit's thrust scale refines it
            est_arr = np.sort(np.array(est_t))
            j = np.clip(np.searchsorted(est_arr, esc_t), 1, max(len(est_arr) - 1, 1))
            near = np.minimum(np.abs(est_arr[j] - esc_t), np.abs(est_arr[j - 1] - esc_t)) <= 0.2
            flying = near & (w2.sum(axis=1) > 0)
            if flying.sum() < 10:
                raise ValueError("ESC telemetry in the log, but too little of it in the air to start its thrust "
                                 "coefficient from (or set [airframe.motors] thrust_coeff_n_s2)")
            k0 = float(prior.mass_kg * prior.gravity_mps2 / np.median(w2[flying].sum(axis=1)))
            warnings.append(f"no motor outputs: the thrust coefficient starts from the hover, m g / sum w^2 = "
                            f"{k0:.4g} N s^2")
        elif k0 <= 0.0:
            f_out = np.interp(esc_t, mot_t, [float(mot.pwm_to_wrench(np.asarray(u, float))[0]) for u in pwm])
            lifting = (f_out > 0.5 * prior.mass_kg * prior.gravity_mps2) & (w2.sum(axis=1) > 0)
            if lifting.sum() < 10:
                raise ValueError("ESC telemetry in the log, but too little of it in the air to start its thrust "
                                 "coefficient from (or set [airframe.motors] thrust_coeff_n_s2)")
            k0 = float(np.median(f_out[lifting] / w2[lifting].sum(axis=1)))
        rotor = k0 * w2
        mot_t, u_all = esc_t, np.sqrt(np.maximum(rotor, 0.0) / mot.thrust_max_n)  # T = T_max u^2 exactly
        wrenches = [mot.rotor_thrust_to_wrench(r) for r in rotor]
    else:
        wrenches = [mot.pwm_to_wrench(np.asarray(u, float)) for u in pwm]
        u_all = np.clip((np.array(pwm, float) - mot.pwm_min_us) / (mot.pwm_max_us - mot.pwm_min_us), 0.0, 1.0)
    f_all = np.array([float(w[0]) for w in wrenches])
    m_all = np.array([w[1] for w in wrenches])
    start = int(np.searchsorted(imu_t, max(mot_t[0], gps_t[0], stamp_s(first_state))))
    stop = int(np.searchsorted(imu_t, mot_t[-1], side="right"))
    sl = slice(start, stop)
    thrust = np.interp(imu_t[sl], mot_t, f_all)
    moment = np.column_stack([np.interp(imu_t[sl], mot_t, m_all[:, i]) for i in range(3)])
    data = FlightData(imu_t[sl], np.array(accel)[sl], np.array(gyro)[sl], thrust, moment, gps_t, gps_ned)
    data.warnings = warnings
    data.raw_gps = raw_gps
    data.rpm_k0_n_s2 = k0
    data.rotor_u = np.column_stack([np.interp(imu_t[sl], mot_t, u_all[:, i]) for i in range(u_all.shape[1])])
    # in the air: where the estimator ran (the service runs it from take-off to landing), 50 Hz records
    est_t = np.sort(np.array(est_t))
    j = np.clip(np.searchsorted(est_t, data.t_s), 1, len(est_t) - 1)
    gap = np.minimum(np.abs(est_t[j] - data.t_s), np.abs(est_t[j - 1] - data.t_s))
    # records every few IMU samples (50 Hz at 200 Hz; at a 10 Hz IMU, seconds apart): within two intervals
    spacing = float(np.median(np.diff(est_t))) if len(est_t) > 2 else 0.05
    data.airborne = gap <= max(0.1, 2.0 * spacing)
    # the estimator's state is in the service's NED frame, whose origin is its first fix as here
    g0 = int(np.clip(np.searchsorted(gps_t, data.t_s[0]), 0, len(gps_t) - 1))
    initial = RigidBodyState(gps_ned[g0].copy(), np.array(first_state["vel_ned_mps"], float),
                             so3.from_quaternion_wxyz(first_state["quat_wxyz"]), np.zeros(3))
    return data, initial


_ATTITUDE_ONLY = frozenset({message_id("ATTITUDE_QUATERNION")})


def autopilot_attitude(paths: list[str], t_s: np.ndarray) -> np.ndarray | None:
    """The autopilot's attitude (ATTITUDE_QUATERNION from the raw frames) at each time, by spherical
    interpolation; None when the log does not cover the flight with it (at least 5 Hz throughout)."""
    from scipy.spatial.transform import Rotation, Slerp

    times, quats = [], []
    for _, m in logged_frames(paths, message_ids=_ATTITUDE_ONLY):
        q = np.array([m.q2, m.q3, m.q4, m.q1], float)  # scipy's order: x, y, z, w
        t = m.time_boot_ms * 1e-3
        if np.all(np.isfinite(q)) and abs(q @ q - 1.0) < 0.1 and (not times or t > times[-1]):
            times.append(t)
            quats.append(q / np.linalg.norm(q))
    if len(times) < 10:
        return None
    times = np.array(times)
    if times[0] > t_s[0] or times[-1] < t_s[-1] or np.max(np.diff(times)) > 0.2:
        return None
    return Slerp(times, Rotation.from_quat(quats))(t_s).as_matrix()


METHODS = ("wind", "still-air")
TRIM_AFTER_TAKEOFF_S = 3.0  # the estimator's start and the climb-out's transients
TRIM_BEFORE_LANDING_S = 2.0  # the flare and the touchdown


def calibrate(paths: list[str], prior: Airframe, noise: NavNoise | None = None, attitude: str = "autopilot",
              method: str = "wind", knot_s: float = 30.0, link: LinkConfig | None = None):
    """``noise``: the IMU's and GPS receiver's noise (the service config's [estimator] values); the INS
    that gives the fit its velocity (and attitude, with ``attitude="ins"``) weighs the GPS by it.

    ``method``: "wind" (an ordinary flight: the drag, the thrust curve and scale, the accelerometer
    offset and the thrust tilt, jointly with a slow wind whose knots are ``knot_s`` apart;
    identification_wind), or "still-air" (a windless flight: Delta1, Delta2, the drag and the thrust
    scale; identification). ``link``: the service's link settings, to read ESC telemetry with; where the
    log has it, the thrust is the rotors' T = k w^2 and the thrust scale gives ``thrust_coeff_n_s2`` (the
    outputs' thrust curve and T_max are then the prior's). Returns (result, airframe, data)."""
    if method not in METHODS:
        raise ValueError(f"method: one of {', '.join(METHODS)}, got {method!r}")
    data, initial = flight_data_from_log(paths, prior, link)
    vel, rot = states_for_identification(data, prior, initial, noise)
    data.attitude_source = "the INS"
    if attitude == "autopilot":
        reported = autopilot_attitude(paths, data.t_s)
        if reported is not None:
            rot = reported
            data.attitude_source = "the autopilot (ATTITUDE_QUATERNION)"
        else:
            data.warnings.append("the log does not cover the flight with ATTITUDE_QUATERNION at 5 Hz or more: "
                                 "the INS's attitude was used, which can bias Delta1 by a few percent")
    data.gps_lag = gps_lag_of_flight(data, rot, prior.gravity_mps2)
    k0 = data.rpm_k0_n_s2
    if method == "still-air":
        result = identify_airframe(data, vel, rot, prior)
    else:
        use = _trimmed(data.t_s, data.airborne)
        data.fit_samples, data.fit_mask = int(use.sum()), use
        samples = WindFitData(data.t_s, data.accel_body_mps2, data.rotor_u, vel, rot, use,
                              thrust_curve_fixed=1.0 if k0 > 0 else None)
        data.wind_blocks = fit_blocks(samples)  # what a fleet's joint fit takes of this flight (calibrate_fleet)
        result = fit_airframe_with_wind(data.wind_blocks if data.wind_blocks is not None else samples, prior,
                                        knot_s=knot_s)
        hover_cannot_separate(result, np.linalg.norm(vel[use][:, :2], axis=1), prior)
    return result, airframe_of_fit(result, prior, k0), data


def airframe_of_fit(result, prior: Airframe, k0: float) -> Airframe:
    """The prior with the fit's parameters; where the thrust was the ESCs' (``k0``, their thrust coefficient the
    thrust was computed with), the scale is k's, and the outputs' curve and T_max, not in the fit, the prior's."""
    airframe = result.airframe(prior)
    if k0 > 0:
        scale = float(result.values["thrust_scale"]) if result.identified["thrust_scale"] else 1.0
        airframe = airframe.with_changes(motors=replace(airframe.motors, thrust_max_n=prior.motors.thrust_max_n,
                                                        thrust_curve_fac=prior.motors.thrust_curve_fac,
                                                        thrust_coeff_n_s2=k0 * scale))
    return airframe


def gps_lag_of_flight(data: FlightData, rot: np.ndarray, gravity_mps2: float):
    """The GpsLagFit of the log's raw fixes at their stamps against its IMU in the air (analysis.gps_lag); None
    without them (a calibration given no link settings reads no raw frames)."""
    from companion.analysis.gps_lag import fit_gps_lag

    if data.raw_gps is None or len(data.raw_gps[0]) <= 20:
        return None
    return fit_gps_lag(data.t_s, data.accel_body_mps2, rot, gravity_mps2, *data.raw_gps, data.airborne)


def gps_lag_lines(fit, link: LinkConfig | None) -> list[str]:
    """What the fitted GPS lag says to set ([link] gps_delay_s), for the report and the file's comments."""
    if fit is None:
        return ["GPS lag: no fixes in the log's raw frames to fit it from"]
    if not fit.identifiable:
        return [f"GPS lag: not identifiable from this flight ({fit.why_not}); keep [link] gps_delay_s from the "
                "vehicle's parameters (EKF2_GPS_DELAY, GPS_DELAY_MS)"]
    lines = [f"GPS lag at the fix's stamp: {fit.lag_s:.3f} +- {fit.std_s:.3f} s ({fit.fixes} fixes in the air, "
             "against the IMU)"]
    configured = link.gps_delay_s if link is not None else 0.0
    if abs(fit.lag_s - configured) > 2.0 * fit.std_s:
        lines.append(f"  set [link] gps_delay_s = {max(fit.lag_s, 0.0):.3f} in the service's config (it is "
                     f"{configured:g}; a fix in UTC carries no lag and ignores it)")
    return lines


HOVER_SPEED_MPS = 2.0  # a flight whose ground speed stays under this 95% of the time is a hover here


def hover_cannot_separate(result, ground_speed_mps: np.ndarray, prior: Airframe) -> None:
    """In a hover the air-relative velocity is minus the wind: the drag and the wind have one signature,
    and a fit "identifies" a drag, an offset and a tilt that are the wind's (on the mast flight's hover:
    a negative drag and an offset of 2.9 m/s^2). Where the flight did not move, those are not identified
    (the prior's are kept) and the report says why, instead of printing a number."""
    p95 = float(np.percentile(ground_speed_mps, 95)) if len(ground_speed_mps) else 0.0
    if p95 >= HOVER_SPEED_MPS:
        return
    priors = {"drag_quadratic_m2": np.array(prior.drag_quadratic_m2, float),
              "drag_linear_kgps": np.array(prior.drag_linear_kgps, float),
              "accel_offset_body_mps2": np.zeros(2), "thrust_tilt_rad": np.zeros(2)}  # beyond the prior's offset
    for name, value in priors.items():
        result.identified[name] = np.zeros_like(np.atleast_1d(result.identified[name]), dtype=bool)
        result.values[name] = value
    result.messages.insert(0, f"the flight hovered (95% of its ground speed under {p95:.1f} m/s): in a hover the "
                              "drag and the wind have one signature, so the drag, the accelerometer offset and the "
                              "thrust tilt cannot be told from the wind and the prior's are kept (the fitted wind "
                              "below means nothing either); calibrate against a wind reference (--reference-wind) "
                              "or fly legs at several speeds and headings")


def _trimmed(t_s: np.ndarray, airborne: np.ndarray) -> np.ndarray:
    """The airborne samples without the first TRIM_AFTER_TAKEOFF_S and last TRIM_BEFORE_LANDING_S of each
    flight."""
    use = np.zeros(len(t_s), bool)
    for run in runs(airborne):
        t0, t1 = t_s[run[0]] + TRIM_AFTER_TAKEOFF_S, t_s[run[-1]] - TRIM_BEFORE_LANDING_S
        use[run] = (t_s[run] >= t0) & (t_s[run] <= t1)
    return use


def _vec(v) -> str:
    return "[" + ", ".join(f"{float(x):.6g}" for x in np.atleast_1d(v)) + "]"


def _noter(result):
    """``note(name)``: a parameter's comment in the file, its 1-sigma or that the prior was kept."""
    sd, ok = result.std, result.identified

    def note(name):
        flags = np.atleast_1d(ok[name])
        if flags.all():
            return f"identified, 1-sigma {_vec(sd[name])}"
        if not flags.any():
            return "NOT identified (prior kept)"
        return f"1-sigma {_vec(sd[name])}; identified per axis {[bool(x) for x in flags]} (prior kept elsewhere)"
    return note


def _airframe_tables(af: Airframe, drag_notes: tuple[str, str], curve_note: str = "",
                     disturbance_notes: tuple[str, str] = ("", ""), imu_note: str | None = None) -> list[str]:
    """The [airframe] tables of a calibrated file, each value with its comment (none where empty)."""
    def c(note: str) -> str:
        return f"  # {note}" if note else ""

    inertia = af.inertia_kgm2
    inertia_text = _vec(np.diag(inertia)) if np.allclose(inertia, np.diag(np.diag(inertia))) else \
        "[" + ", ".join(_vec(row) for row in inertia) + "]"
    m = af.motors
    lines = [
        "[airframe]",
        f"mass_kg = {af.mass_kg:.6g}",
        f"inertia_kgm2 = {inertia_text}",
        f"gravity_mps2 = {af.gravity_mps2:.6g}",
        f"air_density_kgm3 = {af.air_density_kgm3:.6g}",
        "",
        "[airframe.drag]",
        f"quadratic_m2 = {_vec(af.drag_quadratic_m2)}{c(drag_notes[0])}",
        f"linear_kgps = {_vec(af.drag_linear_kgps)}{c(drag_notes[1])}",
        "",
        "[airframe.motors]",
        f"arm_length_m = {m.arm_length_m:.6g}",
        f"thrust_max_n = {m.thrust_max_n:.6g}",
        f"yaw_moment_coeff_m = {m.yaw_moment_coeff_m:.6g}",
        f"pwm_min_us = {m.pwm_min_us:.6g}",
        f"pwm_max_us = {m.pwm_max_us:.6g}",
        f"thrust_curve_fac = {m.thrust_curve_fac:.6g}{c(curve_note)}",
    ] + ([f"thrust_coeff_n_s2 = {m.thrust_coeff_n_s2:.6g}  # T = k w^2 from ESC telemetry "
          "([link] thrust_source = \"esc_rpm\")"] if m.thrust_coeff_n_s2 > 0 else []) + (
        [f"{k} = [{', '.join(repr(float(x)) for x in getattr(m, k))}]"
          for k in ("rotor_px_m", "rotor_py_m", "rotor_km_m")] if m.rotor_px_m else []) + [
        "",
        "[airframe.disturbance]",
        f"force_ned_n = {_vec(af.disturbance_force_ned_n)}{c(disturbance_notes[0])}",
        f"torque_body_nm = {_vec(af.disturbance_torque_body_nm)}{c(disturbance_notes[1])}",
        "",
    ]
    if imu_note is not None:
        lines += ["[airframe.imu]", f"accel_offset_body_mps2 = {_vec(af.accel_offset_body_mps2)}{c(imu_note)}", ""]
    parts = ", ".join(f'"{p}"' for p in CALIBRATED_PARTS if p in af.identified)
    lines += ["[airframe.calibration]", f"identified = [{parts}]  # on this vehicle; the rest are priors (the vertical "
              "wind is claimed only with thrust and drag_z; the wind's sigma carries a prior's uncertainty)"]
    lines += [f"{k} = {getattr(af, k):.6g}" for k in ("drag_rel_std", "accel_offset_std_mps2")
              if getattr(af, k) is not None]
    lines.append("")
    return lines


def airframe_toml(af: Airframe, result: IdentificationResult, source: str) -> str:
    """An [airframe] table with the identified values, their standard deviations as comments."""
    v, sd, ok = result.values, result.std, result.identified
    note = _noter(result)
    lines = [
        f"# companion calibrate: from {source}",
        f"# accelerometer fit residual {result.residual_std_mps2:.4f} m/s^2 (1-sigma)",
        "# thrust scale "
        + (f"{float(v['thrust_scale']):.4f} +- {float(sd['thrust_scale']):.4f}, applied to thrust_max_n"
           if ok["thrust_scale"] else "NOT identified (prior kept)"),
    ]
    lines += _airframe_tables(af, (note("drag_quadratic_m2"), note("drag_linear_kgps")),
                              disturbance_notes=(note("force_dist_ned_n"), note("torque_dist_body_nm")))
    return "\n".join(lines)


def _wind_knot_texts(result: WindFitResult, form: str) -> list[tuple[str, str]]:
    """The fitted wind's knots in ``form`` (t, n, e), joined with "; ": ("", all) for one flight, (" of flight i",
    its knots on its own clock) for each flight of a joint fit."""
    flights = result.knot_flight if result.knot_flight is not None else np.zeros(len(result.knots_s), int)
    out = []
    for f in np.unique(flights):
        mine = flights == f
        text = "; ".join(form.format(t=t, n=n, e=e) for t, (n, e) in zip(result.knots_s[mine],
                                                                          result.wind_knots_ne[mine], strict=True))
        out.append((f" of flight {f + 1}" if result.knot_flight is not None else "", text))
    return out


def wind_airframe_toml(af: Airframe, result: WindFitResult, source: str, rpm: bool = False) -> str:
    """An [airframe] table from the fit in wind, the 1-sigma of each parameter, what was not identified and
    the fitted wind as comments; ``rpm``: the thrust was from ESC telemetry."""
    v, sd, ok = result.values, result.std, result.identified
    note = _noter(result)
    wind = "; ".join(f"{flight.strip()}: {knots}" if flight else knots
                     for flight, knots in _wind_knot_texts(result, "t={t:.0f} s [{n:+.2f}, {e:+.2f}]"))
    lines = [
        f"# companion calibrate (in wind): from {source}",
        f"# {result.blocks} blocks of the specific force; block residual 1-sigma "
        f"{_vec(result.residual_std_mps2)} m/s^2; accelerometer noise at the IMU rate "
        f"{_vec(result.accel_noise_mps2)} m/s^2",
        f"# the fitted wind (N, E m/s; the vertical taken as zero): {wind}",
        "# thrust scale "
        + (f"{float(v['thrust_scale']):.4f} +- {float(sd['thrust_scale']):.4f} at the start, applied to "
           f"{'thrust_coeff_n_s2 (the thrust from ESC telemetry)' if rpm else 'thrust_max_n'}; "
           f"drift {float(v['thrust_scale_rate_ps']) * 60.0:+.4f} per minute (the filter's thrust scale follows it)"
           if ok["thrust_scale"] else "NOT identified (prior kept)"),
        "# thrust axis tilt from body z " + (f"{_vec(v['thrust_tilt_rad'])} rad ({note('thrust_tilt_rad')}), "
                                            "folded into accel_offset_body_mps2 at hover"),
    ]
    curve = (f"identified, 1-sigma {float(sd['thrust_curve_fac']):.4f}" if ok["thrust_curve_fac"]
             else "the prior's: the thrust was from ESC telemetry" if rpm
             else "NOT identified (prior kept): fly climbs and sinks")
    lines += _airframe_tables(af, (note("drag_quadratic_m2"), note("drag_linear_kgps")), curve,
                              imu_note=f"{note('accel_offset_body_mps2')} (x, y)")
    return "\n".join(lines)


def wind_report_lines(result: WindFitResult, data: FlightData) -> list[str]:
    v, sd, ok = result.values, result.std, result.identified
    if hasattr(data, "extent_line"):  # a fleet's (calibrate_fleet.FleetFitData)
        extent = data.extent_line()
    else:
        extent = (f"{getattr(data, 'fit_samples', 0)} airborne IMU samples of {len(data.t_s)} over "
                  f"{data.t_s[-1] - data.t_s[0]:.1f} s, {len(data.gps_t_s)} GPS fixes")
    out = [f"calibrate (in wind): {extent}, attitude from {getattr(data, 'attitude_source', 'the INS')}; "
           f"block residual {_vec(result.residual_std_mps2)} m/s^2"]
    labels = {"thrust_scale": ("thrust scale", ""), "thrust_scale_rate_ps": ("thrust scale drift", "1/s"),
              "thrust_curve_fac": ("thrust curve fac", ""), "drag_quadratic_m2": ("drag C_d x y z", "m^2"),
              "drag_linear_kgps": ("drag k_lin x y z", "kg/s"),
              "accel_offset_body_mps2": ("accel offset x y", "m/s^2"), "thrust_tilt_rad": ("thrust tilt x y", "rad")}
    for name, (label, unit) in labels.items():
        vals, sds, flags = np.atleast_1d(v[name]), np.atleast_1d(sd[name]), np.atleast_1d(ok[name])
        cells = [f"{a:+.4f} +- {b:.4f}" if f else f"{a:+.4f} (prior)" for a, b, f in
                 zip(vals, sds, flags, strict=True)]
        out.append(f"  {label:18s} {'   '.join(cells)} {unit}")
    out.append(f"  accelerometer noise at the IMU rate {_vec(result.accel_noise_mps2)} m/s^2")
    k0 = getattr(data, "rpm_k0_n_s2", 0.0)
    if k0 > 0:
        scale = float(v["thrust_scale"]) if ok["thrust_scale"] else 1.0
        out.append(f"  thrust from ESC telemetry, T = k w^2: k = {k0 * scale:.5g} N s^2 ({k0:.5g} x the thrust scale)")
    form = "{t:.0f} s {n:+.2f} {e:+.2f}"
    out += [f"  wind N E (m/s){flight} at {knots}" for flight, knots in _wind_knot_texts(result, form)]
    out += [f"  {m}" for m in result.messages]
    out += [f"  warning: {w}" for w in getattr(data, "warnings", [])]
    return out


def report_lines(result: IdentificationResult, data: FlightData) -> list[str]:
    v, sd, ok = result.values, result.std, result.identified
    span = data.t_s[-1] - data.t_s[0]
    out = [f"calibrate: {len(data.t_s)} IMU samples over {span:.1f} s, {len(data.gps_t_s)} GPS fixes, attitude "
           f"from {getattr(data, 'attitude_source', 'the INS')}; fit residual {result.residual_std_mps2:.4f} m/s^2"]
    labels = {"thrust_scale": ("thrust scale", ""), "drag_quadratic_m2": ("drag C_d x y z", "m^2"),
              "drag_linear_kgps": ("drag k_lin x y z", "kg/s"), "force_dist_ned_n": ("Delta1 N E D", "N"),
              "torque_dist_body_nm": ("Delta2 x y z", "N m")}
    for name, (label, unit) in labels.items():
        vals, sds, flags = np.atleast_1d(v[name]), np.atleast_1d(sd[name]), np.atleast_1d(ok[name])
        cells = [f"{a:+.4f} +- {b:.4f}" if f else f"{a:+.4f} (prior)" for a, b, f in
                 zip(vals, sds, flags, strict=True)]
        out.append(f"  {label:18s} {'   '.join(cells)} {unit}")
    out += [f"  {m}" for m in result.messages]
    out += [f"  warning: {w}" for w in getattr(data, "warnings", [])]
    if not math.isfinite(result.residual_std_mps2):
        out.append("  the fit did not converge")
    return out


# how to fly what a calibration left a prior (issue 37: the service vouches for no wind that rests on a prior)
HOW_TO_IDENTIFY = {"thrust": "hover and climb for a minute (the thrust scale)",
                   "drag_z": "climb and descend at 1-3 m/s",
                   "drag_xy": "fly legs at two speeds, turning",
                   "accel_offset": "yaw through 360 deg in a hover"}


def identified_lines(af: Airframe) -> list[str]:
    """What the calibrated airframe vouches for, what stays a prior and how to fly it, and what that means for
    the wind the service will call valid (estimation.model_error, service.config.vertical_observability)."""
    done = [p for p in CALIBRATED_PARTS if p in af.identified]
    left = [p for p in CALIBRATED_PARTS if p not in af.identified]
    out = [f"identified on this vehicle: {', '.join(done) or 'nothing'}"]
    if left:
        out.append("still priors: " + "; ".join(f"{p} ({HOW_TO_IDENTIFY[p]})" for p in left))
    if horizontal_priors(af):
        out.append("  the horizontal wind's sigma carries the priors' uncertainty: expect no valid wind where it "
                   "exceeds 1.5 m/s")
    if not {"thrust", "drag_z"} <= af.identified:
        out.append("  the vertical wind will not be claimed (it needs the thrust and the vertical drag identified, "
                   "and the thrust from the ESC speeds)")
    return out


def write_airframe(path: str | Path, text: str) -> None:
    Path(path).write_text(text)
