"""MAVLink ``.tlog`` telemetry logs to and from relpose recordings.

A ``.tlog`` is a sequence of records: an 8-byte big-endian UNIX time in microseconds (the two
low bits are a link number, kept zero here) followed by one raw MAVLink packet
(``mavlink-odometry.md`` §9.3). The file is parsed here rather than through
``mavutil.mavlink_connection`` (which executes files under ``/bin/`` paths and cannot skip
damaged records). Importing writes one recording device (driver ``mavlink``) whose chunks are
the packets, stamped with the logged time; exporting parses a device's raw chunks with the
pymavlink parser and writes every valid packet with its chunk time.
"""

from __future__ import annotations

import math
import mmap
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from drivers.mavlink_odometry import MavlinkFrameParser
from drivers.recording import RecordingReader, RecordingWriter

_TS = struct.Struct(">Q")
_V1, _V2 = 0xFE, 0xFD
# a record's time is plausible in 1990 .. 2200 (UNIX µs), or within a day of the last good
# record's (the first record: of the next one's), as a host without a clock logs 1970 times
_MIN_US, _MAX_US = 631_152_000 * 10**6, 7_258_118_400 * 10**6
_NEAR_US = 86_400 * 10**6
_TOP_US = (1 << 64) // 1000  # beyond it the time in ns overflows a u64


class TlogError(ValueError):
    """A tlog or recording cannot be converted; the message names the file."""


def _packet_length(buf: bytes | memoryview, off: int) -> int:
    """Length of the MAVLink packet starting at ``off`` (0 if the header is incomplete)."""
    if off + 3 > len(buf):
        return 0
    magic, length = buf[off], buf[off + 1]
    if magic == _V2:
        return 12 + length + (13 if buf[off + 2] & 0x01 else 0)
    if magic == _V1:
        return 8 + length
    return 0


def iter_tlog(
    path: str | os.PathLike[str], counters: dict[str, int] | None = None
) -> Iterator[tuple[int, bytes]]:
    """Yield ``(unix_time_ns, packet)`` for every valid record of a ``.tlog``.

    Never raises on bad bytes: a damaged record (bad start byte, CRC, a time neither in
    1990-2200 nor within a day of the last good record's, or for the first record, of the
    next one's: a host whose clock was not set logs 1970) is counted in
    ``counters["bad_records"]`` and skipped by rescanning from the next byte; bytes skipped
    are counted in ``counters["bytes_skipped"]``.
    """
    stats = counters if counters is not None else {}
    for key in ("records", "bad_records", "bytes_skipped"):
        stats.setdefault(key, 0)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # mapped, not read: an hours-long log is not held in memory (a tlog: source keeps
        # this generator for the whole replay); an empty file cannot be mapped
        data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
    try:
        yield from _records(data, stats)
    finally:
        if isinstance(data, mmap.mmap):
            data.close()


def _plausible(data: bytes | mmap.mmap, stamp: int, last: int | None, following: int) -> bool:
    """Whether a record's time (µs) is one: see :func:`iter_tlog`; ``following`` is the
    offset of the next record, whose time vouches for the first record's."""
    if stamp >= _TOP_US:
        return False
    if _MIN_US <= stamp <= _MAX_US:
        return True
    if last is not None:
        return abs(stamp - last) <= _NEAR_US
    if following + 8 > len(data):
        return False
    (after,) = _TS.unpack_from(data, following)
    return abs(after - stamp) <= _NEAR_US


def _records(data: bytes | mmap.mmap, stats: dict[str, int]) -> Iterator[tuple[int, bytes]]:
    parser = MavlinkFrameParser()
    off, end = 0, len(data)
    resyncing = False
    last: int | None = None  # the last good record's time
    while off + 8 < end:
        (stamp,) = _TS.unpack_from(data, off)
        n = _packet_length(data, off + 8)
        ok = n and off + 8 + n <= end and _plausible(data, stamp, last, off + 8 + n)
        if ok:
            packet = data[off + 8 : off + 8 + n]
            msgs = parser.feed(packet) + parser.flush()
            ok = len(msgs) == 1 and bytes(msgs[0].get_msgbuf()) == packet
            if not ok:  # start afresh: the parser may hold part of the damaged record
                parser = MavlinkFrameParser()
        if not ok:
            if not resyncing:
                stats["bad_records"] += 1
                resyncing = True
            stats["bytes_skipped"] += 1
            off += 1
            continue
        resyncing, last = False, stamp
        stats["records"] += 1
        yield (stamp & ~3) * 1000, packet
        off += 8 + n
    if off < end:  # a truncated last record
        stats["bad_records"] += 0 if resyncing else 1
        stats["bytes_skipped"] += end - off


def import_tlog(
    tlog_path: str | os.PathLike[str],
    recording_path: str | os.PathLike[str],
    *,
    device: str = "autopilot",
    robot: str = "robot1",
    options: dict[str, Any] | None = None,
    config_yaml: str | None = None,
) -> dict[str, int]:
    """Write a recording with one ``mavlink`` device holding the tlog's packets.

    The recording's time base is the tlog's UNIX time (metadata ``time_base=unix``); the
    device ``options`` are the decoder options (message set, system id, ...). Returns the
    counters of :func:`iter_tlog`.
    """
    counters: dict[str, int] = {}
    meta = {"source": f"tlog:{Path(tlog_path).name}", "time_base": "unix"}
    with RecordingWriter(recording_path, metadata=meta, config_yaml=config_yaml) as rec:
        rec.add_device(
            device, driver="mavlink", robot=robot, port=str(tlog_path), options=options or {}
        )
        for time_ns, packet in iter_tlog(tlog_path, counters):
            rec.write_chunk(device, time_ns, packet)
    return counters


