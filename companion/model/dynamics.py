"""Rigid-body dynamics of a multirotor in wind, batch over N states (paper eqs. 1-6, paper-notes).

State layout, one row per state, shape (N, 18), world NED / body FRD, SI:

    [0:3]   x      position, NED, m
    [3:6]   v      velocity, NED, m/s
    [6:15]  R      rotation body FRD -> NED, row-major 3x3
    [15:18] Omega  angular velocity, body FRD, rad/s

Equations (paper-notes "Model", which corrects the printed eqs. 2 and 5):

    x'     = v                                                       (eq. 1)
    v'     = g e3 - (f/m) R e3 + (1/m) R D + (1/m) Delta1            (eq. 5)
    R'     = R hat(Omega)                                            (eq. 3)
    Omega' = J^-1 (-Omega x J Omega + M + Delta2)                    (eq. 4)
    D      = -1/2 rho C_d |v_r| v_r - k_lin v_r,  v_r = R^T (v - v_w)  (eq. 6, plus linear term)

C_d and k_lin are diagonal (per body axis). Delta1 is a world-frame force, Delta2 a body torque.
The accelerometer measures specific force (paper-notes item 1):

    a_imu = R^T (v' - g e3) = (-f e3 + D + R^T Delta1) / m

All functions work on whole batches with no Python loop over states, so an unscented filter can
push every sigma point through in one call. Inputs (f, M, v_w, Delta1, Delta2) broadcast: pass
one value for all rows, or one per row.
"""

from __future__ import annotations

import math

import numpy as np

from companion.model.airframe import Airframe
from companion.model.integrators import rk4_step_scalar

STATE_DIM = 18
POS = slice(0, 3)
VEL = slice(3, 6)
ROT = slice(6, 15)
RATE = slice(15, 18)


def pack_state(pos_ned, vel_ned, rot_body_to_ned, rate_body) -> np.ndarray:
    """Stack state parts (each with an optional leading batch axis) into the (N, 18) layout."""
    pos = np.atleast_2d(pos_ned)
    n = pos.shape[0]
    out = np.empty((n, STATE_DIM))
    out[:, POS] = pos
    out[:, VEL] = np.atleast_2d(vel_ned)
    out[:, ROT] = np.reshape(rot_body_to_ned, (n, 9))
    out[:, RATE] = np.atleast_2d(rate_body)
    return out


def rotations(state: np.ndarray) -> np.ndarray:
    """View of the rotation block as (N, 3, 3) (no copy for a C-ordered state array)."""
    return state[:, ROT].reshape(-1, 3, 3)


