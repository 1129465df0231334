"""Geometric tracking controller on SE(3) (Lee, Leok & McClamroch 2010; FDCL uav_simulator form).

NED world, FRD body, thrust along -R e3 (paper-notes, Conventions), so the translational model is
``m v' = m g e3 - f R e3 + Delta1`` and the controller's desired thrust vector is

    A = -k_x e_x - k_v e_v - k_i int(e_x) - m g e3 + m a_d - Delta1_hat,   b3_c = -A / |A|,
    f = -A . R e3.

The desired attitude R_c = [b1_c, b2_c, b3_c] with b2_c = (b3_c x b1_d)/|.|, b1_c = b2_c x b3_c,
b1_d = [cos psi, sin psi, 0]. Its rate and acceleration are computed analytically from the
reference's jerk and snap (A', A'' below), never by differencing:

    A'  = -k_x e_v - k_v e_a - k_i e_x + m j_d,      e_a = (g e3 - f/m b3 + Delta1_hat/m) - a_d
    A'' = -k_x e_a - k_v e_j - k_i e_v + m s_d,      e_j = (-f'/m b3 - f/m R hat(Omega) e3) - j_d
    Omega_c = vee(R_c^T R_c'),   Omega_c' = vee(R_c^T R_c'' - hat(Omega_c)^2)

Attitude (Lee 2010 eq. 12, with an integral term as in FDCL):

    e_R = 1/2 vee(R_c^T R - R^T R_c),  e_W = Omega - R^T R_c Omega_c
    M = -k_R e_R - k_W e_W - k_I int(e_R) + Omega x J Omega
        - J (hat(Omega) R^T R_c Omega_c - R^T R_c Omega_c') - Delta2_hat

The controller flies on whatever state it is handed: truth, or an estimator's output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.control.reference import FlatReference
from companion.model.airframe import Airframe
from companion.model.state import RigidBodyState

_E3 = np.array([0.0, 0.0, 1.0])

# The controller runs once per vehicle step in every SITL flight. Its vectors have three components, where
# a numpy call costs more than the arithmetic: the math below is on tuples of floats.


def _cross(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _add(a, b) -> tuple:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _add_2nd(a, b, c) -> tuple:
    """``a + 2 b + c``: Leibniz's rule for the second derivative of a product."""
    return (a[0] + 2.0 * b[0] + c[0], a[1] + 2.0 * b[1] + c[1], a[2] + 2.0 * b[2] + c[2])


def _mat_vec(M, v) -> tuple:
    """``M v`` for M as three row tuples."""
    return (_dot(M[0], v), _dot(M[1], v), _dot(M[2], v))


def _unit_vector_derivatives(u, du, ddu):
    """unit_vector_derivatives() on tuples."""
    u0, u1, u2 = u
    d0, d1, d2 = du
    e0, e1, e2 = ddu
    nn = u0 * u0 + u1 * u1 + u2 * u2
    inv = 1.0 / math.sqrt(nn)
    inv3 = inv / nn
    udu = u0 * d0 + u1 * d1 + u2 * d2
    a = udu * inv3
    c2 = 2.0 * a
    c1 = (d0 * d0 + d1 * d1 + d2 * d2 + u0 * e0 + u1 * e1 + u2 * e2) * inv3 - 3.0 * udu * udu * inv3 / nn
    return ((u0 * inv, u1 * inv, u2 * inv),
            (d0 * inv - u0 * a, d1 * inv - u1 * a, d2 * inv - u2 * a),
            (e0 * inv - d0 * c2 - u0 * c1, e1 * inv - d1 * c2 - u1 * c1, e2 * inv - d2 * c2 - u2 * c1))


def unit_vector_derivatives(u: np.ndarray, du: np.ndarray, ddu: np.ndarray):
    """n = u/|u| with its first two time derivatives, given those of u.

    ``n' = u'/|u| - u (u.u')/|u|^3``,
    ``n'' = u''/|u| - (2 u' (u.u') + u (u'.u' + u.u''))/|u|^3 + 3 u (u.u')^2/|u|^5``.
    """
    n, dn, ddn = _unit_vector_derivatives(np.asarray(u, float).tolist(), np.asarray(du, float).tolist(),
                                          np.asarray(ddu, float).tolist())
    return np.array(n), np.array(dn), np.array(ddn)


