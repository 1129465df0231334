"""``companion demo``: the whole chain on loopback, with the SITL's truth to score it.

sitl-stub flies the scenario and sends to the service over UDP. The service runs in this process,
as ``companion run`` would, and prints a line of wind every second. At the end the WIND_COV messages
it actually sent (read back from its own log) are matched to the SITL's truth by ``time_usec``, and
their RMSE is printed per axis, and beside it the RMSE, NEES and 2-sigma coverage of every estimator step
the service logged (``/wind``). The logs and the truth file stay in the output folder.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.analysis.review import FlightLog, truth_figures, truth_series
from companion.analysis.scoring import score
from companion.service.app import WindService
from companion.service.config import ServiceConfig

PAPER_UKF = {"case1": [0.6238, 0.8461, 1.2511], "case2": [0.4525, 0.6863, 1.0530], "case3": [0.6694, 0.4964, 1.2463]}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_demo(scenario: str, speed: float, out_dir: str, seed: int = 0, duration: float | None = None) -> int:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth = out / "truth.mcap"
    port = _free_udp_port()
    cmd = [sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario", scenario,
           "--speed", str(speed), "--truth", str(truth), "--seed", str(seed)]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    # the service flies calibrated: the airframe file an operator gets from `companion calibrate` holds the
    # scenario's airframe and its fixed force disturbance Delta1 (docs/estimator.md: without it, the
    # vertical wind absorbs Delta1's -1 N)
    from sitl_stub.scenario import load_scenario

    sc = load_scenario(scenario)
    cfg = ServiceConfig(airframe=sc.airframe.with_changes(disturbance_force_ned_n=sc.force_dist_ned_n).exactly_known())
    # the SITL stamps its fixes as PX4 does (their publish time): the delay is its receiver's latency, as
    # companion setup reads it from EKF2_GPS_DELAY
    cfg = replace(cfg, link=replace(cfg.link, connect=f"udpin:127.0.0.1:{port}", gps_delay_s=sc.gps.latency_s),
                  estimator=replace(cfg.estimator, gps_pos_noise_m=sc.gps.pos_noise_m,
                                    gps_alt_noise_m=sc.gps.alt_noise_m,
                                    fusion_horizon_s=max(0.02, sc.gps.latency_s + 0.02)))
    service = WindService(cfg, str(out / "logs"))
    print(f"demo: sitl-stub flies {scenario} at {speed:g}x; the service listens on udp {port}; output in {out}")
    print("demo: the service is configured with the scenario's airframe and Delta1, as after calibration")

    async def main() -> None:
        stop = asyncio.Event()
        runner = asyncio.create_task(service.run(stop))
        await asyncio.sleep(0.3)
        sitl = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "MAVLINK20": "1"})
        last = time.monotonic()
        while sitl.poll() is None:
            await asyncio.sleep(0.1)
            if time.monotonic() - last >= 1.0:
                last = time.monotonic()
                _live_line(service)
        await asyncio.sleep(0.5)  # the last frames in flight
        stop.set()
        await runner
        if sitl.returncode != 0:
            print(f"demo: sitl-stub failed: {sitl.stderr.read()[-2000:]}", file=sys.stderr)

    asyncio.run(main())
    res = score(service.log.files, truth)
    print(f"\nStreamed WIND_COV against the SITL truth ({res['messages']} messages, {res['valid']} with a horizontal "
          f"wind, {res['valid_vertical']} with a vertical; {res['scored']} scored after the first second):")
    paper = PAPER_UKF.get(scenario)
    print(f"  {'':22s} {'N':>8s} {'E':>8s} {'D':>8s}")
    print(f"  {'RMSE where claimed, m/s':22s} " + " ".join(f"{x:8.3f}" for x in res["rmse"])
          + ("" if res["valid_vertical"] else "   (D: the vertical not claimed, the service says why)"))
    if paper:
        print(f"  {'paper UKF (filtered)':22s} " + " ".join(f"{x:8.3f}" for x in paper))
        print("  (the paper's rates: GPS 200 Hz, no latency; the SITL here: the scenario's sensors, physical motors)")
    # every estimator step the service logged (/wind, 200 Hz): the same filter, scored on far more samples
    # than the 10 Hz stream of a short demo, with its own uncertainty checked
    logged = truth_figures(FlightLog.read([str(p) for p in service.log.files]), truth_series(str(truth)))
    if logged:
        print(f"  {'logged, every step':22s} " + " ".join(f"{x:8.3f}" for x in logged["rmse"])
              + f"   ({logged['samples']} estimator steps after the first second, valid or not)")
        print(f"  {'logged, where valid':22s} " + " ".join(f"{x:8.3f}" for x in logged["rmse_valid"])
              + f"   (horizontal valid {100 * logged['valid_share']:.0f}% of the steps, vertical "
              f"{100 * logged['valid_vertical_share']:.0f}%)")
        cover = " / ".join(f"{100 * c:.0f}%" for c in logged["coverage_2sigma"])
        cover_valid = " / ".join("n/a" if c != c else f"{100 * c:.0f}%" for c in logged["coverage_2sigma_valid"])
        print(f"  {'':22s} NEES {logged['nees_mean']:.2f} (3 is consistent); inside 2 sigma {cover} (every step), "
              f"{cover_valid} (where valid)")
    print(f"\nLogs: {', '.join(str(p) for p in service.log.files)}; truth: {truth}")
    print("Rejections:", dict(service.ingest.rejections) or "none")
    return 0


def _live_line(service: WindService) -> None:
    est = service.estimator
    if est is None:
        print("  waiting for the vehicle (GPS fix and IMU)...", flush=True)
        return
    w = est.mean.wind_ned
    sd = np.sqrt(np.maximum(np.diag(est.wind_cov), 0.0))
    from companion.model.geo import wind_from_direction_deg

    speed = math.hypot(w[0], w[1])
    flag = "valid" if est.wind_valid else "settling"
    print(f"  t={est.t_s:6.1f} s  wind N {w[0]:+6.2f} E {w[1]:+6.2f} D {w[2]:+6.2f} m/s "
          f"(± {sd[0]:.2f} {sd[1]:.2f} {sd[2]:.2f}); {speed:4.1f} m/s from {wind_from_direction_deg(w):5.1f} deg; "
          f"{flag}", flush=True)
