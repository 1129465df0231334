"""Sweep the production filter's wind-process densities on the paper's cases: accuracy and consistency.

Each argument is ``q_wind:q_rate:tau`` (tau in s, ``inf`` for the nearly-constant-rate model). For each, the
three cases are flown closed loop with 3 seeds. It prints the mean and max ratio to the paper's UKF figures,
and per case the wind NEES and the share of time inside 2 sigma. This is how q_rate = 1.5 was chosen
(docs/estimator.md).

    python bench/sweep_wind_process.py 0.1:1.0:inf 0.1:1.5:inf 0.1:2.0:inf [--seeds 3] [--jobs 2]
"""

from __future__ import annotations

import argparse
import math
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from companion.estimation.ukf import UkfConfig, WindUKF
from companion.estimation.wind_process import WindProcess
from companion.experiments.closed_loop import fly_with_estimator, pool_wind, wind_error_sums
from companion.experiments.paper import CASES, _paper_ukf
from sitl_stub.scenario import load_scenario


def one(args):
    qw, qr, tau, case, seed = args
    cfg = UkfConfig(wind=WindProcess("constant_rate", q_wind=qw, q_rate=qr, rate_tau_s=tau))
    run = fly_with_estimator(load_scenario(case), seed,
                             lambda s, x0: WindUKF(s.airframe, x0, cfg, force_dist_ned_n=s.force_dist_ned_n))
    return (qw, qr, tau, case), wind_error_sums(run, (1.0, 15.0))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", nargs="+", help="q_wind:q_rate:tau")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    grid = []
    for text in args.settings:
        qw, qr, tau = text.split(":")
        grid.append((float(qw), float(qr), math.inf if tau == "inf" else float(tau)))
    jobs = [(qw, qr, tau, c, s) for (qw, qr, tau) in grid for c in CASES for s in range(args.seeds)]
    with ProcessPoolExecutor(args.jobs) as ex:
        res = list(ex.map(one, jobs))
    print(f"command: python bench/sweep_wind_process.py {' '.join(args.settings)} --seeds {args.seeds}")
    for qw, qr, tau in grid:
        ratios, parts = [], []
        for c in CASES:
            w = pool_wind([s for k, s in res if k == (qw, qr, tau, c)])
            ratios += list(np.array(w["wind_rmse"]) / _paper_ukf(c))
            parts.append(f"{c} NEES {w['nees_wind']:.2f} in 2 sigma {np.round(w['coverage_2sigma'], 3).tolist()}")
        print(f"q_w {qw} q_r {qr} tau {tau}: mean ratio {np.mean(ratios):.3f} max {np.max(ratios):.3f} | "
              + " | ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
