"""``paper-ekf``: the paper's 15-state error-state EKF (Section II-C), with paper-notes item 2.

Error state ``dX = [dx, dv, eta, dOmega, dv_w]`` (this order, item 2), attitude error on the right,
``R_true = R exp(hat(eta))``. Continuous Jacobians exactly as printed:

    F_t = [[0, I, 0, 0, 0], [0, F1, F2, 0, 0], [0, 0, F3, I, 0], [0, 0, 0, F4, 0], [0, 0, 0, 0, 0]]
    F1 = -(1/2m) rho C_d (|v| I + v v^T / |v|)      (about zero wind; drops R and v_w)
    F2 = (f/m) R hat(e3),   F3 = -hat(Omega),   F4 = J^-1 (hat(J Omega) - hat(Omega) J)
    G_t = [[0, 0], [I/m, 0], [0, 0], [0, J^-1], [0, 0]]

discretised as ``F = I + dt F_t Psi``, ``G = dt Psi G_t``, ``Psi = I + dt/2 F_t`` (eq. FGc1);
``P- = F P F^T + G Q G^T``; the mean by RK4 of paper eqs. 1-5; measurement [x_gps, Omega_imu] with
``H = [[I, 0, 0, 0, 0], [0, 0, 0, I, 0]]`` and the Joseph-form update (eq. P+kj). The wind comes
from the accelerometer by inverting the drag law, as for paper-ukf: the printed F has no path from
the wind to anything measured, so the EKF's wind is that prior.

Stage 1 (``identify_disturbances=True``): the wind block is replaced by dDelta1, dDelta2
(18 states), with ``dv' += dDelta1 / m`` and ``dOmega' += J^-1 dDelta2`` added to F_t (not
printed in the paper; the natural augmentation), and a small random walk on both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.estimation.drag_inversion import wind_from_accelerometer
from companion.estimation.interface import Estimate, WindEstimator
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel
from companion.model.integrators import rk4_step
from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState

E_POS, E_VEL, E_ATT, E_RATE, E_WIND = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
E_D1, E_D2 = slice(12, 15), slice(15, 18)
_E3 = np.array([0.0, 0.0, 1.0])
_I3 = np.eye(3)


@dataclass(frozen=True)
class PaperEkfTuning:
    """Q is over the 6 force/torque noise inputs of G_t (paper: Q_EKF in R^6x6) plus, for stage 1,
    random walks on the disturbances. Densities, as for PaperUkfTuning."""

    q_force_n: float = 0.1  # N / sqrt(s) on the translational input
    q_torque_nm: float = 0.002  # N m / sqrt(s) on the rotational input
    q_dist_force: float = 0.01
    q_dist_torque: float = 0.001
    gps_pos_std_m: float = 0.1
    gyro_std_rps: float = 0.009
    init_pos_std_m: float = 0.1
    init_vel_std_mps: float = 0.1
    init_att_std_rad: float = 0.01
    init_rate_std_rps: float = 0.01
    init_wind_std_mps: float = 3.0
    init_force_std_n: float = 1.0
    init_torque_std_nm: float = 1.0


def paper_jacobians(model: RigidBodyModel, R: np.ndarray, v: np.ndarray, omega: np.ndarray,
                    thrust_n: float, extra_blocks: bool = False):
    """(F_t, G_t) of the paper as printed (module docstring); with ``extra_blocks`` the stage-1
    disturbance columns are added (18 states)."""
    m = model.mass_kg
    J, J_inv = model.inertia, model.inertia_inv
    n = 18 if extra_blocks else 15
    F = np.zeros((n, n))
    speed = float(np.linalg.norm(v))
    F1 = -(1.0 / m) * np.diag(model.half_rho_cd) @ (
        speed * _I3 + (np.outer(v, v) / speed if speed > 1e-9 else 0.0))
    F[E_POS, E_VEL] = _I3
    F[E_VEL, E_VEL] = F1
    F[E_VEL, E_ATT] = (thrust_n / m) * R @ so3.hat(_E3)
    F[E_ATT, E_ATT] = -so3.hat(omega)
    F[E_ATT, E_RATE] = _I3
    F[E_RATE, E_RATE] = J_inv @ (so3.hat(J @ omega) - so3.hat(omega) @ J)
    if extra_blocks:
        F[E_VEL, E_D1] = _I3 / m
        F[E_RATE, E_D2] = J_inv
    G = np.zeros((n, 6))
    G[E_VEL, 0:3] = _I3 / m
    G[E_RATE, 3:6] = J_inv
    return F, G


class PaperEKF(WindEstimator):
    name = "paper-ekf"

    def __init__(self, airframe: Airframe, initial: RigidBodyState, *,
                 force_dist_ned_n=None, torque_dist_body_nm=None, identify_disturbances: bool = False,
                 tuning: PaperEkfTuning | None = None):
        self.model = RigidBodyModel(airframe)
        self.tuning = t = tuning or PaperEkfTuning()
        self.identify = identify_disturbances
        self.x = initial.to_array()  # dynamics layout (18,)
        self.wind = np.zeros(3)
        self.delta1 = np.zeros(3) if force_dist_ned_n is None else np.asarray(force_dist_ned_n, float)
        self.delta2 = np.zeros(3) if torque_dist_body_nm is None else np.asarray(torque_dist_body_nm, float)
        sd = [np.full(3, t.init_pos_std_m), np.full(3, t.init_vel_std_mps), np.full(3, t.init_att_std_rad),
              np.full(3, t.init_rate_std_rps)]
        if identify_disturbances:
            sd += [np.full(3, t.init_force_std_n), np.full(3, t.init_torque_std_nm)]
        else:
            sd += [np.full(3, t.init_wind_std_mps)]
        sd = np.concatenate(sd)
        self.n = sd.size
        self.P = np.diag(sd**2)
        self.Q_input = np.diag(np.r_[np.full(3, t.q_force_n**2), np.full(3, t.q_torque_nm**2)])
        self.R_gps = _I3 * t.gps_pos_std_m**2
        self.R_gyro = _I3 * t.gyro_std_rps**2
        self._thrust_n = airframe.mass_kg * airframe.gravity_mps2
        self.last_nis: dict[str, float] = {}

    def set_inputs(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float, thrust_age_s: float = 0.0) -> None:
        """The paper's filter takes (f, M) as exact (the report's age is not in its model): it predicts."""
        self.predict(thrust_n, moment_body_nm, dt_s)

    def predict(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float) -> None:
        """The prediction over dt_s under (f, M) (the paper's process model, eqs. 1-6)."""
        self._thrust_n = float(thrust_n)
        x = self.x
        R = x[6:15].reshape(3, 3)
        Ft, Gt = paper_jacobians(self.model, R, x[3:6], x[15:18], self._thrust_n, self.identify)
        Psi = np.eye(self.n) + 0.5 * dt_s * Ft
        F = np.eye(self.n) + dt_s * Ft @ Psi
        G = dt_s * Psi @ Gt
        # Q_k is the covariance of the discrete input noise over the step: density / dt
        P = F @ self.P @ F.T + G @ (self.Q_input / dt_s) @ G.T
        if self.identify:
            t = self.tuning
            P[E_D1, E_D1] += _I3 * t.q_dist_force**2 * dt_s
            P[E_D2, E_D2] += _I3 * t.q_dist_torque**2 * dt_s
        self.P = 0.5 * (P + P.T)
        wind = 0.0 if self.identify else self.wind
        new = rk4_step(self.model.derivative, x[None, :], dt_s, self._thrust_n,
                       np.asarray(moment_body_nm, float), wind, self.delta1, self.delta2)[0]
        new[6:15] = so3.orthonormalize(new[6:15].reshape(3, 3)).reshape(9)
        self.x = new

    def update(self, measurement: ImuMeasurement | GpsMeasurement) -> None:
        if isinstance(measurement, ImuMeasurement):
            if not self.identify:
                R = self.x[6:15].reshape(3, 3)
                self.wind = wind_from_accelerometer(self.model, measurement.accel_body_mps2,
                                                    self._thrust_n, R, self.x[3:6], self.delta1)
            H = np.zeros((3, self.n))
            H[:, E_RATE] = _I3
            self.last_nis["gyro"] = self._joseph(H, measurement.gyro_body_rps - self.x[15:18], self.R_gyro)
        else:
            H = np.zeros((3, self.n))
            H[:, E_POS] = _I3
            self.last_nis["gps"] = self._joseph(H, measurement.pos_ned_m - self.x[0:3], self.R_gps)

    def _joseph(self, H: np.ndarray, innovation: np.ndarray, Rm: np.ndarray) -> float:
        """Kalman update in Joseph form, then inject the error state into the mean."""
        S = H @ self.P @ H.T + Rm
        K = np.linalg.solve(S, H @ self.P).T
        dx = K @ innovation
        IKH = np.eye(self.n) - K @ H
        P = IKH @ self.P @ IKH.T + K @ Rm @ K.T
        self.P = 0.5 * (P + P.T)
        x = self.x
        x[0:3] += dx[E_POS]
        x[3:6] += dx[E_VEL]
        x[6:15] = so3.plus(x[6:15].reshape(3, 3), dx[E_ATT]).reshape(9)
        x[15:18] += dx[E_RATE]
        if self.identify:
            self.delta1 = self.delta1 + dx[E_D1]
            self.delta2 = self.delta2 + dx[E_D2]
        else:
            self.wind = self.wind + dx[E_WIND]
        return float(innovation @ np.linalg.solve(S, innovation))

    def estimate(self) -> Estimate:
        state = RigidBodyState.from_array(self.x)
        if self.identify:
            return Estimate(state, np.zeros(3), np.zeros((3, 3)), self.delta1.copy(), self.delta2.copy())
        return Estimate(state, self.wind.copy(), self.P[E_WIND, E_WIND].copy(), self.delta1, self.delta2)

