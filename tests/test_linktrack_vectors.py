"""Every test vector of the LinkTrack spec (section 9): decoded values and exact round trip.

The vectors are copied from ``shared/specs/linktrack-nlink.md`` so the tests run without it.
"""

from __future__ import annotations

import pytest

from drivers.base import make_decoder
from drivers.linktrack import (
    INVALID_INT24,
    AnchorFrame0,
    AoaNodeFrame0,
    NLinkError,
    NLinkReader,
    NodeData,
    NodeFrame0,
    NodeFrame1,
    NodeFrame2,
    NodeFrame3,
    NodeFrame4,
    NodeFrame5,
    NodeFrame6,
    RangePeer,
    SettingFrame0,
    TagFrame0,
    decode_frame,
    encode_frame,
    encode_node_frame2,
    encode_node_frame3,
    encode_node_frame5,
    encode_settings_read_request,
)
from drivers.records import RangeSample

# fmt: off
NF3 = bytes.fromhex(
    "55 05 32 00 02 01 f8 11 07 00 6f d0 6e 00 00 00 01 02 5a 13 04 01 00 22 0b 00 b5 9f "
    "01 01 a3 17 00 b6 a0 01 02 88 1c 00 aa 9f 01 03 e6 14 00 b8 a0 9a "
)

NF5 = bytes.fromhex(
    "55 08 41 00 02 01 00 00 00 f8 11 07 00 6f d0 6e 00 00 00 01 02 5a 13 04 01 00 00 00 "
    "00 22 0b 00 b5 9f 01 01 00 00 00 a3 17 00 b6 a0 01 02 00 00 00 88 1c 00 aa 9f 01 03 "
    "00 00 00 e6 14 00 b8 a0 ac "
)

NF2 = bytes.fromhex(
    "55 04 ac 00 02 01 ba 66 1d 00 06 09 ff de 0a 00 df ff ff e8 03 00 fa ff ff 1a 00 00 "
    "00 00 00 c0 12 00 00 00 00 00 00 00 27 ac e2 3c 56 ed 1c 3c d2 70 3b bd 32 57 66 3e "
    "3b cb 1b 41 93 70 61 bd 25 b2 6b 41 a1 22 6c 41 da da 6b 41 6d 23 e9 23 70 dd db f7 "
    "30 3f 5f d6 31 3f ba 81 1e 3e 47 69 e2 bd 91 9b 40 40 c5 23 00 00 40 40 5c d5 1c 00 "
    "00 00 1d 00 6d 13 04 01 00 6b 0c 00 b1 9f a6 66 1d 00 16 45 01 01 ac 15 00 b4 a1 a6 "
    "66 1d 00 d3 01 01 02 48 1a 00 ca 9f a6 66 1d 00 38 ba 01 03 2b 12 00 c6 a0 a6 66 1d "
    "00 64 40 25 "
)

NF1 = bytes.fromhex(
    "55 03 44 00 03 00 e8 80 00 00 00 86 00 00 01 51 01 e8 01 f2 02 02 92 09 48 13 02 02 "
    "00 5f 0b 00 86 09 00 9b ff ff c9 37 8a 34 06 ee 37 3f aa 02 02 93 09 00 45 09 00 c4 "
    "fc ff 8d 09 00 66 09 00 c4 fc ff 8e "
)

NF0 = bytes.fromhex(
    "55 02 42 00 01 00 d1 2c c3 88 02 02 00 09 00 11 22 33 44 55 66 77 88 99 02 02 25 00 "
    "11 12 23 22 32 44 34 54 55 65 67 76 67 87 77 99 aa a2 13 45 57 65 56 56 56 56 57 78 "
    "43 33 34 44 44 44 44 46 76 0d "
)

NF6 = bytes.fromhex(
    "55 09 4b 00 01 00 00 00 00 d1 2c c3 88 02 02 00 00 00 00 09 00 11 22 33 44 55 66 77 "
    "88 99 02 02 00 00 00 25 00 11 12 23 22 32 44 34 54 55 65 67 76 67 87 77 99 aa a2 13 "
    "45 57 65 56 56 56 56 57 78 43 33 34 44 44 44 44 46 76 1d "
)

