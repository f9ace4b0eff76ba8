"""Fleet link pieces in-process: codec round trips, HMAC envelopes, key files, clock monitor."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.records import OdometrySample, RangeSample
from runtime.estimator.estimates import PairEstimate
from runtime.fleet.auth import KeyFileError, Signer, Verifier, load_key, write_key
from runtime.fleet.clock import ClockMonitor
from runtime.fleet.codec import (
    CODEC_VERSION,
    CodecError,
    DeviceHealth,
    RobotHealth,
    decode_estimates,
    decode_health,
    decode_odometry,
    decode_ranges,
    encode_estimates,
    encode_health,
    encode_odometry,
    encode_ranges,
)

KEY = bytes(range(32))
KE = "relpose/f/r1/ranges"


def test_ranges_round_trip_with_float64_ranges():
    samples = [
        RangeSample(3, 7, 4.123456789, -81.5, -79.25, 1234, None, 1_797_000_000_123_456_789),
        RangeSample(3, 8, 0.5, -90.0, -88.0, None, 4_000_000_000, 5),
    ]
    data = encode_ranges("robot1-uwb3", samples)
    assert len(data) == 2 + 1 + len("robot1-uwb3") + 2 + 2 * 36
    device, out = decode_ranges(data)
    assert device == "robot1-uwb3"
    for a, b in zip(samples, out, strict=True):
        assert (a.local_node_id, a.peer_node_id, a.host_time_ns) == (
            b.local_node_id, b.peer_node_id, b.host_time_ns,
        )  # fmt: skip
        assert (a.local_time_ms, a.system_time_ms) == (b.local_time_ms, b.system_time_ms)
        assert b.range_m == a.range_m and b.fp_rssi_db == a.fp_rssi_db


def test_odometry_and_estimates_round_trip_exactly():
    odo = [
        OdometrySample(1.5, 1.0, 2.0, 0.3, 0.01, 0.0, 0.001, tuple(float(i) for i in range(9)),
                       False, 10),
        OdometrySample(1.52, 1.0, 2.0, 0.3, 0.0, 0.0, 0.0, None, True, 11),
    ]  # fmt: skip
    assert decode_odometry(encode_odometry("robot1-odom", odo)) == ("robot1-odom", odo)
    est = [
        PairEstimate(5, "robot1", "robot2", "window", 1.0, -2.0, 0.5,
                     (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, math.inf), ("no_ranging",), True),
        PairEstimate(6, "robot2", "robot3", "pf", 0.1, 0.2, -3.0, (0.0,) * 9),
    ]  # fmt: skip
    assert decode_estimates(encode_estimates(est)) == est
    # a NaN pose (a buggy or hostile hub) is refused whole: the JSON outputs cannot write it
    nan = [est[0], PairEstimate(7, "robot1", "robot3", "pf", math.nan, 0.0, 0.0, (0.0,) * 9)]
    data = encode_estimates(nan)
    with pytest.raises(CodecError, match="non-finite pose"):
        decode_estimates(data)


def test_health_round_trip():
    h = RobotHealth("robot2", 12.5, (DeviceHealth("uwb4", True, 100, 0.25),
                                     DeviceHealth("odom", False, 0, None)), 42, 1)  # fmt: skip
    assert decode_health(encode_health(h)) == h


def test_health_counters_past_u32_round_trip():
    # 2**32 ranges is about 90 days of a robot at 550 ranges a second (a u32 stopped the member)
    big = 2**32 + 5
    h = RobotHealth("robot2", 8e6, (DeviceHealth("uwb4", True, big, 0.25),), big, 3)
    assert decode_health(encode_health(h)) == h


def test_codec_errors_name_the_byte():
    data = encode_ranges("d", [RangeSample(1, 2, 3.0, 0, 0, 1, 1, 1)])
    with pytest.raises(CodecError, match="byte 0: codec version 9"):
        decode_ranges(b"\x09" + data[1:])
    with pytest.raises(CodecError, match="byte 1: kind 1, expected 2"):
        decode_odometry(data)
    with pytest.raises(CodecError, match=r"byte 6: truncated"):
        decode_ranges(data[:-1])
    with pytest.raises(CodecError, match="trailing"):
        decode_ranges(data + b"x")
    with pytest.raises(ValueError, match="u32"):
        encode_ranges("d", [RangeSample(1, 2, 3.0, 0, 0, 2**32, None, 1)])


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 4), st.binary(max_size=300))
def test_decoders_raise_only_codec_errors(kind, body):
    data = bytes((CODEC_VERSION, kind)) + body  # valid header, arbitrary body
    for decode in (decode_ranges, decode_odometry, decode_health, decode_estimates):
        with contextlib.suppress(CodecError):
            decode(data)


class FakeClock:
    def __init__(self, t_ns: int = 1_000_000_000_000) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns


def test_envelope_accepts_authentic_and_rejects_each_kind():
    clock = FakeClock()
    signer = Signer(KEY, "r1", clock_ns=clock)
    v = Verifier(KEY, window_ns=2_000_000_000, clock_ns=clock)
    m1, m2 = signer.seal(KE, b"one"), signer.seal(KE, b"two")
    opened = v.open(KE, m1)
    assert opened is not None and opened.payload == b"one" and opened.publisher == "r1"
    assert opened.sequence == 1
    assert v.open(KE, m1) is None  # replay
    assert v.open(KE, m2).payload == b"two"
    assert v.open(KE, m1) is None  # older sequence of the same session
    assert v.open("relpose/f/r1/odometry", signer.seal(KE, b"x")) is None  # moved key
    bad = bytearray(signer.seal(KE, b"three"))
    bad[-33] ^= 0xFF  # last payload byte
    assert v.open(KE, bytes(bad)) is None
    assert v.open(KE, Signer(b"x" * 32, "r1", clock_ns=clock).seal(KE, b"forged")) is None
    assert v.open(KE, b"raw bytes, no envelope") is None
    assert v.open(KE, b"") is None
    clock.t_ns += 3_000_000_000
    assert v.open(KE, signer.seal(KE, b"fresh")) is not None
    old = Signer(KEY, "r1", clock_ns=lambda: clock.t_ns - 2_500_000_000).seal(KE, b"old")
    assert v.open(KE, old) is None
    c = v.counters
    assert (c["accepted"], c["replayed"], c["bad_mac"], c["unauthenticated"], c["stale"]) == (
        3, 2, 3, 2, 1,
    )  # fmt: skip


def test_restarted_publisher_gets_a_new_session_and_is_accepted():
    clock = FakeClock()
    v = Verifier(KEY, clock_ns=clock)
    first = Signer(KEY, "r2", clock_ns=clock)
    for _ in range(5):
        assert v.open(KE, first.seal(KE, b"a")) is not None
    again = Signer(KEY, "r2", clock_ns=clock)  # sequence restarts at 1
    assert again.session_id != first.session_id
    assert v.open(KE, again.seal(KE, b"b")).sequence == 1


def test_forgotten_sessions_cannot_be_replayed():
    clock = FakeClock()
    v = Verifier(KEY, window_ns=1_000_000_000, clock_ns=clock)
    s = Signer(KEY, "r3", clock_ns=clock)
    m = s.seal(KE, b"a")
    assert v.open(KE, m) is not None
    clock.t_ns += 2_100_000_000
    assert v.open(KE, Signer(KEY, "r4", clock_ns=clock).seal(KE, b"b")) is not None  # prunes
    assert v.sessions() == 1
    assert v.open(KE, m) is None and v.counters["stale"] == 1


def test_a_restarted_receiver_does_not_accept_what_it_accepted_before():
    """A receiver keeps no record across a restart: what was sealed before it started (less
    a slack for clock offsets and transit) is stale, so a captured message cannot pass
    again within its window."""
    clock = FakeClock()
    signer = Signer(KEY, "r1", clock_ns=clock)
    captured = signer.seal(KE, b"a")
    v = Verifier(KEY, clock_ns=clock)
    assert v.open(KE, captured) is not None and v.open(KE, captured) is None  # a replay
    clock.t_ns += 3_000_000_000  # the receiver restarts, 3 s later: inside the 5 s window
    restarted = Verifier(KEY, clock_ns=clock)
    assert restarted.open(KE, captured) is None and restarted.counters["stale"] == 1
    in_transit = Signer(KEY, "r1", clock_ns=lambda: clock.t_ns - 200_000_000).seal(KE, b"b")
    assert restarted.open(KE, in_transit) is not None  # sealed 0.2 s before: the slack
    assert restarted.open(KE, signer.seal(KE, b"c")) is not None


def test_a_wall_clock_step_back_after_start_stalls_nothing_for_long():
    """The start check lasts one window (on the monotonic clock): after an NTP step back, the
    fleet's messages, sealed on the stepped clock, are accepted again once it is over."""
    clock = FakeClock()
    v = Verifier(KEY, window_ns=1_000_000_000, start_slack_ns=100_000_000, clock_ns=clock)
    signer = Signer(KEY, "r1", clock_ns=clock)
    clock.t_ns -= 60_000_000_000  # every clock steps back a minute
    assert v.open(KE, signer.seal(KE, b"a")) is None  # within the start check: before start
    time.sleep(1.2)  # the start check (window + slack) is over
    assert v.open(KE, signer.seal(KE, b"b")) is not None


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 199), st.integers(1, 255))
def test_any_changed_byte_is_rejected(payload, pos, flip):
    clock = FakeClock()
    message = bytearray(Signer(KEY, "r1", clock_ns=clock).seal(KE, payload))
    message[pos % len(message)] ^= flip
    assert Verifier(KEY, clock_ns=clock).open(KE, bytes(message)) is None


