"""MAVLink odometry driver: message sets, frame conversion, discontinuities, diagnosis, UDP."""

from __future__ import annotations

import errno
import math
import os
import socket
import struct
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before any pymavlink import (mavlink-odometry.md §3)

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink2

from drivers.base import make_decoder
from drivers.mavlink_odometry import (
    MavlinkOdometryDecoder,
    MavlinkOdometryEncoder,
    ned_to_planar,
    quaternion_yaw,
)
from drivers.net_sources import UdpSource
from drivers.ports import PortBusyError, PortReader, open_port
from drivers.recording import RecordingReader, decode_recording
from drivers.serial_odometry import arc_increment
from drivers.tlog import TlogError, export_tlog, import_tlog, iter_tlog
from runtime.geometry import between, compose

UNKNOWN_COV = [math.nan] + [0.0] * 20

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def mavlink2_common():
    """MAVLink 2 + common for the whole process, as the driver package sets it."""
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("common")
    assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == "2.0"
    yield


def _enc(sysid: int = 1, compid: int = 1) -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def _yaw_q(psi: float) -> list[float]:
    return [math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)]


def _odometry(enc, t_s, x, y, psi, reset=0, vcov=None, frame=None, quality=0) -> bytes:
    return enc.odometry_encode(
        round(t_s * 1e6),
        frame if frame is not None else mavlink2.MAV_FRAME_LOCAL_NED,
        mavlink2.MAV_FRAME_BODY_FRD,
        x,
        y,
        0.0,
        _yaw_q(psi),
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        UNKNOWN_COV,
        vcov if vcov is not None else UNKNOWN_COV,
        reset_counter=reset,
        quality=quality,
    ).pack(enc)


def _decode_all(dec, data: bytes, host_time_ns: int = 0):
    return [it.sample for it in dec.feed(data, host_time_ns)]


# ------------------------------------------------------------------------------ conversion


def test_worked_check_of_the_spec_heading_east_moving_east_is_forward():
    a = ned_to_planar(0.0, 0.0, math.pi / 2)
    b = ned_to_planar(0.0, 1.0, math.pi / 2)
    np.testing.assert_allclose(between(a, b), [1.0, 0.0, 0.0], atol=1e-12)
    assert a[2] == pytest.approx(-math.pi / 2)


def test_quaternion_yaw_matches_pymavlink_euler_convention():
    from pymavlink.quaternion import Quaternion

    for psi in (-3.0, -1.0, 0.0, 0.5, 2.9):
        q = Quaternion([0.1, -0.05, psi])  # roll, pitch, yaw
        assert quaternion_yaw(list(q.q)) == pytest.approx(psi, abs=1e-9)


def _ned_square(side_m: float = 2.0, step_m: float = 0.25, turn_steps: int = 6):
    """(north, east, yaw) poses of a closed square with four right turns (clockwise from
    above): yaw increases in NED."""
    poses = [(0.0, 0.0, 0.0)]
    n = e = psi = 0.0
    for _ in range(4):
        for _ in range(round(side_m / step_m)):
            n += step_m * math.cos(psi)
            e += step_m * math.sin(psi)
            poses.append((n, e, psi))
        for _ in range(turn_steps):
            psi = math.remainder(psi + (math.pi / 2) / turn_steps, 2 * math.pi)
            poses.append((n, e, psi))
    return poses


def _square_bytes(message_set: str, wheel_base_m: float = 0.4) -> bytes:
    """The NED square encoded directly with pymavlink (independent of our encoder)."""
    enc = _enc()
    out = bytearray()
    left = right = 0.0
    prev = None
    for k, (n, e, psi) in enumerate(_ned_square()):
        t = 0.1 * k
        if message_set == "odometry":
            out += _odometry(enc, t, n, e, psi)
        elif message_set == "local_position_ned":
            ms = round(t * 1000)
            out += enc.attitude_encode(ms, 0.0, 0.0, psi, 0.0, 0.0, 0.0).pack(enc)
            out += enc.local_position_ned_encode(ms, n, e, 0.0, 0.0, 0.0, 0.0).pack(enc)
        else:
            if prev is not None:
                ds = math.hypot(n - prev[0], e - prev[1])
                dpsi = math.remainder(psi - prev[2], 2 * math.pi)  # + = right turn
                left += ds + 0.5 * wheel_base_m * dpsi
                right += ds - 0.5 * wheel_base_m * dpsi
            out += enc.wheel_distance_encode(round(t * 1e6), 2, [left, right] + [0.0] * 14).pack(
                enc
            )
        prev = (n, e, psi)
    return bytes(out)


@pytest.mark.parametrize("message_set", ["odometry", "local_position_ned", "wheel_distance"])
def test_closed_square_in_ned_returns_to_origin_turning_clockwise(message_set):
    dec = MavlinkOdometryDecoder(message_set, wheel_base_m=0.4, max_gap_s=1.0)
    samples = _decode_all(dec, _square_bytes(message_set))
    assert len(samples) == len(_ned_square())
    assert samples[0].discontinuity and not any(s.discontinuity for s in samples[1:])
    pose = np.array([samples[0].x_m, samples[0].y_m, samples[0].theta_rad])
    for s in samples[1:]:
        pose = compose(pose, [s.dx_m, s.dy_m, s.dtheta_rad])
    np.testing.assert_allclose(pose, [samples[0].x_m, samples[0].y_m, 0.0], atol=1e-5)
    turns = [s.dtheta_rad for s in samples if abs(s.dtheta_rad) > 1e-6]
    assert len(turns) == 24 and all(d < 0 for d in turns)  # right turns are negative dθ
    assert sum(turns) == pytest.approx(-2 * math.pi, abs=1e-5)
    # first leg is straight ahead; after the first right turn the robot drives towards -y
    leg = round(2.0 / 0.25)
    assert samples[1].dx_m == pytest.approx(0.25, abs=1e-6) and abs(samples[1].dy_m) < 1e-6
    if message_set != "wheel_distance":
        after_turn = samples[leg + 6 + 2]
        assert after_turn.y_m < samples[leg + 6].y_m - 0.2  # moving right = towards -y


# ------------------------------------------------------------------------------ round trips


def _trajectory(n: int = 60):
    """A smooth planar path of circular arcs with left and right turns (x fwd, y left, θ CCW)."""
    poses = [np.zeros(3)]
    for k in range(1, n):
        v, w = 0.3, 0.8 * math.sin(0.2 * k)
        poses.append(compose(poses[-1], arc_increment(v * 0.05, w * 0.05)))
    return [(0.05 * k, *p) for k, p in enumerate(poses)]


@pytest.mark.parametrize("message_set", ["odometry", "local_position_ned", "wheel_distance"])
def test_round_trip_through_encoder_and_decoder(message_set):
    traj = _trajectory()
    enc = MavlinkOdometryEncoder(message_set, system_id=3, component_id=7, wheel_base_m=0.35)
    dec = MavlinkOdometryDecoder(message_set, system_id=3, component_id=7, wheel_base_m=0.35)
    samples = []
    for k, (t, x, y, th) in enumerate(traj):
        samples += _decode_all(dec, enc.encode(t, x, y, th), 1000 + k)
    assert len(samples) == len(traj)
    assert [s.host_time_ns for s in samples] == [1000 + k for k in range(len(traj))]
    for s, (t, x, y, th), prev in zip(samples[1:], traj[1:], traj, strict=False):
        np.testing.assert_allclose(
            [s.dx_m, s.dy_m, s.dtheta_rad], between(prev[1:], (x, y, th)), atol=2e-6
        )
        assert s.t_s == pytest.approx(t, abs=1e-3)
        if message_set != "wheel_distance":  # absolute sources report the source's pose
            np.testing.assert_allclose([s.x_m, s.y_m, s.theta_rad], [x, y, th], atol=2e-6)
    assert dec.problems() == []


