"""Compact, versioned binary encodings of what crosses the fleet link (``docs/fleet.md``).

Every payload starts with two bytes: the codec version (:data:`CODEC_VERSION`) and the kind
(:class:`Kind`). Integers are little-endian, strings are a u8 length and UTF-8, times are
int64 nanoseconds in the fleet's common time base (CLOCK_REALTIME, disciplined by chrony or
PTP). Decoding raises :class:`CodecError` naming the byte offset; it never returns a partial
message.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

from drivers.records import OdometrySample, RangeSample
from runtime.estimator.estimates import STAGES, PairEstimate

CODEC_VERSION = 3  # 3: u64 health counters (2: u32); 2: ranges as float64 (1: float32)
_U32_NONE = 0xFFFFFFFF  # "no device time" (LinkTrack times are u32 milliseconds)


class Kind(IntEnum):
    """What a payload holds; also the last chunk of its key expression."""

    RANGES = 1
    ODOMETRY = 2
    HEALTH = 3
    ESTIMATES = 4


class CodecError(ValueError):
    """A payload that cannot be decoded; ``offset`` is the byte where decoding failed."""

    def __init__(self, offset: int, message: str) -> None:
        self.offset = offset
        super().__init__(f"byte {offset}: {message}")


@dataclass(frozen=True, slots=True)
class DeviceHealth:
    """One device as its robot sees it."""

    name: str
    connected: bool
    measurements: int
    last_seen_age_s: float | None


@dataclass(frozen=True, slots=True)
class RobotHealth:
    """A robot service's health report (published about once a second)."""

    robot: str
    uptime_s: float
    devices: tuple[DeviceHealth, ...]
    published: int
    publish_errors: int


_HEAD = struct.Struct("<BB")
_COUNT = struct.Struct("<H")
_U8 = struct.Struct("<B")
_RANGE = struct.Struct("<HHdffIIq")  # ids, range, fp/rx rssi, local/system ms, host ns
_ODOM = struct.Struct("<d3d3dBq")  # t, pose, increment, flags, host ns
_COV = struct.Struct("<9d")
_HEALTH = struct.Struct("<dQQH")  # counters u64: a u32 wraps after 90 days of ranges
_DEVICE = struct.Struct("<BQf")
_ESTIMATE = struct.Struct("<qB3d9dB")  # t, stage, pose, covariance, degraded
_ODOM_DISCONTINUITY, _ODOM_COVARIANCE = 1, 2


class _Writer:
    def __init__(self, kind: Kind) -> None:
        self.parts: list[bytes] = [_HEAD.pack(CODEC_VERSION, kind)]

    def string(self, text: str) -> None:
        raw = text.encode()
        if len(raw) > 255:
            raise ValueError(f"string longer than 255 bytes: {text[:40]!r}...")
        self.parts += [bytes((len(raw),)), raw]

    def pack(self, fmt: struct.Struct, *values: object) -> None:
        self.parts.append(fmt.pack(*values))

    def bytes(self) -> bytes:
        return b"".join(self.parts)


class _Reader:
    def __init__(self, data: bytes, kind: Kind) -> None:
        self.data = memoryview(data)
        self.pos = 0
        version, got = self.unpack(_HEAD)
        if version != CODEC_VERSION:
            raise CodecError(0, f"codec version {version}, this build reads {CODEC_VERSION}")
        if got != kind:
            raise CodecError(1, f"kind {got}, expected {kind.value} ({kind.name.lower()})")

    def unpack(self, fmt: struct.Struct) -> tuple:
        end = self.pos + fmt.size
        if end > len(self.data):
            raise CodecError(self.pos, f"truncated: need {fmt.size} bytes, {self.remaining} left")
        out = fmt.unpack_from(self.data, self.pos)
        self.pos = end
        return out

    def string(self) -> str:
        (n,) = self.unpack(_U8)
        start, end = self.pos, self.pos + n
        if end > len(self.data):
            raise CodecError(start, f"truncated string of {n} bytes")
        self.pos = end
        try:
            return bytes(self.data[start:end]).decode()
        except UnicodeDecodeError as exc:
            raise CodecError(start + exc.start, "string is not UTF-8") from None

    @property
    def remaining(self) -> int:
        return len(self.data) - self.pos

    def done(self) -> None:
        if self.remaining:
            raise CodecError(self.pos, f"{self.remaining} trailing bytes")


def _u32(value: int | None, what: str) -> int:
    if value is None:
        return _U32_NONE
    if not 0 <= value < _U32_NONE:
        raise ValueError(f"{what} {value} does not fit the u32 wire field")
    return value


def encode_ranges(device: str, samples: Sequence[RangeSample]) -> bytes:
    """The ranges of one decoded frame of ``device`` (36 bytes per range).

    The range travels as float64: a hub then estimates from exactly the values the robot
    decoded, and its particle filter, whose resampling can turn a 1e-7 m difference into
    centimetres, gives the same estimates as a session on the robot's own records.
    """
    w = _Writer(Kind.RANGES)
    w.string(device)
    w.pack(_COUNT, len(samples))
    for s in samples:
        w.pack(
            _RANGE, s.local_node_id, s.peer_node_id, s.range_m, s.fp_rssi_db, s.rx_rssi_db,
            _u32(s.local_time_ms, "local_time_ms"), _u32(s.system_time_ms, "system_time_ms"),
            s.host_time_ns,
        )  # fmt: skip
    return w.bytes()


