"""The airframe against a wind reference: drag, thrust and the accelerometer's offset, with the wind known.

The procedure of the atmospheric measurements with multirotors (a mast or a tower beside a hovering or
passing vehicle; Wetz et al., AMT 2021; Meier et al., Atmosphere 2022): with the wind given by the
reference, the air-relative velocity is known, ``v_r = R^T (v - w_ref)`` (body FRD), and the accelerometer
model (paper-notes item 1, with the project's linear drag term and calibrated offset b_0, nav_models) is
linear in the airframe's parameters:

    a_x = -(k_lin / m) v_rx - (rho C_q / 2m) |v_r| v_rx + b_x          (x and y alike: the rotor plane)
    a_y = -(k_lin / m) v_ry - (rho C_q / 2m) |v_r| v_ry + b_y
    a_z = -(c_T / m) sum(w_i^2) - (k_lin,z / m) v_rz + b_z              (ESC speeds w, rad/s: T = c_T w^2)

One linear coefficient serves both horizontal axes: the rotor (H-force) drag that dominates at these
speeds is the same in every direction of the rotor plane (paper-notes, "What a real vehicle adds"), and
a hover in a wind from one side excites one axis only. The fit is on **block means** (``block_s``, the
reference's own resolution: a mast beside the vehicle agrees with it on block means, not samples), so the
reference's sample noise does not enter as noise in the regressor.

The reference is not where the vehicle is: a mast tens of metres away sees the air that passed the
vehicle seconds before or after it (advection at the wind's speed), and it stamps whole seconds. The fit
is therefore made at reference time offsets of ``-max_lag_s .. max_lag_s`` in 1 s steps, and the offset
whose horizontal block residual is smallest is kept and reported (``lag_s``: the reference is read at
``t + lag_s``). The offset serves the calibration only; the wind the service estimates is of the vehicle,
now.

What the flight cannot separate is said, not fitted: a parameter whose regressor does not vary over the
blocks beyond its 1-sigma (the quadratic drag in a hover at one airspeed, the vertical drag without a
vertical airspeed, the thrust coefficient from an offset in z when the rotors' speed hardly changes) keeps
the prior's value and is reported as not identified.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from companion.model.airframe import Airframe

# a parameter is identified when its estimate is this many 1-sigma from zero, or its 1-sigma is below
# this share of its prior value
MIN_SIGNIFICANCE = 3.0


@dataclass
class ReferenceFitData:
    """The flight on the IMU grid, with the reference wind interpolated to it (body FRD, NED, SI)."""

    t_s: np.ndarray
    accel_body_mps2: np.ndarray  # (N, 3)
    rot_body_to_ned: np.ndarray  # (N, 3, 3)
    vel_ned_mps: np.ndarray  # (N, 3)
    wind_ned_mps: np.ndarray  # (N, 3), the reference
    speed_sq_sum_rad2ps2: np.ndarray | None  # (N,) sum of the rotors' w^2 (ESC telemetry), or None
    thrust_n: np.ndarray | None = None  # (N,) the thrust from the motor outputs where there is no ESC speed


@dataclass
class ReferenceFitResult:
    airframe: Airframe
    values: dict[str, float]
    std: dict[str, float]
    identified: dict[str, bool]
    blocks: int
    block_s: float
    residual_std_mps2: np.ndarray  # per axis, of the block means
    notes: list[str] = field(default_factory=list)
    lag_s: float = 0.0  # the reference was read at t + lag_s (module docstring)


def _lstsq(A: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(x, 1-sigma of x, residual 1-sigma) of ``A x = y`` by least squares."""
    x, *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - A @ x
    dof = max(len(y) - A.shape[1], 1)
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.pinv(A.T @ A)
    return x, np.sqrt(np.maximum(np.diag(cov), 0.0)), math.sqrt(s2)


def block_means(t_s: np.ndarray, columns: np.ndarray, block_s: float, min_rows: int) -> np.ndarray:
    """Means of ``columns`` (N, k) over consecutive blocks of ``block_s`` from the first sample, each with
    at least ``min_rows`` rows (shorter ones are left out)."""
    k = np.floor((t_s - t_s[0]) / block_s).astype(int)
    out = []
    for b in np.unique(k):
        rows = k == b
        if rows.sum() >= min_rows:
            out.append(columns[rows].mean(axis=0))
    return np.array(out).reshape(-1, columns.shape[1])