def test_lpn_before_attitude_is_paired_when_attitude_arrives():
    enc = _enc()
    dec = MavlinkOdometryDecoder("local_position_ned")
    assert dec.feed(enc.local_position_ned_encode(100, 1.0, 2.0, 0, 0, 0, 0).pack(enc), 5) == []
    (item,) = dec.feed(enc.attitude_encode(100, 0, 0, 0.3, 0, 0, 0).pack(enc), 6)
    s = item.sample
    assert (s.x_m, s.y_m, s.theta_rad) == pytest.approx((1.0, -2.0, -0.3), abs=1e-6)
    assert s.host_time_ns == 5


def test_lpn_takes_the_closest_attitude_not_the_last_one_before_it():
    # ATTITUDE at 100 ms, LPN at 120 ms, ATTITUDE at 120 ms: the yaw is the second's (it took
    # the first's, a whole stream period old)
    enc = _enc()
    dec = MavlinkOdometryDecoder("local_position_ned")
    assert dec.feed(enc.attitude_encode(100, 0, 0, 0.0, 0, 0, 0).pack(enc), 1) == []
    assert dec.feed(enc.local_position_ned_encode(120, 1.0, 0.0, 0, 0, 0, 0).pack(enc), 2) == []
    (item,) = dec.feed(enc.attitude_encode(120, 0, 0, 0.5, 0, 0, 0).pack(enc), 3)
    assert (item.sample.t_s, item.sample.theta_rad, item.sample.host_time_ns) == pytest.approx(
        (0.12, -0.5, 2)
    )
    # ATTITUDE at 200, then two LPNs (no ATTITUDE between): the second settles the first with
    # the ATTITUDE at 200, the closest known, and an ATTITUDE after it pairs at once
    assert dec.feed(enc.attitude_encode(200, 0, 0, 0.2, 0, 0, 0).pack(enc), 4) == []
    assert dec.feed(enc.local_position_ned_encode(210, 2.0, 0.0, 0, 0, 0, 0).pack(enc), 5) == []
    (first,) = dec.feed(enc.local_position_ned_encode(230, 3.0, 0.0, 0, 0, 0, 0).pack(enc), 6)
    assert (first.sample.t_s, first.sample.theta_rad) == pytest.approx((0.21, -0.2))
    (second,) = dec.feed(enc.attitude_encode(240, 0, 0, 0.4, 0, 0, 0).pack(enc), 7)
    assert (second.sample.t_s, second.sample.theta_rad) == pytest.approx((0.23, -0.4))
    assert dec.counters()["unpaired"] == 0


def test_a_waiting_lpn_takes_the_earlier_attitude_when_it_is_the_closer():
    # ATTITUDE at 100 ms, LPN at 105 ms (waits), ATTITUDE at 190 ms: both within the 0.1 s
    # pairing age, the one 5 ms away gives the yaw, not the newer one 85 ms away
    enc = _enc()
    dec = MavlinkOdometryDecoder("local_position_ned")
    assert dec.feed(enc.attitude_encode(100, 0, 0, 0.3, 0, 0, 0).pack(enc), 1) == []
    assert dec.feed(enc.local_position_ned_encode(105, 1.0, 0.0, 0, 0, 0, 0).pack(enc), 2) == []
    (item,) = dec.feed(enc.attitude_encode(190, 0, 0, 0.9, 0, 0, 0).pack(enc), 3)
    assert (item.sample.t_s, item.sample.theta_rad) == pytest.approx((0.105, -0.3))


def test_odometry_enu_and_flu_frames_are_used_unflipped_and_others_diagnosed():
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    (s,) = _decode_all(dec, _odometry(enc, 0.0, 1.0, 2.0, 0.4, frame=21))
    assert (s.x_m, s.y_m, s.theta_rad) == pytest.approx((1.0, 2.0, 0.4), abs=1e-6)
    assert _decode_all(dec, _odometry(enc, 0.1, 1.0, 2.0, 0.4, frame=12)) == []
    assert dec.counters()["unsupported_frame"] == 1
    assert "MAV_FRAME_BODY_FRD" in " ".join(dec.problems())


# ------------------------------------------------------------------------------ covariance


def test_covariance_from_velocity_covariance_else_default_else_none():
    enc = _enc()
    vcov = [0.0] * 21
    vcov[0], vcov[1], vcov[5], vcov[6], vcov[10], vcov[20] = 0.04, 0.01, 0.002, 0.09, 0.003, 0.25
    dec = MavlinkOdometryDecoder("odometry", default_covariance=[1e-4, 2e-4, 3e-4])
    _decode_all(dec, _odometry(enc, 0.0, 0, 0, 0, vcov=vcov))
    (s,) = _decode_all(dec, _odometry(enc, 0.5, 0.1, 0, 0, vcov=vcov))
    cov = np.array(s.covariance).reshape(3, 3)
    sign = np.array([[1, -1, -1], [-1, 1, 1], [-1, 1, 1]])  # S Σ S, S = diag(1, -1, -1)
    expect = (
        0.25 * sign * np.array([[0.04, 0.01, 0.002], [0.01, 0.09, 0.003], [0.002, 0.003, 0.25]])
    )
    np.testing.assert_allclose(cov, expect, rtol=1e-6)
    (s2,) = _decode_all(dec, _odometry(enc, 0.6, 0.2, 0, 0))
    assert s2.covariance == pytest.approx((1e-4, 0, 0, 0, 2e-4, 0, 0, 0, 3e-4))
    plain = MavlinkOdometryDecoder("odometry")
    assert _decode_all(plain, _odometry(enc, 0.0, 0, 0, 0))[0].covariance is None
    with pytest.raises(ValueError, match="default_covariance"):
        MavlinkOdometryDecoder(default_covariance=[1.0, 2.0])


def _odometry_frames(enc, t_s, x, y, psi, frame, child, vcov) -> bytes:
    return enc.odometry_encode(
        round(t_s * 1e6), frame, child, x, y, 0.0, _yaw_q(psi), *[0.0] * 6, UNKNOWN_COV, vcov
    ).pack(enc)


def _vcov21(planar: np.ndarray) -> list[float]:
    """A 21-float upper-triangle 6x6 velocity covariance with ``planar`` as its (vx, vy, ωz)
    block and unit variances elsewhere."""
    full = np.eye(6)
    idx = [0, 1, 5]
    full[np.ix_(idx, idx)] = planar
    return [full[r, c] for r in range(6) for c in range(r, 6)]


VCOV = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, 0.003], [0.002, 0.003, 0.25]])


def test_covariance_of_a_twist_in_body_ned_is_flipped_as_body_frd():
    # spec table: BODY_NED (8) as child_frame_id means velocities as BODY_FRD
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    frames = [
        _odometry_frames(enc, t, x, 0.0, 0.0, mavlink2.MAV_FRAME_LOCAL_NED, 8, _vcov21(VCOV))
        for t, x in ((0.0, 0.0), (0.5, 0.1))
    ]
    s = _decode_all(dec, b"".join(frames))[1]
    flip = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(
        np.reshape(s.covariance, (3, 3)), 0.25 * flip @ VCOV @ flip, rtol=1e-6
    )