NF4_STREAM = bytes.fromhex(
    "55 06 40 00 01 03 8e 9d 01 00 8e 9d 01 00 ff ff 03 01 68 11 02 02 00 00 58 04 00 8d "
    "09 00 01 d4 06 00 02 f6 07 00 03 ad 06 00 05 00 00 46 04 00 b8 0a 00 01 93 05 00 02 "
    "68 09 00 03 43 05 00 60 55 06 40 00 01 03 c0 9d 01 00 c0 9d 01 00 ff ff 03 01 68 11 "
    "02 02 00 00 59 04 00 7d 09 00 01 d6 06 00 02 1f 08 00 03 0d 07 00 05 00 00 4d 04 00 "
    "d2 0a 00 01 80 05 00 02 64 09 00 03 32 05 00 3b 55 06 40 00 01 03 f2 9d 01 00 f2 9d "
    "01 00 ff ff 03 01 58 11 02 02 00 00 59 04 00 6b 09 00 01 aa 06 00 02 e6 07 00 03 ed "
    "06 00 05 00 00 4d 04 00 ab 0a 00 01 82 05 00 02 3d 09 00 03 45 05 00 bd 55 06 40 00 "
    "01 03 24 9e 01 00 24 9e 01 00 ff ff 03 01 58 11 02 02 00 00 59 04 00 76 09 00 01 c1 "
    "06 00 02 3b 08 00 03 e2 06 00 05 00 00 49 04 00 8d 0a 00 01 95 05 00 02 4a 09 00 03 "
    "32 05 00 7b "
)

AOA = bytes.fromhex(
    "55 07 42 00 02 00 be 73 02 00 00 00 00 00 00 00 f1 06 ef 12 04 01 00 ff 02 00 22 0b "
    "a3 9f 9e 00 01 01 02 03 00 ad 00 a4 9f 00 00 01 02 ec 03 00 cb 03 a5 a0 00 00 01 03 "
    "88 05 00 99 ec a3 a0 00 00 33 "
)

TF0 = bytes.fromhex(
    "55 01 01 02 8e 0a 00 a5 ff ff e8 03 00 da ff ff fa ff ff 00 00 00 35 0c 00 a3 15 00 "
    "cd 1a 00 4c 12 00 00 00 00 00 00 00 00 00 00 00 00 00 27 ac e2 3c a2 7d 0b 3c d2 70 "
    "3b bd cf a5 80 3e 3e fc 1b 41 1f a1 26 bd 26 5d 57 41 bd 80 57 41 3f 63 57 41 71 38 "
    "f5 25 44 fa 8a 22 28 bf 5a b7 00 be 20 4f 3d bf 1c 0b 52 3d f4 26 3d 40 0c ae 00 00 "
    "cb 17 01 00 f0 0b 10 ff 54 13 1d 48 00 00 bc fd "
)

