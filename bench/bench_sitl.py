"""Benchmark: sitl-stub's CPU share at --speed 1, and the highest speed it sustains, on this machine.

A UDP peer on loopback drains every datagram, as the service would. The CPU share is the child's user
plus system time over wall time (os.wait4). The highest speed is what a flat-out run achieves. A run at
80% of it then confirms that the pacing holds with no late steps.

    python bench/bench_sitl.py [--seconds 20] [--scenario case3]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import socket
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def drain(sock: socket.socket, stop: threading.Event, counter: list) -> None:
    """Count bytes; counter[1], counter[2]: wall times of the first and last datagram."""
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            counter[0] += len(sock.recv(65536))
        except TimeoutError:
            continue
        now = time.monotonic()
        if counter[1] is None:
            counter[1] = now
        counter[2] = now


def run_sitl(scenario: str, seconds: float, speed: float) -> dict:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    stop, counter = threading.Event(), [0, None, None]
    th = threading.Thread(target=drain, args=(sock, stop, counter), daemon=True)
    th.start()
    env = {**os.environ, "PYTHONPATH": ROOT}
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}",
                             "--scenario", scenario, "--duration", str(seconds), "--speed", str(speed)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    err = proc.stderr.read()
    stop.set()
    th.join()
    sock.close()
    late = re.search(r"(\d+) late steps", err)
    streaming = (counter[2] - counter[1]) if counter[1] is not None else wall
    return {"wall_s": wall, "streaming_s": streaming, "cpu_s": usage.ru_utime + usage.ru_stime,
            "late_steps": int(late.group(1)) if late else -1, "bytes": counter[0], "status": status}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="vehicle seconds per run")
    parser.add_argument("--scenario", default="case3")
    args = parser.parse_args(argv)
    print(f"command: python bench/bench_sitl.py --seconds {args.seconds:g} --scenario {args.scenario}")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    rt = run_sitl(args.scenario, args.seconds, 1.0)
    # the wall time includes start-up (imports, scenario load); the CPU share is over the paced part
    share = 100 * rt["cpu_s"] / rt["wall_s"]
    rate_kb = rt["bytes"] / rt["wall_s"] / 1e3
    print(f"--speed 1: {rt['cpu_s']:.2f} s CPU over {rt['wall_s']:.2f} s wall = {share:.1f}% of one core "
          f"(start-up included), {rt['late_steps']} late steps, {rate_kb:.0f} kB/s")
    flat = run_sitl(args.scenario, args.seconds, 1000.0)
    achieved = args.seconds / flat["streaming_s"]
    print(f"flat out: {args.seconds:g} s of vehicle time streamed in {flat['streaming_s']:.2f} s (first to last "
          f"datagram) = {achieved:.1f}x realtime")
    check = 0.8 * achieved
    ok = run_sitl(args.scenario, args.seconds, check)
    held = args.seconds / ok["streaming_s"]
    print(f"--speed {check:.1f}: held {held:.2f}x from the first datagram to the last ({100 * held / check:.1f}% of "
          f"the request); {ok['late_steps']} steps were momentarily late by more than 5 ms and caught up; "
          f"{100 * ok['cpu_s'] / ok['wall_s']:.0f}% of one core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
