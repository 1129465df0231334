"""The aided mode on truth: the SITL's real vehicle (bench/real_vehicle.py's flight and calibration) with the
service fusing the autopilot's velocity (LOCAL_POSITION_NED) as white noise, with its correlation time
modelled (``autopilot_velocity_correlation_s``), and not at all; the autopilot's velocity error as the
SITL's default (0.02 m/s, 2 s) and as a real EKF's (``--nav-error-mps`` 0.2, ``--nav-tau-s`` 3: its error is
the GPS's, correlated over seconds; issue 24). Prints RMSE, 2-sigma coverage and the valid share per case.

    python bench/aided_velocity.py [--seeds 8] [--jobs 2] [--nav-error-mps 0.2] [--nav-tau-s 3]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import math
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.experiments import real_vehicle as rv  # noqa: E402
from sitl_stub.scenario import VehicleNavError, load_scenario  # noqa: E402

MODES = {"off": (0.0, 0.0), "white": (0.2, 0.0), "correlated": (0.2, 3.0)}  # (sigma m/s, correlation s)


def _unit(args):
    seed, mode, nav, airframe = args
    sigma, tau = MODES[mode]
    base = rv.px4_config()
    est = replace(base.estimator, autopilot_velocity_noise_mps=sigma, autopilot_velocity_correlation_s=tau)
    cfg = replace(base, airframe=airframe, estimator=est)
    sc = load_scenario(rv.SCENARIO)
    sc = sc.copy(nav_error=replace(sc.nav_error, vel_mps=nav[0], tau_s=nav[1]))
    return mode, nav, rv.error_sums(rv.fly_real_vehicle(seed, sc, cfg))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--nav-error-mps", type=float, default=0.2)
    ap.add_argument("--nav-tau-s", type=float, default=3.0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    airframe, _ = rv.calibrated_airframe()
    default = VehicleNavError()
    navs = [(default.vel_mps, default.tau_s), (args.nav_error_mps, args.nav_tau_s)]
    units = [(s, m, nav, airframe) for nav in navs for m in MODES for s in range(args.seeds)]
    with concurrent.futures.ProcessPoolExecutor(args.jobs) as pool:
        done = list(pool.map(_unit, units))
    print(f"# {platform.node()}, {time.strftime('%Y-%m-%d %H:%M')}, {platform.machine()}, "
          f"Python {platform.python_version()}")
    print("| autopilot velocity error | aided mode | RMSE N E D (m/s) | inside 2 sigma N E D | valid | resets |")
    print("| --- | --- | --- | --- | --- | --- |")
    for nav in navs:
        for mode in MODES:
            r = rv.pool([s for m, n, s in done if m == mode and n == nav])
            rmse = " ".join("n/a" if (i == 2 and r["samples_vertical"] == 0) else f"{x:.3f}"
                            for i, x in enumerate(r["wind_rmse"]))
            cov = " ".join("n/a" if (i == 2 and r["samples_vertical"] == 0) else f"{100 * x:.1f}%"
                           for i, x in enumerate(r["coverage_2sigma"]))
            sigma, tau = MODES[mode]
            label = "not fused" if sigma == 0 else f"{sigma:g} m/s, " + ("white" if tau == 0 else f"{tau:g} s")
            print(f"| {nav[0]:g} m/s, {nav[1]:g} s | {label} | {rmse} | {cov} | {100 * r['valid_share']:.1f}% "
                  f"| {r['resets']} |")
    print(f"\nMeasured in {time.perf_counter() - t0:.0f} s ({args.seeds} seeds a case). Command: python "
          f"bench/aided_velocity.py --seeds {args.seeds} --jobs {args.jobs} --nav-error-mps {args.nav_error_mps:g} "
          f"--nav-tau-s {args.nav_tau_s:g}")
    return 0 if all(math.isfinite(x) for _, _, s in done for x in s["sq"]) else 1


if __name__ == "__main__":
    sys.exit(main())
