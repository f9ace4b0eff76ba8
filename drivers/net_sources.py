"""Network byte sources for MAVLink: ``udpin:``, ``udpout:`` and ``tcp:`` URLs.

They follow pymavlink's connection strings (``mavlink-odometry.md`` §2.1) but only move bytes:
parsing stays in :class:`drivers.mavlink_odometry.MavlinkOdometryDecoder`, so live ports,
recordings and replays share one code path. Importing this module registers the three prefixes
with :func:`drivers.ports.register_source`, so :func:`drivers.ports.open_port` and
:class:`drivers.ports.PortReader` open them like serial ports:

- ``udpin:HOST:PORT`` binds and listens (e.g. ``udpin:0.0.0.0:14540`` for PX4 offboard); each
  ``read`` returns one datagram; ``write`` goes to the last peer heard from.
- ``udpout:HOST:PORT`` sends to HOST:PORT and reads the replies. An autopilot listening with
  ``udpin`` only learns our address from a datagram we send, so the source sends a MAVLink 2
  HEARTBEAT (onboard computer, component 191) on open and once a second while reading.
- ``tcp:HOST:PORT`` connects out (ArduPilot SITL listens on 5760); a closed connection raises
  ``ConnectionError`` so that the reader reopens it.
- ``tlog:PATH[?speed=S]`` replays a telemetry log once with its logged timing
  (:class:`drivers.tlog.TlogSource`).

``read`` returns ``b""`` on timeout and raises ``OSError`` when the source is lost.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink2

from drivers import ports

ONBOARD_SYSTEM_ID = 255
ONBOARD_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
_MAX_DATAGRAM = 65535
#: The URL prefixes of this module's sources (no baud rate applies to them).
NETWORK_PREFIXES = ("udpin:", "udpout:", "tcp:", "tlog:")


def parse_host_port(url: str) -> tuple[str, str, int]:
    """Split ``scheme:HOST:PORT`` into (scheme, host, port); ``ValueError`` names the URL."""
    scheme, sep, rest = url.partition(":")
    host, sep2, port_text = rest.rpartition(":")
    if not sep or not sep2 or not host:
        raise ValueError(f"{url}: expected {scheme or 'scheme'}:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{url}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{url}: port {port} out of range 0..65535")
    return scheme, host.strip("[]"), port


def onboard_heartbeat(seq: int = 0) -> bytes:
    """A MAVLink 2 HEARTBEAT from an onboard computer (system 255, component 191)."""
    mav = mavlink2.MAVLink(None, srcSystem=ONBOARD_SYSTEM_ID, srcComponent=ONBOARD_COMPONENT_ID)
    mav.seq = seq % 256
    msg = mav.heartbeat_encode(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink2.MAV_AUTOPILOT_INVALID,
        0,
        0,
        mavlink2.MAV_STATE_ACTIVE,
    )
    return bytes(msg.pack(mav))


class UdpSource:
    """A UDP endpoint that reads datagrams: ``udpin`` (bind) or ``udpout`` (send to)."""

    def __init__(
        self,
        url: str,
        *,
        timeout_s: float = 0.05,
        heartbeat_period_s: float | None = None,
    ) -> None:
        scheme, host, port = parse_host_port(url)
        if scheme not in ("udpin", "udpout"):
            raise ValueError(f"{url}: not a udpin:/udpout: URL")
        self.url = url
        self.timeout_s = timeout_s
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._peer: tuple | None = None
        self._rest = b""  # the part of the last datagram not read yet
        self._listen = scheme == "udpin"
        try:
            if self._listen:  # no SO_REUSEADDR: with it a second listener would silently
                self._sock.bind((host, port))  # take every datagram from the first
            else:
                self._peer = (host, port)
        except OSError as exc:
            self._sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise ports.PortBusyError(
                    f"{url}: UDP port {port} is already bound by another listener; "
                    "is a second copy of relpose running?"
                ) from exc
            raise
        self._sock.setblocking(False)
        if heartbeat_period_s is None:
            heartbeat_period_s = 0.0 if self._listen else 1.0
        self._hb_period_s = heartbeat_period_s
        self._hb_seq = 0
        self._hb_due = time.monotonic()
        self.datagrams = 0
        self.writes_dropped = 0
        self._heartbeat()

    @property
    def peer(self) -> tuple | None:
        """Where ``write`` sends: the udpout target, or the last udpin sender."""
        return self._peer

    def _heartbeat(self) -> None:
        if self._hb_period_s <= 0 or self._peer is None:
            return
        now = time.monotonic()
        if now < self._hb_due:
            return
        self._hb_due = now + self._hb_period_s
        # ECONNREFUSED from an earlier datagram may surface here: not a loss, keep going
        with contextlib.suppress(OSError):
            self._sock.sendto(onboard_heartbeat(self._hb_seq), self._peer)
        self._hb_seq += 1

    def read(self, size: int = _MAX_DATAGRAM) -> bytes:
        """One datagram, or ``b""`` after ``timeout_s``. A datagram longer than ``size`` comes
        in ``size``-byte pieces, one per call: no byte is lost."""
        self._heartbeat()
        if self._rest:
            data, self._rest = self._rest[:size], self._rest[size:]
            return data
        ready, _, _ = select.select([self._sock], [], [], self.timeout_s)
        if not ready:
            return b""
        try:
            data, addr = self._sock.recvfrom(_MAX_DATAGRAM)
        except (BlockingIOError, ConnectionRefusedError):
            # ICMP port unreachable for an earlier send surfaces here on Linux: not a loss
            return b""
        if self._listen:
            self._peer = addr
        self.datagrams += 1
        data, self._rest = data[:size], data[size:]
        return data

    def write(self, data: bytes) -> int:
        """Send one datagram to the peer; without a known peer (udpin before the first
        datagram) the write is dropped and counted."""
        if self._peer is None:
            self.writes_dropped += 1
            return 0
        return self._sock.sendto(data, self._peer)

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


class TcpSource:
    """A TCP client connection (``tcp:HOST:PORT``)."""

    def __init__(
        self, url: str, *, timeout_s: float = 0.05, connect_timeout_s: float = 2.0
    ) -> None:
        scheme, host, port = parse_host_port(url)
        if scheme != "tcp":
            raise ValueError(f"{url}: not a tcp: URL")
        self.url = url
        self.timeout_s = timeout_s
        self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # a peer gone without closing (Wi-Fi drop, host crash) would leave recv timing out
        # for ever: keepalive probes after 2 s of silence, 3 lost ones (5 s) end the link
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        for option, value in (("TCP_KEEPIDLE", 2), ("TCP_KEEPINTVL", 1), ("TCP_KEEPCNT", 3)):
            if hasattr(socket, option):  # Linux; elsewhere the system's keepalive times
                self._sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, option), value)
        self._sock.settimeout(timeout_s)

    def read(self, size: int = _MAX_DATAGRAM) -> bytes:
        """Up to ``size`` bytes, ``b""`` on timeout; ``ConnectionError`` when the peer closed."""
        try:
            data = self._sock.recv(size)
        except TimeoutError as exc:
            if exc.errno == errno.ETIMEDOUT:  # keepalive gave up: the peer is gone
                raise ConnectionError(f"{self.url}: peer stopped answering keepalive") from exc
            return b""  # the read timeout (errno None)
        if not data:
            raise ConnectionError(f"{self.url}: connection closed by peer")
        return data

    def write(self, data: bytes) -> int:
        """Send all bytes."""
        self._sock.sendall(data)
        return len(data)

    def close(self) -> None:
        """Close the connection."""
        self._sock.close()


def open_udp(url: str, baudrate: int = 0) -> UdpSource:
    """Opener for :func:`drivers.ports.register_source` (the baud rate is ignored)."""
    return UdpSource(url)


def open_tcp(url: str, baudrate: int = 0) -> TcpSource:
    """Opener for :func:`drivers.ports.register_source` (the baud rate is ignored)."""
    return TcpSource(url)


def open_tlog(url: str, baudrate: int = 0) -> object:
    """Opener of ``tlog:PATH[?speed=S]``: a telemetry log replayed as a live link."""
    from drivers.tlog import TlogSource

    return TlogSource(url)


def register() -> None:
    """Register ``udpin:``, ``udpout:``, ``tcp:`` and ``tlog:`` with :mod:`drivers.ports`."""
    openers = (open_udp, open_udp, open_tcp, open_tlog)
    for prefix, opener in zip(NETWORK_PREFIXES, openers, strict=True):
        ports.register_source(prefix, opener)


register()
