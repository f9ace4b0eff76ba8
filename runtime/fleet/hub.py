"""The estimator role: every robot's measurements in, the whole fleet's pair estimates out.

A hub decodes the measurement payloads accepted by the link and feeds them, in arrival order,
to :meth:`runtime.session.Session.feed_measurements` under the device names of the fleet
config; the session's batcher groups them into epochs (Eq. 1 per epoch, Eq. 2 over the
window, Eq. 3-6 when configured) and drops records older than the last emitted epoch. The
batcher's latency bound is the hub's ``latency_s`` (default 100 ms: network and publishing
delays plus clock offsets within the flag limit). Time is the fleet's common base
(CLOCK_REALTIME ns): record ``host_time_ns`` as mapped by the sender, ``advance`` by the
hub's own clock. A robot none of whose devices was heard within ``device_timeout_s`` is
degraded: estimates of its pairs carry ``degraded=True`` until it is heard again.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from drivers.records import OdometrySample, RangeSample
from runtime.config import FleetConfig
from runtime.estimator.estimates import PairEstimate
from runtime.fleet.codec import (
    CodecError,
    RobotHealth,
    decode_health,
    decode_odometry,
    decode_ranges,
)
from runtime.fleet.journal import HubJournal
from runtime.session import Session


class Hub:
    """Runs the pipeline on records received from the fleet (single-threaded: one caller)."""

    def __init__(
        self,
        config: FleetConfig,
        *,
        seed: int = 0,
        latency_s: float = 0.1,
        device_timeout_s: float = 1.0,
        journal: HubJournal | None = None,
    ) -> None:
        if not latency_s > 0:
            raise ValueError(f"hub latency must be > 0 s, got {latency_s}")
        estimator = dict(config.estimator)
        estimator["latency_s"] = float(latency_s)
        self.config = replace(config, estimator=estimator)
        # no session-level marking: the hub judges a robot by when it last heard of it
        self.session = Session(self.config, seed=seed, device_timeout_ns=None)
        self.device_robot = {d.name: d.robot for d in config.devices}
        self.device_timeout_ns = int(device_timeout_s * 1e9)
        # a record stamped further ahead of its arrival than the latency bound (a publisher's
        # clock ahead, a glitched stamp) would close the batcher's epochs early and make
        # every other robot's data late: refused (``records_ahead``)
        self.max_ahead_ns = int(latency_s * 1e9)
        self.last_heard_ns: dict[str, int] = {}  # robot -> hub clock when last heard
        self.health: dict[str, RobotHealth] = {}
        self.counters: Counter[str] = Counter()
        self.estimates = 0
        self.journal = journal  # every call written first (runtime/fleet/journal.py)

    def receive(
        self, publisher: str, kind: str, payload: bytes, received_ns: int
    ) -> list[PairEstimate]:
        """One accepted payload of ``publisher`` (kind ranges, odometry or health)."""
        if self.journal is not None:
            self.journal.received(publisher, kind, payload, received_ns)
        try:
            if kind == "health":
                health = decode_health(payload)
                if health.robot != publisher:
                    self.counters["foreign_health"] += 1
                    return []
                self.health[publisher] = health
                return []
            if kind == "ranges":
                device, records = decode_ranges(payload)
            elif kind == "odometry":
                device, records = decode_odometry(payload)
            else:
                self.counters["unknown_kind"] += 1
                return []
        except CodecError:
            self.counters["undecodable"] += 1
            return []
        return self.feed(publisher, device, records, received_ns)

    def feed(
        self,
        publisher: str,
        device: str,
        records: Sequence[RangeSample | OdometrySample],
        received_ns: int,
    ) -> list[PairEstimate]:
        """Records of ``device`` from ``publisher``, who must be the robot carrying it."""
        robot = self.device_robot.get(device)
        if robot is None:
            self.counters["unknown_device"] += 1
            return []
        if robot != publisher:
            self.counters["foreign_device"] += 1
            return []
        self.counters["messages"] += 1
        self.counters["records"] += len(records)
        self.last_heard_ns[robot] = received_ns
        limit = received_ns + self.max_ahead_ns
        kept = [r for r in records if r.host_time_ns <= limit]
        if len(kept) < len(records):
            self.counters["records_ahead"] += len(records) - len(kept)
        if not kept:
            return []
        return self._mark(self.session.feed_measurements(device, kept), received_ns)

    def advance(self, now_ns: int) -> list[PairEstimate]:
        """Let the hub's clock pass: emits the epochs whose latency bound has expired."""
        if self.journal is not None:
            self.journal.advanced(now_ns)
        return self._mark(self.session.advance_to(now_ns), now_ns)

    def flush(self, now_ns: int) -> list[PairEstimate]:
        """The end of the run: emits the epochs still open."""
        if self.journal is not None:
            self.journal.flushed(now_ns)
        return self._mark(self.session.flush(), now_ns)

    def degraded_robots(self, now_ns: int) -> set[str]:
        """Robots not heard within the device timeout (never heard counts as degraded)."""
        return {
            r
            for r in self.config.robots
            if now_ns - self.last_heard_ns.get(r, -(1 << 62)) > self.device_timeout_ns
        }

    def _mark(self, estimates: list[PairEstimate], now_ns: int) -> list[PairEstimate]:
        if not estimates:
            return estimates
        degraded = self.degraded_robots(now_ns)
        self.estimates += len(estimates)
        if not degraded:
            return estimates
        return [
            replace(e, degraded=True) if e.robot_i in degraded or e.robot_j in degraded else e
            for e in estimates
        ]

    def status(self, now_ns: int) -> dict[str, Any]:
        """JSON-ready hub state: counters, batcher counters, robots heard and degraded."""
        return {
            "estimates": self.estimates,
            "counters": dict(self.counters),
            "batcher": dict(self.session.batcher.counters),
            "session": dict(self.session.counters),
            "estimator": {k: v for k, v in self.session.pipeline.diagnostics().items() if v},
            "heard_age_s": {r: (now_ns - t) / 1e9 for r, t in self.last_heard_ns.items()},
            "degraded": sorted(self.degraded_robots(now_ns)),
            "health": {
                r: {"uptime_s": h.uptime_s, "published": h.published, "devices": len(h.devices)}
                for r, h in self.health.items()
            },
        }
