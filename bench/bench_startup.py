"""Benchmark: the service's start-up, from process start to the first HEARTBEAT it sends (issue 16: at most
1.0 s here, with the bytecode cache warm; the cold start, without one, measured and stated).

`companion run --connect udpout:127.0.0.1:PORT` is started as a systemd unit would start it, and the time
from just before the process is spawned to the first HEARTBEAT received on PORT is taken. Where the vehicle
receives it (issue 25, point 16): ``companion run --connect udpin:127.0.0.1:PORT`` with a peer that plays the
vehicle, sending its own HEARTBEAT every 20 ms from before the spawn, and the time to the first of the
service's HEARTBEATs that peer receives (a listening link learns its peer from the vehicle's frames). Warm: the tree's
bytecode cache as it is (each tree is started once first to fill it). Cold: a fresh, empty
PYTHONPYCACHEPREFIX, so that every module of ours and of the libraries is compiled again (the OS file cache
is not dropped: that needs the machine's root). With ``--ref REV`` the same is measured for an earlier commit
in a temporary git worktree, alternately with this tree, so that a slow spell of this shared VM falls on both.

    python bench/bench_startup.py [--runs 7] [--ref REV]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _spawn(tree: Path, cold: bool, connect: str, tmp: str) -> subprocess.Popen:
    """``companion run --connect CONNECT`` from ``tree``; ``cold``: with an empty bytecode cache."""
    env = {**os.environ, "PYTHONPATH": str(tree), "MAVLINK20": "1"}
    if cold:
        env["PYTHONPYCACHEPREFIX"] = os.path.join(tmp, "pycache")
    return subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", connect, "--log-dir",
                             os.path.join(tmp, "logs")], cwd=tmp, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def first_heartbeat_s(tree: Path, cold: bool) -> float:
    """Seconds from spawning the service to its first HEARTBEAT on a local UDP port."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, tempfile.TemporaryDirectory() as tmp:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(30.0)
        port = sock.getsockname()[1]
        parser = mavlink.MAVLink(None)
        t0 = time.perf_counter()
        proc = _spawn(tree, cold, f"udpout:127.0.0.1:{port}", tmp)
        try:
            while True:
                data = sock.recv(65536)
                msgs = parser.parse_buffer(data) or []
                if any(m.get_type() == "HEARTBEAT" for m in msgs):
                    return time.perf_counter() - t0
        finally:
            proc.terminate()
            proc.wait(timeout=10)


def first_heartbeat_at_vehicle_s(tree: Path, cold: bool) -> float:
    """Seconds from spawning a service that listens to the first HEARTBEAT of it that a vehicle receives, the
    vehicle sending its HEARTBEAT every 20 ms (as the issue measured it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, tempfile.TemporaryDirectory() as tmp:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.02)
        vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        beat = bytes(vehicle.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                              mavlink.MAV_STATE_STANDBY).pack(vehicle))
        parser = mavlink.MAVLink(None)
        t0 = time.perf_counter()
        proc = _spawn(tree, cold, f"udpin:127.0.0.1:{port}", tmp)
        try:
            while time.perf_counter() - t0 < 30.0:
                sock.sendto(beat, ("127.0.0.1", port))
                try:
                    data = sock.recv(65536)
                except (TimeoutError, ConnectionRefusedError):
                    continue
                msgs = parser.parse_buffer(data) or []
                if any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() != 1 for m in msgs):
                    return time.perf_counter() - t0
            raise RuntimeError("no HEARTBEAT from the service within 30 s")
        finally:
            proc.terminate()
            proc.wait(timeout=10)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--ref", help="an earlier commit to measure beside this tree")
    args = ap.parse_args(argv)
    trees = {"this tree": ROOT}
    worktree = None
    if args.ref:
        worktree = Path(tempfile.mkdtemp(prefix="bench-startup-")) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(worktree), args.ref],
                       check=True)
        trees = {args.ref: worktree, "this tree": ROOT}
    try:
        for tree in trees.values():
            first_heartbeat_s(tree, cold=False)  # fills the bytecode cache
        warm = {name: [] for name in trees}
        cold = {name: [] for name in trees}
        at_vehicle = {name: [] for name in trees}
        for _ in range(args.runs):
            for name, tree in trees.items():
                warm[name].append(first_heartbeat_s(tree, cold=False))
                at_vehicle[name].append(first_heartbeat_at_vehicle_s(tree, cold=False))
        for _ in range(max(1, args.runs // 3)):
            for name, tree in trees.items():
                cold[name].append(first_heartbeat_s(tree, cold=True))
    finally:
        if worktree is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)], check=False)
    print(f"command: python bench/bench_startup.py --runs {args.runs}" + (f" --ref {args.ref}" if args.ref else ""))
    print("process start to first HEARTBEAT sent (target: at most 1.0 s warm)")
    for name in trees:
        w, c = warm[name], cold[name]
        print(f"  {name:10s} warm: median {statistics.median(w):.3f} s (min {min(w):.3f}, max {max(w):.3f}, "
              f"{len(w)} runs); cold (no bytecode cache): median {statistics.median(c):.3f} s ({len(c)} runs)")
    print("process start to the first HEARTBEAT the vehicle receives (listening; the vehicle beats every 20 ms)")
    for name in trees:
        v = at_vehicle[name]
        print(f"  {name:10s} warm: median {statistics.median(v):.3f} s (min {min(v):.3f}, max {max(v):.3f}, "
              f"{len(v)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
