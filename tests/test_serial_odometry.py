"""Serial wheel-odometry line protocol: checksum, pose and ticks sentences, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import make_decoder
from drivers.serial_odometry import (
    SerialOdometryDecoder,
    arc_increment,
    diff_drive_increment,
    encode_pose_sentence,
    encode_ticks_sentence,
    nmea_checksum,
    wheel_travel,
)
from runtime.geometry import between, compose

REPO = Path(__file__).resolve().parents[1]


def _samples(dec, data: bytes, host_time_ns: int = 0):
    return [it.sample for it in dec.feed(data, host_time_ns)]


def test_checksum_matches_a_published_nmea_sentence():
    # NMEA 0183 example sentence with its published checksum
    assert nmea_checksum(b"GPGLL,4916.45,N,12311.12,W,225444,A,") == 0x1D


def test_sentence_format():
    line = encode_pose_sentence(1.5, 0.25, -0.5, 0.1)
    assert line.startswith(b"$ODPOS,1.500000,0.250000,-0.500000,0.100000*")
    assert line.endswith(b"\r\n") and len(line) < 128
    body, check = line[1:-2].split(b"*")
    assert int(check, 16) == nmea_checksum(body)
    assert encode_ticks_sentence(2.0, -5, 7).startswith(b"$ODTCK,2.000000,-5,7*")


def test_pose_sentences_give_pose_and_increments_in_previous_body_frame():
    poses = [(0.0, 0.0, 0.0), (0.1, 0.0, 0.1), (0.19, 0.02, 0.3), (0.25, 0.08, 0.6)]
    data = b"".join(
        encode_pose_sentence(0.05 * k, *p, v=0.2, omega=0.5) for k, p in enumerate(poses)
    )
    dec = SerialOdometryDecoder(default_covariance=[1e-4, 1e-4, 1e-3])
    samples = _samples(dec, data, 42)
    assert len(samples) == 4 and samples[0].discontinuity
    for s, p, q in zip(samples[1:], poses, poses[1:], strict=False):
        np.testing.assert_allclose([s.dx_m, s.dy_m, s.dtheta_rad], between(p, q), atol=1e-5)
        np.testing.assert_allclose([s.x_m, s.y_m, s.theta_rad], q, atol=1e-6)
        assert s.covariance == pytest.approx((1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-3))
        assert s.host_time_ns == 42
    js = dec.to_json(dec.feed(encode_pose_sentence(0.2, 0.3, 0.1, 0.7), 0)[0])
    assert {"t", "x", "y", "theta", "dx", "dy", "dtheta"} <= set(js)
    assert "discontinuity" not in js


def test_garbage_partial_lines_and_bad_checksums_are_counted_and_skipped():
    good = [encode_pose_sentence(0.1 * k, 0.1 * k, 0.0, 0.0) for k in range(5)]
    bad = bytearray(good[2])
    bad[10] = ord("9") if bad[10] != ord("9") else ord("8")  # corrupt a digit
    data = (
        b"\x00\xffnoise"
        + good[0]
        + b"$ODPOS,0.05,0.0"  # partial line: cut off by the next '$'
        + good[1]
        + bytes(bad)
        + b"$ODPOS,0.25,0.0,0.0*ZZ\r\n"  # malformed checksum field
        + b"$ODXYZ,1*"
        + f"{nmea_checksum(b'ODXYZ,1'):02X}".encode()
        + b"\r\n"
        + good[3]
        + b"$ODPOS,"
        + b"9" * 200  # overlong, never terminated
        + b"\n"
        + good[4]
    )
    dec = SerialOdometryDecoder()
    samples = _samples(dec, data)
    assert [round(s.t_s, 3) for s in samples] == [0.0, 0.1, 0.3, 0.4]
    c = dec.counters()
    assert c["garbage_bytes"] == 7
    assert c["partial_lines"] == 1
    assert c["bad_checksum"] == 1
    assert c["malformed"] == 1
    assert c["unknown_sentence"] == 1
    assert c["overlong_lines"] == 1
    assert samples[2].dx_m == pytest.approx(0.2)  # no gap rule hit at 0.2 s < 0.5 s
    assert any("checksum" in p for p in dec.problems())


def test_ticks_integrate_straight_turn_and_arc():
    tpm, base = 2000.0, 0.3
    dec = SerialOdometryDecoder(source="ticks", ticks_per_m=tpm, wheel_base_m=base)
    lines = [encode_ticks_sentence(0.0, 100, 100)]
    # 1 m straight in 10 steps, then a quarter turn in place (left), then 1 m straight
    left = right = 100
    t = 0.0
    for _ in range(10):
        left += 200
        right += 200
        t += 0.1
        lines.append(encode_ticks_sentence(t, left, right))
    quarter = round((math.pi / 2) * base / 2 * tpm)  # each wheel travels b/2 · π/2
    for _ in range(5):
        left -= quarter // 5
        right += quarter // 5
        t += 0.1
        lines.append(encode_ticks_sentence(t, left, right))
    for _ in range(10):
        left += 200
        right += 200
        t += 0.1
        lines.append(encode_ticks_sentence(t, left, right))
    samples = _samples(dec, b"".join(lines))
    assert len(samples) == 26 and samples[0].discontinuity
    last = samples[-1]
    turned = 2 * (quarter // 5) * 5 / tpm / base
    assert last.theta_rad == pytest.approx(turned, abs=1e-9)
    assert last.x_m == pytest.approx(1.0 + math.cos(turned), abs=1e-9)
    assert last.y_m == pytest.approx(math.sin(turned), abs=1e-9)
    pose = np.zeros(3)
    for s in samples[1:]:
        pose = compose(pose, [s.dx_m, s.dy_m, s.dtheta_rad])
    np.testing.assert_allclose(pose, [last.x_m, last.y_m, last.theta_rad], atol=1e-9)


def test_ticks_wrap_around_with_counter_width():
    dec = SerialOdometryDecoder(source="ticks", ticks_per_m=1000, wheel_base_m=0.3, ticks_bits=16)
    data = encode_ticks_sentence(0.0, 65500, 65500) + encode_ticks_sentence(0.1, 64, 64)
    s = _samples(dec, data)[-1]
    assert s.dx_m == pytest.approx(0.1) and s.dtheta_rad == pytest.approx(0.0)


def test_a_tick_jump_no_wheel_could_make_is_a_discontinuity(caplog):
    """A 16-bit counter wrapping on a board configured without ticks_bits: 65530 -> 4 in
    0.1 s read as -65.5 m of motion (found in review); now a discontinuity, counted and
    warned about once. Motion within the speed bound is unchanged."""
    dec = SerialOdometryDecoder(source="ticks", ticks_per_m=1000, wheel_base_m=0.3)
    data = b"".join(
        encode_ticks_sentence(0.1 * k, left, left)
        for k, left in enumerate((65400, 65530, 4, 104, 70104))  # the last: a reset, 700 m/s
    )
    with caplog.at_level("WARNING"):
        samples = _samples(dec, data)
    assert [s.discontinuity for s in samples] == [True, False, True, False, True]
    assert samples[1].dx_m == pytest.approx(0.13) and samples[3].dx_m == pytest.approx(0.1)
    assert all(abs(s.dx_m) < 1.0 for s in samples)
    assert dec.counters()["tick_jumps"] == 2
    assert sum("counter wrap? set ticks_bits" in r.getMessage() for r in caplog.records) == 1


def test_arc_model_inverse_and_exact_circle():
    for dx, dth in ((0.1, 0.0), (0.1, 0.3), (-0.05, -0.2), (0.0, 0.5)):
        inc = arc_increment(dx, dth)
        d_left, d_right = wheel_travel(*inc, 0.4)
        np.testing.assert_allclose(diff_drive_increment(d_left, d_right, 0.4), inc, atol=1e-12)
    # a full circle of radius 1 m in 8 arcs returns to the start
    pose = np.zeros(3)
    for _ in range(8):
        pose = compose(pose, arc_increment(2 * math.pi / 8, 2 * math.pi / 8))
    np.testing.assert_allclose(pose, [0, 0, 0], atol=1e-12)


def test_gap_and_time_backwards_are_discontinuities_and_duplicates_dropped():
    dec = SerialOdometryDecoder(max_gap_s=0.5)
    times = [0.0, 0.1, 0.1, 1.0, 1.1, 0.2, 0.3]
    data = b"".join(encode_pose_sentence(t, 0.1 * i, 0, 0) for i, t in enumerate(times))
    items = dec.feed(data, 0)
    assert [it.reason for it in items] == ["start", None, "gap", None, "time_backwards", None]
    assert dec.counters()["duplicate_time"] == 1
    assert all(it.sample.dx_m == 0 for it in items if it.sample.discontinuity)
    assert dec.to_json(items[2])["discontinuity_reason"] == "gap"


def test_wrong_source_option_is_diagnosed():
    dec = SerialOdometryDecoder(source="pose")
    dec.feed(encode_ticks_sentence(0.0, 1, 2), 0)
    assert "source" in dec.problems()[0]
    with pytest.raises(ValueError, match="ticks_per_m"):
        SerialOdometryDecoder(source="ticks", wheel_base_m=0.3)
    with pytest.raises(ValueError, match="source"):
        make_decoder("serial-odometry", {"source": "imu"})
    assert make_decoder(
        "serial-odometry", {"source": "ticks", "ticks_per_m": 10, "wheel_base_m": 1}
    )


@settings(max_examples=80, deadline=None)
@given(st.binary(max_size=300), st.integers(min_value=1, max_value=40))
def test_never_raises_and_chunking_does_not_matter(noise, size):
    lines = b"".join(encode_pose_sentence(0.1 * k, 0.1 * k, 0.0, 0.0) for k in range(4))
    stream = noise + b"\n" + lines
    ref = [s.t_s for s in _samples(SerialOdometryDecoder(), stream)]
    dec = SerialOdometryDecoder()
    got = []
    for i in range(0, len(stream), size):
        got += [s.t_s for s in _samples(dec, stream[i : i + size])]
    assert got == ref
    assert ref[-3:] == pytest.approx([0.1, 0.2, 0.3])


def test_documented_example_sentence_decodes():
    line = b"$ODPOS,12.340000,1.250000,-0.500000,0.785398,0.200000,0.100000*56\r\n"
    assert line == encode_pose_sentence(12.34, 1.25, -0.5, 0.785398, v=0.2, omega=0.1)
    (s,) = _samples(SerialOdometryDecoder(), line)
    assert (s.t_s, s.x_m, s.y_m, s.theta_rad) == pytest.approx((12.34, 1.25, -0.5, 0.785398))


def test_relpose_decode_jsonl_of_a_raw_wheel_board_capture(tmp_path):
    import json
    import subprocess
    import sys

    raw = tmp_path / "board.raw"
    ticks = [(0.05 * k, 100 * k, 100 * k + 3 * k) for k in range(8)]
    raw.write_bytes(b"noise" + b"".join(encode_ticks_sentence(*t) for t in ticks))
    opts = json.dumps({"source": "ticks", "ticks_per_m": 1000, "wheel_base_m": 0.3})
    cmd = [sys.executable, "-m", "runtime.cli", "decode", str(raw), "--jsonl"]
    cmd += ["--driver", "serial-odometry", "--driver-options", opts]
    proc = subprocess.run(cmd, capture_output=True, cwd=REPO, text=True, timeout=60, check=True)
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(lines) == 8 and lines[0]["discontinuity"] is True
    assert lines[1]["dtheta"] == pytest.approx(0.003 / 0.3)
    assert lines[1]["dx"] == pytest.approx(0.1015, abs=1e-4)
    assert "garbage_bytes=5" in proc.stderr


def test_frames_total_counts_valid_lines_only():
    dec = SerialOdometryDecoder()
    dec.feed(b"\x00garbage\r\n$ODPOS,1*00\r\n" + encode_pose_sentence(0.0, 0, 0, 0), 0)
    assert dec.frames_total == 1 and dec.counters()["frames_total"] == 1
    assert dec.bytes_total > 0


def _line(body: str) -> bytes:
    return f"${body}*{nmea_checksum(body.encode()):02X}\r\n".encode()


@pytest.mark.parametrize(
    "body",
    ["ODTCK,1.0,1_000,2_000", "ODTCK,1.0, 5,+7", "ODTCK,1.0,5,0x7", "ODPOS,1_0.5,1,2,0.1",
     "ODPOS, 1.0 ,1,2,0.1", "ODPOS,1.0,1,2,inf", "ODPOS,1.0,1,2,nan", "ODPOS,1.,.5,2e1,-3E-1"],
)  # fmt: skip
def test_numbers_follow_the_protocol_not_python_syntax(body):
    """Sign, digits, fraction, exponent; not Python's '1_000', ' 5', '0x7' or 'inf'."""
    source = "ticks" if body.startswith("ODTCK") else "pose"
    dec = SerialOdometryDecoder(source=source, ticks_per_m=1000, wheel_base_m=0.4)
    first = _line("ODTCK,0.98,0,0") if source == "ticks" else _line("ODPOS,0.98,0,0,0")
    dec.feed(first, 0)
    accepted = bool(dec.feed(_line(body), 0))
    assert accepted == (body == "ODPOS,1.,.5,2e1,-3E-1")
    assert dec.counters()["malformed"] == (0 if accepted else 1)


