"""The flight's estimator and its lifecycle: when it starts (from a fresh GPS fix, with the autopilot's
attitude), what it is fed (every IMU sample with the thrust of the last motor report and that report's
age, every fix), when it restarts (an IMU gap, a vehicle reboot), and when its wind is vouched for.
The measurements arrive here in vehicle-clock order (service.reorder)."""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.estimation.model_error import ModelErrorSigma, horizontal_priors  # noqa: E402
from companion.estimation.ukf import WindUKF, fix_slope  # noqa: E402
from companion.estimation.validity import ValidityConfig, WindJudge  # noqa: E402
from companion.model import so3  # noqa: E402
from companion.model.geo import GeoReference  # noqa: E402
from companion.model.measurements import (  # noqa: E402
    AttitudeMeasurement,
    FlightStateReport,
    GpsMeasurement,
    ImuMeasurement,
    MotorMeasurement,
    VelocityMeasurement,
)
from companion.model.state import RigidBodyState  # noqa: E402
from companion.service.config import ServiceConfig, vertical_observability  # noqa: E402
from companion.service.phase import TAKEOFF_CLIMB_M, FlightPhase  # noqa: E402
from companion.service.records import FlightRecorder  # noqa: E402

# The estimate is not vouched for when the motor outputs are this old in vehicle time: the thrust is
# held, and a held thrust is soon wrong.
MOTOR_STALE_S = 0.5
# An IMU gap longer than this (vehicle time) restarts the estimator: one prediction over it would be
# meaningless (the link was gone, or the vehicle's clock jumped ahead).
MAX_IMU_GAP_S = 0.5
START_FIX_AGE_S = 0.5  # the estimator starts only from a GPS fix this recent
THRUST_SCALE_SAMPLES = 100  # the newest IMU samples (0.5 s at 200 Hz) the starting thrust scale comes from
STATUS_NAMES = {mavlink.MAV_STATE_STANDBY: "STANDBY", mavlink.MAV_STATE_ACTIVE: "ACTIVE",
                mavlink.MAV_STATE_CRITICAL: "CRITICAL"}


CLIMB_FIT_S = 1.0  # the start's vertical velocity: the slope of the fixes of this last second


def climb_rate_down_mps(fixes: list[tuple[float, float]], t_s: float) -> float:
    """The vertical velocity (down, m/s) at the estimator's start: the least-squares slope of the fixes'
    heights (t_s, down_m) of the last CLIMB_FIT_S, at least three over 0.3 s; 0 where there are not. A
    take-off is detected after a metre of climb: started at v_z = 0 mid-climb, the filter read the climb's
    deceleration as a vertical wind (issue 24)."""
    recent = [(t, d) for t, d in fixes if t_s - CLIMB_FIT_S <= t <= t_s + 1e-9]
    slope = fix_slope(np.array([r[0] for r in recent]), np.array([[r[1]] for r in recent], float).reshape(-1, 1))
    return float(slope[0][0]) if slope is not None else 0.0


