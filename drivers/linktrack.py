"""Nooploop LinkTrack NLink frames: typed records, decode, encode and a streaming reader.

Layouts, scales and the resynchronisation algorithm follow ``shared/specs/linktrack-nlink.md``
(sections 2 to 5 and 7.2). Every record keeps its reserved bytes so that
``encode_frame(decode_frame(b)) == b`` (except for a float field holding a signalling NaN,
which CPython quiets on the way). The ranging frames (NodeFrame2, NodeFrame3, NodeFrame5,
AoA NodeFrame0) carry the node-to-node ranges d_ij^kl that Eq. 1 of Cao et al. consumes; the
reader turns them into directed :class:`drivers.records.RangeSample` records, or, on the
replay and service hot path (:meth:`NLinkReader.feed_ranges`), into one columnar
:class:`RangeBlock` per frame without building a record per peer.
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, fields, is_dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np

from drivers.records import RangeSample

__all__ = [
    "ALL_KINDS",
    "DEFAULT_KINDS",
    "INVALID_INT24",
    "NO_FRAME_HINT",
    "RANGING_KINDS",
    "AnchorFrame0",
    "AnchorSlot",
    "AoaNodeFrame0",
    "AoaPeer",
    "Frame",
    "NLinkError",
    "NLinkReader",
    "NodeData",
    "NodeFrame0",
    "NodeFrame1",
    "NodeFrame1Node",
    "NodeFrame2",
    "NodeFrame2Peer",
    "NodeFrame3",
    "NodeFrame4",
    "NodeFrame4Anchor",
    "NodeFrame4Tag",
    "NodeFrame5",
    "NodeFrame6",
    "RangeBlock",
    "RangePeer",
    "SettingFrame0",
    "TagFrame0",
    "decode_frame",
    "encode_frame",
    "encode_node_frame2",
    "encode_node_frame3",
    "encode_node_frame5",
    "encode_settings_read_request",
    "frame_to_json",
]

#: int24 value that marks an unavailable coordinate in SettingFrame0 (spec 2.4, AP).
INVALID_INT24 = -8_388_000

#: What a port layer should say when bytes arrive but ``frames_total`` does not advance.
NO_FRAME_HINT = (
    "bytes but no valid LinkTrack frame: wrong baud rate (LinkTrack default 921600) or wrong "
    "output frame setting in NAssistant (DR mode needs Node_Frame2/3/5)?"
)

NESTED_MAX_LENGTH = 4096  # spec 2.3 point 4: cap of NodeFrame0/4/6, as ArduPilot does


class NLinkError(ValueError):
    """An invalid NLink frame; ``offset`` is the byte offset in the frame that is wrong."""

    def __init__(self, offset: int, message: str) -> None:
        super().__init__(f"byte {offset}: {message}")
        self.offset = offset


# --------------------------------------------------------------------------------------------
# Records


class RangePeer(NamedTuple):
    """One peer block of NodeFrame3 (u8 id) or NodeFrame5 (u32 id): a range to that peer."""

    role: int
    id: int
    range_m: float
    fp_rssi_db: float
    rx_rssi_db: float


class NodeFrame2Peer(NamedTuple):
    """One 13-byte NodeFrame2 peer block; ``system_time_ms`` is the per-block u32 (spec 5.3)."""

    role: int
    id: int
    range_m: float
    fp_rssi_db: float
    rx_rssi_db: float
    system_time_ms: int = 0
    reserved: bytes = bytes(2)


class AoaPeer(NamedTuple):
    """One 11-byte AoA NodeFrame0 block: range and angle of arrival (degrees, as sent)."""

    role: int
    id: int
    range_m: float
    angle_deg: float
    fp_rssi_db: float
    rx_rssi_db: float
    reserved: bytes = bytes(2)


class NodeData(NamedTuple):
    """One data block of NodeFrame0 (u8 id) or NodeFrame6 (u32 id)."""

    role: int
    id: int
    data: bytes


class NodeFrame1Node(NamedTuple):
    """One 20-byte NodeFrame1 block: a tag position."""

    role: int
    id: int
    pos_m: tuple[float, float, float]
    reserved: bytes = bytes(9)


class NodeFrame4Anchor(NamedTuple):
    """One anchor distance inside a NodeFrame4 tag block."""

    id: int
    range_m: float


class NodeFrame4Tag(NamedTuple):
    """One NodeFrame4 tag block (5 + 4 m bytes)."""

    id: int
    voltage_v: float
    anchors: tuple[NodeFrame4Anchor, ...] = ()
    reserved: bytes = bytes(2)


class AnchorSlot(NamedTuple):
    """One 27-byte AnchorFrame0 tag slot; ``id == 0xFF`` marks an empty slot."""

    id: int = 0xFF
    role: int = 0
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dis_m: tuple[float, ...] = (0.0,) * 8


class RangeBlock(NamedTuple):
    """The ranges d_ij^kl of one ranging frame in columns: node ``local_node_id`` to each peer.

    Row m is the directed range that :meth:`NLinkReader.measurements` returns as its m-th
    :class:`drivers.records.RangeSample` (same values, same order): ``peer_node_id`` holds the
    peer ids as sent (unsigned integers), ``range_m`` float64 metres. ``peers`` is the
    read-only structured view of the frame's peer blocks, ``peer_node_id`` a field of it.
    """

    local_node_id: int
    peer_node_id: np.ndarray
    range_m: np.ndarray
    local_time_ms: int
    system_time_ms: int
    host_time_ns: int
    peers: np.ndarray

    @property
    def fp_rssi_db(self) -> np.ndarray:
        """First-path RSSI per row, dB (float64)."""
        return self.peers["fp"] / -2

    @property
    def rx_rssi_db(self) -> np.ndarray:
        """Received RSSI per row, dB (float64)."""
        return self.peers["rx"] / -2

    def samples(self) -> list[RangeSample]:
        """The rows as :class:`drivers.records.RangeSample` records."""
        return [
            RangeSample(
                self.local_node_id,
                int(peer),
                float(r),
                float(fp),
                float(rx),
                self.local_time_ms,
                self.system_time_ms,
                self.host_time_ns,
            )
            for peer, r, fp, rx in zip(
                self.peer_node_id, self.range_m, self.fp_rssi_db, self.rx_rssi_db, strict=True
            )
        ]


@dataclass(frozen=True, slots=True)
class NodeFrame0:
    """NodeFrame0 (55 02): data received from other nodes (spec 5.1)."""

    kind: ClassVar[str] = "node_frame0"
    role: int = 0
    id: int = 0
    nodes: tuple[NodeData, ...] = ()
    reserved_6: bytes = bytes(4)


@dataclass(frozen=True, slots=True)
class NodeFrame1:
    """NodeFrame1 (55 03): tag positions seen by an anchor or console (spec 5.2)."""

    kind: ClassVar[str] = "node_frame1"
    role: int = 0
    id: int = 0
    system_time_ms: int = 0
    local_time_ms: int = 0
    voltage_v: float = 0.0
    nodes: tuple[NodeFrame1Node, ...] = ()
    reserved_14: bytes = bytes(10)


@dataclass(frozen=True, slots=True)
class NodeFrame2:
    """NodeFrame2 (55 04): own pose and IMU plus ranges to peers (spec 5.3)."""

    kind: ClassVar[str] = "node_frame2"
    role: int = 0
    id: int = 0
    system_time_ms: int = 0
    local_time_ms: int = 0
    voltage_v: float = 0.0
    eop_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_acc_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angle_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    peers: tuple[NodeFrame2Peer, ...] = ()
    reserved_31: bytes = bytes(9)
    reserved_64: bytes = bytes(12)
    reserved_98: bytes = bytes(4)
    reserved_106: bytes = bytes(10)


@dataclass(frozen=True, slots=True)
class NodeFrame3:
    """NodeFrame3 (55 05): compact ranges to peers, the DR-mode frame (spec 5.4)."""

    kind: ClassVar[str] = "node_frame3"
    role: int = 0
    id: int = 0
    local_time_ms: int = 0
    system_time_ms: int = 0
    voltage_v: float = 0.0
    peers: tuple[RangePeer, ...] = ()
    reserved_14: bytes = bytes(4)


@dataclass(frozen=True, slots=True)
class NodeFrame4:
    """NodeFrame4 (55 06): tag-to-anchor distances reported by an anchor (spec 5.5)."""

    kind: ClassVar[str] = "node_frame4"
    role: int = 0
    id: int = 0
    local_time_ms: int = 0
    system_time_ms: int = 0
    voltage_v: float = 0.0
    tags: tuple[NodeFrame4Tag, ...] = ()
    reserved_14: bytes = bytes(4)


@dataclass(frozen=True, slots=True)
class AoaNodeFrame0:
    """LinkTrack AoA NodeFrame0 (55 07): range and angle of arrival per peer (spec 5.10)."""

    kind: ClassVar[str] = "aoa_node_frame0"
    role: int = 0
    id: int = 0
    local_time_ms: int = 0
    system_time_ms: int = 0
    voltage_v: float = 0.0
    peers: tuple[AoaPeer, ...] = ()
    reserved_14: bytes = bytes(4)


@dataclass(frozen=True, slots=True)
class NodeFrame5:
    """NodeFrame5 (55 08): NodeFrame3 with 32-bit ids (spec 5.6)."""

    kind: ClassVar[str] = "node_frame5"
    role: int = 0
    id: int = 0
    local_time_ms: int = 0
    system_time_ms: int = 0
    voltage_v: float = 0.0
    peers: tuple[RangePeer, ...] = ()
    reserved_17: bytes = bytes(4)


@dataclass(frozen=True, slots=True)
class NodeFrame6:
    """NodeFrame6 (55 09): NodeFrame0 with 32-bit ids (spec 5.7)."""

    kind: ClassVar[str] = "node_frame6"
    role: int = 0
    id: int = 0
    nodes: tuple[NodeData, ...] = ()
    reserved_9: bytes = bytes(4)


@dataclass(frozen=True, slots=True)
class TagFrame0:
    """TagFrame0 (55 01, 128 bytes): an LP tag's pose and distances to 8 anchors (spec 5.9)."""

    kind: ClassVar[str] = "tag_frame0"
    id: int = 0
    role: int = 0
    local_time_ms: int = 0
    system_time_ms: int = 0
    voltage_v: float = 0.0
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dis_m: tuple[float, ...] = (0.0,) * 8
    imu_gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_acc_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angle_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    eop_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reserved_70: bytes = bytes(12)
    reserved_104: bytes = bytes(4)
    reserved_116: bytes = bytes(1)
    reserved_122: bytes = bytes(5)


