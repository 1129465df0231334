"""``companion simulate``: one SITL flight with the controller on truth, summarised (tracking, wind,
rotor thrust, sensor counts)."""

from __future__ import annotations

import json
import time

import numpy as np

from sitl_stub.scenario import load_scenario, shipped_scenarios
from sitl_stub.simulation import fly


def list_scenarios() -> int:
    for name in shipped_scenarios():
        print(f"{name:18s} {load_scenario(name).description}")
    return 0


def simulate(scenario_name: str, seed: int, duration_s: float | None, json_path: str | None) -> int:
    scenario = load_scenario(scenario_name)
    if duration_s is not None:
        scenario = scenario.copy(duration_s=duration_s)
    t0 = time.perf_counter()
    rec = fly(scenario, seed)
    elapsed = time.perf_counter() - t0
    err = rec.pos_ned - rec.ref_pos_ned
    window = rec.t_s >= min(1.0, rec.t_s[-1])
    rmse = np.sqrt(np.mean(err[window] ** 2, axis=0))
    summary = {
        "scenario": scenario.name,
        "seed": seed,
        "duration_s": float(rec.t_s[-1]),
        "tracking_rmse_m_after_1s": rmse.tolist(),
        "tracking_max_error_m_after_1s": float(np.max(np.linalg.norm(err[window], axis=1))),
        "wind_mean_ned_mps": rec.wind_ned.mean(axis=0).tolist(),
        "wind_std_ned_mps": rec.wind_ned.std(axis=0).tolist(),
        "rotor_thrust_range_n": [float(rec.rotor_thrust_n.min()), float(rec.rotor_thrust_n.max())],
        "imu_samples": len(rec.imu_accel),
        "gps_fixes": len(rec.gps_t_sample_s),
        "motor_outputs": len(rec.motor_t_s),
        "wall_time_s": elapsed,
    }
    print(f"scenario {scenario.name}: {scenario.description}")
    print(f"flew {summary['duration_s']:.2f} s (seed {seed}) in {elapsed:.2f} s of wall time, "
          "controller on truth")
    print(f"  tracking RMSE after 1 s  N {rmse[0]:.4f}  E {rmse[1]:.4f}  D {rmse[2]:.4f} m "
          f"(max {summary['tracking_max_error_m_after_1s']:.4f} m)")
    wm, ws = rec.wind_ned.mean(axis=0), rec.wind_ned.std(axis=0)
    print(f"  wind mean [{wm[0]:.2f}, {wm[1]:.2f}, {wm[2]:.2f}] m/s, std [{ws[0]:.2f}, {ws[1]:.2f}, "
          f"{ws[2]:.2f}] m/s")
    lo, hi = summary["rotor_thrust_range_n"]
    mode = scenario.motors.realisation
    what = "allocated (ideal realisation: the plant flies f, M exactly)" if mode == "ideal" else "realised"
    print(f"  rotor thrust {lo:.2f} .. {hi:.2f} N {what}; limit {scenario.airframe.motors.thrust_max_n:g} N")
    print(f"  sensors: {summary['imu_samples']} IMU samples, {summary['gps_fixes']} GPS fixes, "
          f"{summary['motor_outputs']} motor outputs")
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(summary, fh, indent=2)
        print(f"  summary written to {json_path}")
    return 0