class FlightEstimator:
    def __init__(self, config: ServiceConfig, recorder: FlightRecorder, event: Callable[[str, int], None],
                 imu_fresh: Callable[[], bool], origin: Callable[[], GeoReference | None],
                 record_history: bool = False, imu_bias_corrected: Callable[[], bool] = lambda: True):
        """``imu_fresh()``: the IMU is still arriving on the wall clock (always true in a replay);
        ``origin()``: the NED origin, once the link has one. ``record_history``: the estimators keep
        what the smoother needs (replay --smooth). ``imu_bias_corrected()``: the IMU read now has the
        autopilot's bias taken out (with ``estimate_accel_bias = "auto"``, the filter estimates it where not)."""
        self.cfg = config
        self.recorder = recorder
        self._event = event
        self._imu_fresh = imu_fresh
        self._origin = origin
        self._imu_bias_corrected = imu_bias_corrected
        self.record_history = record_history
        self.estimator: WindUKF | None = None
        self.judge: WindJudge | None = None  # the validity of the running estimator's wind (estimation.validity)
        self.model_error: ModelErrorSigma | None = None  # what the filter's covariance leaves out (model_error)
        self.reported_wind_cov: list[float] | None = None  # the running estimator's, as reported (row-major)
        self.finished_estimators: list[WindUKF] = []  # replaced after a gap or a vehicle reboot
        self.status = mavlink.MAV_STATE_STANDBY
        self.step_us: deque[float] = deque(maxlen=20000)
        self.latency_us: deque[float] = deque(maxlen=20000)
        self._held_thrust_n = config.airframe.hover_thrust_n
        self._start_thrust_scale = 1.0  # the running estimator's thrust scale at its start (service.phase)
        self._last_motor_t_s = -math.inf
        self._attitude: np.ndarray | None = None
        self._last_fix: GpsMeasurement | None = None
        self._recent_fixes: deque[tuple[float, float]] = deque(maxlen=64)  # (t_s, down_m): the start's climb rate
        self._inputs_were_fresh = True  # at the last IMU step: a change is said (_say_inputs)
        self._resets_said = 0  # of the running estimator's resets, how many have been told
        self._reset_reasons: dict[str, int] = {}
        self.phase = FlightPhase(config.airframe.mass_kg * config.airframe.gravity_mps2, config.airframe.mass_kg)
        # the last samples (about 1 s) and the thrust held with each: the vibration and the thrust scale
        # an estimator starts from
        self._recent: deque[tuple[np.ndarray, float]] = deque(maxlen=400)

    # ------------------------------------------------------------------ inputs, in vehicle-clock order
    def process(self, item, arrival_ns: int, t_ns: int) -> None:
        """One measurement; ``arrival_ns`` (perf counter) for the latency, ``t_ns`` the log time."""
        kind = type(item)
        if kind is ImuMeasurement:
            self._imu(item, arrival_ns, t_ns)
        elif kind is MotorMeasurement:
            self._held_thrust_n = item.thrust_n
            self._last_motor_t_s = item.t_s
            self.recorder.motors(t_ns, item)
            # the touchdown test's scale is measured apart from the running filter (service.phase)
            self._phase_change(self.phase.thrust(item.thrust_n, item.t_s, self._start_thrust_scale), item.t_s)
        elif kind is GpsMeasurement:
            self._last_fix = item
            self._recent_fixes.append((item.t_s, float(item.pos_ned_m[2])))
            self.recorder.gps(t_ns, item, self._origin())
            if self.estimator is not None:
                self.estimator.update(item)
                self._say_resets(self.estimator)
            self._phase_change(self.phase.gps(float(item.pos_ned_m[2]), item.t_s), item.t_s)
        elif kind is AttitudeMeasurement:
            self._attitude = item.quat_wxyz
            if self.estimator is not None and self.cfg.estimator.autopilot_attitude_noise_rad > 0.0:
                self.estimator.update(item)
        elif kind is VelocityMeasurement:
            if self.estimator is not None and self.cfg.estimator.autopilot_velocity_noise_mps > 0.0:
                self.estimator.update(item)
        elif kind is FlightStateReport:
            self._phase_change(self.phase.report(item.armed, item.landed_state), item.t_s)

    def _phase_change(self, new: str | None, t_s: float) -> None:
        """Take-off starts the wind estimate (at the next IMU sample with a fresh fix); a landing or a
        disarm ends it. Each change is an event."""
        if new is None:
            return
        if new == FlightPhase.IN_AIR:
            if self.phase.joined_armed and self.phase.climb_m() < TAKEOFF_CLIMB_M:
                how = (f"joined in flight at t={t_s:.2f} s (armed from the first HEARTBEAT, the rotors carrying "
                       f"{self.phase.load_fraction:.0%} of the weight)")
            else:
                how = f"take-off at t={t_s:.2f} s ({self.phase.climb_m():.1f} m above the arming point)"
            self._event(f"{how}: the wind estimate starts", mavlink.MAV_SEVERITY_INFO)
            return
        ended = self.estimator is not None
        if ended:
            self._stop()
        why = ""
        if self.phase.touchdown:
            ground = self.phase.reaction_fraction
            why = (f" (the rotors carry {self.phase.load_fraction:.0%} of the weight"
                   + (f", the ground {ground:.0%})" if math.isfinite(ground) else ")"))
        self._event(f"{new} at t={t_s:.2f} s{why}: no wind while on the ground"
                    + ("; the wind estimate ends" if ended else ""), mavlink.MAV_SEVERITY_INFO)

    def _imu(self, item: ImuMeasurement, arrival_ns: int, t_ns: int) -> None:
        self.recorder.imu(t_ns, item)
        self._recent.append((item.accel_body_mps2, self._held_thrust_n))
        self._phase_change(self.phase.imu(item.t_s, float(item.accel_body_mps2[2]), self._held_thrust_n), item.t_s)
        est = self.estimator
        if est is not None and item.t_s - est.t_s > MAX_IMU_GAP_S + est.config.fusion_horizon_s:
            self._stop()
            self._event(f"IMU gap of {item.t_s - est.t_s:.1f} s: estimator restarts at the next GPS fix",
                        mavlink.MAV_SEVERITY_WARNING)
            est = None
        if est is None:
            if self.phase.in_air:
                self._maybe_start(item.t_s)
            return
        t0 = time.perf_counter_ns()
        est.hold_thrust(self._held_thrust_n, thrust_age_s=item.t_s - self._last_motor_t_s)
        est.update(item)
        t1 = time.perf_counter_ns()
        step_us = (t1 - t0) / 1e3
        self.step_us.append(step_us)
        self.latency_us.append((t1 - arrival_ns) / 1e3)
        self._say_resets(est)
        wind, cov, filter_valid, filter_vertical = est.wind_now()
        # the drag law's and the accelerometer offset's uncertainty, which the filter's covariance leaves out
        vn, ve = est.horizontal_velocity_ned()
        cov = self.model_error.widen(cov, vn - wind[0], ve - wind[1])
        sd_h = math.sqrt(max(cov[0] + cov[4], 0.0))
        too_wide = filter_valid and sd_h > est.config.wind_valid_max_std_mps
        now = (wind, cov, filter_valid and not too_wide, filter_vertical)
        self.reported_wind_cov = cov
        judge = self.judge
        aided = (est.counters.get("velocity_fused", 0), est.counters.get("velocity_gate", 0)) \
            if self.cfg.estimator.autopilot_velocity_noise_mps > 0.0 else None
        why = (f"the drag law's and the accelerometer offset's uncertainty make the wind's 1-sigma {sd_h:.1f} m/s "
               f"(limit {est.config.wind_valid_max_std_mps:g}): {self._model_error_advice()}") if too_wide else ""
        valid, vertical = judge.step(est.t_s, wind, est.last_nis.get("accel", math.nan), est.heading_rad(),
                                     now[2], filter_vertical, aided, est.gps_rejections_in_row, why, (vn, ve),
                                     est.last_nis.get("gps", math.nan))
        if judge.changes:
            self._say_validity(judge)
        fresh = self._inputs_fresh(est)
        if fresh != self._inputs_were_fresh and valid:
            self._say_inputs(est, fresh)
        self._inputs_were_fresh = fresh
        trusted = valid and fresh
        self.recorder.estimate(t_ns, est, trusted, step_us, trusted and vertical, now)

    def _say_inputs(self, est: WindUKF, fresh: bool) -> None:
        """A loss of the wind to a stale input, and its return, is an event like the judge's (issue 37, point 7)."""
        if fresh:
            self._event(f"the inputs are fresh again at t={est.t_s:.2f} s: the wind is vouched for",
                        mavlink.MAV_SEVERITY_INFO)
            return
        age = est.t_s - self._last_motor_t_s
        why = (f"the motor outputs are {age:.1f} s old (over {MOTOR_STALE_S:g} s: the thrust is held)"
               if age > MOTOR_STALE_S else "the IMU has stopped arriving")
        self._event(f"the wind is not valid: {why}, at t={est.t_s:.2f} s", mavlink.MAV_SEVERITY_WARNING)

    def _say_validity(self, judge: WindJudge) -> None:
        """Every loss and return of validity is an event, with its reason (STATUSTEXT)."""
        for t_s, text, loss in judge.changes:
            self._event(f"{text} at t={t_s:.2f} s", mavlink.MAV_SEVERITY_WARNING if loss else mavlink.MAV_SEVERITY_INFO)
        judge.changes.clear()

    def _model_error_advice(self) -> str:
        """What would narrow the model's error: the calibration of what is a prior."""
        names = {"drag_xy": "the horizontal drag", "accel_offset": "the accelerometer offset"}
        missing = [names[p] for p in horizontal_priors(self.cfg.airframe)]
        if missing:
            return f"{' and '.join(missing)} not calibrated on this vehicle (companion calibrate)"
        return "at this airspeed even the calibrated drag law leaves that much"

    def _validity_config(self) -> ValidityConfig:
        observable, why = vertical_observability(self.cfg, self.estimator.config.estimate_accel_bias)
        est = self.cfg.estimator
        # the NIS tests the model only where R does not come from the innovations (estimation.validity); the
        # config refuses the innovations as R's source, so this holds for every config the service runs
        nis_test = est.accel_noise_source == "vibration" or est.accel_noise_max_mps2 <= est.accel_noise_mps2
        return ValidityConfig(nis_test=nis_test, vertical_observable=observable, vertical_reason=why,
                              accel_gate=self.estimator.gate_accel)

    def _say_resets(self, est: WindUKF) -> None:
        """A reset of the filter (divergence, a covariance that is not positive definite, a non-finite
        state) is an event, as the contract promises (STATUSTEXT): its wind starts again from nothing."""
        n = est.counters.get("reset", 0)  # (a Counter's missing key is a Python call)
        if n == self._resets_said:
            return
        self._resets_said = n
        if self.judge is not None:
            self.judge.filter_reset()
        counts = {k: v for k, v in est.counters.items() if k.startswith("reset_")}
        why = sorted(k[len("reset_"):] for k, v in counts.items() if v > self._reset_reasons.get(k, 0))
        self._reset_reasons = counts
        self._event(f"estimator reset ({', '.join(why) or 'unknown'}) at t={est.t_s:.2f} s: position from the "
                    f"last fix, wind forgotten; {n} reset(s) of this estimator", mavlink.MAV_SEVERITY_WARNING)

    # ------------------------------------------------------------------ lifecycle
    def _maybe_start(self, t_s: float) -> None:
        fix = self._last_fix
        if fix is None or abs(t_s - fix.t_s) > START_FIX_AGE_S:
            return  # start from a fix of now, not one from before an outage
        rot = so3.from_quaternion_wxyz(self._attitude) if self._attitude is not None else np.eye(3)
        vel = np.zeros(3)
        if fix.vel_ned_mps is not None and np.all(np.isfinite(fix.vel_ned_mps[:2])):
            vel[:2] = fix.vel_ned_mps[:2]
        vel[2] = climb_rate_down_mps(list(self._recent_fixes), t_s)
        init = RigidBodyState(np.asarray(fix.pos_ned_m, float), vel, rot, np.zeros(3))
        scale0 = self._thrust_scale_now() if self.cfg.estimator.estimate_thrust_scale else 1.0
        self._start_thrust_scale = scale0
        ukf_config = self.cfg.estimator.ukf_config(self._imu_bias_corrected())
        self.estimator = WindUKF(self.cfg.airframe, init, ukf_config,
                                 force_dist_ned_n=self.cfg.airframe.disturbance_force_ned_n, t0_s=t_s,
                                 record_history=self.record_history, thrust_scale0=scale0,
                                 accel_noise_var0=self._vibration_now())
        self.estimator.reset_hint = self._reset_hint
        self.judge = WindJudge(self._validity_config())
        self.model_error = ModelErrorSigma.of_airframe(self.cfg.airframe, ukf_config.estimate_accel_bias)
        self._resets_said, self._reset_reasons = 0, {}
        self.status = mavlink.MAV_STATE_ACTIVE
        how = "autopilot attitude" if self._attitude is not None else "LEVEL attitude (no ATTITUDE_QUATERNION yet)"
        bias = "; the accelerometer offset estimated (the IMU is not bias-corrected)" \
            if ukf_config.estimate_accel_bias and self.cfg.estimator.estimate_accel_bias == "auto" else ""
        self._event(f"estimator started at t={t_s:.2f} s from the GPS fix and {how}{bias}", mavlink.MAV_SEVERITY_INFO)
        if not self.judge.cfg.vertical_observable:
            self._event(f"the vertical wind will not be claimed: {self.judge.cfg.vertical_reason}",
                        mavlink.MAV_SEVERITY_INFO)

    def _thrust_scale_now(self) -> float:
        """The thrust scale the last THRUST_SCALE_SAMPLES samples imply, ``k = m mean(-a_z) / mean(f)``
        (the body-z specific force is ``-k f / m`` plus a drag that is small at take-off; project model),
        within [0.5, 2]: a motor model off by 40% (the real PX4 logs' thrust at hover reads 1.2-1.4 times
        the weight) would otherwise be taken for a vertical wind of 30 m/s until the slow scale state has
        learnt it. Only the newest samples: the take-off is detected after a climb of about a metre, and
        older ones are of the ground, where it carries the weight and the ratio means nothing (from those,
        the SITL's estimator started at twice the thrust and diverged at once)."""
        recent = list(self._recent)[-THRUST_SCALE_SAMPLES:]
        if len(recent) < THRUST_SCALE_SAMPLES // 2:
            return 1.0
        f = float(np.mean([thrust for _, thrust in recent]))
        if not f > 0.0:
            return 1.0
        az = float(np.mean([accel[2] for accel, _ in recent]))
        return float(np.clip(self.cfg.airframe.mass_kg * -az / f, 0.5, 2.0))

    def _reset_hint(self) -> dict:
        """What a filter reset restarts from besides the GPS (WindUKF.reset): the autopilot's attitude, and
        the thrust scale the newest samples imply, never the diverged filter's."""
        hint = {}
        if self._attitude is not None:
            hint["rot_body_to_ned"] = so3.from_quaternion_wxyz(self._attitude)
        if self.cfg.estimator.estimate_thrust_scale:
            hint["thrust_scale"] = self._thrust_scale_now()
        return hint

    def _vibration_now(self) -> list[float] | None:
        """The accelerometer's variance per body axis over the last samples (about 1 s at 200 Hz, about
        their mean): what the adapted noise starts from. Started from its floor (the paper's 0.097) on a
        vehicle that vibrates at 2 m/s^2, the filter would believe its first seconds of samples twenty
        times too much and lock onto a wrong vertical wind before the noise has grown."""
        if len(self._recent) < 50:
            return None
        return np.var([accel for accel, _ in self._recent], axis=0).tolist()

    def _stop(self) -> None:
        self.finished_estimators.append(self.estimator)
        self.estimator = None
        self.reported_wind_cov = None

    def on_reboot(self) -> None:
        """The vehicle rebooted: the estimator stops (it restarts at the next fix of the new boot), and
        the old boot's motor report is of unknown age now."""
        self._last_motor_t_s = -math.inf
        if self.estimator is not None:
            self._stop()
            self.status = mavlink.MAV_STATE_CRITICAL

    # ------------------------------------------------------------------ health
    def wind_trusted(self) -> bool:
        """The judge vouches for the wind (estimation.validity: the filter's own flag, the accelerometer's
        consistency, no heading-locked part) and the inputs are fresh: motor outputs
        within MOTOR_STALE_S of vehicle time and, live, IMU samples within the supervisor's wall-clock
        limit (service.supervision.IMU_STALE_WALL_S)."""
        est = self.estimator
        return est is not None and self.judge.valid and self._inputs_fresh(est)

    def _inputs_fresh(self, est: WindUKF) -> bool:
        return est.t_s - self._last_motor_t_s <= MOTOR_STALE_S and self._imu_fresh()

    def vertical_trusted(self) -> bool:
        """The vertical wind is vouched for too (the judge: observable with this configuration, and the filter's
        vertical 1-sigma under its limit); else WIND_COV's wind_z is NaN."""
        est = self.estimator
        return est is not None and self.judge.vertical_valid and self._inputs_fresh(est)

    def update_status(self) -> int:
        """MAV_STATE for the HEARTBEAT: ACTIVE while the wind is trusted, CRITICAL while it is not (or after
        the estimator stopped on a reboot), STANDBY before it ever started."""
        if self.estimator is None:
            if self.status != mavlink.MAV_STATE_CRITICAL:
                self.status = mavlink.MAV_STATE_STANDBY
        else:
            self.status = mavlink.MAV_STATE_ACTIVE if self.wind_trusted() else mavlink.MAV_STATE_CRITICAL
        return self.status
