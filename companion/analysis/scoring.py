"""Scoring a service log against a SITL truth file: what ``companion demo`` prints and ``companion review``
reports, computed once.

The streamed wind is each WIND_COV the service sent (its ``/mavlink/out`` channel), matched to the
truth by ``time_usec`` (vehicle boot time) within 2.5 ms; the first ``skip_s`` seconds are left out. The
horizontal is scored where it was claimed (wind_x and wind_y finite), the vertical apart from it where the
vertical was (wind_z finite): a horizontal claimed without the vertical counts (issue 37, point 8). What
the service claimed nothing for is scored from its log by ``analysis.review.truth_figures`` (every
estimator step, valid or not).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from companion.analysis.frames import logged_frames
from companion.logs.reader import read_messages


def streamed_wind(log_files: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """(time_usec, wind NED) of every WIND_COV the service sent, from its /mavlink/out channel."""
    t, w = [], []
    for _, m in logged_frames(log_files, "/mavlink/out"):
        if m.get_type() == "WIND_COV":
            t.append(m.time_usec)
            w.append([m.wind_x, m.wind_y, m.wind_z])
    return np.array(t, dtype=np.int64), np.array(w, dtype=float).reshape(-1, 3)


def truth_wind(truth_path: Path) -> dict[int, np.ndarray]:
    return {int(r["boot_us"]): np.array(r["wind_ned"]) for _, _, r in read_messages(str(truth_path), ("/truth/state",))}


def score(log_files: list[Path], truth_path: Path, skip_s: float = 1.0) -> dict:
    """RMSE (N, E, D) of the streamed wind where each part was claimed, and the counts: ``valid`` messages with
    a horizontal wind, ``valid_vertical`` with a vertical too, ``scored`` / ``scored_vertical`` of them
    matched to the truth after ``skip_s``."""
    t, w = streamed_wind(log_files)
    truth = truth_wind(truth_path)
    horizontal = np.all(np.isfinite(w[:, :2]), axis=1)
    vertical = horizontal & np.isfinite(w[:, 2])
    keys = np.array(sorted(truth))
    errs, vert = [], []
    for ti, wi, has_v in zip(t[horizontal], w[horizontal], vertical[horizontal], strict=True):
        if ti * 1e-6 < skip_s:
            continue
        k = keys[np.clip(np.searchsorted(keys, ti), 0, len(keys) - 1)]
        if abs(int(k) - int(ti)) <= 2500:
            errs.append(wi - truth[int(k)])
            vert.append(bool(has_v))
    e = np.array(errs).reshape(-1, 3)
    v = np.array(vert, bool)
    rmse = [math.nan] * 3
    if len(e):
        rmse[:2] = np.sqrt(np.mean(e[:, :2] ** 2, axis=0)).tolist()
    if v.any():
        rmse[2] = float(np.sqrt(np.mean(e[v, 2] ** 2)))
    return {"messages": len(t), "valid": int(horizontal.sum()), "valid_vertical": int(vertical.sum()),
            "scored": len(e), "scored_vertical": int(v.sum()), "rmse": rmse,
            "duration_s": float((t[-1] - t[0]) * 1e-6) if len(t) > 1 else 0.0}
