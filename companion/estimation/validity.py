"""The judge: whether the wind the filter gives is vouched for, from evidence the filter cannot make up.

The filter (``ukf.WindUKF``) says what it believes: its wind, its covariance, and its own settled-and-
narrow-enough flag (``wind_now``). That is the filter vouching for itself. This module reads the filter's
outputs, never its insides, as PX4 EKF2 keeps its innovation checks and health flags apart from each aid
source's fusion, and adds checks the filter's adaptation cannot satisfy by itself (and one it can, said
as such: a streak of gated accelerometer samples, the filter running on its model alone):

1. **Accelerometer consistency.** The accelerometer's NIS, averaged over ``nis_window_s``, against the
   chi-square bound of that many independent samples. It is a test only where the noise R it is computed
   with does not come from the same innovations (nav_models VibrationNoise, the service's only source; or
   a fixed R): covariance matching drives the NIS to its dof whatever the model error, so the service
   refuses a config that would adapt R from the innovations. No wind is valid until the window spans
   ``nis_min_span_s`` (before, no test was made at all: a wind was valid 6 s before its test), and a window
   not yet full is held to the bound of the samples it has (wider: a test of 3 s is made at a 3 s test's
   power, not taken for one of 10). Innovations
   are correlated over about ``NIS_CORRELATION_S``, so the window counts ``window / NIS_CORRELATION_S``
   independent samples (project model, docs/estimator.md "Validity"): the bound on the window's mean NIS
   is ``chi2_p(3 n) / n``, with n from the span the window holds until it is full.
2. **A heading-locked wind.** An offset fixed to the airframe (an accelerometer offset, a thrust axis
   tilt, a drag the model has wrong) shows as a wind that turns with the vehicle. The horizontal wind of the
   last ``heading_window_s``, sampled at 1 Hz, is fitted as ``w_ne(t) = w + w' (t - t_mid) + R_yaw(t) b``: a
   wind with its own trend (a wind that ramps over a slow turn is not an offset) and a body-fixed part b,
   least squares. The test is made only where the heading separates b from the wind: it spanned at least
   ``heading_span_rad`` (180 deg) within the window, or it turned ``heading_min_change_rad`` (90 deg) and
   came back by ``heading_reversal_rad`` (a reversal). b's covariance is the cluster-robust sandwich over
   blocks of ``heading_block_s``, at least HEADING_MIN_BLOCKS of them (the residual's own correlation within a
   block counted, turbulence that
   follows the heading over a block not taken for an offset), and b is flagged where ``|b| >
   heading_locked_max_mps`` and beyond ``HEADING_T_CRITICAL`` of its 1-sigma; a later window clears it. The
   advice follows what was measured: a b along the mean airspeed (body frame) at speed is the drag law, else
   an offset fixed to the airframe. Where the heading does not change the test cannot be made (said in
   ``/health``; only a calibration removes such an offset then).
3. **The vertical only where it is observable.** In a hover, the thrust scale, the z accelerometer offset
   and the vertical wind have one signature. The vertical is valid only where the thrust is known
   independently of the vertical wind (``vertical_observable``, decided from the configuration by the
   owner: a calibrated thrust not re-estimated in flight, a vertical drag the specific force depends
   on, no vertical prior standing in for it); otherwise it is NaN with the reason.

4. **The GPS rejected.** A fix beyond the filter's gate is a filter that no longer follows the vehicle
   (its divergence reset comes after ``divergence_gps_rejections`` in a row, about a second later): the
   wind is not vouched for from the first ``gps_rejections_max`` rejections in a row, not at the reset,
   nor while the newest fix fused had an NIS beyond ``gps_nis_probability`` (below the filter's gate: a
   filter drifting off the vehicle shows there a fix before it gates one).
   After a reset of the filter (``filter_reset``) the judge forgets its windows: they were of another
   filter's wind.

5. **The autopilot's velocity rejected** (the aided mode): every one of its samples for
   ``aided_rejected_streak_s`` beyond the filter's gate, none fused. The filter and the autopilot
   disagree on how the vehicle moves; whichever is wrong, the wind from that filter is not vouched for
   (PX4 EKF2 resets on a velocity that fails its innovation test for seconds; here the reset is the
   filter's own, and the loss is said).

Every change of validity, the vertical's too, is an event (``changes``), with its reason, for the owner
to announce. A loss
is at once; the return only after every check has passed for ``return_after_s`` (a wind on the edge of
a bound would otherwise come and go every second, and every change is a STATUSTEXT).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.estimation.chi2 import chi2_quantile

NIS_CORRELATION_S = 0.5  # s: the accelerometer innovations' correlation time taken for the window test
HEADING_SAMPLE_S = 1.0  # s: the heading test's samples
HEADING_MIN_BLOCKS = 4  # the sandwich covariance over fewer clusters is not a variance
HEADING_T_CRITICAL = 3.0  # b's size in its 1-sigma beyond which it is flagged (a few clusters: a wide bound)
DRAG_ADVICE_MIN_AIRSPEED_MPS = 3.0  # a b along the airspeed is the drag's only where the vehicle moves
DRAG_ADVICE_MAX_ANGLE_RAD = math.radians(30.0)  # b within this of the airspeed's axis (body frame): the drag


def chi2_quantile_large(p: float, dof: float) -> float:
    """The chi-square quantile for many degrees of freedom, by Wilson and Hilferty's cube-root normal
    approximation (Abramowitz and Stegun 26.4.17): ``k (1 - 2/(9k) + z_p sqrt(2/(9k)))^3``, z_p the normal
    quantile (by bisection on erfc). Within 0.5% of the exact one for k >= 10 at p = 0.999."""
    lo, hi = -10.0, 10.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if 0.5 * math.erfc(-mid / math.sqrt(2.0)) < p:
            lo = mid
        else:
            hi = mid
    z = 0.5 * (lo + hi)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


@dataclass(frozen=True)
class ValidityConfig:
    nis_window_s: float = 10.0
    nis_probability: float = 0.999
    nis_test: bool = True  # False where R comes from the innovations (the test would prove nothing)
    # the span the window must hold before any wind is valid (a restart waits for it: a full 10 s would cost the
    # 5 s recovery of a killed service; a 4 s window instead false-alarmed twice on the mast hover)
    nis_min_span_s: float = 3.0
    heading_window_s: float = 120.0  # (60 s: 6-11% false alarms in 20 s-correlated turbulence, bench/judge.py)
    heading_span_rad: float = math.radians(180.0)  # a window whose heading spans this is tested
    heading_min_change_rad: float = math.radians(90.0)  # ... or one that turned this far
    heading_reversal_rad: float = math.radians(45.0)  # ... and came back this much (a reversal)
    heading_block_s: float = 15.0  # the clusters of b's sandwich covariance
    heading_locked_max_mps: float = 0.5
    vertical_observable: bool = True
    vertical_reason: str = ""  # why not, where not
    return_after_s: float = 2.0
    not_yet_after_s: float = 20.0  # a wind never valid this long after the start is said, with its reason, once
    accel_gate: float = math.inf  # the filter's accelerometer gate (NIS): a sample beyond it was not fused
    gated_streak_s: float = 1.0  # this long of samples all gated: the filter is not following the vehicle
    aided_rejected_streak_s: float = 1.0  # this long of the autopilot's velocity all gated (the aided mode)
    gps_rejections_max: int = 1  # this many fixes in a row beyond the filter's gate take the validity
    gps_nis_probability: float = 0.999  # a fused fix's NIS beyond this quantile (3 dof) takes it too


class WindJudge:
    """Feed it every filter step (``step``); it keeps the decision and its reasons."""

    def __init__(self, config: ValidityConfig | None = None, dof: int = 3):
        self.cfg = c = config or ValidityConfig()
        self.dof = dof
        # the bound on the window's mean NIS for each whole number of independent samples it may hold
        n_full = max(int(round(c.nis_window_s / NIS_CORRELATION_S)), 1)
        self._bounds = [math.inf] + [chi2_quantile_large(c.nis_probability, dof * n) / n for n in range(1, n_full + 1)]
        self.nis_bound = self._bounds[-1]  # of the full window; the bound in force is nis_bound_now
        self._nis: deque[tuple[float, float]] = deque()
        self._nis_sum = 0.0
        self._heading: deque[tuple[float, float, float, float, float, float]] = deque()  # t, yaw, w_ne, v_ne
        self._next_heading_t = -math.inf
        self.nis_mean = math.nan
        self.heading_locked_mps = math.nan  # |b| of the last window whose heading changed enough
        self.heading_tested = False
        self.accel_consistent = True
        self.nis_window_full = False  # the NIS window has spanned nis_min_span_s
        self.nis_bound_now = math.inf  # the bound for the span the window holds
        self.gps_rejected = False
        self._gps_rejections = 0
        self._filter_why = ""
        self._nis_gps = math.nan
        self._first_t: float | None = None
        self._said_not_yet = False
        self.heading_ok = True
        self.heading_locked_cause = ""  # "drag" or "offset": what the measured b looks like
        self.valid = False
        self.vertical_valid = False
        self.changes: list[tuple[float, str, bool]] = []  # (t_s, text, is_loss), drained by the owner
        self.gps_nis_bound = chi2_quantile(c.gps_nis_probability, 3)
        self._reason = "the estimator has not started"
        self._passing_since: float | None = None
        self._gated_since: float | None = None
        self.gated_streak = False
        self._aided_counts = (0, 0)  # the filter's (fused, gated) autopilot velocities at the last step
        self._aided_rejected_since: float | None = None
        self._aided_last_gated_s = -math.inf
        self.aided_rejected = False
        self._ever_valid = False

    # ------------------------------------------------------------------ the checks
    def _nis_check(self, t_s: float, nis: float) -> None:
        c = self.cfg
        q = self._nis
        if math.isfinite(nis):
            q.append((t_s, nis))
            self._nis_sum += nis
        while q and q[0][0] <= t_s - c.nis_window_s:
            self._nis_sum -= q.popleft()[1]
        if not q:
            self.nis_mean = math.nan
            return
        self.nis_mean = self._nis_sum / len(q)
        span = q[-1][0] - q[0][0]
        self.nis_window_full = self.nis_window_full or span >= c.nis_min_span_s
        n = min(int(span / NIS_CORRELATION_S + 0.5), len(self._bounds) - 1)
        self.nis_bound_now = self._bounds[n]
        if c.nis_test and self.nis_window_full:
            self.accel_consistent = self.nis_mean <= self.nis_bound_now

    def _gate_check(self, t_s: float, nis: float) -> None:
        """Every accelerometer sample gated for ``gated_streak_s``: the filter runs on its model alone."""
        if math.isfinite(nis) and nis <= self.cfg.accel_gate:
            self._gated_since = None
            self.gated_streak = False
            return
        if not math.isfinite(nis):
            return
        if self._gated_since is None:
            self._gated_since = t_s
        self.gated_streak = t_s - self._gated_since >= self.cfg.gated_streak_s

    def _aided_check(self, t_s: float, counts: tuple[int, int]) -> None:
        """The autopilot's velocity all gated for ``aided_rejected_streak_s`` while it keeps arriving."""
        fused, gated = counts
        if fused != self._aided_counts[0]:
            self._aided_rejected_since = None
        elif gated != self._aided_counts[1]:
            self._aided_last_gated_s = t_s
            if self._aided_rejected_since is None:
                self._aided_rejected_since = t_s
        self._aided_counts = counts
        since = self._aided_rejected_since
        streak = self.cfg.aided_rejected_streak_s
        self.aided_rejected = (since is not None and t_s - since >= streak
                               and t_s - self._aided_last_gated_s <= 0.5 * streak)

    def _heading_tested_now(self, yaw: np.ndarray) -> bool:
        """The window's heading separates a body-fixed part from the wind: a span of heading_span_rad, or a
        turn of heading_min_change_rad and a return of heading_reversal_rad from its far end."""
        c = self.cfg
        span = float(yaw.max() - yaw.min())
        if span >= c.heading_span_rad:
            return True
        if span < c.heading_min_change_rad:
            return False
        far = yaw[int(np.argmax(np.abs(yaw - yaw[0])))]
        return abs(float(yaw[-1]) - far) >= c.heading_reversal_rad

    def _heading_check(self, t_s: float, yaw_rad: float, wind_n: float, wind_e: float,
                       vel_ne: tuple[float, float] | None) -> None:
        if t_s < self._next_heading_t:
            return
        self._next_heading_t = t_s + HEADING_SAMPLE_S
        c = self.cfg
        h = self._heading
        if h and math.isfinite(wind_n + wind_e):
            yaw_rad = h[-1][1] + math.remainder(yaw_rad - h[-1][1], math.tau)  # unwrapped
        vn, ve = vel_ne if vel_ne is not None else (math.nan, math.nan)
        if math.isfinite(wind_n + wind_e + yaw_rad):
            h.append((t_s, yaw_rad, wind_n, wind_e, vn, ve))
        while h and h[0][0] < t_s - c.heading_window_s:
            h.popleft()
        if len(h) < 10:
            return
        arr = np.array(h)
        yaw = arr[:, 1]
        if not self._heading_tested_now(yaw):
            return  # the heading did not separate b: no test (the last result stands)
        n = len(arr)
        tc = arr[:, 0] - 0.5 * (arr[0, 0] + arr[-1, 0])
        cy, sy = np.cos(yaw), np.sin(yaw)
        # w_n = w_n0 + w_n' t + cos(yaw) b_x - sin(yaw) b_y ; w_e = w_e0 + w_e' t + sin(yaw) b_x + cos(yaw) b_y
        A = np.zeros((2 * n, 6))
        A[:n, 0] = 1.0
        A[n:, 1] = 1.0
        A[:n, 2] = tc
        A[n:, 3] = tc
        A[:n, 4], A[:n, 5] = cy, -sy
        A[n:, 4], A[n:, 5] = sy, cy
        y = np.concatenate([arr[:, 2], arr[:, 3]])
        AtA_inv = np.linalg.pinv(A.T @ A)
        x = AtA_inv @ (A.T @ y)
        r = y - A @ x
        # the cluster-robust (sandwich) covariance: blocks of heading_block_s are the clusters, so the residual's
        # correlation within a block is counted (Liang and Zeger 1986), with the small-sample factor G / (G - 1)
        block = np.floor((arr[:, 0] - arr[0, 0]) / c.heading_block_s).astype(int)
        blocks = np.unique(block)
        meat = np.zeros((6, 6))
        for g in blocks:
            rows = np.concatenate([np.flatnonzero(block == g), n + np.flatnonzero(block == g)])
            score = A[rows].T @ r[rows]
            meat += np.outer(score, score)
        G = len(blocks)
        if G < HEADING_MIN_BLOCKS:
            return  # too few clusters for b's covariance to mean anything (the last result stands)
        cov = AtA_inv @ meat @ AtA_inv * (G / (G - 1))
        b = x[4:]
        size = float(np.hypot(*b))
        sd = math.sqrt(max(float(b @ cov[4:, 4:] @ b) / max(size * size, 1e-12), 0.0))
        self.heading_tested = True
        self.heading_locked_mps = size
        self.heading_ok = not (size > c.heading_locked_max_mps and size > HEADING_T_CRITICAL * sd)
        self.heading_locked_cause = "" if self.heading_ok else self._locked_cause(arr, b)

    @staticmethod
    def _locked_cause(arr: np.ndarray, b: np.ndarray) -> str:
        """"drag" where b lies along the window's mean airspeed in the body frame and the vehicle moved, else
        "offset" (a force fixed to the airframe whatever the airspeed)."""
        vel = arr[:, 4:6]
        if not np.all(np.isfinite(vel)):
            return "offset"
        air = vel - arr[:, 2:4]  # the horizontal airspeed, NED
        cy, sy = np.cos(arr[:, 1]), np.sin(arr[:, 1])
        body = np.stack([cy * air[:, 0] + sy * air[:, 1], -sy * air[:, 0] + cy * air[:, 1]], axis=1)
        mean = body.mean(axis=0)
        speed = float(np.hypot(*mean))
        if speed < DRAG_ADVICE_MIN_AIRSPEED_MPS:
            return "offset"
        cos_angle = abs(float(mean @ b)) / (speed * max(float(np.hypot(*b)), 1e-12))
        return "drag" if cos_angle >= math.cos(DRAG_ADVICE_MAX_ANGLE_RAD) else "offset"

    # ------------------------------------------------------------------ the decision
    def filter_reset(self) -> None:
        """The filter was reset: its wind starts again from nothing, and the windows of the wind before (the
        NIS's, the heading's) are of another filter. The decision itself is kept until the next step."""
        self._nis.clear()
        self._nis_sum = 0.0
        self.nis_window_full = False
        self.nis_bound_now = math.inf
        self.accel_consistent = True
        self._heading.clear()
        self._next_heading_t = -math.inf
        self._gps_rejections = 0
        self.gps_rejected = False

    def step(self, t_s: float, wind_ned, nis_accel: float, yaw_rad: float, filter_valid: bool,
             filter_vertical_valid: bool, aided_counts: tuple[int, int] | None = None,
             gps_rejections_in_row: int = 0, filter_why: str = "",
             vel_ne: tuple[float, float] | None = None, nis_gps: float = math.nan) -> tuple[bool, bool]:
        """One filter step: its time, wind (NED), accelerometer NIS, heading and its own flags, in the
        aided mode its counts of the autopilot's velocities (fused, gated), the fixes it has gated in a
        row, where the owner knows it why ``filter_valid`` is false, and the filter's horizontal velocity (NE,
        for the heading test's advice). Returns (horizontal valid, vertical valid)."""
        self._filter_why = filter_why
        self._nis_check(t_s, nis_accel)
        self._gate_check(t_s, nis_accel)
        self._heading_check(t_s, yaw_rad, float(wind_ned[0]), float(wind_ned[1]), vel_ne)
        if aided_counts is not None:
            self._aided_check(t_s, aided_counts)
        self._gps_rejections = gps_rejections_in_row
        self.gps_rejected = gps_rejections_in_row >= self.cfg.gps_rejections_max or nis_gps > self.gps_nis_bound
        self._nis_gps = nis_gps
        passing = bool(filter_valid and self.nis_window_full and self.accel_consistent and self.heading_ok
                       and not self.gated_streak and not self.aided_rejected and not self.gps_rejected)
        if not passing:
            self._passing_since = None
        elif self._passing_since is None:
            self._passing_since = t_s
        # the first validity after the start at once (the filter's own settling already waited); a return
        # after a loss only once the checks have held for return_after_s
        valid = passing and (not self._ever_valid or self.valid
                             or t_s - self._passing_since >= self.cfg.return_after_s)
        self._ever_valid = self._ever_valid or valid
        if self._first_t is None:
            self._first_t = t_s
        if not self._ever_valid and not self._said_not_yet and t_s - self._first_t >= self.cfg.not_yet_after_s:
            self._said_not_yet = True  # a wind that never becomes valid is said too, not only a loss
            self.changes.append((t_s, f"the wind is not valid yet: {self.reason(filter_valid)}", True))
        vertical = bool(valid and filter_vertical_valid and self.cfg.vertical_observable)
        if valid != self.valid:
            reason = self.reason(filter_valid)
            self.changes.append((t_s, "the horizontal wind is valid" if valid else
                                 f"the wind is not valid: {reason}", not valid))
            self._reason = reason
        if vertical != self.vertical_valid and (vertical or valid):  # (a loss with the horizontal's is said by it)
            why = "" if vertical else self.vertical_reason(valid, filter_vertical_valid)
            self.changes.append((t_s, "the vertical wind is valid" if vertical else
                                 f"the vertical wind is not valid: {why}", not vertical))
        self.valid = valid
        self.vertical_valid = vertical
        return valid, vertical

    def vertical_reason(self, valid: bool | None = None, filter_vertical_valid: bool | None = None) -> str:
        """Why the vertical wind is not valid (at a loss: the step's flags; else now; "" where it is)."""
        if valid is None and self.vertical_valid:
            return ""
        if not self.cfg.vertical_observable:
            return f"not observable: {self.cfg.vertical_reason}"
        if not (self.valid if valid is None else valid):
            return "the horizontal is not valid"
        if filter_vertical_valid is False:
            return "the filter's vertical 1-sigma is over its limit"
        return "the filter's vertical is not settled"


    def reason(self, filter_valid: bool | None = None) -> str:
        """Why the horizontal wind is not valid now ("" where it is)."""
        out = []
        if filter_valid is False:
            out.append(self._filter_why or "the filter is settling or its wind is too uncertain")
        if not self.accel_consistent:
            out.append(f"the accelerometer disagrees with the model (mean NIS {self.nis_mean:.1f} over "
                       f"{self.cfg.nis_window_s:.0f} s, bound {self.nis_bound_now:.1f})")
        if self.gated_streak:
            out.append(f"every accelerometer sample gated for {self.cfg.gated_streak_s:g} s or more: the filter "
                       "runs on its model alone")
        if not self.nis_window_full and filter_valid is not False:
            out.append(f"the accelerometer's test window does not yet span {self.cfg.nis_min_span_s:g} s")
        if self.gps_rejected:
            if self._gps_rejections:
                out.append(f"{self._gps_rejections} GPS fix(es) in a row beyond the filter's gate: the filter no "
                           "longer follows the vehicle")
            else:
                out.append(f"the last GPS fix's NIS {self._nis_gps:.1f} is beyond {self.gps_nis_bound:.1f}: the filter "
                           "is drifting off the vehicle")
        if self.aided_rejected:
            out.append(f"the autopilot's velocity rejected for {self.cfg.aided_rejected_streak_s:g} s or more: "
                       "the filter and the autopilot disagree on the vehicle's motion")
        if not self.heading_ok:
            if self.heading_locked_cause == "drag":
                advice = ("along the airspeed: the drag law is wrong at this speed (calibrate the drag: fly legs at "
                          "two speeds)")
            else:
                advice = ("whatever the airspeed: an offset fixed to the airframe (calibrate the accelerometer "
                          "offset: yaw through 360 deg in a hover)")
            out.append(f"a wind that turns with the vehicle ({self.heading_locked_mps:.1f} m/s fixed to the "
                       f"airframe), {advice}")
        return "; ".join(out)

    def health(self) -> dict:
        """The judge's figures and flags for ``/health``."""
        c = self.cfg
        return {"valid": self.valid, "vertical_valid": self.vertical_valid,
                "accel_nis_mean": self.nis_mean, "accel_nis_bound": self.nis_bound_now if c.nis_test else None,
                "nis_test": ("made" if self.nis_window_full else "window filling") if c.nis_test else
                            "not made: the accelerometer noise is adapted from the innovations",
                "accel_consistent": self.accel_consistent, "accel_gated_streak": self.gated_streak,
                "gps_rejected": self.gps_rejected,
                "aided_velocity_rejected": self.aided_rejected,
                "heading_locked_mps": self.heading_locked_mps if self.heading_tested else None,
                "heading_test": "made" if self.heading_tested else (
                    f"not made: the heading has not turned {math.degrees(c.heading_span_rad):.0f} deg, or "
                    f"{math.degrees(c.heading_min_change_rad):.0f} deg and back, within {c.heading_window_s:.0f} s"),
                "vertical": "observable" if c.vertical_observable else f"not observable: {c.vertical_reason}",
                "vertical_reason": self.vertical_reason(),
                "reason": self.reason() if not self.valid else ""}
