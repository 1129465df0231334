"""Benchmark: the service's CPU share, IMU-to-estimate latency, and frame loss, against sitl-stub at realtime.

sitl-stub flies gusty-figure8 at --speed 1 (IMU 200 Hz, motors 50 Hz, GPS 10 Hz) to `companion run`
over UDP loopback, with logging on. The service's CPU share is its process CPU time over its wall time
(start-up included). The latency is measured inside the service, from the arrival of the datagram
holding an IMU frame to the end of the estimator step on it (p99 over all samples). Frames lost are the
SITL's sent count minus the service's received count. Both processes print their counts when they stop.

With ``--foxglove`` the live view is on (issue 26): with no client, or ``--client`` one Foxglove client
(@foxglove/ws-protocol under Node: tests/foxglove_reader/ws_client.mjs) subscribed to the wind, the
location, the estimator, the health and the events for the whole flight; ``--stall S`` has it stop reading
for S seconds from 10 s in (the service must keep its rates and lose no log record).

    python bench/bench_service.py [--minutes 10] [--foxglove [--client [--stall 60]]] [--writer foxglove-sdk]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_SENT = re.compile(r"sent ([^;]*);")  # sitl-stub's stop line: "sent NAME count, NAME count, ...;"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def frame_counts(sitl_stderr: str, service_stderr: str) -> tuple[int, int, str]:
    """(frames the SITL sent, command acks included; frames the service received; its stop line)."""
    summary = [line for line in service_stderr.splitlines() if "stopped" in line]
    sent = sum(int(pair.rsplit(" ", 1)[1]) for line in _SENT.findall(sitl_stderr) for pair in line.split(", ")
               if pair.strip())
    received = int(re.search(r"(\d+) frames in", summary[-1]).group(1)) if summary else -1
    return sent, received, summary[-1] if summary else ""


def thread_cpu_s(pid: int) -> list[tuple[str, float]]:
    """(name, user + system CPU s) of each thread of ``pid``, from /proc (Linux; [] elsewhere): the main thread,
    then the others by thread id (the logbook's writer, the live view's server, the SDK's and the runtime's)."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out = []
    try:
        tids = sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return []
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out.append(("main" if tid == pid else f"thread {tid}", (int(fields[11]) + int(fields[12])) / tick))
    return out


def last_live_health(log_dir: str) -> dict:
    """The ``foxglove`` part of the last /health record of the service's log."""
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    from companion.logs.reader import read_messages

    last: dict = {}
    for path in sorted(p for p in os.listdir(log_dir) if p.endswith(".mcap")):
        for _, _, payload in read_messages(os.path.join(log_dir, path), ("/health",)):
            last = payload.get("foxglove") or last
    return last


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--foxglove", action="store_true", help="the live view on (127.0.0.1, a free port)")
    parser.add_argument("--client", action="store_true", help="with --foxglove: one Foxglove client subscribed")
    parser.add_argument("--stall", type=float, default=0.0, help="with --client: it stops reading this long")
    parser.add_argument("--writer", choices=("mcap", "foxglove-sdk"), default="mcap",
                        help="the log's MCAP writer ([logging] writer)")
    args = parser.parse_args(argv)
    env = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
    port = free_udp_port()
    logs = tempfile.mkdtemp(prefix="bench-service-")
    t0 = time.monotonic()
    ws_port = free_tcp_port()
    live = ["--foxglove", f"127.0.0.1:{ws_port}"] if args.foxglove else []
    if args.writer != "mcap":
        config = os.path.join(logs, "writer.toml")
        with open(config, "w") as fh:
            fh.write(f'[logging]\nwriter = "{args.writer}"\n')
        live += ["--config", config]
    svc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{port}",
                            "--log-dir", logs] + live, env=env, stderr=subprocess.PIPE, text=True)
    time.sleep(1.5)
    seconds = args.minutes * 60.0
    client = None
    if args.client:
        # its lines to a file: a pipe nobody reads until the end fills, and the client would stall on it
        client_out = open(os.path.join(logs, "client.jsonl"), "w")
        client = subprocess.Popen(["node", os.path.join(ROOT, "tests", "foxglove_reader", "ws_client.mjs"),
                                   f"ws://127.0.0.1:{ws_port}", "/wind,/gps,/estimator,/health,/events",
                                   str(seconds)] + (["10", str(args.stall)] if args.stall else []),
                                  stdout=client_out, stderr=subprocess.DEVNULL, text=True)
    sitl = subprocess.run([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario",
                           "gusty-figure8", "--duration", str(seconds), "--speed", "1"], env=env,
                          stderr=subprocess.PIPE, text=True)
    received_live = None
    if client is not None:
        client.wait(timeout=seconds + 60)
        client_out.close()
        with open(client_out.name) as fh:
            received_live = sum(1 for line in fh if line.startswith('{"topic"'))
    time.sleep(1.0)
    threads = thread_cpu_s(svc.pid)
    svc.send_signal(signal.SIGTERM)
    _, status, usage = os.wait4(svc.pid, 0)
    wall = time.monotonic() - t0
    err = svc.stderr.read()
    sent, received, summary = frame_counts(sitl.stderr, err)
    lat = re.search(r"to estimate median \d+ us p99 (\d+) us", summary)
    step = re.search(r"estimator step median (\d+) us(?: p99 (\d+) us)?", summary)
    cpu = usage.ru_utime + usage.ru_stime
    flags = (" --foxglove" if args.foxglove else "") + (" --client" if args.client else "") + \
        (f" --stall {args.stall:g}" if args.stall else "") + \
        (f" --writer {args.writer}" if args.writer != "mcap" else "")
    print(f"command: python bench/bench_service.py --minutes {args.minutes:g}{flags}")
    live_said = ("; live view on, " + ("one client" if args.client else "no client")) if args.foxglove else ""
    live_said += f"; the {args.writer} writer" if args.writer != "mcap" else ""
    print(f"service CPU {cpu:.1f} s over {wall:.1f} s wall = {100 * cpu / wall:.1f}% of one core "
          f"(IMU 200 Hz, motors 50 Hz, GPS 10 Hz, attitude 50 Hz, logging on{live_said})")
    if received_live is not None:
        print(f"the Foxglove client received {received_live} messages"
              + (f" (it stopped reading for {args.stall:g} s)" if args.stall else ""))
    print(f"IMU arrival to estimate p99: {lat.group(1) if lat else '?'} us (target 1000)")
    if step:
        print(f"the filter's step in the service: median {step.group(1)} us (target 40), "
              f"p99 {step.group(2) or '?'} us (target 150)")
    print(f"frames: SITL sent {sent} (including command acks), service received {received}; lost {sent - received}")
    if threads:
        print("the service's threads, CPU s (by thread id; main first): "
              + ", ".join(f"{name} {t:.2f}" for name, t in threads))
    if args.foxglove:
        live_health = last_live_health(logs)
        if live_health:
            print(f"/health's live view at the end: {sum(live_health.get('sent', {}).values())} records handed to "
                  f"it, {sum(live_health.get('dropped', {}).values())} dropped for a slow client")
    print(summary or err[-2000:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