def _desired_attitude(A, A_dot, A_ddot, yaw_rad: float, yaw_rate_rps: float, yaw_acc_rps2: float):
    """desired_attitude() on tuples: (R_c as its three columns b1_c, b2_c, b3_c; Omega_c; Omega_c')."""
    b3c, b3c_d, b3c_dd = _unit_vector_derivatives((-A[0], -A[1], -A[2]), (-A_dot[0], -A_dot[1], -A_dot[2]),
                                                  (-A_ddot[0], -A_ddot[1], -A_ddot[2]))
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    r, r2 = yaw_rate_rps, yaw_rate_rps * yaw_rate_rps
    b1d = (cy, sy, 0.0)
    b1d_d = (-r * sy, r * cy, 0.0)
    b1d_dd = (-yaw_acc_rps2 * sy - r2 * cy, yaw_acc_rps2 * cy - r2 * sy, 0.0)
    C = _cross(b3c, b1d)
    C_d = _add(_cross(b3c_d, b1d), _cross(b3c, b1d_d))
    C_dd = _add_2nd(_cross(b3c_dd, b1d), _cross(b3c_d, b1d_d), _cross(b3c, b1d_dd))
    b2c, b2c_d, b2c_dd = _unit_vector_derivatives(C, C_d, C_dd)
    b1c = _cross(b2c, b3c)
    b1c_d = _add(_cross(b2c_d, b3c), _cross(b2c, b3c_d))
    b1c_dd = _add_2nd(_cross(b2c_dd, b3c), _cross(b2c_d, b3c_d), _cross(b2c, b3c_dd))
    # vee(R_c^T R_c'): element (i, j) of R_c^T X is column i of R_c dotted with column j of X
    Wc = (_dot(b3c, b2c_d), _dot(b1c, b3c_d), _dot(b2c, b1c_d))
    # hat(w)^2 = w w^T - |w|^2 I: its off-diagonal elements (2,1), (0,2), (1,0) are w2 w1, w0 w2, w1 w0
    Wc_d = (_dot(b3c, b2c_dd) - Wc[2] * Wc[1], _dot(b1c, b3c_dd) - Wc[0] * Wc[2], _dot(b2c, b1c_dd) - Wc[1] * Wc[0])
    return (b1c, b2c, b3c), Wc, Wc_d


def _columns_to_matrix(cols) -> np.ndarray:
    return np.array(cols).T


def desired_attitude(A: np.ndarray, A_dot: np.ndarray, A_ddot: np.ndarray, ref: FlatReference):
    """(R_c, Omega_c, Omega_c') from the thrust vector A, its derivatives and the heading.

    ``b3_c = -A/|A|``, ``b2_c = (b3_c x b1_d)/|.|``, ``b1_c = b2_c x b3_c``, differentiated
    analytically twice; ``Omega_c = vee(R_c^T R_c')``, ``Omega_c' = vee(R_c^T R_c'' - hat(Omega_c)^2)``.
    """
    cols, Wc, Wc_d = _desired_attitude(np.asarray(A, float).tolist(), np.asarray(A_dot, float).tolist(),
                                       np.asarray(A_ddot, float).tolist(), ref.yaw_rad, ref.yaw_rate_rps,
                                       ref.yaw_acc_rps2)
    return _columns_to_matrix(cols), np.array(Wc), np.array(Wc_d)


