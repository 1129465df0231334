"""The judge's heading test: its detection and false-alarm rates on synthetic flights (issue 37, point 9).

The judge (companion.estimation.validity.WindJudge) is fed what a filter would give it at 50 Hz: a heading and a
horizontal wind, the true wind plus what the filter gets wrong. The accelerometer NIS is held consistent, so
that the heading test alone decides. Each case is flown with ``--trials`` seeds:

- ``offset 0.8``: a body-fixed error of 0.8 m/s in a random direction (an uncalibrated accelerometer offset)
  on a wind with turbulence (1-sigma 0.3 m/s, correlation 5 s); the vehicle turns 180 deg in 20 s at 60 s.
  Detected: the horizontal wind flagged "turns with the vehicle" (it cannot be before the turn: the heading
  held still until then); the median time of the first flag is printed.
- ``slow turbulence``: no error; turbulence of 1-sigma 0.3 m/s (the offset case's) with a correlation of 20 s;
  the same turn and a second one back at 120 s. A false alarm: flagged at any time.
- ``ramp``: no error; the wind ramps 1 m/s a minute (along a random direction); the same two turns.
- ``ramp, slow turn``: the same ramp while the heading turns on at 2.9 deg/s (the test's old blind spot).
- ``sweep``: no error; turbulence 0.3 m/s, 5 s; the heading sweeps 90 deg each way and back every 40 s.

    python bench/judge.py [--trials 200]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from companion.estimation.validity import ValidityConfig, WindJudge  # noqa: E402

RATE_HZ = 50.0


def gauss_markov(rng, n: int, dt: float, sigma: float, tau_s: float) -> np.ndarray:
    """(n, 2) first-order Gauss-Markov samples of 1-sigma ``sigma`` and correlation time ``tau_s``."""
    a = math.exp(-dt / tau_s)
    q = sigma * math.sqrt(1.0 - a * a)
    out = np.empty((n, 2))
    x = rng.normal(0.0, sigma, 2)
    for k in range(n):
        x = a * x + q * rng.normal(0.0, 1.0, 2)
        out[k] = x
    return out


def turn_profile(t: np.ndarray, turns: list[tuple[float, float, float]]) -> np.ndarray:
    """The heading (rad) from 0: each turn (start s, duration s, angle rad) at a constant rate."""
    yaw = np.zeros_like(t)
    for start, dur, angle in turns:
        yaw += angle * np.clip((t - start) / dur, 0.0, 1.0)
    return yaw


def fly(rng, case: str, seconds: float = 200.0) -> tuple[bool, float]:
    """One synthetic flight of ``case``: (flagged at any time, the time of the first flag or NaN)."""
    dt = 1.0 / RATE_HZ
    t = np.arange(int(seconds * RATE_HZ)) * dt
    wind = np.tile(rng.normal(0.0, 3.0, 2), (len(t), 1))
    body_error = np.zeros(2)
    if case == "offset 0.8":
        yaw = turn_profile(t, [(60.0, 20.0, math.pi * rng.choice([-1.0, 1.0]))])
        wind += gauss_markov(rng, len(t), dt, 0.3, 5.0)
        ang = rng.uniform(0.0, 2.0 * math.pi)
        body_error = 0.8 * np.array([math.cos(ang), math.sin(ang)])
    elif case == "slow turbulence":
        yaw = turn_profile(t, [(60.0, 20.0, math.pi), (120.0, 20.0, -math.pi)])
        wind += gauss_markov(rng, len(t), dt, 0.3, 20.0)
    elif case == "ramp":
        yaw = turn_profile(t, [(60.0, 20.0, math.pi), (120.0, 20.0, -math.pi)])
        ang = rng.uniform(0.0, 2.0 * math.pi)
        wind += (t / 60.0)[:, None] * np.array([math.cos(ang), math.sin(ang)])
    elif case == "ramp, slow turn":
        yaw = 0.05 * t
        ang = rng.uniform(0.0, 2.0 * math.pi)
        wind += (t / 60.0)[:, None] * np.array([math.cos(ang), math.sin(ang)])
    elif case == "sweep":
        yaw = math.radians(90.0) * np.sin(2.0 * math.pi * t / 40.0)
        wind += gauss_markov(rng, len(t), dt, 0.3, 5.0)
    else:
        raise ValueError(case)
    c, s = np.cos(yaw), np.sin(yaw)
    est = wind + np.stack([c * body_error[0] - s * body_error[1], s * body_error[0] + c * body_error[1]], axis=1)
    judge = WindJudge(ValidityConfig())
    first = math.nan
    for k in range(len(t)):
        judge.step(float(t[k]), (est[k, 0], est[k, 1], 0.0), 3.0, float(yaw[k]), True, True)
        if not judge.heading_ok and math.isnan(first):
            first = float(t[k])
    return not math.isnan(first), first


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    args = ap.parse_args(argv)
    print(f"command: python bench/judge.py --trials {args.trials}")
    print(f"{'case':18s} {'flagged':>8s} {'rate':>6s}  target   median time of the first flag")
    targets = {"offset 0.8": ">= 90% (detection)", "slow turbulence": "<= 5% (false alarm)",
               "ramp": "<= 5% (false alarm)", "ramp, slow turn": "<= 5% (false alarm)",
               "sweep": "<= 5% (false alarm)"}
    for case, target in targets.items():
        t0 = time.perf_counter()
        rng = np.random.default_rng(37)
        flags = [fly(rng, case) for _ in range(args.trials)]
        n = sum(f for f, _ in flags)
        first = [x for f, x in flags if f]
        med = f"{np.median(first):.0f} s" if first else "-"
        print(f"{case:18s} {n:4d}/{args.trials:<4d} {n / args.trials:5.1%}  {target:20s} {med}  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
