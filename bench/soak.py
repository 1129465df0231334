"""Soak: a long flight through the service with logging, at a multiple of realtime; memory, loss and the log.

sitl-stub flies gusty-figure8 at ``--speed`` (IMU 200 Hz, motors 50 Hz, GPS 10 Hz of vehicle time) to
`companion run` over UDP loopback for ``--minutes`` of wall time. Every 10 s the service's resident
memory (VmRSS) is read. At the end: the memory growth from the end of the warm-up (``--warmup-minutes``)
to the end, the frames lost (the SITL's sent count minus the service's received count), and whether the
log is complete (every file has its summary, and its raw frames are as many as the service received).
Issue 8's targets: growth at most 5 MB, zero frames lost, the log complete, for 60 minutes at 4x.

    python bench/soak.py [--minutes 60] [--speed 4]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_service import frame_counts, free_udp_port  # noqa: E402  (bench/ is a folder of scripts)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def udp_receive_buffer_errors() -> int:
    """The kernel's count of UDP datagrams dropped for a full receive buffer, machine-wide (Linux)."""
    lines = [line.split() for line in Path("/proc/net/snmp").read_text().splitlines() if line.startswith("Udp:")]
    return int(lines[1][lines[0].index("RcvbufErrors")]) if len(lines) == 2 else -1


def _read_all(fh) -> str:
    fh.seek(0)
    return fh.read()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--speed", type=float, default=4.0)
    ap.add_argument("--warmup-minutes", type=float, default=2.0)
    args = ap.parse_args(argv)
    env = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
    port = free_udp_port()
    logs = Path(tempfile.mkdtemp(prefix="soak-"))
    # stderr to files, not pipes: an hour of events must not fill a pipe nobody reads until the end
    svc_err, sitl_err_file = (tempfile.TemporaryFile("w+") for _ in range(2))
    udp_drops_before = udp_receive_buffer_errors()
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{port}",
                            "--log-dir", str(logs)], env=env, stderr=svc_err, text=True)
    time.sleep(1.5)
    vehicle_s = args.minutes * 60.0 * args.speed
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario",
                             "gusty-figure8", "--duration", str(vehicle_s), "--speed", str(args.speed)], env=env,
                            stderr=sitl_err_file, text=True)
    t0 = time.monotonic()
    samples = []
    while sitl.poll() is None:
        time.sleep(10.0)
        samples.append((time.monotonic() - t0, rss_kb(svc.pid)))
    time.sleep(1.0)
    svc.send_signal(signal.SIGTERM)
    svc.wait(timeout=120)
    udp_drops = udp_receive_buffer_errors() - udp_drops_before
    sitl_err, err = (_read_all(f) for f in (sitl_err_file, svc_err))
    sent, received, summary = frame_counts(sitl_err, err)
    after_warmup = [kb for t, kb in samples if t >= args.warmup_minutes * 60.0]
    growth_mb = (after_warmup[-1] - after_warmup[0]) / 1024.0 if len(after_warmup) > 1 else float("nan")
    peak_mb = max(kb for _, kb in samples) / 1024.0 if samples else float("nan")

    from mcap.reader import make_reader

    files = sorted(logs.glob("*.mcap"))
    raw, complete = 0, True
    for path in files:
        with path.open("rb") as fh:
            reader = make_reader(fh)
            summ = reader.get_summary()
            if summ is None or summ.statistics is None:
                complete = False
                continue
            ids = [cid for cid, ch in summ.channels.items() if ch.topic == "/mavlink/in"]
            raw += sum(summ.statistics.channel_message_counts.get(cid, 0) for cid in ids)
    complete = complete and raw == received
    print(f"command: python bench/soak.py --minutes {args.minutes:g} --speed {args.speed:g}")
    print(f"{args.minutes:g} min of wall time at {args.speed:g}x: {vehicle_s / 3600:.2f} h of vehicle time")
    print(f"resident memory: {after_warmup[0] / 1024 if after_warmup else float('nan'):.1f} MB after the "
          f"{args.warmup_minutes:g} min warm-up, {after_warmup[-1] / 1024 if after_warmup else float('nan'):.1f} MB "
          f"at the end: growth {growth_mb:+.2f} MB (target at most 5); peak {peak_mb:.1f} MB")
    print(f"frames: SITL sent {sent}, service received {received}: lost {sent - received} (target 0); "
          f"UDP receive-buffer drops on the whole machine meanwhile (/proc/net/snmp RcvbufErrors): {udp_drops}")
    print(f"log: {len(files)} file(s), {raw} raw frames in their summaries; complete: {'yes' if complete else 'NO'}")
    print(summary or err[-2000:])
    print("RSS samples (min, MB): " + " ".join(f"{t / 60:.0f}:{kb / 1024:.1f}" for t, kb in samples[::6]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
