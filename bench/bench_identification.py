"""Benchmark: the identification's smoothed INS (``states_for_identification``) on one flight, on this machine.

What ``companion calibrate`` and every fleet row's calibration spend before the fit: the filter in kinematic mode
over the whole flight with the smoother's records, then the backward pass. The flight is a log the service
wrote (default: the replay fixture of tests/, a 15 s case-3 flight), or a PX4 / ArduPilot log
(``.ulg``, ``.bin``, ``.tlog``: imported first, with ``--config``, default the PX4 quad's example). The log is
replayed once (not timed); then the median and the spread of ``--repeat`` runs, and which IMU interval ran
(the compiled kernel or the numpy steps).

``--root DIR`` imports the project from DIR instead (a checkout of another commit), so that two versions are
measured in one sitting:

    python bench/bench_identification.py [--log FILE] [--config TOML] [--repeat 3] [--root DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", default=os.path.join(ROOT, "tests", "data", "replay-case3.mcap"))
    ap.add_argument("--config", help="the service config for an imported log (default: the PX4 quad's example)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--root", default=ROOT, help="the checkout to import the project from")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat: at least 1")
    sys.path.insert(0, os.path.abspath(args.root))
    from pathlib import Path

    from companion.analysis.calibrate import flight_data_from_log
    from companion.analysis.replay import replay
    from companion.estimation import identification
    from companion.estimation.ukf import UkfConfig, WindUKF
    from companion.fleet.flight import flight_config

    src = Path(args.log)
    with tempfile.TemporaryDirectory() as tmp:
        frames = src
        config_text = ""
        if src.suffix.lower() in (".ulg", ".bin", ".tlog"):
            from companion.importers import import_log

            frames = Path(tmp) / "imported.mcap"
            import_log(src, frames)
            config_text = Path(args.config or os.path.join(args.root, "companion", "data", "px4-quad.toml")).read_text()
        elif args.config:
            config_text = Path(args.config).read_text()
        cfg = flight_config(config_text, frames if frames != src else None)
        replayed = Path(tmp) / "replayed.mcap"
        replay(str(frames), str(replayed), cfg, config_text, progress=False)
        data, initial = flight_data_from_log([str(replayed)], cfg.airframe, cfg.link)
    noise = cfg.estimator.ukf_config().noise
    kinematic = WindUKF(cfg.airframe, initial, UkfConfig(kinematic=True, noise=noise), record_history=True)
    runs = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        identification.states_for_identification(data, cfg.airframe, initial, noise)
        runs.append(time.perf_counter() - t0)
    n = len(data.t_s)
    print(f"bench_identification: {platform.node() or 'this machine'}, {os.cpu_count()} CPUs, Python "
          f"{platform.python_version()}; project from {os.path.abspath(args.root)}")
    print(f"  {src.name}: {n} IMU samples, {len(data.gps_t_s)} fixes; the IMU interval: {kinematic.kernel}")
    print(f"  states_for_identification: median {statistics.median(runs):.2f} s (runs "
          f"{', '.join(f'{r:.2f}' for r in runs)}), {statistics.median(runs) / n * 1e6:.0f} us per sample")
    print("command: python bench/bench_identification.py " + " ".join(sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
