"""The on-robot service (``relpose run``): port threads, the session, outputs, health.

Imperative shell around :class:`runtime.session.Session`: one :class:`drivers.ports.PortReader`
thread per device pushes ``(device, host_time_ns, bytes)`` into one bounded queue; the main
thread records the raw bytes, feeds the session, writes the estimates, and reports health
(log line, sd_notify ``STATUS=``, ``WATCHDOG=1`` only while healthy). SIGTERM/SIGINT stop it
cleanly (outputs and the recording flushed), SIGHUP reopens the output files.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from drivers.ports import PortReader, oldest_in_flight_ns
from drivers.recording import EVENT_DISCONNECTED, EVENTS_PREFIX, RecordingWriter
from runtime.config import DeviceConfig, FleetConfig
from runtime.estimator.estimates import STAGES, PairEstimate
from runtime.notify import Heartbeat, Notifier
from runtime.outputs import (
    CsvOutput,
    JsonLinesOutput,
    Output,
    TumOutput,
    UdpOutput,
    tum_stem,
    udp_destination,
)
from runtime.session import NodeIdMismatch, Session, format_diagnostics, pipeline_options

# Longest stretch the main loop spends on queued input before it reports and pings the
# watchdog again (the fleet members share it); the clock closes epochs only once the queue
# is empty, never ahead of data still queued.
DRAIN_BUDGET_S = 0.05
# How long after SIGTERM shutdown goes on estimating what is queued (it must end within 2 s);
# what is left after it is recorded, not estimated.
SHUTDOWN_BUDGET_S = 0.75
# READY=1 waits for every port to open and the first epoch; past this, the first epoch alone
# (a node unplugged at boot would otherwise have systemd kill and restart the service for good:
# TimeoutStartSec=30 in the unit).
READY_TIMEOUT_S = 10.0
# decoder counters of input that decoded to nothing: bytes outside every valid frame
# (LinkTrack, MAVLink; not their candidate-level counters, which a clean stream also moves
# when a false header inside a frame not complete yet is tried) and rejected lines
DECODE_ERROR_COUNTERS = (
    "bytes_discarded",  # LinkTrack, MAVLink
    "garbage_bytes", "bad_checksum", "malformed", "overlong_lines",  # serial odometry
)  # fmt: skip

log = logging.getLogger("relpose.service")

T = TypeVar("T")


def drain_queue(
    items: queue.Queue[T],
    handle: Callable[[T], None],
    timeout_s: float,
    budget_s: float = DRAIN_BUDGET_S,
    slowest_s: float = 0.0,
) -> bool:
    """Handle queued items until the queue is empty (True) or the budget is spent (False),
    waiting up to ``timeout_s`` for the first: a main loop that falls behind (an overloaded
    host) still comes back to report its status, ping the watchdog and handle SIGHUP. The
    budget counts as spent once the slowest item (so far, or ``slowest_s`` seen before) would
    no longer fit in what is left, so that one more slow item (an epoch's estimation) does not
    overrun it."""
    if slowest_s >= budget_s:  # not even one more item fits
        return items.empty()
    try:
        item = items.get(timeout=timeout_s)
    except queue.Empty:
        return True
    end = time.monotonic() + budget_s
    slowest = slowest_s
    while True:
        began = time.monotonic()
        handle(item)
        done = time.monotonic()
        slowest = max(slowest, done - began)
        if items.empty():  # worked off: True even if the budget is spent too
            return True
        if done + slowest >= end:
            return False
        item = items.get_nowait()  # one consumer: what is not empty stays so


OUTPUT_KEYS = ("jsonl", "csv", "tum", "udp", "stages")
RECORDING_KEYS = ("path", "rotate_bytes", "chunk_bytes", "flush_interval_s")
# Parts of 64 MiB unless ``recording.rotate_bytes`` says otherwise: the MCAP writer keeps an
# index entry (about 1 kB) per chunk until its file is finished, and a chunk closes every
# flush interval (1 s), so one file for weeks would grow the service by about 80 MB a day.
DEFAULT_ROTATE_BYTES = 64 * 2**20


def state_path(value: str) -> Path:
    """Relative output paths live in systemd's StateDirectory when there is one."""
    path = Path(value)
    state = os.environ.get("STATE_DIRECTORY")
    return path if path.is_absolute() or not state else Path(state.split(":")[0]) / path


def _udp_destination(config: FleetConfig) -> tuple[str, int] | None:
    """``outputs.udp`` ("HOST:PORT", ":PORT" or {host, port}) checked and resolved."""
    udp = config.outputs.get("udp")
    if udp is None:
        return None
    if isinstance(udp, dict):
        for key in udp:
            if key not in ("host", "port"):
                raise config.error(f"outputs.udp.{key}", "unknown key (known: host, port)")
        if "port" not in udp:
            raise config.error("outputs.udp", "needs a port")
        host, port = udp.get("host", "127.0.0.1"), udp["port"]
        host_key, port_key = "outputs.udp.host", "outputs.udp.port"
    elif isinstance(udp, str) and udp.rpartition(":")[2].isdigit():
        host, _, digits = udp.rpartition(":")
        host, port = host or "127.0.0.1", int(digits)
        host_key = port_key = "outputs.udp"
    else:
        raise config.error("outputs.udp", f"expected HOST:PORT or {{host, port}}, got {udp!r}")
    try:
        return udp_destination(host, port)
    except ValueError as exc:  # "UDP port ..." or "UDP host ..."
        key = port_key if str(exc).startswith("UDP port") else host_key
        raise config.error(key, str(exc)) from None


def check_sections(config: FleetConfig) -> None:
    """Validate the ``outputs`` and ``recording`` mappings (located ConfigError).

    Output stages must be stages the estimator computes (a typo would write nothing).
    """
    for section, known in (("outputs", OUTPUT_KEYS), ("recording", RECORDING_KEYS)):
        for key in getattr(config, section):
            if key not in known:
                raise config.error(f"{section}.{key}", f"unknown key (known: {', '.join(known)})")
    path_keys = [("outputs", k) for k in ("jsonl", "csv", "tum")] + [("recording", "path")]
    for section, key in path_keys:
        spec = getattr(config, section)
        if key in spec and (not isinstance(spec[key], str) or not spec[key]):
            raise config.error(f"{section}.{key}", f"expected a file path, got {spec[key]!r}")
    _udp_destination(config)
    if "stages" in config.outputs:
        stages = config.outputs["stages"]
        if not isinstance(stages, list) or not stages:
            raise config.error("outputs.stages", f"expected a list of stage names, got {stages!r}")
        computed = pipeline_options(config).stages
        for i, stage in enumerate(stages):
            if stage not in STAGES:
                raise config.error(
                    f"outputs.stages[{i}]",
                    f"unknown stage {stage!r} (known: {', '.join(STAGES)})",
                )
            if stage not in computed:
                raise config.error(
                    f"outputs.stages[{i}]",
                    f"stage {stage!r} is not computed (estimator.stages: {', '.join(computed)})",
                )
    if "tum" in config.outputs:
        _check_tum_files(config)
    for key in ("rotate_bytes", "chunk_bytes"):  # rotate_bytes: null means no rotation
        if key not in config.recording or (key == "rotate_bytes" and config.recording[key] is None):
            continue
        value = config.recording[key]
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise config.error(f"recording.{key}", f"expected a positive integer, got {value!r}")
    if "flush_interval_s" in config.recording:
        value = config.recording["flush_interval_s"]
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
            or value <= 0
        ):
            raise config.error(
                "recording.flush_interval_s", f"expected a number > 0 (seconds), got {value!r}"
            )


