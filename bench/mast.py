"""The service on the one real flight with a wind reference: a DJI Phantom 4 RTK beside a sonic-anemometer
mast (../shared/data/real-flights/dji-phantom4-mast/), issue 24.

The pipeline a user runs: ``companion import`` of the tlog (every frame kept, ESC_STATUS included),
``companion calibrate --reference-wind`` on the flight's first ``--calibrate-s`` seconds (200: the mast's
wind known there), then the service on the whole flight with the vehicle's config
(companion/data/dji-phantom4-rtk.toml) and that airframe: ``companion replay`` and, with ``--live``,
``companion run`` on UDP fed the tlog's frames at ``--speed`` times their pace (the two must agree sample
for sample). Scored on the rest of the flight (companion.analysis.reference_wind: block means of 10 s and
60 s, the last block shorter, as the README's figures), beside DJI's own estimator, assuming no wind,
and the mast's own spread (its 21.3 m sonic against its 14.7 m one). ``--no-ess`` runs it all without
EXTENDED_SYS_STATE (a vehicle that never says it is in the air).

    python bench/mast.py [--no-ess] [--live] [--speed 20] [--out DIR]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's companion, not whichever one is installed
os.environ.setdefault("MAVLINK20", "1")

from companion.analysis.reference_wind import (  # noqa: E402
    ReferenceWind,
    WindSeries,
    constant_series,
    load_reference_wind,
    score_against_reference,
    wind_series,
)
from companion.importers import import_log  # noqa: E402
from companion.logs.reader import read_messages  # noqa: E402
from companion.logs.scan import topic_messages  # noqa: E402

FLIGHT = ROOT.parent / "shared" / "data" / "real-flights" / "dji-phantom4-mast"
TLOG = FLIGHT / "FLY139__20210420_092926__Hover.tlog"
REFERENCE = FLIGHT / "FLY139__20210420_092926__Hover.reference.csv"
CONFIG = ROOT / "companion" / "data" / "dji-phantom4-rtk.toml"
MSG_EXTENDED_SYS_STATE = 245
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "MAVLINK20": "1"}


def tlog_without(src: Path, dst: Path, msg_id: int) -> int:
    """A copy of a tlog (8-byte big-endian microseconds, then the frame) without the frames of ``msg_id``;
    the frames dropped."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(src), dialect="ardupilotmega", robust_parsing=True)
    dropped = 0
    with open(dst, "wb") as out:
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                continue
            frame = bytes(m.get_msgbuf())
            mid = int.from_bytes(frame[7:10], "little") if frame[0] == 0xFD else frame[5]
            if mid == msg_id:
                dropped += 1
                continue
            out.write(struct.pack(">Q", int(round(m._timestamp * 1e6))) + frame)
    return dropped