@dataclass(frozen=True, slots=True)
class AnchorFrame0:
    """AnchorFrame0 (55 00, 896 bytes, 0xEE tail): all tags seen by an LP anchor (spec 5.8).

    ``slots`` always holds the 30 slots as sent (empty ones too, so nothing is lost);
    :attr:`tags` gives the occupied ones.
    """

    kind: ClassVar[str] = "anchor_frame0"
    role: int = 0
    id: int = 0
    local_time_ms: int = 0
    system_time_ms: int = 0
    voltage_v: float = 0.0
    slots: tuple[AnchorSlot, ...] = ()
    reserved_812: bytes = bytes(67)
    reserved_883: bytes = bytes(4)

    @property
    def tags(self) -> tuple[AnchorSlot, ...]:
        """The occupied slots (tag id != 0xFF)."""
        return tuple(s for s in self.slots if s.id != 0xFF)


@dataclass(frozen=True, slots=True)
class SettingFrame0:
    """SettingFrame0 reply (54 00, 128 bytes), community-sourced layout (spec 7.2).

    Anchor coordinates equal to ``INVALID_INT24 / 1000`` m mean "not available".
    """

    kind: ClassVar[str] = "setting_frame0"
    mix: int = 0
    role: int = 0
    id: int = 0
    group: int = 0
    anchor_positions_m: tuple[tuple[float, float, float], ...] = ()
    reserved_4: bytes = bytes(5)
    reserved_10: bytes = bytes(26)


Frame = (
    NodeFrame0
    | NodeFrame1
    | NodeFrame2
    | NodeFrame3
    | NodeFrame4
    | AoaNodeFrame0
    | NodeFrame5
    | NodeFrame6
    | TagFrame0
    | AnchorFrame0
    | SettingFrame0
)

# --------------------------------------------------------------------------------------------
# Primitive helpers (spec 2.4)

_F3 = struct.Struct("<3f")
_F4 = struct.Struct("<4f")
_H3 = struct.Struct("<3h")


def _checksum(data: bytes | bytearray) -> int:
    """Spec 2.2: low 8 bits of the plain sum of every byte."""
    return sum(data) & 0xFF


def _i24x3(raw: tuple[int, ...], scale: float) -> tuple[float, float, float]:
    return (
        (raw[0] + (raw[1] << 16)) / scale,
        (raw[2] + (raw[3] << 16)) / scale,
        (raw[4] + (raw[5] << 16)) / scale,
    )


def _to_int(value: float, scale: float, lo: int, hi: int, name: str) -> int:
    scaled = value * scale
    if not math.isfinite(scaled):
        raise ValueError(f"{name}={value!r} is not a finite number")
    raw = round(scaled)
    if not lo <= raw <= hi:
        raise ValueError(f"{name}={value!r} is out of range for the NLink encoding")
    return raw


def _int24(value: float, scale: float, name: str) -> bytes:
    return _to_int(value, scale, -(1 << 23), (1 << 23) - 1, name).to_bytes(3, "little", signed=True)


def _u(value: int, size: int, name: str) -> bytes:
    try:
        value = operator.index(value)  # an int (numpy's too); 1.9 is not silently 1
    except TypeError:
        raise ValueError(f"{name}={value!r} is not an integer") from None
    if not 0 <= value < 1 << (8 * size):
        raise ValueError(f"{name}={value!r} does not fit in {size} unsigned byte(s)")
    return int(value).to_bytes(size, "little")


def _rssi(value_db: float, name: str) -> bytes:
    return bytes((_to_int(value_db, -2.0, 0, 255, name),))


def _millivolts(voltage_v: float) -> bytes:
    return _to_int(voltage_v, 1000.0, 0, 0xFFFF, "voltage_v").to_bytes(2, "little")


def _reserved(value: bytes, size: int, name: str) -> bytes:
    if len(value) != size:
        raise ValueError(f"{name} must be {size} bytes, got {len(value)}")
    return bytes(value)


def _count(items: Sequence[Any], name: str) -> bytes:
    if len(items) > 255:
        raise ValueError(f"{name}: {len(items)} entries, at most 255 fit the count byte")
    return bytes((len(items),))


def _finish_variable(body: bytearray, max_length: int) -> bytes:
    """Fill the total length into bytes 2..3 and append the checksum (spec 2.1, 2.2)."""
    length = len(body) + 1
    if length > max_length:
        raise ValueError(f"frame of {length} bytes exceeds the cap of {max_length}")
    body[2:4] = length.to_bytes(2, "little")
    body.append(_checksum(body))
    return bytes(body)


def _expect_stride(b: bytes, fixed: int, block: int, n: int, count_offset: int) -> None:
    """Spec 2.3 point 5: L must equal fixed part + 1 + n x block size."""
    want = fixed + 1 + n * block
    if len(b) != want:
        raise NLinkError(
            count_offset, f"count {n} needs length {want} but the frame length is {len(b)}"
        )