def test_covariance_of_a_twist_in_local_flu_is_rotated_into_the_body_frame():
    # earth-fixed FLU axes: the body-frame increment is Rᵀ(θ) v dt, so Σ_inc = dt² Rᵀ Σ_v R
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    theta = math.pi / 4
    flu = mavlink2.MAV_FRAME_LOCAL_FLU
    frames = [
        _odometry_frames(enc, t, x, 0.0, theta, flu, flu, _vcov21(VCOV))
        for t, x in ((0.0, 0.0), (0.5, 0.1))
    ]
    s = _decode_all(dec, b"".join(frames))[1]
    assert s.theta_rad == pytest.approx(theta)
    c, sn = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])  # body → earth axes
    np.testing.assert_allclose(
        np.reshape(s.covariance, (3, 3)), 0.25 * rot.T @ VCOV @ rot, rtol=1e-6
    )


# ------------------------------------------------------------------------------ discontinuities


def test_reset_counter_change_including_wrap_is_a_discontinuity():
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    data = b"".join(
        [
            _odometry(enc, 0.0, 0.0, 0.0, 0.0, reset=255),
            _odometry(enc, 0.1, 0.1, 0.0, 0.0, reset=255),
            _odometry(enc, 0.2, 5.0, 3.0, 1.0, reset=0),  # estimator reset: jump, counter wraps
            _odometry(enc, 0.3, 5.1, 3.0, 1.0, reset=0),
        ]
    )
    items = dec.feed(data, 0)
    assert [it.reason for it in items] == ["start", None, "reset_counter", None]
    jump = items[2].sample
    assert jump.discontinuity and (jump.dx_m, jump.dy_m, jump.dtheta_rad) == (0.0, 0.0, 0.0)
    assert (jump.x_m, jump.y_m) == pytest.approx((5.0, -3.0))
    np.testing.assert_allclose(
        [items[3].sample.dx_m, items[3].sample.dy_m],
        [0.1 * math.cos(1.0), 0.1 * math.sin(1.0)],  # re-anchored on the post-reset pose
        atol=1e-6,
    )
    assert dec.to_json(items[2])["discontinuity"] is True
    assert dec.to_json(items[2])["discontinuity_reason"] == "reset_counter"
    assert "discontinuity" not in dec.to_json(items[3])


@pytest.mark.parametrize("message_set", ["odometry", "local_position_ned", "wheel_distance"])
def test_gap_and_time_backwards_are_discontinuities(message_set):
    enc = MavlinkOdometryEncoder(message_set, wheel_base_m=0.3)
    dec = MavlinkOdometryDecoder(message_set, wheel_base_m=0.3, max_gap_s=0.5)
    times = [0.0, 0.1, 0.2, 1.0, 1.1, 0.5, 0.6]  # gap of 0.8 s, then a reboot (time back)
    items = []
    for i, t in enumerate(times):
        items += dec.feed(enc.encode(t, 0.1 * i, 0.0, 0.0), i)
    assert [it.reason for it in items] == ["start", None, None, "gap", None, "time_backwards", None]
    for it in items:
        if it.sample.discontinuity:
            assert (it.sample.dx_m, it.sample.dy_m, it.sample.dtheta_rad) == (0.0, 0.0, 0.0)
        else:
            assert it.sample.dx_m == pytest.approx(0.1, abs=1e-6)
    assert dec.counters()["discontinuities"] == 3


def test_mark_discontinuity_after_reconnect():
    enc = MavlinkOdometryEncoder("odometry")
    dec = MavlinkOdometryDecoder("odometry")
    dec.feed(enc.encode(0.0, 0, 0, 0), 0)
    dec.mark_discontinuity("reconnect")
    (it,) = dec.feed(enc.encode(0.1, 0.1, 0, 0), 1)
    assert it.reason == "reconnect" and it.sample.dx_m == 0.0


def test_a_reconnect_drops_the_old_streams_unfinished_frame():
    enc = MavlinkOdometryEncoder("odometry")
    dec = MavlinkOdometryDecoder("odometry")
    dec.feed(enc.encode(0.0, 0, 0, 0), 0)
    cut = enc.encode(0.1, 0.1, 0, 0)[:20]  # unplugged mid-frame
    assert dec.feed(cut, 1) == []
    dec.mark_discontinuity("reconnect")
    assert dec.counters()["bytes_discarded"] == 20  # dropped now, not joined to what comes
    (it,) = dec.feed(enc.encode(0.2, 0.3, 0, 0), 2)
    assert it.reason == "reconnect" and it.sample.x_m == pytest.approx(0.3)
    assert dec.counters()["crc_errors"] == 0


# A false MAVLink 2 header claiming 255 bytes: the frames after it wait until bytes show it false.
FALSE_START = bytes([0xFD, 0xFF, 0, 0, 0, 1, 1, 0x4B, 0x01, 0x00])


def test_a_reconnect_keeps_the_old_streams_frames_behind_a_false_start():
    """A complete frame waiting behind a false start when the port is lost was dropped with
    the unfinished bytes at the reconnect (found in review: 244 bytes discarded, the
    ODOMETRY at x = 0.1 lost); it comes with the next feed, before the new stream's."""
    enc = MavlinkOdometryEncoder("odometry")
    f0, f1, f2 = (enc.encode(0.1 * k, 0.1 * k, 0, 0) for k in range(3))
    dec = MavlinkOdometryDecoder("odometry")
    got = []
    for data, t in ((f0, 100), (FALSE_START + f1, 200), (None, 0), (f2, 300)):
        if data is None:
            dec.mark_discontinuity("reconnect")
            continue
        got += [
            (it.sample.host_time_ns, round(it.sample.x_m, 3), it.reason) for it in dec.feed(data, t)
        ]
    assert got == [(100, 0.0, "start"), (200, 0.1, None), (300, 0.2, "reconnect")]
    assert dec.counters()["bytes_discarded"] == len(FALSE_START)


def test_the_end_of_a_recording_keeps_the_frames_behind_a_false_start(tmp_path):
    """decode_recording (relpose decode, fleet journals) and export_tlog at the end of the
    input: the last frames behind a false start were lost (no finish, a flush that released
    only a held unknown-id frame)."""
    from drivers.recording import RecordingWriter

    enc = MavlinkOdometryEncoder("odometry")
    f0, f1 = (enc.encode(0.1 * k, 0.1 * k, 0, 0) for k in range(2))
    rec = tmp_path / "ap.mcap"
    with RecordingWriter(rec, metadata={"time_base": "unix"}) as writer:
        writer.add_device("ap", driver="mavlink", robot="r1", port="/dev/null")
        writer.write_chunk("ap", 100, f0)
        writer.write_chunk("ap", 200, FALSE_START + f1)
    decoded = list(decode_recording(RecordingReader(rec)))
    assert [(it.sample.host_time_ns, round(it.sample.x_m, 3)) for _, _, it in decoded] == [
        (100, 0.0),
        (200, 0.1),
    ]
    out = tmp_path / "ap.tlog"
    assert export_tlog(rec, out)["packets"] == 2
    assert [packet for _, packet in iter_tlog(out)] == [f0, f1]


# ------------------------------------------------------------------------------ diagnosis