AF0 = bytes.fromhex(
    "55 00 00 02 4f 0b 00 73 09 00 f9 fe ff 6c 01 4e 01 ea 01 ed 01 00 00 00 00 00 00 00 "
    "00 ff 0b 00 8e 09 00 4a fe ff c9 37 8a 34 06 ee 37 3f aa 02 02 7e 09 00 67 09 00 a3 "
    "02 02 83 09 00 5f 09 00 a3 fb ff 3e 01 2a 01 12 02 13 02 00 00 00 00 00 00 00 00 ff "
    "ab 91 ef ea 45 09 e1 18 5a 33 b4 f2 08 40 da ca c8 fd df f7 44 d7 3c 3a ff a2 ff f6 "
    "12 0c 05 4c 2b 7b 7d 6b 49 41 1d 48 44 fd bc 96 21 43 16 45 97 ef c6 71 e5 ff f4 83 "
    "77 fa 32 d3 01 19 29 bd fd fb 60 ff 00 04 1a 12 38 ba 26 b7 9b 6d 7d 3a ff 2f 5f da "
    "82 64 40 42 86 fe df 72 08 1a 28 0b fb f7 77 f2 72 76 c4 38 79 2a 9d ff 24 24 20 25 "
    "4e b7 9f 99 4d 70 56 80 d3 9e e2 7d 12 3a 85 c6 8f bd c6 9f 81 8f ff f3 0c f4 c5 ce "
    "c9 91 51 d1 65 5f 30 3f 05 91 0c 86 b0 07 7e 39 d1 68 76 46 d3 ff 9f 6b 11 08 ce 06 "
    "b4 ac 59 e1 c4 33 ca 80 1f be 13 bc 6d e2 32 8d ea 75 a5 b1 ff 06 95 4d f7 12 d6 61 "
    "45 8c 89 84 36 64 96 e0 f0 02 a2 84 6c 37 fb fa ac 18 a4 ff 79 6a 78 76 78 60 ba 00 "
    "fb 7b d6 fb f8 00 8a f9 b5 63 cf eb d0 45 56 43 23 e9 ff bb 73 25 0a 0b cf b9 df cd "
    "aa 62 1f 54 eb 1d f7 b8 c0 02 d8 8a c3 af 34 97 03 ff e2 88 b6 c3 39 fa 89 5d 40 00 "
    "62 8b ce 4b c0 20 28 11 fd d6 ce bd 3c 60 7b 72 ff 42 e4 ed 90 61 70 40 28 df c1 be "
    "11 00 15 55 cb 95 56 2d 50 a3 5d 28 32 ee bb ff 01 91 1d 67 35 f5 f8 bf 3c 10 01 1c "
    "6d 1b f5 5e 89 1f 28 23 60 31 2f 75 44 02 ff 51 7b c7 af af f2 d0 0e ca bb 61 31 f6 "
    "ac e0 69 10 34 b3 73 7f 30 14 18 01 7a ff 76 ed 42 37 66 0a 2b 55 7f f5 04 43 f4 40 "
    "4e 3f 52 ee c4 4f 09 1e b9 8d f6 3d ff 51 f2 20 d6 4b d2 7d 87 0c a8 15 99 4b ee 2a "
    "42 41 69 68 75 51 f3 bf 5d 4b 01 ff 8e 9e 1e 92 a8 a1 57 04 f4 c4 3f eb 43 18 ac 03 "
    "58 0d 5d d4 51 c8 81 64 7e 6d ff 71 c1 18 2b 4f b7 ef ec 7c 46 2a a4 8f 6c 94 cb 63 "
    "9e 6c 22 74 de 1f fc a3 62 ff 1f 01 f9 61 71 50 57 1a 83 b2 64 1e 3e 1c 85 22 2b 99 "
    "56 6d f9 bb b2 c1 a1 22 ff ef 5c af f7 4c f0 68 6d 4c 42 37 24 03 45 28 fd 1b a6 e2 "
    "04 7c a4 7c e5 33 9b ff 6b 1a 03 14 77 5f 23 3d a8 6c 44 80 17 64 f1 a2 10 06 38 24 "
    "06 d3 3c 3c 0c 68 ff 98 d2 ab 63 ca d0 f2 c6 2a 7e a3 57 dd 21 35 b1 60 14 ee de 36 "
    "15 d8 2b 08 b7 ff 17 6c 6b 21 ad da dc b3 31 dc ea 0c a6 cb 71 ff 4c e9 8e 08 66 58 "
    "e2 3e 6d e6 ff 00 d8 00 1c db db d1 05 ac ee 06 85 f6 de da 00 51 0c 2e ca ed 8b c7 "
    "16 7b 06 ff 17 ef f9 ef 7c 1e e0 d3 3f 6d 6c 6f eb 27 b9 65 53 c6 1f 2a 3e 11 3a 40 "
    "8f b1 ff 3e a2 12 20 c3 d5 b7 68 be 18 14 5c a4 a1 7f bb 9f fa c4 54 80 38 65 4e ff "
    "51 ff 9a 1b d7 3f e7 96 20 3b 1c 08 82 9b 3f e2 04 ae 16 80 b7 ca e3 07 83 60 50 f5 "
    "ff 8a fd c1 24 2d 84 35 b7 fe 0c 6d 9b d6 e8 8c ee 79 21 ef e1 10 82 90 b7 92 c2 ff "
    "57 04 da 00 0e bf 4e e7 c2 70 aa cc 95 85 ff 6b 30 03 83 41 8b df ad e3 8a 40 ff 02 "
    "ed cb 6f 7e 13 20 99 f1 f1 87 2a 21 82 00 00 0c c7 e9 7a 83 13 00 7d 00 00 00 03 ee "
)

