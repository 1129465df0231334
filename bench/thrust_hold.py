"""How far the true thrust wanders from the last motor report, against the filter's model of it.

The service holds the thrust of the last SERVO_OUTPUT_RAW until the next one, and when the motor stream
is gone it holds it for as long as the stream is gone. ``NavNoise.thrust_hold_var`` says how uncertain
that held thrust is at a given age. This flies ``sitl-stub`` (the MAVLink SITL, realistic sensors: PWM
at 50 Hz, physical motors) with its truth log and prints, per age of the report:

- the RMS of (realised thrust - thrust of the last reported PWM), at every 200 Hz step, for the ages
  a stream of ``--motor-hz`` reports produces (the truth's 200 Hz outputs decimated to it);
- the RMS change of the realised thrust over longer lags (what a lost motor stream holds);
- the model's standard deviation at that age, ``sqrt(min(q_T a + (r_T a)^2, sigma_max^2))``.

    python bench/thrust_hold.py [--scenario case3] [--duration 60] [--speed 8] [--motor-hz 50]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from companion.estimation.nav_models import NavNoise  # noqa: E402
from companion.logs.reader import read_messages  # noqa: E402
from companion.model.airframe import Airframe  # noqa: E402

WARM_UP_S = 2.0


def fly(scenario: str, duration_s: float, speed: float, truth: str) -> None:
    env = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
    # nobody listens on the port: the truth log is what is wanted
    subprocess.run([sys.executable, "-m", "sitl_stub", "--connect", "udpout:127.0.0.1:9", "--scenario", scenario,
                    "--duration", str(duration_s), "--speed", str(speed), "--truth", truth],
                   env=env, check=True, capture_output=True, timeout=3600)


def read_truth(path: str):
    t, thrust, t_report, pwm = [], [], [], []
    for topic, _, r in read_messages(path, ("/truth/state", "/truth/motors")):
        if topic == "/truth/state":
            t.append(r["t_s"])
            thrust.append(r["thrust_n"])
        else:
            t_report.append(r["t_s"])
            pwm.append(r["pwm_us"])
    return np.array(t), np.array(thrust), np.array(t_report), np.array(pwm)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="case3")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--speed", type=float, default=8.0)
    ap.add_argument("--motor-hz", type=float, default=50.0, help="the SERVO_OUTPUT_RAW rate to emulate")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        truth = os.path.join(tmp, "truth.mcap")
        fly(args.scenario, args.duration, args.speed, truth)
        t, thrust, t_report, pwm = read_truth(truth)
    # a stream at --motor-hz sends the outputs of the first step of each of its periods
    period = np.floor(t_report * args.motor_hz + 1e-6)
    sent = np.r_[True, np.diff(period) > 0]
    t_report, pwm = t_report[sent], pwm[sent]
    motors = Airframe().motors
    held = np.array([motors.pwm_to_wrench(p)[0] for p in pwm])
    keep = t >= WARM_UP_S
    k = np.searchsorted(t_report, t + 1e-9, side="right") - 1
    keep &= k >= 0
    age = t[keep] - t_report[k[keep]]
    err = thrust[keep] - held[k[keep]]
    noise = NavNoise()

    def model_std(a: float) -> float:
        return float(np.sqrt(noise.thrust_hold_var(a, a)))  # dt = age: the per-report variance, not inflated

    print(f"sitl-stub {args.scenario}, {args.duration:.0f} s at --speed {args.speed:g}; {len(t_report)} motor "
          f"reports; mean thrust {thrust[keep].mean():.2f} N")
    print(f"model: q_T {noise.thrust_hold_q_n2ps} N^2/s, r_T {noise.thrust_hold_rate_nps} N/s, "
          f"sigma_max {noise.thrust_hold_max_std_n} N\n")
    print(f"held report ({args.motor_hz:g} Hz stream)     realised - held thrust")
    print("  age (ms)    steps   mean (N)   RMS (N)   model std (N)")
    edges = np.arange(0.0, 1.0 / args.motor_hz + 0.0051, 0.005)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (age >= lo - 1e-9) & (age < hi - 1e-9)
        if m.sum() > 50:
            rms = np.sqrt(np.mean(err[m] ** 2))
            print(f"  {lo * 1e3:4.0f}-{hi * 1e3:<4.0f} {m.sum():8d}   {err[m].mean():+7.3f}   {rms:7.3f}"
                  f"   {model_std(float(age[m].mean())):9.3f}")
    print("\nstream lost (held for the lag)  realised thrust change")
    print("  lag (s)    RMS (N)   largest (N)   model std (N)")
    dt = float(np.median(np.diff(t)))
    tk = thrust[t >= WARM_UP_S]
    for lag in (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0):
        n = int(round(lag / dt))
        if n < len(tk):
            d = tk[n:] - tk[:-n]
            print(f"  {lag:5.2f}   {np.sqrt(np.mean(d ** 2)):8.3f}   {np.abs(d).max():10.3f}   {model_std(lag):9.3f}")
    print(f"\nmeasured on {platform.machine()}, Python {platform.python_version()}: "
          f"python bench/thrust_hold.py --scenario {args.scenario} --duration {args.duration:g} --speed {args.speed:g} "
          f"--motor-hz {args.motor_hz:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
