"""Airframe identification from a windless (or low-wind) flight: Delta1, Delta2, drag and thrust scale.

With no wind the air-relative velocity is ``v_r = R^T v``, and the accelerometer model (paper-notes
item 1, with the drag of companion.model.dynamics and a thrust scale s on the motor model) is linear
in the unknowns:

    m a_imu = -s f e3 - k (.) |v_r| v_r - l (.) v_r + R^T Delta1,   k = 1/2 rho C_d,  l = k_lin

(one equation per body axis and sample). This is weighted least squares over every sample; the
parameter covariance is ``sigma^2 (A^T A)^-1``, with sigma^2 from the residuals. Delta2 follows from
the rotational dynamics (paper eq. 4) as the mean residual ``J Omega' + Omega x J Omega - s M``
(every rotor's thrust, and so M, scales with s), with Omega' from centred differences of the
low-passed gyro.

v and R come from the production filter's kinematic mode, smoothed (``states_for_identification``).
A parameter is reported as not identified when the flight did not
excite it: its standard deviation exceeds a quarter of the larger of its estimate and its prior (for
instance, no forward flight leaves the x drag unidentified). It then keeps its prior value, and the
fit is solved again with it pinned, so that a correlated parameter does not absorb it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.estimation.nav_models import NavNoise
from companion.estimation.postfilter import zero_phase_lowpass
from companion.estimation.ukf import UkfConfig, WindUKF
from companion.estimation.wind_process import WindProcess
from companion.model.airframe import Airframe
from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState

PARAMETERS = ("thrust_scale", "drag_quadratic_m2", "drag_linear_kgps", "force_dist_ned_n")
_E3 = np.array([0.0, 0.0, 1.0])


@dataclass
class FlightData:
    """Time series of one flight on the IMU grid: what a companion logs."""

    t_s: np.ndarray  # (K,)
    accel_body_mps2: np.ndarray  # (K, 3)
    gyro_body_rps: np.ndarray  # (K, 3)
    thrust_n: np.ndarray  # (K,) from the motor outputs, over the interval ending at t_s
    moment_body_nm: np.ndarray  # (K, 3)
    gps_t_s: np.ndarray  # (G,)
    gps_pos_ned_m: np.ndarray  # (G, 3)


def identified_parts(prior: Airframe, ok: dict) -> frozenset[str]:
    """The airframe's calibrated parts (model.airframe.CALIBRATED_PARTS) after a fit whose per-parameter
    identified flags are ``ok``: the prior's, the thrust where its scale was identified, the vertical drag where
    either vertical drag term was, the horizontal drag where a term was on both x and y, the accelerometer
    offset where its x and y were (or the thrust axis's tilt, which is the same body-fixed force at hover)."""
    parts = set(prior.identified)
    if bool(np.all(ok.get("thrust_scale", False))):
        parts.add("thrust")
    drag = [np.atleast_1d(ok[k]).astype(bool) for k in ("drag_linear_kgps", "drag_quadratic_m2")
            if k in ok and np.size(ok[k]) == 3]
    if any(d[2] for d in drag):
        parts.add("drag_z")
    if any(d[0] and d[1] for d in drag):
        parts.add("drag_xy")
    # the thrust axis's tilt is a body-fixed specific force at hover too (folded into the offset: WindFitResult)
    if any(k in ok and bool(np.all(np.atleast_1d(ok[k])[:2])) for k in ("accel_offset_body_mps2", "thrust_tilt_rad")):
        parts.add("accel_offset")
    return frozenset(parts)


@dataclass
class IdentificationResult:
    values: dict[str, np.ndarray | float]
    std: dict[str, np.ndarray | float]
    identified: dict[str, np.ndarray | bool]
    messages: list[str] = field(default_factory=list)
    residual_std_mps2: float = math.nan

    def airframe(self, prior: Airframe) -> Airframe:
        """The prior airframe with every identified parameter replaced (thrust scale goes into T_max)."""
        from dataclasses import replace

        v, ok = self.values, self.identified
        cd = np.where(ok["drag_quadratic_m2"], v["drag_quadratic_m2"], prior.drag_quadratic_m2)
        kl = np.where(ok["drag_linear_kgps"], v["drag_linear_kgps"], prior.drag_linear_kgps)
        d1 = np.where(ok["force_dist_ned_n"], v["force_dist_ned_n"], prior.disturbance_force_ned_n)
        d2 = np.where(ok["torque_dist_body_nm"], v["torque_dist_body_nm"], prior.disturbance_torque_body_nm)
        motors = prior.motors
        if ok["thrust_scale"]:
            motors = replace(motors, thrust_max_n=motors.thrust_max_n * float(v["thrust_scale"]))
        return prior.with_changes(drag_quadratic_m2=cd, drag_linear_kgps=np.maximum(kl, 0.0), motors=motors,
                                  disturbance_force_ned_n=d1, disturbance_torque_body_nm=d2,
                                  identified=identified_parts(prior, ok))


def states_for_identification(data: FlightData, airframe: Airframe, initial: RigidBodyState,
                              noise: NavNoise | None = None):
    """Smoothed velocity and attitude of the flight from the filter in kinematic mode (a GPS-aided INS:
    the accelerometer is the input), so that no drag, thrust or disturbance model enters.

    ``noise``: the sensors' noise; give the GPS's own (an INS that trusts a 0.3 m receiver as a 0.1 m
    one has velocity errors ten times larger, and they bias the drag fit)."""
    config = UkfConfig(wind=WindProcess("random_walk", q_wind=1e-6), init_wind_std_mps=1e-3, kinematic=True,
                       noise=noise or NavNoise())
    est = WindUKF(airframe, initial, config, t0_s=data.t_s[0] - (data.t_s[1] - data.t_s[0]), record_history=True)
    g = 0
    for k in range(len(data.t_s)):
        est.hold_thrust(data.thrust_n[k])
        est.update(ImuMeasurement(data.t_s[k], data.accel_body_mps2[k], data.gyro_body_rps[k]))
        while g < len(data.gps_t_s) and data.gps_t_s[g] <= data.t_s[k] + 1e-9:
            est.update(GpsMeasurement(data.gps_t_s[g], data.gps_pos_ned_m[g]))
            g += 1
    est.flush()
    times, vecs, rot = est.smoothed_means()
    vel = vecs[:, est.layout.vector_slice("vel")]
    idx = np.clip(np.searchsorted(times, data.t_s - 1e-9), 0, len(times) - 1)
    return vel[idx], rot[idx]


def identify_airframe(data: FlightData, vel_ned: np.ndarray, rot: np.ndarray, prior: Airframe,
                      estimate: tuple[str, ...] = PARAMETERS, skip_s: float = 1.0) -> IdentificationResult:
    """Least-squares identification (module docstring). Parameters not in ``estimate`` stay at the prior."""
    keep = data.t_s >= data.t_s[0] + skip_s
    a = data.accel_body_mps2[keep]
    f = data.thrust_n[keep]
    R = rot[keep]
    v_r = np.einsum("nji,nj->ni", R, vel_ned[keep])
    speed = np.linalg.norm(v_r, axis=1, keepdims=True)
    m = prior.mass_kg
    half_rho = 0.5 * prior.air_density_kgm3
    n = len(f)

    # columns of the regression, each (n, 3): contribution to m a (body) per unit parameter
    cols: dict[str, list[np.ndarray]] = {
        "thrust_scale": [np.column_stack([np.zeros(n), np.zeros(n), -f])],
        "drag_quadratic_m2": [np.where(np.arange(3) == i, -half_rho * speed * v_r, 0.0) for i in range(3)],
        "drag_linear_kgps": [np.where(np.arange(3) == i, -v_r, 0.0) for i in range(3)],
        "force_dist_ned_n": [R[:, j, :] for j in range(3)],  # (R^T Delta1)_body = sum_j R[j, :] Delta1_j
    }
    prior_values = {"thrust_scale": 1.0, "drag_quadratic_m2": prior.drag_quadratic_m2,
                    "drag_linear_kgps": prior.drag_linear_kgps, "force_dist_ned_n": prior.disturbance_force_ned_n}
    scale = {"thrust_scale": 1.0, "drag_quadratic_m2": np.maximum(prior.drag_quadratic_m2, 1e-3),
             "drag_linear_kgps": np.maximum(prior.drag_linear_kgps, 0.05), "force_dist_ned_n": np.full(3, 0.2)}
    free = {(p, i) for p in estimate for i in range(len(cols[p]))}
    for _ in range(3):  # solve, pin what the flight did not excite, solve again
        names, theta, std, sigma2 = _solve(cols, prior_values, free, m * a)
        weak = set()
        for (p, i), th, sd in zip(names, theta, std, strict=True):
            bound = 0.25 * max(abs(th), float(np.atleast_1d(scale[p])[i]))
            if sd > bound:
                weak.add((p, i))
        if not weak:
            break
        free -= weak

    values: dict = {p: np.array(prior_values[p], dtype=float).copy() for p in PARAMETERS}
    stds: dict = {p: np.zeros_like(values[p]) for p in PARAMETERS}
    ok: dict = {p: np.zeros(np.shape(values[p]), dtype=bool) for p in PARAMETERS}
    for (p, i), th, sd in zip(names, theta, std, strict=True):
        if p == "thrust_scale":
            values[p], stds[p], ok[p] = float(th), float(sd), True
        else:
            values[p][i], stds[p][i], ok[p][i] = th, sd, True
    messages = []
    for p in estimate:
        for i in range(len(cols[p])):
            if (p, i) not in free:
                axis = "" if p == "thrust_scale" else f"[{('NED' if p == 'force_dist_ned_n' else 'xyz')[i]}]"
                messages.append(f"{p}{axis}: not identified: the flight did not excite it; kept the prior")
    ok["thrust_scale"] = bool(ok["thrust_scale"])

    # Delta2 from the rotational dynamics
    J = prior.inertia_kgm2
    dt = float(np.median(np.diff(data.t_s)))
    w = zero_phase_lowpass(data.gyro_body_rps, min(10.0, 0.2 / dt), 1.0 / dt)
    w_dot = np.gradient(w, dt, axis=0)
    resid2 = w_dot @ J.T + np.cross(w, w @ J.T) - float(values["thrust_scale"]) * data.moment_body_nm
    r2 = resid2[keep]
    values["torque_dist_body_nm"] = r2.mean(axis=0)
    corr = max(int(round(0.05 / dt)), 1)  # samples per correlation time of the low-passed residual
    stds["torque_dist_body_nm"] = r2.std(axis=0) / math.sqrt(max(len(r2) / corr, 1))
    ok["torque_dist_body_nm"] = stds["torque_dist_body_nm"] <= 0.25 * np.maximum(np.abs(values["torque_dist_body_nm"]),
                                                                                 0.05)
    return IdentificationResult(values, stds, ok, messages, math.sqrt(sigma2) / m)


def _solve(cols, prior_values, free, target):
    """Least squares for the free (parameter, index) pairs; the others move to the right-hand side."""
    names, columns = [], []
    for p in PARAMETERS:
        pv = np.atleast_1d(prior_values[p])
        for i, c in enumerate(cols[p]):
            if (p, i) in free:
                names.append((p, i))
                columns.append(c.reshape(-1))
            else:
                target = target - c * pv[i]
    y = target.reshape(-1)
    if not columns:
        return [], np.zeros(0), np.zeros(0), float(y @ y) / len(y)
    A = np.column_stack(columns)
    theta, *_ = np.linalg.lstsq(A, y, rcond=None)
    resid = y - A @ theta
    sigma2 = float(resid @ resid) / max(len(y) - len(theta), 1)
    std = np.sqrt(np.maximum(np.diag(sigma2 * np.linalg.pinv(A.T @ A)), 0.0) * _correlation_inflation(resid))
    return names, theta, std, sigma2


def _correlation_inflation(resid: np.ndarray) -> float:
    """Variance factor for time-correlated residuals: ``(1 + r) / (1 - r)`` with r the lag-one
    autocorrelation of each body axis's residual sequence (an AR(1) approximation), the largest axis.
    White residuals give 1; thrust known only at 50 Hz gives residuals correlated over a report
    interval, and parameter standard deviations that ignored it would be too small."""
    r3 = resid.reshape(-1, 3)
    worst = 1.0
    for i in range(3):
        e = r3[:, i] - r3[:, i].mean()
        denom = float(e @ e)
        if denom <= 0.0:
            continue
        r = min(max(float(e[1:] @ e[:-1]) / denom, 0.0), 0.99)
        worst = max(worst, (1.0 + r) / (1.0 - r))
    return worst
