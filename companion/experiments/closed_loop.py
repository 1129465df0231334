"""Estimator-in-the-loop flights on the bundled simulator, and the figures the paper reports.

The paper's closed loop: the geometric controller flies on the estimator's output; the estimator is
given the controller's (f, M) and the sensors at 200 Hz. The oracle instead rides along a flight
whose controller flies on truth, since it needs the true state anyway.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.estimation.interface import WindEstimator
from companion.estimation.oracle import OracleTuning, OracleWind
from companion.estimation.postfilter import DEFAULT_CUTOFF_HZ, causal_lowpass, zero_phase_lowpass
from companion.model import so3
from companion.model.measurements import GpsMeasurement, ImuMeasurement
from companion.model.state import RigidBodyState
from sitl_stub.scenario import Scenario
from sitl_stub.simulation import Simulation

EstimatorFactory = Callable[[Scenario, RigidBodyState], WindEstimator]


@dataclass
class RunResult:
    """Estimates against truth on the IMU sample times t_s[1:] of one flight."""

    t_s: np.ndarray  # (K,)
    wind_true: np.ndarray  # (K, 3)
    wind_est: np.ndarray  # (K, 3)
    wind_cov: np.ndarray  # (K, 3, 3)
    state_true: np.ndarray  # (K, 18)
    state_est: np.ndarray  # (K, 18)
    step_us: np.ndarray  # (K,) estimator compute time per 200 Hz step
    force_dist_final: np.ndarray | None = None
    torque_dist_final: np.ndarray | None = None
    smoothed: RunResult | None = None
    at_present: RunResult | None = None


def fly_with_estimator(scenario: Scenario, seed: int, make: EstimatorFactory,
                       controller_on_truth: bool = False, thrust_from: str = "command",
                       smooth: bool = False, motor_model=None) -> RunResult:
    """Fly ``scenario`` with the estimator in the loop (the controller on its output by default).

    ``thrust_from="command"``: the estimator is handed the controller's (f, M), as in the paper.
    ``"motors"``: what a companion computer sees, the last reported motor PWM through the airframe's
    motor model, held until the next report.

    ``motor_model`` is the estimator's own motor model for that mapping (default: the true one).

    An estimate that says which time it describes (``Estimate.t_s``: the production filter runs a
    fusion horizon behind the newest IMU sample) is compared with the truth at that time. The same
    run's wind extrapolated to the present (``wind_at``) goes into ``result.at_present``. With
    ``smooth`` the run also carries the fixed-interval smoothed wind in ``result.smoothed``.
    """
    sim = Simulation(scenario, seed)
    ctrl = sim.make_controller()
    est = make(scenario, sim.truth())
    motors = motor_model or scenario.airframe.motors
    K, dt = sim.n_steps, sim.dt
    est_t = np.empty(K)
    wind_now = np.empty((K, 3))
    cov_now = np.empty((K, 3, 3))
    wind_est = np.empty((K, 3))
    wind_cov = np.empty((K, 3, 3))
    state_est = np.empty((K, 18))
    step_us = np.empty(K)
    held, held_t = (scenario.airframe.hover_thrust_n, np.zeros(3)), -math.inf
    at_present = hasattr(est, "wind_at")
    for k in range(K):
        control_state = sim.truth() if controller_on_truth else est.estimate().state
        cmd = ctrl.update(control_state, sim.reference(), dt)
        samples = sim.step(cmd.thrust_n, cmd.moment_body_nm)
        if thrust_from == "motors":
            if samples.pwm_us is not None:
                f, M = motors.pwm_to_wrench(samples.pwm_us)
                held, held_t = (float(f), M), samples.t_s
            thrust, moment = held
            age = samples.t_s - held_t  # of the held report (WindEstimator.set_inputs)
        else:
            thrust, moment, age = cmd.thrust_n, cmd.moment_body_nm, 0.0
        t0 = time.perf_counter_ns()
        est.set_inputs(thrust, moment, dt, thrust_age_s=age)
        est.update(ImuMeasurement(samples.t_s, samples.accel_body_mps2, samples.gyro_body_rps))
        for t_fix, _, pos, vel in samples.gps:
            est.update(GpsMeasurement(t_fix, pos, vel))
        step_us[k] = (time.perf_counter_ns() - t0) / 1e3
        e = est.estimate()
        state_est[k] = e.state.to_array()
        wind_est[k], wind_cov[k] = e.wind_ned_mps, e.wind_cov
        est_t[k] = samples.t_s if e.t_s is None else e.t_s
        if at_present:
            wind_now[k], cov_now[k] = est.wind_at(samples.t_s), est.wind_cov_at(samples.t_s)
    rec = sim.record()
    final = est.estimate()
    idx = np.clip(np.rint(est_t / dt).astype(int), 0, K)
    result = RunResult(est_t, rec.wind_ned[idx], wind_est, wind_cov, rec.state[idx], state_est, step_us,
                       final.force_dist_ned_n, final.torque_dist_body_nm)
    if at_present:
        result.at_present = RunResult(rec.t_s[1:], rec.wind_ned[1:], wind_now, cov_now, rec.state[1:],
                                      state_est, step_us)
    if smooth:
        est.flush()
        smoothed = est.smooth()
        t_sm = np.array([s[0] for s in smoothed])
        w_sm = np.array([s[1].wind_ned for s in smoothed])
        P_sm = np.array([s[2][9:12, 9:12] for s in smoothed])
        k_sm = np.clip(np.rint(t_sm / dt).astype(int), 0, K)
        result.smoothed = RunResult(t_sm, rec.wind_ned[k_sm], w_sm, P_sm, rec.state[k_sm],
                                    np.array([np.r_[s[1].pos_ned, s[1].vel_ned, s[1].rot_body_to_ned.reshape(9),
                                                    np.zeros(3)] for s in smoothed]), result.step_us)
    return result


def fly_with_oracle(scenario: Scenario, seed: int, tuning: OracleTuning | None = None,
                    thrust_from: str = "command") -> RunResult:
    """Fly with the controller on truth; the oracle estimates the wind from the true state and the
    thrust that acts (the commanded one, or, with ``thrust_from="motors"``, the realised one)."""
    sim = Simulation(scenario, seed)
    ctrl = sim.make_controller()
    oracle = OracleWind(scenario.airframe, scenario.force_dist_ned_n, tuning)
    K, dt = sim.n_steps, sim.dt
    wind_est = np.empty((K, 3))
    wind_cov = np.empty((K, 3, 3))
    step_us = np.empty(K)
    for k in range(K):
        cmd = ctrl.update(sim.truth(), sim.reference(), dt)
        samples = sim.step(cmd.thrust_n, cmd.moment_body_nm)
        t0 = time.perf_counter_ns()
        oracle.predict(dt)
        thrust = cmd.thrust_n if thrust_from == "command" else float(sim.record_thrust_n(k))
        oracle.update(samples.accel_body_mps2, thrust, sim.truth())
        step_us[k] = (time.perf_counter_ns() - t0) / 1e3
        e = oracle.estimate()
        wind_est[k], wind_cov[k] = e.wind_ned_mps, e.wind_cov
    rec = sim.record()
    return RunResult(rec.t_s[1:], rec.wind_ned[1:], wind_est, wind_cov, rec.state[1:], rec.state[1:].copy(),
                     step_us)


# ------------------------------------------------------------------------------------- metrics


def wind_nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``e^T P^-1 e`` per sample; NaN where the estimator gives no usable covariance (all zero or non-finite)."""
    if not (np.all(np.isfinite(cov)) and np.any(cov)):
        return np.full(len(err), np.nan)
    return np.einsum("ni,ni->n", err, np.linalg.solve(cov + 1e-12 * np.eye(3), err[..., None])[..., 0])