@pytest.mark.parametrize("digits", [" F", "+F", "F ", "-1"])
def test_a_checksum_is_two_hex_digits(digits):
    """The checksum field is two hex digits: int(" F", 16) and int("+F", 16) also read 15."""
    body = "ODPOS,1.0,0,-2,1e-1"
    assert nmea_checksum(body.encode()) == 15
    dec = SerialOdometryDecoder(source="pose")
    assert not dec.feed(f"${body}*{digits}\r\n".encode(), 0)
    assert dec.counters()["malformed"] == 1
    assert dec.feed(f"${body}*0F\r\n".encode(), 0)  # the same line, its checksum written right


def test_a_reconnect_drops_the_old_streams_unfinished_line():
    # unplugged mid-line; the new stream starts mid-line too, and (as 1 in 128 splices do)
    # the joined text passes the checksum: it must not become the new chain's first pose
    dec = SerialOdometryDecoder()
    assert len(_samples(dec, encode_pose_sentence(1.0, 0.5, 0.0, 0.0))) == 1
    old_head = b"$ODPOS,1.020000,0.5"
    new_tail = b"1,7.0,2.0"  # what the new stream's first, cut line ends with
    spliced = (old_head + new_tail)[1:]
    new = (
        new_tail + b"*%02X\r\n" % nmea_checksum(spliced) + encode_pose_sentence(9.0, 3.0, 1.0, 0.0)
    )
    _samples(dec, old_head)
    dec.mark_discontinuity("reconnect")
    (first,) = _samples(dec, new)
    assert (first.t_s, first.x_m, first.discontinuity) == (9.0, 3.0, True)
    assert dec.counters()["partial_lines"] >= 1


@pytest.mark.parametrize(
    ("options", "message"),
    [
        # 0 bits made every tick difference 0 (modulo 1): a robot that never moved
        ({"ticks_bits": 0}, "ticks_bits: must be 2 ... 64"),
        ({"ticks_bits": -1}, "ticks_bits: must be 2 ... 64"),  # was "negative shift count"
        # below the shortest sentence every line was dropped as overlong, silently
        ({"max_line_bytes": 0}, "max_line_bytes: must be >= 16"),
    ],
)
def test_counter_width_and_line_length_that_cannot_work_are_refused(options, message) -> None:
    with pytest.raises(ValueError, match=message):
        SerialOdometryDecoder(source="ticks", ticks_per_m=1000, wheel_base_m=0.3, **options)
    SerialOdometryDecoder(max_line_bytes=16, ticks_bits=2)  # the limits themselves: accepted