IOT = bytes.fromhex(
    "6a 00 1d 00 00 4f 00 30 fa db 0b 00 00 01 00 5b 00 2f 12 01 00 a5 f0 3c 03 8f a5 00 "
    "8c "
)

NF3_DR = bytes.fromhex(
    "55 05 2b 00 00 02 40 e2 01 00 cb 64 78 00 00 00 00 00 ac 0f 03 00 00 d2 04 00 a1 9c "
    "00 01 d4 30 00 b6 ab 00 05 f6 ff ff 9a 99 b4 "
)

NF5_DR = bytes.fromhex(
    "55 08 37 00 00 02 00 00 00 40 e2 01 00 cb 64 78 00 00 00 00 00 ac 0f 03 00 00 00 00 "
    "00 d2 04 00 a1 9c 00 01 00 00 00 d4 30 00 b6 ab 00 05 00 00 00 f6 ff ff 9a 99 c3 "
)
# fmt: on

NF4_FRAMES = [NF4_STREAM[64 * k : 64 * k + 64] for k in range(4)]

#: name -> bytes of every single-frame vector (spec 9.1 and 9.2).
VECTORS = {
    "NF3": NF3,
    "NF5": NF5,
    "NF2": NF2,
    "NF1": NF1,
    "NF0": NF0,
    "NF6": NF6,
    "NF4_0": NF4_FRAMES[0],
    "NF4_1": NF4_FRAMES[1],
    "NF4_2": NF4_FRAMES[2],
    "NF4_3": NF4_FRAMES[3],
    "AOA": AOA,
    "TF0": TF0,
    "AF0": AF0,
    "NF3_DR": NF3_DR,
    "NF5_DR": NF5_DR,
}

LP_PEERS = [
    RangePeer(1, 0, 2.850, -90.5, -79.5),
    RangePeer(1, 1, 6.051, -91.0, -80.0),
    RangePeer(1, 2, 7.304, -85.0, -79.5),
    RangePeer(1, 3, 5.350, -92.0, -80.0),
]
DR_PEERS = [
    RangePeer(0, 0, 1.234, -80.5, -78.0),
    RangePeer(0, 1, 12.500, -91.0, -85.5),
    RangePeer(0, 5, -0.010, -77.0, -76.5),
]


@pytest.mark.parametrize("name", sorted(VECTORS))
def test_round_trip_is_exact(name: str) -> None:
    data = VECTORS[name]
    frame = decode_frame(data)
    assert encode_frame(frame) == data
    assert decode_frame(encode_frame(frame)) == frame


def test_node_frame3_lp() -> None:
    f = decode_frame(NF3)
    assert isinstance(f, NodeFrame3)
    assert f.kind == "node_frame3"
    assert (f.role, f.id, f.local_time_ms, f.system_time_ms) == (2, 1, 463352, 7262319)
    assert f.voltage_v == 4.954
    assert list(f.peers) == LP_PEERS


def test_node_frame5_lp_decodes_to_the_same_values() -> None:
    f = decode_frame(NF5)
    assert isinstance(f, NodeFrame5) and len(NF5) == 65 == 25 + 4 * 10
    assert (f.role, f.id, f.local_time_ms, f.system_time_ms) == (2, 1, 463352, 7262319)
    assert f.voltage_v == 4.954
    assert list(f.peers) == LP_PEERS


