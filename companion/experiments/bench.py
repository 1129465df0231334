"""``companion bench``: time one 200 Hz step of each estimator on the same recorded flight.

A step is what runs at every IMU sample: the prediction and the IMU update. The GPS update is timed
on its own. filterpy's ``UnscentedKalmanFilter`` runs the production filter's model in the same run:
a 15-state vector with the attitude as a rotation vector, calling the same model equations (from
companion.estimation.nav_models) once per sigma point, which is how filterpy works. The ratio of the
medians is the speed-up of pushing all sigma points through as one array.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

from companion.estimation.nav_models import AccelerometerModel, NavProcessModel
from companion.estimation.nav_state import NavLayout
from companion.estimation.paper_ekf import PaperEKF
from companion.estimation.paper_ukf import PaperUKF
from companion.estimation.ukf import UkfConfig, WindUKF
from companion.model import so3
from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState


def _percentiles(t_us: list[float]) -> dict:
    a = np.asarray(t_us)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "samples": int(a.size)}


def _time_estimator(est, rec, thrust_from_pwm: bool = False) -> dict:
    step, gps = [], []
    gps_by_step = {}
    for i, t in enumerate(rec.gps_t_arrival_s):
        gps_by_step.setdefault(int(round(t / rec.dt_s)), []).append(i)
    for k in range(len(rec.imu_accel)):
        imu = ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k])
        t0 = time.perf_counter_ns()
        est.set_inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
        est.update(imu)
        step.append((time.perf_counter_ns() - t0) / 1e3)
        for i in gps_by_step.get(k + 1, ()):
            fix = GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i], rec.gps_vel_ned[i])
            t0 = time.perf_counter_ns()
            est.update(fix)
            gps.append((time.perf_counter_ns() - t0) / 1e3)
    warm = 50  # first calls pay for caches and lazy imports
    return {"step_us": _percentiles(step[warm:]), "gps_update_us": _percentiles(gps[5:])}


class FilterpyWindUKF:
    """The production model in filterpy's vector-space UKF (attitude as a rotation vector)."""

    def __init__(self, airframe, initial: RigidBodyState, config: UkfConfig, force_dist_ned_n):
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

        self.layout = NavLayout(wind_rate=True)
        self.process = NavProcessModel(airframe, self.layout, config.wind, config.noise)
        self.accel = AccelerometerModel(airframe, self.layout, config.noise)
        self.process.set_force_disturbance(force_dist_ned_n)
        self.accel.set_force_disturbance(force_dist_ned_n)
        points = MerweScaledSigmaPoints(15, alpha=config.alpha, beta=config.beta, kappa=config.kappa)
        self.kf = UnscentedKalmanFilter(15, 3, 0.005, self._hx, self._fx, points)
        x = np.zeros(15)
        x[0:3], x[3:6], x[6:9] = initial.pos_ned, initial.vel_ned, so3.log(initial.rot_body_to_ned)
        self.kf.x = x
        ref = WindUKF(airframe, initial, config)
        self.kf.P = ref.cov.copy()
        self.kf.R = self.accel.R
        self._gyro = np.zeros(3)
        self._thrust = airframe.mass_kg * airframe.gravity_mps2
        self.R_gps = ref.R_gps
        self._last_gyro = None

    @staticmethod
    def _split(x):
        # filterpy order [x, v, theta, w, w_dot] -> the model's vector [x, v, w, w_dot] and R
        return np.concatenate([x[0:6], x[9:15]])[None, :], so3.exp(x[6:9])[None, :, :]

    def _fx(self, x, dt):
        X, R = self._split(x)
        Xn, Rn, _ = self.process.propagate(X, R, self._thrust, self._gyro, dt)
        return np.concatenate([Xn[0, 0:6], so3.log(Rn[0]), Xn[0, 6:12]])

    def _hx(self, x):
        X, R = self._split(x)
        return self.accel.predict(X, R, self._thrust)[0]

    def set_inputs(self, thrust_n, moment, dt):
        self._thrust = float(thrust_n)
        self._dt = dt

    def update(self, m):
        if isinstance(m, ImuMeasurement):
            gyro = m.gyro_body_rps if self._last_gyro is None else 0.5 * (m.gyro_body_rps + self._last_gyro)
            self._last_gyro = m.gyro_body_rps
            self._gyro = gyro
            self.kf.Q = self.process.noise_covariance(self._dt)
            self.kf.predict(dt=self._dt)
            self.kf.update(m.accel_body_mps2)
        else:
            H = np.zeros((3, 15))
            H[:, 0:3] = np.eye(3)
            S = H @ self.kf.P @ H.T + self.R_gps
            K = self.kf.P @ H.T @ np.linalg.inv(S)
            self.kf.x = self.kf.x + K @ (m.pos_ned_m - self.kf.x[0:3])
            self.kf.P = self.kf.P - K @ S @ K.T


def run_bench(duration_s: float = 15.0, seed: int = 0, with_filterpy: bool = True) -> dict:
    from sitl_stub.scenario import load_scenario
    from sitl_stub.simulation import fly

    sc = load_scenario("case3").copy(duration_s=duration_s)
    rec = fly(sc, seed)
    x0 = RigidBodyState.from_array(rec.state[0])
    d1, d2 = sc.force_dist_ned_n, sc.torque_dist_body_nm
    out = {
        "ukf": _time_estimator(WindUKF(sc.airframe, x0, UkfConfig(), force_dist_ned_n=d1), rec),
        "ukf-numpy": _time_estimator(WindUKF(sc.airframe, x0, UkfConfig(compiled=False), force_dist_ned_n=d1), rec),
        "paper-ukf": _time_estimator(PaperUKF(sc.airframe, x0, force_dist_ned_n=d1, torque_dist_body_nm=d2), rec),
        "paper-ekf": _time_estimator(PaperEKF(sc.airframe, x0, force_dist_ned_n=d1, torque_dist_body_nm=d2), rec),
    }
    if with_filterpy:
        fp = FilterpyWindUKF(sc.airframe, x0, UkfConfig(), d1)
        out["filterpy-ukf"] = _time_estimator(fp, rec)
        out["speedup_vs_filterpy"] = out["filterpy-ukf"]["step_us"]["median"] / out["ukf"]["step_us"]["median"]
    from companion.estimation.ukf_kernel_api import KERNEL

    out["ukf_kernel"] = KERNEL.describe()
    out["machine"] = {"arch": platform.machine(), "cores": os.cpu_count(), "python": platform.python_version(),
                      "numpy": np.__version__, "flight": f"case3, {duration_s:g} s, seed {seed}"}
    return out


def print_bench(res: dict) -> None:
    m = res["machine"]
    print(f"One 200 Hz step (predict + IMU update) and one GPS update, {m['flight']}; "
          f"{m['arch']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, one thread")
    print(f"  ukf's compiled IMU step: {res['ukf_kernel']}; ukf-numpy: the numpy steps it is held to (1e-9)")
    print(f"  {'estimator':14s} {'step median':>12s} {'step p99':>10s} {'GPS median':>11s} {'GPS p99':>9s}")
    for name in ("ukf", "ukf-numpy", "paper-ukf", "paper-ekf", "filterpy-ukf"):
        if name in res:
            s, g = res[name]["step_us"], res[name]["gps_update_us"]
            print(f"  {name:14s} {s['median']:9.1f} us {s['p99']:7.1f} us {g['median']:8.1f} us {g['p99']:6.1f} us")
    if "speedup_vs_filterpy" in res:
        print(f"  ukf is {res['speedup_vs_filterpy']:.1f} x faster than filterpy's UKF on the same model (medians)")
