"""``paper-ukf``: the paper's non-augmented UKF on X = [x, v, Omega, R, v_w] in R^21 (Section II-C).

As the paper describes it, with the corrections of paper-notes items 1, 3, 4 and 5:

- alpha = 1, beta = 2, kappa = 0, standard weights (item 3); 43 sigma points pushed through RK4 of
  paper eqs. 1-5 as one batch;
- the 9 entries of R are state entries. After the prediction and after the update the mean's R is
  re-orthonormalised by polar decomposition (item 5). The covariance over the 9 entries is singular
  in theory: the process noise gives the R block a small floor (``q_rot``), and the sigma-point
  factorisation falls back to an eigenvalue-clipped factor if Cholesky still fails
  (unscented.robust_cholesky);
- measurement Y = [x_gps, Omega_imu], additive noise, update ``P+ = P- - K Pyy K^T`` (item 4);
  the two parts are fused as they arrive, one after the other, which for these linear measurements
  is the same as the paper's joint update;
- wind prior from the accelerometer by inverting the drag law (Section II-B: "a_imu is directly
  used in updating the wind velocity"). After each prediction the wind entries of the mean are set
  to ``v - R v_r(a_imu)`` (drag_inversion.wind_from_accelerometer). The covariance is kept, and
  with it the wind's correlation with the rest of the state;
- the update's sigma points are drawn afresh from the predicted mean and covariance, so that Q
  takes part in Pyy and Pxy (the paper reuses the propagated points; see unscented.VectorUKF).

Stage 1 (``identify_disturbances=True``): in the windless identification flights the wind entries
are replaced by Delta1 and Delta2 (X in R^24, 49 sigma points), constant with a small random walk,
and the accelerometer is not used (the paper uses it only for the wind).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.estimation.drag_inversion import wind_from_accelerometer
from companion.estimation.interface import Estimate, WindEstimator
from companion.estimation.unscented import UnscentedWeights, VectorUKF
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel
from companion.model.integrators import rk4_step
from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState

# paper state order [x, v, Omega, R, v_w]
P_POS, P_VEL, P_RATE, P_ROT, P_WIND = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 18), slice(18, 21)
P_D1, P_D2 = slice(18, 21), slice(21, 24)  # identification layout: Delta1, Delta2 replace the wind


@dataclass(frozen=True)
class PaperUkfTuning:
    """Noise densities (paper-notes item 9: the paper gives none). Per-step variances are these
    squared times dt (random walks), except the measurement noises, which are per sample."""

    q_pos: float = 1e-3  # m / sqrt(s)
    q_vel: float = 0.05  # m/s / sqrt(s)
    q_rate: float = 0.05  # rad/s / sqrt(s)
    q_rot: float = 1e-3  # 1 / sqrt(s), on each entry of R
    q_wind: float = 1.0  # m/s / sqrt(s)
    q_force: float = 0.01  # N / sqrt(s), identification only
    q_torque: float = 0.001  # N m / sqrt(s), identification only
    gps_pos_std_m: float = 0.1
    gyro_std_rps: float = 0.009
    init_pos_std_m: float = 0.1
    init_vel_std_mps: float = 0.1
    init_rate_std_rps: float = 0.01
    init_rot_std: float = 0.01
    init_wind_std_mps: float = 3.0
    init_force_std_n: float = 1.0
    init_torque_std_nm: float = 1.0


class PaperUKF(WindEstimator):
    name = "paper-ukf"

    def __init__(self, airframe: Airframe, initial: RigidBodyState, *,
                 force_dist_ned_n=None, torque_dist_body_nm=None, identify_disturbances: bool = False,
                 tuning: PaperUkfTuning | None = None):
        self.model = RigidBodyModel(airframe)
        self.tuning = t = tuning or PaperUkfTuning()
        self.identify = identify_disturbances
        self.delta1 = np.zeros(3) if force_dist_ned_n is None else np.asarray(force_dist_ned_n, float)
        self.delta2 = np.zeros(3) if torque_dist_body_nm is None else np.asarray(torque_dist_body_nm, float)
        n = 24 if identify_disturbances else 21
        mean = np.zeros(n)
        mean[P_POS], mean[P_VEL] = initial.pos_ned, initial.vel_ned
        mean[P_RATE], mean[P_ROT] = initial.rate_body, initial.rot_body_to_ned.reshape(9)
        sd = np.concatenate([np.full(3, t.init_pos_std_m), np.full(3, t.init_vel_std_mps),
                             np.full(3, t.init_rate_std_rps), np.full(9, t.init_rot_std)])
        if identify_disturbances:
            mean[P_D1], mean[P_D2] = self.delta1, self.delta2
            sd = np.concatenate([sd, np.full(3, t.init_force_std_n), np.full(3, t.init_torque_std_nm)])
            q = np.concatenate([np.full(3, t.q_pos), np.full(3, t.q_vel), np.full(3, t.q_rate),
                                np.full(9, t.q_rot), np.full(3, t.q_force), np.full(3, t.q_torque)])
        else:
            sd = np.concatenate([sd, np.full(3, t.init_wind_std_mps)])
            q = np.concatenate([np.full(3, t.q_pos), np.full(3, t.q_vel), np.full(3, t.q_rate),
                                np.full(9, t.q_rot), np.full(3, t.q_wind)])
        self.q_density = q**2
        self.ukf = VectorUKF(mean, np.diag(sd**2), UnscentedWeights.scaled(n, 1.0, 2.0, 0.0))
        self.R_gps = np.eye(3) * t.gps_pos_std_m**2
        self.R_gyro = np.eye(3) * t.gyro_std_rps**2
        self._thrust_n = airframe.mass_kg * airframe.gravity_mps2  # until the first predict
        self.last_nis: dict[str, float] = {}

    # -- models --------------------------------------------------------------------------------
    def _process(self, X: np.ndarray, thrust_n: float, moment: np.ndarray, dt: float) -> np.ndarray:
        """RK4 of paper eqs. 1-5 for every sigma point; wind and disturbances constant."""
        body = np.empty((X.shape[0], 18))
        body[:, 0:6] = X[:, 0:6]
        body[:, 6:15] = X[:, P_ROT]
        body[:, 15:18] = X[:, P_RATE]
        if self.identify:
            wind, d1, d2 = 0.0, X[:, P_D1], X[:, P_D2]
        else:
            wind, d1, d2 = X[:, P_WIND], self.delta1, self.delta2
        out = rk4_step(self.model.derivative, body, dt, thrust_n, moment, wind, d1, d2)
        Xn = X.copy()
        Xn[:, 0:6] = out[:, 0:6]
        Xn[:, P_ROT] = out[:, 6:15]
        Xn[:, P_RATE] = out[:, 15:18]
        return Xn

    @staticmethod
    def _project(mean: np.ndarray) -> np.ndarray:
        mean = mean.copy()
        mean[P_ROT] = so3.orthonormalize(mean[P_ROT].reshape(3, 3)).reshape(9)
        return mean

    # -- WindEstimator --------------------------------------------------------------------------
    def set_inputs(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float, thrust_age_s: float = 0.0) -> None:
        """The paper's filter takes (f, M) as exact (the report's age is not in its model): it predicts."""
        self.predict(thrust_n, moment_body_nm, dt_s)

    def predict(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float) -> None:
        """The prediction over dt_s under (f, M) (the paper's process model, eqs. 1-6)."""
        self._thrust_n = float(thrust_n)
        self.ukf.predict(self._process, np.diag(self.q_density * dt_s), float(thrust_n),
                         np.asarray(moment_body_nm, float), dt_s, project=self._project)

    def update(self, measurement: ImuMeasurement | GpsMeasurement) -> None:
        if isinstance(measurement, ImuMeasurement):
            if not self.identify:
                self._wind_prior(measurement.accel_body_mps2)
            self.last_nis["gyro"] = self.ukf.update(lambda X: X[:, P_RATE], measurement.gyro_body_rps,
                                                    self.R_gyro, project=self._project)
        else:
            self.last_nis["gps"] = self.ukf.update(lambda X: X[:, P_POS], measurement.pos_ned_m,
                                                   self.R_gps, project=self._project)

    def _wind_prior(self, accel_body: np.ndarray) -> None:
        m = self.ukf.mean
        prior = wind_from_accelerometer(self.model, accel_body, self._thrust_n,
                                        m[P_ROT].reshape(3, 3), m[P_VEL], self.delta1)
        self.ukf.mean = m.copy()
        self.ukf.mean[P_WIND] = prior

    def estimate(self) -> Estimate:
        m, P = self.ukf.mean, self.ukf.cov
        state = RigidBodyState(m[P_POS].copy(), m[P_VEL].copy(), m[P_ROT].reshape(3, 3).copy(),
                               m[P_RATE].copy())
        if self.identify:
            return Estimate(state, np.zeros(3), np.zeros((3, 3)), m[P_D1].copy(), m[P_D2].copy())
        return Estimate(state, m[P_WIND].copy(), P[P_WIND, P_WIND].copy(), self.delta1, self.delta2)