def test_mavlink1_stream_is_diagnosed_by_name_and_never_raises(caplog):
    v1 = mavlink1.MAVLink(None, srcSystem=1, srcComponent=1)
    data = b"".join(
        bytes(v1.attitude_encode(10 * k, 0, 0, 0.1, 0, 0, 0).pack(v1))
        + bytes(v1.local_position_ned_encode(10 * k, 0.1 * k, 0, 0, 0, 0, 0).pack(v1))
        for k in range(5)
    )
    assert data[0] == 0xFE
    dec = MavlinkOdometryDecoder("local_position_ned")
    with caplog.at_level("WARNING"):
        assert dec.feed(data, 0) == []
        # the last frame is held until the next byte shows that another frame follows
        assert dec.counters()["mavlink1_frames"] == 9
        assert dec.feed(data, 0) == []
    assert dec.counters()["mavlink1_frames"] == 19
    (problem,) = dec.problems()
    assert "MAVLink 1" in problem and "0xFE" in problem and "needs MAVLink 2" in problem
    assert sum("MAVLink 1" in r.message for r in caplog.records) == 1  # logged once


def test_wrong_dialect_is_diagnosed_and_wanted_messages_still_decode():
    apm = ardupilotmega.MAVLink(None, srcSystem=1, srcComponent=1)
    ahrs = bytes(apm.ahrs_encode(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(apm))  # id 163
    dec = MavlinkOdometryDecoder("odometry")
    assert dec.feed(ahrs * 3, 0) == []
    problems = dec.problems()
    assert any("unknown to the MAVLink 2 'common' dialect" in p and "163" in p for p in problems)
    enc = _enc()
    assert len(dec.feed(_odometry(enc, 0.0, 0, 0, 0) + ahrs, 1)) == 1
    # the unknown frame ending a chunk is counted once the next chunk shows a packet follows
    assert dec.counters()["unknown_msgid"] == 3  # and the last one is held back


def test_a_reconnect_drops_a_held_unknown_id_frame():
    """An unknown-id frame ending the old stream is held for the byte after it; a reconnect
    drops it (counted in bytes_discarded) instead of releasing it: no byte of its own stream
    vouches for it. The end of the input still releases it."""
    apm = ardupilotmega.MAVLink(None, srcSystem=1, srcComponent=1)
    ahrs = bytes(apm.ahrs_encode(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(apm))  # id 163
    dec = MavlinkOdometryDecoder("odometry")
    dec.feed(ahrs, 0)
    dec.mark_discontinuity("reconnect")
    assert dec.counters()["bytes_discarded"] == len(ahrs)
    assert dec.counters().get("unknown_msgid", 0) == 0
    end = MavlinkOdometryDecoder("odometry")
    end.feed(ahrs, 0)
    end.finish(0)
    assert end.counters()["unknown_msgid"] == 1 and not end.counters().get("bytes_discarded")


def test_wanted_messages_missing_names_what_arrived():
    enc = _enc()
    dec = MavlinkOdometryDecoder("wheel_distance", wheel_base_m=0.3)
    dec.feed(_odometry(enc, 0.0, 0, 0, 0), 0)
    (problem,) = dec.problems()
    assert "no WHEEL_DISTANCE messages" in problem and "ODOMETRY" in problem


def test_wheel_count_too_small_is_diagnosed():
    enc = _enc()
    dec = MavlinkOdometryDecoder("wheel_distance", wheel_base_m=0.3, wheel_indices=(1, 2))
    dec.feed(enc.wheel_distance_encode(0, 2, [0.0] * 16).pack(enc), 0)
    assert dec.counters()["wheel_count_short"] == 1
    assert "wheel_indices (1, 2)" in dec.problems()[0]


def test_filter_by_source_system_and_component():
    a, b, c = _enc(1, 1), _enc(2, 1), _enc(2, 5)
    data = b"".join(
        _odometry(e, 0.1 * k, 0.1 * k * (i + 1), 0, 0)
        for k in range(4)
        for i, e in enumerate((a, b, c))
    )
    dec = MavlinkOdometryDecoder("odometry", system_id=2, component_id=1)
    samples = _decode_all(dec, data)
    assert len(samples) == 4 and samples[-1].x_m == pytest.approx(0.6)
    assert dec.counters()["filtered_source"] == 8


# ------------------------------------------------------------------------------ bad bytes


def test_corrupted_packet_is_counted_and_the_stream_resynchronises():
    enc = _enc()
    good = [_odometry(enc, 0.1 * k, 0.1 * k, 0, 0) for k in range(4)]
    bad = bytearray(good[1])
    bad[20] ^= 0xFF
    # a stray 0xFD with a long length field in front of a valid packet must not swallow it
    data = b"\x00\xfd\xff\x00" + good[0] + bytes(bad) + good[2] + good[3]
    dec = MavlinkOdometryDecoder("odometry")
    samples = _decode_all(dec, data)
    assert [round(s.x_m, 3) for s in samples] == [0.0, 0.2, 0.3]
    c = dec.counters()
    assert c["crc_errors"] >= 1 and c["bytes_discarded"] > 0
    assert any("CRC" in p for p in dec.problems())


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=600), st.integers(min_value=1, max_value=64))
def test_feed_never_raises_and_chunking_does_not_matter(noise, size):
    enc = MavlinkOdometryEncoder("odometry")
    packets = b"".join(enc.encode(0.1 * k, 0.1 * k, 0, 0) for k in range(3))
    stream = noise + packets
    whole = MavlinkOdometryDecoder("odometry")
    ref = _decode_all(whole, stream)
    split = MavlinkOdometryDecoder("odometry")
    got = []
    for i in range(0, len(stream), size):
        got += _decode_all(split, stream[i : i + size])
    assert [(s.t_s, s.x_m) for s in got] == [(s.t_s, s.x_m) for s in ref]


def test_make_decoder_with_config_options():
    dec = make_decoder(
        "mavlink",
        {"message_set": "wheel_distance", "wheel_base_m": 0.3, "wheel_indices": [2, 3]},
    )
    assert isinstance(dec, MavlinkOdometryDecoder) and dec.wheel_indices == (2, 3)
    with pytest.raises(ValueError, match="message_set"):
        make_decoder("mavlink", {"message_set": "gps"})
    with pytest.raises(ValueError, match="wheel_base_m"):
        make_decoder("mavlink", {"message_set": "wheel_distance"})


# ------------------------------------------------------------------------------ UDP with pymavlink


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _collect(url: str, decoder) -> tuple[PortReader, list, threading.Lock]:
    items: list = []
    lock = threading.Lock()

    def on_chunk(data: bytes, host_time_ns: int) -> None:
        with lock:
            items.extend(decoder.feed(data, host_time_ns))

    reader = PortReader(url, on_chunk, name="odom")
    reader.start()
    return reader, items, lock


def _wait(pred, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_a_second_udpin_listener_on_one_port_is_refused_not_silently_preferred():
    port = _free_udp_port()
    first = open_port(f"udpin:127.0.0.1:{port}")
    try:
        with pytest.raises(PortBusyError, match=f"UDP port {port} is already bound"):
            open_port(f"udpin:127.0.0.1:{port}")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(b"hello", ("127.0.0.1", port))
        assert _wait(lambda: first.read() == b"hello")  # the first listener keeps its data
    finally:
        first.close()


def test_udpin_end_to_end_with_pymavlink_sender():
    port = _free_udp_port()
    dec = MavlinkOdometryDecoder("odometry", system_id=1)
    reader, items, lock = _collect(f"udpin:127.0.0.1:{port}", dec)
    try:
        assert _wait(lambda: reader.stats()["connected"])
        ap = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=1, source_component=1, dialect="common"
        )
        for k in range(20):
            ap.mav.odometry_send(
                k * 20_000,
                1,
                12,
                0.01 * k,
                0.0,
                0.0,
                [1, 0, 0, 0],
                0.5,
                0,
                0,
                0,
                0,
                0,
                UNKNOWN_COV,
                UNKNOWN_COV,
            )
        assert _wait(lambda: len(items) == 20)
        ap.close()
    finally:
        reader.stop()
    with lock:
        assert [round(it.sample.x_m, 3) for it in items] == [0.01 * k for k in range(20)]
        assert all(it.sample.dx_m == pytest.approx(0.01, abs=1e-6) for it in items[1:])


