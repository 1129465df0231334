"""The GPS receiver's lag at a fix's stamp, fitted from a flight (issue 25, point 1: ``companion calibrate``
writes what ``[link] gps_delay_s`` should be where the vehicle's parameters do not say it, or say it wrong).

A fix stamped at t describes the vehicle's position at t - tau. The IMU, rotated to NED with the flight's
attitude, integrated twice, gives the trajectory up to a drift that over a few seconds is a quadratic in
time (an initial position and velocity, and a constant acceleration error: the accelerometer's offset and the
attitude's error against gravity):

    p_gps(t_k) = p_imu(t_k - tau) + c0 + c1 (t_k - t_w) + c2 (t_k - t_w)^2 + e_k,  a_ned = R f_body + g e_down

per window w of WINDOW_S and per axis (project model; the kinematics of paper eq. 1 without the forces).
tau is the lag whose least-squares residual, summed over the windows, is least; its 1-sigma comes from the
residual's curvature there (a chi-square of one degree of freedom: r(tau) - r_min = sigma_e^2 at one sigma).
A flight that does not accelerate (a hover) has a flat residual: the lag is then not identifiable, and said.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WINDOW_S = 5.0
LAGS_S = np.arange(-0.10, 0.4001, 0.005)  # the lags tried (s): a negative one would be a stamp before the fix
MAX_STD_S = 0.02  # a fit looser than this is not identifiable: it would not improve a firmware's default
MIN_FIXES_PER_WINDOW = 10


@dataclass
class GpsLagFit:
    lag_s: float  # nan where not identifiable
    std_s: float
    fixes: int  # fixes in the fit
    identifiable: bool
    why_not: str = ""
    lags_s: np.ndarray | None = None  # the lags tried and the residual of each (m^2), for a plot
    residual_m2: np.ndarray | None = None


def imu_positions_ned(t_s: np.ndarray, accel_body_mps2: np.ndarray, rot_body_to_ned: np.ndarray,
                      gravity_mps2: float) -> np.ndarray:
    """The IMU's trajectory (NED, m) from rest at the origin: ``a_ned = R f_body + g e_down`` integrated twice
    by trapezoids (module docstring; the drift is taken out window by window)."""
    a_ned = np.einsum("kij,kj->ki", rot_body_to_ned, accel_body_mps2)
    a_ned[:, 2] += gravity_mps2
    dt = np.diff(t_s)[:, None]
    vel = np.vstack([np.zeros(3), np.cumsum(0.5 * (a_ned[1:] + a_ned[:-1]) * dt, axis=0)])
    return np.vstack([np.zeros(3), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)])


def fit_gps_lag(imu_t_s: np.ndarray, accel_body_mps2: np.ndarray, rot_body_to_ned: np.ndarray, gravity_mps2: float,
                gps_t_s: np.ndarray, gps_ned_m: np.ndarray, use: np.ndarray | None = None) -> GpsLagFit:
    """The lag tau of the fixes (stamped ``gps_t_s``, at ``gps_ned_m``) behind the IMU (module docstring);
    ``use``: the IMU samples to fit over (in the air), all by default."""
    p_imu = imu_positions_ned(imu_t_s, accel_body_mps2, rot_body_to_ned, gravity_mps2)
    use = np.ones(len(imu_t_s), bool) if use is None else np.asarray(use, bool)
    lo, hi = imu_t_s[0] + LAGS_S[-1], imu_t_s[-1] + LAGS_S[0]
    inside = (gps_t_s >= lo) & (gps_t_s <= hi)
    inside &= use[np.clip(np.searchsorted(imu_t_s, gps_t_s), 0, len(imu_t_s) - 1)]
    windows = []
    t0 = gps_t_s[inside][0] if inside.any() else 0.0
    for w in np.unique(np.floor((gps_t_s[inside] - t0) / WINDOW_S)):
        k = np.flatnonzero(inside)[np.floor((gps_t_s[inside] - t0) / WINDOW_S) == w]
        if len(k) >= MIN_FIXES_PER_WINDOW:
            windows.append(k)
    fixes = int(sum(len(k) for k in windows))
    if not windows:
        return GpsLagFit(np.nan, np.nan, 0, False, "too few fixes in the air")
    residual = np.zeros(len(LAGS_S))
    dof = 0
    for k in windows:
        tk = gps_t_s[k] - gps_t_s[k].mean()
        basis = np.column_stack([np.ones_like(tk), tk, tk * tk])
        q, _ = np.linalg.qr(basis)  # the drift's span; the residual is what is outside it
        dof += 3 * (len(k) - 3)
        # the IMU over the window's span and every lag, interpolated at once: (lags, fixes) per axis
        lo_i = max(int(np.searchsorted(imu_t_s, gps_t_s[k[0]] - LAGS_S[-1])) - 1, 0)
        hi_i = int(np.searchsorted(imu_t_s, gps_t_s[k[-1]] - LAGS_S[0])) + 1
        t_w = imu_t_s[lo_i:hi_i]
        at = (gps_t_s[k][None, :] - LAGS_S[:, None]).ravel()
        shifted = np.stack([np.interp(at, t_w, p_imu[lo_i:hi_i, a]).reshape(len(LAGS_S), len(k))
                            for a in range(3)], axis=-1)  # (lags, fixes, 3)
        d = gps_ned_m[k][None, :, :] - shifted
        d -= np.einsum("ij,ljk->lik", q, np.einsum("ji,ljk->lik", q, d))
        residual += np.einsum("lik,lik->l", d, d)
    i = int(np.argmin(residual))
    fit = GpsLagFit(np.nan, np.nan, fixes, False, lags_s=LAGS_S.copy(), residual_m2=residual)
    if i in (0, len(LAGS_S) - 1):
        fit.why_not = f"the least residual is at the end of the lags tried ({LAGS_S[i]:+.3f} s)"
        return fit
    # a parabola through the least residual and its neighbours: the lag between grid points, and the curvature
    r0, r1, r2 = residual[i - 1:i + 2]
    h = LAGS_S[1] - LAGS_S[0]
    curvature = (r0 - 2.0 * r1 + r2) / (h * h)
    sigma2 = residual[i] / max(dof, 1)
    if not curvature > 0.0:
        fit.why_not = "the residual is flat: the flight did not accelerate enough to tell the lag"
        return fit
    fit.lag_s = float(LAGS_S[i] + 0.5 * h * (r0 - r2) / (r0 - 2.0 * r1 + r2))
    fit.std_s = float(np.sqrt(2.0 * sigma2 / curvature))
    fit.identifiable = fit.std_s <= MAX_STD_S
    if not fit.identifiable:
        fit.why_not = (f"1-sigma {fit.std_s:.3f} s, over {MAX_STD_S:g} s: the flight did not accelerate enough to "
                       "tell the lag")
    return fit
