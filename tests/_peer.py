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
    while time.monotonic() - t0 < timeout_s:
        if _udp_sockets(port):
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


def wait_forwarding(router_port: int, listener, proc=None, timeout_s: float = 60.0) -> float:
    """Wait until a router (MAVProxy) listening on UDP ``router_port`` forwards to ``listener``: a GCS
    HEARTBEAT of system 250 is sent to it every 0.2 s until the listener hears one back. A router binds
    its port long before it reads it (its modules load for seconds on a loaded machine), and the kernel
    drops what overflows its socket meanwhile. The seconds waited."""
    import time

    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
    probe = bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav))
    t0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        while time.monotonic() - t0 < timeout_s:
            s.sendto(probe, ("127.0.0.1", router_port))
            m = listener.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == 250:
                return time.monotonic() - t0
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"the router exited ({proc.returncode})")
    raise TimeoutError(f"the router on UDP port {router_port} forwarded nothing within {timeout_s:g} s")


def udp_drops(port: int) -> int:
    """Datagrams the kernel dropped at the UDP sockets bound to ``port`` (Linux: /proc/net/udp's last
    column; a receiver that does not read fast enough overflows its buffer)."""
    return sum(int(line.split()[-1]) for line in _udp_sockets(port))


def udp_backlog(port: int) -> int:
    """Bytes waiting, unread, at the UDP sockets bound to ``port`` (/proc/net/udp's rx_queue): a receiver
    slower than its sender has this much still to read."""
    return sum(int(line.split()[4].split(":")[1], 16) for line in _udp_sockets(port))


def wait_udp_drained(port: int, timeout_s: float = 120.0) -> None:
    """Wait until the receiver at ``port`` has read everything sent to it."""
    import time

    t0 = time.monotonic()
    while udp_backlog(port) and time.monotonic() - t0 < timeout_s:
        time.sleep(0.1)


def _udp_sockets(port: int) -> list[str]:
    """The lines of /proc/net/udp of the sockets bound to ``port`` (its local address comes first)."""
    want = f":{port:04X} "
    with open("/proc/net/udp") as fh:
        return [line for line in fh.readlines()[1:] if want in line[:40]]