def test_node_frame2() -> None:
    f = decode_frame(NF2)
    assert isinstance(f, NodeFrame2)
    assert (f.role, f.id, f.system_time_ms, f.local_time_ms) == (2, 1, 1926842, 9157)
    assert f.voltage_v == 4.973
    assert f.eop_m == (0.06, 0.09, 2.55)
    assert f.pos_m == (2.782, -0.033, 1.000)
    assert f.vel_m_s == (-0.0006, 0.0026, 0.0)
    assert f.imu_gyro == pytest.approx((0.02767, 0.00958, -0.04576), abs=5e-6)
    assert f.imu_acc_m_s2 == pytest.approx((0.22494, 9.73712, -0.05504), abs=5e-6)
    assert f.angle_deg == (90.69, 91.93, -88.48)
    assert f.quaternion == pytest.approx((0.69128, 0.69468, 0.15479, -0.11055), abs=5e-6)
    got = [(p.role, p.id, p.range_m, p.fp_rssi_db, p.rx_rssi_db) for p in f.peers]
    assert got == [
        (1, 0, 3.179, -88.5, -79.5),
        (1, 1, 5.548, -90.0, -80.5),
        (1, 2, 6.728, -101.0, -79.5),
        (1, 3, 4.651, -99.0, -80.0),
    ]
    assert {p.system_time_ms for p in f.peers} == {1926822}


def test_node_frame1() -> None:
    f = decode_frame(NF1)
    assert isinstance(f, NodeFrame1)
    assert (f.role, f.id, f.system_time_ms, f.local_time_ms) == (3, 0, 33000, 34304)
    assert f.voltage_v == 4.936
    assert [(n.id, n.pos_m) for n in f.nodes] == [
        (0, (2.911, 2.438, -0.101)),
        (2, (2.451, 2.373, -0.828)),
    ]


@pytest.mark.parametrize("data", [NF0, NF6], ids=["node_frame0", "node_frame6"])
def test_node_frame0_and_6(data: bytes) -> None:
    f = decode_frame(data)
    assert isinstance(f, NodeFrame0 | NodeFrame6)
    assert (f.role, f.id) == (1, 0)
    assert f.nodes[0] == NodeData(2, 0, bytes.fromhex("11 22 33 44 55 66 77 88 99"))
    assert (f.nodes[1].role, f.nodes[1].id, len(f.nodes[1].data)) == (2, 2, 37)
    assert f.nodes[1].data[:3] == b"\x11\x12\x23" and f.nodes[1].data[-3:] == b"\x44\x46\x76"


def test_node_frame4_stream() -> None:
    reader = NLinkReader()
    frames = reader.feed(NF4_STREAM, 7)
    assert len(frames) == 4 and all(isinstance(f, NodeFrame4) for f in frames)
    assert [f.local_time_ms for f in frames] == [105870, 105920, 105970, 106020]
    assert [f.system_time_ms for f in frames] == [105870, 105920, 105970, 106020]
    assert all((f.role, f.id) == (1, 3) for f in frames)
    assert all([t.id for t in f.tags] == [2, 5] for f in frames)
    last = frames[-1]
    assert last.voltage_v == 4.44
    tag2, tag5 = last.tags
    assert tag2.voltage_v == 4.45 and tag5.voltage_v == 3.65
    assert [(a.id, a.range_m) for a in tag2.anchors] == [
        (0, 2.422),
        (1, 1.729),
        (2, 2.107),
        (3, 1.762),
    ]
    assert [(a.id, a.range_m) for a in tag5.anchors] == [
        (0, 2.701),
        (1, 1.429),
        (2, 2.378),
        (3, 1.330),
    ]
    assert reader.counters()["frames_node_frame4"] == 4


