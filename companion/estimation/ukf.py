"""``ukf``: the production wind filter, an unscented Kalman filter with the attitude on SO(3).

Design (docs/estimator.md has the reasons and the figures):

- state and retraction: nav_state (15 dof by default: x, v, R, v_w, v_w'); models: nav_models;
- sigma points from ``P + Q`` (process noise applied at the start of the interval, so one set of
  points serves both the prediction and the accelerometer update); scaled weights alpha = 1,
  beta = 2, kappa = 0 (paper-notes item 3) and ``P+ = P- - K Pyy K^T`` (item 4);
- all 2n + 1 sigma points go through the process and measurement models as one batch;
- the accelerometer is fused as a measurement of the drag at every IMU sample, so all three wind
  components are estimated, vertical included (paper-notes item 6);
- GPS position is fused with the exact linear update. A fix is fused at its own timestamp: the
  filter runs ``fusion_horizon_s`` behind the newest IMU sample (as PX4 EKF2 does), and fixes
  stamped before the filter's time are rejected as stale. ``wind_at(t)`` extrapolates the wind by
  its rate to the present;
- health: chi-square innovation gates per sensor with counted rejections, a divergence check
  (consecutive GPS rejections, or a non-finite or non-positive covariance) with a clean reset,
  covariance symmetrised at every update, and a wind-valid flag.

Fixed disturbances: Delta1 comes from a calibration (``force_dist_ned_n``). With
``estimate_force_disturbance`` it is also estimated online, starting from the calibration.
Delta2 does not enter: the gyro is an input, so no torque model is needed.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from companion.estimation.interface import Estimate, GpsMeasurement, ImuMeasurement, WindEstimator
from companion.estimation.nav_models import AccelerometerModel, NavNoise, NavProcessModel
from companion.estimation.nav_state import ATT, POS, NavLayout, NavState, vector_index
from companion.estimation.unscented import UnscentedWeights, robust_cholesky
from companion.estimation.wind_process import WindProcess
from companion.model.airframe import Airframe
from companion.model.state import RigidBodyState


@dataclass(frozen=True)
class UkfConfig:
    wind: WindProcess = field(default_factory=lambda: WindProcess("constant_rate", q_wind=0.1, q_rate=1.5))
    noise: NavNoise = field(default_factory=NavNoise)
    estimate_force_disturbance: bool = False
    kinematic: bool = False  # accelerometer as input, no drag model (identification only)
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    gate_accel_probability: float = 0.99999
    gate_gps_probability: float = 0.9999
    fusion_horizon_s: float = 0.0
    divergence_gps_rejections: int = 10
    init_pos_std_m: float = 0.5
    init_vel_std_mps: float = 0.5
    init_att_std_rad: float = 0.02
    init_wind_std_mps: float = 3.0
    init_wind_rate_std_mps2: float = 1.0
    init_force_dist_std_n: float = 0.2
    wind_valid_max_std_mps: float = 1.5
    settle_time_s: float = 2.0
    gps_timeout_s: float = 2.0


@dataclass
class _Event:
    t_s: float
    accel: np.ndarray
    gyro: np.ndarray
    thrust_n: float


@dataclass
class StepRecord:
    """What the smoother needs from one interval k -> k+1."""

    t_s: float  # time of x_k|k
    mean: NavState
    cov: np.ndarray
    mean_pred: NavState
    cov_pred: np.ndarray
    gain: np.ndarray  # G_k = Cov(x_k, x_k+1) P_k+1|k^-1


class WindUKF(WindEstimator):
    name = "ukf"

    def __init__(self, airframe: Airframe, initial: RigidBodyState, config: UkfConfig | None = None, *,
                 force_dist_ned_n=None, t0_s: float = 0.0, record_history: bool = False):
        self.config = c = config or UkfConfig()
        self.layout = NavLayout(wind_rate=c.wind.kind == "constant_rate",
                                force_disturbance=c.estimate_force_disturbance)
        self.airframe = airframe
        self.process = NavProcessModel(airframe, self.layout, c.wind, c.noise, kinematic=c.kinematic)
        self.accel_model = AccelerometerModel(airframe, self.layout, c.noise)
        self.R_gps = np.diag([c.noise.gps_pos_noise_m**2] * 2 + [c.noise.gps_alt_noise_m**2])
        self.weights = UnscentedWeights.scaled(self.layout.dof, c.alpha, c.beta, c.kappa)
        self.gate_accel = float(chi2.ppf(c.gate_accel_probability, 3))
        self.gate_gps = float(chi2.ppf(c.gate_gps_probability, 3))
        self.calibrated_force_dist = np.zeros(3) if force_dist_ned_n is None else \
            np.asarray(force_dist_ned_n, float)
        self.process.set_force_disturbance(self.calibrated_force_dist)
        self.accel_model.set_force_disturbance(self.calibrated_force_dist)
        self._vec_idx = vector_index(self.layout)
        self.counters: Counter[str] = Counter()
        self.last_nis: dict[str, float] = {}
        self.record_history = record_history
        self.history: list[StepRecord] = []
        self._imu_queue: deque[_Event] = deque()
        self._gps_queue: list[GpsMeasurement] = []
        self._pending_thrust = airframe.mass_kg * airframe.gravity_mps2
        self._last_gyro: np.ndarray | None = None
        self._last_accel: np.ndarray | None = None
        self._dt: float | None = None  # the last IMU interval
        self._last_gps: GpsMeasurement | None = None
        self._last_gps_fused_s = -math.inf
        self._gps_rejections_in_row = 0
        self._newest_imu_s = t0_s
        self._reset(initial.pos_ned, initial.vel_ned, initial.rot_body_to_ned, t0_s, first=True)

    # ------------------------------------------------------------------ state and reset
    def _initial_cov(self) -> np.ndarray:
        c, L = self.config, self.layout
        sd = [c.init_pos_std_m] * 3 + [c.init_vel_std_mps] * 3 + [c.init_att_std_rad] * 3 \
            + [c.init_wind_std_mps] * 3
        if L.wind_rate:
            sd += [c.init_wind_rate_std_mps2] * 3
        if L.force_disturbance:
            sd += [c.init_force_dist_std_n] * 3
        return np.diag(np.square(sd))

    def _reset(self, pos, vel, rot, t_s: float, first: bool = False) -> None:
        self.mean = NavState(np.array(pos, float), np.array(vel, float), np.array(rot, float), np.zeros(3),
                             np.zeros(3), self.calibrated_force_dist.copy(), self.layout)
        self.cov = self._initial_cov()
        self.t_s = t_s
        self.t_reset_s = t_s
        self._gps_rejections_in_row = 0
        if not first:
            self.counters["reset"] += 1

    def reset(self, reason: str = "requested") -> None:
        """Clean reset: position from the last GPS fix, velocity kept if finite, wind forgotten."""
        self.counters[f"reset_{reason}"] += 1
        pos = self._last_gps.pos_ned_m if self._last_gps is not None else self.mean.pos_ned
        vel = self.mean.vel_ned if np.all(np.isfinite(self.mean.vel_ned)) else np.zeros(3)
        rot = self.mean.rot_body_to_ned
        if not (np.all(np.isfinite(rot)) and np.allclose(rot.T @ rot, np.eye(3), atol=1e-6)):
            rot = np.eye(3)
        self._reset(pos, vel, rot, self.t_s)

    # ------------------------------------------------------------------ WindEstimator
    def predict(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float) -> None:
        """Declare the thrust that acts until the next IMU sample (from the motor outputs)."""
        self._pending_thrust = float(thrust_n)

    def update(self, measurement: ImuMeasurement | GpsMeasurement) -> None:
        if isinstance(measurement, ImuMeasurement):
            accel, gyro = measurement.accel_body_mps2, measurement.gyro_body_rps
            if not math.isfinite(float(accel @ accel) + float(gyro @ gyro) + measurement.t_s):
                self.counters["imu_nonfinite"] += 1
                return
            if measurement.t_s <= self._newest_imu_s and self._last_gyro is not None:
                self.counters["imu_not_newer"] += 1
                return
            self._newest_imu_s = measurement.t_s
            self._imu_queue.append(_Event(measurement.t_s, np.asarray(measurement.accel_body_mps2, float),
                                          np.asarray(measurement.gyro_body_rps, float), self._pending_thrust))
            self._advance(measurement.t_s - self.config.fusion_horizon_s)
        else:
            if not (np.all(np.isfinite(measurement.pos_ned_m)) and np.isfinite(measurement.t_s)):
                self.counters["gps_nonfinite"] += 1
                return
            tol = self._half_step()
            if measurement.t_s < self.t_s - tol:
                self.counters["gps_stale"] += 1
                return
            self._gps_queue.append(measurement)
            self._gps_queue.sort(key=lambda g: g.t_s)
            self._fuse_due_gps()

    def estimate(self) -> Estimate:
        m = self.mean
        state = RigidBodyState(m.pos_ned.copy(), m.vel_ned.copy(), m.rot_body_to_ned.copy(),
                               self._last_gyro.copy() if self._last_gyro is not None else np.zeros(3))
        return Estimate(state, m.wind_ned.copy(), self.cov[9:12, 9:12].copy(), m.force_dist_ned.copy(), None,
                        t_s=self.t_s)

    def wind_at(self, t_s: float) -> np.ndarray:
        """The wind extrapolated by its estimated rate from the filter's time to ``t_s``."""
        if not self.layout.wind_rate:
            return self.mean.wind_ned.copy()
        return self.mean.wind_ned + self.mean.wind_rate_ned * (t_s - self.t_s)

    def wind_cov_at(self, t_s: float) -> np.ndarray:
        """Covariance of wind_at(t_s): ``P_ww + tau (P_wr + P_rw) + tau^2 P_rr + Q_w(tau)``."""
        P = self.cov
        if not self.layout.wind_rate:
            return P[9:12, 9:12].copy()
        tau = max(t_s - self.t_s, 0.0)
        F, Q = self.config.wind.transition(tau) if tau > 0 else (np.eye(6), np.zeros((6, 6)))
        Pw = F @ P[9:15, 9:15] @ F.T + Q
        return Pw[0:3, 0:3]

    def flush(self) -> None:
        """Process every queued measurement regardless of the fusion horizon (end of a log)."""
        self._advance(math.inf)

    @property
    def wind_valid(self) -> bool:
        c = self.config
        P = self.cov[9:12, 9:12]
        return bool(self.t_s - self.t_reset_s >= c.settle_time_s
                    and self.t_s - self._last_gps_fused_s <= c.gps_timeout_s
                    and np.all(np.isfinite(self.mean.wind_ned))
                    and math.sqrt(max(P[0, 0] + P[1, 1], 0.0)) <= c.wind_valid_max_std_mps)

    # ------------------------------------------------------------------ the filter
    def _half_step(self) -> float:
        """Half an IMU interval: how far a GPS stamp may sit from the filter's time (1 ms before the first)."""
        return 0.5 * self._dt if self._dt else 1e-3

    def _advance(self, until_s: float) -> None:
        while self._imu_queue and self._imu_queue[0].t_s <= until_s + 1e-9:
            ev = self._imu_queue.popleft()
            if self._last_gyro is None:
                self._last_gyro = ev.gyro  # first sample: it only starts the clock
                self.t_s = ev.t_s
                continue
            dt = ev.t_s - self.t_s
            self._dt = dt
            self._imu_step(ev, dt)
            self._fuse_due_gps()

    def _fuse_due_gps(self) -> None:
        tol = self._half_step()
        while self._gps_queue and self._gps_queue[0].t_s <= self.t_s + tol:
            fix = self._gps_queue.pop(0)
            if fix.t_s < self.t_s - tol:
                self.counters["gps_stale"] += 1
                continue
            self._gps_update(fix)

    def _imu_step(self, ev: _Event, dt: float) -> None:
        w = self.weights
        gyro_mid = 0.5 * (ev.gyro + self._last_gyro)
        self._last_gyro = ev.gyro
        accel_input = None
        if self.config.kinematic:
            accel_input = ev.accel if self._last_accel is None else 0.5 * (ev.accel + self._last_accel)
            self._last_accel = ev.accel
        Pz = self.cov + self.process.noise_covariance(dt)
        try:
            S = np.linalg.cholesky(Pz)
        except np.linalg.LinAlgError:
            self.counters["covariance_repair"] += 1
            S = robust_cholesky(Pz)
        n = self.layout.dof
        A = S.T * w.scale
        dx = np.empty((2 * n + 1, n))
        dx[0] = 0.0
        dx[1 : n + 1] = A
        np.negative(A, out=dx[n + 1 :])
        prior = self.mean
        X, rot = prior.plus_batch(dx)
        Xn, rot_n, E = self.process.propagate(X, rot, ev.thrust_n, gyro_mid, dt, accel_input)

        # mean: weighted for the Euclidean parts; the attitude of the central point, since the
        # propagated attitude deviations E^T dtheta_i are exact and average to zero
        vec_mean = w.mean @ Xn
        rot_mean = prior.rot_body_to_ned @ E
        D = np.empty_like(dx)
        D[:, self._vec_idx] = Xn - vec_mean
        D[:, ATT] = dx[:, ATT] @ E
        Dw = D.T * w.cov
        P_pred = Dw @ D
        mean = NavState.from_vector(vec_mean, rot_mean, self.layout, prior)

        if self.record_history:
            # smoother gain: Cov(x_k, x_k+1) = P_k (P_k + Q)^-1 Cov(z_k, x_k+1), z_k = x_k + w_k
            C = self.cov @ np.linalg.solve(Pz, (dx.T * w.cov) @ D)
            G = np.linalg.solve(P_pred.T, C.T).T
            self.history.append(StepRecord(self.t_s, prior.copy(), self.cov.copy(), mean.copy(),
                                           P_pred.copy(), G))

        if self.config.kinematic:  # the accelerometer was the input
            self.t_s = ev.t_s
            self.mean, self.cov = mean, 0.5 * (P_pred + P_pred.T)
            return

        # accelerometer: a measurement of the drag
        Y = self.accel_model.predict(Xn, rot_n, ev.thrust_n)
        y_mean = w.mean @ Y
        dY = Y - y_mean
        Pyy = (dY.T * w.cov) @ dY + self.accel_model.R
        Pxy = Dw @ dY
        nu = ev.accel - y_mean
        self.t_s = ev.t_s
        Pyy_inv = np.linalg.inv(Pyy)
        nis = float(nu @ Pyy_inv @ nu)
        self.last_nis["accel"] = nis
        if not nis <= self.gate_accel:  # also catches NaN
            self.counters["accel_gate"] += 1
            self.mean, self.cov = mean, P_pred
            return
        K = Pxy @ Pyy_inv
        P = P_pred - K @ Pxy.T
        correction = K @ nu
        if not math.isfinite(float(correction @ correction) + float(P.trace())):
            self.counters["nonfinite_state"] += 1
            self.reset("nonfinite")
            return
        self.mean = mean.plus(correction)
        self.cov = 0.5 * (P + P.T)

    def _gps_update(self, fix: GpsMeasurement) -> None:
        self._last_gps = fix
        P = self.cov
        S = P[POS, POS] + self.R_gps
        nu = np.asarray(fix.pos_ned_m, float) - self.mean.pos_ned
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            self.counters["covariance_repair"] += 1
            self.reset("covariance")
            return
        z = np.linalg.solve(L, nu)
        nis = float(z @ z)
        self.last_nis["gps"] = nis
        if not nis <= self.gate_gps:
            self.counters["gps_gate"] += 1
            self._gps_rejections_in_row += 1
            if self._gps_rejections_in_row >= self.config.divergence_gps_rejections:
                self.reset("divergence")
            return
        self._gps_rejections_in_row = 0
        K = np.linalg.solve(L.T, np.linalg.solve(L, P[POS, :])).T
        Pn = P - K @ S @ K.T
        correction = K @ nu
        if not math.isfinite(float(correction @ correction) + float(Pn.trace())):
            self.counters["nonfinite_state"] += 1
            self.reset("nonfinite")
            return
        self.mean = self.mean.plus(correction)
        self.cov = 0.5 * (Pn + Pn.T)
        self._last_gps_fused_s = self.t_s

    # ------------------------------------------------------------------ smoothing
    def smooth(self) -> list[tuple[float, NavState, np.ndarray]]:
        """Fixed-interval RTS smoothing of the recorded history (needs record_history=True).

        ``x_s,k = x_k|k (+) G_k (x_s,k+1 (-) x_k+1|k)``, ``P_s,k = P_k|k + G_k (P_s,k+1 - P_k+1|k) G_k^T``.
        """
        if not self.record_history:
            raise RuntimeError("smoothing needs a filter built with record_history=True")
        out = [(self.t_s, self.mean.copy(), self.cov.copy())]
        xs, Ps = self.mean, self.cov
        for rec in reversed(self.history):
            delta = xs.minus(rec.mean_pred)
            xs = rec.mean.plus(rec.gain @ delta)
            Ps = rec.cov + rec.gain @ (Ps - rec.cov_pred) @ rec.gain.T
            Ps = 0.5 * (Ps + Ps.T)
            out.append((rec.t_s, xs, Ps))
        out.reverse()
        return out
