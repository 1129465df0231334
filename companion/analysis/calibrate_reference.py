"""``companion calibrate --reference-wind FILE.csv``: the airframe from a flight beside a wind reference.

The log's raw frames are read as the service reads them (link.ingest: the IMU, the autopilot's attitude,
the GPS fixes and the autopilot's velocity, the ESC speeds in motor order), put on the IMU grid, and
fitted against the reference wind (companion.estimation.identification_reference) over a window of the
vehicle clock (``--window T0:T1``; default the whole overlap). The reference CSV is that of
companion.analysis.reference_wind. Calibrate once against a reference, then fly anywhere with the file.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from companion.analysis.calibrate import _airframe_tables, _vec, logged_measurements
from companion.analysis.reference_wind import ReferenceWind, load_reference_wind
from companion.estimation.identification_reference import (
    ReferenceFitData,
    ReferenceFitResult,
    fit_airframe_to_reference,
)
from companion.model.airframe import Airframe
from companion.model.measurements import (
    AttitudeMeasurement,
    GpsMeasurement,
    ImuMeasurement,
    MotorMeasurement,
    VelocityMeasurement,
)
from companion.model.motors import signed_speed_squared
from companion.service.config import LinkConfig


def _interp_rows(t: np.ndarray, ts: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, ts, values[:, i]) for i in range(values.shape[1])])


def reference_fit_data(paths: list[str], prior: Airframe, link: LinkConfig, ref: ReferenceWind,
                       window_s: tuple[float, float] | None = None) -> tuple[ReferenceFitData, list[str]]:
    """The flight on its IMU grid inside the window and the reference's span, and what was used (notes)."""
    seen: dict[type, list] = defaultdict(list)
    for item in logged_measurements(paths, prior.motors, link, outputs=True):
        seen[type(item)].append(item)
    imus, atts, vels = seen[ImuMeasurement], seen[AttitudeMeasurement], seen[VelocityMeasurement]
    fixes, motors = seen[GpsMeasurement], seen[MotorMeasurement]
    imu_t, accel = [i.t_s for i in imus], [i.accel_body_mps2 for i in imus]
    att_t, quat = [a.t_s for a in atts], [a.quat_wxyz for a in atts]
    vel_t, vel = [v.t_s for v in vels], [v.vel_ned_mps for v in vels]
    gps_t, gps_p = [f.t_s for f in fixes], [f.pos_ned_m for f in fixes]
    gps_v = [f.vel_ned_mps if f.vel_ned_mps is not None else np.full(3, math.nan) for f in fixes]
    mot_t, rpm, thrust = [m.t_s for m in motors], [m.rotor_rpm for m in motors], [m.thrust_n for m in motors]
    if len(imu_t) < 100 or len(att_t) < 10:
        raise ValueError(f"{len(imu_t)} IMU samples and {len(att_t)} ATTITUDE_QUATERNION in the log: calibrating "
                         "against a reference needs both (the attitude turns the reference wind into the body)")
    notes = ["the attitude from ATTITUDE_QUATERNION"]
    imu_t, accel = np.array(imu_t), np.array(accel)
    lo, hi = max(imu_t[0], ref.t_s[0], att_t[0]), min(imu_t[-1], ref.t_s[-1], att_t[-1])
    if window_s is not None:
        lo, hi = max(lo, window_s[0]), min(hi, window_s[1])
    sel = (imu_t >= lo) & (imu_t <= hi)
    if sel.sum() < 100:
        raise ValueError(f"the log's IMU and the reference overlap on {max(hi - lo, 0):.0f} s of the vehicle clock "
                         f"(the log {imu_t[0]:.1f}-{imu_t[-1]:.1f} s, the reference {ref.t_s[0]:.1f}-"
                         f"{ref.t_s[-1]:.1f} s): is the reference on the vehicle's boot clock?")
    t = imu_t[sel]
    from scipy.spatial.transform import Rotation, Slerp

    q = np.array(quat)
    rot = Slerp(np.array(att_t), Rotation.from_quat(q[:, [1, 2, 3, 0]]))(t).as_matrix()
    if len(vel_t) >= 10:
        v = _interp_rows(t, np.array(vel_t), np.array(vel))
        notes.append("the velocity from LOCAL_POSITION_NED")
    elif len(gps_t) >= 10:
        gv = np.array(gps_v)
        gt = np.array(gps_t)
        p = np.array(gps_p)
        vz = np.gradient(p[:, 2], gt) if len(gt) > 2 else np.zeros(len(gt))
        gv[:, 2] = np.where(np.isfinite(gv[:, 2]), gv[:, 2], vz)
        v = _interp_rows(t, gt, np.nan_to_num(gv))
        notes.append("the velocity from GPS_RAW_INT")
    else:
        raise ValueError("no velocity in the log (LOCAL_POSITION_NED or GPS_RAW_INT)")
    w_ref = _interp_rows(t, ref.t_s, ref.wind_ned_mps)
    w2 = None
    f = None
    have_rpm = [r for r in rpm if r is not None]
    if len(have_rpm) >= 10:
        mt = np.array([tt for tt, r in zip(mot_t, rpm, strict=True) if r is not None])
        s = signed_speed_squared(np.array(have_rpm, float)).sum(axis=1)
        w2 = np.interp(t, mt, s)
        notes.append(f"the thrust from the ESC speeds ({len(have_rpm)} reports)")
    elif len(mot_t) >= 10:
        f = np.interp(t, np.array(mot_t), np.array(thrust, float))
        notes.append(f"the thrust from the motor outputs ({len(mot_t)} reports)")
    return ReferenceFitData(t, accel[sel], rot, v, w_ref, w2, f), notes


