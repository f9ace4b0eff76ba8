"""What every driver provides: a streaming decoder from raw chunks to typed items.

A driver turns the raw bytes of one port into decoded items (frames or messages) and those into
measurement records (:mod:`drivers.records`). Ports, recordings, replays and ``relpose
decode`` all go through this one interface, so a replay pushes the recorded bytes through the
same code as a live run.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Protocol

from drivers.records import OdometrySample, RangeSample

Measurement = RangeSample | OdometrySample


class StreamDecoder(Protocol):
    """Incremental decoder for one port. Never raises on any byte sequence."""

    driver: str

    def feed(self, chunk: bytes, host_time_ns: int) -> list[Any]:
        """Consume a chunk of any size; return the items completed by it, in stream order."""
        ...

    def measurements(self, item: Any, host_time_ns: int) -> list[Measurement]:
        """The measurement records carried by one decoded item (may be empty)."""
        ...

    def to_json(self, item: Any) -> dict[str, Any]:
        """A JSON-ready dict of one decoded item (the ``relpose decode --jsonl`` line)."""
        ...

    def counters(self) -> dict[str, int]:
        """Diagnostics: items by kind, checksum failures, bytes discarded, ..."""
        ...


# driver name -> "module:factory"; the factory takes the driver options from the config.
DRIVERS: dict[str, str] = {
    "linktrack": "drivers.linktrack:NLinkReader",
    "mavlink": "drivers.mavlink_odometry:MavlinkOdometryDecoder",
    "serial-odometry": "drivers.serial_odometry:SerialOdometryDecoder",
}


def make_decoder(driver: str, options: Mapping[str, Any] | None = None) -> StreamDecoder:
    """Create the streaming decoder of a driver by its configured name."""
    try:
        target = DRIVERS[driver]
    except KeyError:
        known = ", ".join(sorted(DRIVERS)) or "none"
        raise ValueError(f"unknown driver {driver!r} (known: {known})") from None
    module_name, factory = target.split(":")
    return getattr(importlib.import_module(module_name), factory)(**dict(options or {}))