def flat_state(ref: FlatReference, airframe: Airframe,
               force_dist_ned: np.ndarray | None = None) -> RigidBodyState:
    """The rigid-body state that flies ``ref`` exactly (differential flatness), drag neglected.

    With zero tracking error ``A = m (a_d - g e3) - Delta1``, ``A' = m j_d``, ``A'' = m s_d``; the
    attitude and rate are then those of desired_attitude().
    """
    m, g = airframe.mass_kg, airframe.gravity_mps2
    d1 = np.zeros(3) if force_dist_ned is None else np.asarray(force_dist_ned, dtype=float)
    A = m * (ref.acc_ned - g * _E3) - d1
    Rc, Wc, _ = desired_attitude(A, m * ref.jerk_ned, m * ref.snap_ned, ref)
    return RigidBodyState(np.array(ref.pos_ned, dtype=float), np.array(ref.vel_ned, dtype=float), Rc, Wc)


@dataclass(frozen=True)
class ControllerGains:
    """Gains, per axis. Units: k_x N/m, k_v N s/m, k_i N/(m s), k_R N m/rad, k_W N m s/rad."""

    k_x: np.ndarray
    k_v: np.ndarray
    k_i: np.ndarray
    k_R: np.ndarray
    k_W: np.ndarray
    k_I: np.ndarray
    integral_force_limit_n: float = 4.0
    integral_torque_limit_nm: float = 2.0

    @classmethod
    def from_bandwidth(
        cls,
        airframe: Airframe,
        position_bandwidth_rps: float = 4.0,
        position_damping: float = 0.9,
        attitude_bandwidth_rps: float = 16.0,
        attitude_damping: float = 0.9,
        position_integral_time_s: float = 2.0,
        attitude_integral_time_s: float = 0.5,
    ) -> ControllerGains:
        """Second-order loop gains: ``k = I w^2``, ``k_d = 2 zeta I w``, ``k_int = k / T_int``.

        The attitude loop is four times faster than the position loop so the two separate; the
        integral times keep both third-order loops stable (k_int < k k_d / I).
        """
        m = airframe.mass_kg
        J = np.diag(airframe.inertia_kgm2)
        wp, wa = position_bandwidth_rps, attitude_bandwidth_rps
        k_x = np.full(3, m * wp * wp)
        k_R = J * wa * wa
        return cls(
            k_x=k_x,
            k_v=np.full(3, 2.0 * position_damping * m * wp),
            k_i=k_x / position_integral_time_s,
            k_R=k_R,
            k_W=2.0 * attitude_damping * J * wa,
            k_I=k_R / attitude_integral_time_s,
        )


@dataclass(frozen=True)
class ControlOutput:
    """Thrust (N, along -b3), body torque (N m), and what the controller aimed for."""

    thrust_n: float
    moment_body_nm: np.ndarray
    rot_cmd: np.ndarray
    rate_cmd_body: np.ndarray
    pos_error_ned: np.ndarray
    att_error: np.ndarray