def test_udpout_sends_heartbeat_so_a_listening_autopilot_replies():
    ap = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, dialect="common")
    port = ap.port.getsockname()[1]
    dec = MavlinkOdometryDecoder("local_position_ned")
    reader, items, _ = _collect(f"udpout:127.0.0.1:{port}", dec)
    try:
        hb = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
        assert hb is not None and hb.get_srcComponent() == 191
        for k in range(5):
            ap.mav.attitude_send(100 * k, 0, 0, 0.0, 0, 0, 0)
            ap.mav.local_position_ned_send(100 * k, 0.1 * k, 0, 0, 0, 0, 0)
        assert _wait(lambda: len(items) == 5)
    finally:
        reader.stop()
        ap.close()


def test_tcp_source_reads_and_raises_on_close():
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    enc = MavlinkOdometryEncoder("odometry")
    src = open_port(f"tcp:127.0.0.1:{port}")
    conn, _ = srv.accept()
    conn.sendall(enc.encode(0.0, 1.0, 0, 0))
    dec = MavlinkOdometryDecoder("odometry")
    got = []
    assert _wait(lambda: bool(got.extend(dec.feed(src.read(4096), 0)) or got))
    conn.close()
    with pytest.raises(ConnectionError):
        for _ in range(100):
            src.read(4096)
    src.close()
    srv.close()


def test_tcp_source_notices_a_peer_that_vanished_without_closing():
    srv = socket.create_server(("127.0.0.1", 0))
    src = open_port(f"tcp:127.0.0.1:{srv.getsockname()[1]}")
    conn, _ = srv.accept()
    try:
        sock = src._sock
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE) == 1
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE) == 2
        assert src.read(4096) == b""  # the read timeout: nothing yet, still connected

        class _KeepaliveGaveUp:  # no packet can be dropped here: recv's error when it does
            def recv(self, size: int) -> bytes:
                raise TimeoutError(errno.ETIMEDOUT, "Connection timed out")

        src._sock = _KeepaliveGaveUp()
        with pytest.raises(ConnectionError, match="stopped answering keepalive"):
            src.read(4096)
        src._sock = sock
    finally:
        src.close()
        conn.close()
        srv.close()


def test_udp_datagram_longer_than_a_read_loses_no_byte():
    # 40 ODOMETRY messages in one datagram (9.6 kB) read 4096 bytes at a time, as the port
    # reader does: before, each read kept its first 4096 bytes and dropped the rest
    src = UdpSource("udpin:127.0.0.1:0")
    port = src._sock.getsockname()[1]
    enc = MavlinkOdometryEncoder("odometry")
    blob = b"".join(enc.encode(0.01 * k, 0.0, 0, 0) for k in range(40))
    assert len(blob) > 2 * 4096
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.sendto(blob, ("127.0.0.1", port))
        tx.sendto(b"next", ("127.0.0.1", port))
    pieces = []
    deadline = time.monotonic() + 5.0
    while sum(map(len, pieces)) < len(blob) + 4 and time.monotonic() < deadline:
        piece = src.read(4096)
        if piece:
            pieces.append(piece)
    src.close()
    got = b"".join(pieces)
    assert [len(p) for p in pieces[:3]] == [4096, 4096, len(blob) - 8192]
    assert got == blob + b"next" and src.datagrams == 2
    dec = MavlinkOdometryDecoder("odometry")
    assert len(dec.feed(got[: len(blob)], 0)) == 40


def test_udp_source_url_errors_name_the_url():
    with pytest.raises(ValueError, match="udpin:nohost"):
        UdpSource("udpin:nohost")
    with pytest.raises(ValueError, match="port 'x'"):
        UdpSource("udpout:127.0.0.1:x")


# ------------------------------------------------------------------------------ tlog


def _write_tlog(path, packets_with_time) -> bytes:
    blob = b"".join(struct.pack(">Q", t_us) + p for t_us, p in packets_with_time)
    path.write_bytes(blob)
    return blob


def test_tlog_import_decode_export_round_trip(tmp_path):
    enc = MavlinkOdometryEncoder("odometry", system_id=4)
    t0_us = 1_750_000_000_000_000
    packets = [(t0_us + k * 20_000, enc.encode(0.02 * k, 0.01 * k, 0, 0)) for k in range(30)]
    tlog = tmp_path / "run.tlog"
    blob = _write_tlog(tlog, packets)
    damaged = tmp_path / "damaged.tlog"
    cut = len(struct.pack(">Q", 0) + packets[0][1])
    damaged.write_bytes(blob[:cut] + b"\x01\x02garbage" + blob[cut:] + blob[:5])
    counters: dict[str, int] = {}
    assert len(list(iter_tlog(damaged, counters))) == 30
    assert counters["bad_records"] == 2 and counters["bytes_skipped"] == 9 + 5

    rec = tmp_path / "run.mcap"
    stats = import_tlog(tlog, rec, device="ap", robot="r4", options={"system_id": 4})
    assert stats["records"] == 30
    reader = RecordingReader(rec)
    assert reader.devices["ap"].driver == "mavlink"
    decoded = list(decode_recording(reader))
    assert len(decoded) == 30
    assert decoded[5][1] == (t0_us + 5 * 20_000) * 1000
    assert decoded[-1][2].sample.x_m == pytest.approx(0.29)

    out = tmp_path / "back.tlog"
    assert export_tlog(rec, out)["packets"] == 30
    assert out.read_bytes() == blob


def test_tlog_url_replays_through_the_port_reader(tmp_path):
    enc = MavlinkOdometryEncoder("odometry")
    t0_us = 1_750_000_000_000_000
    tlog = tmp_path / "ap.tlog"
    _write_tlog(
        tlog, [(t0_us + k * 20_000, enc.encode(0.02 * k, 0.01 * k, 0, 0)) for k in range(25)]
    )
    dec = MavlinkOdometryDecoder("odometry")
    reader, items, lock = _collect(f"tlog:{tlog}?speed=10", dec)
    try:
        assert _wait(lambda: len(items) == 25)
    finally:
        reader.stop()
    with lock:
        assert items[-1].sample.x_m == pytest.approx(0.24)
        # replayed with the logged spacing / 10: 24 intervals of 2 ms at least
        assert items[-1].sample.host_time_ns - items[0].sample.host_time_ns >= 40_000_000
    with pytest.raises(ValueError, match="unknown parameter 'rate'"):
        open_port(f"tlog:{tlog}?rate=2")


def test_relpose_decode_jsonl_of_a_mavlink_recording(tmp_path):
    import json
    import subprocess
    import sys

    enc = MavlinkOdometryEncoder("wheel_distance", wheel_base_m=0.3)
    tlog = tmp_path / "w.tlog"
    t0_us = 1_750_000_000_000_000
    _write_tlog(
        tlog, [(t0_us + k * 50_000, enc.encode(0.05 * k, 0.01 * k, 0, 0)) for k in range(10)]
    )
    rec = tmp_path / "w.mcap"
    import_tlog(tlog, rec, options={"message_set": "wheel_distance", "wheel_base_m": 0.3})
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "decode", str(rec), "--jsonl"],
        capture_output=True,
        cwd=REPO,
        text=True,
        timeout=60,
        check=True,
    )
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(lines) == 10
    assert {"t", "x", "y", "theta", "dx", "dy", "dtheta"} <= set(lines[1])
    assert lines[0]["discontinuity"] is True and "discontinuity" not in lines[1]
    assert lines[-1]["x"] == pytest.approx(0.09) and lines[3]["dx"] == pytest.approx(0.01)


