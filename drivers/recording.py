"""The relpose recording format: raw port bytes and JSON channels in an MCAP container.

Format ``relpose-recording`` version 1 (documented in ``docs/recording.md``):

- MCAP header profile ``relpose``; a metadata record ``relpose.recording`` with ``format``,
  ``format_version`` and the user's metadata; the fleet configuration YAML as the attachment
  ``fleet.yaml`` (media type ``application/yaml``), and each calibration file it references as
  ``calibration/<robot>.yaml``. All are written when the file is opened, before any chunk, so
  a crashed recording still carries them.
- One channel ``/raw/<device>`` per port, message encoding ``application/octet-stream`` and no
  schema; every message is one read of the port exactly as it arrived, ``log_time`` (and
  ``publish_time``) = host receive time (``time.monotonic_ns()``). Channel metadata: ``device``,
  ``robot``, ``driver``, ``port``, ``baudrate``, ``options`` (JSON).
- JSON channels (``/truth/<robot>``, ``/estimate/...``): message encoding ``json`` with a
  ``jsonschema`` schema, so Foxglove and the ``mcap`` CLI show and plot them.
- Device events ``/events/<device>`` (JSON, e.g. ``{"event": "disconnected"}`` when the port
  was lost), stamped on the raw channels' time base.
- Chunked, zstd-compressed; a chunk is closed at ``chunk_bytes`` or every ``flush_interval_s``
  so that a killed writer loses at most that much. :class:`RecordingReader` reads files with
  or without a summary: a truncated file yields every complete chunk.

Replays push the recorded chunks through the same decoders as a live run
(:func:`decode_recording`); :meth:`RecordingReader.chunks_and_events` adds the device events in
their place among the chunks, as the live service handled them.
"""

from __future__ import annotations

import heapq
import io
import itertools
import json
import logging
import operator
import os
import re
import struct
import threading
import time
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from drivers.base import make_decoder

log = logging.getLogger(__name__)

FORMAT_NAME = "relpose-recording"
FORMAT_VERSION = "1"
PROFILE = "relpose"
METADATA_NAME = "relpose.recording"
CHANNEL_METADATA_NAME = "relpose.channel"  # a channel declared outside the chunks
CONFIG_ATTACHMENT = "fleet.yaml"
CALIBRATION_PREFIX = "calibration/"  # + <robot>.yaml: the calibration file the run used
RAW_ENCODING = "application/octet-stream"
RAW_PREFIX = "/raw/"
EVENTS_PREFIX = "/events/"
EVENT_DISCONNECTED = "disconnected"  # {"event": "disconnected"}: the port was lost

# JSON channel schemas by topic prefix (longest match wins); later issues add their own.
JSON_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/truth/": (
        "relpose.Pose2D",
        {
            "title": "relpose.Pose2D",
            "description": "Planar pose in the world frame: metres, radians (x fwd, y left, CCW)",
            "type": "object",
            "properties": {
                "x": {"type": "number"},
                "y": {"type": "number"},
                "theta": {"type": "number"},
            },
            "required": ["x", "y", "theta"],
        },
    ),
    "": ("relpose.Json", {"title": "relpose.Json", "type": "object"}),
}

MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first bytes of every MCAP file
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_RESERVED_METADATA = ("format", "format_version", "part")
# the MCAP record kinds; 0x80-0xFF are private records, which readers skip by their length
_OPCODES = frozenset(int(op) for op in Opcode) | frozenset(range(0x80, 0x100))
_CHUNK_OPCODE = bytes([Opcode.CHUNK])
_MAX_CHUNK_BYTES = 1 << 30  # an uncompressed size above this is taken as a corrupt header
_DEVICE_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


class RecordingError(ValueError):
    """A recording cannot be written or read as asked; the message names file and offset."""


@dataclass(frozen=True)
class DeviceInfo:
    """One recorded port: its name (topic ``/raw/<name>``), driver and where it was read."""

    name: str
    driver: str
    robot: str
    port: str
    baudrate: int | None = None
    options: dict[str, Any] = field(default_factory=dict)

    def channel_metadata(self) -> dict[str, str]:
        """The MCAP channel metadata of this device (all values strings)."""
        return {
            "device": self.name,
            "robot": self.robot,
            "driver": self.driver,
            "port": self.port,
            "baudrate": "" if self.baudrate is None else str(self.baudrate),
            "options": json.dumps(self.options, sort_keys=True),
        }

    @classmethod
    def from_channel(cls, channel: Channel, source: str) -> DeviceInfo:
        """Rebuild from a ``/raw/`` channel; raises RecordingError naming the bad key."""
        meta = channel.metadata
        try:
            baud = meta.get("baudrate", "")
            options = json.loads(meta.get("options") or "{}")
            if not isinstance(options, dict):
                raise ValueError("options is not a JSON object")
            return cls(
                name=meta.get("device") or channel.topic[len(RAW_PREFIX) :],
                driver=meta["driver"],
                robot=meta.get("robot", ""),
                port=meta.get("port", ""),
                baudrate=int(baud) if baud else None,
                options=options,
            )
        except (KeyError, ValueError) as exc:
            raise RecordingError(
                f"{source}: channel {channel.topic!r}: bad device metadata: {exc}"
            ) from exc