def decode_ranges(data: bytes) -> tuple[str, list[RangeSample]]:
    """Inverse of :func:`encode_ranges` (RSSI comes back as float32 values)."""
    r = _Reader(data, Kind.RANGES)
    device = r.string()
    (n,) = r.unpack(_COUNT)
    out = []
    for _ in range(n):
        local, peer, rng, fp, rx, lt, st, host = r.unpack(_RANGE)
        out.append(
            RangeSample(
                local,
                peer,
                rng,
                fp,
                rx,
                None if lt == _U32_NONE else lt,
                None if st == _U32_NONE else st,
                host,
            )
        )
    r.done()
    return device, out


def encode_odometry(device: str, samples: Sequence[OdometrySample]) -> bytes:
    """Odometry samples of ``device`` (65 bytes each, 72 more with a covariance)."""
    w = _Writer(Kind.ODOMETRY)
    w.string(device)
    w.pack(_COUNT, len(samples))
    for s in samples:
        flags = (_ODOM_DISCONTINUITY if s.discontinuity else 0) | (
            _ODOM_COVARIANCE if s.covariance is not None else 0
        )
        w.pack(
            _ODOM, s.t_s, s.x_m, s.y_m, s.theta_rad, s.dx_m, s.dy_m, s.dtheta_rad, flags,
            s.host_time_ns,
        )  # fmt: skip
        if s.covariance is not None:
            w.pack(_COV, *s.covariance)
    return w.bytes()


def decode_odometry(data: bytes) -> tuple[str, list[OdometrySample]]:
    """Inverse of :func:`encode_odometry` (exact)."""
    r = _Reader(data, Kind.ODOMETRY)
    device = r.string()
    (n,) = r.unpack(_COUNT)
    out = []
    for _ in range(n):
        t, x, y, th, dx, dy, dth, flags, host = r.unpack(_ODOM)
        cov = r.unpack(_COV) if flags & _ODOM_COVARIANCE else None
        out.append(
            OdometrySample(t, x, y, th, dx, dy, dth, cov, bool(flags & _ODOM_DISCONTINUITY), host)
        )
    r.done()
    return device, out


def encode_health(health: RobotHealth) -> bytes:
    """A robot's health report."""
    w = _Writer(Kind.HEALTH)
    w.string(health.robot)
    w.pack(_HEALTH, health.uptime_s, health.published, health.publish_errors, len(health.devices))
    for d in health.devices:
        w.string(d.name)
        age = math.nan if d.last_seen_age_s is None else d.last_seen_age_s
        w.pack(_DEVICE, int(d.connected), d.measurements, age)
    return w.bytes()


def decode_health(data: bytes) -> RobotHealth:
    """Inverse of :func:`encode_health` (ages come back as float32 values)."""
    r = _Reader(data, Kind.HEALTH)
    robot = r.string()
    uptime, published, errors, n = r.unpack(_HEALTH)
    devices = []
    for _ in range(n):
        name = r.string()
        connected, count, age = r.unpack(_DEVICE)
        devices.append(DeviceHealth(name, bool(connected), count, None if math.isnan(age) else age))
    r.done()
    return RobotHealth(robot, uptime, tuple(devices), published, errors)


def encode_estimates(estimates: Sequence[PairEstimate]) -> bytes:
    """Pair estimates (T_i_j per stage and epoch)."""
    w = _Writer(Kind.ESTIMATES)
    w.pack(_COUNT, len(estimates))
    for e in estimates:
        w.string(e.robot_i)
        w.string(e.robot_j)
        w.pack(
            _ESTIMATE, e.t_ns, STAGES.index(e.stage), e.x_m, e.y_m, e.theta_rad, *e.covariance,
            int(e.degraded),
        )  # fmt: skip
        w.pack(_U8, len(e.quality))
        for flag in e.quality:
            w.string(flag)
    return w.bytes()


def decode_estimates(data: bytes) -> list[PairEstimate]:
    """Inverse of :func:`encode_estimates` (exact); a non-finite pose is an error (the
    pipeline never emits one, and the JSON outputs cannot write it)."""
    r = _Reader(data, Kind.ESTIMATES)
    (n,) = r.unpack(_COUNT)
    out = []
    for _ in range(n):
        ri, rj = r.string(), r.string()
        at = r.pos
        t, stage, x, y, th, *rest = r.unpack(_ESTIMATE)
        if stage >= len(STAGES):
            raise CodecError(at + 8, f"unknown stage index {stage}")
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            raise CodecError(at + 9, f"non-finite pose ({x}, {y}, {th})")  # no output takes it
        cov, degraded = tuple(rest[:9]), bool(rest[9])
        (nq,) = r.unpack(_U8)
        quality = tuple(r.string() for _ in range(nq))
        out.append(PairEstimate(t, ri, rj, STAGES[stage], x, y, th, cov, quality, degraded))
    r.done()
    return out