class GeometricController:
    """Tracks a FlatReference; holds the integral states, so one instance per vehicle."""

    def __init__(
        self,
        airframe: Airframe,
        gains: ControllerGains | None = None,
        force_dist_ned_hat: np.ndarray | None = None,
        torque_dist_body_hat: np.ndarray | None = None,
    ):
        self.m = airframe.mass_kg
        self.g = airframe.gravity_mps2
        self.J = np.array(airframe.inertia_kgm2, dtype=float)
        self.gains = k = gains or ControllerGains.from_bandwidth(airframe)
        self._J_rows = tuple(tuple(row) for row in self.J.tolist())
        self._k = tuple(tuple(np.broadcast_to(np.asarray(g, float), 3).tolist())
                        for g in (k.k_x, k.k_v, k.k_i, k.k_R, k.k_W, k.k_I))
        self._int_pos_bound = _contribution_bound(k.k_i, k.integral_force_limit_n)
        self._int_att_bound = _contribution_bound(k.k_I, k.integral_torque_limit_nm)
        self._constants = (float(self.m), float(self.g), self._J_rows, self._k, self._int_pos_bound,
                           self._int_att_bound)
        self.set_disturbance_estimate(np.zeros(3) if force_dist_ned_hat is None else force_dist_ned_hat,
                                      np.zeros(3) if torque_dist_body_hat is None else torque_dist_body_hat)
        self.reset()

    def reset(self) -> None:
        self._int_pos = (0.0, 0.0, 0.0)
        self._int_att = (0.0, 0.0, 0.0)

    @property
    def int_pos(self) -> np.ndarray:
        """The position error's integral, m s."""
        return np.array(self._int_pos)

    @property
    def int_att(self) -> np.ndarray:
        """The attitude error's integral, rad s."""
        return np.array(self._int_att)

    def set_disturbance_estimate(self, force_dist_ned: np.ndarray, torque_dist_body: np.ndarray) -> None:
        """Feed forward known fixed disturbances (Delta1, Delta2), e.g. from identification."""
        self.delta1_hat = np.array(force_dist_ned, dtype=float)
        self.delta2_hat = np.array(torque_dist_body, dtype=float)
        self._d1 = tuple(self.delta1_hat.tolist())
        self._d2 = tuple(self.delta2_hat.tolist())

    def update(self, state: RigidBodyState, ref: FlatReference, dt: float) -> ControlOutput:
        """One control step: (f, M) for ``state`` tracking ``ref``; integrals advance by ``dt``.

        The equations are the module's (Lee 2010, FDCL form), in control_law.
        """
        R = state.rot_body_to_ned.tolist()
        f, M, cols, Wc, e_x, e_R, self._int_pos, self._int_att = control_law(
            (tuple(R[0]), tuple(R[1]), tuple(R[2])), tuple(state.rate_body.tolist()), tuple(state.pos_ned.tolist()),
            tuple(state.vel_ned.tolist()), tuple(ref.pos_ned.tolist()), tuple(ref.vel_ned.tolist()),
            tuple(ref.acc_ned.tolist()), tuple(ref.jerk_ned.tolist()), tuple(ref.snap_ned.tolist()),
            (float(ref.yaw_rad), float(ref.yaw_rate_rps), float(ref.yaw_acc_rps2)), self._constants, self._d1,
            self._d2, self._int_pos, self._int_att, float(dt))
        return ControlOutput(max(f, 0.0), np.array(M), _columns_to_matrix(cols), np.array(Wc), np.array(e_x),
                             np.array(e_R))


def _sub(a, b) -> tuple:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _feedback(k_p, e, k_d, e_d, k_i, e_i, m, feed_forward) -> tuple:
    """``-k_p e - k_d e' - k_i e_i + m ff`` per axis: the position loop's thrust vector and its derivatives."""
    return (-k_p[0] * e[0] - k_d[0] * e_d[0] - k_i[0] * e_i[0] + m * feed_forward[0],
            -k_p[1] * e[1] - k_d[1] * e_d[1] - k_i[1] * e_i[1] + m * feed_forward[1],
            -k_p[2] * e[2] - k_d[2] * e_d[2] - k_i[2] * e_i[2] + m * feed_forward[2])


def _integrate_clamped(integral, dt: float, error, bound) -> tuple:
    """``clamp(i + dt e, -bound, bound)`` per axis (anti-windup)."""
    return (min(max(integral[0] + dt * error[0], -bound[0]), bound[0]),
            min(max(integral[1] + dt * error[1], -bound[1]), bound[1]),
            min(max(integral[2] + dt * error[2], -bound[2]), bound[2]))


