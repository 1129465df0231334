"""Process and measurement models of the production wind filter, over whole sigma-point batches.

Process over one IMU interval dt, with the gyro and the motor thrust as inputs (no body-rate state,
so no torque model and no Delta2 are needed):

    E      = exp(hat(omega dt)),  omega the mean of the two gyro samples bounding the interval
    R+     = R E                                                  (paper eq. 3, integrated)
    a      = g e3 + (1/m) (-f R_mid e3 + R D(R^T (v - v_w)) + Delta1)   (paper eq. 5)
             R_mid = R exp(hat(omega dt / 2)): thrust direction at mid-interval
    v+     = v + a dt,   x+ = x + v dt + a dt^2 / 2               (paper eqs. 1, 5)
    [v_w, w_dot]+ = F_w [v_w, w_dot]                              (wind_process.WindProcess)
    Delta1+ = Delta1

The attitude deviation of a propagated point from the propagated mean is exactly ``E^T dtheta``:
every point shares the gyro input, ``(R E)^T R exp(dtheta) E = exp(E^T dtheta)``.

Accelerometer (paper-notes item 1; fused as a measurement of the drag, paper-notes item 6):

    a_imu = (-f e3 + D(R^T (v - v_w)) + R^T Delta1) / m + n_a,   D as in companion.model.dynamics

GPS position: ``x_gps = x + n_p`` (linear; fused by the exact Kalman update).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.estimation.nav_state import NavBatch, NavLayout
from companion.estimation.wind_process import WindProcess
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel


@dataclass(frozen=True)
class NavNoise:
    """Process noise densities and measurement noise (paper-notes item 9: chosen, documented in
    docs/estimator.md). Densities are per sqrt(s); measurement sigmas per sample."""

    q_pos: float = 0.001  # m / sqrt(s)
    q_vel: float = 0.05  # m/s / sqrt(s): unmodelled specific force
    q_att: float = 0.0005  # rad / sqrt(s): gyro bias instability, beyond white gyro noise
    gyro_noise_rps: float = 0.009  # per sample (paper Table I)
    q_force_dist: float = 0.002  # N / sqrt(s), when Delta1 is estimated online
    accel_noise_mps2: float = 0.097  # per sample (paper Table I)
    gps_pos_noise_m: float = 0.1
    gps_alt_noise_m: float = 0.1


class NavProcessModel:
    def __init__(self, airframe: Airframe, layout: NavLayout, wind: WindProcess, noise: NavNoise):
        self.body = RigidBodyModel(airframe)
        self.layout = layout
        self.wind = wind
        self.noise = noise
        self.inv_mass = 1.0 / airframe.mass_kg
        self.g = airframe.gravity_mps2
        if layout.wind_rate != (wind.kind == "constant_rate"):
            raise ValueError("the layout's wind-rate block must match the wind process model")
        self._cache_dt: float | None = None

    def _transition(self, dt: float):
        if dt != self._cache_dt:
            self._Fw, Qw = self.wind.transition(dt)
            L, nz = self.layout, self.noise
            Q = np.zeros((L.dof, L.dof))
            Q[0:3, 0:3] = np.eye(3) * nz.q_pos**2 * dt
            Q[3:6, 3:6] = np.eye(3) * nz.q_vel**2 * dt
            # mid-point of two white gyro samples, plus bias instability
            Q[6:9, 6:9] = np.eye(3) * (0.5 * (nz.gyro_noise_rps * dt) ** 2 + nz.q_att**2 * dt)
            k = 6 if L.wind_rate else 3
            Q[9 : 9 + k, 9 : 9 + k] = Qw
            if L.force_disturbance:
                Q[L.dist_slice, L.dist_slice] = np.eye(3) * nz.q_force_dist**2 * dt
            self._Q = Q
            self._cache_dt = dt
        return self._Fw, self._Q

    def noise_covariance(self, dt: float) -> np.ndarray:
        return self._transition(dt)[1]

    def propagate(self, b: NavBatch, thrust_n: float, gyro_rps: np.ndarray, dt: float):
        """Propagate every state of ``b`` over dt; returns (batch, E) with E = exp(hat(omega dt))."""
        Fw, _ = self._transition(dt)
        E = so3.exp(gyro_rps * dt)
        E_half = so3.exp(0.5 * gyro_rps * dt)
        R = b.rot
        v_rel_body = np.matmul((b.vel - b.wind)[:, None, :], R)[:, 0, :]
        drag = self.body.drag_body(v_rel_body)
        # thrust at mid-interval attitude: -f R E_half e3 = -f R (E_half[:, 2])
        force = np.matmul(R, (drag[:, :, None]))[:, :, 0] - thrust_n * (R @ E_half[:, 2])
        acc = (force + b.force_dist) * self.inv_mass
        acc[:, 2] += self.g
        vel = b.vel + acc * dt
        pos = b.pos + (b.vel + 0.5 * dt * acc) * dt
        if self.layout.wind_rate:
            wind = b.wind + Fw[0, 3] * b.wind_rate
            rate = Fw[3, 3] * b.wind_rate
        else:
            wind, rate = b.wind, b.wind_rate
        return NavBatch(pos, vel, R @ E, wind, rate, b.force_dist), E


class AccelerometerModel:
    """``a_imu = (-f e3 + D(R^T (v - v_w)) + R^T Delta1) / m`` for every state of a batch."""

    def __init__(self, airframe: Airframe, noise: NavNoise):
        self.body = RigidBodyModel(airframe)
        self.inv_mass = 1.0 / airframe.mass_kg
        self.R = np.eye(3) * noise.accel_noise_mps2**2

    def predict(self, b: NavBatch, thrust_n: float) -> np.ndarray:
        stacked = np.stack([b.vel - b.wind, b.force_dist], axis=1)  # (N, 2, 3)
        body = np.matmul(stacked, b.rot)  # rows: R^T (v - w), R^T Delta1
        a = self.body.drag_body(body[:, 0, :]) + body[:, 1, :]
        a[:, 2] -= thrust_n
        a *= self.inv_mass
        return a
