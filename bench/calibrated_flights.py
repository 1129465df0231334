"""The judge on calibrated flights of the SITL's real vehicle (issue 37): where the priors are gone, is the wind
valid, and does its 2-sigma band hold?

- ``calibrated``: ``companion calibrate`` (in wind) on one real-vehicle-calibration flight, as an operator does
  (companion.experiments.real_vehicle.calibrated_airframe), then the real-vehicle flight with the PX4 example
  config and that airframe, and with a config of vehicle facts only and that airframe;
- ``fast``: the same airframe, the real-vehicle figure-eight flown at 10 and 14 m/s (the calibration's flight
  was at 4 m/s; the plant's drag has a linear and a quadratic term, the fit's the ones it could separate);
- ``vertical``: the vertical where it may be claimed: PX4 main's ESC speeds as the thrust (T = k w^2), the
  airframe and the accelerometer's residual offset exact (``Airframe.exactly_known``).

Printed per flight: the horizontal RMSE over every settled airborne step and where valid, the valid share,
the share inside 2 sigma where valid per axis, the vertical's, resets.

    python bench/calibrated_flights.py [--case calibrated fast vertical] [--seeds 0 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from profiles_defaults import score, vehicle_facts_config  # noqa: E402

from companion.experiments import real_vehicle as rv  # noqa: E402
from sitl_stub.mavlink_vehicle import SITL_PROFILES  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402

SITL_ROTOR_K_N_S2 = 1.2e-5  # a rotor's T = k w^2 for the ESC speeds the SITL reports (any k: it is told exactly)


def line(name: str, seed: int, s: dict, seconds: float) -> str:
    return (f"{name:34s} {seed:4d} {s['rmse_h_all']:6.2f} {s['rmse_h_valid']:7.2f} {s['valid']:6.0%} "
            f"{s['cov_n']:6.1%} {s['cov_e']:6.1%} {s['rmse_v_valid']:7.2f} {s['valid_v']:5.0%} {s['cov_d']:6.1%} "
            f"{s['resets']:4d} {seconds:5.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", nargs="+", choices=("calibrated", "fast", "vertical"),
                    default=["calibrated", "fast", "vertical"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = ap.parse_args(argv)
    print(f"command: python bench/calibrated_flights.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    print(f"{'flight':34s} {'seed':>4s} {'h all':>6s} {'h valid':>7s} {'valid':>6s} {'cov N':>6s} {'cov E':>6s} "
          f"{'v valid':>7s} {'vert':>5s} {'cov D':>6s} {'rst':>4s} {'s':>5s}")
    sc = load_scenario("real-vehicle")
    airframe = None
    if {"calibrated", "fast"} & set(args.case):
        t0 = time.perf_counter()
        airframe, _ = rv.calibrated_airframe()
        print(f"calibrated in {time.perf_counter() - t0:.0f} s: identified {sorted(airframe.identified)}")
    flights = []
    if "calibrated" in args.case:
        flights += [("calibrated, PX4 example config", sc, replace(rv.px4_config(), airframe=airframe), None),
                    ("calibrated, vehicle facts only", sc, replace(vehicle_facts_config(airframe), airframe=airframe),
                     None)]
    if "fast" in args.case:
        text = (resources.files("sitl_stub") / "scenarios" / "real-vehicle.toml").read_text()
        tmp = Path(tempfile.mkdtemp())
        for speed, half_width in ((10.0, 50.0), (14.0, 70.0)):
            path = tmp / f"fast-{speed:.0f}.toml"
            path.write_text(text.replace("half_width_m = 12.0", f"half_width_m = {half_width}")
                            .replace("mean_speed_mps = 4.0", f"mean_speed_mps = {speed}"))
            flights.append((f"calibrated, figure-eight {speed:.0f} m/s", load_scenario(str(path)),
                            replace(rv.px4_config(), airframe=airframe), None))
    if "vertical" in args.case:
        motors = replace(sc.airframe.motors, thrust_coeff_n_s2=SITL_ROTOR_K_N_S2)
        esc = sc.copy(airframe=sc.airframe.with_changes(motors=motors))
        exact = esc.airframe.with_changes(accel_offset_body_mps2=np.array(esc.imu.accel_bias_mps2)).exactly_known()
        facts = vehicle_facts_config(esc.airframe)
        cfg = replace(facts, airframe=exact, link=replace(facts.link, thrust_source="esc_rpm"))
        flights.append(("exact, ESC speeds (PX4 main)", esc, cfg, SITL_PROFILES[("px4", "main")]))
    for name, scenario, cfg, profile in flights:
        for seed in args.seeds:
            t0 = time.perf_counter()
            run = rv.fly_real_vehicle(seed, scenario, cfg, profile=profile, two_way=profile is not None)
            print(line(name, seed, score(run), time.perf_counter() - t0), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
