"""Benchmark: the in-process SITL vehicle's step and a real-vehicle flight through the service, on this machine.

What the tests' in-process flights cost (tests/test_sitl_profiles.py, test_calibrate*.py, test_real_vehicle_sitl.py,
``companion paper``'s real-vehicle row): the SITL's MAVLink vehicle (sitl_stub.mavlink_vehicle.SitlVehicle) on
the real-vehicle scenario, stepped in this process, its frames collected and dropped. Per part of a step, the
median over ``--repeat`` runs of ``--steps`` calls each: the geometric controller, the mission's reference,
the vehicle's own navigation estimate, and the whole step (controller, plant, sensors, MAVLink streams).
Then the wall time of a 40 s real-vehicle flight through the live service's code
(companion.experiments.real_vehicle.fly_real_vehicle), the best of ``--repeat``.

``--root DIR`` imports the project from DIR instead (a checkout of another commit), so that two versions are
measured in one sitting:

    python bench/bench_sitl_step.py [--steps 3000] [--repeat 3] [--root DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def per_call_us(fn, steps: int, repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        runs.append((time.perf_counter() - t0) / steps * 1e6)
    return statistics.median(runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--root", default=ROOT, help="the checkout to import the project from (default: this one)")
    args = ap.parse_args()
    sys.path.insert(0, os.path.abspath(args.root))
    os.environ.setdefault("MAVLINK20", "1")
    from companion.experiments.real_vehicle import Loopback, fly_real_vehicle
    from sitl_stub.mavlink_vehicle import AutopilotProfile, SitlVehicle
    from sitl_stub.scenario import load_scenario

    sc = load_scenario("real-vehicle")
    link = Loopback(1)
    vehicle = SitlVehicle(sc, 0, link, sysid=1, profile=AutopilotProfile())

    def step():
        vehicle.step()
        link.out.clear()

    for _ in range(4000):  # 20 s: in the air, flying the pattern
        step()
    sim = vehicle.sim
    nav, ref = vehicle._nav_state(), sim.reference()
    parts = {
        "geometric controller": lambda: vehicle.controller.update(nav, ref, sim.dt),
        "mission reference": sim.reference,
        "vehicle's navigation estimate": vehicle._nav_state,
        "whole vehicle step": step,
    }
    print(f"bench_sitl_step: {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; "
          f"project from {os.path.abspath(args.root)}")
    for name, fn in parts.items():
        print(f"  {name:32s} {per_call_us(fn, args.steps, args.repeat):7.1f} us per call")
    fly_real_vehicle(seed=0, duration_s=2.0)  # imports and the compiled kernel loaded before the clock runs
    walls = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        fly_real_vehicle(seed=0, duration_s=40.0)
        walls.append(time.perf_counter() - t0)
    print(f"  40 s real-vehicle flight through the service: {min(walls):.2f} s wall (best of {args.repeat})")
    print("command: python bench/bench_sitl_step.py " + " ".join(sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