def test_signed_stream_is_verified_and_unsigned_or_foreign_packets_rejected(tmp_path):
    key = bytes(range(32))
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(key.hex() + "\n")
    signed = MavlinkOdometryEncoder("odometry", signing_key=key, signing_link_id=3)
    data = b"".join(signed.encode(0.1 * k, 0.1 * k, 0, 0) for k in range(3))
    assert data[2] & 0x01  # incompat flag: signed
    dec = MavlinkOdometryDecoder("odometry", signing_key_file=str(key_file))
    assert len(dec.feed(data, 0)) == 3
    unsigned = MavlinkOdometryEncoder("odometry")
    foreign = MavlinkOdometryEncoder("odometry", signing_key=bytes(32), signing_timestamp=10**9)
    assert dec.feed(unsigned.encode(0.4, 0.4, 0, 0) + foreign.encode(0.5, 0.5, 0, 0), 0) == []
    assert dec.counters()["signature_rejected"] == 2
    assert "rejected by MAVLink 2 signing" in " ".join(dec.problems())
    lenient = MavlinkOdometryDecoder(
        "odometry", signing_key_file=str(key_file), allow_unsigned=True
    )
    assert len(lenient.feed(unsigned.encode(0.0, 0, 0, 0), 0)) == 1
    (tmp_path / "short.key").write_bytes(b"abc")
    with pytest.raises(ValueError, match=r"short\.key"):
        MavlinkOdometryDecoder(signing_key_file=str(tmp_path / "short.key"))


def test_frames_total_advances_on_any_well_formed_frame_not_on_noise():
    dec = MavlinkOdometryDecoder("odometry")
    dec.feed(bytes(range(256)) * 2, 0)
    assert dec.frames_total == 0 and dec.bytes_total == 512
    v1 = mavlink1.MAVLink(None, srcSystem=1, srcComponent=1)
    dec.feed(bytes(v1.attitude_encode(0, 0, 0, 0, 0, 0, 0).pack(v1)), 0)
    enc = _enc()
    dec.feed(_odometry(enc, 0.0, 0, 0, 0), 0)
    assert dec.frames_total == 2 and dec.counters()["frames_total"] == 2


@settings(max_examples=100, deadline=None)
@given(
    st.tuples(*[st.floats(-50, 50)] * 2, st.floats(-math.pi, math.pi)),
    st.tuples(*[st.floats(-50, 50)] * 2, st.floats(-math.pi, math.pi)),
)
def test_planar_increment_is_the_frd_increment_with_y_and_yaw_negated(a, b):
    """In FRD body axes the step is R(ψa)^T (p_b - p_a); FLU flips its y and the yaw."""
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    _decode_all(dec, _odometry(enc, 0.0, *a))
    (s,) = _decode_all(dec, _odometry(enc, 0.1, *b))
    c, sn = math.cos(a[2]), math.sin(a[2])
    dn, de = b[0] - a[0], b[1] - a[1]
    fwd, right = c * dn + sn * de, -sn * dn + c * de
    dpsi = math.remainder(b[2] - a[2], 2 * math.pi)
    assert s.dx_m == pytest.approx(fwd, abs=1e-3)  # float32 positions on the wire
    assert s.dy_m == pytest.approx(-right, abs=1e-3)
    assert math.remainder(s.dtheta_rad + dpsi, 2 * math.pi) == pytest.approx(0.0, abs=1e-5)


def test_tlog_export_of_a_serial_recording_with_split_packets(tmp_path):
    from drivers.recording import RecordingWriter

    enc = MavlinkOdometryEncoder("local_position_ned")
    stream = b"".join(enc.encode(0.02 * k, 0.01 * k, 0, 0) for k in range(20))
    rec = tmp_path / "live.mcap"
    with RecordingWriter(rec) as w:
        w.add_device(
            "ap",
            driver="mavlink",
            robot="r1",
            port="/dev/ttyAMA0",
            baudrate=57600,
            options={"message_set": "local_position_ned"},
        )
        noisy = b"\x00\xfd\x05" + stream  # line noise with a false start byte first
        for i, off in enumerate(range(0, len(noisy), 37)):  # reads that split packets
            w.write_chunk("ap", 1_000_000 * i, noisy[off : off + 37])
    out = tmp_path / "live.tlog"
    # a live recording is on the monotonic clock: a tlog of its raw stamps would read as 1970
    # (days after boot, wrong for every tool that reads it), so the offset is required
    with pytest.raises(TlogError, match=r"monotonic clock .* pass unix_offset_ns"):
        export_tlog(rec, out)
    stats = export_tlog(rec, out, unix_offset_ns=1_700_000_000 * 10**9)
    assert stats["packets"] == 40 and stats["bytes_discarded"] == 3
    records = list(iter_tlog(out))
    assert len(records) == 40 and b"".join(p for _, p in records) == stream
    assert all(t >= 1_700_000_000 * 10**9 for t, _ in records)


def test_tlog_export_stamps_a_packet_behind_a_false_start_with_its_own_read(tmp_path):
    """export_tlog stamped each packet with the chunk being parsed when the parser returned
    it: a packet released only by a later chunk (behind a false start) got that chunk's
    time, 1 s late here (found in review); it gets the time of the read that brought it."""
    from drivers.recording import RecordingWriter

    enc = MavlinkOdometryEncoder("odometry")
    f0, f1, f2 = (enc.encode(0.1 * k, 0.1 * k, 0, 0) for k in range(3))
    t0_ns = 1_750_000_000 * 10**9
    rec = tmp_path / "ap.mcap"
    with RecordingWriter(rec, metadata={"time_base": "unix"}) as writer:
        writer.add_device("ap", driver="mavlink", robot="r1", port="/dev/null")
        for k, data in enumerate((f0, FALSE_START + f1, f2)):
            writer.write_chunk("ap", t0_ns + k * 10**9, data)
    out = tmp_path / "ap.tlog"
    assert export_tlog(rec, out)["packets"] == 3
    assert list(iter_tlog(out)) == [(t0_ns + k * 10**9, f) for k, f in enumerate((f0, f1, f2))]


def test_non_finite_positions_are_counted_and_skipped():
    enc = _enc()
    dec = MavlinkOdometryDecoder("local_position_ned")
    data = enc.attitude_encode(0, 0, 0, 0, 0, 0, 0).pack(enc)
    data += enc.local_position_ned_encode(0, math.nan, 0, 0, 0, 0, 0).pack(enc)
    data += enc.attitude_encode(20, 0, 0, 0, 0, 0, 0).pack(enc)
    data += enc.local_position_ned_encode(20, 1.0, 0, 0, 0, 0, 0).pack(enc)
    samples = _decode_all(dec, bytes(data))
    assert len(samples) == 1 and samples[0].x_m == 1.0 and samples[0].discontinuity
    assert dec.counters()["non_finite"] == 1


def test_yaw_of_a_quaternion_of_any_length_and_none_of_a_zero_one():
    enc = _enc()
    for scale in (1.0, 2.0, 0.5):
        q = [scale * v for v in _yaw_q(math.pi / 2)]
        assert quaternion_yaw(q) == pytest.approx(math.pi / 2, abs=1e-12)
    dec = MavlinkOdometryDecoder("odometry")
    zero = enc.odometry_encode(
        1000, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, 0, 0, 0, [0, 0, 0, 0],
        0, 0, 0, 0, 0, 0, UNKNOWN_COV, UNKNOWN_COV,
    ).pack(enc)  # fmt: skip
    assert _decode_all(dec, zero) == [] and dec.counters()["non_finite"] == 1


