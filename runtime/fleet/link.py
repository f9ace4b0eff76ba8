"""The Zenoh session of one fleet member: peer mode, explicit endpoints, signed messages.

Key expressions (``docs/fleet.md``)::

    relpose/<fleet>/<robot>/ranges | odometry | health      measurements and health of a robot
    relpose/<fleet>/estimates/<robot_i>/<robot_j>           T_i_j from an estimator hub

Multicast scouting is off: members find each other only through the configured ``listen`` and
``connect`` endpoints (for instance ``tcp/127.0.0.1:7447``), and Zenoh keeps retrying the
``connect`` endpoints, so a member that restarts rejoins by itself.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from runtime.fleet.auth import Opened, Signer, Verifier
from runtime.fleet.clock import ClockMonitor

log = logging.getLogger("relpose.fleet")

MEASUREMENT_KINDS = ("ranges", "odometry", "health")
_ID = re.compile(r"^[A-Za-z0-9_.\-]+$")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/[^/\s]+:\d{1,5}$")


def free_ports(n: int) -> list[int]:
    """Ports free on 127.0.0.1 right now (bound together so they differ): for loopback
    fleets in benchmarks and tests."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def check_id(value: str, what: str) -> str:
    """A fleet or robot id usable as one key-expression chunk (letters, digits, ``_.-``)."""
    if not _ID.match(value):
        raise ValueError(f"{what} {value!r}: use letters, digits, '_', '.', '-' only")
    return value


def measurement_key(fleet: str, robot: str, kind: str) -> str:
    """``relpose/<fleet>/<robot>/<kind>`` for ``kind`` in ranges, odometry, health."""
    if kind not in MEASUREMENT_KINDS:
        raise ValueError(f"unknown measurement kind {kind!r}")
    return f"relpose/{fleet}/{robot}/{kind}"


def estimate_key(fleet: str, robot_i: str, robot_j: str) -> str:
    """``relpose/<fleet>/estimates/<robot_i>/<robot_j>``: where T_i_j is published."""
    return f"relpose/{fleet}/estimates/{robot_i}/{robot_j}"


def zenoh_config(listen: Sequence[str], connect: Sequence[str]) -> zenoh.Config:
    """Peer mode, multicast scouting off, the given endpoints, retry connecting forever."""
    for ep in (*listen, *connect):
        if not _ENDPOINT.match(ep):
            raise ValueError(
                f"zenoh endpoint {ep!r}: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447"
            )
    # a port out of range: zenoh's own error names no endpoint on listen, and a connect
    # endpoint is retried for ever, silently
    for ep, lowest in [(ep, 0) for ep in listen] + [(ep, 1) for ep in connect]:
        port = int(ep.rpartition(":")[2])
        if not lowest <= port <= 65535:
            raise ValueError(f"zenoh endpoint {ep!r}: port {port} is not in {lowest}-65535")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("connect/exit_on_failure", "false")
    cfg.insert_json5("connect/timeout_ms", "-1")
    return cfg


Handler = Callable[[str, Opened, int], None]  # key expression, message, received_ns


class FleetLink:
    """One member's Zenoh session: signs what it puts, verifies what it receives.

    Callbacks run on Zenoh's threads; they get only accepted messages, with the receiver's
    CLOCK_REALTIME at arrival, and every accepted message feeds the clock monitor.
    """

    def __init__(
        self,
        fleet: str,
        member: str,
        key: bytes,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        window_s: float = 5.0,
        clock_limit_s: float = 0.05,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.fleet = check_id(fleet, "fleet")
        self.member = check_id(member, "member")
        self.clock_ns = clock_ns
        self.signer = Signer(key, member, clock_ns=clock_ns)
        self.verifier = Verifier(key, window_ns=int(window_s * 1e9), clock_ns=clock_ns)
        self.clock = ClockMonitor(clock_limit_s)
        self.session = zenoh.open(zenoh_config(listen, connect))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self._in_flight: dict[int, int] = {}  # callback thread -> receive stamp (clock_ns)
        self.published = 0
        self.publish_errors = 0

    def put(self, key_expr: str, payload: bytes) -> None:
        """Seal and publish ``payload`` on ``key_expr`` (errors counted, never raised)."""
        pub = self._publishers.get(key_expr)
        try:
            if pub is None:
                pub = self._publishers[key_expr] = self.session.declare_publisher(key_expr)
            pub.put(self.signer.seal(key_expr, payload))
            self.published += 1
        except zenoh.ZError as exc:
            self.publish_errors += 1
            log.warning("publish on %s failed: %s", key_expr, exc)

    def subscribe(self, pattern: str, handler: Handler, *, remote_only: bool = False) -> None:
        """Call ``handler`` for every accepted message on keys matching ``pattern``."""

        def on_sample(sample: zenoh.Sample) -> None:
            thread = threading.get_ident()
            self._in_flight[thread] = self.clock_ns()  # no later than the stamp below
            try:
                received = self.clock_ns()
                key_expr = str(sample.key_expr)
                opened = self.verifier.open(key_expr, sample.payload.to_bytes())
                if opened is None:
                    return
                self.clock.observe(opened.publisher, opened.timestamp_ns, received)
                handler(key_expr, opened, received)
            except Exception:  # a bad message must not kill Zenoh's callback thread
                log.exception("handler for %s failed", sample.key_expr)
            finally:
                del self._in_flight[thread]

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._subscribers.append(
            self.session.declare_subscriber(pattern, on_sample, allowed_origin=origin)
        )

    def in_flight_ns(self) -> int | None:
        """The oldest receive stamp (``clock_ns``) of a message still on its way to its
        handler (Zenoh calls back from several threads), or None."""
        return min(list(self._in_flight.values()), default=None)

    def peers(self) -> int:
        """Zenoh peers currently connected."""
        return len(list(self.session.info.peers_zid()))

    def close(self) -> None:
        """Undeclare everything and close the session."""
        for sub in self._subscribers:
            sub.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        self.session.close()
