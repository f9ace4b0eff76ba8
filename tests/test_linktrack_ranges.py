"""The columnar range path of the LinkTrack reader (NLinkReader.feed_ranges) against the record
path (feed + measurements): same rows, same counters, whatever the chunking."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from drivers.linktrack import (
    NLinkReader,
    NodeFrame3,
    NodeFrame5,
    RangeBlock,
    RangePeer,
    encode_frame,
    encode_node_frame2,
    encode_node_frame3,
)
from drivers.records import RangeSample
from tests.test_linktrack_stream import SETTINGS, chunked, noise, ranging_frame, variable_frame


def record_path(chunks: list[bytes]) -> tuple[list[RangeSample], dict[str, int]]:
    reader = NLinkReader()
    out = []
    for k, chunk in enumerate(chunks):
        for frame in reader.feed(chunk, k):
            out += reader.measurements(frame, k)
    return out, reader.counters()


def block_path(chunks: list[bytes]) -> tuple[list[RangeBlock], dict[str, int]]:
    reader = NLinkReader()
    out = []
    for k, chunk in enumerate(chunks):
        out += reader.feed_ranges(chunk, k)
    return out, reader.counters()


def exact_rows(blocks: list[RangeBlock]) -> list[tuple]:
    """Every field of every row, floats by their bits."""
    samples = []
    for b in blocks:
        for m, s in enumerate(b.samples()):
            assert s.range_m == float(b.range_m[m])
            samples.append(s)
    return exact_samples(samples)


def exact_samples(samples: list[RangeSample]) -> list[tuple]:
    """Every field of every sample, floats by their bits."""
    return [
        (
            s.local_node_id,
            s.peer_node_id,
            np.float64(s.range_m).tobytes(),
            s.fp_rssi_db,
            s.rx_rssi_db,
            s.local_time_ms,
            s.system_time_ms,
            s.host_time_ns,
        )
        for s in samples
    ]


@SETTINGS
@given(
    parts=st.lists(st.one_of(noise, variable_frame.map(encode_frame)), max_size=12),
    cuts=st.lists(st.integers(0, 20000), max_size=40),
)
def test_blocks_equal_the_record_path_for_any_stream_and_chunking(parts, cuts) -> None:
    stream = b"".join(parts)
    chunks = chunked(stream, cuts)
    samples, record_counters = record_path(chunks)
    blocks, block_counters = block_path(chunks)
    assert exact_rows(blocks) == exact_samples(samples)
    assert block_counters == record_counters
    # one chunk or single bytes: the same rows (host times differ only by chunk index)
    whole, _ = block_path([stream])
    assert [r[:7] for r in exact_rows(whole)] == [r[:7] for r in exact_samples(samples)]


@SETTINGS
@given(frame=ranging_frame)
def test_block_columns_match_the_frame_record(frame) -> None:
    reader = NLinkReader()
    blocks = reader.feed_ranges(encode_frame(frame), 7)
    if not frame.peers:
        assert blocks == [] and reader.frames_total == 1
        return
    (block,) = blocks
    assert block.local_node_id == frame.id and block.host_time_ns == 7
    assert block.local_time_ms == frame.local_time_ms
    assert block.system_time_ms == frame.system_time_ms
    assert block.peer_node_id.tolist() == [p.id for p in frame.peers]
    assert block.range_m.dtype == np.float64
    assert block.range_m.tolist() == [p.range_m for p in frame.peers]
    assert block.fp_rssi_db.tolist() == [p.fp_rssi_db for p in frame.peers]
    assert block.rx_rssi_db.tolist() == [p.rx_rssi_db for p in frame.peers]
    assert not block.peer_node_id.flags.writeable  # a view of the frame's bytes


def test_negative_and_extreme_int24_ranges_and_u32_ids() -> None:
    peers = (
        RangePeer(0, 0xFFFF_FFFF, -8388.608, -127.5, 0.0),
        RangePeer(1, 70000, 8388.607, -0.5, -64.0),
        RangePeer(2, 3, -0.001, -1.0, -1.5),
    )
    frame = NodeFrame5(0, 0x1234_5678, 11, 22, 5.0, peers)
    (block,) = NLinkReader().feed_ranges(encode_frame(frame), 0)
    assert block.local_node_id == 0x1234_5678
    assert block.peer_node_id.tolist() == [0xFFFF_FFFF, 70000, 3]
    assert block.range_m.tolist() == [-8388.608, 8388.607, -0.001]
    small = NodeFrame3(0, 9, 1, 2, 5.0, (RangePeer(0, 200, -0.001, -10.0, -11.0),))
    (block,) = NLinkReader().feed_ranges(encode_frame(small), 0)
    assert block.range_m.tolist() == [-0.001] and block.peer_node_id.tolist() == [200]


def test_corrupt_frames_are_counted_and_skipped_in_both_paths() -> None:
    good = encode_node_frame3(1, [(2, 1.5, -80.0, -78.0)], local_time_ms=5, system_time_ms=6)
    nf2 = encode_node_frame2(4, [(5, 2.25, -81.0, -79.5)], local_time_ms=5, system_time_ms=6)
    bad_sum = bytearray(good)
    bad_sum[8] ^= 0x10  # payload byte: checksum failure
    bad_count = bytearray(good)
    bad_count[20] = 3  # count byte says 3 peers, the length holds 1 (checksum fixed)
    bad_count[-1] = sum(bad_count[:-1]) & 0xFF
    stream = b"\x55\x05\xff" + bytes(bad_sum) + good + bytes(bad_count) + nf2 + good[:20]
    blocks, counters = block_path([stream])
    samples, record_counters = record_path([stream])
    assert counters == record_counters
    assert counters["checksum_failures"] >= 1 and counters["length_mismatches"] == 1
    assert counters["bytes_buffered"] == 20
    assert [(b.local_node_id, b.peer_node_id.tolist()) for b in blocks] == [(1, [2]), (4, [5])]
    assert exact_rows(blocks) == exact_samples(samples)


@SETTINGS
@given(
    frames=st.lists(variable_frame.map(encode_frame), min_size=1, max_size=8),
    flips=st.lists(st.tuples(st.integers(0, 4000), st.integers(1, 255)), max_size=4),
)
def test_one_frame_per_chunk_equals_the_general_scan(frames, flips) -> None:
    # Whole-frame chunks take the reader's in-place path; a chunk split after its first byte
    # goes through the buffered scan (same candidates in the same order), single bytes too
    # (same items; their counters differ: candidates inside a frame that is still incomplete
    # are examined, by design).
    chunks = [bytearray(f) for f in frames]
    for where, xor in flips:
        chunk = chunks[where % len(chunks)]
        chunk[where % len(chunk)] ^= xor  # corrupt: checksum, length or count
    chunks = [bytes(c) for c in chunks]
    split = [part for c in chunks for part in (c[:1], c[1:])]
    single = [bytes((x,)) for c in chunks for x in c]
    for ranges in (False, True):
        readers = [NLinkReader() for _ in range(3)]
        feed = "feed_ranges" if ranges else "feed"
        got, want, by_byte = (
            [item for c in cs for item in getattr(r, feed)(c, 0)]
            for r, cs in zip(readers, (chunks, split, single), strict=True)
        )
        if ranges:
            assert exact_rows(got) == exact_rows(want) == exact_rows(by_byte)
        else:
            assert got == want == by_byte
        assert readers[0].counters() == readers[1].counters()