def test_key_file_permissions_and_length(tmp_path):
    path = tmp_path / "fleet.key"
    write_key(path)
    assert (path.stat().st_mode & 0o777) == 0o600
    assert len(load_key(path)) == 32
    with pytest.raises(FileExistsError):
        write_key(path)
    path.chmod(0o640)
    with pytest.raises(KeyFileError, match=r"fleet.key: mode 0640"):
        load_key(path)
    short = tmp_path / "short.key"
    short.write_bytes(b"tooshort")
    short.chmod(0o600)
    with pytest.raises(KeyFileError, match="8 bytes, need >= 16"):
        load_key(short)
    with pytest.raises(KeyFileError, match=r"missing\.key: cannot read"):
        load_key(tmp_path / "missing.key")


def test_clock_monitor_flags_offsets_above_the_limit():
    rng = np.random.default_rng(0)
    mon = ClockMonitor(limit_s=0.05)
    for k in range(200):
        received = 1_000_000_000 + k * 20_000_000
        latency = int(rng.uniform(0.2e6, 5e6))  # 0.2-5 ms
        mon.observe("good", received - latency + 1_000_000, received)  # 1 ms ahead
        mon.observe("fast", received - latency + 80_000_000, received)  # 80 ms ahead
        mon.observe("slow", received - latency - 120_000_000, received)  # 120 ms behind
    off = mon.offsets_s()
    assert off["good"] == pytest.approx(0.001, abs=0.0005)
    assert off["fast"] == pytest.approx(0.080, abs=0.0005)
    assert off["slow"] == pytest.approx(-0.120, abs=0.0005)
    assert mon.flagged() == {"fast", "slow"}
    assert mon.offset_s("never") is None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120), st.booleans())
def test_verifier_never_raises_on_arbitrary_bytes(data, with_magic):
    message = (b"RZ\x01" + data) if with_magic else data
    v = Verifier(KEY, clock_ns=FakeClock())
    assert v.open(KE, message) is None
    assert v.counters["unauthenticated"] + v.counters["bad_mac"] == 1


def test_a_publisher_not_heard_for_a_minute_is_forgotten_by_the_clock_monitor():
    """A robot removed or renamed (here "old", 1 s ahead) is not flagged, nor kept, for ever:
    once the newest arrival is a minute past its last, it is gone."""
    mon = ClockMonitor(limit_s=0.05)
    t = 10**12
    mon.observe("old", t + 1_000_000_000, t)
    mon.observe("a", t, t)
    assert mon.flagged() == {"old"}
    mon.observe("a", t + 59 * 10**9, t + 59 * 10**9)
    assert mon.flagged() == {"old"}
    mon.observe("a", t + 61 * 10**9, t + 61 * 10**9)
    assert mon.flagged() == set() and set(mon.offsets_s()) == {"a"}
