"""Fake autopilot (pty, UDP) and fake wheel board end to end through the real port reader."""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest

from drivers.fake_odometry import (
    FakeAutopilot,
    FakeWheelBoard,
    SquarePath,
    UdpFakeAutopilot,
    sample_times,
)
from drivers.mavlink_odometry import MavlinkOdometryDecoder
from drivers.ports import PortReader
from drivers.serial_odometry import SerialOdometryDecoder
from runtime.geometry import wrap_angle

PATH = SquarePath(side_m=1.0, speed_mps=1.0, turn_rate_radps=2.0, clockwise=True)

REPO = Path(__file__).resolve().parents[1]


def _wait(pred, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


class Sink:
    """Decodes chunks from a PortReader thread; marks a discontinuity on every reconnect."""

    def __init__(self, decoder) -> None:
        self.decoder = decoder
        self.items: list = []
        self.lock = threading.Lock()

    def on_chunk(self, data: bytes, host_time_ns: int) -> None:
        with self.lock:
            self.items.extend(self.decoder.feed(data, host_time_ns))

    def on_state(self, name: str, connected: bool) -> None:
        if not connected:
            with self.lock:
                self.decoder.mark_discontinuity("reconnect")

    def count(self) -> int:
        with self.lock:
            return len(self.items)


def _assert_pose(sample, expected, atol: float) -> None:
    """Position within ``atol`` and heading within ``atol`` modulo 2π."""
    np.testing.assert_allclose([sample.x_m, sample.y_m], expected[:2], atol=atol)
    assert abs(wrap_angle(sample.theta_rad - expected[2])) <= atol


def _reader(url: str, sink: Sink) -> PortReader:
    reader = PortReader(
        url, sink.on_chunk, name="odom", on_state=sink.on_state, backoff_s=(0.02, 0.1)
    )
    reader.start()
    assert _wait(lambda: reader.stats()["connected"])
    return reader


def test_square_path_is_closed_and_turns_right():
    assert PATH(0.0) == (0.0, 0.0, 0.0)
    end = PATH(PATH.duration_s)
    np.testing.assert_allclose(end, (0.0, 0.0, 0.0), atol=1e-12)
    x, y, th = PATH(1.0 + math.pi / 4 + 0.5)  # half-way along the second leg
    assert (
        th == pytest.approx(-math.pi / 2) and x == pytest.approx(1.0) and y == pytest.approx(-0.5)
    )
    assert len(sample_times(1.0, 50.0)) == 51
    assert sample_times(0.25, 10.0) == pytest.approx([0.0, 0.1, 0.2, 0.25])


@pytest.mark.parametrize("message_set", ["odometry", "local_position_ned", "wheel_distance"])
def test_fake_autopilot_on_pty_end_to_end(message_set):
    dec = MavlinkOdometryDecoder(message_set, system_id=7, wheel_base_m=0.3)
    sink = Sink(dec)
    with FakeAutopilot(
        PATH, PATH.duration_s, message_set=message_set, rate_hz=50, system_id=7, wheel_base_m=0.3
    ) as ap:
        reader = _reader(ap.path, sink)
        try:
            ap.play(speed=math.inf)
            n = len(sample_times(PATH.duration_s, 50))
            assert _wait(lambda: sink.count() == n)
        finally:
            reader.stop()
    samples = [it.sample for it in sink.items]
    assert sum(s.discontinuity for s in samples) == 1
    assert dec.counters()["rx_HEARTBEAT"] >= 5
    last = samples[-1]
    np.testing.assert_allclose([last.x_m, last.y_m, last.theta_rad], [0, 0, 0], atol=1e-4)
    turns = sum(s.dtheta_rad for s in samples)
    assert turns == pytest.approx(-2 * math.pi, abs=1e-4)


def test_fake_autopilot_unplug_and_replug(tmp_path):
    link = tmp_path / "autopilot"
    dec = MavlinkOdometryDecoder("odometry")
    sink = Sink(dec)
    with FakeAutopilot(
        PATH, PATH.duration_s, rate_hz=50, reset_times_s=(3.0,), link_path=link
    ) as ap:
        assert ap.path == str(link)
        reader = _reader(ap.path, sink)
        try:
            ap.play(0.0, 1.0, speed=math.inf)
            assert _wait(lambda: sink.count() == 51)
            ap.unplug()
            assert _wait(lambda: reader.stats()["outages"] == 1)
            ap.replug()
            assert _wait(lambda: reader.stats()["opens"] == 2)
            ap.play(1.1, 2.5, speed=math.inf)
            assert _wait(lambda: sink.count() == 51 + 71)
            ap.play(2.52, 3.5, speed=math.inf)
            assert _wait(lambda: sink.count() == 51 + 71 + 50)
        finally:
            reader.stop()
    items = sink.items
    reasons = [(round(it.sample.t_s, 2), it.reason) for it in items if it.reason]
    assert reasons == [(0.0, "start"), (1.1, "reconnect"), (3.0, "reset_counter")]
    for it in items:
        s = it.sample
        _assert_pose(s, PATH(s.t_s), 1e-5)


@pytest.mark.parametrize("mode", ["pose", "ticks"])
def test_fake_wheel_board_on_pty(mode):
    if mode == "pose":
        dec = SerialOdometryDecoder()
    else:
        dec = SerialOdometryDecoder(source="ticks", ticks_per_m=5000, wheel_base_m=0.3)
    sink = Sink(dec)
    with FakeWheelBoard(
        PATH, PATH.duration_s, mode=mode, rate_hz=20, ticks_per_m=5000, wheel_base_m=0.3
    ) as board:
        reader = _reader(board.path, sink)
        try:
            board.play(speed=math.inf)
            n = len(sample_times(PATH.duration_s, 20))
            assert _wait(lambda: sink.count() == n)
        finally:
            reader.stop()
    assert dec.counters()["bad_checksum"] == 0 and dec.counters()["garbage_bytes"] == 0
    mid = sink.items[len(sink.items) // 2].sample
    tol = 1e-5 if mode == "pose" else 2e-3  # ticks are quantised to 0.2 mm
    _assert_pose(mid, PATH(mid.t_s), tol)
    last = sink.items[-1].sample
    np.testing.assert_allclose([last.x_m, last.y_m, last.theta_rad], [0, 0, 0], atol=tol)


def test_udp_fake_autopilot_to_udpin_source():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dec = MavlinkOdometryDecoder("local_position_ned", system_id=3)
    sink = Sink(dec)
    reader = _reader(f"udpin:127.0.0.1:{port}", sink)
    try:
        ap = UdpFakeAutopilot(
            PATH, 2.0, ("127.0.0.1", port), message_set="local_position_ned", system_id=3
        )
        ap.start(speed=4.0)
        ap.join(5.0)
        assert ap.epochs_sent == 101
        assert _wait(lambda: sink.count() == 101)
    finally:
        reader.stop()
    last = sink.items[-1].sample
    _assert_pose(last, PATH(2.0), 1e-5)
    assert ap.datagrams_sent == 2 * 101 + 3  # ATTITUDE + LPN per epoch, 1 Hz heartbeat


def test_bench_mavlink_udp_command_runs_and_reports_no_loss():
    import json
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "runtime.cli", "bench", "mavlink-udp", "--json"]
    cmd += ["--robots", "2", "--seconds", "0.5", "--message-set", "wheel_distance"]
    proc = subprocess.run(cmd, capture_output=True, cwd=REPO, text=True, timeout=60)
    result = json.loads(proc.stdout)
    assert result["epochs_sent"] == 2 * 26
    assert result["samples_received"] == result["epochs_sent"] and result["lost"] == 0
    assert proc.returncode == 0


@pytest.mark.parametrize("mode", ["pose", "ticks"])
def test_a_wheel_board_played_again_from_the_start_starts_over(mode):
    """Played a second time from the start (a rebooted board), the fake counts from zero and
    sends no motion for its first sentence: it used to carry the first run's last state,
    a spurious backwards jump of the counts."""
    board = FakeWheelBoard(PATH, PATH.duration_s, mode=mode, rate_hz=20)
    try:
        first = list(board.chunks(0.0, 5.0))
        again = list(board.chunks(0.0, 2.0))
        assert again == first[: len(again)]
    finally:
        board.close()
