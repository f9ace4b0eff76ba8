"""Property tests of the LinkTrack codec and streaming reader (hypothesis)."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.linktrack import (
    ALL_KINDS,
    AnchorFrame0,
    AnchorSlot,
    AoaNodeFrame0,
    AoaPeer,
    NLinkError,
    NLinkReader,
    NodeData,
    NodeFrame0,
    NodeFrame1,
    NodeFrame1Node,
    NodeFrame2,
    NodeFrame2Peer,
    NodeFrame3,
    NodeFrame4,
    NodeFrame4Anchor,
    NodeFrame4Tag,
    NodeFrame5,
    NodeFrame6,
    RangePeer,
    SettingFrame0,
    TagFrame0,
    decode_frame,
    encode_frame,
    encode_node_frame3,
)
from tests.test_linktrack_vectors import AF0, NF3_DR, VECTORS

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

u8 = st.integers(0, 0xFF)
u32 = st.integers(0, 0xFFFF_FFFF)
int24_m = st.integers(-(1 << 23), (1 << 23) - 1).map(lambda r: r / 1000)
int24_vel = st.integers(-(1 << 23), (1 << 23) - 1).map(lambda r: r / 10000)
rssi = u8.map(lambda r: r / -2)
volts = st.integers(0, 0xFFFF).map(lambda r: r / 1000)
deg = st.integers(-32768, 32767).map(lambda r: r / 100)
eop = u8.map(lambda r: r / 100)
f32 = st.floats(width=32, allow_nan=False)
cm16 = st.integers(0, 0xFFFF).map(lambda r: r / 100)


def res(n: int) -> st.SearchStrategy[bytes]:
    return st.binary(min_size=n, max_size=n)


def triple(s: st.SearchStrategy) -> st.SearchStrategy[tuple]:
    return st.tuples(s, s, s)


range_peer = st.builds(RangePeer, u8, u8, int24_m, rssi, rssi)
range_peer32 = st.builds(RangePeer, u8, u32, int24_m, rssi, rssi)
peers_kw = {"max_size": 14}

node_frame3 = st.builds(
    NodeFrame3, u8, u8, u32, u32, volts, st.lists(range_peer, **peers_kw).map(tuple), res(4)
)
node_frame5 = st.builds(
    NodeFrame5, u8, u32, u32, u32, volts, st.lists(range_peer32, **peers_kw).map(tuple), res(4)
)
node_frame2 = st.builds(
    NodeFrame2,
    u8,
    u8,
    u32,
    u32,
    volts,
    triple(eop),
    triple(int24_m),
    triple(int24_vel),
    triple(f32),
    triple(f32),
    triple(deg),
    st.tuples(f32, f32, f32, f32),
    st.lists(st.builds(NodeFrame2Peer, u8, u8, int24_m, rssi, rssi, u32, res(2)), **peers_kw).map(
        tuple
    ),
    res(9),
    res(12),
    res(4),
    res(10),
)
aoa_frame = st.builds(
    AoaNodeFrame0,
    u8,
    u8,
    u32,
    u32,
    volts,
    st.lists(st.builds(AoaPeer, u8, u8, int24_m, deg, rssi, rssi, res(2)), **peers_kw).map(tuple),
    res(4),
)
node_data = st.builds(NodeData, u8, u8, st.binary(max_size=40))
node_data32 = st.builds(NodeData, u8, u32, st.binary(max_size=40))
node_frame0 = st.builds(NodeFrame0, u8, u8, st.lists(node_data, max_size=6).map(tuple), res(4))
node_frame6 = st.builds(NodeFrame6, u8, u32, st.lists(node_data32, max_size=6).map(tuple), res(4))
node_frame1 = st.builds(
    NodeFrame1,
    u8,
    u8,
    u32,
    u32,
    volts,
    st.lists(st.builds(NodeFrame1Node, u8, u8, triple(int24_m), res(9)), max_size=8).map(tuple),
    res(10),
)
nf4_tag = st.builds(
    NodeFrame4Tag,
    u8,
    u8.map(lambda r: r / 20),
    st.lists(st.builds(NodeFrame4Anchor, u8, int24_m), max_size=6).map(tuple),
    res(2),
)
node_frame4 = st.builds(
    NodeFrame4, u8, u8, u32, u32, volts, st.lists(nf4_tag, max_size=5).map(tuple), res(4)
)
tag_frame0 = st.builds(
    TagFrame0,
    u8,
    u8,
    u32,
    u32,
    volts,
    triple(int24_m),
    triple(int24_vel),
    st.tuples(*[int24_m] * 8),
    triple(f32),
    triple(f32),
    triple(deg),
    st.tuples(f32, f32, f32, f32),
    triple(eop),
    res(12),
    res(4),
    res(1),
    res(5),
)
anchor_slot = st.builds(
    AnchorSlot,
    u8,
    u8,
    triple(int24_m),
    st.tuples(*[st.integers(0, 0xFFFF).map(lambda r: r / 100)] * 8),
)
anchor_frame0 = st.builds(
    AnchorFrame0,
    u8,
    u8,
    u32,
    u32,
    volts,
    st.lists(anchor_slot, min_size=30, max_size=30).map(tuple),
    res(67),
    res(4),
)
setting_frame0 = st.builds(
    SettingFrame0,
    u8,
    u8,
    u8,
    u8,
    st.lists(triple(int24_m), min_size=10, max_size=10).map(tuple),
    res(5),
    res(26),
)

variable_frame = st.one_of(
    node_frame0, node_frame1, node_frame2, node_frame3, node_frame4, aoa_frame, node_frame5,
    node_frame6,
)  # fmt: skip
any_frame = st.one_of(variable_frame, tag_frame0, anchor_frame0, setting_frame0)
ranging_frame = st.one_of(node_frame2, node_frame3, node_frame5, aoa_frame)

# Bytes rich in header-like values, so the reader's candidate paths get exercised.
noisy_byte = st.one_of(u8, st.sampled_from([0x55, 0x54, 0x00, 0x02, 0x04, 0x05, 0x08, 0xEE]))
noise = st.lists(noisy_byte, max_size=80).map(bytes)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = [0, *sorted(c % (len(data) + 1) for c in cuts), len(data)]
    return [data[a:b] for a, b in itertools.pairwise(points)]


def feed_all(reader: NLinkReader, chunks: list[bytes]) -> list:
    """Every chunk, then the end of the stream."""
    out = []
    for k, chunk in enumerate(chunks):
        out += reader.feed(chunk, k)
    return out + reader.finish(len(chunks))


def check_counters(reader: NLinkReader, total: int) -> None:
    c = reader.counters()
    assert c["bytes_total"] == total
    assert c["bytes_in_frames"] + c["bytes_discarded"] + c["bytes_buffered"] == total
    assert c["bytes_discarded"] >= 0
    assert c["bytes_buffered"] < 28 + 20 * 255  # below the longest frame (NodeFrame1)
    assert c["frames_total"] == sum(v for k, v in c.items() if k.startswith("frames_")) / 2


@SETTINGS
@given(frame=any_frame)
def test_encode_decode_round_trip(frame) -> None:
    data = encode_frame(frame)
    assert decode_frame(data) == frame
    assert encode_frame(decode_frame(data)) == data


@SETTINGS
@given(
    data=st.lists(st.one_of(u8, noisy_byte), max_size=3000).map(bytes),
    cuts=st.lists(st.integers(0, 4000), max_size=30),
    all_kinds=st.booleans(),
)
def test_random_bytes_never_raise(data: bytes, cuts: list[int], all_kinds: bool) -> None:
    reader = NLinkReader(kinds=ALL_KINDS if all_kinds else None)
    feed_all(reader, chunked(data, cuts))
    check_counters(reader, len(data))


@SETTINGS
@given(
    frames=st.lists(variable_frame, min_size=1, max_size=6),
    gaps=st.lists(noise, min_size=7, max_size=7),
    cuts=st.lists(st.integers(0, 20000), max_size=20),
)
def test_frames_in_garbage_are_all_recovered(frames, gaps, cuts) -> None:
    parts = []
    for k, frame in enumerate(frames):
        parts += [gaps[k], encode_frame(frame)]
    stream = b"".join([*parts, gaps[-1]])
    reader = NLinkReader()
    assert feed_all(reader, chunked(stream, cuts)) == frames
    check_counters(reader, len(stream))


@SETTINGS
@given(frames=st.lists(any_frame, min_size=1, max_size=3))
def test_fixed_length_kinds_are_recovered_when_enabled(frames) -> None:
    # In one chunk. Split at random points, a one-byte-checked kind inside a frame that is
    # still incomplete can verify by chance (1/256) and be taken for a frame: the reason these
    # kinds are off by default (docs/linktrack.md); hypothesis found such a case.
    stream = b"\x00\x55".join(encode_frame(f) for f in frames)
    reader = NLinkReader(kinds=ALL_KINDS)
    assert feed_all(reader, [stream]) == frames


@SETTINGS
@given(frame=ranging_frame, cuts=st.lists(st.integers(0, 5000), max_size=10))
def test_measurements_carry_every_peer(frame, cuts) -> None:
    reader = NLinkReader()
    (got,) = feed_all(reader, chunked(encode_frame(frame), cuts))
    samples = reader.measurements(got, 42)
    assert [(s.peer_node_id, s.range_m, s.fp_rssi_db, s.rx_rssi_db) for s in samples] == [
        (p.id, p.range_m, p.fp_rssi_db, p.rx_rssi_db) for p in frame.peers
    ]
    assert all(s.local_node_id == frame.id and s.host_time_ns == 42 for s in samples)
    assert all(s.local_time_ms == frame.local_time_ms for s in samples)


CHECKSUMMED = sorted(n for n in VECTORS if n != "AF0")


@SETTINGS
@given(
    name=st.sampled_from(CHECKSUMMED),
    where=st.integers(0, 10_000),
    xor=st.integers(1, 255),
    before=noise,
    follower=variable_frame,
)
def test_any_single_flipped_byte_is_rejected(name, where, xor, before, follower) -> None:
    """Every byte of a checksummed frame is covered by the sum, the length and the count check.

    A flip of a payload byte or of the checksum breaks the sum; a flip of a length byte makes
    L disagree with the count (or with the end of the nested walk); a flip of the mark leaves
    the sum over the same span wrong. So no flip yields a frame at that offset.
    """
    original = VECTORS[name]
    i = where % len(original)
    flipped = bytearray(original)
    flipped[i] ^= xor
    with pytest.raises(NLinkError):
        decode_frame(bytes(flipped))
    reader = NLinkReader()
    good = encode_frame(follower)
    # (noise like "55 02" may open a NodeFrame0 candidate that holds the follower: finish())
    assert reader.feed(before + bytes(flipped) + good, 0) + reader.finish(0) == [follower]


def test_anchor_frame0_payload_flips_are_not_detectable() -> None:
    """AnchorFrame0 has no checksum (spec 2.2): only header and 0xEE tail are checked."""
    flipped = bytearray(AF0)
    flipped[100] ^= 0x01
    assert decode_frame(bytes(flipped)) != decode_frame(AF0)


def test_fixed_length_kinds_are_off_by_default_because_one_byte_checks_are_weak() -> None:
    """A NodeFrame3 whose mark is hit into 0x01 reads as a 128-byte TagFrame0 candidate.

    Its checksum is one byte, so one filler byte makes it pass: with TagFrame0 enabled the
    reader emits a bogus frame and swallows the bytes after it. The default kinds do not.
    """
    bogus = bytearray(NF3_DR)
    bogus[1] = 0x01
    bogus += bytes(127 - len(bogus))
    bogus.append(sum(bogus) & 0xFF)
    stream = bytes(bogus) + NF3_DR
    assert [f.kind for f in NLinkReader(kinds=ALL_KINDS).feed(stream, 0)] == [
        "tag_frame0",
        "node_frame3",
    ]
    assert NLinkReader().feed(stream, 0) == [decode_frame(NF3_DR)]


def test_length_cap_rejects_at_once_and_does_not_stall() -> None:
    # NodeFrame3 can be at most 22 + 7 x 255 = 1807 bytes; a false header claiming more, or a
    # length that is no whole number of blocks, is rejected before any body byte arrives.
    reader = NLinkReader()
    too_long = b"\x55\x05" + (1808 + 6).to_bytes(2, "little")
    not_blocks = b"\x55\x05" + (22 + 7 * 3 + 1).to_bytes(2, "little")
    nested = b"\x55\x02" + (4097).to_bytes(2, "little")
    assert reader.feed(too_long + not_blocks + nested + NF3_DR, 0) == [decode_frame(NF3_DR)]
    c = reader.counters()
    assert c["implausible_lengths"] == 3 and c["bytes_buffered"] == 0


def test_incomplete_false_header_does_not_delay_later_frames() -> None:
    # A plausible false NodeFrame2 header (L = 120 + 13 x 200) waits for 2720 bytes; the valid
    # frame after it is emitted at once, and the buffer holds less than one maximum frame.
    reader = NLinkReader()
    false_header = b"\x55\x04" + (120 + 13 * 200).to_bytes(2, "little")
    assert reader.feed(false_header + NF3_DR, 0) == [decode_frame(NF3_DR)]
    assert reader.counters()["bytes_buffered"] == 0
    assert reader.feed(false_header + bytes(50), 0) == []
    assert reader.counters()["bytes_buffered"] == 54
    assert reader.feed(NF3_DR, 0) == [decode_frame(NF3_DR)]


def test_a_frame_in_an_open_data_frame_waits_for_it_and_is_emitted_if_it_was_false() -> None:
    # A false NodeFrame0 header whose first data block claims 60 bytes: the valid NodeFrame3
    # inside that block's span is held until the false frame fails its checksum, then
    # emitted; nothing is lost.
    reader = NLinkReader()
    head = b"\x55\x02" + (11 + 4 + 60 + 1).to_bytes(2, "little") + bytes(6) + b"\x01"
    block = b"\x00\x01" + (60).to_bytes(2, "little")
    assert reader.feed(head + block + NF3_DR, 0) == []
    filler = bytes(76 - len(head + block + NF3_DR) - 1)
    assert reader.feed(filler, 0) == []  # one byte short of the false frame
    assert reader.feed(b"\x01", 0) == [decode_frame(NF3_DR)]
    assert reader.counters()["checksum_failures"] == 1
    # fed for its ranges, the held frame keeps the time of the read that brought it
    ranging = NLinkReader()
    assert ranging.feed_ranges(head + block + NF3_DR, 1) == []
    assert ranging.feed_ranges(filler, 2) == []
    (held,) = ranging.feed_ranges(b"\x01", 3)
    assert held.host_time_ns == 1 and held.local_node_id == decode_frame(NF3_DR).id
    # and fed as frames, its measurements too (the fleet member and the calibration sessions
    # take this path; they used to stamp the ranges with the later read's time)
    frames = NLinkReader()
    assert frames.feed(head + block + NF3_DR, 1) == [] and frames.feed(filler, 2) == []
    (frame,) = frames.feed(b"\x01", 3)
    samples = frames.measurements(frame, 3)
    assert samples and {r.host_time_ns for r in samples} == {1}
    (again,) = frames.feed(NF3_DR, 4)  # read in place: the time it is given
    assert {r.host_time_ns for r in frames.measurements(again, 4)} == {4}


def test_a_frame_in_a_data_frames_payload_is_never_taken_for_a_frame() -> None:
    # A NodeFrame0 whose user data carries a complete NodeFrame3: read whole or split at any
    # byte, it is one NodeFrame0 and no range (the inner frame is data).
    inner = encode_node_frame3(7, [(1, 2.5, -80.0, -78.0)], local_time_ms=1, system_time_ms=2)
    outer = encode_frame(NodeFrame0(0, 3, (NodeData(0, 9, inner + bytes(range(40))),)))
    for cut in range(len(outer) + 1):
        reader = NLinkReader()
        frames = reader.feed(outer[:cut], 0) + reader.feed(outer[cut:], 0)
        assert [f.kind for f in frames] == ["node_frame0"], cut
        ranging = NLinkReader()
        blocks = ranging.feed_ranges(outer[:cut], 0) + ranging.feed_ranges(outer[cut:], 0)
        assert blocks == [] and ranging.frames_total == 1, cut


def test_no_frame_progress_is_visible_from_two_counters() -> None:
    reader = NLinkReader()
    reader.feed(bytes(range(256)) * 4, 0)  # e.g. a wrong baud rate
    assert reader.bytes_total == 1024 and reader.frames_total == 0
    reader.feed(NF3_DR, 0)
    assert reader.frames_total == 1


# header, fixed part (offset of the first block), block size, offset of the count byte
STRIDED = {
    "node_frame1": (b"\x55\x03", 27, 20, 26),
    "node_frame2": (b"\x55\x04", 119, 13, 118),
    "node_frame3": (b"\x55\x05", 21, 7, 20),
    "aoa_node_frame0": (b"\x55\x07", 21, 11, 20),
    "node_frame5": (b"\x55\x08", 24, 10, 23),
}


def has_nan(value: object) -> bool:
    if isinstance(value, float):
        return value != value
    if isinstance(value, tuple):
        return any(has_nan(v) for v in value)
    if hasattr(value, "__dataclass_fields__"):
        return any(has_nan(getattr(value, name)) for name in value.__dataclass_fields__)
    return False


@SETTINGS
@given(kind=st.sampled_from(sorted(STRIDED)), n=st.integers(0, 20), body=st.binary(min_size=400))
def test_every_valid_strided_frame_round_trips_exactly(kind, n, body) -> None:
    """Reserved bytes and raw fields survive: bytes -> record -> the same bytes."""
    header, fixed, block, count_at = STRIDED[kind]
    length = fixed + 1 + n * block
    frame = bytearray((body * (length // len(body) + 1))[: length - 1])
    frame[0:2] = header
    frame[2:4] = length.to_bytes(2, "little")
    frame[count_at] = n
    frame.append(sum(frame) & 0xFF)
    record = decode_frame(bytes(frame))
    assert record.kind == kind
    if not has_nan(record):  # a signalling NaN in a float field comes back quieted
        assert encode_frame(record) == bytes(frame)


@SETTINGS
@given(size=st.sampled_from([128, 896]), body=st.binary(min_size=896, max_size=896))
def test_every_valid_fixed_length_frame_round_trips_exactly(size, body) -> None:
    frame = bytearray(body[:size])
    if size == 896:
        frame[0:2], frame[-1] = b"\x55\x00", 0xEE
    else:
        frame[0:2] = b"\x55\x01"
        frame[-1] = sum(frame[:-1]) & 0xFF
    record = decode_frame(bytes(frame))
    if not has_nan(record):
        assert encode_frame(record) == bytes(frame)
    frame[0:2] = b"\x54\x00"
    frame = frame[:128]
    frame[-1] = sum(frame[:-1]) & 0xFF
    assert encode_frame(decode_frame(bytes(frame))) == bytes(frame)


@SETTINGS
@given(
    parts=st.lists(st.one_of(noise, variable_frame.map(encode_frame)), max_size=12),
    cuts=st.lists(st.integers(0, 20000), max_size=40),
)
def test_output_does_not_depend_on_chunking(parts, cuts) -> None:
    stream = b"".join(parts)
    whole = NLinkReader().feed(stream, 0)
    assert feed_all(NLinkReader(), chunked(stream, cuts)) == whole
    assert feed_all(NLinkReader(), [stream[i : i + 1] for i in range(len(stream))]) == whole


def test_a_reconnect_drops_the_old_streams_unfinished_frame():
    """Unplugged mid-frame: after mark_discontinuity the new stream decodes as it would on
    a fresh reader, and the old stream's bytes are dropped (counted), not kept waiting for
    the length their header claimed (which the new bytes could complete into a frame)."""
    frames = [
        encode_node_frame3(
            1, [(2, 1.5 + 0.01 * k, -80.0, -78.0)], local_time_ms=k, system_time_ms=k
        )
        for k in range(3)
    ]
    reader = NLinkReader()
    assert len(reader.feed(frames[0], 1)) == 1
    reader.feed(frames[1][:9], 2)
    reader.mark_discontinuity("reconnect")
    got = reader.feed(frames[2], 3)
    assert got == NLinkReader().feed(frames[2], 3)
    counters = reader.counters()
    assert counters["bytes_buffered"] == 0 and counters["bytes_discarded"] == 9
