"""FakeSerialDevice: a real pty that pyserial opens like a tty; timing, unplug, replug."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import pytest
import serial

from drivers.fake import FakeSerialDevice


def read_exactly(port: serial.Serial, n: int, timeout_s: float = 5.0) -> bytes:
    deadline = time.monotonic() + timeout_s
    out = bytearray()
    while len(out) < n and time.monotonic() < deadline:
        out.extend(port.read(n - len(out)))
    return bytes(out)


def test_bytes_both_ways_raw_mode() -> None:
    with FakeSerialDevice() as dev:
        port = serial.Serial(dev.path, 921600, timeout=0.1)
        try:
            # every byte value passes unchanged: raw mode, no CR/LF translation or echo
            payload = bytes(range(256)) * 4
            dev.write(payload)
            assert read_exactly(port, len(payload)) == payload
            port.write(b"\x54\x00\r\n\x03")
            assert dev.read(64, timeout_s=2.0) == b"\x54\x00\r\n\x03"
            assert dev.read(64, timeout_s=0.05) == b""  # nothing echoed back
        finally:
            port.close()


def test_play_keeps_order_and_original_timing() -> None:
    chunks = [(1_000_000_000 + i * 100_000_000, bytes([i]) * 10) for i in range(5)]
    with FakeSerialDevice() as dev:
        port = serial.Serial(dev.path, timeout=0.1)
        try:
            start = time.monotonic()
            assert dev.play(chunks, speed=2.0) == 50
            elapsed = time.monotonic() - start
            assert read_exactly(port, 50) == b"".join(d for _, d in chunks)
            # 0.4 s of recorded spacing at speed 2 cannot finish before 0.2 s
            assert elapsed >= 0.2
            assert dev.play(chunks, speed=math.inf) == 50
            assert read_exactly(port, 50) == b"".join(d for _, d in chunks)
        finally:
            port.close()
        with pytest.raises(ValueError, match="speed"):
            dev.play(chunks, speed=0)


def test_play_keeps_a_given_start_however_late_it_begins() -> None:
    """Devices sharing a start instant keep their relative timing: a player thread that begins
    late catches up with the chunks already due instead of shifting them all."""
    chunks = [(i * 1_000_000_000, bytes([i])) for i in range(5)]  # 4 s of spacing
    with FakeSerialDevice() as dev:
        port = serial.Serial(dev.path, timeout=0.1)
        try:
            begun = time.monotonic()
            assert dev.play(chunks[:2], start_s=begun + 0.3) == 2  # not before its start
            assert time.monotonic() - begun >= 1.3
            assert read_exactly(port, 2) == bytes(range(2))
            begun = time.monotonic()
            assert dev.play(chunks, start_s=begun - 3.5) == 5  # begun 3.5 s late
            # only the last chunk was still to wait for (0.5 s); shifted, all would take 4 s
            assert time.monotonic() - begun < 2.5
            assert read_exactly(port, 5) == bytes(range(5))
        finally:
            port.close()


def test_unplug_gives_read_error_and_replug_repoints_symlink(tmp_path: Path) -> None:
    link = tmp_path / "usb-Nooploop-if00"
    dev = FakeSerialDevice(link)
    try:
        assert dev.path == str(link)
        first_slave = os.readlink(link)
        port = serial.Serial(dev.path, timeout=0.5)
        dev.unplug()
        assert not link.exists() and not dev.plugged
        with pytest.raises(serial.SerialException):
            port.read(1)
        with pytest.raises(OSError):
            dev.write(b"x")
        dev.replug()  # the old slave is still held open, so the new pty gets a new number
        assert dev.plugged and os.readlink(link) == dev.slave_path != first_slave
        port.close()
        port = serial.Serial(dev.path, timeout=0.5)
        dev.write(b"back")
        assert read_exactly(port, 4) == b"back"
        port.close()
        with pytest.raises(RuntimeError, match="already plugged"):
            dev.replug()
    finally:
        dev.close()
    assert not link.exists()


def test_without_link_path_replug_gives_new_slave() -> None:
    with FakeSerialDevice() as dev:
        old = dev.path
        port = serial.Serial(old, timeout=0.1)  # holding the old slave keeps its number busy
        dev.unplug()
        dev.replug()
        assert dev.path != old and Path(dev.path).exists()
        port.close()


def test_write_times_out_when_host_does_not_read() -> None:
    with FakeSerialDevice() as dev:
        port = serial.Serial(dev.path, timeout=0.1)  # open but never read
        try:
            with pytest.raises(TimeoutError, match="host not reading"):
                dev.write(b"\x00" * 4_000_000, timeout_s=0.2)
        finally:
            port.close()


def test_live_playback_goes_on_when_the_host_stops_reading() -> None:
    """Real hardware does not wait for the host: with nobody reading (a killed service), a
    full pty buffer loses chunks instead of stopping the device, and a host that opens the
    port again gets the chunks played from then on."""
    chunks = [(i * 1_000_000, bytes([i % 256]) * 4096) for i in range(40)]  # 160 KiB in 40 ms
    with FakeSerialDevice() as dev:
        sent = dev.play(chunks, drop_while_unplugged=True, stall_s=0.05)
        assert dev.dropped_chunks > 0 and sent == (40 - dev.dropped_chunks) * 4096
        port = serial.Serial(dev.path, timeout=0.1)
        try:
            port.reset_input_buffer()
            assert dev.play([(0, b"after")], drop_while_unplugged=True) == 5
            assert read_exactly(port, 5) == b"after"
        finally:
            port.close()


def test_a_slow_host_does_not_build_an_ever_longer_backlog() -> None:
    """A host that stops reading for 2 s and then reads again gets the chunks due from then
    on, not the backlog of the whole outage: hardware sent those while nobody read, and the
    host's buffer overran (chunks already ``stall_s`` overdue are lost, counted)."""
    import threading

    period_ns, size = 10_000_000, 32 * 1024
    chunks = [(k * period_ns, k.to_bytes(2, "big") * (size // 2)) for k in range(300)]
    with FakeSerialDevice() as dev:
        port = serial.Serial(dev.path, timeout=0.05)
        start = time.monotonic() + 0.05
        arrivals: dict[int, float] = {}

        def read() -> None:
            time.sleep(2.0)  # the outage: the port stays open, unread
            port.reset_input_buffer()
            buf = bytearray()
            while time.monotonic() < start + 3.5:
                buf.extend(port.read(65536))
                while len(buf) >= size:
                    arrivals.setdefault(int.from_bytes(buf[:2], "big"), time.monotonic())
                    del buf[:size]

        reader = threading.Thread(target=read)
        reader.start()
        try:
            dev.play(chunks, drop_while_unplugged=True, start_s=start, stall_s=0.2)
        finally:
            reader.join()
            port.close()
    late = [t - (start + k * period_ns / 1e9) for k, t in arrivals.items()]
    assert arrivals and max(late) < 1.0, max(late)  # without the bound: 1.8 s behind at the end
    assert dev.dropped_chunks > 100


def test_a_stop_event_ends_the_wait_for_the_next_chunk() -> None:
    import threading

    stop = threading.Event()
    with FakeSerialDevice() as dev:
        timer = threading.Timer(0.2, stop.set)
        timer.start()
        t0 = time.monotonic()
        assert dev.play([(0, b"a"), (30_000_000_000, b"b")], stop=stop) == 1
        assert time.monotonic() - t0 < 5.0  # not the 30 s until the second chunk


def test_a_late_player_with_a_reading_host_loses_nothing() -> None:
    """The player thread itself late (a busy host: here it starts 0.8 s behind its start)
    while the host reads: every chunk is delivered, none counted lost."""
    import threading

    chunks = [(k * 10_000_000, bytes([k]) * 100) for k in range(100)]
    with FakeSerialDevice() as dev:
        port = serial.Serial(dev.path, timeout=0.05)
        got = bytearray()
        done = threading.Event()

        def read() -> None:
            while not done.is_set() or port.in_waiting:
                got.extend(port.read(65536))

        reader = threading.Thread(target=read)
        reader.start()
        try:
            sent = dev.play(chunks, drop_while_unplugged=True, start_s=time.monotonic() - 0.8)
            time.sleep(0.2)
        finally:
            done.set()
            reader.join()
            port.close()
    assert dev.dropped_chunks == 0 and sent == 10_000
    assert bytes(got) == b"".join(c for _, c in chunks)