# --------------------------------------------------------------------------------------------
# Per-kind decode and encode (spec section 5)

_NF0_HEAD = struct.Struct("<BB4sB")  # @4: role, id, reserved, n
_NF0_BLOCK = struct.Struct("<BBH")


def _walk_data_blocks(b: bytes, off: int, n: int, head: struct.Struct) -> tuple[NodeData, ...]:
    """Walk n variable blocks {role, id, u16 length, data}; they must end at L-1 (spec 2.3)."""
    end = len(b) - 1
    nodes = []
    for k in range(n):
        if off + head.size > end:
            raise NLinkError(off, f"block {k} header runs past the checksum at {end}")
        role, node_id, size = head.unpack_from(b, off)
        start = off + head.size
        if start + size > end:
            raise NLinkError(off, f"block {k} data of {size} bytes runs past the checksum")
        nodes.append(NodeData(role, node_id, bytes(b[start : start + size])))
        off = start + size
    if off != end:
        raise NLinkError(off, f"blocks end at {off} but the checksum is at {end}")
    return tuple(nodes)


def _may_hold(buf: bytes | bytearray, p: int, c: int, end: int, size: int) -> bool:
    """Whether the open candidate at ``p`` can be a NodeFrame0 or NodeFrame6 that carries the
    bytes ``[c, end)`` inside one of its data blocks, as far as ``buf[:size]`` shows."""
    layout = _DATA_BLOCKS.get(buf[p] << 8 | buf[p + 1])
    if layout is None:
        return False
    first, head = layout
    if c < p + first:  # in its fixed part (the count byte is the last one)
        return False
    off = p + first
    for _ in range(buf[p + first - 1]):
        start = off + head.size
        if c < start:  # in a block header (or all of it has not come yet: c < size)
            return False
        data_end = start + head.unpack_from(buf, off)[2]
        if c < data_end:
            return end <= data_end
        off = data_end
    return False


def _decode_nf0(b: bytes) -> NodeFrame0:
    role, node_id, res, n = _NF0_HEAD.unpack_from(b, 4)
    return NodeFrame0(role, node_id, _walk_data_blocks(b, 11, n, _NF0_BLOCK), res)


def _encode_data_blocks(nodes: Sequence[NodeData], id_size: int) -> bytearray:
    out = bytearray()
    for node in nodes:
        out += _u(node.role, 1, "role")
        out += _u(node.id, id_size, "id")
        out += _u(len(node.data), 2, "data length")
        out += node.data
    return out


