"""One fleet member process (``relpose fleet run``): robot role, hub role, or both.

Robot role: one :class:`drivers.ports.PortReader` thread per local device (the devices of
``robot`` in the fleet config); the main thread decodes the chunks, maps the monotonic
arrival stamps to the common time base (``t_real = t_mono + (realtime - monotonic)``, the
offset sampled at start and refreshed every second), and publishes the records and a health
report. Received estimates go to the config's outputs, from one hub at a time: the first by
id among the hubs heard within the device timeout (the others are counted, not written).
With a ``recording`` section in the config, the raw bytes of the local devices and their
disconnects are recorded as :class:`runtime.service.Service` records them, stamped in the
common time base, so that the recordings of all members replay together
(``relpose replay A.mcap B.mcap ...``). After a reconnect the device's odometry decoder
marks its next sample a discontinuity (the hub then does not integrate across the gap).

Hub role: accepted measurement messages are queued by the link's callbacks and fed by the
main thread to a :class:`runtime.fleet.hub.Hub` in arrival order; its estimates go to the
outputs and are published on ``relpose/<fleet>/estimates/<robot_i>/<robot_j>``. With role
``both`` the local records reach the hub directly and the member ignores its own messages.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import signal
import struct
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.base import StreamDecoder, make_decoder
from drivers.ports import PortReader, oldest_in_flight_ns
from drivers.recording import EVENT_DISCONNECTED, EVENTS_PREFIX, RecordingWriter
from drivers.records import OdometrySample, RangeSample
from runtime.config import FleetConfig
from runtime.estimator.estimates import PairEstimate
from runtime.fleet.auth import Opened
from runtime.fleet.codec import (
    CodecError,
    DeviceHealth,
    RobotHealth,
    decode_estimates,
    encode_estimates,
    encode_health,
    encode_odometry,
    encode_ranges,
)
from runtime.fleet.hub import Hub
from runtime.fleet.journal import HubJournal
from runtime.fleet.link import FleetLink, check_id, estimate_key, measurement_key
from runtime.notify import Heartbeat, Notifier
from runtime.outputs import Output
from runtime.service import (
    DEFAULT_ROTATE_BYTES,
    DRAIN_BUDGET_S,
    SHUTDOWN_BUDGET_S,
    build_recording,
    drain_queue,
    guarded,
    recorded_calibrations,
)

log = logging.getLogger("relpose.fleet")

ROLES = ("robot", "hub", "both")
# what a failed write raises: a recording, a RecordingError (a ValueError) as well
# what the codec's packing raises for a value its wire field cannot hold
_UNENCODABLE = (ValueError, OverflowError, struct.error)
_WRITE_ERRORS: dict[str, tuple[type[Exception], ...]] = {
    "output": (OSError,),
    "recording": (OSError, ValueError),
}


@dataclass(frozen=True)
class NodeOptions:
    """How one member joins the fleet."""

    fleet: str
    robot: str
    role: str
    key: bytes
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    latency_s: float = 0.1
    device_timeout_s: float = 1.0
    window_s: float = 5.0
    clock_limit_s: float = 0.05
    report_period_s: float = 1.0
    status_path: Path | None = None
    seed: int = 0
    journal_path: Path | None = None  # the hub's inputs (runtime/fleet/journal.py)

    def __post_init__(self) -> None:
        """Times must be finite and positive: a latency bound of 0 would refuse every record
        as ahead of its arrival, a window of 0 call every message stale, a negative device
        timeout every robot degraded."""
        for flag, value in (
            ("--latency", self.latency_s),
            ("--device-timeout", self.device_timeout_s),
            ("--window", self.window_s),
            ("--clock-limit", self.clock_limit_s),
            ("report period", self.report_period_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{flag} {value}: must be a finite number of seconds > 0")


class FleetNode:
    """Runs one member until stopped; see the module docstring."""

    def __init__(
        self,
        config: FleetConfig,
        options: NodeOptions,
        outputs: Sequence[Output] = (),
        *,
        output_stages: Sequence[str] | None = None,
        notifier: Notifier | None = None,
    ) -> None:
        if options.role not in ROLES:
            raise ValueError(f"role {options.role!r}: expected one of {', '.join(ROLES)}")
        if options.robot not in config.robots:
            raise ValueError(
                f"{config.source}: robot {options.robot!r} is not in the config "
                f"(robots: {', '.join(config.robots)})"
            )
        for r in config.robots:
            check_id(r, "robot id")
        self.config = config
        self.options = options
        self.outputs = list(outputs)
        # the stages written to the outputs (the config's outputs.stages; None: all); the hub
        # publishes every stage, each member writes its own choice
        self.output_stages = None if output_stages is None else frozenset(output_stages)
        self.notifier = notifier or Notifier()
        self.started_ns = time.monotonic_ns()
        self._queue: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=100000)
        self._gaps: set[str] = set()  # devices whose next chunk follows a lost one
        # hub health: when a measurement last reached the hub, and its epoch count's last rise
        self._hub_fed_ns: int | None = None
        self._hub_epochs = 0
        self._hub_epoch_ns: int | None = None
        self._stop = threading.Event()
        # a plain flag, not an Event: the SIGHUP handler runs in the main thread, and an
        # Event's set() there would deadlock on its lock if the signal came inside clear()
        self._reopen = False
        self.counters: Counter[str] = Counter()
        self._real_minus_mono_ns = time.time_ns() - time.monotonic_ns()
        self._caught_up = True  # the queue was empty after the last drain
        self.heartbeat = Heartbeat(self.notifier)
        is_hub = options.role in ("hub", "both")
        if options.journal_path is not None and not is_hub:
            raise ValueError(f"--journal: member {options.robot} has role robot, not a hub")
        self.journal: HubJournal | None = None  # opened last, below
        self.hub = (
            Hub(config, seed=options.seed, latency_s=options.latency_s,
                device_timeout_s=options.device_timeout_s)
            if is_hub else None
        )  # fmt: skip
        local = config.devices_of(options.robot) if options.role != "hub" else ()
        self.decoders: dict[str, StreamDecoder] = {
            d.name: make_decoder(d.driver, d.options) for d in local
        }
        self.device_measurements: Counter[str] = Counter()
        self.device_last_ns: dict[str, int] = {}  # monotonic read time of the newest data
        self.readers = {
            d.name: PortReader(d.url, self._on_chunk(d.name), baudrate=d.baudrate or 921600,
                               name=d.name, on_state=self._on_state)
            for d in local
        }  # fmt: skip
        self._last_stamp_ns: dict[str, int] = {}  # device -> its newest stamp (kept monotone)
        self.received_estimates: dict[tuple[str, str, str], PairEstimate] = {}
        self.link = FleetLink(
            options.fleet, options.robot, options.key, listen=options.listen,
            connect=options.connect, window_s=options.window_s,
            clock_limit_s=options.clock_limit_s,
        )  # fmt: skip
        fleet = options.fleet
        both = options.role == "both"
        if self.hub is not None:
            self.link.subscribe(f"relpose/{fleet}/*/*", self._enqueue("meas"), remote_only=both)
        if options.role == "robot":  # a hub has every estimate itself
            self.link.subscribe(f"relpose/{fleet}/estimates/*/*", self._enqueue("est"))
        self.hubs_heard_ns: dict[str, int] = {}  # hub -> monotonic time of its last estimates
        self.last_estimate_ns: int | None = None  # monotonic time estimates were last written
        # opened last: a failure above leaves no empty recording behind
        self.recording: RecordingWriter | None = (
            build_recording(config, local, source="relpose fleet run", time_base="realtime")
            if local
            else None
        )
        if self.recording is not None:
            log.info("recording to %s", self.recording.path)
        elif config.recording.get("path"):
            log.warning(
                "%s: recording.path ignored: member %s (role %s) reads no devices of its own",
                config.source, options.robot, options.role,
            )  # fmt: skip
        if options.journal_path is not None and self.hub is not None:
            self.journal = self.hub.journal = HubJournal(
                options.journal_path, config, seed=options.seed, latency_s=options.latency_s,
                device_timeout_s=options.device_timeout_s,
                calibrations=recorded_calibrations(config), rotate_bytes=DEFAULT_ROTATE_BYTES,
            )  # fmt: skip
            log.info("hub journal to %s", self.journal.path)

    # -- threads (ports, zenoh) --------------------------------------------------------------
    def _on_chunk(self, device: str) -> Callable[[bytes, int], None]:
        def on_chunk(data: bytes, host_time_ns: int) -> None:
            self._put_device(device, host_time_ns, data)

        return on_chunk

    def _on_state(self, device: str, connected: bool) -> None:
        """Reader thread: a disconnect goes through the queue so it stays in stream order."""
        if not connected:
            self._put_device(device, time.monotonic_ns(), None)

    def _put_device(self, device: str, t_ns: int, data: bytes | None) -> None:
        """Reader thread: queue a local chunk (``None``: a disconnect). A chunk or disconnect
        lost to a full queue breaks the device's stream as a disconnect does (as the
        service's): a disconnect goes in before its next chunk."""
        try:
            if data is None or device in self._gaps:
                self._queue.put_nowait(("gone", device, t_ns))
                self._gaps.discard(device)
            if data is not None:
                self._queue.put_nowait(("chunk", device, t_ns, data))
        except queue.Full:
            self.counters["queue_full"] += 1
            self._gaps.add(device)

    def _enqueue(self, tag: str) -> Callable[[str, Opened, int], None]:
        def handler(key_expr: str, opened: Opened, received_ns: int) -> None:
            self._put((tag, key_expr, opened, received_ns))

        return handler

    def _put(self, item: tuple[Any, ...]) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counters["queue_full"] += 1

    def stop(self) -> None:
        """Ask the main loop to finish (signal-safe)."""
        self._stop.set()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        signal.signal(signal.SIGINT, lambda *_: self.stop())
        signal.signal(signal.SIGHUP, lambda *_: setattr(self, "_reopen", True))

    # -- main loop ---------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> int:
        """Run until :meth:`stop` (or ``duration_s``); return the exit code."""
        for reader in self.readers.values():
            reader.start()
        deadline = None if duration_s is None else time.monotonic() + duration_s
        next_report = time.monotonic()
        code = 0
        try:
            while not self._stop.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                self._caught_up = caught_up = self._drain(timeout_s=0.005)
                if self.hub is not None and caught_up:  # not past data still queued
                    self._advance_on_clock()
                if self.recording is not None:  # the last input before a silence, too
                    self._guarded_write("recording", self.recording.flush_if_due)
                if self.journal is not None:
                    self.journal.flush_if_due()
                if self._reopen:
                    self._reopen = False
                    for out in self.outputs:
                        self._guarded_write("output", out.reopen)
                    log.info("outputs reopened")
                self._notify_systemd(time.monotonic_ns())
                if time.monotonic() >= next_report:
                    next_report = time.monotonic() + self.options.report_period_s
                    self._real_minus_mono_ns = time.time_ns() - time.monotonic_ns()
                    self._report()
        except Exception as exc:  # a bug must not leave outputs unflushed
            log.exception("fleet member failed: %s", exc)
            code = 1
        finally:
            self.notifier.stopping()
            self._shutdown(estimate=code == 0)
        return code

    def _notify_systemd(self, now_ns: int) -> None:
        """READY=1 once, then WATCHDOG=1 every interval while healthy (:class:`Heartbeat`)."""
        started = f"fleet {self.options.fleet} member {self.options.robot} started"
        if self.heartbeat.ready(now_ns, started):
            self.heartbeat.watchdog(now_ns, self.healthy)

    def _advance_on_clock(self) -> None:
        """Let the hub close the epochs whose latency bound has passed, but none ahead of a
        local read or a message stamped and not yet queued (as the service does:
        :meth:`runtime.service.Service._advance_on_clock`). Called with the queue empty."""
        assert self.hub is not None
        now = time.time_ns()
        local = oldest_in_flight_ns(self.readers.values())  # monotonic: to the common base
        pending = [now, self.link.in_flight_ns()]
        if local is not None:
            pending.append(local + self._real_minus_mono_ns)
        if not self._queue.empty():  # queued meanwhile: handled first, by the next drain
            return
        self._emit(self.hub.advance(min(t for t in pending if t is not None)))

    def _drain(self, timeout_s: float, budget_s: float = DRAIN_BUDGET_S) -> bool:
        """:func:`runtime.service.drain_queue` of the local chunks and remote messages."""
        return drain_queue(self._queue, self._handle, timeout_s, budget_s)

    def _handle(self, item: tuple[Any, ...]) -> None:
        tag = item[0]
        if tag == "chunk":
            self._local_chunk(item[1], item[2], item[3])
        elif tag == "gone":
            self._disconnected(item[1], item[2])
        elif tag == "meas":
            self._remote_measurement(item[1], item[2], item[3])
        else:
            self._remote_estimates(item[1], item[2])

    def _guarded_write(self, what: str, call: Callable[..., None], *args: Any) -> None:
        """One write to (or reopen of) an output or the recording; a failure (a full disk) is
        counted under ``<what>_errors`` and logged (the first, then every 1000th), and stops
        neither the member nor the other outputs (as the service's)."""
        try:
            call(*args)
        except _WRITE_ERRORS[what] as exc:
            key = f"{what}_errors"
            self.counters[key] += 1
            if self.counters[key] % 1000 == 1:
                log.warning("%s: write failed (%d so far): %s", what, self.counters[key], exc)

    def _stamp(self, device: str, mono_ns: int) -> int:
        """``mono_ns`` in the common time base, never before the device's previous stamp (the
        offset is refreshed every second, and a clock step moves it): a device's recorded
        bytes must keep their order."""
        real_ns = max(mono_ns + self._real_minus_mono_ns, self._last_stamp_ns.get(device, 0))
        self._last_stamp_ns[device] = real_ns
        return real_ns

    def _disconnected(self, device: str, mono_ns: int) -> None:
        mark = getattr(self.decoders[device], "mark_discontinuity", None)
        if mark is not None:
            mark("reconnect")
        self.counters["disconnects"] += 1
        recording = self.recording
        if recording is not None:
            real_ns = self._stamp(device, mono_ns)
            event = {"event": EVENT_DISCONNECTED}
            self._guarded_write(
                "recording", recording.write_json, EVENTS_PREFIX + device, real_ns, event
            )

    def _local_chunk(self, device: str, mono_ns: int, data: bytes) -> None:
        decoder = self.decoders[device]
        real_ns = self._stamp(device, mono_ns)
        recording = self.recording
        if recording is not None:  # the bytes as read, before anything can go wrong with them
            self._guarded_write("recording", recording.write_chunk, device, real_ns, data)
        self._publish(device, mono_ns, real_ns, decoder.feed(data, real_ns))

    def _finish_decoders(self) -> None:
        """Publish what the local decoders still hold at the end (LinkTrack frames behind
        an open candidate, which can no longer complete), as the service's flush does."""
        for device, decoder in self.decoders.items():
            finish = getattr(decoder, "finish", None)
            last = self._last_stamp_ns.get(device)
            if finish is not None and last is not None:
                read_ns = self.device_last_ns.get(device, time.monotonic_ns())
                self._publish(device, read_ns, last, finish(last))

    def _publish(self, device: str, mono_ns: int, real_ns: int, items: list[Any]) -> None:
        """Publish the measurements of a device's decoded items (and hand them to the hub)."""
        decoder = self.decoders[device]
        fleet, robot = self.options.fleet, self.options.robot
        for item in items:
            records = decoder.measurements(item, real_ns)
            ranges = [m for m in records if isinstance(m, RangeSample)]
            odometry = [m for m in records if isinstance(m, OdometrySample)]
            for kind, group, encode in (
                ("ranges", ranges, encode_ranges),
                ("odometry", odometry, encode_odometry),
            ):
                if not group:
                    continue
                self.device_measurements[device] += len(group)
                # when the data was read (the reader's stamp), not when it was decoded: a
                # member behind its queue must not count old data as fresh (as the service's
                # health.last_data_ns = t)
                self.device_last_ns[device] = mono_ns
                try:
                    payload = encode(device, group)
                except _UNENCODABLE as exc:
                    self.counters["unencodable"] += 1
                    log.debug("%s: cannot encode %s: %s", device, kind, exc)
                    continue
                self.link.put(measurement_key(fleet, robot, kind), payload)
                if self.hub is not None:  # the payload published, stamped when read, as a
                    # remote message is when received (and journaled the same way)
                    self._fed_hub()
                    self._emit(self.hub.receive(robot, kind, payload, real_ns))

    def _remote_measurement(self, key_expr: str, opened: Opened, received_ns: int) -> None:
        parts = key_expr.split("/")
        if len(parts) != 4 or parts[2] != opened.publisher:
            self.counters["publisher_key_mismatch"] += 1
            return
        assert self.hub is not None
        self._fed_hub()
        self._emit(self.hub.receive(opened.publisher, parts[3], opened.payload, received_ns))

    def current_hub(self, now_ns: int) -> str | None:
        """The hub whose estimates are written: the first by id among those heard lately."""
        live = [h for h, t in self.hubs_heard_ns.items() if now_ns - t <= self._timeout_ns]
        return min(live) if live else None

    def _remote_estimates(self, key_expr: str, opened: Opened) -> None:
        try:
            estimates = decode_estimates(opened.payload)
        except CodecError:
            self.counters["undecodable_estimates"] += 1
            return
        now = time.monotonic_ns()
        self.hubs_heard_ns[opened.publisher] = now
        if opened.publisher != self.current_hub(now):
            self.counters["estimates_other_hub"] += len(estimates)
            return
        self.counters["estimates_received"] += len(estimates)
        for e in estimates:
            self.received_estimates[(e.robot_i, e.robot_j, e.stage)] = e
        self._write_outputs(estimates)
        self.last_estimate_ns = now

    def _write_outputs(self, estimates: list[PairEstimate]) -> None:
        """The estimates of the output stages to every output (guarded)."""
        stages = self.output_stages
        if stages is not None:
            estimates = [e for e in estimates if e.stage in stages]
        if not estimates:
            return
        for out in self.outputs:
            self._guarded_write("output", out.write, estimates)

    def _emit(self, estimates: list[PairEstimate]) -> None:
        if not estimates:
            return
        self._write_outputs(estimates)
        self.last_estimate_ns = time.monotonic_ns()
        by_pair: dict[tuple[str, str], list[PairEstimate]] = defaultdict(list)
        for e in estimates:
            by_pair[(e.robot_i, e.robot_j)].append(e)
        for (ri, rj), group in by_pair.items():
            self.link.put(estimate_key(self.options.fleet, ri, rj), encode_estimates(group))

    # -- health ------------------------------------------------------------------------------
    @property
    def _timeout_ns(self) -> int:
        return int(self.options.device_timeout_s * 1e9)

    def _fed_hub(self) -> None:
        """A measurement reaches the hub; after a quiet spell its epochs get a fresh start
        (the first epoch is due a latency bound later, not at once)."""
        now = time.monotonic_ns()
        fed = self._hub_fed_ns
        if fed is None or now - fed > 2 * self._timeout_ns:
            self._hub_epoch_ns = now
        self._hub_fed_ns = now

    def healthy(self, now_ns: int) -> bool:
        """Readers alive and local data fresh (robot roles); hubs: while measurements reach
        the hub, its pipeline processes epochs (with estimates or without).

        A robot stays healthy without estimates: a silent hub must not get robots restarted.
        A hub stays healthy while no measurement reaches it (started before the robots, or a
        fleet gone quiet): a restart would not bring the robots, and under systemd's watchdog
        it would restart for as long as they are away.
        """
        age_ns = 2 * self._timeout_ns
        if not all(r.alive for r in self.readers.values()):
            return False
        if self.readers and not any(now_ns - t <= age_ns for t in self.device_last_ns.values()):
            return False
        if self.hub is None:
            return True
        epochs = self.hub.session.epochs()
        if epochs != self._hub_epochs:
            self._hub_epochs, self._hub_epoch_ns = epochs, now_ns
        fed = self._hub_fed_ns
        if fed is None or now_ns - fed > age_ns:
            return True
        return self._hub_epoch_ns is not None and now_ns - self._hub_epoch_ns <= age_ns

    def robot_health(self) -> RobotHealth:
        """This member's health report (published on ``relpose/<fleet>/<robot>/health``)."""
        now = time.monotonic_ns()
        devices = tuple(
            DeviceHealth(
                name,
                bool(reader.stats()["connected"]),
                self.device_measurements[name],
                None
                if name not in self.device_last_ns
                else (now - self.device_last_ns[name]) / 1e9,
            )
            for name, reader in self.readers.items()
        )
        return RobotHealth(
            self.options.robot, (now - self.started_ns) / 1e9, devices, self.link.published,
            self.link.publish_errors,
        )  # fmt: skip

    def status(self, *, stopped: bool = False) -> dict[str, Any]:
        """JSON-ready state of this member (the ``--status`` file); the last one, written at
        the stop, says ``"stopped": true`` and not healthy, as the service's does (a monitor
        must not read a stopped member's last report as a healthy one)."""
        health = self.robot_health()
        out: dict[str, Any] = {
            "fleet": self.options.fleet,
            "robot": self.options.robot,
            "role": self.options.role,
            "pid": os.getpid(),
            "uptime_s": health.uptime_s,
            "peers": self.link.peers(),
            "published": self.link.published,
            "publish_errors": self.link.publish_errors,
            "auth": dict(self.link.verifier.counters),
            "clock_offset_s": self.link.clock.offsets_s(),
            "clock_flagged": sorted(self.link.clock.flagged()),
            "counters": dict(self.counters),
            "devices": {
                d.name: {
                    "connected": d.connected,
                    "measurements": d.measurements,
                    "last_seen_age_s": d.last_seen_age_s,
                }
                for d in health.devices
            },
            "received_estimates": len(self.received_estimates),
            "current_hub": self.current_hub(time.monotonic_ns()),
            "healthy": not stopped and self.healthy(time.monotonic_ns()),
            "stopped": stopped,
        }
        if self.hub is not None:
            # Behind its queue, the hub reports what the data it has handled says (the same
            # view as its estimates' degraded flags) and how far behind it is.
            now_ns = time.time_ns()
            heard = self.hub.last_heard_ns.values()  # receive times of the data handled
            data_ns = now_ns if self._caught_up or not heard else min(max(heard), now_ns)
            out["hub"] = self.hub.status(data_ns)
            out["hub"]["behind_s"] = (now_ns - data_ns) / 1e9
        return out

    def _report(self, *, stopped: bool = False) -> None:
        if self.options.role != "hub":
            try:
                payload = encode_health(self.robot_health())
            except _UNENCODABLE as exc:  # counted; the status below still goes out
                self.counters["unencodable"] += 1
                log.debug("cannot encode the health report: %s", exc)
            else:
                self.link.put(
                    measurement_key(self.options.fleet, self.options.robot, "health"), payload
                )
        status = self.status(stopped=stopped)
        flagged = status["clock_flagged"]
        if flagged:
            log.warning("clock offset above %.3f s: %s", self.options.clock_limit_s, flagged)
        line = (
            f"peers {status['peers']}; published {status['published']}; auth {status['auth']}"
            + (f"; hub estimates {status['hub']['estimates']}" if self.hub is not None else "")
        )
        self.notifier.status(line)
        if self.options.status_path is not None:
            tmp = self.options.status_path.with_suffix(".tmp")
            try:
                tmp.write_text(json.dumps(status, indent=1))
                os.replace(tmp, self.options.status_path)
            except OSError as exc:  # a full disk: the next report tries again
                self.counters["status_errors"] += 1
                if self.counters["status_errors"] % 60 == 1:  # once a minute, not every report
                    log.warning("status file %s: %s", self.options.status_path, exc)

    def _shutdown(self, estimate: bool = True) -> None:
        """Stop the readers, work off the queue for at most ``SHUTDOWN_BUDGET_S`` (not at all
        after a failure), record the local chunks still queued, flush the hub's open epochs
        if the queue was worked off, and close everything. Each step is guarded (as the
        service's): one that fails, e.g. on the item that stopped the loop, leaves the others
        to run, and the recording is always finished."""
        PortReader.stop_all(self.readers.values(), timeout_s=0.5)  # 0.5 s for all of them
        worked_off = [False]

        def work_off() -> None:
            worked_off[0] = self._drain(timeout_s=0.0, budget_s=SHUTDOWN_BUDGET_S)

        if estimate:
            guarded("handling the queued input", work_off)
        guarded("recording the queued input", self._record_queued)
        if worked_off[0]:
            guarded("finishing the decoders", self._finish_decoders)
        hub = self.hub
        if hub is not None and worked_off[0]:
            guarded("flushing the hub", lambda: self._emit(hub.flush(time.time_ns())))
        if self.options.status_path is not None:
            guarded("writing the status file", lambda: self._report(stopped=True))
        for out in self.outputs:
            guarded(f"closing output {type(out).__name__}", out.close)
        if self.recording is not None:
            guarded("closing the recording", self.recording.close)
        if self.journal is not None:
            guarded("closing the hub journal", self.journal.close)
        guarded("closing the fleet link", self.link.close)
        if self.counters:  # lost chunks (queue_full), failed writes, ...: said once at the end
            log.info("stopped; counters: %s", dict(sorted(self.counters.items())))

    def _record_queued(self) -> None:
        """Put the local chunks and disconnects still queued into the recording without
        handling them; remote messages still queued are dropped. Both are counted."""
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            tag = item[0]
            if tag == "chunk":
                self.counters["chunks_recorded_not_handled"] += 1
                recording, device, data = self.recording, item[1], item[3]
                if recording is not None:
                    stamp = self._stamp(device, item[2])
                    self._guarded_write("recording", recording.write_chunk, device, stamp, data)
            elif tag == "gone":
                self._disconnected(item[1], item[2])
            else:
                self.counters["messages_dropped_at_shutdown"] += 1