def part_path(path: str | os.PathLike[str], index: int) -> Path:
    """The file of part ``index`` of a rotated recording: ``run.mcap`` -> ``run-0003.mcap``."""
    p = Path(path)
    return p.with_name(f"{p.stem}-{index:04d}{p.suffix or '.mcap'}")


def _numbered_parts(p: Path) -> list[tuple[int, Path]]:
    """The rotated parts of ``p`` on disk with their numbers, in order."""
    if not p.parent.is_dir():
        return []
    pattern = re.compile(re.escape(p.stem) + r"-(\d{4,})" + re.escape(p.suffix or ".mcap") + "$")
    return sorted((int(m.group(1)), q) for q in p.parent.iterdir() if (m := pattern.match(q.name)))


def _parts(p: Path) -> list[Path]:
    """The rotated parts of ``p`` on disk, in order."""
    return [q for _, q in _numbered_parts(p)]


def recording_files(path: str | os.PathLike[str]) -> list[Path]:
    """The files of a recording: ``path`` itself, or its rotated parts in order. A warning
    names the parts missing between two that are there (their time is a gap in the replay),
    another a first part that is not part 0 (the parts before it were deleted, as a
    retention policy does)."""
    p = Path(path)
    if p.exists():
        return [p]
    parts = _numbered_parts(p)
    if not parts:
        raise RecordingError(f"{p}: no such recording (nor rotated parts {part_path(p, 0).name})")
    numbers = [n for n, _ in parts]
    if numbers[0] > 0:
        log.warning("%s: the recording begins at %s; the parts before it are not there", p,
                    parts[0][1].name)  # fmt: skip
    gaps = [(a, b) for a, b in itertools.pairwise(numbers) if b > a + 1]
    if gaps:
        spans = [
            part_path(p, a + 1).name if b == a + 2 else
            f"{part_path(p, a + 1).name} ... {part_path(p, b - 1).name}"
            for a, b in gaps[:5]
        ]  # fmt: skip
        more = f" and {len(gaps) - 5} more gaps" if len(gaps) > 5 else ""
        log.warning("%s: rotated parts missing: %s%s; their time is a gap in the recording", p,
                    ", ".join(spans), more)  # fmt: skip
    return [q for _, q in parts]


def unused_path(path: str | os.PathLike[str]) -> Path:
    """``path`` if neither it nor a rotated part of it exists, else ``<stem>.<n><suffix>``
    with n one above the highest taken (file or parts): a new run that keeps the earlier
    ones, found with one listing of the folder however many there are."""
    p = Path(path)
    if not p.exists() and not _parts(p):
        return p
    suffix = re.escape(p.suffix or ".mcap")
    pattern = re.compile(re.escape(p.stem) + r"\.(\d+)(?:-\d{4,})?" + suffix + "$")
    taken = [int(m.group(1)) for q in p.parent.iterdir() if (m := pattern.match(q.name))]
    # without a suffix, ".mcap": "rec.1" would be stem "rec", suffix ".1" to part_path
    return p.with_name(f"{p.stem}.{max(taken, default=0) + 1}{p.suffix or '.mcap'}")


