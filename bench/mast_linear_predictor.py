"""Linear predictors of the mast's wind from the hover's tilt, on the mast flight: what they are, and no more
(issue 37, point 8: this was bench/mast_ceiling.py, and its best instantaneous linear predictor was called a
ceiling no calibration could pass; it is not one: the same predictor with memory, or a quadratic term, is
printed beside it).

In a hover the horizontal wind is read from the body's horizontal specific force (the tilt): with linear
drag ``f_xy = -(d/m) [R^T (v - w)]_xy``, so ``[R^T w]_xy = [R^T v]_xy + (m/d) f_xy`` plus offsets (the rotor
thrust has no body x, y part), and the service's wind is
within 0.02 m/s of that inversion (docs/estimator.md "The mast flight"). Here the best any linear
calibration of it can do: per body axis ``[R^T (w_ref - v)]_xy = a + b f_xy`` (the least-squares
predictor of the mast's wind, which shrinks the vehicle's own turbulence toward the mean), fitted on 10 s
block means of

- the first ``--calibrate-s`` seconds (what a calibration can know), scored on the rest;
- the scored window itself (an oracle: no calibration can do better with a linear drag law);

each with the mast read at the vehicle's time and ``--lag-s`` later (the air's travel from the vehicle to
the mast, which ``companion calibrate --reference-wind`` finds as +5 s), scored by the same block means as
bench/mast.py (companion.analysis.reference_wind). The body's x, y part is taken back to NED through the
attitude (the vehicle points north all flight and tilts 3 degrees: body x, y are nearly N, E).

The variants: ``instantaneous`` (f_xy as it is: the predictor issue 24 called a ceiling); ``low-pass 5 s`` and
``10 s`` (f_xy through a causal first-order low-pass of that time constant first: a predictor with memory, as a
filter has); ``quadratic`` (``a + b f + c f |f|``: a drag that is not linear in the airspeed).

    python bench/mast_linear_predictor.py [--calibrate-s 200] [--lag-s 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")

from companion.analysis.reference_wind import (  # noqa: E402
    WindSeries,
    load_reference_wind,
    score_against_reference,
)
from companion.model import so3  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mast import REFERENCE, TLOG  # noqa: E402  (the flight bench/mast.py runs)


def flight_series(tlog: Path):
    """(t_s, body specific force x, y (N, 2), ground velocity NED (N, 3), body-to-NED attitude (N, 3, 3)) at
    every HIGHRES_IMU of the tlog, the attitude and velocity the latest at or before it."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega", robust_parsing=True)
    t, f_xy, v_ned, rots = [], [], [], []
    rot, vel = np.eye(3), np.zeros(3)
    while True:
        m = conn.recv_match(type=["HIGHRES_IMU", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"])
        if m is None:
            break
        kind = m.get_type()
        if kind == "ATTITUDE_QUATERNION":
            rot = so3.from_quaternion_wxyz(np.array([m.q1, m.q2, m.q3, m.q4]))
        elif kind == "LOCAL_POSITION_NED":
            vel = np.array([m.vx, m.vy, m.vz])
        else:
            t.append(m.time_usec * 1e-6)
            f_xy.append((m.xacc, m.yacc))
            v_ned.append(vel.copy())
            rots.append(rot)
    return np.array(t), np.array(f_xy), np.array(v_ned), np.array(rots)


def block_means(t, x, t0, t1, block_s=10.0):
    k = np.floor((t - t0) / block_s).astype(int)
    sel = (t >= t0) & (t < t1)
    return np.array([x[sel & (k == b)].mean(axis=0) for b in range(int(k[sel].max()) + 1)])


VARIANTS = {"instantaneous": (0.0, False), "low-pass 5 s": (5.0, False), "low-pass 10 s": (10.0, False),
            "quadratic": (0.0, True)}


def causal_lowpass(t, x, tau_s):
    """``y' = (x - y) / tau``, first order, causal, exact for a held input between samples; x as it is for tau 0."""
    if tau_s <= 0.0:
        return x
    y = np.empty_like(x)
    y[0] = x[0]
    a = np.exp(-np.diff(t, prepend=t[0]) / tau_s)
    for k in range(1, len(x)):
        y[k] = a[k] * y[k - 1] + (1.0 - a[k]) * x[k]
    return y


def regressors(f, quadratic):
    """The predictor's columns for one body axis: 1, f (and f |f|)."""
    cols = [np.ones(len(f)), f] + ([f * np.abs(f)] if quadratic else [])
    return np.column_stack(cols)


def predictor(t, f_xy, v_ned, rots, ref_t, ref_w, t0, t1, lag_s, quadratic=False):
    """Per body axis the coefficients of ``[R^T (w_ref(t + lag) - v)]_xy = a + b f_xy (+ c f_xy |f_xy|)`` over
    10 s block means of [t0, t1)."""
    ref_at = np.column_stack([np.interp(t + lag_s, ref_t, ref_w[:, i]) for i in range(3)])
    air_body = np.einsum("nji,nj->ni", rots, ref_at - v_ned)[:, :2]
    Y = block_means(t, air_body, t0, t1)
    out = []
    for i in range(2):
        X = block_means(t, regressors(f_xy[:, i], quadratic), t0, t1)
        out.append(np.linalg.lstsq(X, Y[:, i], rcond=None)[0])
    return out


def score(t, f_xy, v_ned, rots, coef, ref, t0, lag_s):
    """The predictor's wind as a series on the vehicle clock, scored against the mast shifted by ``lag_s``."""
    quadratic = len(coef[0]) == 3
    body = np.column_stack([regressors(f_xy[:, i], quadratic) @ coef[i] for i in range(2)] + [np.zeros(len(t))])
    w = v_ned + np.einsum("nij,nj->ni", rots, body)
    w[:, 2] = 0.0
    series = WindSeries(t + lag_s, w, np.zeros_like(w), np.ones(len(t), bool), np.zeros(len(t), bool))
    s = score_against_reference(series, ref, t0 + lag_s, float(t[-1]))
    return s.horizontal[10.0].rmse_mps, s.horizontal[60.0].rmse_mps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calibrate-s", type=float, default=200.0)
    ap.add_argument("--lag-s", type=float, default=5.0)
    args = ap.parse_args()
    t_start = time.perf_counter()
    ref = load_reference_wind(REFERENCE)
    t, f_xy, v_ned, rots = flight_series(TLOG)
    t0 = float(t[0])
    split = t0 + args.calibrate_s
    end = float(t[-1]) + 1e-6
    print(f"# {platform.node()}, {time.strftime('%Y-%m-%d %H:%M')}, {platform.machine()}, "
          f"Python {platform.python_version()}")
    print(f"predictors of the mast's wind from the tilt, scored on t={split:.0f}-{end:.0f} s (issue 24's target "
          "0.40 / 0.20)")
    print("| predictor | fitted on | mast read at | 10 s RMSE | 60 s RMSE | b x, y |")
    print("| --- | --- | --- | --- | --- | --- |")
    for variant, (tau, quadratic) in VARIANTS.items():
        f_in = np.column_stack([causal_lowpass(t, f_xy[:, i], tau) for i in range(2)])
        for lag in (0.0, args.lag_s):
            for name, (a, b) in ((f"the first {args.calibrate_s:.0f} s", (t0, split)),
                                 ("the scored window (oracle)", (split, end))):
                coef = predictor(t, f_in, v_ned, rots, ref.t_s, ref.wind_ned_mps, a, b, lag, quadratic)
                r10, r60 = score(t, f_in, v_ned, rots, coef, ref, split, lag)
                print(f"| {variant} | {name} | vehicle time {'+' if lag else ''}{lag:g} s | {r10:.2f} | {r60:.2f} | "
                      f"{coef[0][1]:.2f}, {coef[1][1]:.2f} |")
    print(f"\nmeasured in {time.perf_counter() - t_start:.0f} s. Command: python bench/mast_linear_predictor.py "
          f"--calibrate-s {args.calibrate_s:g} --lag-s {args.lag_s:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