def fit_airframe_to_reference(data: ReferenceFitData, prior: Airframe, block_s: float = 10.0,
                              fit_quadratic: bool = True, max_lag_s: float = 10.0,
                              reference=None) -> ReferenceFitResult:
    """The fit of the module docstring at the best reference offset; ``reference``: (t_s, wind_ned) of the
    reference, to read it at other offsets (without it, ``data.wind_ned_mps`` as given, no offset)."""
    if reference is None or max_lag_s <= 0.0:
        return _fit_at(data, prior, block_s, fit_quadratic)
    t_ref, w_ref = reference
    best = None
    for lag in np.arange(-max_lag_s, max_lag_s + 0.5, 1.0):
        shifted = np.column_stack([np.interp(data.t_s + lag, t_ref, w_ref[:, i]) for i in range(3)])
        trial = ReferenceFitData(data.t_s, data.accel_body_mps2, data.rot_body_to_ned, data.vel_ned_mps, shifted,
                                 data.speed_sq_sum_rad2ps2, data.thrust_n)
        try:
            result = _fit_at(trial, prior, block_s, fit_quadratic)
        except ValueError:
            continue
        result.lag_s = float(lag)
        if best is None or result.residual_std_mps2[0] < best.residual_std_mps2[0]:
            best = result
    if best is None:
        return _fit_at(data, prior, block_s, fit_quadratic)
    best.notes.append(f"the reference read {best.lag_s:+.0f} s from the vehicle's time (the offset of "
                      f"-{max_lag_s:.0f}..+{max_lag_s:.0f} s with the smallest residual: the air's travel between "
                      "the reference and the vehicle)")
    return best