def test_aoa_node_frame0() -> None:
    f = decode_frame(AOA)
    assert isinstance(f, AoaNodeFrame0)
    assert (f.role, f.id, f.local_time_ms, f.system_time_ms) == (2, 0, 160702, 0)
    assert f.voltage_v == 4.847
    assert [(p.role, p.id, p.range_m, p.angle_deg) for p in f.peers] == [
        (1, 0, 0.767, 28.50),
        (1, 1, 0.770, 1.73),
        (1, 2, 1.004, 9.71),
        (1, 3, 1.416, -49.67),
    ]
    assert (f.peers[0].fp_rssi_db, f.peers[0].rx_rssi_db) == (-81.5, -79.5)


def test_tag_frame0() -> None:
    f = decode_frame(TF0)
    assert isinstance(f, TagFrame0)
    assert (f.id, f.role) == (1, 2)
    assert f.pos_m == (2.702, -0.091, 1.000)
    assert f.vel_m_s == (-0.0038, -0.0006, 0.0)
    assert f.dis_m == (3.125, 5.539, 6.861, 4.684, 0.0, 0.0, 0.0, 0.0)
    assert f.angle_deg == (144.49, 97.17, -14.68)
    assert f.eop_m == (0.11, 0.16, 2.55)
    assert (f.local_time_ms, f.system_time_ms, f.voltage_v) == (44556, 71627, 4.948)


def test_anchor_frame0() -> None:
    f = decode_frame(AF0)
    assert isinstance(f, AnchorFrame0)
    assert (f.role, f.id, f.local_time_ms, f.system_time_ms) == (3, 0, 33313, 32000)
    assert f.voltage_v == 4.995
    assert len(f.slots) == 30
    assert [s.id for s in f.tags] == [0, 2]
    assert f.slots[0].pos_m == (2.895, 2.419, -0.263)
    assert f.slots[0].dis_m == (3.64, 3.34, 4.90, 4.93, 0, 0, 0, 0)
    assert f.slots[2].pos_m == (2.435, 2.399, -1.117)
    assert f.slots[2].dis_m == (3.18, 2.98, 5.30, 5.31, 0, 0, 0, 0)
    assert all(s.id == 0xFF for k, s in enumerate(f.slots) if k not in (0, 2))
    # No checksum: the additive sum is 0xdb, the tail 0xee is the only check.
    assert sum(AF0[:-1]) & 0xFF == 0xDB
    with pytest.raises(NLinkError) as err:
        decode_frame(AF0[:-1] + b"\xed")
    assert err.value.offset == 895


def test_iot_frame0_is_not_linktrack() -> None:
    with pytest.raises(NLinkError) as err:
        decode_frame(IOT)
    assert err.value.offset == 0
    reader = NLinkReader()
    assert reader.feed(IOT, 0) == []
    assert reader.counters()["bytes_discarded"] == len(IOT)


@pytest.mark.parametrize("data", [NF3_DR, NF5_DR], ids=["node_frame3", "node_frame5"])
def test_dr_vectors(data: bytes) -> None:
    f = decode_frame(data)
    assert (f.role, f.id, f.local_time_ms, f.system_time_ms) == (0, 2, 123456, 7890123)
    assert f.voltage_v == 4.012
    assert list(f.peers) == DR_PEERS
    assert f.peers[2].range_m == -0.010  # f6 ff ff: int24 sign extension


def test_convenience_encoders_reproduce_the_dr_vectors() -> None:
    peers = [(p.id, p.range_m, p.fp_rssi_db, p.rx_rssi_db) for p in DR_PEERS]
    kw = {"local_time_ms": 123456, "system_time_ms": 7890123, "voltage_v": 4.012}
    assert encode_node_frame3(2, peers, **kw) == NF3_DR
    assert encode_node_frame5(2, peers, **kw) == NF5_DR
    f = decode_frame(encode_node_frame2(2, peers, **kw))
    assert isinstance(f, NodeFrame2) and len(encode_frame(f)) == 120 + 13 * 3
    assert [(p.id, p.range_m, p.fp_rssi_db, p.rx_rssi_db) for p in f.peers] == peers
    assert (f.local_time_ms, f.system_time_ms, f.voltage_v) == (123456, 7890123, 4.012)


