"""companion calibrate without still air, on the SITL (issue 14, part 4): the real-vehicle quad flies its
calibration flight (sitl_stub/scenarios/real-vehicle-calibration.toml) through the live service, configured
with a prior airframe 30% off; `companion calibrate` fits the airframe and a slow wind from the service's log;
each parameter is printed beside the truth, and the fitted wind beside the truth's slow part (the truth
projected on the same knots).

    python bench/calibrate_sitl.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.analysis.calibrate import calibrate  # noqa: E402
from companion.experiments.real_vehicle import fly_real_vehicle, px4_config  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402

OFF = 1.3  # the prior is this far off: drag times 1.3, the thrust and the thrust curve over 1.3


def truth_and_prior():
    sc = load_scenario("real-vehicle-calibration")
    true = sc.airframe
    motors = replace(true.motors, thrust_max_n=true.motors.thrust_max_n / OFF,
                     thrust_curve_fac=true.motors.thrust_curve_fac / OFF)
    prior = true.with_changes(drag_quadratic_m2=true.drag_quadratic_m2 * OFF,
                              drag_linear_kgps=true.drag_linear_kgps * OFF, motors=motors)
    return sc, true, prior


def drag_force(af, axis: int, speed_mps: np.ndarray) -> np.ndarray:
    """The drag force (N) along one body axis at these airspeeds along it."""
    return 0.5 * af.air_density_kgm3 * af.drag_quadratic_m2[axis] * speed_mps**2 + af.drag_linear_kgps[axis] * speed_mps


def run(seed: int, tmp: str) -> dict:
    sc, true, prior = truth_and_prior()
    cfg = px4_config()
    cfg = replace(cfg, airframe=prior)
    log = os.path.join(tmp, f"cal-{seed}.mcap")
    flight = fly_real_vehicle(seed, sc, cfg, log_path=log)
    result, af, data = calibrate([log], prior, cfg.estimator.ukf_config().noise, method="wind")
    use = data.fit_mask
    t = data.t_s[use]
    k = np.clip(np.rint(t / flight.dt_s).astype(int), 0, len(flight.truth_wind_ned) - 1)
    truth = flight.truth_wind_ned[k, :2]
    phi = np.stack([np.interp(t, result.knots_s, np.eye(len(result.knots_s))[j])
                    for j in range(len(result.knots_s))], axis=1)
    slow, *_ = np.linalg.lstsq(phi, truth, rcond=None)
    fitted = result.wind_at(t)[:, :2]
    rows = {
        "thrust_max_n": (af.motors.thrust_max_n, true.motors.thrust_max_n),
        "thrust_curve_fac": (af.motors.thrust_curve_fac, true.motors.thrust_curve_fac),
        "drag_quadratic_m2": (af.drag_quadratic_m2, true.drag_quadratic_m2),
        "drag_linear_kgps": (af.drag_linear_kgps, true.drag_linear_kgps),
        "accel_offset_body_mps2": (af.accel_offset_body_mps2, sc.imu.accel_bias_mps2),
    }
    speeds = np.array([3.0, 6.0, 9.0])  # the drag force per axis at these airspeeds, fitted against true
    force = {axis: (drag_force(af, axis, speeds), drag_force(true, axis, speeds)) for axis in range(3)}
    err = fitted - phi @ slow
    return {"seed": seed, "rows": rows, "resets": flight.resets, "messages": result.messages, "force": force,
            "wind_rms": np.sqrt(np.mean(err**2, axis=0)), "wind_mean": err.mean(axis=0),
            "turbulence_rms": np.sqrt(np.mean((truth - phi @ slow) ** 2, axis=0))}


def _errors(got: np.ndarray, want: np.ndarray) -> str:
    """Relative errors, or the absolute one where the truth is zero."""
    cells = [f"{100 * (g - w) / w:+.0f}%" if abs(w) > 1e-9 else f"{g - w:+.3f}"
             for g, w in zip(got, want, strict=True)]
    return " ".join(cells)


def report(r: dict) -> None:
    print(f"seed {r['seed']}: {r['resets']} resets in the calibration flight")
    for name, (got, want) in r["rows"].items():
        got, want = np.atleast_1d(got), np.atleast_1d(want)
        print(f"  {name:24s} fitted {np.round(got, 4).tolist()}  true {np.round(want, 4).tolist()}  "
              f"error {_errors(got, want)}")
    for axis, (got, want) in r["force"].items():
        print(f"  drag force along {'xyz'[axis]} at 3, 6, 9 m/s: error {_errors(got, want)}")
    print(f"  wind N E: RMS error against the truth's slow part {np.round(r['wind_rms'], 3).tolist()} m/s, mean "
          f"{np.round(r['wind_mean'], 3).tolist()} (turbulence about it {np.round(r['turbulence_rms'], 2).tolist()})")
    for m in r["messages"]:
        print(f"  {m}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=100)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            report(run(seed, tmp))
    print(f"Command: python bench/calibrate_sitl.py --seeds {args.seeds} --first-seed {args.first_seed}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
