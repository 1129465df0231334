"""Scoring a service log against a SITL truth file: what ``companion demo`` prints and ``companion review``
reports, computed once.

The streamed wind is each WIND_COV the service sent (its ``/mavlink/out`` channel), matched to the
truth by ``time_usec`` (vehicle boot time) within 2.5 ms; the first ``skip_s`` seconds are left out.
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
    t, w = streamed_wind(log_files)
    truth = truth_wind(truth_path)
    valid = np.all(np.isfinite(w), axis=1)
    keys = np.array(sorted(truth))
    errs = []
    for ti, wi in zip(t[valid], w[valid], strict=True):
        if ti * 1e-6 < skip_s:
            continue
        k = keys[np.clip(np.searchsorted(keys, ti), 0, len(keys) - 1)]
        if abs(int(k) - int(ti)) <= 2500:
            errs.append(wi - truth[int(k)])
    e = np.array(errs).reshape(-1, 3)
    return {"messages": len(t), "valid": int(valid.sum()), "scored": len(e),
            "rmse": np.sqrt(np.mean(e**2, axis=0)).tolist() if len(e) else [math.nan] * 3,
            "duration_s": float((t[-1] - t[0]) * 1e-6) if len(t) > 1 else 0.0}
