"""``oracle``: a truth-aided wind filter, a reference for how close a real filter comes to the limit.

It is handed the true velocity, attitude, thrust and fixed disturbances, and estimates only the
wind, from the accelerometer. Its state is v_w, with a random walk ``v_w+ = v_w + w``,
``w ~ N(0, q^2 dt I)``. Its measurement is the accelerometer model of paper-notes item 1:

    a_imu = (-f e3 + D(R^T (v - v_w)) + R^T Delta1) / m + n,   n ~ N(0, sigma_a^2 I)

This is a 3-state UKF (7 sigma points; the drag is far from linear near zero airspeed). Given
the same wind process model and noise tuning as a real filter, no filter on this sensor can do
better. It is never a product: no vehicle knows its true velocity and attitude.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.estimation.interface import Estimate
from companion.estimation.unscented import UnscentedWeights, VectorUKF
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel
from companion.model.state import RigidBodyState

_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class OracleTuning:
    q_wind: float = 1.5  # m/s / sqrt(s), random walk density of the wind
    accel_std_mps2: float = 0.097
    init_wind_std_mps: float = 3.0


class OracleWind:
    name = "oracle"

    def __init__(self, airframe: Airframe, force_dist_ned_n, tuning: OracleTuning | None = None):
        self.model = RigidBodyModel(airframe)
        self.tuning = t = tuning or OracleTuning()
        self.delta1 = np.asarray(force_dist_ned_n, float)
        self.ukf = VectorUKF(np.zeros(3), np.eye(3) * t.init_wind_std_mps**2, UnscentedWeights.scaled(3))
        self.R_acc = np.eye(3) * t.accel_std_mps2**2
        self._truth: RigidBodyState | None = None

    def predict(self, dt_s: float) -> None:
        self.ukf.predict(lambda X: X, np.eye(3) * self.tuning.q_wind**2 * dt_s)

    def update(self, accel_body_mps2: np.ndarray, thrust_n: float, truth: RigidBodyState) -> float:
        """Fuse one accelerometer sample, given the true state and the thrust over the step."""
        self._truth = truth
        R, v = truth.rot_body_to_ned, truth.vel_ned
        m = self.model
        bias = (R.T @ self.delta1 - thrust_n * _E3) * m.inv_mass

        def measure(W: np.ndarray) -> np.ndarray:
            v_r = (v - W) @ R  # rows: R^T (v - w_i)
            return m.drag_body(v_r) * m.inv_mass + bias

        return self.ukf.update(measure, np.asarray(accel_body_mps2, float), self.R_acc)

    def estimate(self) -> Estimate:
        state = self._truth or RigidBodyState.at_rest()
        return Estimate(state, self.ukf.mean.copy(), self.ukf.cov.copy())
