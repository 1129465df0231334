"""What the link tests share: free loopback ports and a pymavlink peer that does not drop datagrams."""

import os
import socket

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def udp_listener(port: int, **kwargs):
    """A pymavlink peer with a 4 MB receive buffer, so a busy test machine does not drop datagrams."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common", **kwargs)
    conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    return conn


def wait_udp_bound(port: int, proc=None, timeout_s: float = 60.0) -> float:
    """Wait until some process has a UDP socket bound to ``port`` (Linux: /proc/net/udp), so that nothing
    is sent to a peer still starting up (its imports are slow on a loaded machine); the seconds waited."""
    import time

    t0 = time.monotonic()
    want = f":{port:04X} "
    while time.monotonic() - t0 < timeout_s:
        with open("/proc/net/udp") as fh:
            if any(want in line[:40] for line in fh.readlines()[1:]):
                return time.monotonic() - t0
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the process meant to bind UDP port {port} exited ({proc.returncode})")
        time.sleep(0.05)
    raise TimeoutError(f"nothing bound UDP port {port} within {timeout_s:g} s")


def wait_listening(connect: str, proc=None) -> None:
    """Wait for a service started on ``connect`` to listen: its UDP port bound for ``udpin:``; for other
    links (it dials out, or a serial device) 1.5 s."""
    import time

    if connect.startswith("udpin:"):
        wait_udp_bound(int(connect.rsplit(":", 1)[1]), proc)
    else:
        time.sleep(1.5)