class RigidBodyModel:
    """Paper eqs. 1-6 with constants taken once from an Airframe, so the hot path does no set-up."""

    def __init__(self, airframe: Airframe):
        self.airframe = airframe
        self.mass_kg = airframe.mass_kg
        self.inv_mass = 1.0 / airframe.mass_kg
        self.gravity_mps2 = airframe.gravity_mps2
        self.inertia = np.array(airframe.inertia_kgm2, dtype=float)
        self.inertia_inv = np.linalg.inv(self.inertia)
        self.half_rho_cd = 0.5 * airframe.air_density_kgm3 * np.asarray(airframe.drag_quadratic_m2)
        self.k_lin = np.asarray(airframe.drag_linear_kgps, dtype=float)
        self._neg_half_rho_cd = -self.half_rho_cd

    # -- drag and specific force ---------------------------------------------------------------
    def drag_body(self, v_rel_body: np.ndarray) -> np.ndarray:
        """Body drag force ``D = -1/2 rho C_d |v_r| v_r - k_lin v_r`` (paper eq. 6 + linear term).

        v_rel_body: air-relative velocity in body FRD, (..., 3), m/s. Returns N.
        """
        speed = np.sqrt(np.einsum("...i,...i->...", v_rel_body, v_rel_body))[..., None]
        return (self._neg_half_rho_cd * speed - self.k_lin) * v_rel_body

    def air_relative_velocity_body(self, state: np.ndarray, wind_ned) -> np.ndarray:
        """``v_r = R^T (v - v_w)`` (paper, below eq. 6), body FRD, (N, 3)."""
        v_rel_ned = state[:, VEL] - wind_ned
        return np.matmul(v_rel_ned[:, None, :], rotations(state))[:, 0, :]

    def specific_force_body(self, state, thrust_n, wind_ned, force_dist_ned=None) -> np.ndarray:
        """Accelerometer model ``a = (-f e3 + D + R^T Delta1) / m`` (paper-notes item 1), (N, 3).

        ``thrust_n`` is the thrust acting at the sample instant; at rest and level with f = m g
        this is [0, 0, -g].
        """
        R = rotations(state)
        a = self.drag_body(np.matmul((state[:, VEL] - wind_ned)[:, None, :], R)[:, 0, :])
        a[:, 2] -= thrust_n
        if force_dist_ned is not None:
            force = np.broadcast_to(force_dist_ned, a.shape)
            a += np.matmul(force[:, None, :], R)[:, 0, :]
        a *= self.inv_mass
        return a

    # -- the vector field ------------------------------------------------------------------------
    def derivative(self, state, thrust_n, moment_body_nm, wind_ned, force_dist_ned=0.0,
                   torque_dist_body=0.0) -> np.ndarray:
        """d(state)/dt by paper eqs. 1-5 for every row of ``state`` (N, 18) -> (N, 18).

        thrust_n: (N,) or scalar; moment_body_nm, wind_ned, force_dist_ned, torque_dist_body:
        (N, 3) or (3,).
        """
        n = state.shape[0]
        R = rotations(state)
        v = state[:, VEL]
        w = state[:, RATE]
        out = np.empty((n, STATE_DIM))
        out[:, POS] = v

        # v' = g e3 - (f/m) R e3 + (1/m) R D + Delta1/m
        v_rel_body = np.matmul((v - wind_ned)[:, None, :], R)[:, 0, :]
        drag = self.drag_body(v_rel_body)
        drag[:, 2] -= thrust_n  # thrust -f e3 joins the drag in the body frame before one rotation
        acc = np.matmul(R, drag[:, :, None])[:, :, 0]
        acc += force_dist_ned
        acc *= self.inv_mass
        acc[:, 2] += self.gravity_mps2
        out[:, VEL] = acc

        # R' = R hat(Omega): row i of R hat(w) is (r_i x w)^T.
        wx, wy, wz = w[:, 0:1], w[:, 1:2], w[:, 2:3]
        rdot = out[:, ROT].reshape(n, 3, 3)
        rdot[:, :, 0] = R[:, :, 1] * wz - R[:, :, 2] * wy
        rdot[:, :, 1] = R[:, :, 2] * wx - R[:, :, 0] * wz
        rdot[:, :, 2] = R[:, :, 0] * wy - R[:, :, 1] * wx

        # Omega' = J^-1 (-Omega x J Omega + M + Delta2); -w x Jw = Jw x w
        Jw = w @ self.inertia.T
        torque = np.empty((n, 3))
        torque[:, 0] = Jw[:, 1] * w[:, 2] - Jw[:, 2] * w[:, 1]
        torque[:, 1] = Jw[:, 2] * w[:, 0] - Jw[:, 0] * w[:, 2]
        torque[:, 2] = Jw[:, 0] * w[:, 1] - Jw[:, 1] * w[:, 0]
        torque += moment_body_nm
        torque += torque_dist_body
        out[:, RATE] = torque @ self.inertia_inv.T
        return out

    def derivative_single(self, state, thrust_n, moment_body_nm, wind_ned, force_dist_ned=0.0,
                          torque_dist_body=0.0) -> np.ndarray:
        """Same as derivative() for one state of shape (18,)."""
        return self.derivative(state[None, :], thrust_n, moment_body_nm, wind_ned, force_dist_ned,
                               torque_dist_body)[0]

    def scalar_specific_force(self):
        """specific_force_body() for one state as a list of 18 floats, in plain float arithmetic (the
        simulator's accelerometer): ``a = (-f e3 + D + R^T Delta1) / m`` (paper-notes item 1), with
        D the drag of paper eq. 6 and the linear term.

        Returns ``a(s, thrust, wind, Delta1) -> [ax, ay, az]`` with wind and Delta1 3-sequences.
        """
        inv_m = self.inv_mass
        kx, ky, kz = self.half_rho_cd.tolist()
        lx, ly, lz = np.broadcast_to(self.k_lin, 3).tolist()
        sqrt = math.sqrt

        def specific_force(s, f, w, d1):
            ax, ay, az = s[3] - w[0], s[4] - w[1], s[5] - w[2]
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = s[6:15]
            bx = r00 * ax + r10 * ay + r20 * az  # v_r = R^T (v - v_w)
            by = r01 * ax + r11 * ay + r21 * az
            bz = r02 * ax + r12 * ay + r22 * az
            sp = sqrt(bx * bx + by * by + bz * bz)
            return [(-(kx * sp + lx) * bx + r00 * d1[0] + r10 * d1[1] + r20 * d1[2]) * inv_m,
                    (-(ky * sp + ly) * by + r01 * d1[0] + r11 * d1[1] + r21 * d1[2]) * inv_m,
                    (-(kz * sp + lz) * bz - f + r02 * d1[0] + r12 * d1[1] + r22 * d1[2]) * inv_m]

        return specific_force

    @property
    def field_constants(self) -> tuple:
        """What rigid_body_field and rigid_body_step take of the airframe: (1/m, g, J by rows, J^-1 by rows,
        rho C_d / 2, k_lin), 26 floats."""
        return (self.inv_mass, self.gravity_mps2, *self.inertia.ravel().tolist(), *self.inertia_inv.ravel().tolist(),
                *self.half_rho_cd.tolist(), *np.broadcast_to(self.k_lin, 3).tolist())


