"""Ports by URL and PortReader on real ptys, loop:// and a registered source."""

from __future__ import annotations

import itertools
import logging
import queue
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar

import pytest
import serial

from drivers import ports
from drivers.fake import FakeSerialDevice
from drivers.linktrack import NLinkReader, encode_node_frame3
from drivers.ports import PortBusyError, PortError, PortReader, open_port, register_source


def wait_for(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Poll until the condition holds; fail the test if it never does."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.005)


class Collector:
    """Thread-safe on_chunk sink."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.data = bytearray()
        self.times: list[int] = []

    def __call__(self, data: bytes, host_time_ns: int) -> None:
        with self.lock:
            self.data.extend(data)
            self.times.append(host_time_ns)

    def size(self) -> int:
        with self.lock:
            return len(self.data)


def test_loop_url_round_trip_through_reader() -> None:
    sink = Collector()
    states: list[tuple[str, bool]] = []
    reader = PortReader("loop://", sink, name="loop", on_state=lambda n, c: states.append((n, c)))
    with reader:
        wait_for(lambda: reader.stats()["connected"])
        reader.write(b"\xaa\x01payload")
        wait_for(lambda: sink.size() == 9)
    assert bytes(sink.data) == b"\xaa\x01payload"
    assert sink.times == sorted(sink.times)
    assert states == [("loop", True)]  # stopped, not lost
    stats = reader.stats()
    assert stats["opens"] == 1 and stats["outages"] == 0 and stats["bytes"] == 9
    assert stats["last_rx_ns"] == sink.times[-1]
    assert not reader.alive


def test_exclusive_open_gives_clear_error(tmp_path: Path) -> None:
    with FakeSerialDevice(tmp_path / "uwb0") as dev:
        first = open_port(dev.path)
        try:
            with pytest.raises(PortBusyError, match=r"already open.*exclusive"):
                open_port(dev.path)
        finally:
            first.close()
        open_port(dev.path).close()  # free again once the first opener closed


def test_missing_port_error_names_url(tmp_path: Path) -> None:
    url = str(tmp_path / "nothing")
    with pytest.raises(PortError, match="nothing: cannot open port"):
        open_port(url)


def test_unplug_replug_loses_no_byte_sent_while_connected(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="drivers.ports")
    sink = Collector()
    sent = bytearray()
    with FakeSerialDevice(tmp_path / "uwb-link") as dev:
        reader = PortReader(dev.path, sink, name="uwb0", backoff_s=(0.02, 0.1))
        reader.start()
        try:
            for session in range(2):
                wait_for(lambda: reader.stats()["connected"])
                for i in range(50):
                    block = bytes([session, i]) * 100
                    dev.write(block)
                    sent.extend(block)
                wait_for(lambda: sink.size() == len(sent))
                if session == 0:
                    dev.unplug()
                    assert not (tmp_path / "uwb-link").exists()
                    # stay unplugged over several failed reopen attempts
                    wait_for(lambda: reader.stats()["open_failures"] >= 3)
                    dev.replug()
        finally:
            reader.stop()
    assert bytes(sink.data) == bytes(sent)
    stats = reader.stats()
    assert stats["opens"] == 2 and stats["outages"] == 1 and stats["open_failures"] >= 3
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "lost" in warnings[0].getMessage()
    assert sum("reconnected" in r.getMessage() for r in caplog.records) == 1
    # why the reopen failed, once for the outage (not at every attempt)
    why = [r.getMessage() for r in caplog.records if "cannot reopen" in r.getMessage()]
    assert len(why) == 1 and "uwb-link" in why[0], why


def test_state_callback_reports_losses_not_the_stop(tmp_path: Path) -> None:
    """A clean stop closes the port without a disconnect: the service had counted and
    recorded one ``disconnected`` event per device at every shutdown."""
    states: list[bool] = []
    with FakeSerialDevice(tmp_path / "uwb") as dev:
        reader = PortReader(
            dev.path, Collector(), name="uwb0", backoff_s=(0.02, 0.1),
            on_state=lambda _, up: states.append(up),
        )  # fmt: skip
        reader.start()
        try:
            wait_for(lambda: states == [True])
            dev.unplug()
            wait_for(lambda: states == [True, False])
            dev.replug()
            wait_for(lambda: states == [True, False, True])
        finally:
            reader.stop()
    assert states == [True, False, True]


def test_initial_absence_logs_once_then_opens(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="drivers.ports")
    link = tmp_path / "late"
    sink = Collector()
    reader = PortReader(str(link), sink, name="late", backoff_s=(0.02, 0.05))
    reader.start()
    try:
        wait_for(lambda: reader.stats()["open_failures"] >= 3)
        with FakeSerialDevice(link) as dev:
            wait_for(lambda: reader.stats()["connected"])
            dev.write(b"abc")
            wait_for(lambda: sink.size() == 3)
            reader.stop()  # before the device closes: its closing would be a (logged) outage
    finally:
        reader.stop()
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "cannot open" in warnings[0].getMessage()


def test_stop_interrupts_backoff_and_reads(tmp_path: Path) -> None:
    # Backing off (port absent, long cap): stop still ends the thread well within 0.5 s.
    reader = PortReader(str(tmp_path / "absent"), Collector(), backoff_s=(5.0, 30.0))
    reader.start()
    wait_for(lambda: reader.stats()["open_failures"] >= 1)
    reader.stop(timeout_s=0.5)
    assert not reader.alive
    # Connected and idle in a read.
    with FakeSerialDevice() as dev:
        reader = PortReader(dev.path, Collector())
        reader.start()
        wait_for(lambda: reader.stats()["connected"])
        reader.stop(timeout_s=0.5)
        assert not reader.alive
        assert not reader.stats()["connected"]


def test_write_when_disconnected_raises(tmp_path: Path) -> None:
    reader = PortReader(str(tmp_path / "absent"), Collector())
    with pytest.raises(PortError, match="not connected"):
        reader.write(b"x")


def test_no_frame_hint_and_recovery(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="drivers.ports")
    frames = [0]
    reader = PortReader(
        "loop://", lambda d, t: None, no_frame_timeout_s=0.2, frames_probe=lambda: frames[0]
    )
    with reader:
        wait_for(lambda: reader.stats()["connected"])
        while not reader.stats()["no_frame_warning"]:
            reader.write(b"\x00\xff garbage")
            time.sleep(0.02)
        for _ in range(5):  # more garbage: still only one warning
            reader.write(b"\x00\xff garbage")
            time.sleep(0.02)
        frames[0] = 1
        reader.write(b"frame")
        wait_for(lambda: not reader.stats()["no_frame_warning"])
    hints = [r.getMessage() for r in caplog.records if "no valid frame" in r.getMessage()]
    assert len(hints) == 1
    assert "wrong baud rate or wrong output frame setting?" in hints[0]


def test_no_frame_hint_not_raised_while_frames_advance() -> None:
    count = [0]

    def on_chunk(data: bytes, t: int) -> None:
        count[0] += 1  # every chunk "decodes" a frame

    reader = PortReader("loop://", on_chunk, no_frame_timeout_s=0.05, frames_probe=lambda: count[0])
    with reader:
        wait_for(lambda: reader.stats()["connected"])
        for _ in range(20):
            reader.write(b"ok")
            time.sleep(0.01)
        wait_for(lambda: reader.stats()["chunks"] >= 1)
    assert not reader.stats()["no_frame_warning"]


def test_callback_error_does_not_end_thread(caplog: pytest.LogCaptureFixture) -> None:
    got: list[bytes] = []

    def on_chunk(data: bytes, t: int) -> None:
        if b"\xee" in data:
            raise ValueError("boom")
        got.append(data)

    with PortReader("loop://", on_chunk) as reader:
        wait_for(lambda: reader.stats()["connected"])
        reader.write(b"\xee")
        wait_for(lambda: reader.stats()["callback_errors"] == 1)
        reader.write(b"good")
        wait_for(lambda: b"".join(got) == b"good")
        assert reader.alive


def test_a_failing_frames_probe_does_not_end_the_thread(caplog: pytest.LogCaptureFixture) -> None:
    """The probe runs in the reader thread; one that raises (a decoder's counters() iterating
    a dict the main thread grows) used to end the thread for good, the port left open."""
    got = Collector()
    calls = itertools.count()

    def probe() -> int:
        if next(calls) >= 1:  # the first call (before the loop) passes, the next raises
            raise RuntimeError("dictionary changed size during iteration")
        return 0

    with PortReader("loop://", got, frames_probe=probe) as reader:
        wait_for(lambda: reader.stats()["connected"])
        reader.write(b"one")
        wait_for(lambda: reader.stats()["callback_errors"] == 1)
        reader.write(b"two")
        wait_for(lambda: got.size() == 6)
        assert reader.alive and bytes(got.data) == b"onetwo"
    assert "frames_probe callback raised" in caplog.text


class _QueueSource:
    """A registered non-serial source: bytes from a queue; an exception models loss."""

    def __init__(self, q: queue.Queue[bytes | Exception]) -> None:
        self.q = q
        self.written = bytearray()
        self.closed = False

    def read(self, n: int) -> bytes:
        try:
            item = self.q.get(timeout=0.05)
        except queue.Empty:
            return b""
        if isinstance(item, Exception):
            raise item
        return item

    def write(self, data: bytes) -> int:
        self.written.extend(data)
        return len(data)

    def close(self) -> None:
        self.closed = True


def test_registered_source_and_reconnect(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ports, "_SOURCES", dict(ports._SOURCES))
    q: queue.Queue[bytes | Exception] = queue.Queue()
    opened: list[tuple[str, int, _QueueSource]] = []

    def opener(url: str, baudrate: int) -> _QueueSource:
        src = _QueueSource(q)
        opened.append((url, baudrate, src))
        return src

    register_source("testq:", opener)
    sink = Collector()
    with PortReader("testq:a", sink, baudrate=57600, backoff_s=(0.01, 0.02)) as reader:
        q.put(b"one")
        wait_for(lambda: sink.size() == 3)
        q.put(OSError("link down"))
        wait_for(lambda: reader.stats()["opens"] == 2)
        q.put(b"two")
        wait_for(lambda: sink.size() == 6)
        reader.write(b"cmd")
    assert bytes(sink.data) == b"onetwo"
    assert [(u, b) for u, b, _ in opened] == [("testq:a", 57600), ("testq:a", 57600)]
    assert opened[0][2].closed and opened[1][2].written == b"cmd"
    assert reader.stats()["outages"] == 1


class _GoneOnFirstOpen(_QueueSource):
    """A serial-like port whose ``in_waiting`` ioctl fails with EIO on the first opening (the
    device went away right after open), as pyserial's does."""

    fail: ClassVar[list[bool]] = [True]

    @property
    def in_waiting(self) -> int:
        if self.fail[0]:
            self.fail[0] = False
            raise OSError(5, "Input/output error")
        return self.q.qsize() and 1


def test_a_port_gone_at_its_first_in_waiting_is_an_outage_not_a_dead_thread(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(ports, "_SOURCES", dict(ports._SOURCES))
    q: queue.Queue[bytes | Exception] = queue.Queue()
    register_source("testgone:", lambda url, baudrate: _GoneOnFirstOpen(q))
    sink = Collector()
    with PortReader("testgone:a", sink, backoff_s=(0.01, 0.02)) as reader:
        wait_for(lambda: reader.stats()["opens"] == 2)
        q.put(b"data")
        wait_for(lambda: sink.size() == 4)
        assert reader.stats()["outages"] == 1 and reader.stats()["connected"]


def test_spy_url_wraps_a_pty(tmp_path: Path) -> None:
    dump = tmp_path / "spy.txt"
    with FakeSerialDevice() as dev:
        port = open_port(f"spy://{dev.path}?file={dump}")
        try:
            dev.write(b"\x55\x04")
            assert port.read(2) == b"\x55\x04"
        finally:
            port.close()
    assert isinstance(port, serial.SerialBase)
    assert "55 04" in dump.read_text()


def test_socket_url_reconnects_after_server_closes() -> None:
    """A simulator serving bytes over TCP: EOF counts as an outage and the reader reconnects."""
    server = socket.create_server(("127.0.0.1", 0))
    port_no = server.getsockname()[1]
    sink = Collector()
    reader = PortReader(f"socket://127.0.0.1:{port_no}", sink, backoff_s=(0.02, 0.05))

    def serve() -> None:
        for opens, payload in ((1, b"first-connection"), (2, b"second-connection")):
            conn, _ = server.accept()
            with conn:
                # pyserial discards what arrives while it opens (reset_input_buffer): send once
                # the reader reports the connection
                wait_for(lambda n=opens: reader.stats()["opens"] == n)
                conn.sendall(payload)
                wait_for(lambda p=payload: bytes(sink.data).endswith(p))
        server.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    with reader:
        wait_for(lambda: sink.size() == 33)
        thread.join(5.0)
    assert bytes(sink.data) == b"first-connectionsecond-connection"
    assert reader.stats()["outages"] >= 1 and reader.stats()["opens"] == 2


def test_a_port_lost_as_soon_as_it_opens_backs_off(caplog: pytest.LogCaptureFixture) -> None:
    """A server that accepts and closes at once: the reopen delay keeps doubling to its cap
    (as for a port that cannot be opened) and the loss is logged once, not every cycle."""
    caplog.set_level(logging.INFO, logger="drivers.ports")
    server = socket.create_server(("127.0.0.1", 0))
    accepts: list[float] = []

    def serve() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            accepts.append(time.monotonic())
            conn.close()

    threading.Thread(target=serve, daemon=True).start()
    url = f"socket://127.0.0.1:{server.getsockname()[1]}"
    with PortReader(url, Collector(), backoff_s=(0.05, 0.4)):
        wait_for(lambda: len(accepts) >= 6, timeout_s=10.0)
    server.close()
    gaps = [b - a for a, b in itertools.pairwise(accepts)]
    # waits 0.05, 0.1, 0.2, then the 0.4 cap (plus each attempt's open time and the host's
    # scheduling delay, which only lengthen a gap): the first is short, the fourth and fifth
    # reach the cap and stay there (no further doubling to 0.8 s)
    assert gaps[0] < 0.38 and min(gaps[3], gaps[4]) >= 0.38
    assert max(gaps[3], gaps[4]) < 0.8
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "lost again as soon as it opens" in warnings[0]
    assert not any("reconnected" in r.getMessage() for r in caplog.records)


def test_no_frame_hint_with_real_linktrack_decoder(caplog: pytest.LogCaptureFixture) -> None:
    """Bytes at the wrong baud rate look like noise: hint; real NodeFrame3 frames clear it."""
    caplog.set_level(logging.INFO, logger="drivers.ports")
    decoder = NLinkReader()
    with FakeSerialDevice() as dev:
        reader = PortReader(
            dev.path,
            lambda data, t: decoder.feed(data, t),
            name="uwb0",
            no_frame_timeout_s=0.2,
            frames_probe=lambda: decoder.frames_total,
        )
        with reader:
            wait_for(lambda: reader.stats()["connected"])
            noise = bytes([0x80, 0x00, 0xF8, 0x78]) * 8  # what a baud mismatch tends to give
            while not reader.stats()["no_frame_warning"]:
                dev.write(noise)
                time.sleep(0.02)
            assert decoder.frames_total == 0
            frame = encode_node_frame3(
                1, [(2, 1.5, -80.0, -78.0)], local_time_ms=1, system_time_ms=1
            )
            dev.write(frame)
            wait_for(lambda: not reader.stats()["no_frame_warning"])
    assert decoder.frames_total == 1
    assert sum("wrong baud rate" in r.getMessage() for r in caplog.records) == 1


def test_stop_all_waits_once_for_all_readers() -> None:
    """Readers stuck (here in their callback; live: in a connect timeout) cost the shutdown
    one wait in all, not one each: SIGTERM must end within 2 s however many ports hang."""
    release = threading.Event()
    entered = threading.Semaphore(0)

    def stuck(_data: bytes, _t: int) -> None:
        entered.release()
        release.wait(10)

    readers = [PortReader("loop://", stuck, name=f"loop{k}") for k in range(6)]
    try:
        for reader in readers:
            reader.start()
            wait_for(lambda r=reader: r.stats()["connected"])
            reader.write(b"x")
        for _ in readers:
            assert entered.acquire(timeout=10)
        t0 = time.monotonic()
        PortReader.stop_all(readers, timeout_s=0.3)
        assert time.monotonic() - t0 < 1.0  # one after another: 6 × 0.3 s
        assert all(r.alive for r in readers)  # still stuck: stop_all did not wait them out
    finally:
        release.set()
        for reader in readers:
            reader.stop(timeout_s=5)


def test_url_problem_refuses_only_what_no_source_can_open() -> None:
    # `udp:` (MAVProxy's spelling of udpin:) and an unknown pyserial scheme were taken for
    # file names and retried for ever; paths, registered prefixes and pyserial URLs pass.
    from drivers.ports import url_problem

    assert "unknown URL prefix udp:" in (url_problem("udp:0.0.0.0:14550") or "")
    assert "unknown URL scheme sockt://" in (url_problem("sockt://10.0.0.2:5760") or "")
    assert "unknown URL scheme a.b://" in (url_problem("a.b://x") or "")  # (had raised)
    for url in (
        "/dev/ttyACM0",
        "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1.3:1.0",
        "ttyACM0",
        "udpin:0.0.0.0:14550",
        "tcp:127.0.0.1:5760",
        "tlog:/var/log/flight.tlog?speed=inf",
        "loop://",
        "LOOP://",
        "socket://127.0.0.1:1",
        "spy:///dev/ttyACM0?file=dump.txt",
        "alt:///dev/ttyACM0?class=PosixPollSerial",
    ):
        assert url_problem(url) is None, url
