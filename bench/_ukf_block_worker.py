"""Worker of bench/compare_refs.py: the production filter's step, timed in blocks on demand.

Run with PYTHONPATH set to a tree of this project (this one or an earlier commit's); it flies the
recorded case-3 flight of `companion bench` once, then for every line N read on stdin runs the next N
IMU steps (with the GPS fixes due among them, as `companion bench` does, the fix updates not timed) and
writes their step times (us) as one JSON line. At the end of the flight the filter starts again.
"""

import json
import sys
import time

from companion.estimation.ukf import UkfConfig, WindUKF
from companion.model.state import RigidBodyState
from sitl_stub.scenario import load_scenario
from sitl_stub.simulation import fly

try:
    from companion.model.measurements import GpsMeasurement, ImuMeasurement
except ImportError:  # before the package split (issue 13)
    from companion.estimation.interface import GpsMeasurement, ImuMeasurement


def main() -> None:
    sc = load_scenario("case3").copy(duration_s=float(sys.argv[1]) if len(sys.argv) > 1 else 15.0)
    rec = fly(sc, 0)
    x0 = RigidBodyState.from_array(rec.state[0])
    gps_by_step: dict[int, list[int]] = {}
    for i, t in enumerate(rec.gps_t_arrival_s):
        gps_by_step.setdefault(int(round(t / rec.dt_s)), []).append(i)

    def new_filter():
        est = WindUKF(sc.airframe, x0, UkfConfig(), force_dist_ned_n=sc.force_dist_ned_n)
        return est, (est.set_inputs if hasattr(est, "set_inputs") else est.predict)

    est, inputs = new_filter()
    k = 0
    perf = time.perf_counter_ns
    for line in sys.stdin:
        out = []
        for _ in range(int(line)):
            if k == len(rec.imu_accel):
                est, inputs = new_filter()
                k = 0
            imu = ImuMeasurement(rec.t_s[k + 1], rec.imu_accel[k], rec.imu_gyro[k])
            t0 = perf()
            inputs(rec.thrust_n[k], rec.moment_nm[k], rec.dt_s)
            est.update(imu)
            out.append((perf() - t0) / 1e3)
            for i in gps_by_step.get(k + 1, ()):
                est.update(GpsMeasurement(rec.gps_t_sample_s[i], rec.gps_pos_ned[i], rec.gps_vel_ned[i]))
            k += 1
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