def test_settings_read_request() -> None:
    zero = encode_settings_read_request()
    assert len(zero) == 128 and zero[:3] == b"\x54\x00\x01"
    assert zero[3:127] == bytes(124) and zero[127] == 0x55
    ff = encode_settings_read_request(0xFF)
    assert ff[3:127] == b"\xff" * 124 and ff[127] == 0xD9
    f = decode_frame(zero)
    assert isinstance(f, SettingFrame0) and f.mix == 1


def test_setting_frame0_reply_round_trip() -> None:
    invalid = INVALID_INT24 / 1000
    anchors = ((0.0, 0.0, 1.5), (4.25, -3.001, 1.5)) + ((invalid,) * 3,) * 8
    reply = SettingFrame0(mix=0, role=1, id=7, group=2, anchor_positions_m=anchors)
    data = encode_frame(reply)
    assert len(data) == 128 and data[:2] == b"\x54\x00" and data[9] == 7 and data[36] == 2
    assert data[37 + 9 * 2 : 37 + 9 * 2 + 3] == b"\x60\x02\x80"  # the invalid sentinel
    assert decode_frame(data) == reply
    assert NLinkReader(kinds=["setting_frame0"]).feed(data, 0) == [reply]


def test_resync_stream_of_spec_9_2() -> None:
    bad = NF3_DR[:-1] + b"\xb5"
    stream = b"\xaa\x55\x55" + bad + NF3_DR
    assert stream.index(NF3_DR, 4) == 46
    reader = NLinkReader()
    frames = reader.feed(stream, 11)
    assert frames == [decode_frame(NF3_DR)]
    c = reader.counters()
    assert c["checksum_failures"] == 1 and c["frames_total"] == 1
    assert c["bytes_discarded"] == 46 and c["bytes_buffered"] == 0


@pytest.mark.parametrize("split", range(1, len(NF3_DR)))
def test_resync_stream_split_at_every_byte(split: int) -> None:
    head = b"\xaa\x55\x55" + NF3_DR[:-1] + b"\xb5"
    reader = NLinkReader()
    first = reader.feed(head + NF3_DR[:split], 1)
    second = reader.feed(NF3_DR[split:], 2)
    assert first == [] and second == [decode_frame(NF3_DR)]
    assert reader.counters()["checksum_failures"] == 1


def test_measurements_are_directed_range_samples() -> None:
    reader = NLinkReader()
    (frame,) = reader.feed(NF3_DR, 123_000_000)
    samples = reader.measurements(frame, 123_000_000)
    assert samples == [
        RangeSample(2, p.id, p.range_m, p.fp_rssi_db, p.rx_rssi_db, 123456, 7890123, 123_000_000)
        for p in DR_PEERS
    ]
    (nf2,) = reader.feed(NF2, 5)
    assert [(s.local_node_id, s.peer_node_id, s.range_m) for s in reader.measurements(nf2, 5)] == [
        (1, 0, 3.179),
        (1, 1, 5.548),
        (1, 2, 6.728),
        (1, 3, 4.651),
    ]
    assert reader.measurements(nf2, 5)[0].local_time_ms == 9157
    (aoa,) = reader.feed(AOA, 6)
    assert len(reader.measurements(aoa, 6)) == 4
    (nf0,) = reader.feed(NF0, 7)
    assert reader.measurements(nf0, 7) == []


def test_to_json_has_the_cli_contract_keys() -> None:
    reader = make_decoder("linktrack")
    assert isinstance(reader, NLinkReader) and reader.driver == "linktrack"
    obj = reader.to_json(decode_frame(NF3_DR))
    assert obj["kind"] == "node_frame3"
    assert (obj["role"], obj["id"], obj["local_time_ms"], obj["system_time_ms"]) == (
        0,
        2,
        123456,
        7890123,
    )
    assert obj["voltage_v"] == 4.012
    assert obj["peers"][2] == {
        "role": 0,
        "id": 5,
        "range_m": -0.01,
        "fp_rssi_db": -77.0,
        "rx_rssi_db": -76.5,
    }
    nf0 = reader.to_json(decode_frame(NF0))
    assert nf0["nodes"][0]["data"] == "112233445566778899"
    nan_imu = NodeFrame2(imu_gyro=(float("nan"), 0.0, float("inf")))
    assert reader.to_json(nan_imu)["imu_gyro"] == [None, 0.0, None]


