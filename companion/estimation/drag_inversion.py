"""The paper's wind prior: invert the drag law on the accelerometer (paper Section II-B/C, notes item 6).

From the accelerometer model (paper-notes item 1) the measured drag is

    D_meas = m a_imu + f e3 - R^T Delta1,

and the drag law ``D_i = -(k_i |v_r| + l_i) v_r,i`` (k = 1/2 rho C_d, l = k_lin) is solved for the
air-relative velocity v_r. With l = 0 (the paper) it has the closed form ``u = -D/k = |v_r| v_r``,
``|v_r| = sqrt(|u|)``, ``v_r = u / sqrt(|u|)``; with l != 0 the airspeed s = |v_r| is the root of
``sum_i (D_i / (k_i s + l_i))^2 = s^2`` (Newton). Then ``v_w = v - R v_r``.

Near zero airspeed this is ill-conditioned: ``d|v_r| / d|u| = 1 / (2 sqrt(|u|))`` grows without
bound, so accelerometer noise turns into a large, biased airspeed (paper-notes item 6).
"""

from __future__ import annotations

import numpy as np

from companion.model.dynamics import RigidBodyModel

_E3 = np.array([0.0, 0.0, 1.0])


def air_velocity_from_drag(drag_body_n: np.ndarray, half_rho_cd: np.ndarray, k_lin: np.ndarray) -> np.ndarray:
    """Solve ``D = -(k |v_r| + l) v_r`` (per body axis) for v_r, body FRD, m/s."""
    D = np.asarray(drag_body_n, dtype=float)
    if not np.any(D):
        return np.zeros(3)
    if not np.any(k_lin):
        u = -D / half_rho_cd
        norm_u = float(np.sqrt(u @ u))
        return u / np.sqrt(norm_u) if norm_u > 0.0 else np.zeros(3)
    # Newton on g(s) = sum (D_i / (k_i s + l_i))^2 - s^2, decreasing in s >= 0
    s = float(np.sqrt(np.linalg.norm(D / half_rho_cd)))
    for _ in range(20):
        den = half_rho_cd * s + k_lin
        r = D / den
        g = float(r @ r) - s * s
        dg = float(-2.0 * np.sum(r * r * half_rho_cd / den)) - 2.0 * s
        step = g / dg
        s = max(s - step, 0.0)
        if abs(step) < 1e-12:
            break
    return -D / (half_rho_cd * s + k_lin)


def wind_from_accelerometer(model: RigidBodyModel, accel_body_mps2: np.ndarray, thrust_n: float,
                            rot_body_to_ned: np.ndarray, vel_ned_mps: np.ndarray,
                            force_dist_ned_n: np.ndarray) -> np.ndarray:
    """The paper's wind prior ``v_w = v - R v_r(D_meas)``, D_meas as in the module docstring."""
    R = rot_body_to_ned
    drag = model.mass_kg * np.asarray(accel_body_mps2) + thrust_n * _E3 - R.T @ force_dist_ned_n
    v_r = air_velocity_from_drag(drag, model.half_rho_cd, model.k_lin)
    return vel_ned_mps - R @ v_r
