"""Sweep the production filter's wind-process densities on the paper's cases: accuracy and consistency.

Each argument is ``q_wind:q_rate:tau`` (tau in s, ``inf`` for the nearly-constant-rate model), optionally
``:q_vel`` (the velocity's process-noise density, m/s/sqrt(s); default NavNoise's). For each, the
three cases are flown closed loop with 3 seeds. It prints the mean and max ratio to the paper's UKF figures,
and per case the wind NEES and the share of time inside 2 sigma. This is how q_rate = 1.5 was chosen
(docs/estimator.md).

    python bench/sweep_wind_process.py 0.1:1.0:inf 0.1:1.5:inf 0.1:2.0:inf 0.1:1.5:inf:0.02 [--seeds 3] [--jobs 2]
"""

from __future__ import annotations

import argparse
import math
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from companion.estimation.nav_models import NavNoise
from companion.estimation.ukf import UkfConfig, WindUKF
from companion.estimation.wind_process import WindProcess
from companion.experiments.closed_loop import fly_with_estimator, pool_wind, wind_error_sums
from companion.experiments.paper import CASES, _paper_ukf
from sitl_stub.scenario import load_scenario


def one(args):
    setting, case, seed = args
    qw, qr, tau, q_vel = setting
    cfg = UkfConfig(wind=WindProcess("constant_rate", q_wind=qw, q_rate=qr, rate_tau_s=tau),
                    noise=NavNoise(q_vel=q_vel))
    run = fly_with_estimator(load_scenario(case), seed,
                             lambda s, x0: WindUKF(s.airframe, x0, cfg, force_dist_ned_n=s.force_dist_ned_n))
    return (setting, case), wind_error_sums(run, (1.0, 15.0))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", nargs="+", help="q_wind:q_rate:tau")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    grid = []
    for text in args.settings:
        qw, qr, tau, *rest = text.split(":")
        q_vel = float(rest[0]) if rest else NavNoise().q_vel
        grid.append((float(qw), float(qr), math.inf if tau == "inf" else float(tau), q_vel))
    jobs = [(g, c, s) for g in grid for c in CASES for s in range(args.seeds)]
    with ProcessPoolExecutor(args.jobs) as ex:
        res = list(ex.map(one, jobs))
    print(f"command: python bench/sweep_wind_process.py {' '.join(args.settings)} --seeds {args.seeds}")
    for g in grid:
        ratios, parts = [], []
        for c in CASES:
            w = pool_wind([s for k, s in res if k == (g, c)])
            ratios += list(np.array(w["wind_rmse"]) / _paper_ukf(c))
            parts.append(f"{c} NEES {w['nees_wind']:.2f} in 2 sigma {np.round(w['coverage_2sigma'], 3).tolist()}")
        print(f"q_w {g[0]} q_r {g[1]} tau {g[2]} q_vel {g[3]}: mean ratio {np.mean(ratios):.3f} "
              f"max {np.max(ratios):.3f} | " + " | ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
