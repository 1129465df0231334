"""How close any calibration of the drag law can come to the mast on the mast flight (issue 24): the ceiling
that the service's figures in bench/mast.py are to be read against.

In a hover the horizontal wind is read from the body's horizontal specific force (the tilt): with linear
drag ``f_xy = -(d/m) [R^T (v - w)]_xy``, so ``[R^T w]_xy = [R^T v]_xy + (m/d) f_xy`` plus offsets (the rotor
thrust has no body x, y part), and the service's wind is
within 0.02 m/s of that inversion (docs/estimator.md "The mast flight"). Here the best any linear
calibration of it can do: per body axis ``[R^T (w_ref - v)]_xy = a + b f_xy`` (the least-squares
predictor of the mast's wind, which shrinks the vehicle's own turbulence toward the mean: the best
linear score, better than the physical inversion ``b = m/d``), fitted on 10 s block means of

- the first ``--calibrate-s`` seconds (what a calibration can know), scored on the rest;
- the scored window itself (an oracle: no calibration can do better with a linear drag law);

each with the mast read at the vehicle's time and ``--lag-s`` later (the air's travel from the vehicle to
the mast, which ``companion calibrate --reference-wind`` finds as +5 s), scored by the same block means as
bench/mast.py (companion.analysis.reference_wind). The body's x, y part is taken back to NED through the
attitude (the vehicle points north all flight and tilts 3 degrees: body x, y are nearly N, E).

    python bench/mast_ceiling.py [--calibrate-s 200] [--lag-s 5]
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


def predictor(t, f_xy, v_ned, rots, ref_t, ref_w, t0, t1, lag_s):
    """Per body axis (a, b) of ``[R^T (w_ref(t + lag) - v)]_xy = a + b f_xy`` over 10 s block means of [t0, t1)."""
    ref_at = np.column_stack([np.interp(t + lag_s, ref_t, ref_w[:, i]) for i in range(3)])
    air_body = np.einsum("nji,nj->ni", rots, ref_at - v_ned)[:, :2]
    F = block_means(t, f_xy, t0, t1)
    Y = block_means(t, air_body, t0, t1)
    return [np.linalg.lstsq(np.column_stack([np.ones(len(F)), F[:, i]]), Y[:, i], rcond=None)[0] for i in range(2)]


def score(t, f_xy, v_ned, rots, coef, ref, t0, lag_s):
    """The predictor's wind as a series on the vehicle clock, scored against the mast shifted by ``lag_s``."""
    body = np.column_stack([coef[i][0] + coef[i][1] * f_xy[:, i] for i in range(2)] + [np.zeros(len(t))])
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
    print(f"the best linear drag-law calibration against the mast, scored on t={split:.0f}-{end:.0f} s "
          f"(target 0.40 / 0.20)")
    print("| fitted on | mast read at | 10 s RMSE | 60 s RMSE | b x, y (s; m/d = 4.3 in the service's calibration) |")
    print("| --- | --- | --- | --- | --- |")
    for lag in (0.0, args.lag_s):
        for name, (a, b) in ((f"the first {args.calibrate_s:.0f} s", (t0, split)),
                             ("the scored window (oracle)", (split, end))):
            coef = predictor(t, f_xy, v_ned, rots, ref.t_s, ref.wind_ned_mps, a, b, lag)
            r10, r60 = score(t, f_xy, v_ned, rots, coef, ref, split, lag)
            print(f"| {name} | vehicle time {'+' if lag else ''}{lag:g} s | {r10:.2f} | {r60:.2f} | "
                  f"{coef[0][1]:.2f}, {coef[1][1]:.2f} |")
    print(f"\nmeasured in {time.perf_counter() - t_start:.0f} s. Command: python bench/mast_ceiling.py "
          f"--calibrate-s {args.calibrate_s:g} --lag-s {args.lag_s:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