class RecordingWriter:
    """Write a recording (thread-safe): raw chunks of every device plus JSON channels.

    ``chunk_bytes`` bounds the uncompressed chunk size, ``flush_interval_s`` closes a chunk and
    flushes the file at least that often (measured on the host's monotonic clock), so a killed
    writer loses at most that much data. With ``rotate_bytes`` the recording is split into
    self-contained parts ``<stem>-0000.mcap``, ``<stem>-0001.mcap``, ... each started once the
    previous one reached that size; :class:`RecordingReader` given ``<stem>.mcap`` reads them all.
    A new recording replaces the one at ``path`` (file and parts) unless ``keep_existing``: then
    it goes to :func:`unused_path` (``path`` itself, or ``<stem>.1.mcap``, ...), as a restarted
    service must not destroy the recording of the run that failed.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: dict[str, str] | None = None,
        config_yaml: str | None = None,
        calibrations: dict[str, str] | None = None,
        compression: str = "zstd",
        chunk_bytes: int = 256 * 1024,
        flush_interval_s: float = 1.0,
        rotate_bytes: int | None = None,
        attachment_time_ns: int | None = None,
        keep_existing: bool = False,
    ) -> None:
        if compression not in _COMPRESSION:
            raise RecordingError(f"{path}: compression must be one of {sorted(_COMPRESSION)}")
        meta = dict(metadata or {})
        for key, value in meta.items():
            if key in _RESERVED_METADATA:
                raise RecordingError(f"{path}: metadata key {key!r} is reserved")
            if not isinstance(key, str) or not isinstance(value, str):
                raise RecordingError(f"{path}: metadata {key!r}: keys and values must be str")
        if rotate_bytes is not None and rotate_bytes <= 0:
            raise RecordingError(f"{path}: rotate_bytes must be positive")
        self.path = unused_path(path) if keep_existing else Path(path)
        if not keep_existing:  # replaced whole: no stale part may read as part of this one
            for stale in ([self.path] if rotate_bytes else []) + _parts(self.path):
                stale.unlink(missing_ok=True)
        self._metadata = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **meta}
        self._config_yaml = config_yaml
        # robot id -> the text of its calibration file, attached as calibration/<robot>.yaml
        self._calibrations = dict(calibrations or {})
        self._compression = _COMPRESSION[compression]
        self._chunk_bytes = chunk_bytes
        self._flush_interval_s = flush_interval_s
        self._rotate_bytes = rotate_bytes
        # Time stamped on the config attachment: the wall clock unless given (a simulator
        # passes its own time base so that the same seed writes the same bytes).
        self._attachment_time_ns = attachment_time_ns
        self._lock = threading.Lock()
        self._devices: dict[str, DeviceInfo] = {}
        self._json_topics: list[str] = []
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._part = 0
        self._closed = False
        self._between_parts = False  # the next part failed to open: retried at the next write
        self.files: list[Path] = []
        self._open_part()

    # -- file handling ------------------------------------------------------------------------

    def _open_part(self) -> None:
        """Open the next part and write its head; a failure (disk full) closes what it opened,
        and the retry at the next write starts the part again."""
        target = self.path if self._rotate_bytes is None else part_path(self.path, self._part)
        # the folder is made again if it went (removed or moved away while the recording
        # ran): the next part would otherwise fail to open at every write for the rest of it
        target.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(target, "wb")
        try:
            self._start_part()
        except BaseException:
            self._file.close()
            raise
        self.files.append(target)

    def _start_part(self) -> None:
        self._writer = Writer(
            self._file, chunk_size=self._chunk_bytes, compression=self._compression
        )
        self._writer.start(profile=PROFILE, library=f"relpose/{FORMAT_VERSION}")
        part_meta = dict(self._metadata)
        if self._rotate_bytes is not None:
            part_meta["part"] = str(self._part)
        self._writer.add_metadata(METADATA_NAME, part_meta)
        now_ns = time.time_ns() if self._attachment_time_ns is None else self._attachment_time_ns
        texts = {CALIBRATION_PREFIX + f"{r}.yaml": t for r, t in self._calibrations.items()}
        if self._config_yaml is not None:
            texts = {CONFIG_ATTACHMENT: self._config_yaml, **texts}
        for name, text in texts.items():
            self._writer.add_attachment(
                create_time=now_ns,
                log_time=now_ns,
                name=name,
                media_type="application/yaml",
                data=text.encode("utf-8"),
            )
        self._channel_ids = {}
        self._schema_ids = {}
        for info in self._devices.values():
            self._register_device(info)
        for topic in self._json_topics:
            self._register_json(topic)
        self._file.flush()
        self._last_flush_s = time.monotonic()
        self._unflushed = False

    def _close_part(self) -> None:
        self._writer.finish()
        self._file.close()

    def _register_device(self, info: DeviceInfo) -> None:
        self._register_channel(RAW_PREFIX + info.name, RAW_ENCODING, 0, info.channel_metadata())

    def _register_channel(
        self, topic: str, encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> None:
        """Register a channel, and declare it in a top-level metadata record as well: the
        Channel record goes into the open chunk, and a crashed file (no summary) whose chunk
        is corrupt would otherwise lose the channel with every later message on it."""
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=encoding, schema_id=schema_id, metadata=metadata
        )
        self._channel_ids[topic] = channel_id
        declared = {"id": str(channel_id), "topic": topic, "message_encoding": encoding,
                    "metadata": json.dumps(metadata, sort_keys=True)}  # fmt: skip
        self._writer.add_metadata(CHANNEL_METADATA_NAME, declared)

    def _register_json(self, topic: str) -> None:
        prefix = max((p for p in JSON_SCHEMAS if topic.startswith(p)), key=len)
        name, schema = JSON_SCHEMAS[prefix]
        if name not in self._schema_ids:
            self._schema_ids[name] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
        self._register_channel(topic, "json", self._schema_ids[name], {})

    def _after_message(self) -> None:
        now_s = time.monotonic()
        if now_s - self._last_flush_s >= self._flush_interval_s:
            self._writer.flush()  # closes the chunk in progress and flushes the file
            self._last_flush_s = now_s
            self._unflushed = False
        else:
            self._file.flush()  # completed chunks reach the OS right away
            self._unflushed = True
        if self._rotate_bytes is not None and self._file.tell() >= self._rotate_bytes:
            self._close_part()
            self._part += 1
            self._between_parts = True
            self._open_part()  # an OSError (folder gone, disk full) leaves it to the next write
            self._between_parts = False

    # -- public API ---------------------------------------------------------------------------

    def add_device(
        self,
        name: str,
        *,
        driver: str,
        robot: str,
        port: str,
        baudrate: int | None = None,
        options: dict[str, Any] | None = None,
    ) -> None:
        """Declare a port; its raw chunks go to channel ``/raw/<name>``."""
        if not _DEVICE_NAME.match(name):
            raise RecordingError(f"{self.path}: device name {name!r}: use [A-Za-z0-9_.-] only")
        info = DeviceInfo(name, driver, robot, port, baudrate, dict(options or {}))
        with self._lock:
            self._check_open()
            if name in self._devices:
                raise RecordingError(f"{self.path}: device {name!r} added twice")
            self._devices[name] = info
            self._register_device(info)

    def write_chunk(self, device: str, host_time_ns: int, data: bytes) -> None:
        """Record one read of a port as it arrived, stamped with its host receive time."""
        with self._lock:
            self._check_open()
            try:
                channel_id = self._channel_ids[RAW_PREFIX + device]
            except KeyError:
                raise RecordingError(f"{self.path}: unknown device {device!r}") from None
            t = self._valid_time(host_time_ns)
            self._writer.add_message(channel_id, t, bytes(data), t)
            self._after_message()

    def write_json(self, topic: str, time_ns: int, obj: dict[str, Any]) -> None:
        """Record one JSON object on ``topic`` (e.g. ``/truth/r1`` with x, y, theta)."""
        if not topic.startswith("/") or topic.startswith(RAW_PREFIX):
            raise RecordingError(
                f"{self.path}: JSON topic {topic!r} must start with '/', not {RAW_PREFIX!r}"
            )
        try:
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise RecordingError(
                f"{self.path}: topic {topic}: not JSON-serializable: {exc}"
            ) from exc
        with self._lock:
            self._check_open()
            if topic not in self._channel_ids:
                self._json_topics.append(topic)
                self._register_json(topic)
            t = self._valid_time(time_ns)
            self._writer.add_message(self._channel_ids[topic], t, data, t)
            self._after_message()

    def flush_if_due(self) -> None:
        """:meth:`flush` if ``flush_interval_s`` has passed since the last one and something
        was written since: a quiet writer's last messages (a device's ``disconnected`` event,
        then silence) must reach the file too. The service calls this from its main loop."""
        with self._lock:
            if self._closed or self._between_parts or not self._unflushed:
                return
            if time.monotonic() - self._last_flush_s >= self._flush_interval_s:
                self._writer.flush()
                self._last_flush_s = time.monotonic()
                self._unflushed = False

    def flush(self) -> None:
        """Close the chunk in progress and flush everything to the OS."""
        with self._lock:
            self._check_open()
            self._writer.flush()
            self._last_flush_s = time.monotonic()
            self._unflushed = False

    def close(self) -> None:
        """Finish the file (summary, indexes, footer); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if not self._between_parts:
                self._close_part()

    def _valid_time(self, time_ns: Any) -> int:
        """An MCAP time (u64 ns), checked before the writer sees it: a negative or float
        time left a half-written message in the open chunk, and every later write and the
        close failed with it (the file got no footer)."""
        try:
            t = operator.index(time_ns)
        except TypeError:
            raise RecordingError(f"{self.path}: time {time_ns!r} is not an integer (ns)") from None
        if not 0 <= t < 1 << 64:
            raise RecordingError(f"{self.path}: time {t} ns is outside MCAP's 0 .. 2^64 - 1")
        return t

    def _check_open(self) -> None:
        """Raise if closed; open the next part if opening it failed before (OSError again if
        it still cannot be opened: the caller counts the lost message and goes on)."""
        if self._closed:
            raise RecordingError(f"{self.path}: recording is closed")
        if self._between_parts:
            self._open_part()
            self._between_parts = False

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class _ChunkRef:
    """Where a chunk's compressed body sits in a file (read lazily)."""

    file_index: int
    offset: int  # of the chunk record
    start_ns: int
    header: tuple[int, int, int, int, str, int]  # start, end, size, crc, compression, length
    data_offset: int


