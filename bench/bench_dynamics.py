"""Benchmark: one batch evaluation of the quadrotor dynamics and one batch RK4 step over 43 states.

43 = 2 n + 1 sigma points of the paper's 21-state UKF. Prints the median and p99 of many timed
runs, in microseconds, with the machine and library versions and the command that measured it.

    python bench/bench_dynamics.py [--states 43] [--runs 2000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from companion.model import so3
from companion.model.airframe import Airframe
from companion.model.dynamics import RigidBodyModel, pack_state
from companion.model.integrators import rk4_step


def time_calls(fn, runs: int, inner: int = 10) -> np.ndarray:
    """Per-call times in microseconds: ``runs`` samples, each the mean of ``inner`` back-to-back calls."""
    for _ in range(50):
        fn()
    out = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter_ns()
        for _ in range(inner):
            fn()
        out[i] = (time.perf_counter_ns() - t0) / inner / 1e3
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=43)
    parser.add_argument("--runs", type=int, default=2000)
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    n = args.states
    state = pack_state(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                       so3.exp_batch(0.3 * rng.normal(size=(n, 3))), rng.normal(size=(n, 3)))
    model = RigidBodyModel(Airframe(drag_linear_kgps=np.array([0.1, 0.1, 0.2])))
    thrust = np.full(n, 19.62)
    moment = 0.01 * rng.normal(size=(n, 3))
    wind = np.array([4.0, 5.0, 0.0])
    d1, d2 = np.array([0.5, 0.8, -1.0]), np.array([0.2, 1.0, -0.1])

    cases = {
        "dynamics_batch": lambda: model.derivative(state, thrust, moment, wind, d1, d2),
        "rk4_step_batch": lambda: rk4_step(model.derivative, state, 0.005, thrust, moment, wind, d1, d2),
    }
    results = {}
    for name, fn in cases.items():
        t = time_calls(fn, args.runs)
        results[name] = {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
                         "states": n, "runs": args.runs}

    cmd = "python bench/bench_dynamics.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"command: {cmd.strip()}")
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__}")
    for name, r in results.items():
        print(f"{name:16s} {n} states: median {r['median_us']:8.1f} us   p99 {r['p99_us']:8.1f} us")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"command": cmd.strip(), "results": results}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