def test_a_reset_announced_on_a_message_with_a_nan_pose_still_breaks_the_chain():
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    data = b"".join(
        [
            _odometry(enc, 1.00, 0.0, 0.0, 0.0, reset=0),
            _odometry(enc, 1.02, 0.1, 0.0, 0.0, reset=0),
            _odometry(enc, 1.04, math.nan, 0.0, 0.0, reset=1),  # the EKF resets, pose not yet
            _odometry(enc, 1.06, 50.0, 0.0, 0.0, reset=1),  # the estimate has jumped
        ]
    )
    items = dec.feed(data, 0)
    assert [it.reason for it in items] == ["start", None, "reset_counter"]
    assert items[2].sample.dx_m == 0.0 and items[2].sample.x_m == 50.0
    assert dec.counters()["non_finite"] == 1


def test_a_nan_wheel_reading_loses_no_travel():
    enc = _enc()
    dec = MavlinkOdometryDecoder("wheel_distance", wheel_base_m=0.5)
    travel = 0.0
    for k, d in enumerate([0.0, 0.1, math.nan, 0.3, 0.4]):
        pkt = enc.wheel_distance_encode(1_000_000 + 20_000 * k, 2, [d, d] + [0.0] * 14)
        travel += sum(s.dx_m for s in _decode_all(dec, pkt.pack(enc)))
    assert travel == pytest.approx(0.4) and dec.counters()["non_finite"] == 1


def test_local_flu_velocity_covariance_is_rotated_into_the_body_frame():
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    vcov = [0.0] * 21
    vcov[0] = 1.0  # var(vx) along the local (earth-fixed) x only
    q = _yaw_q(math.pi / 2)  # facing local +y: local x is the body's right (-y)
    samples = []
    for k in range(2):
        pkt = enc.odometry_encode(
            1_000_000 + 100_000 * k, mavlink2.MAV_FRAME_LOCAL_FLU, mavlink2.MAV_FRAME_LOCAL_FLU,
            0.0, 0.1 * k, 0, q, 0, 1.0, 0, 0, 0, 0, UNKNOWN_COV, vcov,
        ).pack(enc)  # fmt: skip
        samples += _decode_all(dec, pkt)
    cov = np.array(samples[1].covariance).reshape(3, 3)
    np.testing.assert_allclose(np.diag(cov), [0.0, 0.01, 0.0], atol=1e-12)  # dt² · var
    assert samples[1].dx_m == pytest.approx(0.1, abs=1e-6)  # float32 on the wire


def test_without_ids_the_first_sender_is_followed_and_others_counted(caplog):
    """An autopilot (1/1) and a VIO unit (1/197) behind one router, both sending ODOMETRY:
    interleaved, they made increments of +3 m and -3 m in turn (found in review); the decoder
    follows the first sender, counts the other and warns once."""
    ap, vio = _enc(1, 1), _enc(1, 197)
    data = b"".join(
        _odometry(e, 0.1 * k, x0 + 0.1 * k, 0, 0)
        for k in range(5)
        for e, x0 in ((ap, 0.0), (vio, 3.0))
    )
    dec = MavlinkOdometryDecoder("odometry", system_id=1)  # the system alone: still two senders
    with caplog.at_level("WARNING"):
        samples = _decode_all(dec, data)
    assert dec.source == (1, 1)
    assert [round(s.x_m, 6) for s in samples] == [0.0, 0.1, 0.2, 0.3, 0.4]
    assert all(abs(s.dx_m) < 0.2 for s in samples)
    assert dec.counters()["filtered_source"] == 5
    assert sum("component 197 ignored" in r.message for r in caplog.records) == 1


def test_a_frame_behind_a_false_start_keeps_the_time_of_its_read():
    """A false MAVLink 2 header claiming 255 bytes hides the real frame after it until later
    bytes show the header false: that frame used to get the later read's time (found in
    review); it keeps its own."""
    enc = _enc(1, 1)
    f1, f2, f3 = (_odometry(enc, 0.1 * k, 0.1 * k, 0, 0) for k in range(3))
    fake = bytes([0xFD, 0xFF, 0, 0, 0, 1, 1, 0x4B, 0x01, 0x00])
    dec = MavlinkOdometryDecoder("odometry")
    got = []
    for data, t in ((f1, 100), (fake + f2, 200), (f3 + bytes(300), 300)):
        got += [(item.sample.host_time_ns, round(item.sample.x_m, 3)) for item in dec.feed(data, t)]
    assert got == [(100, 0.0), (200, 0.1), (300, 0.2)]


def test_a_forged_signed_packet_does_not_silence_the_genuine_stream(tmp_path):
    """A packet signed with a wrong key but the autopilot's stream (link, system, component)
    and a timestamp near 2^48 is rejected without moving that stream's replay timestamp:
    pymavlink stores the timestamp before it checks the signature, so every genuine packet
    after it was rejected as old until a restart."""
    key = bytes(range(32))
    key_file = tmp_path / "mavlink.key"
    key_file.write_bytes(key)
    genuine = MavlinkOdometryEncoder("odometry", signing_key=key, signing_link_id=3)
    forged = MavlinkOdometryEncoder(
        "odometry", signing_key=bytes(32), signing_link_id=3, signing_timestamp=2**48 - 10
    )
    dec = MavlinkOdometryDecoder("odometry", signing_key_file=str(key_file))
    assert len(dec.feed(genuine.encode(0.0, 0, 0, 0), 0)) == 1
    assert dec.feed(forged.encode(0.1, 5.0, 0, 0), 0) == []
    after = b"".join(genuine.encode(0.1 * k, 0.1 * k, 0, 0) for k in range(1, 6))
    assert len(dec.feed(after, 0)) == 5
    assert dec.counters()["signature_rejected"] == 1
    replayed = genuine.encode(0.6, 0.6, 0, 0)
    assert len(dec.feed(replayed, 0)) == 1 and dec.feed(replayed, 0) == []  # old: refused


def test_odometry_with_quality_failed_is_dropped_and_breaks_the_chain():
    """ODOMETRY quality -1 ("odometry failed", a VIO unit that lost tracking) is not motion:
    dropped (counted), and the next good sample starts a new chain."""
    enc = _enc()
    dec = MavlinkOdometryDecoder("odometry")
    good = _odometry(enc, 0.0, 0, 0, 0) + _odometry(enc, 0.1, 0.1, 0, 0)
    lost = _odometry(enc, 0.2, 7.0, 0, 0, quality=-1)
    back = _odometry(enc, 0.3, 7.1, 0, 0, quality=50)
    samples = _decode_all(dec, good + lost + back)
    assert [s.t_s for s in samples] == pytest.approx([0.0, 0.1, 0.3])
    assert samples[2].discontinuity and samples[2].dx_m == 0.0
    assert dec.counters()["quality_failed"] == 1