def rigid_body_field(s, f, M, w, d1, d2, c) -> tuple:
    """The vector field of paper eqs. 1-5 (paper-notes "Model") for one state ``s`` (18 floats, the module's
    layout), in plain float arithmetic: a single vehicle (the simulator's plant) pays no array overhead.
    M, w (wind), d1, d2 (Delta1, Delta2): 3-sequences; c: the model's field_constants. D is the drag of
    paper eq. 6 with the linear term, v_r = R^T (v - v_w)."""
    inv_m, g = c[0], c[1]
    J00, J01, J02, J10, J11, J12, J20, J21, J22 = c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10]
    I00, I01, I02, I10, I11, I12, I20, I21, I22 = c[11], c[12], c[13], c[14], c[15], c[16], c[17], c[18], c[19]
    kx, ky, kz, lx, ly, lz = c[20], c[21], c[22], c[23], c[24], c[25]
    vx, vy, vz = s[3], s[4], s[5]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = s[6], s[7], s[8], s[9], s[10], s[11], s[12], s[13], s[14]
    p, q, r = s[15], s[16], s[17]
    ax, ay, az = vx - w[0], vy - w[1], vz - w[2]
    bx = r00 * ax + r10 * ay + r20 * az  # v_r = R^T (v - v_w)
    by = r01 * ax + r11 * ay + r21 * az
    bz = r02 * ax + r12 * ay + r22 * az
    sp = math.sqrt(bx * bx + by * by + bz * bz)
    Dx = -(kx * sp + lx) * bx
    Dy = -(ky * sp + ly) * by
    Dz = -(kz * sp + lz) * bz - f  # thrust -f e3 joins the body force
    acc_x = (r00 * Dx + r01 * Dy + r02 * Dz + d1[0]) * inv_m
    acc_y = (r10 * Dx + r11 * Dy + r12 * Dz + d1[1]) * inv_m
    acc_z = (r20 * Dx + r21 * Dy + r22 * Dz + d1[2]) * inv_m + g
    # R' = R hat(Omega): row i is r_i x Omega
    Jp = J00 * p + J01 * q + J02 * r
    Jq = J10 * p + J11 * q + J12 * r
    Jr = J20 * p + J21 * q + J22 * r
    tx = Jq * r - Jr * q + M[0] + d2[0]  # -Omega x J Omega + M + Delta2
    ty = Jr * p - Jp * r + M[1] + d2[1]
    tz = Jp * q - Jq * p + M[2] + d2[2]
    return (vx, vy, vz, acc_x, acc_y, acc_z,
            r01 * r - r02 * q, r02 * p - r00 * r, r00 * q - r01 * p,
            r11 * r - r12 * q, r12 * p - r10 * r, r10 * q - r11 * p,
            r21 * r - r22 * q, r22 * p - r20 * r, r20 * q - r21 * p,
            I00 * tx + I01 * ty + I02 * tz, I10 * tx + I11 * ty + I12 * tz, I20 * tx + I21 * ty + I22 * tz)


def rigid_body_step(s, dt: float, f, M, w, d1, d2, c) -> list:
    """The simulator's plant over one step: RK4 (paper Section II-C, integrators.rk4_step_scalar) of rigid_body_field
    with (f, M, wind, Delta1, Delta2) held, then one Newton step of the polar decomposition,
    ``R <- R (3 I - R^T R) / 2``, which keeps R on SO(3) (paper-notes item 5). 18 floats in, a list of 18 out.
    The projection in floats: with numpy's 3x3 products it alone cost half the step's 24 us."""
    x = rk4_step_scalar(rigid_body_field, s, dt, f, M, w, d1, d2, c)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = x[6], x[7], x[8], x[9], x[10], x[11], x[12], x[13], x[14]
    # G = R^T R (symmetric); R (3 I - G) / 2 = 1.5 R - 0.5 R G
    g00 = r00 * r00 + r10 * r10 + r20 * r20
    g11 = r01 * r01 + r11 * r11 + r21 * r21
    g22 = r02 * r02 + r12 * r12 + r22 * r22
    g01 = r00 * r01 + r10 * r11 + r20 * r21
    g02 = r00 * r02 + r10 * r12 + r20 * r22
    g12 = r01 * r02 + r11 * r12 + r21 * r22
    x[6] = 1.5 * r00 - 0.5 * (r00 * g00 + r01 * g01 + r02 * g02)
    x[7] = 1.5 * r01 - 0.5 * (r00 * g01 + r01 * g11 + r02 * g12)
    x[8] = 1.5 * r02 - 0.5 * (r00 * g02 + r01 * g12 + r02 * g22)
    x[9] = 1.5 * r10 - 0.5 * (r10 * g00 + r11 * g01 + r12 * g02)
    x[10] = 1.5 * r11 - 0.5 * (r10 * g01 + r11 * g11 + r12 * g12)
    x[11] = 1.5 * r12 - 0.5 * (r10 * g02 + r11 * g12 + r12 * g22)
    x[12] = 1.5 * r20 - 0.5 * (r20 * g00 + r21 * g01 + r22 * g02)
    x[13] = 1.5 * r21 - 0.5 * (r20 * g01 + r21 * g11 + r22 * g12)
    x[14] = 1.5 * r22 - 0.5 * (r20 * g02 + r21 * g12 + r22 * g22)
    return x