def _fit_at(data: ReferenceFitData, prior: Airframe, block_s: float, fit_quadratic: bool) -> ReferenceFitResult:
    m, rho = prior.mass_kg, prior.air_density_kgm3
    rel_ned = data.vel_ned_mps - data.wind_ned_mps
    v_r = np.einsum("nji,nj->ni", data.rot_body_to_ned, rel_ned)  # R^T (v - w)
    speed = np.linalg.norm(v_r, axis=1)
    a = data.accel_body_mps2
    rate = (len(data.t_s) - 1) / max(data.t_s[-1] - data.t_s[0], 1e-9)
    min_rows = max(int(0.8 * block_s * rate), 1)
    cols = [a, v_r, (speed[:, None] * v_r)]
    if data.speed_sq_sum_rad2ps2 is not None:
        cols.append(data.speed_sq_sum_rad2ps2[:, None])
    elif data.thrust_n is not None:
        cols.append(data.thrust_n[:, None])
    B = block_means(data.t_s, np.hstack(cols), block_s, min_rows)
    nb = len(B)
    if nb < 6:
        raise ValueError(f"{nb} blocks of {block_s:g} s with the reference: too short to calibrate against it "
                         f"(at least 6, a minute at 10 s blocks)")
    Ab, Vb, Qb = B[:, 0:3], B[:, 3:6], B[:, 6:9]
    notes: list[str] = []
    values: dict[str, float] = {}
    std: dict[str, float] = {}
    ident: dict[str, bool] = {}

    # horizontal: [k_lin / m, rho C_q / 2m, b_x, b_y] on the stacked x and y blocks
    y = np.concatenate([Ab[:, 0], Ab[:, 1]])
    lin = -np.concatenate([Vb[:, 0], Vb[:, 1]])
    quad = -np.concatenate([Qb[:, 0], Qb[:, 1]])
    bx = np.concatenate([np.ones(nb), np.zeros(nb)])
    by = 1.0 - bx
    A = np.column_stack([lin, quad, bx, by])
    x, sx, res_h = _lstsq(A, y)
    quad_ok = fit_quadratic and x[1] > 0 and x[1] > MIN_SIGNIFICANCE * sx[1] and x[0] > 0
    if not quad_ok:
        # the flight's airspeeds do not separate the quadratic drag from the linear: the quadratic is the
        # prior's, its part taken out of the specific force before the linear fit
        c_q_prior = float(np.mean(prior.drag_quadratic_m2[:2]))
        y2 = y - quad * (rho * c_q_prior / (2 * m))
        x2, sx2, res_h = _lstsq(A[:, [0, 2, 3]], y2)
        x = np.array([x2[0], rho * c_q_prior / (2 * m), x2[1], x2[2]])
        sx = np.array([sx2[0], math.nan, sx2[1], sx2[2]])
        notes.append(f"the quadratic drag is the prior's ({c_q_prior:.4g} m^2): the flight's airspeeds "
                     f"({float(np.min(np.linalg.norm(Vb[:, :2], axis=1))):.1f}-"
                     f"{float(np.max(np.linalg.norm(Vb[:, :2], axis=1))):.1f} m/s over its blocks) do not separate "
                     "it from the linear; calibrate on a flight that changes speed to fit it")
    values["k_lin_xy_kgps"], std["k_lin_xy_kgps"] = float(x[0] * m), float(sx[0] * m)
    ident["k_lin_xy_kgps"] = bool(x[0] > MIN_SIGNIFICANCE * sx[0])
    values["c_q_xy_m2"] = float(x[1] * 2 * m / rho)
    std["c_q_xy_m2"] = float(sx[1] * 2 * m / rho)
    ident["c_q_xy_m2"] = bool(quad_ok)
    values["offset_x_mps2"], std["offset_x_mps2"] = float(x[2]), float(sx[2])
    values["offset_y_mps2"], std["offset_y_mps2"] = float(x[3]), float(sx[3])
    ident["offset_x_mps2"] = ident["offset_y_mps2"] = True
    if not ident["k_lin_xy_kgps"]:
        notes.append("the linear drag is not separated from zero: the reference's wind hardly changed over the "
                     "blocks; the prior's drag is kept")

    # vertical: the thrust coefficient (or scale) and the vertical drag, the offset in z held at the prior's
    res_z = math.nan
    c_t = prior.motors.thrust_coeff_n_s2
    if B.shape[1] > 9:
        f_col = B[:, 9]
        yz = Ab[:, 2] - prior.accel_offset_body_mps2[2]
        Az = np.column_stack([-f_col / m, -Vb[:, 2] / m])
        xz, sz, res_z = _lstsq(Az, yz)
        vz_spread = float(np.std(Vb[:, 2]))
        z_ok = abs(xz[1]) > MIN_SIGNIFICANCE * sz[1] and xz[1] > 0
        if not z_ok:
            xz1, sz1, res_z = _lstsq(Az[:, :1], yz)
            xz, sz = np.array([xz1[0], 0.0]), np.array([sz1[0], math.nan])
            notes.append(f"the vertical drag is not identified (the vertical airspeed's block spread "
                         f"{vz_spread:.2f} m/s): it stays at the prior's; the vertical wind is then not observable "
                         "from this calibration")
        values["vertical_k_lin_kgps"], std["vertical_k_lin_kgps"] = float(xz[1]), float(sz[1])
        ident["vertical_k_lin_kgps"] = bool(z_ok)
        name = "thrust_coeff_n_s2" if data.speed_sq_sum_rad2ps2 is not None else "thrust_scale"
        values[name], std[name] = float(xz[0]), float(sz[0])
        ident[name] = bool(xz[0] > MIN_SIGNIFICANCE * sz[0])
        if name == "thrust_coeff_n_s2":
            c_t = float(xz[0])
    else:
        notes.append("no rotor speed or thrust in the log: the thrust is not calibrated")

    lin = np.array(prior.drag_linear_kgps, float)
    qd = np.array(prior.drag_quadratic_m2, float)
    if ident["k_lin_xy_kgps"]:
        lin[:2] = values["k_lin_xy_kgps"]
        qd[:2] = values["c_q_xy_m2"]
    if ident.get("vertical_k_lin_kgps"):
        lin[2] = values["vertical_k_lin_kgps"]
    offset = np.array(prior.accel_offset_body_mps2, float)
    offset[:2] = values["offset_x_mps2"], values["offset_y_mps2"]
    motors = prior.motors
    if ident.get("thrust_coeff_n_s2"):
        motors = replace(motors, thrust_coeff_n_s2=c_t)
    parts = set(prior.identified)
    if ident.get("thrust_coeff_n_s2") or ident.get("thrust_scale"):
        parts.add("thrust")
    if ident.get("vertical_k_lin_kgps"):
        parts.add("drag_z")
    if ident.get("k_lin_xy_kgps"):
        parts.add("drag_xy")
    if ident.get("offset_x_mps2") and ident.get("offset_y_mps2"):
        parts.add("accel_offset")
    airframe = prior.with_changes(drag_linear_kgps=lin, drag_quadratic_m2=qd, accel_offset_body_mps2=offset,
                                  motors=motors, identified=frozenset(parts))
    return ReferenceFitResult(airframe, values, std, ident, nb, block_s,
                              np.array([res_h, res_h, res_z]), notes)