def _chunk_ref(index: int, offset: int, length: int, head: bytes) -> _ChunkRef | None:
    """The chunk header fields, or None when they do not fit the record length."""
    if len(head) < 32:
        return None
    start, end, usize, crc, clen = struct.unpack_from("<QQQII", head)
    if len(head) < 32 + clen + 8:
        return None
    compression = head[32 : 32 + clen].decode("utf-8", "replace")
    (dlen,) = struct.unpack_from("<Q", head, 32 + clen)
    if 32 + clen + 8 + dlen != length or usize > _MAX_CHUNK_BYTES:
        return None
    header = (start, end, usize, crc, compression, dlen)
    return _ChunkRef(index, offset, start, header, offset + 9 + 32 + clen + 8)


def _next_chunk(fh: Any, start: int, size: int) -> int | None:
    """Offset of the first chunk record at or after ``start`` whose header is consistent and
    fits in the file (its CRC is checked when it is read), or None."""
    window = 1 << 20
    pos = start
    while pos < size:
        fh.seek(pos)
        data = fh.read(window + 4096 + 9)  # a header starting near the end is read whole
        k = data.find(_CHUNK_OPCODE)
        while 0 <= k < min(window, len(data)):
            if len(data) - k >= 9:
                (length,) = struct.unpack_from("<Q", data, k + 1)
                if pos + k + 9 + length <= size and _chunk_ref(
                    0, pos + k, length, data[k + 9 : k + 9 + 4096]
                ):
                    return pos + k
            k = data.find(_CHUNK_OPCODE, k + 1)
        pos += window
    return None


