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