def calibrate_against_reference(paths: list[str], prior: Airframe, link: LinkConfig, reference_path: str,
                                window_s: tuple[float, float] | None = None, block_s: float = 10.0):
    """(result, data, notes) of the fit; the calibrated airframe is ``result.airframe``."""
    ref = load_reference_wind(reference_path)
    data, notes = reference_fit_data(paths, prior, link, ref, window_s)
    result = fit_airframe_to_reference(data, prior, block_s, reference=(ref.t_s, ref.wind_ned_mps))
    if "thrust_scale" in result.values and result.identified.get("thrust_scale"):
        from dataclasses import replace

        scale = result.values["thrust_scale"]
        result.airframe = result.airframe.with_changes(
            motors=replace(result.airframe.motors, thrust_max_n=prior.motors.thrust_max_n * scale))
    return result, data, notes


def reference_report_lines(result: ReferenceFitResult, data: ReferenceFitData, notes: list[str],
                           reference_path: str) -> list[str]:
    span = data.t_s[-1] - data.t_s[0]
    out = [f"calibrate against the reference wind {reference_path}: {len(data.t_s)} IMU samples over {span:.0f} s "
           f"(t={data.t_s[0]:.1f}-{data.t_s[-1]:.1f} s), {result.blocks} blocks of {result.block_s:g} s; block "
           f"residual {_vec(result.residual_std_mps2)} m/s^2"]
    out += [f"  {n}" for n in notes]
    labels = {"k_lin_xy_kgps": "linear drag x, y (kg/s)", "c_q_xy_m2": "quadratic drag x, y (m^2)",
              "offset_x_mps2": "accel offset x (m/s^2)", "offset_y_mps2": "accel offset y (m/s^2)",
              "thrust_coeff_n_s2": "thrust coefficient (N s^2)", "thrust_scale": "thrust scale",
              "vertical_k_lin_kgps": "linear drag z (kg/s)"}
    for key, label in labels.items():
        if key not in result.values:
            continue
        v, sd, ok = result.values[key], result.std[key], result.identified[key]
        out.append(f"  {label:28s} {v:+.5g} +- {sd:.2g}" + ("" if ok else "   NOT identified: the prior's kept"))
    out += [f"  note: {n}" for n in result.notes]
    return out


def reference_airframe_toml(result: ReferenceFitResult, source: str, reference_path: str) -> str:
    def note(key: str) -> str:
        if key not in result.values:
            return ""
        return (f"against the reference, 1-sigma {result.std[key]:.2g}" if result.identified[key]
                else "NOT identified (prior kept)")

    lines = [f"# companion calibrate --reference-wind {reference_path}: from {source}",
             f"# {result.blocks} blocks of {result.block_s:g} s; block residual {_vec(result.residual_std_mps2)} m/s^2"]
    lines += [f"# {n}" for n in result.notes]
    lines += _airframe_tables(result.airframe, (note("c_q_xy_m2"), f"x, y {note('k_lin_xy_kgps')}; z "
                                                + (note("vertical_k_lin_kgps") or "the prior's")),
                              imu_note=f"x, y {note('offset_x_mps2')}; z the prior's")
    return "\n".join(lines)


def parse_window(text: str | None) -> tuple[float, float] | None:
    """``T0:T1`` (vehicle-clock seconds; either may be empty) -> (t0, t1), or None."""
    if not text:
        return None
    try:
        a, b = text.split(":")
        return (float(a) if a else -math.inf, float(b) if b else math.inf)
    except ValueError as exc:
        raise ValueError(f"--window: T0:T1 in seconds of the vehicle clock, got {text!r}") from exc

