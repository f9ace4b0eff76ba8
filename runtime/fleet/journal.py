"""The hub journal: every input of a fleet hub, in the order the hub took it.

A hub's estimates depend on when its inputs came, not only on what they were: it closes an
epoch on its own clock, so a remote frame that arrives after the close goes into the next
epoch (``ranges_deferred``, docs/fleet.md). The members' recordings of their raw bytes
therefore replay to the hub's estimates only approximately. The journal
(``relpose fleet run --journal PATH``) records the hub's three calls, each with its time:

- ``receive``: one accepted payload (publisher, kind, the payload's bytes in base64) and the
  hub clock's receive time; a member with role ``both`` journals its own records the same
  way, as the payloads it publishes;
- ``advance``: the hub's clock passing (``now_ns``);
- ``flush``: the end of the run.

``relpose replay JOURNAL.mcap`` (:func:`replay_journal`) makes the same calls on a new
:class:`~runtime.fleet.hub.Hub` with the recorded seed, latency bound and device timeout,
which gives the hub's estimates bit for bit. The file is a relpose recording (MCAP, chunked,
crash-safe, rotated; docs/recording.md) with metadata ``source: relpose fleet hub`` and one
JSON channel ``/hub/input``: each message ``{"seq", "call", "t_ns", ...}``, log time the call's
time held monotone, so that the reader's time order is the call order (``seq`` checks it).
"""

from __future__ import annotations

import base64
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.recording import RecordingReader, RecordingWriter
from runtime.config import FleetConfig
from runtime.estimator.estimates import PairEstimate

if TYPE_CHECKING:
    from runtime.fleet.hub import Hub

log = logging.getLogger("relpose.fleet")

JOURNAL_TOPIC = "/hub/input"
JOURNAL_SOURCE = "relpose fleet hub"


class HubJournal:
    """Writes a hub's inputs (see the module docstring); not thread-safe: the hub's caller."""

    def __init__(
        self,
        path: str | Path,
        config: FleetConfig,
        *,
        seed: int,
        latency_s: float,
        device_timeout_s: float,
        calibrations: dict[str, str] | None = None,
        rotate_bytes: int | None = None,
        chunk_bytes: int = 256 * 1024,
    ) -> None:
        self.writer = RecordingWriter(
            path,
            config_yaml=config.to_yaml(),
            calibrations=calibrations,
            metadata={
                "source": JOURNAL_SOURCE,
                "time_base": "realtime",
                "config_file": config.source,
                "hub_seed": str(seed),
                "hub_latency_s": repr(float(latency_s)),
                "hub_device_timeout_s": repr(float(device_timeout_s)),
            },
            rotate_bytes=rotate_bytes,
            chunk_bytes=chunk_bytes,
            keep_existing=True,  # a restarted hub must not overwrite the run that failed
        )
        self.path = self.writer.path
        self.errors = 0
        self._seq = 0
        self._last_ns = 0

    def _write(self, call: str, t_ns: int, fields: dict[str, Any] | None = None) -> None:
        """One entry; a failed write (a full disk) is counted and logged, never raised: the
        hub goes on, and a replay stops at the gap in ``seq`` with a message."""
        log_ns = max(int(t_ns), self._last_ns)  # monotone: read back in call order
        self._last_ns = log_ns
        entry = {"seq": self._seq, "call": call, "t_ns": int(t_ns), **(fields or {})}
        self._seq += 1
        try:
            self.writer.write_json(JOURNAL_TOPIC, log_ns, entry)
        except (OSError, ValueError) as exc:  # RecordingError is a ValueError
            self.errors += 1
            if self.errors % 1000 == 1:
                log.warning("hub journal %s: write failed (%d so far): %s", self.path,
                            self.errors, exc)  # fmt: skip

    def received(self, publisher: str, kind: str, payload: bytes, received_ns: int) -> None:
        """:meth:`Hub.receive` was called."""
        b64 = base64.b64encode(payload).decode("ascii")
        self._write("receive", received_ns, {"publisher": publisher, "kind": kind, "payload": b64})

    def advanced(self, now_ns: int) -> None:
        """:meth:`Hub.advance` was called."""
        self._write("advance", now_ns)

    def flushed(self, now_ns: int) -> None:
        """:meth:`Hub.flush` was called."""
        self._write("flush", now_ns)

    def flush_if_due(self) -> None:
        """Close the chunk in progress if the flush interval has passed (crash safety)."""
        try:
            self.writer.flush_if_due()
        except (OSError, ValueError) as exc:
            self.errors += 1
            if self.errors % 1000 == 1:
                log.warning("hub journal %s: flush failed: %s", self.path, exc)

    def close(self) -> None:
        self.writer.close()


def is_journal(reader: RecordingReader) -> bool:
    """Whether the recording's files are hub journals (all of them; mixed: ValueError)."""
    sources = {f: m.get("source") == JOURNAL_SOURCE for f, m in reader.file_metadata.items()}
    if len(set(sources.values())) > 1:
        listed = ", ".join(f for f, journal in sources.items() if journal)
        raise ValueError(f"hub journals ({listed}) cannot be merged with recordings")
    return bool(sources) and all(sources.values())


def journal_hub(reader: RecordingReader, config: FleetConfig, seed: int | None = None) -> Hub:
    """A new hub as the journal's was set up (its seed unless ``seed``, latency, timeout)."""
    from runtime.fleet.hub import Hub

    meta = reader.metadata
    try:
        recorded_seed = int(meta["hub_seed"])
        latency_s = float(meta["hub_latency_s"])
        timeout_s = float(meta["hub_device_timeout_s"])
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{reader.files[0]}: hub journal metadata: {exc}") from None
    return Hub(
        config,
        seed=recorded_seed if seed is None else seed,
        latency_s=latency_s,
        device_timeout_s=timeout_s,
    )


def replay_journal(reader: RecordingReader, hub: Hub) -> Iterator[list[PairEstimate]]:
    """The estimates of each journaled call made again on ``hub``, in order. A gap in the
    sequence (a lost chunk) or an unknown call is a ValueError naming the entry; the end of a
    journal cut by a crash is its last complete chunk."""
    for expected, (_, log_ns, entry) in enumerate(reader.json_messages(JOURNAL_TOPIC)):
        where = f"{reader.files[0]}: journal entry at log time {log_ns}"
        if entry.get("seq") != expected:
            raise ValueError(f"{where}: seq {entry.get('seq')}, expected {expected} (lost data)")
        call, t_ns = entry.get("call"), entry.get("t_ns")
        if not isinstance(t_ns, int):
            raise ValueError(f"{where}: t_ns {t_ns!r} is not an integer")
        if call == "receive":
            try:
                payload = base64.b64decode(entry["payload"], validate=True)
                publisher, kind = str(entry["publisher"]), str(entry["kind"])
            except (KeyError, ValueError) as exc:
                raise ValueError(f"{where}: bad receive entry: {exc}") from None
            yield hub.receive(publisher, kind, payload, t_ns)
        elif call == "advance":
            yield hub.advance(t_ns)
        elif call == "flush":
            yield hub.flush(t_ns)
        else:
            raise ValueError(f"{where}: unknown call {call!r}")