def window_mask(t_s: np.ndarray, window_s: tuple[float, float]) -> np.ndarray:
    return (t_s >= window_s[0] - 1e-9) & (t_s <= window_s[1] + 1e-9)


def wind_error_sums(run: RunResult, window_s, cutoff_hz: float = DEFAULT_CUTOFF_HZ,
                    extra_cutoffs_hz: tuple[float, ...] = ()) -> dict:
    """Sums over the window from which pooled RMSE, std, NEES and coverage follow (so that Monte
    Carlo figures pool every sample of every seed, rather than averaging per-seed RMSEs)."""
    fs = 1.0 / float(np.median(np.diff(run.t_s)))
    m = window_mask(run.t_s, window_s)
    err = run.wind_est - run.wind_true
    filtered = zero_phase_lowpass(run.wind_est, cutoff_hz, fs) - run.wind_true
    causal = causal_lowpass(run.wind_est, cutoff_hz, fs) - run.wind_true
    var = np.diagonal(run.wind_cov, axis1=1, axis2=2)
    e, P = err[m], run.wind_cov[m]
    nees = wind_nees(e, P)
    inside = np.abs(err[m]) <= 2.0 * np.sqrt(var[m])
    return {
        "n": int(m.sum()),
        "sum_e": err[m].sum(axis=0), "sum_e2": (err[m] ** 2).sum(axis=0),
        "sum_f2": (filtered[m] ** 2).sum(axis=0), "sum_f": filtered[m].sum(axis=0),
        "sum_c2": (causal[m] ** 2).sum(axis=0),
        "sum_nees": float(np.sum(nees)), "sum_inside": inside.sum(axis=0).astype(float),
        "sens": {fc: ((zero_phase_lowpass(run.wind_est, fc, fs) - run.wind_true)[m] ** 2).sum(axis=0)
                 for fc in extra_cutoffs_hz},
    }