# TUM files open at once (one per pair and stage) at most: a process may open 1024 files
MAX_TUM_FILES = 512


def _check_tum_files(config: FleetConfig) -> None:
    """``outputs.tum``: one file name per robot pair (robot ids may hold ``_``: pairs (a, b_c)
    and (a_b, c) would write one file ``T_a_b_c``), and not too many files open at once."""
    robots = list(config.robots)
    owner: dict[str, frozenset[str]] = {}
    for i in robots:
        for j in robots:
            pair = frozenset((i, j))
            name = tum_stem(i, j)
            if i != j and owner.setdefault(name, pair) != pair:
                other = " and ".join(sorted(owner[name]))
                raise config.error(
                    "outputs.tum",
                    f"robots {i} and {j} would share the TUM files {name}.* with robots "
                    f"{other}: rename a robot",
                )
    stages = config.outputs.get("stages") or pipeline_options(config).stages
    files = len(robots) * (len(robots) - 1) // 2 * len(stages)
    if files > MAX_TUM_FILES:
        raise config.error(
            "outputs.tum",
            f"{files} TUM files (one per robot pair and stage) would be open at once, more than "
            f"{MAX_TUM_FILES}: choose fewer outputs.stages",
        )


def validate_config(config: FleetConfig) -> Session:
    """Every check :class:`Service` makes before it opens a device (``relpose config check``).

    Builds the session exactly as the service does (calibrations, decoders, estimator
    options, pipeline) and checks the outputs and recording sections; returns the session.
    Raises a located :class:`~runtime.config.ConfigError` or a ``CalibrationError``.
    """
    session = Session(config, strict_node_ids=True)
    check_sections(config)
    for robot in config.robots:  # a fleet's robots are other hosts: each one's own ports
        check_one_port_each(config, config.devices_of(robot))
    return session