def run(cmd: list[str]) -> str:
    done = subprocess.run([sys.executable, "-m", "companion", *cmd], env=ENV, capture_output=True, text=True,
                          timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"companion {' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return done.stdout


def send_paced(mcap: Path, port: int, speed: float) -> int:
    """Every logged frame to the port, one datagram each, at ``speed`` times the log's own pace."""
    frames = list(topic_messages(str(mcap), "/mavlink/in"))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0_log, t0 = frames[0][0], time.monotonic()
    for log_ns, data in frames:
        lag = t0 + (log_ns - t0_log) * 1e-9 / speed - time.monotonic()
        if lag > 0:
            time.sleep(lag)
        sock.sendto(data, ("127.0.0.1", port))
    sock.close()
    return len(frames)


def udp_bound(port: int) -> bool:
    hexport = f"{port:04X}"
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            rows = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        if any(r.split()[1].endswith(":" + hexport) for r in rows):
            return True
    return False


def live(mcap: Path, config: Path, airframe: Path, out: Path, speed: float) -> list[Path]:
    """``companion run`` on UDP fed the log's frames at ``speed``: the live logs."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(config), "--airframe",
                            str(airframe), "--connect", f"udpin:127.0.0.1:{port}", "--log-dir", str(out)], env=ENV,
                           stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not udp_bound(port):
            if svc.poll() is not None or time.monotonic() - t0 > 60:
                raise RuntimeError("companion run did not start")
            time.sleep(0.05)
        send_paced(mcap, port, speed)
        time.sleep(2.0)
    finally:
        svc.send_signal(signal.SIGTERM)
        _, err = svc.communicate(timeout=60)
    if svc.returncode != 0 or "Traceback" in err:
        raise RuntimeError(f"companion run failed:\n{err[-3000:]}")
    return sorted(out.glob("*.mcap"))


def series_of(paths: list[Path]) -> WindSeries:
    import numpy as np

    parts = [wind_series(p) for p in paths]
    return WindSeries(*(np.concatenate([getattr(s, f) for s in parts]) for f in
                        ("t_s", "wind_ned_mps", "sigma_ned_mps", "valid", "valid_vertical")))


def events_of(paths: list[Path]) -> list[str]:
    return [p["text"] for path in paths for _, _, p in read_messages(str(path), ("/events",))]


def mast_run(out: Path, ess: bool = True, with_live: bool = False, speed: float = 20.0, calibrate_s: float = 200.0,
             config: Path = CONFIG) -> dict:
    """The pipeline of the module docstring; a dict of what it measured."""
    out.mkdir(parents=True, exist_ok=True)
    tlog = TLOG
    if not ess:
        tlog = out / "flight-no-ess.tlog"
        tlog_without(TLOG, tlog, MSG_EXTENDED_SYS_STATE)
    mcap = out / "flight.mcap"
    result = import_log(tlog, mcap)
    ref = load_reference_wind(REFERENCE)
    t0 = float(ref.t_s[0])
    t_cal = t0 + calibrate_s
    airframe = out / "airframe.toml"
    cal_text = run(["calibrate", str(mcap), "--config", str(config), "--reference-wind", str(REFERENCE),
                    "--window", f":{t_cal:g}", "--out", str(airframe)])
    replayed = out / "replayed.mcap"
    run(["replay", str(mcap), "--config", str(config), "--airframe", str(airframe), "--out", str(replayed)])
    series = series_of([replayed])
    report = {"frames": dict(result.frames), "calibration": cal_text, "t_from_s": t_cal, "ess": ess,
              "score": score_against_reference(series, ref, t_cal), "events": events_of([replayed])}
    report["resets"] = sum("estimator reset" in e for e in report["events"])
    report["peers"] = peers(ref, t_cal)
    if with_live:
        logs = live(mcap, config, airframe, out / "live", speed)
        lv = series_of(logs)
        same = (len(lv.t_s) == len(series.t_s) and bool((lv.t_s == series.t_s).all())
                and bool((lv.wind_ned_mps == series.wind_ned_mps).all()))
        report["live_identical"] = same
        report["live_records"] = len(lv.t_s)
        report["live_score"] = score_against_reference(lv, ref, t_cal)
    report["replay_records"] = len(series.t_s)
    report["replayed"], report["airframe"] = replayed, airframe
    return report


def peers(ref: ReferenceWind, t_from_s: float) -> dict:
    """The README's comparisons on the same window: DJI's estimate, no wind, the mast against itself."""
    import numpy as np

    n = len(ref.t_s)
    dji = ref.column_wind("dji_")
    hi, lo = ref.column_wind("_2130cm"), ref.column_wind("_1470cm")
    out = {"no wind": score_against_reference(constant_series(ref.t_s, [0.0, 0.0, 0.0]), ref, t_from_s)}
    if dji is not None:
        out["DJI's onboard estimator"] = score_against_reference(
            WindSeries(ref.t_s, dji, np.zeros((n, 3)), np.ones(n, bool), np.ones(n, bool)), ref, t_from_s)
    if hi is not None and lo is not None:
        out["the mast's 21.3 m sonic against its 14.7 m"] = score_against_reference(
            WindSeries(ref.t_s, hi, np.zeros((n, 3)), np.ones(n, bool), np.ones(n, bool)),
            ReferenceWind(ref.t_s, lo), t_from_s)
    return out


def _f(x: float, fmt: str = "{:.2f}") -> str:
    return "n/a" if x is None or not math.isfinite(x) else fmt.format(x)


def _row(name: str, s) -> str:
    h, v = s.horizontal, s.vertical
    return (f"| {name} | {_f(h[10].rmse_mps)} | {_f(h[60].rmse_mps)} | {s.valid_share:.0%} | "
            f"{_f(h[10].coverage, '{:.0%}')} of {h[10].scored} | {_f(h[10].coverage_bare, '{:.0%}')} | "
            f"{s.valid_vertical_share:.0%} | {_f(v[10].rmse_mps)} |")


def table(report: dict) -> list[str]:
    s = report["score"]
    lines = [f"scored t={s.t_from_s:.0f}-{s.t_to_s:.0f} s of the vehicle clock (calibrated against the mast before)",
             "| estimate | 10 s RMSE | 60 s RMSE | valid | 10 s blocks in 2 sigma (+0.4) | in its own 2 sigma | "
             "vertical valid | vertical 10 s RMSE |", "| --- | --- | --- | --- | --- | --- | --- | --- |",
             _row("companion-wind (replay)", s)]
    if "live_score" in report:
        lines.append(_row("companion-wind (live, UDP)", report["live_score"]))
    for name, p in report["peers"].items():
        lines.append(f"| {name} | {_f(p.horizontal[10].rmse_mps)} | {_f(p.horizontal[60].rmse_mps)} | | | | | "
                     f"{_f(p.vertical[10].rmse_mps)} |")
    lines.append(f"divergence resets: {report['resets']}; /wind records: {report['replay_records']}")
    if "live_identical" in report:
        lines.append(f"live against replay: {'identical' if report['live_identical'] else 'DIFFERENT'} "
                     f"({report['live_records']} and {report['replay_records']} records)")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-ess", action="store_true", help="without EXTENDED_SYS_STATE")
    ap.add_argument("--live", action="store_true", help="also companion run on UDP, against the replay")
    ap.add_argument("--speed", type=float, default=20.0, help="the live feed's pace, times the log's")
    ap.add_argument("--config", type=Path, default=CONFIG)
    ap.add_argument("--calibrate-s", type=float, default=200.0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if not TLOG.is_file():
        print(f"the mast flight is not here ({FLIGHT})", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="mast-"))
    t = time.monotonic()
    report = mast_run(out, ess=not args.no_ess, with_live=args.live, speed=args.speed,
                      calibrate_s=args.calibrate_s, config=args.config)
    print(report["calibration"].rstrip())
    print()
    for line in table(report):
        print(line)
    print(f"\n{platform.node()}, {time.strftime('%Y-%m-%d %H:%M')}, {time.monotonic() - t:.0f} s; files in {out}")
    print("measured by: python bench/mast.py" + (" --no-ess" if args.no_ess else "") + (" --live" if args.live else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
