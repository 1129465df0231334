"""``oracle``: a truth-aided wind filter, a reference for how close a real filter comes to the limit.

It is handed the true velocity, attitude, thrust and fixed disturbances, and estimates only the
wind, from the accelerometer. Its state is the wind block of a WindProcess: v_w alone (random walk)
or v_w with its rate. Its measurement is the accelerometer model of paper-notes item 1:

    a_imu = (-f e3 + D(R^T (v - v_w)) + R^T Delta1) / m + n,   n ~ N(0, sigma_a^2 I)

This is a UKF on that block (the drag is far from linear near zero airspeed). Given
the same wind process model and noise tuning as a real filter, no filter on this sensor can do
better. It is never a product: no vehicle knows its true velocity and attitude.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.estimation.interface import Estimate
from companion.estimation.unscented import UnscentedWeights, VectorUKF
from companion.estimation.wind_process import WindProcess
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel
from companion.model.state import RigidBodyState

_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class OracleTuning:
    wind: WindProcess = field(default_factory=lambda: WindProcess("random_walk", q_wind=1.5))
    accel_std_mps2: float = 0.097
    init_wind_std_mps: float = 3.0
    init_rate_std_mps2: float = 1.0


class OracleWind:
    name = "oracle"

    def __init__(self, airframe: Airframe, force_dist_ned_n, tuning: OracleTuning | None = None):
        self.model = RigidBodyModel(airframe)
        self.tuning = t = tuning or OracleTuning()
        self.delta1 = np.asarray(force_dist_ned_n, float)
        k = t.wind.dim
        sd = np.r_[np.full(3, t.init_wind_std_mps), np.full(k - 3, t.init_rate_std_mps2)]
        self.ukf = VectorUKF(np.zeros(k), np.diag(sd**2), UnscentedWeights.scaled(k))
        self.R_acc = np.eye(3) * t.accel_std_mps2**2
        self._truth: RigidBodyState | None = None
        self._dt: float | None = None

    def predict(self, dt_s: float) -> None:
        if dt_s != self._dt:
            self._F, self._Q = self.tuning.wind.transition(dt_s)
            self._dt = dt_s
        F = self._F
        self.ukf.predict(lambda X: X @ F.T, self._Q)

    def update(self, accel_body_mps2: np.ndarray, thrust_n: float, truth: RigidBodyState) -> float:
        """Fuse one accelerometer sample, given the true state and the thrust over the step."""
        self._truth = truth
        R, v = truth.rot_body_to_ned, truth.vel_ned
        m = self.model
        bias = (R.T @ self.delta1 - thrust_n * _E3) * m.inv_mass

        def measure(X: np.ndarray) -> np.ndarray:
            v_r = (v - X[:, 0:3]) @ R  # rows: R^T (v - w_i)
            return m.drag_body(v_r) * m.inv_mass + bias

        return self.ukf.update(measure, np.asarray(accel_body_mps2, float), self.R_acc)

    def estimate(self) -> Estimate:
        state = self._truth or RigidBodyState.at_rest()
        return Estimate(state, self.ukf.mean[0:3].copy(), self.ukf.cov[0:3, 0:3].copy())