def test_a_repeated_wheel_distance_time_loses_no_travel():
    """A WHEEL_DISTANCE dropped for its repeated time must not take its reading with it:
    the next increment is from the last reading used."""
    enc = _enc()
    dec = MavlinkOdometryDecoder("wheel_distance", wheel_base_m=0.3)
    data = b"".join(
        enc.wheel_distance_encode(round(t * 1e6), 2, [d, d] + [0.0] * 14).pack(enc)
        for t, d in ((1.0, 0.0), (1.02, 0.1), (1.02, 0.15), (1.04, 0.2))
    )
    samples = _decode_all(dec, data)
    assert dec.counters()["duplicate_time"] == 1
    assert samples[-1].x_m == pytest.approx(0.2)
    assert sum(s.dx_m for s in samples) == pytest.approx(0.2)


def test_the_followed_sender_is_the_first_whose_message_gives_a_sample():
    """A VIO unit sending ODOMETRY in a frame not supported first does not become the
    followed source: the autopilot's valid ODOMETRY is used, the VIO's ignored."""
    vio, autopilot = _enc(1, 197), _enc(1, 1)
    dec = MavlinkOdometryDecoder("odometry", system_id=1)
    data = _odometry(vio, 0.0, 0, 0, 0, frame=16)  # MAV_FRAME_VISION_NED (deprecated)
    data += b"".join(_odometry(autopilot, 0.1 * k, 0.1 * k, 0, 0) for k in range(5))
    data += _odometry(vio, 0.6, 9.0, 0, 0)  # now a second sender: ignored
    samples = _decode_all(dec, data)
    assert len(samples) == 5 and dec.source == (1, 1)
    assert dec.counters()["filtered_source"] == 1


def test_a_tlog_logged_with_an_unset_clock_imports_and_resyncs(tmp_path):
    """A Raspberry Pi without a real-time clock logs 1970 times: its records are taken (they
    used to be refused as implausible, every one), and after a damaged record the scan
    resynchronises on a time near the last good one."""
    from drivers.tlog import iter_tlog

    enc = MavlinkOdometryEncoder("odometry", system_id=4)
    packets = [(30_000_000 + k * 20_000, enc.encode(0.02 * k, 0, 0, 0)) for k in range(10)]
    blob = bytearray(_write_tlog(tmp_path / "x.tlog", packets))
    record = len(blob) // 10
    blob[4 * record + 9] ^= 0xFF  # the 5th record's packet: its CRC fails
    (tmp_path / "x.tlog").write_bytes(bytes(blob))
    counters: dict[str, int] = {}
    got = list(iter_tlog(tmp_path / "x.tlog", counters))
    assert [t // 1000 for t, _ in got] == [t for k, (t, _) in enumerate(packets) if k != 4]
    assert counters["records"] == 9 and counters["bad_records"] == 1


def test_a_tlog_replay_does_not_wait_out_a_clock_step(tmp_path):
    """The logging host's clock stepped a day forward mid-log (NTP): the replay goes on at
    once after the step instead of waiting a day, and keeps the spacing on either side."""
    from drivers.tlog import TlogSource

    enc = MavlinkOdometryEncoder("odometry")
    t0_us, day_us = 1_750_000_000_000_000, 86_400 * 10**6
    stamps = [t0_us + k * 20_000 for k in range(5)] + [
        t0_us + day_us + k * 20_000 for k in range(5)
    ]
    tlog = tmp_path / "step.tlog"
    _write_tlog(tlog, [(t, enc.encode(0.02 * k, 0, 0, 0)) for k, t in enumerate(stamps)])
    source = TlogSource(f"tlog:{tlog}", timeout_s=0.01)
    got, t0 = [], time.monotonic()
    while len(got) < 10 and time.monotonic() - t0 < 5.0:
        if source.read():
            got.append(time.monotonic() - t0)
    assert len(got) == 10
    assert got[-1] < 1.0  # 8 intervals of 20 ms, not a day
    assert got[-1] - got[5] >= 0.07  # the logged spacing after the step
    assert source.counters["clock_steps"] == 1


def test_a_tlog_record_with_a_corrupted_time_is_skipped_not_fatal(tmp_path):
    """A record whose packet passes its CRC but whose time is damaged (its top bit flipped:
    about 9e21 ns, past what MCAP holds) is a bad record; the import goes on with the rest."""
    from drivers.tlog import iter_tlog

    enc = MavlinkOdometryEncoder("odometry", system_id=4)
    t0 = 1_750_000_000_000_000
    packets = [(t0 + k * 20_000, enc.encode(0.02 * k, 0, 0, 0)) for k in range(10)]
    blob = bytearray(_write_tlog(tmp_path / "x.tlog", packets))
    blob[4 * (len(blob) // 10)] ^= 0x80  # the 5th record's time
    (tmp_path / "x.tlog").write_bytes(bytes(blob))
    counters: dict[str, int] = {}
    assert len(list(iter_tlog(tmp_path / "x.tlog", counters))) == 9
    assert counters["bad_records"] == 1
    assert import_tlog(tmp_path / "x.tlog", tmp_path / "x.mcap")["records"] == 9


def test_a_1970_tlog_whose_first_record_is_damaged_still_resyncs(tmp_path):
    from drivers.tlog import iter_tlog

    enc = MavlinkOdometryEncoder("odometry", system_id=4)
    packets = [(30_000_000 + k * 20_000, enc.encode(0.02 * k, 0, 0, 0)) for k in range(10)]
    blob = bytearray(_write_tlog(tmp_path / "x.tlog", packets))
    blob[9] ^= 0xFF  # the first record's packet
    (tmp_path / "x.tlog").write_bytes(bytes(blob))
    counters: dict[str, int] = {}
    got = list(iter_tlog(tmp_path / "x.tlog", counters))
    assert [t // 1000 for t, _ in got] == [t for t, _ in packets[1:]]


def test_an_attitude_from_another_sender_does_not_take_the_lock():
    """LOCAL_POSITION_NED waits for its ATTITUDE: a companion computer's ATTITUDE that would
    settle it is not the followed sender's message; the autopilot's positions are used."""
    ap, other = _enc(1, 1), _enc(1, 154)

    def lpn(enc, t, x):
        return enc.local_position_ned_encode(round(t * 1000), x, 0, 0, 0, 0, 0).pack(enc)

    def att(enc, t, yaw):
        return enc.attitude_encode(round(t * 1000), 0, 0, yaw, 0, 0, 0).pack(enc)

    data = lpn(ap, 0.0, 0.0) + att(other, 0.01, 1.0)
    for k in range(1, 20):
        data += lpn(ap, 0.1 * k, 0.1 * k) + att(ap, 0.1 * k, 0.0) + att(other, 0.1 * k + 0.01, 1.0)
    dec = MavlinkOdometryDecoder("local_position_ned")
    samples = _decode_all(dec, data)
    assert dec.source == (1, 1) and len(samples) == 19
    assert all(s.theta_rad == 0.0 for s in samples)  # no yaw of the other sender's


@pytest.mark.parametrize(
    ("options", "message"),
    [
        # a source id beyond one byte matched no message: every packet filtered_source
        ({"system_id": 300}, "system_id: MAVLink ids are 0 ... 255, got 300"),
        ({"component_id": -1}, "component_id: MAVLink ids are 0 ... 255, got -1"),
        # a negative (or NaN) pairing window paired no ATTITUDE with a LOCAL_POSITION_NED
        ({"attitude_max_age_s": -0.1}, "attitude_max_age_s: must be >= 0"),
        ({"attitude_max_age_s": float("nan")}, "attitude_max_age_s: must be >= 0"),
    ],
)
def test_source_ids_and_pairing_window_that_match_nothing_are_refused(options, message) -> None:
    with pytest.raises(ValueError, match=message):
        MavlinkOdometryDecoder(**options)
    MavlinkOdometryDecoder(system_id=255, component_id=0, attitude_max_age_s=0.0)  # accepted
