"""Apparent clock offsets between robots, measured from the fleet traffic.

Each message carries the publisher's CLOCK_REALTIME at sending (the envelope timestamp); the
receiver notes its own at arrival. ``sent - received = offset - latency``, where ``offset``
is how far the publisher's clock is ahead of the receiver's and ``latency`` is positive. Over
a sliding window the largest difference is ``offset - min latency``: the NTP-style minimum
filter, which on a LAN (sub-millisecond minimum latency) is the clock offset. Robots whose
apparent offset exceeds the limit are flagged: their samples would land in the wrong epochs.
"""

from __future__ import annotations

import threading
from collections import deque


class ClockMonitor:
    """Per-publisher apparent clock offset (seconds, publisher minus receiver). A publisher
    not heard for ``forget_s`` (of the receiver's clock, as of the newest arrival) is
    forgotten: a robot removed or renamed is not flagged, and kept, for ever."""

    def __init__(self, limit_s: float = 0.05, window: int = 500, forget_s: float = 60.0) -> None:
        if not limit_s > 0:
            raise ValueError(f"clock offset limit must be > 0, got {limit_s}")
        self.limit_s = float(limit_s)
        self.window = int(window)
        self.forget_ns = int(forget_s * 1e9)
        self._diffs: dict[str, deque[int]] = {}
        self._heard_ns: dict[str, int] = {}  # each publisher's newest arrival
        self._next_prune_ns = 0
        self._lock = threading.Lock()

    def observe(self, publisher: str, sent_ns: int, received_ns: int) -> None:
        """One message of ``publisher`` stamped ``sent_ns`` arrived at ``received_ns``."""
        with self._lock:
            d = self._diffs.get(publisher)
            if d is None:
                d = self._diffs[publisher] = deque(maxlen=self.window)
            d.append(sent_ns - received_ns)
            self._heard_ns[publisher] = max(received_ns, self._heard_ns.get(publisher, 0))
            if received_ns >= self._next_prune_ns:  # once a second, not on every message
                self._next_prune_ns = received_ns + 1_000_000_000
                for p in [p for p, t in self._heard_ns.items() if received_ns - t > self.forget_ns]:
                    del self._heard_ns[p], self._diffs[p]

    def offset_s(self, publisher: str) -> float | None:
        """Apparent offset of ``publisher``'s clock over the window (None if never heard)."""
        with self._lock:
            d = self._diffs.get(publisher)
            return None if not d else max(d) * 1e-9

    def offsets_s(self) -> dict[str, float]:
        """Apparent offsets of every publisher heard."""
        with self._lock:
            return {p: max(d) * 1e-9 for p, d in self._diffs.items() if d}

    def flagged(self) -> set[str]:
        """Publishers whose apparent offset exceeds the limit in magnitude."""
        return {p for p, off in self.offsets_s().items() if abs(off) > self.limit_s}