def check_one_port_each(config: FleetConfig, devices: Sequence[DeviceConfig]) -> None:
    """Two of ``devices`` (this host's) whose paths exist and are one device (udev symlinks,
    e.g. a by-id name and its ttyUSB): a located error, not a second reader retrying for ever
    on the first's exclusive lock. Paths that do not exist yet are left to the readers."""
    seen: dict[str, str] = {}
    for device in devices:
        if not device.url.startswith("/"):
            continue
        try:
            real = os.path.realpath(device.url, strict=True)
        except OSError:
            continue
        if real in seen:
            i = config.devices.index(device)
            raise config.error(
                f"devices[{i}].url", f"{device.url} is {real}, the port of device {seen[real]!r}"
            )
        seen[real] = device.name


def _opened(config: FleetConfig, key: str, factory: Callable[[Path], Any], path: Path) -> Any:
    """``factory(path)``, an ``OSError`` (missing folder, permissions) located at ``key``."""
    try:
        return factory(path)
    except OSError as exc:
        raise config.error(key, f"cannot open {path}: {exc.strerror or exc}") from None


def build_outputs(config: FleetConfig) -> tuple[list[Output], tuple[str, ...] | None]:
    """Output writers from the config's ``outputs`` mapping, and the stages they receive.

    UDP comes first: the robot's software reads the datagram, so it must not wait behind the
    file writes and their flush (with ``jsonl`` and ``udp``, 9 estimates an epoch, the datagram
    went out after 192 µs p50 / 383 µs p99 behind the JSON-lines file, 84 / 202 µs first).
    """
    check_sections(config)
    spec = config.outputs
    outputs: list[Output] = []
    udp = _udp_destination(config)
    if udp is not None:
        outputs.append(UdpOutput(*udp))
    for key, factory in (("jsonl", JsonLinesOutput), ("csv", CsvOutput), ("tum", TumOutput)):
        if key in spec:
            outputs.append(_opened(config, f"outputs.{key}", factory, state_path(spec[key])))
    stages = tuple(spec["stages"]) if "stages" in spec else None
    return outputs, stages


def recorded_calibrations(config: FleetConfig) -> dict[str, str]:
    """The text of every robot's calibration file, by robot id, for the recording: a replay
    then uses what this run used, whatever the files say later (a new calibration)."""
    out = {}
    for rid, robot in config.robots.items():
        if robot.calibration is None:
            continue
        try:
            out[rid] = Path(robot.calibration).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:  # loaded a moment ago: gone meanwhile
            log.warning("recording without robot %s's calibration %s: %s", rid,
                        robot.calibration, exc)  # fmt: skip
    return out


def build_recording(
    config: FleetConfig,
    devices: Sequence[DeviceConfig] | None = None,
    source: str = "relpose run",
    time_base: str = "monotonic",
) -> RecordingWriter | None:
    """The raw-input recording from the config's ``recording`` mapping (None if absent), with
    a channel for each of ``devices`` (default: every device of the config); ``time_base``
    names the clock of its stamps (``monotonic``: this host's; ``realtime``: a fleet's
    common CLOCK_REALTIME), so that recordings on different clocks are never merged."""
    check_sections(config)
    spec = config.recording
    if "path" not in spec:
        return None

    def open_writer(path: Path) -> RecordingWriter:
        path.parent.mkdir(parents=True, exist_ok=True)
        return RecordingWriter(
            path,
            config_yaml=config.to_yaml(),
            calibrations=recorded_calibrations(config),
            metadata={"source": source, "config_file": config.source, "time_base": time_base},
            rotate_bytes=spec.get("rotate_bytes", DEFAULT_ROTATE_BYTES),
            chunk_bytes=int(spec.get("chunk_bytes", 256 * 1024)),
            flush_interval_s=float(spec.get("flush_interval_s", 1.0)),
            keep_existing=True,  # a restart must not overwrite the run that failed
        )

    writer = _opened(config, "recording.path", open_writer, state_path(spec["path"]))
    for d in config.devices if devices is None else devices:
        writer.add_device(
            d.name, driver=d.driver, robot=d.robot, port=d.url, baudrate=d.baudrate,
            options=d.options,
        )  # fmt: skip
    return writer