class RecordingReader:
    """Read a recording (one file, or the rotated parts of ``path``), with or without summary;
    a sequence of files is read as one recording, merged in log time (the rotated parts of a
    run, or the recordings of several fleet members in their common time base).

    The file is scanned record by record; a truncated tail (no footer) stops the scan at the
    last complete record and is reported in :attr:`truncated_at`. A chunk that fails to
    decompress or its CRC, or holds a message before its header's start time, is skipped and
    counted in :attr:`corrupt_chunks`; nothing raises on bad bytes after the MCAP magic.
    """

    def __init__(self, path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> None:
        if isinstance(path, str | os.PathLike):
            self.files = recording_files(path)
        else:
            self.files = [Path(p) for p in path]
        self.metadata: dict[str, str] = {}  # every file's, merged
        self.file_metadata: dict[str, dict[str, str]] = {}  # file -> its own
        self.config_yaml: str | None = None  # the first file's
        self.configs: dict[str, str] = {}  # file -> its embedded config (recordings merged)
        self.calibrations: dict[str, dict[str, str]] = {}  # file -> robot -> calibration text
        self.devices: dict[str, DeviceInfo] = {}
        self.truncated_at: dict[str, int] = {}  # file -> byte offset of the incomplete record
        self._corrupt: set[tuple[int, int]] = set()  # (file, offset) of skipped chunks
        self._chunks: list[_ChunkRef] = []
        self._loose: list[tuple[int, int, Message]] = []  # (file, offset, message) outside chunks
        self._topics: dict[tuple[int, int], str] = {}  # (file, channel id) -> topic
        self._channels: dict[str, Channel] = {}
        self._declared: dict[tuple[int, int], Channel] = {}  # relpose.channel records
        # channels of the summary section, per file; trusted when its CRC is (_verified)
        self._summary_channels: dict[int, dict[int, Channel]] = {}
        self._verified: set[int] = set()
        for index, file in enumerate(self.files):
            self._scan(index, file)
            summary = self._summary_channels.get(index, {})
            if index in self._verified:
                for channel in summary.values():
                    self._add_channel(index, channel)
            if (
                str(file) in self.truncated_at
                or index not in self._verified
                or not any(i == index for i, _ in self._topics)
            ):
                # A crashed writer left no summary, or part of one, or a damaged one: the
                # channels are inside the chunks, then declared in metadata records (for a
                # chunk that is corrupt), and those of the unchecked summary only fill in.
                for ref in self._chunks:
                    if ref.file_index == index:
                        self._chunk_records(ref)
                for (i, _), channel in sorted(self._declared.items()):
                    if i == index and (index, channel.id) not in self._topics:
                        self._add_channel(index, channel)
                for channel in summary.values():
                    if (index, channel.id) not in self._topics:
                        self._add_channel(index, channel)
        for (index, _), channel in sorted(self._declared.items()):
            if (index, channel.id) not in self._topics:
                self._add_channel(index, channel)
        for topic, channel in self._channels.items():
            if topic.startswith(RAW_PREFIX) and channel.message_encoding == RAW_ENCODING:
                try:
                    info = DeviceInfo.from_channel(channel, str(self.files[0]))
                except RecordingError as exc:
                    log.warning("%s; device skipped", exc)
                    continue
                self.devices[info.name] = info
        version = self.metadata.get("format_version")
        if self.metadata.get("format") != FORMAT_NAME:
            log.warning(
                "%s: not a %s file (metadata %s)", self.files[0], FORMAT_NAME, METADATA_NAME
            )
        elif version != FORMAT_VERSION:
            log.warning(
                "%s: format version %s, this reader knows %s",
                self.files[0],
                version,
                FORMAT_VERSION,
            )

    # -- scanning -----------------------------------------------------------------------------

    def _scan(self, index: int, file: Path) -> None:
        size = file.stat().st_size
        with open(file, "rb") as fh:
            magic = fh.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                if MCAP_MAGIC.startswith(magic):  # killed as it was created: an empty part
                    self.truncated_at[str(file)] = 0
                    log.warning("%s: empty (%d bytes), no data", file, size)
                    return
                raise RecordingError(f"{file}: not an MCAP file (bad magic at byte 0)")
            offset = len(MCAP_MAGIC)
            summary_channels: dict[int, Channel] = {}  # after Data End: no CRC until the footer
            while True:
                head = fh.read(9)
                if len(head) < 9:
                    self.truncated_at[str(file)] = offset
                    break
                opcode, length = struct.unpack("<BQ", head)
                if opcode == Opcode.FOOTER and offset + 9 + length <= size:
                    if self._summary_crc_ok(fh, file, offset, length):
                        self._verified.add(index)
                    break
                if opcode == Opcode.DATA_END:
                    self._summary_channels[index] = summary_channels
                ref = None
                if offset + 9 + length <= size and opcode == Opcode.CHUNK:
                    ref = _chunk_ref(index, offset, length, fh.read(min(length, 4096)))
                if (
                    offset + 9 + length > size
                    or opcode not in _OPCODES
                    or (opcode == Opcode.CHUNK and ref is None)
                ):  # a length running past the end, or bytes that are no record: damage
                    found = _next_chunk(fh, offset + 1, size)
                    if found is None:  # nothing whole after it: the tail is cut
                        self.truncated_at[str(file)] = offset
                        break
                    self._corrupt.add((index, offset))
                    log.warning(
                        "%s: bad record at byte %d; %d bytes skipped to the next chunk",
                        file, offset, found - offset,
                    )  # fmt: skip
                    fh.seek(found)
                    offset = found
                    continue
                if ref is not None:
                    self._chunks.append(ref)
                elif opcode == Opcode.CHANNEL and index in self._summary_channels:
                    try:
                        channel = Channel.read(ReadDataStream(io.BytesIO(fh.read(length))))
                        summary_channels[channel.id] = channel
                    except Exception as exc:  # malformed record body: skip
                        log.warning("%s: bad channel record at byte %d: %s", file, offset, exc)
                elif opcode in (Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT, Opcode.MESSAGE):
                    self._parse_top_level(index, file, offset, opcode, fh.read(length))
                fh.seek(offset + 9 + length)
                offset += 9 + length
        if str(file) in self.truncated_at:
            log.warning(
                "%s: truncated at byte %d (no footer); reading the %d complete chunks",
                file,
                self.truncated_at[str(file)],
                sum(1 for c in self._chunks if c.file_index == index),
            )

    @staticmethod
    def _summary_crc_ok(fh: Any, file: Path, offset: int, length: int) -> bool:
        """Whether the summary section matches the CRC in the footer at ``offset`` (true when
        the writer computed none); the reader is left at the footer's body."""
        body = fh.read(length)
        if len(body) < 20:
            return False
        summary_start, _, crc = struct.unpack_from("<QQI", body)
        if crc == 0:
            return True
        start = summary_start or offset
        if not len(MCAP_MAGIC) <= start <= offset:
            ok = False
        else:
            fh.seek(start)
            ok = zlib.crc32(fh.read(offset - start) + struct.pack("<BQ", Opcode.FOOTER, length)
                            + body[:16]) == crc  # fmt: skip
        if not ok:
            log.warning(
                "%s: the summary fails the CRC in its footer at byte %d (damaged): channels "
                "are read from the chunks",
                file, offset,
            )  # fmt: skip
        return ok

    def _parse_top_level(
        self, index: int, file: Path, offset: int, opcode: int, body: bytes
    ) -> None:
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == Opcode.CHANNEL:
                self._add_channel(index, Channel.read(stream))
            elif opcode == Opcode.METADATA:
                meta = Metadata.read(stream)
                if meta.name == METADATA_NAME:
                    self.metadata.update(meta.metadata)
                    self.file_metadata.setdefault(str(self.files[index]), {}).update(meta.metadata)
                elif meta.name == CHANNEL_METADATA_NAME:
                    d = meta.metadata
                    channel = Channel(
                        id=int(d["id"]), topic=d["topic"], message_encoding=d["message_encoding"],
                        schema_id=0, metadata=json.loads(d["metadata"]),
                    )  # fmt: skip
                    self._declared[(index, channel.id)] = channel
            elif opcode == Opcode.ATTACHMENT:
                att = Attachment.read(stream)
                (crc,) = struct.unpack_from("<I", body, stream.count - 4)
                if crc and zlib.crc32(body[: stream.count - 4]) != crc:  # 0: not computed
                    log.warning(
                        "%s: attachment %r at byte %d fails its CRC (damaged): not used",
                        file, att.name, offset,
                    )  # fmt: skip
                    return
                name, text = att.name, att.data.decode("utf-8", "replace")
                if name == CONFIG_ATTACHMENT and str(self.files[index]) not in self.configs:
                    self.configs[str(self.files[index])] = text
                    if self.config_yaml is None:
                        self.config_yaml = text
                elif name.startswith(CALIBRATION_PREFIX) and name.endswith(".yaml"):
                    robot = name[len(CALIBRATION_PREFIX) : -len(".yaml")]
                    self.calibrations.setdefault(str(self.files[index]), {}).setdefault(robot, text)
            else:
                self._loose.append((index, offset, Message.read(stream, len(body))))
        except Exception as exc:  # malformed record body: count and skip
            log.warning("%s: bad record (opcode 0x%02x) at byte %d: %s", file, opcode, offset, exc)

    def _add_channel(self, index: int, channel: Channel) -> None:
        self._topics[(index, channel.id)] = channel.topic
        self._channels.setdefault(channel.topic, channel)

    def _chunk_records(self, ref: _ChunkRef) -> list[Any]:
        start, end, usize, crc, compression, dlen = ref.header
        file = self.files[ref.file_index]
        with open(file, "rb") as fh:
            fh.seek(ref.data_offset)
            data = fh.read(dlen)
        chunk = Chunk(
            compression=compression,
            data=data,
            message_start_time=start,
            message_end_time=end,
            uncompressed_crc=crc,
            uncompressed_size=usize,
        )
        try:
            records = breakup_chunk(chunk, validate_crc=True)
        except Exception as exc:
            if (ref.file_index, ref.offset) not in self._corrupt:
                self._corrupt.add((ref.file_index, ref.offset))
                log.warning("%s: skipping corrupt chunk at byte %d: %s", file, ref.offset, exc)
            return []
        for rec in records:
            if isinstance(rec, Channel):
                self._add_channel(ref.file_index, rec)
        return records

    # -- messages -----------------------------------------------------------------------------

    def _messages(self, wanted: set[str] | None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log_time_ns, data) in log-time order; ties keep file order."""
        refs = sorted(self._chunks, key=lambda r: (r.start_ns, r.file_index, r.offset))
        heap: list[tuple[int, int, int, int, str, bytes]] = []
        for file_index, offset, msg in self._loose:
            topic = self._topics.get((file_index, msg.channel_id))
            if topic is not None and (wanted is None or topic in wanted):
                heap.append((msg.log_time, file_index, offset, 0, topic, msg.data))
        heapq.heapify(heap)
        i = 0
        while i < len(refs) or heap:
            while i < len(refs) and (not heap or refs[i].start_ns <= heap[0][0]):
                ref = refs[i]
                i += 1
                records = self._chunk_records(ref)
                if any(isinstance(r, Message) and r.log_time < ref.start_ns for r in records):
                    self._start_time_damaged(ref)
                    continue
                for k, rec in enumerate(records):
                    if not isinstance(rec, Message):
                        continue
                    topic = self._topics.get((ref.file_index, rec.channel_id))
                    if topic is not None and (wanted is None or topic in wanted):
                        heapq.heappush(
                            heap, (rec.log_time, ref.file_index, ref.offset, k, topic, rec.data)
                        )
            if heap:
                log_time, _, _, _, topic, data = heapq.heappop(heap)
                yield topic, log_time, data

    def _start_time_damaged(self, ref: _ChunkRef) -> None:
        """Skip a chunk that holds a message before its header's start time. The merge loads
        a chunk by that time (which no CRC covers): a damaged one, too late, would put the
        chunk's messages after later ones, and the batcher would drop them as late."""
        if (ref.file_index, ref.offset) not in self._corrupt:
            self._corrupt.add((ref.file_index, ref.offset))
            log.warning(
                "%s: skipping chunk at byte %d: it holds messages before the start time in "
                "its header (%d ns; damaged header)",
                self.files[ref.file_index], ref.offset, ref.start_ns,
            )  # fmt: skip

    def chunks(self, devices: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """``(device, host_time_ns, data)`` of the raw channels in log-time order (device
        events left out: see :meth:`chunks_and_events`)."""
        wanted = {RAW_PREFIX + name for name in self._device_names(devices)}
        for topic, log_time, data in self._messages(wanted):
            yield topic[len(RAW_PREFIX) :], log_time, bytes(data)

    def _device_names(self, devices: Iterable[str] | None) -> set[str]:
        """The recorded devices asked for (all without ``devices``); unknown names raise."""
        names = set(self.devices) if devices is None else set(devices)
        unknown = names - set(self.devices)
        if unknown:
            raise RecordingError(
                f"{self.files[0]}: unknown devices {sorted(unknown)} "
                f"(recorded: {sorted(self.devices)})"
            )
        return names

    def chunks_and_events(
        self, devices: Iterable[str] | None = None
    ) -> Iterator[tuple[str, int, bytes | dict[str, Any]]]:
        """``(device, host_time_ns, item)`` of the raw channels and the device events, merged
        in log-time order (ties in file order, which is the order the live service handled
        them): ``item`` is the ``bytes`` of one read of ``/raw/<device>`` or the JSON object of
        one ``/events/<device>`` message (e.g. ``{"event": "disconnected"}``).

        ``devices`` as for :meth:`chunks`; without it, the events of every device are included.
        An event that is not a JSON object is logged and skipped.
        """
        names = self._device_names(devices)
        wanted = {RAW_PREFIX + name for name in names}
        events = self._json_topics(EVENTS_PREFIX)
        if devices is not None:
            events &= {EVENTS_PREFIX + name for name in names}
        for topic, log_time, data in self._messages(wanted | events):
            if topic in events:
                obj = self._json_object(topic, log_time, data)
                if obj is not None:
                    yield topic[len(EVENTS_PREFIX) :], log_time, obj
            else:
                yield topic[len(RAW_PREFIX) :], log_time, bytes(data)

    def json_messages(self, topic_prefix: str) -> Iterator[tuple[str, int, dict[str, Any]]]:
        """``(topic, time_ns, obj)`` of the JSON channels under ``topic_prefix``, in time
        order; a message that is not a JSON object is logged and skipped."""
        for topic, log_time, data in self._messages(self._json_topics(topic_prefix)):
            obj = self._json_object(topic, log_time, data)
            if obj is not None:
                yield topic, log_time, obj

    def _json_topics(self, topic_prefix: str) -> set[str]:
        return {
            t
            for t, c in self._channels.items()
            if t.startswith(topic_prefix) and c.message_encoding == "json"
        }

    def _json_object(self, topic: str, log_time: int, data: bytes) -> dict[str, Any] | None:
        """The JSON object of one message, or None (logged) when it is not one."""
        try:
            obj = json.loads(data)
        except ValueError as exc:
            log.warning("%s: topic %s at %d: bad JSON: %s", self.files[0], topic, log_time, exc)
            return None
        if not isinstance(obj, dict):
            log.warning("%s: topic %s at %d: not a JSON object", self.files[0], topic, log_time)
            return None
        return obj

    def time_range_ns(self) -> tuple[int, int]:
        """First and last message log time over all channels (from the chunk headers, without
        decompressing); ``(0, 0)`` for a recording without messages."""
        starts = [r.header[0] for r in self._chunks] + [m.log_time for _, _, m in self._loose]
        ends = [r.header[1] for r in self._chunks] + [m.log_time for _, _, m in self._loose]
        return (min(starts), max(ends)) if starts else (0, 0)

    @property
    def corrupt_chunks(self) -> int:
        """How many chunks were skipped because they failed to decompress or their CRC, or
        because their header's start time is later than a message they hold."""
        return len(self._corrupt)


def decode_recording(
    reader: RecordingReader,
    devices: Iterable[str] | None = None,
    decoders: dict[str, Any] | None = None,
) -> Iterator[tuple[str, int, Any]]:
    """``(device, host_time_ns, item)`` for every item decoded from the recorded bytes.

    One decoder per device from ``drivers.base.make_decoder(info.driver, info.options)``, fed
    the chunks in log-time order exactly as the live run fed them: a recorded disconnect
    marks the decoder's stream discontinuous, as the live service did (an unfinished frame
    of the old stream must not join the new one's bytes). The time is the item's own
    (a LinkTrack frame held behind a false start keeps its read's, ``item_time_ns``), and at
    the end the decoders that hold frames give them up (``finish``). ``decoders`` (device ->
    decoder) replaces the recorded drivers' (e.g. other options).
    """
    names = list(reader.devices) if devices is None else list(devices)
    if decoders is None:
        decoders = {
            name: make_decoder(reader.devices[name].driver, reader.devices[name].options)
            for name in names
            if name in reader.devices
        }
    last_ns: dict[str, int] = {}
    for device, host_time_ns, data in reader.chunks_and_events(names):
        decoder = decoders[device]
        if isinstance(data, dict):
            mark = getattr(decoder, "mark_discontinuity", None)
            if data.get("event") == EVENT_DISCONNECTED and mark is not None:
                mark("reconnect")
            continue
        stamp = getattr(decoder, "item_time_ns", None)
        last_ns[device] = host_time_ns
        for item in decoder.feed(data, host_time_ns):
            yield device, host_time_ns if stamp is None else stamp(item, host_time_ns), item
    for device, t in last_ns.items():  # frames still held when the recording ends
        decoder = decoders[device]
        finish, stamp = getattr(decoder, "finish", None), getattr(decoder, "item_time_ns", None)
        for item in finish(t) if finish is not None else ():
            yield device, t if stamp is None else stamp(item, t), item