def test_decode_frame_errors_name_the_byte() -> None:
    cases = {
        b"\x55": 1,  # truncated
        b"\x57\x00" + bytes(10): 0,  # unknown header (TOFSense)
        NF3_DR[:-1] + b"\x00": len(NF3_DR) - 1,  # checksum
        NF3_DR + b"\x00": 2,  # length field != bytes given
        TF0[:-1]: 127,  # fixed-length frame too short
    }
    for data, offset in cases.items():
        with pytest.raises(NLinkError) as err:
            decode_frame(data)
        assert err.value.offset == offset, (data.hex(), str(err.value))
        assert str(err.value).startswith(f"byte {offset}:")


def test_count_inconsistent_with_length_is_rejected() -> None:
    # NodeFrame3 with count 2 but the length of 3 blocks and a valid checksum.
    body = bytearray(NF3_DR[:-1])
    body[20] = 2
    data = bytes(body) + bytes((sum(body) & 0xFF,))
    with pytest.raises(NLinkError) as err:
        decode_frame(data)
    assert err.value.offset == 20
    reader = NLinkReader()
    assert reader.feed(data, 0) == []
    assert reader.counters()["length_mismatches"] == 1


def test_nested_walk_must_end_at_the_checksum() -> None:
    body = bytearray(NF0[:-1])
    body[10] = 1  # one block only: the walk ends 41 bytes before the checksum
    data = bytes(body) + bytes((sum(body) & 0xFF,))
    with pytest.raises(NLinkError, match="blocks end at 24"):
        decode_frame(data)


def test_encoder_rejects_values_that_do_not_fit() -> None:
    with pytest.raises(ValueError, match="range_m"):
        encode_node_frame3(1, [(2, 9000.0, -80.0, -80.0)], local_time_ms=0, system_time_ms=0)
    with pytest.raises(ValueError, match="fp_rssi_db"):
        encode_node_frame3(1, [(2, 1.0, 10.0, -80.0)], local_time_ms=0, system_time_ms=0)
    with pytest.raises(ValueError, match="255"):
        encode_node_frame3(1, [(2, 1.0, -80.0, -80.0)] * 256, local_time_ms=0, system_time_ms=0)


def test_unknown_kind_option_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="node_frame9"):
        NLinkReader(kinds=["node_frame9"])


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: encode_node_frame3(1, [(2, float("inf"), -80, -80)], local_time_ms=0,
                                    system_time_ms=0), "range_m=inf"),
        (lambda: encode_node_frame3(1, [(2, float("nan"), -80, -80)], local_time_ms=0,
                                    system_time_ms=0), "range_m=nan"),
        (lambda: encode_node_frame3(1.9, [], local_time_ms=0, system_time_ms=0), "id=1.9"),
        (lambda: encode_node_frame3(1, [], local_time_ms=5.7, system_time_ms=0),
         "local_time_ms=5.7"),
        (lambda: encode_frame(NodeFrame2(imu_gyro=(1e39, 0.0, 0.0))), "node_frame2"),
        (lambda: encode_frame(NodeFrame2(pos_m=(1.0, 2.0))), "node_frame2"),
    ],
)  # fmt: skip
def test_a_value_the_encoding_cannot_hold_is_a_value_error_naming_it(make, field) -> None:
    """Infinite, NaN or fractional values, a float32 overflow and a tuple of the wrong length
    raise ValueError naming the field or frame; they had given OverflowError, struct.error,
    a silently truncated id or a frame of the wrong length."""
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make()