def _encode_nf0(f: NodeFrame0) -> bytes:
    body = bytearray(b"\x55\x02\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 1, "id") + _reserved(f.reserved_6, 4, "reserved_6")
    body += _count(f.nodes, "nodes") + _encode_data_blocks(f.nodes, 1)
    return _finish_variable(body, NESTED_MAX_LENGTH)


_NF6_HEAD = struct.Struct("<BI4sB")
_NF6_BLOCK = struct.Struct("<BIH")
# Kinds whose data blocks carry arbitrary bytes: key -> (offset of the first block, its header)
_DATA_BLOCKS = {0x5502: (11, _NF0_BLOCK), 0x5509: (14, _NF6_BLOCK)}


def _decode_nf6(b: bytes) -> NodeFrame6:
    role, node_id, res, n = _NF6_HEAD.unpack_from(b, 4)
    return NodeFrame6(role, node_id, _walk_data_blocks(b, 14, n, _NF6_BLOCK), res)


def _encode_nf6(f: NodeFrame6) -> bytes:
    body = bytearray(b"\x55\x09\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 4, "id") + _reserved(f.reserved_9, 4, "reserved_9")
    body += _count(f.nodes, "nodes") + _encode_data_blocks(f.nodes, 4)
    return _finish_variable(body, NESTED_MAX_LENGTH)


_NF1_HEAD = struct.Struct("<BBII10sHB")
_NF1_BLOCK = struct.Struct("<BBHbHbHb9s")


def _decode_nf1(b: bytes) -> NodeFrame1:
    role, node_id, st, lt, res, mv, n = _NF1_HEAD.unpack_from(b, 4)
    _expect_stride(b, 27, 20, n, 26)
    nodes = tuple(
        NodeFrame1Node(r[0], r[1], _i24x3(r[2:8], 1000.0), r[8])
        for r in _NF1_BLOCK.iter_unpack(b[27:-1])
    )
    return NodeFrame1(role, node_id, st, lt, mv / 1000, nodes, res)


def _encode_nf1(f: NodeFrame1) -> bytes:
    body = bytearray(b"\x55\x03\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 1, "id")
    body += _u(f.system_time_ms, 4, "system_time_ms") + _u(f.local_time_ms, 4, "local_time_ms")
    body += _reserved(f.reserved_14, 10, "reserved_14") + _millivolts(f.voltage_v)
    body += _count(f.nodes, "nodes")
    for node in f.nodes:
        body += _u(node.role, 1, "role") + _u(node.id, 1, "id")
        body += b"".join(_int24(v, 1000.0, "pos_m") for v in node.pos_m)
        body += _reserved(node.reserved, 9, "reserved")
    return _finish_variable(body, 28 + 20 * 255)


# NamedTuple._make builds a block record without the Python-level __new__ (decode hot path).
_make_nf2_peer = NodeFrame2Peer._make
_make_range_peer = RangePeer._make
_NF2_HEAD = struct.Struct("<BBI3B" + "HbHbHb" * 2 + "9s3f3f12s3h4f4sI10sHB")
_NF2_BLOCK = struct.Struct("<BBHbBBI2s")
assert _NF2_HEAD.size == 115 and _NF2_BLOCK.size == 13


def _decode_nf2(b: bytes) -> NodeFrame2:
    v = _NF2_HEAD.unpack_from(b, 4)
    n = v[-1]
    _expect_stride(b, 119, 13, n, 118)
    peers = tuple(
        [
            _make_nf2_peer((role, pid, (lo + (hi << 16)) / 1000, fp / -2, rx / -2, t, res))
            for role, pid, lo, hi, fp, rx, t, res in _NF2_BLOCK.iter_unpack(b[119:-1])
        ]
    )
    return NodeFrame2(
        role=v[0],
        id=v[1],
        system_time_ms=v[2],
        local_time_ms=v[34],
        voltage_v=v[36] / 1000,
        eop_m=(v[3] / 100, v[4] / 100, v[5] / 100),
        pos_m=_i24x3(v[6:12], 1000.0),
        vel_m_s=_i24x3(v[12:18], 10000.0),
        imu_gyro=v[19:22],
        imu_acc_m_s2=v[22:25],
        angle_deg=(v[26] / 100, v[27] / 100, v[28] / 100),
        quaternion=v[29:33],
        peers=peers,
        reserved_31=v[18],
        reserved_64=v[25],
        reserved_98=v[33],
        reserved_106=v[35],
    )


def _encode_nf2(f: NodeFrame2) -> bytes:
    body = bytearray(b"\x55\x04\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 1, "id") + _u(f.system_time_ms, 4, "system_time_ms")
    body += bytes(_to_int(e, 100.0, 0, 255, "eop_m") for e in f.eop_m)
    body += b"".join(_int24(x, 1000.0, "pos_m") for x in f.pos_m)
    body += b"".join(_int24(x, 10000.0, "vel_m_s") for x in f.vel_m_s)
    body += _reserved(f.reserved_31, 9, "reserved_31")
    body += _F3.pack(*f.imu_gyro) + _F3.pack(*f.imu_acc_m_s2)
    body += _reserved(f.reserved_64, 12, "reserved_64")
    body += _H3.pack(*(_to_int(a, 100.0, -32768, 32767, "angle_deg") for a in f.angle_deg))
    body += _F4.pack(*f.quaternion) + _reserved(f.reserved_98, 4, "reserved_98")
    body += _u(f.local_time_ms, 4, "local_time_ms") + _reserved(f.reserved_106, 10, "reserved_106")
    body += _millivolts(f.voltage_v) + _count(f.peers, "peers")
    for p in f.peers:
        body += _u(p.role, 1, "peer role") + _u(p.id, 1, "peer id")
        body += _int24(p.range_m, 1000.0, "range_m")
        body += _rssi(p.fp_rssi_db, "fp_rssi_db") + _rssi(p.rx_rssi_db, "rx_rssi_db")
        body += _u(p.system_time_ms, 4, "peer system_time_ms")
        body += _reserved(p.reserved, 2, "reserved")
    return _finish_variable(body, 120 + 13 * 255)


_NF3_HEAD = struct.Struct("<BBII4sHB")
_NF3_BLOCK = struct.Struct("<BBHbBB")


def _decode_nf3(b: bytes) -> NodeFrame3:
    role, node_id, lt, st, res, mv, n = _NF3_HEAD.unpack_from(b, 4)
    _expect_stride(b, 21, 7, n, 20)
    peers = tuple(
        [
            _make_range_peer((r, i, (lo + (hi << 16)) / 1000, fp / -2, rx / -2))
            for r, i, lo, hi, fp, rx in _NF3_BLOCK.iter_unpack(b[21:-1])
        ]
    )
    return NodeFrame3(role, node_id, lt, st, mv / 1000, peers, res)


def _encode_range_peers(peers: Sequence[RangePeer], id_size: int) -> bytearray:
    out = bytearray()
    for p in peers:
        out += _u(p.role, 1, "peer role") + _u(p.id, id_size, "peer id")
        out += _int24(p.range_m, 1000.0, "range_m")
        out += _rssi(p.fp_rssi_db, "fp_rssi_db") + _rssi(p.rx_rssi_db, "rx_rssi_db")
    return out


def _encode_nf3(f: NodeFrame3) -> bytes:
    body = bytearray(b"\x55\x05\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 1, "id")
    body += _u(f.local_time_ms, 4, "local_time_ms") + _u(f.system_time_ms, 4, "system_time_ms")
    body += _reserved(f.reserved_14, 4, "reserved_14") + _millivolts(f.voltage_v)
    body += _count(f.peers, "peers") + _encode_range_peers(f.peers, 1)
    return _finish_variable(body, 22 + 7 * 255)


_NF5_HEAD = struct.Struct("<BIII4sHB")
_NF5_BLOCK = struct.Struct("<BIHbBB")


def _decode_nf5(b: bytes) -> NodeFrame5:
    role, node_id, lt, st, res, mv, n = _NF5_HEAD.unpack_from(b, 4)
    _expect_stride(b, 24, 10, n, 23)
    peers = tuple(
        [
            _make_range_peer((r, i, (lo + (hi << 16)) / 1000, fp / -2, rx / -2))
            for r, i, lo, hi, fp, rx in _NF5_BLOCK.iter_unpack(b[24:-1])
        ]
    )
    return NodeFrame5(role, node_id, lt, st, mv / 1000, peers, res)


def _encode_nf5(f: NodeFrame5) -> bytes:
    body = bytearray(b"\x55\x08\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 4, "id")
    body += _u(f.local_time_ms, 4, "local_time_ms") + _u(f.system_time_ms, 4, "system_time_ms")
    body += _reserved(f.reserved_17, 4, "reserved_17") + _millivolts(f.voltage_v)
    body += _count(f.peers, "peers") + _encode_range_peers(f.peers, 4)
    return _finish_variable(body, 25 + 10 * 255)


_AOA_BLOCK = struct.Struct("<BBHbhBB2s")


def _decode_aoa(b: bytes) -> AoaNodeFrame0:
    role, node_id, lt, st, res, mv, n = _NF3_HEAD.unpack_from(b, 4)
    _expect_stride(b, 21, 11, n, 20)
    peers = tuple(
        [
            AoaPeer(r, i, (lo + (hi << 16)) / 1000, a / 100, fp / -2, rx / -2, rs)
            for r, i, lo, hi, a, fp, rx, rs in _AOA_BLOCK.iter_unpack(b[21:-1])
        ]
    )
    return AoaNodeFrame0(role, node_id, lt, st, mv / 1000, peers, res)


def _encode_aoa(f: AoaNodeFrame0) -> bytes:
    body = bytearray(b"\x55\x07\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 1, "id")
    body += _u(f.local_time_ms, 4, "local_time_ms") + _u(f.system_time_ms, 4, "system_time_ms")
    body += _reserved(f.reserved_14, 4, "reserved_14") + _millivolts(f.voltage_v)
    body += _count(f.peers, "peers")
    for p in f.peers:
        body += _u(p.role, 1, "peer role") + _u(p.id, 1, "peer id")
        body += _int24(p.range_m, 1000.0, "range_m")
        body += _to_int(p.angle_deg, 100.0, -32768, 32767, "angle_deg").to_bytes(
            2, "little", signed=True
        )
        body += _rssi(p.fp_rssi_db, "fp_rssi_db") + _rssi(p.rx_rssi_db, "rx_rssi_db")
        body += _reserved(p.reserved, 2, "reserved")
    return _finish_variable(body, 22 + 11 * 255)


_NF4_HEAD = _NF3_HEAD
_NF4_TAG = struct.Struct("<B2sBB")
_NF4_ANCHOR = struct.Struct("<BHb")


def _decode_nf4(b: bytes) -> NodeFrame4:
    role, node_id, lt, st, res, mv, n = _NF4_HEAD.unpack_from(b, 4)
    end = len(b) - 1
    off = 21
    tags = []
    for k in range(n):
        if off + 5 > end:
            raise NLinkError(off, f"tag block {k} header runs past the checksum at {end}")
        tag_id, tag_res, tag_v, m = _NF4_TAG.unpack_from(b, off)
        if off + 5 + 4 * m > end:
            raise NLinkError(off, f"tag block {k} with {m} anchors runs past the checksum")
        anchors = tuple(
            NodeFrame4Anchor(a, (lo + (hi << 16)) / 1000)
            for a, lo, hi in _NF4_ANCHOR.iter_unpack(b[off + 5 : off + 5 + 4 * m])
        )
        tags.append(NodeFrame4Tag(tag_id, tag_v / 20, anchors, tag_res))
        off += 5 + 4 * m
    if off != end:
        raise NLinkError(off, f"tag blocks end at {off} but the checksum is at {end}")
    return NodeFrame4(role, node_id, lt, st, mv / 1000, tuple(tags), res)


def _encode_nf4(f: NodeFrame4) -> bytes:
    body = bytearray(b"\x55\x06\x00\x00")
    body += _u(f.role, 1, "role") + _u(f.id, 1, "id")
    body += _u(f.local_time_ms, 4, "local_time_ms") + _u(f.system_time_ms, 4, "system_time_ms")
    body += _reserved(f.reserved_14, 4, "reserved_14") + _millivolts(f.voltage_v)
    body += _count(f.tags, "tags")
    for tag in f.tags:
        body += _u(tag.id, 1, "tag id") + _reserved(tag.reserved, 2, "tag reserved")
        body += bytes((_to_int(tag.voltage_v, 20.0, 0, 255, "tag voltage_v"),))
        body += _count(tag.anchors, "anchors")
        for a in tag.anchors:
            body += _u(a.id, 1, "anchor id") + _int24(a.range_m, 1000.0, "range_m")
    return _finish_variable(body, NESTED_MAX_LENGTH)


_TF0 = struct.Struct("<BB" + "HbHbHb" * 2 + "HbHbHbHbHbHbHbHb" + "3f3f12s3h4f4sII1s3BH5s")
assert _TF0.size == 125


def _decode_tf0(b: bytes) -> TagFrame0:
    v = _TF0.unpack_from(b, 2)
    dis = v[14:30]
    return TagFrame0(
        id=v[0],
        role=v[1],
        local_time_ms=v[45],
        system_time_ms=v[46],
        voltage_v=v[51] / 1000,
        pos_m=_i24x3(v[2:8], 1000.0),
        vel_m_s=_i24x3(v[8:14], 10000.0),
        dis_m=tuple((dis[2 * k] + (dis[2 * k + 1] << 16)) / 1000 for k in range(8)),
        imu_gyro=v[30:33],
        imu_acc_m_s2=v[33:36],
        angle_deg=(v[37] / 100, v[38] / 100, v[39] / 100),
        quaternion=v[40:44],
        eop_m=(v[48] / 100, v[49] / 100, v[50] / 100),
        reserved_70=v[36],
        reserved_104=v[44],
        reserved_116=v[47],
        reserved_122=v[52],
    )


def _encode_tf0(f: TagFrame0) -> bytes:
    if len(f.dis_m) != 8:
        raise ValueError(f"dis_m needs 8 distances, got {len(f.dis_m)}")
    body = bytearray(b"\x55\x01")
    body += _u(f.id, 1, "id") + _u(f.role, 1, "role")
    body += b"".join(_int24(x, 1000.0, "pos_m") for x in f.pos_m)
    body += b"".join(_int24(x, 10000.0, "vel_m_s") for x in f.vel_m_s)
    body += b"".join(_int24(x, 1000.0, "dis_m") for x in f.dis_m)
    body += _F3.pack(*f.imu_gyro) + _F3.pack(*f.imu_acc_m_s2)
    body += _reserved(f.reserved_70, 12, "reserved_70")
    body += _H3.pack(*(_to_int(a, 100.0, -32768, 32767, "angle_deg") for a in f.angle_deg))
    body += _F4.pack(*f.quaternion) + _reserved(f.reserved_104, 4, "reserved_104")
    body += _u(f.local_time_ms, 4, "local_time_ms") + _u(f.system_time_ms, 4, "system_time_ms")
    body += _reserved(f.reserved_116, 1, "reserved_116")
    body += bytes(_to_int(e, 100.0, 0, 255, "eop_m") for e in f.eop_m)
    body += _millivolts(f.voltage_v) + _reserved(f.reserved_122, 5, "reserved_122")
    body.append(_checksum(body))
    return bytes(body)


_AF0_SLOT = struct.Struct("<BBHbHbHb8H")
_AF0_TAIL = struct.Struct("<67sI4sHIBB")
assert _AF0_SLOT.size == 27 and _AF0_TAIL.size == 83


def _decode_af0(b: bytes) -> AnchorFrame0:
    slots = tuple(
        AnchorSlot(s[0], s[1], _i24x3(s[2:8], 1000.0), tuple(d / 100 for d in s[8:16]))
        for s in _AF0_SLOT.iter_unpack(b[2:812])
    )
    res_812, lt, res_883, mv, st, node_id, role = _AF0_TAIL.unpack_from(b, 812)
    return AnchorFrame0(role, node_id, lt, st, mv / 1000, slots, res_812, res_883)


def _encode_af0(f: AnchorFrame0) -> bytes:
    if len(f.slots) > 30:
        raise ValueError(f"AnchorFrame0 holds 30 slots, got {len(f.slots)}")
    body = bytearray(b"\x55\x00")
    for s in (*f.slots, *(AnchorSlot(),) * (30 - len(f.slots))):
        if len(s.dis_m) != 8:
            raise ValueError(f"slot dis_m needs 8 distances, got {len(s.dis_m)}")
        body += _u(s.id, 1, "slot id") + _u(s.role, 1, "slot role")
        body += b"".join(_int24(x, 1000.0, "pos_m") for x in s.pos_m)
        body += b"".join(_u(_to_int(d, 100.0, 0, 0xFFFF, "dis_m"), 2, "dis_m") for d in s.dis_m)
    body += _reserved(f.reserved_812, 67, "reserved_812") + _u(f.local_time_ms, 4, "local_time_ms")
    body += _reserved(f.reserved_883, 4, "reserved_883") + _millivolts(f.voltage_v)
    body += _u(f.system_time_ms, 4, "system_time_ms") + _u(f.id, 1, "id") + _u(f.role, 1, "role")
    body.append(0xEE)
    return bytes(body)


_SF0 = struct.Struct("<BB5sB26sB" + "HbHbHb" * 10)
assert _SF0.size == 125


def _decode_sf0(b: bytes) -> SettingFrame0:
    v = _SF0.unpack_from(b, 2)
    anchors = tuple(_i24x3(v[6 + 6 * k : 12 + 6 * k], 1000.0) for k in range(10))
    return SettingFrame0(v[0], v[1], v[3], v[5], anchors, v[2], v[4])


def _encode_sf0(f: SettingFrame0) -> bytes:
    anchors = f.anchor_positions_m
    if len(anchors) > 10:
        raise ValueError(f"SettingFrame0 holds 10 anchor positions, got {len(anchors)}")
    invalid = (INVALID_INT24 / 1000,) * 3
    body = bytearray(b"\x54\x00")
    body += _u(f.mix, 1, "mix") + _u(f.role, 1, "role") + _reserved(f.reserved_4, 5, "reserved_4")
    body += _u(f.id, 1, "id") + _reserved(f.reserved_10, 26, "reserved_10")
    body += _u(f.group, 1, "group")
    for pos in (*anchors, *(invalid,) * (10 - len(anchors))):
        body += b"".join(_int24(x, 1000.0, "anchor_positions_m") for x in pos)
    body.append(_checksum(body))
    return bytes(body)


def encode_settings_read_request(filler: int = 0) -> bytes:
    """The 128-byte settings read request ``54 00 01`` + filler + checksum (spec 7.2)."""
    body = bytearray(b"\x54\x00\x01") + bytes((filler,)) * 124
    body.append(_checksum(body))
    return bytes(body)


# --------------------------------------------------------------------------------------------
# Columnar range decode (the replay and service hot path)


def _peer_dtype(size: int, id_format: str, range_word: int, fp: int) -> np.dtype:
    """One peer block as a structured dtype; ``range_word`` is the little-endian int32 whose top
    three bytes are the block's int24 range, so ``range_word >> 8`` is the signed int24 (the
    fields may overlap the id byte(s))."""
    return np.dtype(
        {
            "names": ["id", "range_word", "fp", "rx"],
            "formats": [id_format, "<i4", "u1", "u1"],
            "offsets": [1, range_word, fp, fp + 1],
            "itemsize": size,
        }
    )


_NF2_PEER = _peer_dtype(13, "u1", 1, 5)
_NF3_PEER = _peer_dtype(7, "u1", 1, 5)
_NF5_PEER = _peer_dtype(10, "<u4", 4, 8)
_AOA_PEER = _peer_dtype(11, "u1", 1, 7)
_NF2_ID_TIME = struct.Struct("<BI")  # @5: id, system_time_ms
_U32 = struct.Struct("<I")


def _range_block(
    b: bytes, offset: int, n: int, dtype: np.dtype, node_id: int, lt: int, st: int, t_ns: int
) -> RangeBlock | None:
    """The n peer blocks at ``offset`` as a :class:`RangeBlock` (None without peers)."""
    if not n:
        return None
    peers = np.frombuffer(b, dtype, n, offset)
    # (lo + (hi << 16)) / 1000 of the per-peer decoders, on the int24 in one shift
    return RangeBlock(node_id, peers["id"], (peers["range_word"] >> 8) / 1000, lt, st, t_ns, peers)


def _ranges_nf2(b: bytes, host_time_ns: int) -> RangeBlock | None:
    node_id, st = _NF2_ID_TIME.unpack_from(b, 5)
    n = b[118]
    _expect_stride(b, 119, 13, n, 118)
    (lt,) = _U32.unpack_from(b, 102)
    return _range_block(b, 119, n, _NF2_PEER, node_id, lt, st, host_time_ns)


def _ranges_nf3(b: bytes, host_time_ns: int) -> RangeBlock | None:
    _, node_id, lt, st, _, _, n = _NF3_HEAD.unpack_from(b, 4)
    _expect_stride(b, 21, 7, n, 20)
    return _range_block(b, 21, n, _NF3_PEER, node_id, lt, st, host_time_ns)


def _ranges_nf5(b: bytes, host_time_ns: int) -> RangeBlock | None:
    _, node_id, lt, st, _, _, n = _NF5_HEAD.unpack_from(b, 4)
    _expect_stride(b, 24, 10, n, 23)
    return _range_block(b, 24, n, _NF5_PEER, node_id, lt, st, host_time_ns)


def _ranges_aoa(b: bytes, host_time_ns: int) -> RangeBlock | None:
    _, node_id, lt, st, _, _, n = _NF3_HEAD.unpack_from(b, 4)
    _expect_stride(b, 21, 11, n, 20)
    return _range_block(b, 21, n, _AOA_PEER, node_id, lt, st, host_time_ns)


# --------------------------------------------------------------------------------------------
# Kind table


@dataclass(frozen=True, slots=True)
class _Kind:
    name: str
    header: bytes
    cls: type
    fixed_length: int | None  # None: variable length with a u16 total length at bytes 2..3
    fixed_part: int  # bytes before the first block (variable frames)
    block_size: int | None  # None: nested blocks, walked by the decoder
    max_length: int
    decode: Callable[[bytes], Any]
    encode: Callable[[Any], bytes]
    tail: int | None = None  # AnchorFrame0: fixed last byte instead of a checksum
    ranges: Callable[[bytes, int], RangeBlock | None] | None = None  # ranging kinds

    @property
    def key(self) -> int:
        return self.header[0] << 8 | self.header[1]


def _variable(
    name: str,
    header: bytes,
    cls: type,
    fixed: int,
    block: int | None,
    dec: Callable[[bytes], Any],
    enc: Callable[[Any], bytes],
    ranges: Callable[[bytes, int], RangeBlock | None] | None = None,
) -> _Kind:
    max_length = NESTED_MAX_LENGTH if block is None else fixed + 1 + 255 * block
    return _Kind(name, header, cls, None, fixed, block, max_length, dec, enc, ranges=ranges)


_KINDS: tuple[_Kind, ...] = (
    _Kind(
        "anchor_frame0",
        b"\x55\x00",
        AnchorFrame0,
        896,
        0,
        None,
        896,
        _decode_af0,
        _encode_af0,
        tail=0xEE,
    ),
    _Kind("tag_frame0", b"\x55\x01", TagFrame0, 128, 0, None, 128, _decode_tf0, _encode_tf0),
    _variable("node_frame0", b"\x55\x02", NodeFrame0, 11, None, _decode_nf0, _encode_nf0),
    _variable("node_frame1", b"\x55\x03", NodeFrame1, 27, 20, _decode_nf1, _encode_nf1),
    _variable(
        "node_frame2", b"\x55\x04", NodeFrame2, 119, 13, _decode_nf2, _encode_nf2, _ranges_nf2
    ),
    _variable("node_frame3", b"\x55\x05", NodeFrame3, 21, 7, _decode_nf3, _encode_nf3, _ranges_nf3),
    _variable("node_frame4", b"\x55\x06", NodeFrame4, 21, None, _decode_nf4, _encode_nf4),
    _variable(
        "aoa_node_frame0",
        b"\x55\x07",
        AoaNodeFrame0,
        21,
        11,
        _decode_aoa,
        _encode_aoa,
        _ranges_aoa,
    ),
    _variable(
        "node_frame5", b"\x55\x08", NodeFrame5, 24, 10, _decode_nf5, _encode_nf5, _ranges_nf5
    ),
    _variable("node_frame6", b"\x55\x09", NodeFrame6, 14, None, _decode_nf6, _encode_nf6),
    _Kind(
        "setting_frame0", b"\x54\x00", SettingFrame0, 128, 0, None, 128, _decode_sf0, _encode_sf0
    ),
)
_BY_HEADER = {k.header: k for k in _KINDS}
_BY_CLASS = {k.cls: k for k in _KINDS}
_BY_NAME = {k.name: k for k in _KINDS}

#: Every kind this module decodes.
ALL_KINDS: tuple[str, ...] = tuple(k.name for k in _KINDS)
#: Kinds that carry peer-to-peer ranges (spec section 6).
RANGING_KINDS: tuple[str, ...] = ("node_frame2", "node_frame3", "node_frame5", "aoa_node_frame0")
#: What :class:`NLinkReader` accepts by default: every variable-length frame. The fixed-length
#: frames (AnchorFrame0, TagFrame0, SettingFrame0) are checked by a single byte only, so a
#: false header inside noise is accepted with probability 1/256 and swallows up to 896 real
#: bytes; enable them explicitly with ``kinds=`` (see docs/linktrack.md).
DEFAULT_KINDS: tuple[str, ...] = tuple(k.name for k in _KINDS if k.fixed_length is None)


def decode_frame(buf: bytes) -> Frame:
    """Decode exactly one complete frame; raise :class:`NLinkError` naming the bad byte."""
    b = bytes(buf)
    if len(b) < 2:
        raise NLinkError(len(b), f"truncated: {len(b)} bytes, a frame starts with 2 header bytes")
    kind = _BY_HEADER.get(b[:2])
    if kind is None:
        raise NLinkError(0, f"unknown frame header {b[:2].hex(' ')}")
    if kind.fixed_length is not None:
        if len(b) != kind.fixed_length:
            raise NLinkError(
                min(len(b), kind.fixed_length),
                f"{kind.name} is {kind.fixed_length} bytes, got {len(b)}",
            )
    else:
        if len(b) < 4:
            raise NLinkError(len(b), f"truncated {kind.name}: no length field")
        length = b[2] | b[3] << 8
        if not kind.fixed_part + 1 <= length <= kind.max_length:
            raise NLinkError(
                2, f"{kind.name} length {length} outside [{kind.fixed_part + 1}, {kind.max_length}]"
            )
        if length != len(b):
            raise NLinkError(2, f"length field says {length} bytes, got {len(b)}")
        if kind.block_size and (length - kind.fixed_part - 1) % kind.block_size:
            raise NLinkError(
                2,
                f"{kind.name} length {length} is not {kind.fixed_part + 1} + n x {kind.block_size}",
            )
    if kind.tail is not None:
        if b[-1] != kind.tail:
            raise NLinkError(len(b) - 1, f"{kind.name} tail is {b[-1]:#04x}, not {kind.tail:#04x}")
    elif (sum(b) - b[-1]) & 0xFF != b[-1]:
        raise NLinkError(len(b) - 1, f"checksum {b[-1]:#04x} != sum {(sum(b) - b[-1]) & 0xFF:#04x}")
    return kind.decode(b)


def encode_frame(frame: Frame) -> bytes:
    """Encode a frame record to its bytes (length and checksum computed); inverse of decode."""
    kind = _BY_CLASS.get(type(frame))
    if kind is None:
        raise TypeError(f"not a LinkTrack frame record: {type(frame).__name__}")
    try:
        data = kind.encode(frame)
    except (OverflowError, struct.error, TypeError) as exc:  # e.g. a float32 out of range
        raise ValueError(f"{kind.name}: cannot encode {frame!r}: {exc}") from None
    try:  # e.g. a position tuple of two values made a frame of the wrong length
        decode_frame(data)
    except NLinkError as exc:
        raise ValueError(f"{kind.name}: the bytes encoded do not decode: {exc}") from None
    return data


def _peers(
    peers: Sequence[tuple[int, float, float, float]], peer_role: int
) -> list[tuple[int, int, float, float, float]]:
    return [(peer_role, int(p[0]), float(p[1]), float(p[2]), float(p[3])) for p in peers]


def encode_node_frame3(
    local_id: int,
    peers: Sequence[tuple[int, float, float, float]],
    *,
    local_time_ms: int,
    system_time_ms: int,
    voltage_v: float = 5.0,
    role: int = 0,
    peer_role: int = 0,
) -> bytes:
    """A NodeFrame3 from ``(peer_id, range_m, fp_rssi_db, rx_rssi_db)`` tuples (simulator)."""
    return _encode_nf3(
        NodeFrame3(
            role,
            local_id,
            local_time_ms,
            system_time_ms,
            voltage_v,
            tuple(RangePeer(*p) for p in _peers(peers, peer_role)),
        )
    )


def encode_node_frame5(
    local_id: int,
    peers: Sequence[tuple[int, float, float, float]],
    *,
    local_time_ms: int,
    system_time_ms: int,
    voltage_v: float = 5.0,
    role: int = 0,
    peer_role: int = 0,
) -> bytes:
    """A NodeFrame5 (32-bit ids) from ``(peer_id, range_m, fp_rssi_db, rx_rssi_db)`` tuples."""
    return _encode_nf5(
        NodeFrame5(
            role,
            local_id,
            local_time_ms,
            system_time_ms,
            voltage_v,
            tuple(RangePeer(*p) for p in _peers(peers, peer_role)),
        )
    )


def encode_node_frame2(
    local_id: int,
    peers: Sequence[tuple[int, float, float, float]],
    *,
    local_time_ms: int,
    system_time_ms: int,
    voltage_v: float = 5.0,
    role: int = 0,
    peer_role: int = 0,
) -> bytes:
    """A NodeFrame2 with the given ranges and zero pose/IMU; per-block time = system time."""
    return _encode_nf2(
        NodeFrame2(
            role=role,
            id=local_id,
            system_time_ms=system_time_ms,
            local_time_ms=local_time_ms,
            voltage_v=voltage_v,
            peers=tuple(
                NodeFrame2Peer(*p, system_time_ms=system_time_ms) for p in _peers(peers, peer_role)
            ),
        )
    )


# --------------------------------------------------------------------------------------------
# JSON


def _jsonable(value: Any) -> Any:
    if is_dataclass(value):
        return {f.name: _jsonable(getattr(value, f.name)) for f in fields(value)}
    if hasattr(value, "_fields"):
        return {name: _jsonable(v) for name, v in zip(value._fields, value, strict=True)}
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None  # NaN/inf in an IMU float: JSON has no literal for them
    return value


def frame_to_json(frame: Frame) -> dict[str, Any]:
    """The ``relpose decode --jsonl`` object of a frame: ``kind`` then every field.

    Reserved bytes and NodeFrame0/6 data appear as hex strings, non-finite floats as null;
    ranging frames list their peers under ``peers`` with ``role, id, range_m, fp_rssi_db,
    rx_rssi_db``.
    """
    return {"kind": frame.kind, **_jsonable(frame)}


# --------------------------------------------------------------------------------------------
# Streaming reader (spec 2.3)

_RANGING_CLASSES = frozenset(_BY_NAME[n].cls for n in RANGING_KINDS)


class NLinkReader:
    """Streaming LinkTrack decoder for one serial port (a :class:`drivers.base.StreamDecoder`).

    Follows spec 2.3: header scan with ``bytes.find``; per-kind plausibility of the length
    field (at least fixed part + 1, at most fixed part + 1 + 255 x block, a whole number of
    blocks; nested kinds capped at 4096); checksum (or AnchorFrame0 tail); count-byte or
    nested-walk consistency. A rejected candidate discards only its first byte, so scanning
    resumes at the next byte. A candidate that has not fully arrived is kept while later
    candidates are still checked: a later complete, valid frame proves the earlier candidate
    false (frames do not overlap), so noise that looks like a long header never delays real
    frames, with one exception: a frame that lies inside a user-data field of an open
    NodeFrame0 or NodeFrame6 candidate (one robot's data may carry another NLink frame) is
    held until that candidate is settled, so that however the reads split the stream the data
    frame is neither lost nor its payload taken for a frame (:func:`_may_hold`). The kept tail
    is always shorter than the longest accepted frame plus the frames held behind it.

    Port layers detect "bytes but no frames" by watching :attr:`bytes_total` and
    :attr:`frames_total` (both cheap attributes; see ``NO_FRAME_HINT``).
    """

    driver = "linktrack"

    def __init__(self, kinds: Iterable[str] | None = None) -> None:
        names = DEFAULT_KINDS if kinds is None else tuple(kinds)
        unknown = [n for n in names if n not in _BY_NAME]
        if unknown or not names:
            raise ValueError(
                f"unknown LinkTrack frame kind(s) {unknown} (known: {', '.join(ALL_KINDS)})"
            )
        self.kinds: tuple[str, ...] = tuple(dict.fromkeys(names))
        self._by_key = {_BY_NAME[n].key: _BY_NAME[n] for n in self.kinds}
        self._heads = sorted({_BY_NAME[n].header[0] for n in self.kinds})
        self._buf = bytearray()
        self._pending: list[int] = []  # buffer offsets of candidates that are not complete yet
        self._deferred: int | None = None  # a valid frame behind an open candidate, this feed
        # (end offset in the buffer, host time) of each read whose bytes are still buffered:
        # a frame is stamped with the read that completed it, even if it was held
        self._arrivals: list[tuple[int, int]] = []
        # id of a frame the last feed() returned -> the read time it came with, if earlier
        self._held_ns: dict[int, int] = {}
        self._scan = 0  # every offset below this has been examined
        self._new_stream = False  # a reconnect: settle and drop the old stream's bytes first
        self.bytes_total = 0
        self.frames_total = 0
        self._frame_bytes = 0
        self._checksum_failures = 0
        self._implausible_lengths = 0
        self._length_mismatches = 0
        self._by_kind = dict.fromkeys(self.kinds, 0)

    # -- StreamDecoder ------------------------------------------------------------------------

    def feed(self, chunk: bytes, host_time_ns: int) -> list[Frame]:
        """Consume a chunk of any size; return the frames it completed, in stream order.

        A frame held behind an open data-frame candidate keeps the time of the read that
        brought its last byte: :meth:`measurements` stamps its ranges with it, whatever time
        it is given (as :meth:`feed_ranges` does)."""
        self._held_ns = {}
        return self._feed(chunk, host_time_ns, False)

    def feed_ranges(self, chunk: bytes, host_time_ns: int) -> list[RangeBlock]:
        """Consume a chunk like :meth:`feed`; return the range blocks of the ranging frames it
        completed, in stream order (the columnar form of :meth:`measurements`).

        Every frame is scanned, verified and counted exactly as by :meth:`feed` (the counters
        do not depend on which of the two is called); no frame record is built for ranging
        frames, and frames without ranges (other kinds, no peers) give no block.
        """
        return self._feed(chunk, host_time_ns, True)

    def finish(self, host_time_ns: int) -> list[Frame]:
        """The end of the stream (a replay's last chunk, a port closed for good): emit the
        frames still held behind an open data-frame candidate, which can no longer complete.
        The decoder stays usable."""
        self._held_ns = {}
        return self._feed(b"", host_time_ns, False, final=True)

    def finish_ranges(self, host_time_ns: int) -> list[RangeBlock]:
        """:meth:`finish` as :meth:`feed_ranges` returns frames."""
        return self._feed(b"", host_time_ns, True, final=True)

    def mark_discontinuity(self, reason: str = "marked") -> None:
        """A new stream follows (call after a reconnect): the next feed first releases the
        frames held behind an open candidate, as :meth:`finish` does, and drops the bytes the
        old stream left unfinished (``bytes_discarded``), so that they cannot join the new
        stream's first bytes into a frame."""
        self._new_stream = True

    def _feed(
        self, chunk: bytes, host_time_ns: int, ranges: bool, final: bool = False
    ) -> list[Any]:
        if self._new_stream:
            self._new_stream = False
            held = self._feed(b"", host_time_ns, ranges, final=True)
            self._buf.clear()
            self._pending, self._arrivals, self._scan, self._deferred = [], [], 0, None
            return held + self._feed(chunk, host_time_ns, ranges, final)
        self.bytes_total += len(chunk)
        out: list[Any] = []
        pending: list[int] = []
        done = 0  # offsets below this lie in an emitted frame
        start = 0  # the first offset the scan below examines
        buf = self._buf
        if not buf and len(chunk) >= 4:
            # The usual chunk: exactly one frame, nothing buffered. Its candidate at offset 0
            # is tried in place, as the scan below would try it first.
            size = len(chunk)
            kind = self._by_key.get(chunk[0] << 8 | chunk[1])
            if kind is not None and size == (kind.fixed_length or chunk[2] | chunk[3] << 8):
                if self._candidate(chunk, 0, size, out, pending, 0, host_time_ns, ranges):
                    return out  # the whole chunk was the frame
                start = 1  # rejected (and counted): resume at the next byte
        buf += chunk
        size = len(buf)
        if chunk:
            self._arrivals.append((size, host_time_ns))
        for c in self._pending:
            if c >= done and self._deferred is None:
                done = self._candidate(
                    buf, c, size, out, pending, done, host_time_ns, ranges, final
                )
        heads = self._heads
        pos = max(self._scan, done, start)
        if self._deferred is not None:
            pass  # an open candidate comes first: scan on once it is settled
        elif len(heads) == 1:
            head = heads[0]
            find = buf.find
            while True:
                c = find(head, pos)
                if c < 0:
                    break
                done = self._candidate(
                    buf, c, size, out, pending, done, host_time_ns, ranges, final
                )
                if self._deferred is not None:
                    break
                pos = max(c + 1, done)
        else:
            nxt = {h: -2 for h in heads}
            while True:
                c = -1
                for h in heads:
                    f = nxt[h]
                    if f != -1 and f < pos:
                        f = nxt[h] = buf.find(h, pos)
                    if f >= 0 and (c < 0 or f < c):
                        c = f
                if c < 0:
                    break
                done = self._candidate(
                    buf, c, size, out, pending, done, host_time_ns, ranges, final
                )
                if self._deferred is not None:
                    break
                pos = max(c + 1, done)
        keep = pending[0] if pending else size
        if keep:
            del buf[:keep]
        self._arrivals = [(end - keep, t) for end, t in self._arrivals if end > keep]
        self._pending = [p - keep for p in pending]
        if self._deferred is not None:  # examine the waiting frame again next time
            self._scan = self._deferred - keep
            self._deferred = None
        else:
            self._scan = size - keep
        return out

    def _candidate(
        self,
        buf: bytes | bytearray,
        c: int,
        size: int,
        out: list[Any],
        pending: list[int],
        done: int,
        host_time_ns: int,
        ranges: bool,
        final: bool = False,
    ) -> int:
        """Try the candidate at ``c``; return the new end of the last emitted frame.

        A verified frame is appended to ``out`` as its record, or with ``ranges`` as its
        :class:`RangeBlock` (ranging frames with peers only).
        """
        if c + 1 >= size:
            pending.append(c)
            return done
        kind = self._by_key.get(buf[c] << 8 | buf[c + 1])
        if kind is None:
            return done
        length = kind.fixed_length
        if length is None:
            if c + 4 > size:
                pending.append(c)
                return done
            length = buf[c + 2] | buf[c + 3] << 8
            if (
                length <= kind.fixed_part
                or length > kind.max_length
                or (kind.block_size and (length - kind.fixed_part - 1) % kind.block_size)
            ):
                self._implausible_lengths += 1
                return done
        if c + length > size:
            pending.append(c)
            return done
        frame_bytes = bytes(buf[c : c + length])
        last = frame_bytes[-1]
        if kind.tail is not None:
            if last != kind.tail:
                self._checksum_failures += 1
                return done
        elif (sum(frame_bytes) - last) & 0xFF != last:
            self._checksum_failures += 1
            return done
        if pending and not final and any(_may_hold(buf, p, c, c + length, size) for p in pending):
            self._deferred = c  # it may be data of an earlier open candidate: settle that first
            return done
        try:
            if not ranges:
                frame = kind.decode(frame_bytes)
                out.append(frame)
                arrival = self._arrival_ns(c + length, host_time_ns)
                if arrival != host_time_ns:  # held: it came with an earlier read
                    self._held_ns[id(frame)] = arrival
            elif kind.ranges is None:
                kind.decode(frame_bytes)  # verified like any frame, nothing to keep
            else:
                block = kind.ranges(frame_bytes, self._arrival_ns(c + length, host_time_ns))
                if block is not None:
                    out.append(block)
        except NLinkError:
            self._length_mismatches += 1
            return done
        pending.clear()  # any other open candidate would overlap this frame: it was false
        self.frames_total += 1
        self._frame_bytes += length
        self._by_kind[kind.name] += 1
        return c + length

    def _arrival_ns(self, end: int, default_ns: int) -> int:
        """Host time of the read that brought buffer byte ``end - 1`` (``default_ns`` for a
        frame read in place)."""
        for stop, t in self._arrivals:
            if stop >= end:
                return t
        return default_ns

    def item_time_ns(self, item: Frame, host_time_ns: int) -> int:
        """The read time of a frame the last :meth:`feed` returned: ``host_time_ns`` (that
        feed's), or for a frame it held, the earlier read's."""
        return self._held_ns.get(id(item), host_time_ns)

    def measurements(self, item: Frame, host_time_ns: int) -> list[RangeSample]:
        """Directed range samples (local node -> peer) of a ranging frame; [] for others,
        stamped ``host_time_ns``, or for a frame the last :meth:`feed` held, the time of the
        read that brought it."""
        if type(item) not in _RANGING_CLASSES:
            return []
        host_time_ns = self.item_time_ns(item, host_time_ns)
        local, lt, st = item.id, item.local_time_ms, item.system_time_ms
        return [
            RangeSample(local, p.id, p.range_m, p.fp_rssi_db, p.rx_rssi_db, lt, st, host_time_ns)
            for p in item.peers
        ]

    def to_json(self, item: Frame) -> dict[str, Any]:
        """The JSON object of one frame (see :func:`frame_to_json`)."""
        return frame_to_json(item)

    def counters(self) -> dict[str, int]:
        """Frames by kind, checksum failures, implausible lengths, bytes total/discarded."""
        buffered = len(self._buf)
        out = {
            "bytes_total": self.bytes_total,
            "bytes_in_frames": self._frame_bytes,
            "bytes_discarded": self.bytes_total - self._frame_bytes - buffered,
            "bytes_buffered": buffered,
            "frames_total": self.frames_total,
            "checksum_failures": self._checksum_failures,
            "implausible_lengths": self._implausible_lengths,
            "length_mismatches": self._length_mismatches,
        }
        out.update({f"frames_{k}": v for k, v in self._by_kind.items()})
        return out
