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


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _vee(W: np.ndarray) -> np.ndarray:
    return np.array([W[2, 1], W[0, 2], W[1, 0]])


def unit_vector_derivatives(u: np.ndarray, du: np.ndarray, ddu: np.ndarray):
    """n = u/|u| with its first two time derivatives, given those of u.

    ``n' = u'/|u| - u (u.u')/|u|^3``,
    ``n'' = u''/|u| - (2 u' (u.u') + u (u'.u' + u.u''))/|u|^3 + 3 u (u.u')^2/|u|^5``.
    """
    norm = math.sqrt(float(u @ u))
    udu = float(u @ du)
    n = u / norm
    dn = du / norm - u * (udu / norm**3)
    ddn = (ddu / norm - (2.0 * du * udu + u * (float(du @ du) + float(u @ ddu))) / norm**3
           + 3.0 * u * (udu * udu) / norm**5)
    return n, dn, ddn


def desired_attitude(A: np.ndarray, A_dot: np.ndarray, A_ddot: np.ndarray, ref: FlatReference):
    """(R_c, Omega_c, Omega_c') from the thrust vector A, its derivatives and the heading.

    ``b3_c = -A/|A|``, ``b2_c = (b3_c x b1_d)/|.|``, ``b1_c = b2_c x b3_c``, differentiated
    analytically twice; ``Omega_c = vee(R_c^T R_c')``, ``Omega_c' = vee(R_c^T R_c'' - hat(Omega_c)^2)``.
    """
    b3c, b3c_d, b3c_dd = unit_vector_derivatives(-A, -A_dot, -A_ddot)
    cy, sy = math.cos(ref.yaw_rad), math.sin(ref.yaw_rad)
    b1d = np.array([cy, sy, 0.0])
    b1d_d = ref.yaw_rate_rps * np.array([-sy, cy, 0.0])
    b1d_dd = ref.yaw_acc_rps2 * np.array([-sy, cy, 0.0]) - ref.yaw_rate_rps**2 * b1d
    C = _cross(b3c, b1d)
    C_d = _cross(b3c_d, b1d) + _cross(b3c, b1d_d)
    C_dd = _cross(b3c_dd, b1d) + 2.0 * _cross(b3c_d, b1d_d) + _cross(b3c, b1d_dd)
    b2c, b2c_d, b2c_dd = unit_vector_derivatives(C, C_d, C_dd)
    b1c = _cross(b2c, b3c)
    b1c_d = _cross(b2c_d, b3c) + _cross(b2c, b3c_d)
    b1c_dd = _cross(b2c_dd, b3c) + 2.0 * _cross(b2c_d, b3c_d) + _cross(b2c, b3c_dd)
    Rc = np.column_stack([b1c, b2c, b3c])
    Rc_d = np.column_stack([b1c_d, b2c_d, b3c_d])
    Rc_dd = np.column_stack([b1c_dd, b2c_dd, b3c_dd])
    Wc = _vee(Rc.T @ Rc_d)
    Wc_hat = _hat(Wc)
    Wc_d = _vee(Rc.T @ Rc_dd - Wc_hat @ Wc_hat)
    return Rc, Wc, Wc_d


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
        self.gains = gains or ControllerGains.from_bandwidth(airframe)
        self.delta1_hat = np.zeros(3) if force_dist_ned_hat is None else np.asarray(force_dist_ned_hat)
        self.delta2_hat = np.zeros(3) if torque_dist_body_hat is None else np.asarray(torque_dist_body_hat)
        self.reset()

    def reset(self) -> None:
        self.int_pos = np.zeros(3)
        self.int_att = np.zeros(3)

    def set_disturbance_estimate(self, force_dist_ned: np.ndarray, torque_dist_body: np.ndarray) -> None:
        """Feed forward known fixed disturbances (Delta1, Delta2), e.g. from identification."""
        self.delta1_hat = np.asarray(force_dist_ned, dtype=float)
        self.delta2_hat = np.asarray(torque_dist_body, dtype=float)

    def update(self, state: RigidBodyState, ref: FlatReference, dt: float) -> ControlOutput:
        """One control step: (f, M) for ``state`` tracking ``ref``; integrals advance by ``dt``."""
        k = self.gains
        m, g = self.m, self.g
        R, W = state.rot_body_to_ned, state.rate_body

        # ---- position loop
        e_x = state.pos_ned - ref.pos_ned
        e_v = state.vel_ned - ref.vel_ned
        int_term = k.k_i * self.int_pos
        A = -k.k_x * e_x - k.k_v * e_v - int_term - m * g * _E3 + m * ref.acc_ned - self.delta1_hat
        b3 = R[:, 2]
        f = -float(A @ b3)
        b3_dot = R @ _cross(W, _E3)
        acc = g * _E3 - (f / m) * b3 + self.delta1_hat / m
        e_a = acc - ref.acc_ned
        A_dot = -k.k_x * e_v - k.k_v * e_a - k.k_i * e_x + m * ref.jerk_ned
        f_dot = -float(A_dot @ b3) - float(A @ b3_dot)
        jerk = -(f_dot / m) * b3 - (f / m) * b3_dot
        e_j = jerk - ref.jerk_ned
        A_ddot = -k.k_x * e_a - k.k_v * e_j - k.k_i * e_v + m * ref.snap_ned

        Rc, Wc, Wc_d = desired_attitude(A, A_dot, A_ddot, ref)

        # ---- attitude loop
        RtRc = R.T @ Rc
        e_R = 0.5 * _vee(Rc.T @ R - RtRc)
        W_c_body = RtRc @ Wc
        e_W = W - W_c_body
        JW = self.J @ W
        M = (-k.k_R * e_R - k.k_W * e_W - k.k_I * self.int_att + _cross(W, JW)
             - self.J @ (_cross(W, W_c_body) - RtRc @ Wc_d) - self.delta2_hat)

        # ---- integrals, clamped so that their contribution stays within the limits
        self.int_pos = _clamp_contribution(self.int_pos + dt * e_x, k.k_i, k.integral_force_limit_n)
        self.int_att = _clamp_contribution(self.int_att + dt * e_R, k.k_I, k.integral_torque_limit_nm)

        return ControlOutput(max(f, 0.0), M, Rc, Wc, e_x, e_R)


def _clamp_contribution(integral: np.ndarray, gain: np.ndarray, limit: float) -> np.ndarray:
    """Anti-windup: clip each axis so that |gain * integral| <= limit."""
    bound = limit / np.maximum(gain, 1e-12)
    return np.clip(integral, -bound, bound)