@dataclass
class Health:
    """What the service knows about itself, refreshed every report period."""

    started_ns: int
    epochs: int = 0
    last_epoch_t_ns: int | None = None  # the epoch of the newest estimates written
    estimates: int = 0
    dropped_chunks: int = 0  # lost to a full queue (each breaks its device's stream)
    dropped_by_device: Counter[str] = field(default_factory=Counter)
    last_epoch_ns: int | None = None  # monotonic time the newest estimate was written
    last_data_ns: int | None = None  # monotonic time of the newest decoded measurement
    epochs_run: int = 0  # epochs the pipeline processed, with estimates or without
    last_run_ns: int | None = None  # monotonic time the pipeline last processed an epoch
    latencies_ms: list[float] = field(default_factory=list)
    output_errors: Counter[str] = field(default_factory=Counter)  # failed writes per output
    unestimated_chunks: int = 0  # queued at shutdown past its budget: recorded only

    def latency_percentiles(self) -> tuple[float, float]:
        if not self.latencies_ms:
            return float("nan"), float("nan")
        p50, p99 = np.percentile(self.latencies_ms, [50, 99])
        return float(p50), float(p99)


class Service:
    """Run the fleet configuration on live ports until stopped."""

    def __init__(
        self,
        config: FleetConfig,
        *,
        seed: int = 0,
        outputs: Sequence[Output] | None = None,
        output_stages: Sequence[str] | None = None,
        notifier: Notifier | None = None,
        queue_size: int = 10000,
        report_period_s: float = 1.0,
        status_path: str | Path | None = None,
        max_data_age_s: float = 2.0,
        device_timeout_s: float = 1.0,
        on_report: Callable[[str], None] | None = None,
        shutdown_budget_s: float = SHUTDOWN_BUDGET_S,
        ready_timeout_s: float = READY_TIMEOUT_S,
    ) -> None:
        self.config = config
        self.ready_timeout_s = ready_timeout_s
        self.session = Session(
            config, seed=seed, strict_node_ids=True, device_timeout_ns=int(device_timeout_s * 1e9)
        )
        check_one_port_each(config, config.devices)
        if outputs is None:
            built, stages = build_outputs(config)
            self.outputs = built
            self.output_stages = stages if output_stages is None else tuple(output_stages)
        else:
            self.outputs = list(outputs)
            self.output_stages = None if output_stages is None else tuple(output_stages)
        self.recording = build_recording(config)
        if self.recording is not None:
            log.info("recording to %s", self.recording.path)
        self.notifier = notifier or Notifier()
        self.report_period_ns = int(report_period_s * 1e9)
        self.status_path = None if status_path is None else Path(status_path)
        self._status_errors = 0
        # measurements per device at the previous report: rates are over the last period
        self._rate_base: tuple[int, dict[str, int]] | None = None
        # an epoch closes at most a period plus the latency bound after its data: with long
        # epochs (epoch_period_s of seconds) the health age grows with them, or a healthy
        # service would stop pinging between two epochs
        batcher = self.session.batcher
        self.max_data_age_ns = max(
            int(max_data_age_s * 1e9), 2 * (batcher.period_ns + batcher.latency_ns)
        )
        self.device_timeout_ns = int(device_timeout_s * 1e9)
        self.on_report = on_report
        self.shutdown_budget_s = shutdown_budget_s
        # (device, host_time_ns, bytes); bytes None marks a disconnect of that device.
        self._queue: queue.Queue[tuple[str, int, bytes | None]] = queue.Queue(maxsize=queue_size)
        self._handle_s: deque[float] = deque(maxlen=250)  # the last chunks' handling times
        self._stop = threading.Event()
        self._stop_ns: int | None = None  # when stop() was first asked for
        # a plain flag, not an Event: the SIGHUP handler runs in the main thread, and an
        # Event's set() there would deadlock on its lock if the signal came inside clear()
        self._reopen = False
        self.health = Health(time.monotonic_ns())
        self.readers: dict[str, PortReader] = {}
        for d in config.devices:
            self.readers[d.name] = PortReader(
                d.url,
                self._make_callback(d.name),
                baudrate=d.baudrate or 921600,
                name=d.name,
                on_state=self._on_state,
                frames_probe=self._frames_probe(d.name),
            )
        self.heartbeat = Heartbeat(self.notifier)
        self._gaps: set[str] = set()  # devices whose next chunk follows a lost one

    # -- threads -----------------------------------------------------------------------------
    def _make_callback(self, device: str) -> Callable[[bytes, int], None]:
        def on_chunk(data: bytes, host_time_ns: int) -> None:
            self._put(device, host_time_ns, data)

        return on_chunk

    def _on_state(self, device: str, connected: bool) -> None:
        """Reader thread: a disconnect goes through the queue so it stays in stream order."""
        if not connected:
            self._put(device, time.monotonic_ns(), None)

    def _put(self, device: str, t_ns: int, data: bytes | None) -> None:
        """Reader thread: queue a chunk (or a disconnect, ``None``). One lost to a full queue
        breaks the device's stream as a disconnect does: a disconnect goes in before the
        device's next chunk (a decoder must not join the bytes on both sides of the gap, nor
        odometry integrate across it), and the recording shows it."""
        try:
            if data is None or device in self._gaps:  # one disconnect covers both
                self._queue.put_nowait((device, t_ns, None))
                self._gaps.discard(device)
            if data is not None:
                self._queue.put_nowait((device, t_ns, data))
        except queue.Full:
            self.health.dropped_chunks += 1
            self.health.dropped_by_device[device] += 1
            self._gaps.add(device)

    def _frames_probe(self, device: str) -> Callable[[], int]:
        state = self.session.devices[device]

        def probe() -> int:  # runs in the reader thread: reads one attribute, copies nothing
            # (counters() iterates dicts the main thread grows: "changed size during iteration")
            total = getattr(state.decoder, "frames_total", None)
            return state.measurements if total is None else int(total)

        return probe

    def stop(self) -> None:
        """Ask the main loop to finish (signal-safe)."""
        if self._stop_ns is None:
            self._stop_ns = time.monotonic_ns()
        self._stop.set()

    def reopen_outputs(self) -> None:
        """Ask the main loop to reopen output files (SIGHUP)."""
        self._reopen = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        signal.signal(signal.SIGINT, lambda *_: self.stop())
        signal.signal(signal.SIGHUP, lambda *_: self.reopen_outputs())

    # -- main loop ---------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> int:
        """Run until :meth:`stop` (or ``duration_s``); return the exit code."""
        for reader in self.readers.values():
            reader.start()
        deadline = None if duration_s is None else time.monotonic_ns() + int(duration_s * 1e9)
        next_report = time.monotonic_ns() + self.report_period_ns
        code, failure = 0, False
        try:
            while not self._stop.is_set():
                now = time.monotonic_ns()
                if deadline is not None and now >= deadline:
                    break
                if self._drain(timeout_s=0.005):  # never close an epoch ahead of queued data
                    self._advance_on_clock()
                if self.recording is not None:  # the last input before a silence, too
                    try:
                        self.recording.flush_if_due()
                    except OSError as exc:
                        self._output_failed(self.recording, exc)
                if self._reopen:
                    self._reopen = False
                    for out in self.outputs:
                        try:
                            out.reopen()
                        except OSError as exc:  # a full disk: the next SIGHUP tries again
                            self._output_failed(out, exc)
                    log.info("outputs reopened")
                now = time.monotonic_ns()
                self._note_epochs_run(now)
                # an epoch ran (the clock closes them, with data or not) on decoded data
                if (
                    not self.heartbeat.ready_sent
                    and self.health.epochs_run
                    and self.health.last_data_ns
                ):
                    self._try_ready(now)
                self.heartbeat.watchdog(now, self.healthy)
                if now >= next_report:
                    next_report = now + self.report_period_ns
                    self._report()
        except NodeIdMismatch:  # a configuration error found at run time: relpose run exits 2
            failure = True
            raise
        except Exception as exc:  # a bug must not leave the outputs unflushed
            log.exception("service failed: %s", exc)
            code = 1
        finally:
            self.notifier.stopping()
            self._shutdown(estimate=code == 0 and not failure)
        return code

    def _try_ready(self, now_ns: int) -> None:
        """READY=1 once every port opened, or ``ready_timeout_s`` after start without some: a
        port absent at boot must not have systemd restart-loop us."""
        waited_s = (now_ns - self.health.started_ns) / 1e9
        missing = [name for name, r in self.readers.items() if not r.stats()["opens"]]
        if missing and waited_s < self.ready_timeout_s:
            return
        summary = self.summary()
        if self.heartbeat.ready(now_ns, summary):
            log.info("ready: %s", summary)
            if missing:
                log.warning(
                    "ready after %.0f s without %s (not open yet; estimating with the rest)",
                    waited_s, ", ".join(missing),
                )  # fmt: skip

    def _advance_on_clock(self) -> None:
        """Close the epochs whose latency bound has passed on the clock, but none ahead of a
        read a reader has stamped and not yet queued (a reader held up between the two, on a
        loaded host, would otherwise find its epoch closed: live data lost that a replay of
        the same recording keeps). Called with the queue found empty."""
        now = time.monotonic_ns()
        pending = oldest_in_flight_ns(self.readers.values())
        if not self._queue.empty():  # queued meanwhile: handled first, by the next drain
            return
        self._emit_stages(
            self.session.advance_to_stages(now if pending is None else min(now, pending))
        )

    def _drain(
        self, timeout_s: float, budget_s: float = DRAIN_BUDGET_S, slowest_s: float = 0.0
    ) -> bool:
        """:func:`drain_queue` of the readers' chunks and disconnect markers."""
        return drain_queue(self._queue, self._timed_handle, timeout_s, budget_s, slowest_s)

    def _timed_handle(self, item: tuple[str, int, bytes | None]) -> None:
        began = time.monotonic()
        self._handle(item)
        self._handle_s.append(time.monotonic() - began)

    def _handle(self, item: tuple[str, int, bytes | None]) -> None:
        device, t, data = item
        if data is None:
            self.session.disconnected(device)
            self._record(device, t, None)
            return
        self._record(device, t, data)
        before = self.session.devices[device].measurements
        previous, self.health.last_data_ns = self.health.last_data_ns, t  # the epochs this
        self._emit_stages(self.session.feed_stages(device, t, data))  # completes count from t
        if self.session.devices[device].measurements == before:  # no data in it after all
            self.health.last_data_ns = previous

    def _emit_stages(self, batches: Iterator[list[PairEstimate]]) -> None:
        """Write each stage's estimates as the pipeline yields them (T̂ before the PF runs).

        Should a write fail, the epochs are still run to their end before the error goes on,
        so that the pipeline is never left between two stages.
        """
        try:
            for batch in batches:
                self._emit(batch)
        finally:
            for _ in batches:
                pass

    def _emit(self, estimates: list[PairEstimate]) -> None:
        if not estimates:
            return
        now = time.monotonic_ns()
        chosen = (
            estimates
            if self.output_stages is None
            else [e for e in estimates if e.stage in self.output_stages]
        )
        if chosen:
            for out in self.outputs:
                try:
                    out.write(chosen)
                except (OSError, ValueError) as exc:  # a full disk, a removed folder, a file
                    self._output_failed(out, exc)  # a failed reopen left closed: no other output
        health = self.health
        new_epoch = estimates[0].t_ns != health.last_epoch_t_ns  # a batch: one stage, one epoch
        if new_epoch:
            health.epochs += 1
            health.last_epoch_t_ns = estimates[0].t_ns
        health.estimates += len(chosen)
        health.last_epoch_ns = now
        newest = health.last_data_ns
        if newest is not None:  # per epoch: newest data to its last stage written
            latency_ms = (now - newest) / 1e6
            if new_epoch or not health.latencies_ms:
                health.latencies_ms.append(latency_ms)
                del health.latencies_ms[:-1000]
            else:
                health.latencies_ms[-1] = latency_ms

    def _output_failed(self, out: Output | RecordingWriter, exc: Exception) -> None:
        """Count a failed write; log the first of each output and then every 1000th."""
        where = getattr(out, "path", None) or getattr(out, "directory", None)
        name = type(out).__name__ + (f" {where}" if where is not None else "")
        errors = self.health.output_errors
        errors[name] += 1
        if errors[name] % 1000 == 1:
            log.warning("output %s: write failed (%d so far): %s", name, errors[name], exc)

    def _note_epochs_run(self, now_ns: int) -> None:
        """When the pipeline last processed an epoch (checked once a loop: a counter read)."""
        n = self.session.epochs()
        if n != self.health.epochs_run:
            self.health.epochs_run, self.health.last_run_ns = n, now_ns

    def healthy(self, now_ns: int) -> bool:
        """All reader threads alive, data fresh and the pipeline processing epochs, within the
        age limit. An epoch without estimates counts: a robot that boots before its peers
        (its nodes range only each other) is healthy, it has nobody to estimate yet; a
        restart would not bring the peers."""
        if not all(r.alive for r in self.readers.values()):
            return False
        last_data, last_run = self.health.last_data_ns, self.health.last_run_ns
        return (
            last_data is not None
            and last_run is not None
            and now_ns - last_data <= self.max_data_age_ns
            and now_ns - last_run <= self.max_data_age_ns
        )

    def device_health(self) -> dict[str, dict[str, Any]]:
        """Per device: connected, rate (measurements per second over the last report period;
        since the start before the first report), last-seen age, decode errors, decoder
        counters."""
        now = time.monotonic_ns()
        out = {}
        base_ns, base = self._rate_base or (self.health.started_ns, {})
        elapsed = max((now - base_ns) / 1e9, 1e-9)
        for name, state in self.session.devices.items():
            stats = self.readers[name].stats()
            last = state.last_measurement_ns
            counters = state.decoder.counters()
            out[name] = {
                "connected": stats["connected"],
                "outages": stats["outages"],
                "dropped_chunks": self.health.dropped_by_device[name],
                "measurements_per_s": (state.measurements - base.get(name, 0)) / elapsed,
                "last_seen_age_s": None if last is None else (now - last) / 1e9,
                "decode_errors": sum(counters.get(k, 0) for k in DECODE_ERROR_COUNTERS),
                "decoder": counters,
                "no_frame_warning": stats["no_frame_warning"],
            }
        return out

    def summary(self) -> str:
        """One line for STATUS= and the log."""
        now = time.monotonic_ns()
        devs = self.device_health()
        up = sum(1 for d in devs.values() if d["connected"])
        fresh = sum(
            1
            for d in devs.values()
            if d["last_seen_age_s"] is not None
            and d["last_seen_age_s"] * 1e9 < self.device_timeout_ns
        )
        p50, p99 = self.health.latency_percentiles()
        state = "ok" if self.healthy(now) else "degraded"
        failed = sum(self.health.output_errors.values())
        udp_dropped = sum(out.dropped for out in self.outputs if isinstance(out, UdpOutput))
        tum_skipped = sum(out.skipped for out in self.outputs if isinstance(out, TumOutput))
        decode_errors = sum(d["decode_errors"] for d in devs.values())
        queued = self._queue.qsize()
        last = self.health.last_data_ns
        behind_s = (now - last) / 1e9 if queued and last is not None else 0.0
        return (
            f"{state}: devices {up}/{len(devs)} open, {fresh} fresh; epochs {self.health.epochs}; "
            f"latency p50 {p50:.1f} ms p99 {p99:.1f} ms; dropped {self.health.dropped_chunks}"
            + (f"; behind {behind_s:.1f} s ({queued} queued)" if behind_s > 0.1 else "")
            + (f"; decode errors {decode_errors}" if decode_errors else "")
            + (f"; output errors {failed}" if failed else "")
            + (f"; udp datagrams dropped {udp_dropped}" if udp_dropped else "")
            + (f"; tum rows skipped {tum_skipped}" if tum_skipped else "")
        )

    def _report(self) -> None:
        line = self.summary()
        self.notifier.status(line)
        if self.on_report is not None:
            self.on_report(line)
        else:
            log.info("%s", line)
        if self.status_path is not None:
            self._write_status(line)
        self._rate_base = (
            time.monotonic_ns(),
            {name: state.measurements for name, state in self.session.devices.items()},
        )

    def status(self, line: str | None = None, *, stopped: bool = False) -> dict[str, Any]:
        """The health as JSON-ready data: when (UNIX time, uptime), the STATUS line, healthy,
        stopped, epochs, latency, and per device connected, rate, last-seen age, dropped
        reads, decode errors and counters."""
        p50, p99 = self.health.latency_percentiles()
        now = time.monotonic_ns()
        return {
            "time_unix_s": time.time(),
            "uptime_s": (now - self.health.started_ns) / 1e9,
            "summary": self.summary() if line is None else line,
            "healthy": not stopped and self.healthy(now),
            "stopped": stopped,
            "epochs": self.health.epochs,
            "estimates": self.health.estimates,
            "latency_ms_p50": None if math.isnan(p50) else p50,
            "latency_ms_p99": None if math.isnan(p99) else p99,
            "dropped_chunks": self.health.dropped_chunks,
            "output_errors": dict(self.health.output_errors),
            "devices": self.device_health(),
        }

    def _write_status(self, line: str | None = None, *, stopped: bool = False) -> None:
        """``--status-file``: the health, replaced atomically every report period, and a last
        time at the stop (``"stopped": true``: a monitor must not read the last report of a
        service that is gone as healthy)."""
        assert self.status_path is not None
        tmp = self.status_path.with_name(self.status_path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(self.status(line, stopped=stopped), indent=1) + "\n")
            os.replace(tmp, self.status_path)  # a reader sees the old file or the new one
        except OSError as exc:  # a full disk: the next report tries again
            self._status_errors += 1
            if self._status_errors % 60 == 1:  # once a minute, not every report
                log.warning("status file %s: %s", self.status_path, exc)

    def _shutdown(self, estimate: bool = True) -> None:
        """Stop the readers, estimate what is queued until ``shutdown_budget_s`` after the
        stop was asked for (no chunk begun that the slowest recent one says would not finish
        in time; nothing at all after a failure) and then the open epochs if the queue
        was worked off in time, record what is left, and close. Whatever fails on the way,
        every output and the recording are closed."""
        PortReader.stop_all(self.readers.values(), timeout_s=0.5)  # 0.5 s for all of them
        asked_ns = self._stop_ns if self._stop_ns is not None else time.monotonic_ns()
        budget_s = self.shutdown_budget_s - (time.monotonic_ns() - asked_ns) / 1e9
        try:
            # an epoch that would not finish within the budget is not begun: the slowest of
            # the last chunks says how long one may take; the epochs still open are
            # estimated only if the queue was worked off with that much time left
            slowest_s = max(self._handle_s, default=0.0)
            if estimate and self._drain(0.0, max(0.0, budget_s), slowest_s):
                left_s = self.shutdown_budget_s - (time.monotonic_ns() - asked_ns) / 1e9
                if left_s > slowest_s:
                    self._emit_stages(self.session.flush_stages())
                else:
                    log.warning("shutdown: the open epochs were not estimated (no time left)")
        except Exception as exc:
            log.exception("shutdown: estimating the queued input failed: %s", exc)
        finally:
            guarded("recording the queued input", self._record_unestimated)
            for out in self.outputs:
                guarded(f"closing output {type(out).__name__}", out.close)
            if self.recording is not None:
                guarded("closing the recording", self.recording.close)
            if self.status_path is not None:
                guarded("writing the status file", lambda: self._write_status(stopped=True))
        if self.health.unestimated_chunks:
            log.warning(
                "shutdown: %d queued chunks recorded but not estimated",
                self.health.unestimated_chunks,
            )
        log.info(
            "stopped %.2f s after the stop request: %s",
            (time.monotonic_ns() - asked_ns) / 1e9,
            self.summary(),
        )
        log.info("counters: %s", format_diagnostics(self.session.diagnostics()))

    def _record(self, device: str, t: int, data: bytes | None) -> None:
        """Record one chunk (``None``: a disconnect event); a failed write (a full disk) is
        counted and logged like an output's, and stops neither estimation nor outputs."""
        if self.recording is None:
            return
        try:
            if data is None:
                self.recording.write_json(EVENTS_PREFIX + device, t, {"event": EVENT_DISCONNECTED})
            else:
                self.recording.write_chunk(device, t, data)
        except (OSError, ValueError) as exc:  # ValueError: RecordingError
            self._output_failed(self.recording, exc)

    def _record_unestimated(self) -> None:
        """Put what is still queued into the recording without estimating it."""
        while True:
            try:
                device, t, data = self._queue.get_nowait()
            except queue.Empty:
                return
            if data is not None:
                self.health.unestimated_chunks += 1
            self._record(device, t, data)


def guarded(what: str, action: Callable[[], None]) -> None:
    """Run one shutdown step; a failure is logged and the next step still runs."""
    try:
        action()
    except Exception as exc:
        log.error("shutdown: %s failed: %s", what, exc)
