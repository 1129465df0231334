"""Bytes over UDP, TCP or serial on asyncio, without blocking the loop and without polling.

URLs as pymavlink's mavutil spells them: ``udpin:HOST:PORT`` (listen; reply to the last sender),
``udpout:HOST:PORT`` (send there; receive the replies), ``tcp:HOST:PORT`` (connect, reconnect when it
drops), ``tcpin:HOST:PORT`` (listen; send to every client), ``/dev/ttyX:BAUD`` (serial through pyserial,
read on the loop's reader callback, reopened when the device disappears).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass

from companion.config_tables import ConfigError


@dataclass
class LinkStats:
    bytes_in: int = 0
    bytes_out: int = 0
    datagrams_in: int = 0
    send_errors: int = 0
    reconnects: int = 0
    connected: bool = False
    receive_buffer_bytes: int = 0  # UDP: the receive buffer the kernel set, in the units it was asked in
    kernel_drops: int = 0  # UDP: datagrams the kernel dropped because the socket's buffer was full
    send_dropped: int = 0  # messages not sent because the peer (a TCP client, a serial port) fell behind


# A burst or a stall (a log rotation, a busy CPU) must not overflow the socket: 4 MiB holds seconds of a
# 200 Hz stream. The kernel caps it at net.core.rmem_max (212992 on a stock Debian or Raspberry Pi OS).
UDP_RECEIVE_BUFFER_BYTES = 4 << 20
# What a peer that does not keep up may have waiting, at most: a TCP client that stopped reading, a serial
# port slower than what is sent. Past it, messages are dropped (counted), never queued without bound.
SEND_BUFFER_BYTES = 256 << 10


def parse_url(url: str) -> tuple[str, str, int]:
    """(kind, host or device, port or baud); a ConfigError names what is wrong."""
    if url.startswith("/"):  # a device path: /dev/ttyAMA0, /dev/serial/by-id/..., or a pty's symlink
        device, sep, baud = url.rpartition(":")
        if not sep or not baud.isdigit() or not device:
            raise ConfigError(f"link {url!r}: a serial device is written /dev/ttyX:BAUD")
        return "serial", device, int(baud)
    kind, sep, rest = url.partition(":")
    host, sep2, port = rest.rpartition(":")
    if not sep or not sep2 or kind not in ("udpin", "udpout", "tcp", "tcpin") or not port.isdigit():
        raise ConfigError(f"link {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                          "tcpin:HOST:PORT or /dev/ttyX:BAUD")
    if not 0 < int(port) < 65536:
        raise ConfigError(f"link {url!r}: port out of range")
    return kind, host or "0.0.0.0", int(port)


class Link:
    """One link: ``on_bytes(data)`` is called for what arrives; ``send(data)`` never blocks."""

    def __init__(self, url: str, on_bytes: Callable[[bytes], None], on_event: Callable[[str], None] | None = None,
                 reconnect_s: float = 1.0):
        self.url = url
        self.kind, self.host, self.port = parse_url(url)
        self.on_bytes = on_bytes
        self.on_event = on_event or (lambda text: None)
        self.reconnect_s = reconnect_s
        self.stats = LinkStats()
        self._udp = None
        self._peer = None
        self._inode: int | None = None  # the UDP socket's, to find its drop count in /proc/net/udp
        self._tcp_transports: list[asyncio.Transport] = []
        self._serial = None
        self._task: asyncio.Task | None = None
        self._closing = False
        self._server = None
        self._serial_done: asyncio.Future | None = None
        self._serial_out = bytearray()  # what the port has not taken yet (a write takes what fits)

    # -------------------------------------------------------------- start / stop
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        if self.kind in ("udpin", "udpout"):
            proto = _Datagram(self)
            if self.kind == "udpin":
                self._udp, _ = await loop.create_datagram_endpoint(lambda: proto, local_addr=(self.host, self.port))
            else:
                self._peer = (self.host, self.port)
                self._udp, _ = await loop.create_datagram_endpoint(lambda: proto, remote_addr=self._peer)
            self._size_receive_buffer()
            self.stats.connected = True
        elif self.kind == "tcpin":
            self._server = await loop.create_server(lambda: _Stream(self), self.host, self.port)
        else:
            self._task = asyncio.create_task(self._keep_connected())

    def _size_receive_buffer(self) -> None:
        sock = self._udp.get_extra_info("socket")
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES)
            granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        except OSError as exc:
            self.on_event(f"link {self.url}: receive buffer not set ({exc})")
            return
        if sys.platform.startswith("linux"):
            granted //= 2  # Linux reports twice what it set (the rest is its bookkeeping), socket(7)
        self.stats.receive_buffer_bytes = granted
        self._inode = os.fstat(sock.fileno()).st_ino
        if granted < UDP_RECEIVE_BUFFER_BYTES:
            self.on_event(f"link {self.url}: UDP receive buffer {granted // 1024} KiB, not the "
                          f"{UDP_RECEIVE_BUFFER_BYTES // 1024} KiB asked for (raise net.core.rmem_max)")

    def refresh_kernel_drops(self) -> int:
        """Datagrams the kernel dropped on this UDP socket so far (the ``drops`` column of /proc/net/udp),
        stored in ``stats.kernel_drops``; returns how many are new since the last call."""
        if self._inode is None:
            return 0
        drops = udp_socket_drops(self._inode)
        if drops is None:
            return 0
        new = drops - self.stats.kernel_drops
        self.stats.kernel_drops = drops
        return max(new, 0)

    async def close(self) -> None:
        self._closing = True
        if self._task:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        if self._udp:
            self.refresh_kernel_drops()  # the last count, while the socket is still in /proc/net/udp
            self._udp.close()
        for tr in self._tcp_transports:
            tr.close()
        if self._server:
            self._server.close()
        self._close_serial()

    async def _keep_connected(self) -> None:
        loop = asyncio.get_running_loop()
        first = True
        while not self._closing:
            try:
                if self.kind == "tcp":
                    done = loop.create_future()
                    await loop.create_connection(lambda done=done: _Stream(self, done), self.host, self.port)
                    self._connected(first)
                    await done
                else:
                    await self._open_serial(loop)
                    self._connected(first)
                    await self._serial_done
                first = False
            except (OSError, asyncio.TimeoutError, ImportError) as exc:
                if first:
                    self.on_event(f"link {self.url}: cannot open ({exc}); retrying every {self.reconnect_s:g} s")
                    first = False
            self.stats.connected = False
            self._close_serial()
            if not self._closing:
                await asyncio.sleep(self.reconnect_s)

    def _connected(self, first: bool) -> None:
        self.stats.connected = True
        if not first:
            self.stats.reconnects += 1
            self.on_event(f"link {self.url}: reconnected")

    # -------------------------------------------------------------- serial
    async def _open_serial(self, loop) -> None:
        import serial  # pyserial

        self._serial = serial.Serial(self.host, self.port, timeout=0, write_timeout=0, exclusive=True)
        self._serial_done = loop.create_future()
        fd = self._serial.fileno()
        loop.add_reader(fd, self._serial_readable)

    def _serial_readable(self) -> None:
        try:
            data = os.read(self._serial.fileno(), 4096)
        except OSError as exc:
            self._serial_lost(exc)
            return
        if not data:
            self._serial_lost(None)
            return
        self._received(data)

    def _serial_lost(self, exc) -> None:
        self.on_event(f"link {self.url}: device lost ({exc or 'end of file'})")
        if self._serial_done and not self._serial_done.done():
            self._serial_done.set_result(None)

    def _serial_write(self, data: bytes) -> None:
        """Write what the port takes now; the rest waits for the port to be writable, in order."""
        if self._serial_out:
            if len(self._serial_out) + len(data) > SEND_BUFFER_BYTES:
                self.stats.send_dropped += 1
                return
            self._serial_out += data
            self.stats.bytes_out += len(data)
            return
        try:
            n = os.write(self._serial.fileno(), data)
        except BlockingIOError:
            n = 0
        self.stats.bytes_out += len(data)
        if n < len(data):
            self._serial_out += data[n:]
            asyncio.get_running_loop().add_writer(self._serial.fileno(), self._serial_writable)

    def _serial_writable(self) -> None:
        try:
            n = os.write(self._serial.fileno(), self._serial_out)
        except BlockingIOError:
            return
        except OSError as exc:
            self._serial_out.clear()
            asyncio.get_running_loop().remove_writer(self._serial.fileno())
            self._serial_lost(exc)
            return
        del self._serial_out[:n]
        if not self._serial_out:
            asyncio.get_running_loop().remove_writer(self._serial.fileno())

    def _close_serial(self) -> None:
        self._serial_out.clear()
        if self._serial is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_writer(self._serial.fileno())
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._serial.fileno())
            with contextlib.suppress(Exception):
                self._serial.close()
            self._serial = None

    # -------------------------------------------------------------- data
    def _received(self, data: bytes, addr=None) -> None:
        self.stats.bytes_in += len(data)
        if addr is not None:
            self.stats.datagrams_in += 1
            if self.kind == "udpin":
                self._peer = addr
        self.on_bytes(data)

    def send(self, data: bytes) -> None:
        try:
            if self._udp is not None:
                if self.kind == "udpout":
                    self._udp.sendto(data)
                elif self._peer is not None:
                    self._udp.sendto(data, self._peer)
                else:
                    return  # udpin before anyone spoke: nobody to send to
            elif self._tcp_transports:
                for tr in self._tcp_transports:
                    if tr.get_write_buffer_size() + len(data) > SEND_BUFFER_BYTES:
                        self.stats.send_dropped += 1  # this client stopped reading: it misses this one
                        continue
                    tr.write(data)
            elif self._serial is not None:
                self._serial_write(data)
                return
            else:
                return
            self.stats.bytes_out += len(data)
        except OSError:
            self.stats.send_errors += 1


def udp_socket_drops(inode: int) -> int | None:
    """The kernel's count of datagrams dropped on the UDP socket with this inode (Linux), or None."""
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table) as fh:
                next(fh)
                for line in fh:
                    fields = line.split()
                    if len(fields) >= 13 and fields[9] == str(inode):
                        return int(fields[-1])
        except (OSError, StopIteration, ValueError):
            continue
    return None


class _Datagram(asyncio.DatagramProtocol):
    def __init__(self, link: Link):
        self.link = link

    def datagram_received(self, data: bytes, addr) -> None:
        self.link._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.link.stats.send_errors += 1  # e.g. ICMP port unreachable: the peer is not up yet


class _Stream(asyncio.Protocol):
    def __init__(self, link: Link, done: asyncio.Future | None = None):
        self.link = link
        self.done = done

    def connection_made(self, transport) -> None:
        self.transport = transport
        self.link._tcp_transports.append(transport)
        self.link.stats.connected = True

    def data_received(self, data: bytes) -> None:
        self.link._received(data)

    def connection_lost(self, exc) -> None:
        if self.transport in self.link._tcp_transports:
            self.link._tcp_transports.remove(self.transport)
        if self.link.kind == "tcp":
            self.link.on_event(f"link {self.link.url}: connection lost")
        if self.done is not None and not self.done.done():
            self.done.set_result(None)
