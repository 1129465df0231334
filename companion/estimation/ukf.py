"""``ukf``: the production wind filter, an unscented Kalman filter with the attitude on SO(3).

Design (docs/estimator.md has the reasons and the figures):

- state and retraction: nav_state (15 dof by default: x, v, R, v_w, v_w'); the filter reaches the
  state only through ``NavStateSpace`` (sigma points, retraction, where a block sits), so a new state
  entry is a change of the layout and the models, not of the step; models: nav_models;
- one set of sigma points of x_k per IMU interval serves both the accelerometer sample of t_k and
  the propagation to t_k+1 (the drag is evaluated once per point; ``_imu_step``); process noise is
  added at the end of the interval; scaled weights alpha = 1, beta = 2, kappa = 0 (paper-notes
  item 3) and ``P+ = P- - K Pyy K^T`` (item 4), computed as the square of a Cholesky factor so that it
  is positive definite by construction (``_condition``);
- all 2n + 1 sigma points go through the process and measurement models as one batch;
- the accelerometer is fused as a measurement of the drag at every IMU sample, so all three wind
  components are estimated, vertical included (paper-notes item 6);
- GPS position is fused with the exact linear update. A fix is fused at its own timestamp: the
  filter runs ``fusion_horizon_s`` behind the newest IMU sample (as PX4 EKF2 does), and fixes
  stamped before the filter's time are rejected as stale. ``wind_at(t)`` extrapolates the wind by
  its rate to the present;
- health: chi-square innovation gates per sensor with counted rejections, a divergence check
  (consecutive GPS rejections, or a non-finite or non-positive covariance) with a clean reset, and a
  wind-valid flag. The covariance is never symmetrised: every update writes it as the product of its
  Cholesky factor with its own transpose (``_condition``), which numpy computes exactly symmetric, and
  the next interval's sigma points are drawn from that factor.

Fixed disturbances: Delta1 comes from a calibration (``force_dist_ned_n``). With
``estimate_force_disturbance`` it is also estimated online, starting from the calibration.
Delta2 does not enter: the gyro is an input, so no torque model is needed.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from companion.estimation import ukf_kernel_slots as kslots
from companion.estimation.chi2 import chi2_quantile
from companion.estimation.interface import Estimate, WindEstimator
from companion.estimation.nav_models import (
    AccelerometerModel,
    AccelNoiseAdapter,
    NavNoise,
    NavProcessModel,
    VibrationNoise,
)
from companion.estimation.nav_state import NavLayout, NavState, NavStateSpace
from companion.estimation.ukf_kernel_api import KERNEL
from companion.estimation.unscented import UnscentedWeights, cholesky_inverse3, cholesky_lower, robust_cholesky
from companion.estimation.wind_process import VERTICAL_RATE_STD, WindProcess
from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.measurements import AttitudeMeasurement, GpsMeasurement, ImuMeasurement, VelocityMeasurement
from companion.model.state import RigidBodyState

RESET_VEL_STD_MPS = 2.0  # the velocity's 1-sigma after a reset from the GPS
RESET_SLOPE_S = 1.0  # a reset's vertical velocity: the slope of the fixes this far back
RESET_SLOPE_FIXES = 50
VELOCITY_UNSEEN_VAR = 1e8  # (m/s)^2: a velocity row a measurement does not have (_gps_velocity_update)
_STALE = {VelocityMeasurement: "velocity_stale", AttitudeMeasurement: "attitude_stale"}


def fix_slope(t_s: np.ndarray, pos: np.ndarray):
    """The velocity and its 1-sigma from a least-squares straight line through positions ``pos`` (N, k)
    at times ``t_s`` (N,), or None with fewer than three of them or less than 0.3 s between the first and
    the last: ``v = sum tc (p - mean p) / sum tc^2``, tc the times about their mean."""
    if len(t_s) < 3 or t_s[-1] - t_s[0] < 0.3:
        return None
    tc = t_s - t_s.mean()
    v = tc @ (pos - pos.mean(axis=0)) / (tc @ tc)
    resid = pos - pos.mean(axis=0) - np.outer(tc, v)
    noise = np.sqrt(np.maximum(np.sum(resid**2, axis=0) / max(len(t_s) - 2, 1), 0.0))
    return v, noise / math.sqrt(tc @ tc)


@dataclass(frozen=True)
class UkfConfig:
    wind: WindProcess = field(default_factory=lambda: WindProcess("constant_rate", q_wind=0.1, q_rate=1.5))
    noise: NavNoise = field(default_factory=NavNoise)
    estimate_force_disturbance: bool = False
    estimate_accel_bias: bool = False  # the accelerometer's offset, body FRD (nav_state)
    estimate_thrust_scale: bool = False  # the true thrust over the motor model's
    kinematic: bool = False  # accelerometer as input, no drag model (identification only)
    # the IMU interval compiled (ukf_kernel, numba) where numba imports; the numpy steps below are the
    # reference, and run where it does not, for the smoother's records, and for the kinematic model
    compiled: bool = True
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
    init_accel_bias_std_mps2: float = 0.5
    init_thrust_scale_std: float = 0.2
    wind_valid_max_std_mps: float = 1.5  # horizontal 1-sigma, sqrt(P_nn + P_ee)
    wind_valid_max_vert_std_mps: float = 1.5  # vertical 1-sigma (it grows while the thrust is unknown)
    settle_time_s: float = 2.0
    gps_timeout_s: float = 2.0


@dataclass(slots=True)
class _Event:
    t_s: float
    accel: np.ndarray
    gyro: np.ndarray
    thrust_n: float
    thrust_age_s: float  # of the motor report thrust_n comes from (NavNoise.thrust_hold_var)
    measured: bool = True  # False: a point interpolated where a GPS fix splits an interval, not fused


@dataclass
class StepRecord:
    """What the smoother needs from one interval k -> k+1, as the filter keeps its mean (the Euclidean parts
    and the rotation) and its matrices (filter order, NavStateSpace)."""

    t_s: float  # time of x_k|k
    vec: np.ndarray  # x_k|k
    rot: np.ndarray
    cov: np.ndarray  # P_k|k
    vec_pred: np.ndarray  # x_k+1|k
    rot_pred: np.ndarray
    cov_pred: np.ndarray  # P_k+1|k
    gain: np.ndarray  # G_k = Cov(x_k, x_k+1) P_k+1|k^-1


class WindUKF(WindEstimator):
    name = "ukf"

    def __init__(self, airframe: Airframe, initial: RigidBodyState, config: UkfConfig | None = None, *,
                 force_dist_ned_n=None, t0_s: float = 0.0, record_history: bool = False,
                 thrust_scale0: float = 1.0, accel_noise_var0=None):
        """``thrust_scale0``: the thrust scale's initial mean, where the layout carries it;
        ``accel_noise_var0``: the adapted accelerometer noise's initial variance per body axis (clipped
        to its floor and ceiling; default the floor). The service measures both at take-off
        (FlightEstimator)."""
        self.config = c = config or UkfConfig()
        self.layout = NavLayout(wind_rate=c.wind.kind == "constant_rate",
                                force_disturbance=c.estimate_force_disturbance,
                                accel_bias=c.estimate_accel_bias, thrust_scale=c.estimate_thrust_scale)
        self.airframe = airframe
        self.process = NavProcessModel(airframe, self.layout, c.wind, c.noise, kinematic=c.kinematic)
        self.accel_model = AccelerometerModel(airframe, self.layout, c.noise)
        self.space = space = NavStateSpace(self.layout)
        self.R_gps = np.diag([c.noise.gps_pos_noise_m**2] * 2 + [c.noise.gps_alt_noise_m**2])
        self.weights = UnscentedWeights.scaled(self.layout.dof, c.alpha, c.beta, c.kappa)
        self.gate_accel = chi2_quantile(c.gate_accel_probability, 3)
        self.gate_gps = chi2_quantile(c.gate_gps_probability, 3)
        self.calibrated_force_dist = np.zeros(3) if force_dist_ned_n is None else \
            np.asarray(force_dist_ned_n, float)
        self.process.set_force_disturbance(self.calibrated_force_dist)
        self.accel_model.set_force_disturbance(self.calibrated_force_dist)
        n = self.layout.dof
        # where the filter's blocks sit, in the filter order [dtheta, Euclidean parts] and in the flat mean
        self._i_pos, self._i_wind, self._i_vel = space.index("pos"), space.index("wind"), space.index("vel")
        self._v_pos, self._v_wind = space.vector_slice("pos"), space.vector_slice("wind")
        self._v_vel = space.vector_slice("vel")
        self._v_rate = space.vector_slice("wind_rate") if self.layout.wind_rate else None
        self._i_wind_rate = slice(self._i_wind.start, space.index("wind_rate").stop) if self.layout.wind_rate \
            else self._i_wind
        self._q_source: np.ndarray | None = None
        self._q_filter = np.zeros((n, n))
        self._Z = np.empty((2 * n + 1, n + 3))  # deviations of (x_k+1, y_k), filter order
        self._P = np.zeros((n, n))  # the covariance, kept in filter order
        # square roots of the covariance weights, when none is negative (alpha = 1: W0 = 2)
        self._sqrt_wc = np.sqrt(self.weights.cov)[:, None] if np.all(self.weights.cov >= 0) else None
        self._Zs = np.empty_like(self._Z)
        self._joint = np.empty((n + 3, n + 3), order="F")  # (y, x) joint covariance, factorised in place
        self._factor_of: np.ndarray | None = None  # a posterior covariance whose Cholesky factor is kept
        self._factor: np.ndarray | None = None
        self._accel_var = c.noise.accel_noise_mps2**2
        nz = c.noise
        if nz.accel_noise_max_mps2 is None or c.kinematic:  # the kinematic model's input noise is fixed (in Q)
            self.accel_noise = None
        elif nz.accel_noise_source == "vibration":
            self.accel_noise = VibrationNoise(nz.accel_noise_mps2, nz.accel_noise_max_mps2, nz.accel_noise_tau_s,
                                              nz.vibration_window_s, 1.0 / airframe.mass_kg)
        else:
            self.accel_noise = AccelNoiseAdapter(nz.accel_noise_mps2, nz.accel_noise_max_mps2, nz.accel_noise_tau_s)
        self._vibration = self.accel_noise if isinstance(self.accel_noise, VibrationNoise) else None
        if self.accel_noise is not None and accel_noise_var0 is not None:
            self.accel_noise.start_from(accel_noise_var0)
        self.counters: Counter[str] = Counter()
        # the compiled interval where it may run (not for the smoother's records or the kinematic model)
        self._wants_kernel = c.compiled and not c.kinematic and not record_history
        # the weights as the compiled intervals read them (C-ordered)
        self._kernel_weights = (np.ascontiguousarray(self.weights.mean), np.ascontiguousarray(self.weights.cov))
        self._kernel = None
        if self._wants_kernel:
            self._adopt_kernel(KERNEL.function if KERNEL.pending else KERNEL.load())
        # the kinematic model's own (an offline INS: it waits for the kernel where it is being loaded)
        self._kinematic_kernel = KERNEL.load() and KERNEL.kinematic if c.compiled and c.kinematic else None
        self.last_nis: dict[str, float] = {}
        self._last_velocity_t_s = -math.inf  # the autopilot velocity's last sample (its correlation)
        self.last_accel_innovation = np.zeros(3)  # measured minus predicted specific force, m/s^2
        # every GPS fix the filter has looked at: (t_s, innovation NED m, NIS, fused); a reader drains it
        self.gps_innovations: deque[tuple[float, np.ndarray, float, bool]] = deque(maxlen=1000)
        self.record_history = record_history
        self.history: list[StepRecord] = []
        self._imu_queue: deque[_Event] = deque()
        self._gps_queue: list[GpsMeasurement] = []
        self._pending_thrust = airframe.mass_kg * airframe.gravity_mps2
        self._pending_thrust_age = 0.0
        self._thrust_column = np.zeros(n + 3)  # d(x_k+1, y_k)/d(thrust error), filter order
        self._thrust_outer = np.empty((n + 3, n + 3))
        self._last_gyro: np.ndarray | None = None
        self._last_accel: np.ndarray | None = None  # the sample fused at the next interval
        self._last_accel_thrust = self._pending_thrust
        self._last_accel_thrust_age = 0.0
        self._last_accel_measured = True  # False after a split point (_split_at): propagate only
        self._dt: float | None = None  # the last IMU interval
        self._last_gps: GpsMeasurement | None = None
        self._recent_fixes: deque[GpsMeasurement] = deque(maxlen=RESET_SLOPE_FIXES)
        # what a reset restarts from besides the GPS (reset()): a callable returning a dict with
        # "rot_body_to_ned" and "thrust_scale", each optional
        self.reset_hint = None
        self._last_gps_fused_s = -math.inf
        self._gps_rejections_in_row = 0
        self._newest_imu_s = t0_s
        self._thrust_scale0 = float(thrust_scale0)
        self._reset(initial.pos_ned, initial.vel_ned, initial.rot_body_to_ned, t0_s, first=True)

    # ------------------------------------------------------------------ state and reset
    @property
    def mean(self) -> NavState:
        """The state estimate; built from the flat parts the hot path keeps only when asked for."""
        if self._mean is None:
            self._mean = self.space.unflatten(self._vec, self._rot, self._template)
        return self._mean

    @mean.setter
    def mean(self, state: NavState) -> None:
        self._mean = self._template = state
        self._vec, self._rot = self.space.flatten(state)

    def _set_mean_flat(self, vec: np.ndarray, rot: np.ndarray) -> None:
        self._vec, self._rot, self._mean = vec, rot, None

    @property
    def cov(self) -> np.ndarray:
        """Covariance over the tangent space, in NavState's tangent order (a copy)."""
        return self.space.cov_to_tangent(self._P)

    @cov.setter
    def cov(self, P: np.ndarray) -> None:
        self._P = self.space.cov_to_filter(P)

    def _initial_cov(self) -> np.ndarray:
        c = self.config
        sd = {"pos": c.init_pos_std_m, "vel": c.init_vel_std_mps, "att": c.init_att_std_rad,
              "wind": c.init_wind_std_mps, "wind_rate": c.init_wind_rate_std_mps2,
              "force_dist": c.init_force_dist_std_n, "accel_bias": c.init_accel_bias_std_mps2,
              "thrust_scale": c.init_thrust_scale_std}
        std = [sd[name] for name, size in self.layout.blocks() for _ in range(size)]
        if c.wind.vertical_std_mps > 0.0:  # the vertical prior (wind_process): from its stationary spread
            w = self.layout.tangent_slice("wind").start
            std[w + 2] = min(std[w + 2], c.wind.vertical_std_mps)
            if self.layout.wind_rate:
                std[self.layout.tangent_slice("wind_rate").start + 2] = VERTICAL_RATE_STD
        return np.diag(np.square(std))

    def _reset(self, pos, vel, rot, t_s: float, first: bool = False, thrust_scale: float | None = None) -> None:
        scale = self._thrust_scale0 if thrust_scale is None else thrust_scale
        self.mean = NavState(np.array(pos, float), np.array(vel, float), np.array(rot, float), np.zeros(3),
                             np.zeros(3), self.calibrated_force_dist.copy(), self.layout,
                             thrust_scale=np.array([scale]))
        self.cov = self._initial_cov()
        self.t_s = t_s
        self.t_reset_s = t_s
        self._factor_of = None
        self._gps_rejections_in_row = 0
        if not first:
            self.counters["reset"] += 1

    def reset(self, reason: str = "requested") -> None:
        """Clean reset from the GPS, never from the diverged state: position from the last fix; velocity
        from the receiver's (GPS_RAW_INT vel and cog) horizontally and from the slope of the fixes of the
        last RESET_SLOPE_S vertically (two fixes 0.1 s apart would give the vertical speed to 7 m/s with a
        0.5 m receiver), with a wide sigma (init_vel_std_mps, at least RESET_VEL_STD_MPS, at least the
        slope's own); zero where the fixes do not tell; wind forgotten. The attitude and the thrust scale
        come from ``reset_hint()`` where the owner gives one (the service: the autopilot's attitude, the
        thrust scale of the newest samples), else the attitude is kept if it is a rotation."""
        self.counters[f"reset_{reason}"] += 1
        fix = self._last_gps
        hint = self.reset_hint() if self.reset_hint is not None else {}
        pos = fix.pos_ned_m if fix is not None else self.mean.pos_ned
        vel = np.zeros(3)
        vel_sd = np.full(3, max(self.config.init_vel_std_mps, RESET_VEL_STD_MPS))
        if fix is not None and fix.vel_ned_mps is not None and np.all(np.isfinite(fix.vel_ned_mps[:2])):
            vel[:2] = fix.vel_ned_mps[:2]
            have_horizontal = True
        else:
            have_horizontal = False
        slope = self._fix_slope()
        if slope is not None:
            v, sd = slope
            vel[2] = v[2]
            vel_sd[2] = max(vel_sd[2], sd[2])
            if not have_horizontal:
                vel[:2] = v[:2]
                vel_sd[:2] = np.maximum(vel_sd[:2], sd[:2])
        rot = hint.get("rot_body_to_ned", self.mean.rot_body_to_ned)
        if not (np.all(np.isfinite(rot)) and np.allclose(rot.T @ rot, np.eye(3), atol=1e-6)):
            rot = np.eye(3)
        self._reset(pos, vel, rot, self.t_s, thrust_scale=hint.get("thrust_scale"))
        i = self.space.index("vel")
        self._P[i, i] = np.diag(vel_sd * vel_sd)

    def _fix_slope(self):
        """The velocity (NED) and its 1-sigma from a straight line through the fixes of the last
        RESET_SLOPE_S (at least three fixes over 0.3 s), or None."""
        fixes = [f for f in self._recent_fixes if f.t_s >= self._recent_fixes[-1].t_s - RESET_SLOPE_S] \
            if self._recent_fixes else []
        return fix_slope(np.array([f.t_s for f in fixes]), np.array([f.pos_ned_m for f in fixes], float))

    # ------------------------------------------------------------------ WindEstimator
    def hold_thrust(self, thrust_n: float, thrust_age_s: float = 0.0) -> None:
        """Hold the thrust (N, from the motor outputs) that acts until the next IMU sample, and say how
        old the report it comes from is at that sample (vehicle s): its uncertainty grows with its age
        (NavNoise.thrust_hold_var). Nothing is propagated here: the interval runs when the sample comes."""
        self._pending_thrust = float(thrust_n)
        self._pending_thrust_age = thrust_age_s

    def set_inputs(self, thrust_n: float, moment_body_nm: np.ndarray, dt_s: float, thrust_age_s: float = 0.0) -> None:
        """WindEstimator: the thrust is held (hold_thrust); the moment and dt_s are not needed (the gyro is
        an input, and the interval is the IMU's own)."""
        self.hold_thrust(thrust_n, thrust_age_s)

    def update(self, measurement: ImuMeasurement | GpsMeasurement) -> None:
        if isinstance(measurement, ImuMeasurement):
            accel, gyro = measurement.accel_body_mps2, measurement.gyro_body_rps
            if not math.isfinite(sum(accel.tolist()) + sum(gyro.tolist()) + measurement.t_s):
                self.counters["imu_nonfinite"] += 1
                return
            # not newer than the last sample taken, run or still queued behind the fusion horizon (with
            # only the first one queued, an older sample would otherwise make a negative interval)
            if measurement.t_s <= self._newest_imu_s and (self._last_gyro is not None or self._imu_queue):
                self.counters["imu_not_newer"] += 1
                return
            self._newest_imu_s = measurement.t_s
            if self._vibration is not None:
                self._vibration.sample(measurement.t_s, accel, self._pending_thrust)
            ev = _Event(measurement.t_s, np.asarray(accel, float), np.asarray(gyro, float), self._pending_thrust,
                        self._pending_thrust_age)
            if self._dt is not None and not self._imu_queue and self.config.fusion_horizon_s == 0.0:
                self._run_interval(ev)  # nothing is held back: no queue round trip
                return
            self._imu_queue.append(ev)
            self._advance(measurement.t_s - self.config.fusion_horizon_s)
        else:
            if isinstance(measurement, VelocityMeasurement):
                if not (np.all(np.isfinite(measurement.vel_ned_mps)) and np.isfinite(measurement.t_s)):
                    self.counters["velocity_nonfinite"] += 1
                    return
            elif isinstance(measurement, AttitudeMeasurement):
                if not (np.all(np.isfinite(measurement.quat_wxyz)) and np.isfinite(measurement.t_s)):
                    self.counters["attitude_nonfinite"] += 1
                    return
            elif not (np.all(np.isfinite(measurement.pos_ned_m)) and np.isfinite(measurement.t_s)):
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
        return Estimate(state, m.wind_ned.copy(), self.wind_cov, m.force_dist_ned.copy(), None,
                        t_s=self.t_s)

    @property
    def wind_cov(self) -> np.ndarray:
        """Covariance of the wind estimate at the filter's time (NED, (m/s)^2), a copy."""
        return self._P[self._i_wind, self._i_wind].copy()

    def wind_at(self, t_s: float) -> np.ndarray:
        """The wind extrapolated by its estimated rate from the filter's time to ``t_s``."""
        if not self.layout.wind_rate:
            return self._vec[self._v_wind].copy()
        return self._vec[self._v_wind] + self._vec[self._v_rate] * (t_s - self.t_s)

    def wind_cov_at(self, t_s: float) -> np.ndarray:
        """Covariance of wind_at(t_s): ``P_ww + tau (P_wr + P_rw) + tau^2 P_rr + Q_w(tau)``."""
        P = self._P
        if not self.layout.wind_rate:
            return P[self._i_wind, self._i_wind].copy()
        tau = max(t_s - self.t_s, 0.0)
        F, Q = self.config.wind.transition(tau) if tau > 0 else (np.eye(6), np.zeros((6, 6)))
        i = self._i_wind_rate  # the wind and its rate, together
        Pw = F @ P[i, i] @ F.T + Q
        return Pw[0:3, 0:3]

    def heading_rad(self) -> float:
        """The estimated heading (yaw of the body x axis from north, rad), for the judge (validity)."""
        r = self._rot
        return math.atan2(float(r[1, 0]), float(r[0, 0]))

    def thrust_scale(self) -> float:
        """The thrust scale the filter holds now (1 where the layout does not carry it)."""
        if not self.layout.thrust_scale:
            return 1.0
        return float(self._vec[self.space.vector_slice("thrust_scale")][0])

    def flush(self) -> None:
        """Process every queued measurement regardless of the fusion horizon (end of a log)."""
        self._advance(math.inf)

    def accel_noise_sigma(self) -> list[float]:
        """The accelerometer's 1-sigma noise per body axis (m/s^2) the filter uses now: measured, or fixed."""
        if self.accel_noise is None:
            return [math.sqrt(self._accel_var)] * 3
        return [math.sqrt(v) for v in self.accel_noise.var]

    def wind_now(self) -> tuple[list[float], list[float], bool, bool]:
        """The wind at the filter's time (NED, m/s), its covariance (row-major, (m/s)^2), and whether the
        horizontal and the vertical are vouched for (``wind_valid``, ``vertical_wind_valid``), as floats in
        one pass: what every 200 Hz log record needs."""
        w = self._vec[self._v_wind].tolist()
        cov = self._P[self._i_wind, self._i_wind].ravel().tolist()
        c = self.config
        horizontal = bool(self.t_s - self.t_reset_s >= c.settle_time_s
                          and self.t_s - self._last_gps_fused_s <= c.gps_timeout_s
                          and math.isfinite(w[0] + w[1] + w[2])
                          and math.sqrt(max(cov[0] + cov[4], 0.0)) <= c.wind_valid_max_std_mps)
        return w, cov, horizontal, horizontal and math.sqrt(max(cov[8], 0.0)) <= c.wind_valid_max_vert_std_mps

    def horizontal_velocity_ned(self) -> tuple[float, float]:
        """The estimated north and east velocity (m/s), as floats (the judge's airspeed, without building the mean)."""
        v = self._vec[self._v_vel]
        return float(v[0]), float(v[1])

    @property
    def gps_rejections_in_row(self) -> int:
        """The fixes gated in a row since the last one fused (``divergence_gps_rejections`` of them reset)."""
        return self._gps_rejections_in_row

    @property
    def wind_valid(self) -> bool:
        """The horizontal wind is vouched for: settled since the last reset, a GPS fix fused within the
        timeout, finite, and its horizontal 1-sigma under the limit. The vertical has its own flag
        (``vertical_wind_valid``): where the thrust is not well known it is unobservable while the
        horizontal is."""
        return self.wind_now()[2]

    @property
    def vertical_wind_valid(self) -> bool:
        """The vertical wind is vouched for too: the horizontal is, and the vertical 1-sigma is under its limit."""
        return self.wind_now()[3]

    # ------------------------------------------------------------------ the filter
    def _half_step(self) -> float:
        """Half an IMU interval: how far a GPS stamp may sit from the filter's time (1 ms before the first)."""
        return 0.5 * self._dt if self._dt else 1e-3

    def _advance(self, until_s: float) -> None:
        while self._imu_queue and self._imu_queue[0].t_s <= until_s + 1e-9:
            ev = self._imu_queue.popleft()
            if self._last_gyro is None:
                self._last_gyro = ev.gyro  # first sample: it starts the clock, fused at the next
                self._last_accel, self._last_accel_thrust = ev.accel, ev.thrust_n
                self._last_accel_thrust_age = ev.thrust_age_s
                self.t_s = ev.t_s
                continue
            self._run_interval(ev)

    def _run_interval(self, ev: _Event) -> None:
        """The interval from the filter's time to this sample, then every fix it has reached. An interval
        lengthened by lost samples is split at each queued fix inside it, so that the fix is fused at its
        own time instead of being dropped as stale (``_split_at``)."""
        tol = self._half_step()  # of the last interval: a fix's tolerance stays that of a real one here
        while self._gps_queue and self._dt is not None and self.t_s + tol < self._gps_queue[0].t_s < ev.t_s - tol:
            mid = self._split_at(ev, self._gps_queue[0].t_s)
            self._imu_step(mid, mid.t_s - self.t_s)
            self._fuse_due_gps()
        dt = ev.t_s - self.t_s
        self._dt = dt
        self._imu_step(ev, dt)
        self._fuse_due_gps()

    def _split_at(self, ev: _Event, t_s: float) -> _Event:
        """A point at ``t_s`` inside the interval to ``ev``: the gyro and accelerometer interpolated
        linearly between the two real samples, the thrust held as it was at the interval's start (the
        motor report the sample ``ev`` brings may be later than ``t_s``). The interpolated accelerometer
        is not a measurement: the sub-interval that starts there only propagates (``measured``), so the
        split adds no information, it only lets the fix in at its time."""
        u = (t_s - self.t_s) / (ev.t_s - self.t_s)
        gyro = self._last_gyro + u * (ev.gyro - self._last_gyro)
        accel = self._last_accel + u * (ev.accel - self._last_accel)
        self.counters["imu_interval_split"] += 1
        return _Event(t_s, accel, gyro, self._last_accel_thrust, self._last_accel_thrust_age + (t_s - self.t_s),
                      measured=False)

    def _fuse_due_gps(self) -> None:
        if not self._gps_queue:
            return
        tol = self._half_step()
        while self._gps_queue and self._gps_queue[0].t_s <= self.t_s + tol:
            fix = self._gps_queue.pop(0)
            kind = type(fix)
            if fix.t_s < self.t_s - tol:
                self.counters[_STALE.get(kind, "gps_stale")] += 1
                continue
            if kind is VelocityMeasurement:
                self._velocity_update(fix)
            elif kind is AttitudeMeasurement:
                self._attitude_update(fix)
            else:
                self._gps_update(fix)

    @property
    def kernel(self) -> str:
        """Which runs the IMU interval: "compiled" (ukf_kernel) or "numpy" (the reference steps)."""
        return "compiled" if self._kernel is not None or self._kinematic_kernel is not None else "numpy"

    def _adopt_kernel(self, function) -> None:
        if function is not None:
            self._kernel_args = self._kernel_constants()
            self._kernel = function

    def _kernel_constants(self):
        """The compiled interval's fixed inputs (ukf_kernel.imu_interval): the airframe's constants, where
        the layout's blocks sit, the weights."""
        k = kslots
        model = np.zeros(k.MODEL_SIZE)
        body = self.accel_model.body
        model[k.M_INV_MASS], model[k.M_G] = self.accel_model.inv_mass, self.process.g
        model[k.M_NEG_HALF_RHO_CD : k.M_NEG_HALF_RHO_CD + 3] = -body.half_rho_cd
        model[k.M_K_LIN : k.M_K_LIN + 3] = body.k_lin
        model[k.M_OFFSET : k.M_OFFSET + 3] = self.airframe.accel_offset_body_mps2
        model[k.M_FORCE_DIST : k.M_FORCE_DIST + 3] = self.calibrated_force_dist
        L = self.layout
        start = {name: L.vector_slice(name).start for name, _ in L.blocks() if name != "att"}
        layout = np.full(k.LAYOUT_SIZE, -1, dtype=np.int64)
        for name, i in (("pos", k.L_POS), ("vel", k.L_VEL), ("wind", k.L_WIND), ("force_dist", k.L_DIST),
                        ("accel_bias", k.L_BIAS), ("thrust_scale", k.L_SCALE)):
            layout[i] = start.get(name, -1)
        return model, layout, *self._kernel_weights

    def _imu_step(self, ev: _Event, dt: float) -> None:
        if self._kinematic_kernel is not None:
            self._imu_step_kinematic(ev, dt)
            return
        if self._kernel is not None:
            self._imu_step_compiled(ev, dt)
            return
        if self._wants_kernel and KERNEL.function is not None:  # loaded in the background since
            self._adopt_kernel(KERNEL.function)
            self._imu_step_compiled(ev, dt)
            return
        self._imu_step_numpy(ev, dt)

    def _imu_step_compiled(self, ev: _Event, dt: float) -> None:
        """``_imu_step_numpy`` in one compiled call (ukf_kernel.imu_interval), with the same outcomes:
        what the kernel returns is counted, reset and kept here as the numpy steps do."""
        k, kernel = kslots, self._kernel
        accel_measured = self._last_accel_measured
        accel_k, thrust_k, thrust_age_k, gyro_mid = self._interval_inputs(ev)
        P = self._P
        have_factor = P is self._factor_of
        phi_t, g_t, _ = self.process._transition(dt)
        q_filter = self._process_noise(dt)
        sd = math.sqrt(self.config.noise.thrust_hold_var(thrust_age_k, dt)) if thrust_age_k > 0.0 else 0.0
        adapter = self.accel_noise
        if adapter is None:
            noise_var, adapt_b, floor2, ceiling2 = np.full(3, self._accel_var), 0.0, 0.0, 0.0
        else:
            noise_var = np.array(adapter.var)
            adapt_b = min(1.0, dt / adapter.tau_s) if adapter.from_innovations else 0.0
            floor2, ceiling2 = adapter.floor2, adapter.ceiling2
        model, layout, w_mean, w_cov = self._kernel_args
        gyro = np.array(gyro_mid)
        # the ahead-of-time module reads every array as C-ordered without checking: the ones that come from
        # outside the filter (a caller's rotation, a sample that is a view) are made so
        c = np.ascontiguousarray
        vec0, rot0, P = c(self._vec), c(self._rot), c(P)
        inputs = (accel_measured, self.weights.scale, w_mean, w_cov, c(accel_k), gyro, thrust_k, ev.thrust_n, sd,
                  dt, phi_t, g_t, q_filter, model, layout, self.gate_accel, noise_var, adapt_b, floor2, ceiling2)
        status, nis, vec, rot, P_new, factor, nu = kernel(vec0, rot0, P, c(self._factor) if have_factor else P,
                                                          have_factor, *inputs)
        if status == k.NEEDS_REPAIR:  # P is not positive definite: the kernel runs again on a repaired factor
            self.counters["covariance_repair"] += 1
            status, nis, vec, rot, P_new, factor, nu = kernel(vec0, rot0, P, c(robust_cholesky(P)), True, *inputs)
        self.t_s = ev.t_s
        if status == k.SINGULAR:
            self.counters["covariance_repair"] += 1
            self.reset("covariance")
            return
        if status != k.PROPAGATED:
            if adapter is not None:
                adapter.var = noise_var.tolist()
            self.last_nis["accel"] = nis
            self.last_accel_innovation = nu
        if status == k.NONFINITE:
            self.counters["nonfinite_state"] += 1
            self.reset("nonfinite")
            return
        if status == k.GATED:
            self.counters["accel_gate"] += 1
        elif status == k.NOT_PD:
            self.counters["accel_update_not_pd"] += 1
        elif status == k.FUSED:
            self._factor_of, self._factor = P_new, factor
        self._set_mean_flat(vec, rot)
        self._P = P_new

    def _imu_step_kinematic(self, ev: _Event, dt: float) -> None:
        """``_imu_step_numpy`` of the kinematic model in one compiled call (ukf_kernel.kinematic_interval),
        the smoother's gain with it; the lower factor of P- it returns draws the next interval's points."""
        t_k = self.t_s
        accel_k, _, _, gyro_mid = self._interval_inputs(ev)
        accel_in = 0.5 * (ev.accel + accel_k)
        offset = self.process._offset
        if offset is not None:
            accel_in -= offset
        P_k = self._P
        have_factor = P_k is self._factor_of
        phi_t, g_t, _ = self.process._transition(dt)
        c = np.ascontiguousarray
        vec0, rot0, P_k = c(self._vec), c(self._rot), c(P_k)
        inputs = (self.weights.scale, *self._kernel_weights, accel_in, np.array(gyro_mid), dt, phi_t, g_t,
                  self._process_noise(dt), self.process.g, self.record_history)
        out = self._kinematic_kernel(vec0, rot0, P_k, c(self._factor) if have_factor else P_k, have_factor,
                                     *inputs)
        if out[0] == kslots.NEEDS_REPAIR:  # as _sqrt_cov: the sigma points from a repaired factor, counted
            self.counters["covariance_repair"] += 1
            out = self._kinematic_kernel(vec0, rot0, P_k, c(robust_cholesky(P_k)), True, *inputs)
        status, vec, rot, P_pred, factor, gain = out
        self.t_s = ev.t_s
        if status == kslots.UNSOLVED:  # P- not positive definite: the gain from a general solve (as _record)
            gain = np.linalg.solve(P_pred.T, gain.T).T
        elif self.record_history:
            self._factor_of, self._factor = P_pred, factor
        if self.record_history:
            self.history.append(StepRecord(t_k, vec0, rot0, P_k, vec, rot, P_pred, gain))
        self._set_mean_flat(vec, rot)
        self._P = P_pred

    def _imu_step_numpy(self, ev: _Event, dt: float) -> None:
        """One IMU interval t_k -> t_k+1, fusing the accelerometer sample of t_k.

        One set of sigma points of x_k gives both the accelerometer prediction ``y_k = h(x_k)`` (the
        specific force, with the thrust acting at t_k) and the propagated points ``f(x_k)``, which
        reuse that specific force (nav_models), so the drag law is evaluated once per point. The joint
        Gaussian of (x_k+1, y_k) is conditioned on the sample, giving x_k+1 given every sample up to
        t_k: a sample's information enters one interval (5 ms) after it was taken. Process noise is
        added at the end of the interval, ``x_k+1 = f(x_k) (+) w_k``.

        The steps: the interval's inputs, the sigma points (NavStateSpace.sigma_points, in the filter
        order [dtheta, Euclidean parts], where a lower Cholesky factor leaves 2 n - 6 points on the
        mean's rotation), the measurement prediction and the propagation, the joint covariance, the
        accelerometer update, and the health checks around it.
        """
        t_k = self.t_s
        accel_measured = self._last_accel_measured
        accel_k, thrust_k, thrust_age_k, gyro_mid = self._interval_inputs(ev)
        P_k = self._P
        S = self._sqrt_cov(P_k)
        rot0 = self._rot
        Xd, rot = self.space.sigma_points(self._vec, rot0, S)
        means, E = self._predict_and_propagate(Xd, rot, ev, accel_k, thrust_k, gyro_mid, dt)
        n = self.layout.dof
        vec_mean = means[: n - 3]
        rot_mean = rot0 @ E  # the central point's: the propagated deviations (E^T dtheta_i) average to zero
        C = self._joint_covariance(thrust_age_k, rot0, dt)
        P_pred = C[:n, :n] + self._process_noise(dt)
        self.t_s = ev.t_s
        Z = self._Z
        if self.config.kinematic or not accel_measured:
            self._finish(vec_mean, rot_mean, P_pred, t_k, P_k, S, Z)
            return
        self._accel_update(accel_k, means[n - 3 :], C, vec_mean, rot_mean, P_pred, t_k, P_k, S, Z, dt)

    def _interval_inputs(self, ev: _Event):
        """The accelerometer sample of t_k with the thrust and thrust age it was taken under (fused now),
        and the mean of the two gyro samples bounding the interval; the new sample waits for the next."""
        (g1x, g1y, g1z), (g0x, g0y, g0z) = ev.gyro.tolist(), self._last_gyro.tolist()
        gyro_mid = [0.5 * (g1x + g0x), 0.5 * (g1y + g0y), 0.5 * (g1z + g0z)]
        self._last_gyro = ev.gyro
        accel_k, thrust_k, thrust_age_k = self._last_accel, self._last_accel_thrust, self._last_accel_thrust_age
        self._last_accel, self._last_accel_thrust = ev.accel, ev.thrust_n
        self._last_accel_thrust_age = ev.thrust_age_s
        self._last_accel_measured = ev.measured
        return accel_k, thrust_k, thrust_age_k, gyro_mid

    def _sqrt_cov(self, P: np.ndarray) -> np.ndarray:
        """The lower Cholesky factor of P, scaled for the sigma points (a repaired one, counted, if P is not
        numerically positive definite)."""
        if P is self._factor_of:  # the accelerometer update left it (_condition)
            return self._factor * self.weights.scale
        S = cholesky_lower(P)
        if S is None:
            self.counters["covariance_repair"] += 1
            S = robust_cholesky(P)
        S *= self.weights.scale
        return S

    def _process_noise(self, dt: float) -> np.ndarray:
        """Q over the interval, in filter order (cached while the interval stays the same)."""
        Q = self.process.noise_covariance(dt)
        if Q is not self._q_source:
            self._q_source, self._q_filter = Q, self.space.cov_to_filter(Q)
        return self._q_filter

    def _predict_and_propagate(self, Xd, rot, ev: _Event, accel_k, thrust_k, gyro_mid, dt):
        """Every sigma point's predicted sample ``y_k = h(x_k)`` and propagated Euclidean parts; their
        deviations from the weighted mean, with the attitude deviations ``E^T dtheta``, into ``Z``
        ([dtheta, Euclidean, y] per point). Returns the means (Euclidean parts, then y) and E."""
        Z = self._Z
        n = self.layout.dof
        X = Xd[:, 3:]
        if self.config.kinematic:  # the accelerometer is the input (identification)
            Xn, _, E = self.process.propagate(X, rot, ev.thrust_n, np.array(gyro_mid), dt, 0.5 * (ev.accel + accel_k))
            Z[:, 3:n] = Xn
            Z[:, n:] = 0.0
        else:
            Y = self.accel_model.predict(X, rot, thrust_k, out=Z[:, n:])
            _, E = self.process.propagate_from_specific_force(X, rot, Y, thrust_k, ev.thrust_n, gyro_mid, dt,
                                                                out=Z[:, 3:n])
        means = self.weights.mean @ Z[:, 3:]
        Z[:, 3:] -= means
        self.space.rotated_deviations(Xd, E, out=Z[:, 0:3])
        return means, E

    def _joint_covariance(self, thrust_age_s: float, rot0: np.ndarray, dt: float) -> np.ndarray:
        """The weighted covariance of Z: P- (before Q), Pxy and Pyy in one product, with the held thrust's
        error added when the motor report is not of now."""
        Z = self._Z
        if self._sqrt_wc is not None:  # Zs^T Zs: exactly symmetric (numpy's syrk), so no symmetrising
            Zs = np.multiply(Z, self._sqrt_wc, out=self._Zs)
            C = Zs.T @ Zs
        else:
            C = (Z.T * self.weights.cov) @ Z
            C += C.T
            C *= 0.5
        if thrust_age_s > 0.0 and not self.config.kinematic:
            self._add_thrust_error(C, self.config.noise.thrust_hold_var(thrust_age_s, dt), rot0, dt)
        return C

    def _accel_update(self, accel_k, y_mean, C, vec_mean, rot_mean, P_pred, t_k, P_k, S, Z, dt) -> None:
        """Condition the propagated state on the sample of t_k, behind its chi-square gate; a covariance
        that is not positive definite, or a non-finite result, resets the filter (counted). With an
        adapted noise (AccelNoiseAdapter) the sample's innovation then updates R for the next one."""
        n = self.layout.dof
        # Pyy + R = L L^T: NIS = |L^-1 nu|^2; R is the sample's noise before the adapter learns from it
        adapter = self.accel_noise
        Pyy = C[n:, n:]
        r_diag = (self._accel_var,) * 3 if adapter is None else tuple(adapter.var)
        L_inv = cholesky_inverse3(Pyy, *r_diag)
        if L_inv is None:  # Pyy + R not positive definite, or not finite
            self.counters["covariance_repair"] += 1
            self.reset("covariance")
            return
        Pxy = C[:n, n:]
        nu = accel_k - y_mean
        if adapter is not None:
            adapter.update(nu.tolist(), (Pyy[0, 0], Pyy[1, 1], Pyy[2, 2]), dt)
        z = L_inv @ nu
        nis = float(z @ z)
        self.last_nis["accel"] = nis
        self.last_accel_innovation = nu
        if not nis <= self.gate_accel:  # also catches NaN
            self.counters["accel_gate"] += 1
            self._finish(vec_mean, rot_mean, P_pred, t_k, P_k, S, Z)
            return
        Kh, P_post = self._condition(Pxy, Pyy, r_diag, P_pred)
        if Kh is None:  # the sample would take a variance to zero or below: refused, counted
            self.counters["accel_update_not_pd"] += 1
            self._finish(vec_mean, rot_mean, P_pred, t_k, P_k, S, Z)
            return
        correction = Kh @ z
        if not math.isfinite(float(correction @ correction) + P_post[0, 0] + P_post[-1, -1]):
            self.counters["nonfinite_state"] += 1
            self.reset("nonfinite")
            return
        vec, rot = self.space.retract(vec_mean, rot_mean, correction)
        self._finish(vec, rot, P_post, t_k, P_k, S, Z, (L_inv.T @ L_inv, nu, Pxy))

    def _condition(self, Pxy, Pyy, r_diag, P_pred):
        """The posterior covariance in a form that is positive definite by construction (the
        accelerometer's update and the GPS's, whose Pxy and Pyy are columns and a block of P-).

        The Cholesky factor of the joint covariance of (y, x), measurement first,
        ``[[Pyy + R, Pxy^T], [Pxy, P-]] = L L^T`` with ``L = [[L11, 0], [L21, L22]]``, holds the gain and
        the posterior at once: ``L21 = Pxy L11^-T`` (Kh, so ``K nu = Kh L11^-1 nu``) and
        ``L22 L22^T = P- - Pxy Pyy^-1 Pxy^T``, the Schur complement, which is ``P- - K Pyy K^T``
        (paper-notes item 4). Where the factorisation succeeds every pivot of L22 is positive: L22 is
        the lower Cholesky factor of a positive-definite posterior, and the next interval draws its sigma
        points from it directly (it is kept, ``_sqrt_cov``, so the step still does one factorisation),
        while P+ is stored as the Gram matrix ``L22 L22^T``, whose rounding is at the posterior's scale.
        ``P- - Kh Kh^T`` rounds at the prior's scale and comes out indefinite when a sample takes out
        nearly all of a direction's variance (found only at the next interval, and repaired there).
        Where the factorisation fails, the caller refuses the sample, counted. Returns (Kh, P+), or
        (None, None) when the joint matrix is not numerically positive definite."""
        J = self._joint
        J[:3, :3] = Pyy
        J[0, 0] += r_diag[0]
        J[1, 1] += r_diag[1]
        J[2, 2] += r_diag[2]
        J[3:, :3] = Pxy
        J[3:, 3:] = P_pred
        L = cholesky_lower(J)
        if L is None:
            return None, None
        L22 = np.array(L[3:, 3:])  # contiguous: L22 @ L22.T is then one exactly symmetric product
        P_post = L22 @ L22.T
        self._factor_of, self._factor = P_post, L22
        return L[3:, :3], P_post

    def _add_thrust_error(self, C: np.ndarray, var_n2: float, rot: np.ndarray, dt: float) -> None:
        """The held thrust's error delta (variance ``var_n2``) in the joint covariance of (x_k+1, y_k):
        ``C += var c c^T``, with ``c = d(x_k+1, y_k)/d delta`` linearised at the mean. The same delta
        moves the predicted sample, ``y = (... - (f + delta) e3) / m``, and the acceleration over the
        interval, ``a = ... - R e3 delta / m`` (nav_models), so the accelerometer still carries the
        velocity while it says nothing of what the thrust and the body-z drag share (the vertical
        wind); docs/estimator.md "The thrust between motor reports"."""
        n = self.layout.dof
        c = self._thrust_column  # scaled by sqrt(var): C += c c^T, into a kept buffer
        sd = math.sqrt(var_n2)
        self.process.thrust_column(rot, dt, sd, out=c[3:n])
        self.accel_model.thrust_column(sd, out=c[n:])
        np.multiply.outer(c, c, out=self._thrust_outer)
        C += self._thrust_outer

    def _finish(self, vec, rot, P_filter, t_k, P_k, S, Z, update=None) -> None:
        """New mean from its flat parts and the covariance (filter order, symmetric by construction);
        the smoother's record first, when one is kept."""
        if self.record_history:
            self._record(t_k, P_k, S, Z, vec, rot, P_filter, update)
        self._set_mean_flat(vec, rot)
        self._P = P_filter

    def _record(self, t_k, P_k, S, Z, vec, rot, P_next, update) -> None:
        """What the smoother needs of the interval, in tangent order.

        With dx_i the sigma deviations of x_k (columns of S, plus and minus) and Z those of
        (x_k+1, y_k): ``Cov(x_k, x_k+1) = sum W_i dx_i Z_i^T``. Conditioning on y_k (gain K_y =
        Cov(x_k, y) Pyy^-1) gives x_k|k = x_k (+) K_y nu, ``P_k|k = P_k - K_y Cov(y, x_k)`` and
        ``C = Cov(x_k, x_k+1) - K_y Cov(y, x_k+1)``; the RTS gain is ``G = C P_k+1^-1``.
        """
        n = self.layout.dof
        w = self.weights
        space = self.space
        dx = np.zeros((2 * n + 1, n))
        dx[1 : n + 1] = S.T
        dx[n + 1 :] = -S.T
        cross = (dx.T * w.cov) @ Z
        C = cross[:, :n]
        P_filt = P_k.copy()  # P_k is the interval's prior, not modified since
        corr = np.zeros(n)  # filter order
        if update is not None:
            Pyy_inv, nu, Pxy = update
            K_y = cross[:, n:] @ Pyy_inv
            corr = K_y @ nu
            P_filt -= K_y @ cross[:, n:].T
            C = C - K_y @ Pxy.T
        G = np.linalg.solve(P_next.T, C.T).T
        vec_f, rot_f = space.retract(self._vec, self._rot, corr)
        self.history.append(StepRecord(t_k, vec_f, rot_f, P_filt, vec.copy(), rot.copy(), P_next, G))

    def _gps_update(self, fix: GpsMeasurement) -> None:
        self._last_gps = fix
        self._recent_fixes.append(fix)
        nu = np.asarray(fix.pos_ned_m, float) - self._vec[self._v_pos]
        R = self.R_gps
        if fix.pos_std_m is not None:
            # the receiver's own accuracy where it is worse than the configured noise (as PX4 EKF2 takes
            # max(hacc, EKF2_GPS_P_NOISE)): a degraded fix weighs less instead of being gated out
            h, v = fix.pos_std_m
            if h * h > R[0, 0] or v * v > R[2, 2]:
                R = np.diag([max(h * h, R[0, 0])] * 2 + [max(v * v, R[2, 2])])
        outcome, nis = self._linear_update(self._i_pos, nu, (R[0, 0], R[1, 1], R[2, 2]), "gps")
        if outcome == "singular":
            self.reset("covariance")
            return
        self.gps_innovations.append((fix.t_s, nu, nis, nis <= self.gate_gps))
        if outcome == "gated":
            self._gps_rejections_in_row += 1
            if self._gps_rejections_in_row >= self.config.divergence_gps_rejections:
                self.reset("divergence")
            return
        self._gps_rejections_in_row = 0
        if outcome == "fused":
            self._last_gps_fused_s = self.t_s
            self._gps_velocity_update(fix)

    def _gps_velocity_update(self, fix: GpsMeasurement) -> None:
        """The receiver's horizontal velocity (GPS_RAW_INT vel and cog: Doppler, not the position's
        difference), ``v_gps = v + n_v`` on N and E with the configured 1-sigma (0: not fused), as PX4 EKF2
        fuses the receiver's velocity beside its position. GPS_RAW_INT has no vertical velocity: the
        vertical row has a zero innovation and a variance of VELOCITY_UNSEEN_VAR, which carries no
        information (a 3-row update keeps the one factor-form update of the other aids)."""
        sd = self.config.noise.gps_vel_noise_mps
        vel = fix.vel_ned_mps
        if not sd > 0.0 or vel is None or not (math.isfinite(vel[0]) and math.isfinite(vel[1])):
            return
        v = self._vec[self._v_vel]
        nu = np.array([vel[0] - v[0], vel[1] - v[1], 0.0])
        r = sd * sd
        self._linear_update(self._i_vel, nu, (r, r, VELOCITY_UNSEEN_VAR), "gps_velocity")

    def _velocity_update(self, meas: VelocityMeasurement) -> None:
        """The autopilot's velocity, ``v_ap = v + n_v``, with the configured 1-sigma s (aided mode only).

        Its error is the autopilot's own estimate's, of the same GPS: first-order Gauss-Markov with the
        configured correlation time tau rather than white. Over a stretch T >> tau such an error averages
        down as 2 tau s^2 / T, as T / (2 tau) independent samples would, so a sample dt after the last is
        fused with ``s^2 max(1, 2 tau / dt)`` (project model, docs/estimator.md "Aided velocity"; issue 24:
        a 3 s-correlated 0.2 m/s error fused white at 50 Hz doubled the vertical RMSE)."""
        noise = self.config.noise
        nu = np.asarray(meas.vel_ned_mps, float) - self._vec[self._v_vel]
        r = noise.autopilot_velocity_noise_mps ** 2
        tau = noise.autopilot_velocity_correlation_s
        if tau > 0.0:
            dt = meas.t_s - self._last_velocity_t_s
            if dt > 0.0:
                r *= max(1.0, 2.0 * tau / dt)
            self._last_velocity_t_s = meas.t_s
        outcome, _ = self._linear_update(self._i_vel, nu, (r, r, r), "velocity")
        if outcome == "fused":
            self.counters["velocity_fused"] += 1

    def _attitude_update(self, meas: AttitudeMeasurement) -> None:
        """The autopilot's attitude, ``R_ap = R exp(n_R)`` with ``n_R ~ N(0, s^2 I)`` (body frame, the
        configured 1-sigma s; project model for 10 Hz streams, docs/estimator.md): with the right-
        perturbation retraction ``R exp(dtheta)`` (nav_state), the measurement is linear in the attitude
        block, ``log(R^T R_ap) = dtheta + n_R``, so it takes the exact linear update of the other aids."""
        nu = so3.log(self._rot.T @ so3.from_quaternion_wxyz(meas.quat_wxyz))
        r = self.config.noise.autopilot_attitude_noise_rad ** 2
        self._linear_update(slice(0, 3), nu, (r, r, r), "attitude")

    def _linear_update(self, i: slice, nu: np.ndarray, r_diag: tuple[float, float, float], kind: str):
        """A measurement of one Euclidean block, ``y = x[i] + n`` with ``n ~ N(0, diag(r_diag))`` and the
        innovation ``nu``: the exact Kalman update, in the factor form (``_condition``), behind the
        chi-square gate. Counted by ``kind``: ``{kind}_gate``, ``{kind}_update_not_pd``, and
        ``covariance_repair`` (Pyy + R not positive definite) or ``nonfinite_state``, after which a non-finite
        correction resets the filter. Returns (outcome, NIS): "fused", "gated", "not_pd", "nonfinite" (the
        filter was reset) or "singular" (the caller decides)."""
        P = self._P
        L_inv = cholesky_inverse3(P[i, i], *r_diag)
        if L_inv is None:
            self.counters["covariance_repair"] += 1
            return "singular", math.nan
        z = L_inv @ nu
        nis = float(z @ z)
        self.last_nis[kind] = nis
        if not nis <= self.gate_gps:  # also catches NaN
            self.counters[f"{kind}_gate"] += 1
            return "gated", nis
        Kh, Pn = self._condition(P[:, i], P[i, i], r_diag, P)
        if Kh is None:
            self.counters[f"{kind}_update_not_pd"] += 1
            return "not_pd", nis
        correction = Kh @ z  # filter order: [dtheta, Euclidean parts]
        if not math.isfinite(float(correction @ correction) + float(Pn.trace())):
            self.counters["nonfinite_state"] += 1
            self.reset("nonfinite")
            return "nonfinite", nis
        self._set_mean_flat(*self.space.retract(self._vec, self._rot, correction))
        self._P = Pn
        return "fused", nis

    # ------------------------------------------------------------------ smoothing
    def smooth(self) -> list[tuple[float, NavState, np.ndarray]]:
        """Fixed-interval RTS smoothing of the recorded history (needs record_history=True).

        ``x_s,k = x_k|k (+) G_k (x_s,k+1 (-) x_k+1|k)``, ``P_s,k = P_k|k + G_k (P_s,k+1 - P_k+1|k) G_k^T``.
        """
        out = [(self.t_s, self.mean.copy(), self.cov.copy())]
        out.extend((rec.t_s, *self._as_state(vec, rot, Ps)) for rec, vec, rot, Ps in self._backward())
        out.reverse()
        return out

    def smoothed_means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The smoothed means of ``smooth`` without their covariances (the mean's recursion does not need them),
        oldest first, the present last: times (K,), the Euclidean parts (K, dof - 3) in NavState.vector()
        order, and the rotations (K, 3, 3)."""
        k = len(self.history)
        times, vecs, rots = np.empty(k + 1), np.empty((k + 1, self._vec.shape[0])), np.empty((k + 1, 3, 3))
        times[k], vecs[k], rots[k] = self.t_s, self._vec, self._rot
        for rec, vec, rot, _ in self._backward(with_cov=False):
            k -= 1
            times[k], vecs[k], rots[k] = rec.t_s, vec, rot
        return times, vecs, rots

    def smooth_until(self, t_cut_s: float) -> list[tuple[float, NavState, np.ndarray]]:
        """The smoothed estimates of the recorded steps before ``t_cut_s``, from a backward pass that
        starts at the filter's present; those steps' records are then dropped. Called every window on a
        long log, it bounds the history kept, and every step it returns had at least ``t_s - t_cut_s`` of
        future data in it (the fixed-interval smoother over a window and a lag, docs/review.md)."""
        out = [(rec.t_s, *self._as_state(vec, rot, Ps)) for rec, vec, rot, Ps in self._backward()
               if rec.t_s < t_cut_s]
        out.reverse()
        self.history = [rec for rec in self.history if rec.t_s >= t_cut_s]
        return out

    def _as_state(self, vec: np.ndarray, rot: np.ndarray, P: np.ndarray) -> tuple[NavState, np.ndarray]:
        return self.space.unflatten(vec, rot, self._template), self.space.cov_to_tangent(P)

    def _backward(self, with_cov: bool = True):
        """(record, smoothed mean's Euclidean parts and rotation, smoothed covariance in filter order or None)
        from the newest record back (RTS, as in smooth), on the flat means (NavStateSpace)."""
        if not self.record_history:
            raise RuntimeError("smoothing needs a filter built with record_history=True")
        space = self.space
        vec, rot, Ps = self._vec, self._rot, self._P
        for rec in reversed(self.history):
            delta = space.local(vec, rot, rec.vec_pred, rec.rot_pred)
            vec, rot = space.retract(rec.vec, rec.rot, rec.gain @ delta)
            if with_cov:
                Ps = rec.cov + rec.gain @ (Ps - rec.cov_pred) @ rec.gain.T
                Ps = 0.5 * (Ps + Ps.T)
            yield rec, vec, rot, Ps if with_cov else None
