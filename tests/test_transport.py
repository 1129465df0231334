"""The UDP link: a large receive buffer, and the kernel's drops counted and reported, not silent."""

from __future__ import annotations

import asyncio
import os
import socket

import pytest

from companion.link.transport import UDP_RECEIVE_BUFFER_BYTES, Link

pytestmark = pytest.mark.skipif(not os.path.exists("/proc/net/udp"), reason="Linux's /proc/net/udp")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_receive_buffer_is_asked_for_and_kernel_drops_are_counted():
    events: list[str] = []
    received: list[bytes] = []

    async def scenario() -> tuple[int, int, int]:
        port = _free_port()
        link = Link(f"udpin:127.0.0.1:{port}", received.append, events.append)
        await link.start()
        granted = link.stats.receive_buffer_bytes
        with open("/proc/sys/net/core/rmem_max") as fh:
            rmem_max = int(fh.read())
        assert granted == min(UDP_RECEIVE_BUFFER_BYTES, rmem_max)
        assert (granted < UDP_RECEIVE_BUFFER_BYTES) == any("raise net.core.rmem_max" in e for e in events)
        assert link.refresh_kernel_drops() == 0 and link.stats.kernel_drops == 0
        # The loop does not read while far more than the buffer arrives: the kernel must drop some.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            payload = bytes(1400)
            sent = 0
            while sent * 1400 < 4 * granted:
                tx.sendto(payload, ("127.0.0.1", port))
                sent += 1
        new = link.refresh_kernel_drops()
        await asyncio.sleep(0.5)  # now the loop reads what the buffer kept
        await link.close()
        return sent, new, link.stats.kernel_drops

    sent, new, total = asyncio.run(scenario())
    assert new > 0 and total >= new
    assert len(received) + total == sent  # every datagram either read or counted as dropped
