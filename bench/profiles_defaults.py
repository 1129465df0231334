"""The six autopilot profiles with the defaults: what a new user gets (issue 37, acceptance 1).

Each profile of ``sitl-stub`` (PX4 1.14 on PWM, PX4 main on DShot with UTC fixes, a PX4 hexacopter on
DroneCAN, ArduPilot 4.5 on RAW_IMU, ArduPilot 4.6, an ArduPilot octocopter) flies the real-vehicle
scenario (boots on the ground, a 1-1.3 m/s^2 rotor vibration with a low band, turbulence, battery sag, a
thrust curve, momentum drag, GPS fixes stamped as the firmware stamps them) through the live service's own
code, stepped on the vehicle's clock on a two-way loopback (companion.experiments.real_vehicle: the vehicle
answers the service's stream requests and parameter reads, as the autopilot would). The service gets a config of
vehicle facts only: the mass, the inertia and the rotors' layout; the defaults for everything else, no
calibration (so ArduPilot's residual accelerometer offsets are unknown to it).

Printed per profile: the horizontal RMSE over every airborne estimate 15 s after take-off and where valid,
the valid share of that time, the 2-sigma coverage of each axis where it is valid, the vertical's valid share,
estimates valid on the ground, resets, and the events that say why the wind was not valid.

    python bench/profiles_defaults.py [--seeds 0 1] [--profile px4-1.14 ...] [--duration S]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import replace

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from companion.experiments.real_vehicle import SETTLE_IN_AIR_S, fly_real_vehicle  # noqa: E402
from companion.model.airframe import Airframe  # noqa: E402
from companion.model.motors import symmetric_frame  # noqa: E402
from companion.service.config import ServiceConfig, config_from_table  # noqa: E402
from sitl_stub.mavlink_vehicle import SITL_PROFILES  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402

# name: (autopilot, firmware, rotors, motor encoding or None for the firmware's)
PROFILES = {"px4-1.14": ("px4", "1.14", 4, None), "px4-main": ("px4", "main", 4, None),
            "px4-hexa-dronecan": ("px4", "1.14", 6, "dronecan"), "ardupilot-4.5": ("ardupilot", "4.5", 4, None),
            "ardupilot-4.6": ("ardupilot", "4.6", 4, None), "ardupilot-octo": ("ardupilot", "4.6", 8, None)}


def vehicle_facts_config(airframe: Airframe) -> ServiceConfig:
    """A user's config file of what the vehicle is: its mass, inertia and rotor layout, the thrust at full
    throttle; the drag, the thrust curve, the offsets, every [link] setting the parameters could give and every
    [estimator] setting left out (their defaults; the link's read from the vehicle, which answers nothing here)."""
    m = airframe.motors
    motors = {"arm_length_m": m.arm_length_m, "thrust_max_n": m.thrust_max_n,
              "yaw_moment_coeff_m": m.yaw_moment_coeff_m}
    if m.rotor_px_m:
        motors.update(rotor_px_m=list(m.rotor_px_m), rotor_py_m=list(m.rotor_py_m), rotor_km_m=list(m.rotor_km_m))
    table = {"link": {"vehicle_sysid": 1},
             "airframe": {"mass_kg": airframe.mass_kg, "inertia_kgm2": np.diag(airframe.inertia_kgm2).tolist(),
                          "motors": motors}}
    return config_from_table(table, "vehicle-facts.toml")


def scenario_for(rotors: int):
    sc = load_scenario("real-vehicle")
    if rotors == 4:
        return sc
    m = sc.airframe.motors
    motors = replace(m, **symmetric_frame(rotors, m.arm_length_m, m.yaw_moment_coeff_m, 180.0 / rotors),
                     thrust_max_n=m.thrust_max_n * 4 / rotors)
    return sc.copy(airframe=sc.airframe.with_changes(motors=motors))


def score(run) -> dict:
    """The figures of one flight: settled airborne estimates (15 s after take-off, before touchdown)."""
    air = (run.t_s >= run.takeoff_s + SETTLE_IN_AIR_S) & (run.t_s <= run.touchdown_s) & ~run.on_ground
    err = run.wind_est - run.wind_true
    sd = np.sqrt(np.maximum(run.wind_var, 0.0))
    hit = np.abs(err) <= 2.0 * sd
    h = air & run.valid
    v = h & run.valid_vertical

    def rms(mask, cols):
        return float(np.sqrt(np.mean(err[mask][:, cols] ** 2))) if mask.any() else math.nan

    return {"n_air": int(air.sum()), "rmse_h_all": rms(air, [0, 1]), "rmse_h_valid": rms(h, [0, 1]),
            "rmse_v_all": rms(air, [2]), "rmse_v_valid": rms(v, [2]),
            "valid": float(h.sum() / max(air.sum(), 1)), "valid_v": float(v.sum() / max(air.sum(), 1)),
            "cov_n": float(hit[h, 0].mean()) if h.any() else math.nan,
            "cov_e": float(hit[h, 1].mean()) if h.any() else math.nan,
            "cov_d": float(hit[v, 2].mean()) if v.any() else math.nan,
            "cov_n_all": float(hit[air, 0].mean()) if air.any() else math.nan,
            "valid_on_ground": run.valid_on_ground_steps, "resets": run.resets}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--profile", nargs="+", choices=sorted(PROFILES), default=list(PROFILES))
    ap.add_argument("--duration", type=float, default=None, help="vehicle seconds (default the scenario's 120)")
    ap.add_argument("--events", action="store_true", help="print each flight's validity events")
    args = ap.parse_args(argv)
    print(f"command: python bench/profiles_defaults.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    print("RMSE m/s over settled airborne time (all) and where valid; coverage: share inside 2 sigma where valid")
    head = (f"{'profile':18s} {'seed':>4s} {'h all':>6s} {'h valid':>7s} {'valid':>6s} {'cov N':>6s} {'cov E':>6s} "
            f"{'v all':>6s} {'v valid':>7s} {'vert':>5s} {'cov D':>6s} {'gnd':>4s} {'rst':>4s} {'s':>5s}")
    print(head)
    for name in args.profile:
        autopilot, firmware, rotors, outputs = PROFILES[name]
        sc = scenario_for(rotors)
        profile = SITL_PROFILES[(autopilot, firmware)]
        if outputs:
            profile = replace(profile, motor_encoding=outputs)
        cfg = vehicle_facts_config(sc.airframe)
        for seed in args.seeds:
            t0 = time.perf_counter()
            run = fly_real_vehicle(seed, sc, cfg, duration_s=args.duration, profile=profile, two_way=True)
            s = score(run)
            print(f"{name:18s} {seed:4d} {s['rmse_h_all']:6.2f} {s['rmse_h_valid']:7.2f} {s['valid']:6.0%} "
                  f"{s['cov_n']:6.0%} {s['cov_e']:6.0%} {s['rmse_v_all']:6.2f} {s['rmse_v_valid']:7.2f} "
                  f"{s['valid_v']:5.0%} {s['cov_d']:6.0%} {s['valid_on_ground']:4d} {s['resets']:4d} "
                  f"{time.perf_counter() - t0:5.0f}", flush=True)
            if args.events:
                for e in run.events:
                    if "valid" in e or "reset" in e or "stale" in e or "lag" in e:
                        print(f"    {e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