def export_tlog(
    recording_path: str | os.PathLike[str],
    tlog_path: str | os.PathLike[str],
    *,
    device: str | None = None,
    unix_offset_ns: int = 0,
) -> dict[str, int]:
    """Write the valid MAVLink packets of one recording device to a ``.tlog``.

    ``device`` defaults to the recording's only ``mavlink`` device. Each packet gets the host
    time of the chunk that completed it plus ``unix_offset_ns`` (0 for recordings made by
    :func:`import_tlog` and fleet recordings, on UNIX time; live recordings of ``relpose run``,
    whose time base is the host's monotonic clock, need the wall-clock offset and raise
    :class:`TlogError` without one). Bytes that are not a valid packet are skipped
    with the decoder's resync. Returns ``{"packets", "bytes_discarded", "crc_errors", ...}``.
    """
    reader = RecordingReader(recording_path)
    if device is None:
        names = [n for n, d in reader.devices.items() if d.driver == "mavlink"]
        if len(names) != 1:
            raise TlogError(
                f"{recording_path}: {len(names)} mavlink devices ({', '.join(names) or 'none'}); "
                "name one with device="
            )
        device = names[0]
    if device not in reader.devices:
        raise TlogError(f"{recording_path}: no device {device!r} (has {sorted(reader.devices)})")
    bases = {m.get("time_base", "monotonic") for m in reader.file_metadata.values()}
    if "monotonic" in bases and unix_offset_ns == 0:
        raise TlogError(
            f"{recording_path}: stamped on the recording host's monotonic clock "
            "(time_base=monotonic); a tlog needs UNIX times: pass unix_offset_ns (that host's "
            "wall-clock time minus its monotonic time)"
        )
    parser = MavlinkFrameParser()
    packets = 0
    with open(tlog_path, "wb") as out:
        for _, time_ns, data in reader.chunks([device]):
            msgs = parser.feed(data, time_ns)
            packets += _write_records(out, msgs, parser.arrivals_ns, unix_offset_ns)
        msgs = parser.flush()
        packets += _write_records(out, msgs, parser.arrivals_ns, unix_offset_ns)
    return {"packets": packets, **parser.counts}


def _write_records(out: Any, msgs: list[Any], times_ns: list[int], offset_ns: int) -> int:
    """Write a tlog record of each message, read at its ``times_ns`` + ``offset_ns``; the
    number written."""
    for msg, time_ns in zip(msgs, times_ns, strict=True):
        out.write(_TS.pack(((time_ns + offset_ns) // 1000) & ~3) + bytes(msg.get_msgbuf()))
    return len(msgs)


class TlogSource:
    """A ``.tlog`` replayed as a live byte source: ``tlog:PATH`` or ``tlog:PATH?speed=S``.

    Each ``read`` returns the next packet once it is due (logged time spacing divided by
    ``speed``; ``speed=inf`` as fast as read), ``b""`` while waiting and after the end of the
    file, so a :class:`drivers.ports.PortReader` replays it once like an autopilot link. A
    logged time that steps back or more than ``MAX_STEP_S`` forward (the logging host's clock
    was set meanwhile, e.g. by NTP) is not waited for: the packet after it is due at once and
    the pacing goes on from it (``counters["clock_steps"]``).
    """

    MAX_STEP_S = 10.0

    def __init__(self, url: str, *, timeout_s: float = 0.05) -> None:
        if not url.startswith("tlog:"):
            raise ValueError(f"{url}: not a tlog: URL")
        path, _, query = url[len("tlog:") :].partition("?")
        speed = 1.0
        for part in filter(None, query.split("&")):
            key, _, value = part.partition("=")
            if key != "speed":
                raise ValueError(f"{url}: unknown parameter {key!r} (known: speed)")
            try:
                speed = float(value)
            except ValueError:
                raise ValueError(f"{url}: speed {value!r} is not a number") from None
            if not speed > 0:
                raise ValueError(f"{url}: speed must be > 0")
        if not Path(path).is_file():
            raise FileNotFoundError(f"{url}: no such file {path!r}")
        self.url = url
        self.speed = speed
        self.timeout_s = timeout_s
        self.counters: dict[str, int] = {}
        self._records = iter_tlog(path, self.counters)
        self._next: tuple[int, bytes] | None = next(self._records, None)
        self._t0_ns = self._next[0] if self._next else 0
        self._start_s = time.monotonic()
        self.counters["clock_steps"] = 0
        self.finished = self._next is None

    def read(self, size: int = 65536) -> bytes:
        """The next due packet, or ``b""`` after waiting up to ``timeout_s``."""
        if self._next is None:
            self.finished = True
            time.sleep(self.timeout_s)
            return b""
        time_ns, packet = self._next
        if not math.isinf(self.speed):
            wait_s = self._start_s + (time_ns - self._t0_ns) / 1e9 / self.speed - time.monotonic()
            if wait_s > self.timeout_s:
                time.sleep(self.timeout_s)
                return b""
            if wait_s > 0:
                time.sleep(wait_s)
        self._next = next(self._records, None)
        if self._next is not None:
            step_ns = self._next[0] - time_ns
            if step_ns < 0 or step_ns > self.MAX_STEP_S * 1e9:  # re-based: due at once
                self._t0_ns, self._start_s = self._next[0], time.monotonic()
                self.counters["clock_steps"] += 1
        return packet

    def write(self, data: bytes) -> int:
        """A log cannot be written to: the bytes are dropped."""
        return 0

    def close(self) -> None:
        """Stop the replay."""
        self._next = None