def state_error_sums(run: RunResult, window_s) -> dict:
    """Sums of squared and plain errors of x, v, Omega and the paper's attitude error vector."""
    m = window_mask(run.t_s, window_s)
    est, tru = run.state_est[m], run.state_true[m]
    R_e = est[:, 6:15].reshape(-1, 3, 3)
    R_t = tru[:, 6:15].reshape(-1, 3, 3)
    E = np.swapaxes(R_e, 1, 2) @ R_t
    att = 0.5 * so3.vee_batch(E - np.swapaxes(E, 1, 2))
    parts = {"x": est[:, 0:3] - tru[:, 0:3], "v": est[:, 3:6] - tru[:, 3:6],
             "Omega": est[:, 15:18] - tru[:, 15:18], "R": att}
    out = {"n": int(m.sum())}
    for k, e in parts.items():
        out[k] = (e.sum(axis=0), (e**2).sum(axis=0))
    return out


def pool_wind(sums: list[dict]) -> dict:
    """Pooled figures over runs: RMSE, error std, filtered RMSE and std, NEES, 2-sigma coverage."""
    n = sum(s["n"] for s in sums)
    tot = {k: sum(s[k] for s in sums) for k in ("sum_e", "sum_e2", "sum_f2", "sum_f", "sum_c2",
                                                 "sum_nees", "sum_inside")}
    mean_e = tot["sum_e"] / n
    mean_f = tot["sum_f"] / n
    return {
        "wind_rmse": np.sqrt(tot["sum_e2"] / n).tolist(),
        "wind_err_std": np.sqrt(np.maximum(tot["sum_e2"] / n - mean_e**2, 0.0)).tolist(),
        "wind_rmse_filtered": np.sqrt(tot["sum_f2"] / n).tolist(),
        "wind_err_std_filtered": np.sqrt(np.maximum(tot["sum_f2"] / n - mean_f**2, 0.0)).tolist(),
        "wind_rmse_causal_filtered": np.sqrt(tot["sum_c2"] / n).tolist(),
        "nees_wind": float(tot["sum_nees"] / n),
        "coverage_2sigma": (tot["sum_inside"] / n).tolist(),
    }


def pool_state(sums: list[dict]) -> dict:
    n = sum(s["n"] for s in sums)
    out = {}
    for k in ("x", "v", "Omega", "R"):
        s1 = sum(s[k][0] for s in sums)
        s2 = sum(s[k][1] for s in sums)
        out[k] = {"rmse": np.sqrt(s2 / n).tolist(),
                  "std": np.sqrt(np.maximum(s2 / n - (s1 / n) ** 2, 0.0)).tolist()}
    return out