def control_law(R, W, pos, vel, p_d, v_d, a_d, j_d, s_d, yaw, constants, d1, d2, int_pos, int_att, dt: float):
    """The module's equations (Lee 2010, FDCL form) for one state, on tuples of floats.

    R: rows of R (body FRD -> NED); W: Omega (body, rad/s); pos, vel: NED; p_d .. s_d: the reference's position
    and its four derivatives; yaw: (psi, psi', psi''); constants: (m, g, J rows, (k_x, k_v, k_i, k_R, k_W, k_I),
    integral bounds (position, attitude)); d1, d2: Delta1_hat (NED, N), Delta2_hat (body, N m); int_pos, int_att:
    the integrals of e_x and e_R before this step.

    Returns (f, M, columns of R_c, Omega_c, e_x, e_R, int_pos, int_att), the integrals advanced by ``dt`` and
    clamped so that their contribution stays within the gains' limits. ``f`` is unclamped (may be negative).
    Plain arithmetic on tuples: a SITL vehicle runs this 200 times a simulated second, and on three components a
    numpy call costs more than the arithmetic.
    """
    m, g, J, gains, bound_pos, bound_att = constants
    kx, kv, ki, kR, kW, kI = gains

    # ---- position loop
    e_x = _sub(pos, p_d)
    e_v = _sub(vel, v_d)
    A = _feedback(kx, e_x, kv, e_v, ki, int_pos, m, a_d)
    A = (A[0] - d1[0], A[1] - d1[1], A[2] - d1[2] - m * g)
    b3 = (R[0][2], R[1][2], R[2][2])
    f = -_dot(A, b3)
    b3_dot = _mat_vec(R, (W[1], -W[0], 0.0))  # R (Omega x e3)
    e_a = (-(f / m) * b3[0] + d1[0] / m - a_d[0], -(f / m) * b3[1] + d1[1] / m - a_d[1],
           -(f / m) * b3[2] + d1[2] / m - a_d[2] + g)
    A_dot = _feedback(kx, e_v, kv, e_a, ki, e_x, m, j_d)
    f_dot = -_dot(A_dot, b3) - _dot(A, b3_dot)
    e_j = (-(f_dot / m) * b3[0] - (f / m) * b3_dot[0] - j_d[0], -(f_dot / m) * b3[1] - (f / m) * b3_dot[1] - j_d[1],
           -(f_dot / m) * b3[2] - (f / m) * b3_dot[2] - j_d[2])
    A_ddot = _feedback(kx, e_a, kv, e_j, ki, e_v, m, s_d)

    cols, Wc, Wc_d = _desired_attitude(A, A_dot, A_ddot, yaw[0], yaw[1], yaw[2])

    # ---- attitude loop; R^T R_c has (i, j) = column i of R . column j of R_c
    c0, c1 = (R[0][0], R[1][0], R[2][0]), (R[0][1], R[1][1], R[2][1])
    X = ((_dot(c0, cols[0]), _dot(c0, cols[1]), _dot(c0, cols[2])),
         (_dot(c1, cols[0]), _dot(c1, cols[1]), _dot(c1, cols[2])),
         (_dot(b3, cols[0]), _dot(b3, cols[1]), _dot(b3, cols[2])))
    # e_R = 1/2 vee(R_c^T R - R^T R_c) = 1/2 vee(X^T - X), X = R^T R_c
    e_R = (0.5 * (X[1][2] - X[2][1]), 0.5 * (X[2][0] - X[0][2]), 0.5 * (X[0][1] - X[1][0]))
    W_c_body = _mat_vec(X, Wc)
    gyro = _cross(W, _mat_vec(J, W))
    J_ff = _mat_vec(J, _sub(_cross(W, W_c_body), _mat_vec(X, Wc_d)))
    M = (-kR[0] * e_R[0] - kW[0] * (W[0] - W_c_body[0]) - kI[0] * int_att[0] + gyro[0] - J_ff[0] - d2[0],
         -kR[1] * e_R[1] - kW[1] * (W[1] - W_c_body[1]) - kI[1] * int_att[1] + gyro[1] - J_ff[1] - d2[1],
         -kR[2] * e_R[2] - kW[2] * (W[2] - W_c_body[2]) - kI[2] * int_att[2] + gyro[2] - J_ff[2] - d2[2])

    # ---- integrals, clamped so that their contribution stays within the limits
    return (f, M, cols, Wc, e_x, e_R, _integrate_clamped(int_pos, dt, e_x, bound_pos),
            _integrate_clamped(int_att, dt, e_R, bound_att))


def _contribution_bound(gain: np.ndarray, limit: float) -> tuple:
    """Anti-windup: the bound on each axis of an integral such that |gain * integral| <= limit."""
    return tuple((limit / np.maximum(np.broadcast_to(np.asarray(gain, float), 3), 1e-12)).tolist())
