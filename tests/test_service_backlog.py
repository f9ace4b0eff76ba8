"""A service that falls behind (an overloaded computer) keeps its main loop turning: it handles
its queue in bounded slices, still writes its status, and loses or reorders no queued data."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np

from runtime.service import Service
from runtime.session import Session
from tests.fleet_fixtures import circle_path, fleet_config, linktrack_chunks


class _Recorder:
    def __init__(self) -> None:
        self.estimates = []

    def write(self, estimates) -> None:
        self.estimates += estimates

    def reopen(self) -> None: ...

    def close(self) -> None: ...


def _backlogged(n_epochs: int, **kwargs):
    """A service whose queue already holds the last ``n_epochs`` of LinkTrack input (received
    on the host's monotonic clock, up to now), and the estimates a session fed the same chunks
    directly gives."""
    config = fleet_config()
    a, b = circle_path(n_epochs)
    start_ns = time.monotonic_ns() - n_epochs * 20_000_000
    chunks = [
        (device, start_ns + t, data)
        for device, t, data in linktrack_chunks(config, a, b, np.random.default_rng(0))
    ]
    half = len(chunks) // 2  # a reader's disconnect marker, queued in stream order
    chunks.insert(half, ("uwb0", chunks[half][1], None))
    out = _Recorder()
    service = Service(config, outputs=[out], queue_size=len(chunks) + 1, **kwargs)
    for chunk in chunks:
        service._queue.put_nowait(chunk)
    reference = Session(config, seed=0, strict_node_ids=True)
    expected = []
    for device, t, data in chunks:
        if data is None:
            reference.disconnected(device)
        else:
            expected += reference.feed(device, t, data)
    expected += reference.flush()
    return service, out, expected


def test_drain_returns_at_its_budget_and_the_slices_add_up_to_the_whole_queue():
    service, out, expected = _backlogged(150)
    slices = 1
    while not service._drain(timeout_s=0.0, budget_s=0.005):
        slices += 1
    assert service._queue.empty()
    assert slices >= 3  # 150 epochs take far longer than 5 ms
    service._emit_stages(service.session.flush_stages())
    assert out.estimates == expected
    assert service.session.counters["disconnects"] == 1


def test_a_backlogged_service_keeps_reporting_and_closes_no_epoch_ahead_of_its_queue():
    backlog_at_report: list[int] = []
    service, out, expected = _backlogged(
        500,
        report_period_s=0.05,
        on_report=lambda _: backlog_at_report.append(queue_size()),
        shutdown_budget_s=math.inf,  # the run loop is under test: shutdown handles all the rest
    )
    queue_size = service._queue.qsize
    assert service.run(duration_s=0.6) == 0
    # The loop came back to report while the queue was still full (an unbounded drain would
    # not report before the whole backlog was done) ...
    assert sum(1 for n in backlog_at_report if n > 0) >= 3
    # ... and the clock never closed an epoch whose data was still queued: the output is the
    # direct session's, epoch for epoch.
    assert out.estimates == expected
    assert service.session.batcher.counters["late_ranges"] == 0


def test_the_latency_of_an_epoch_counts_from_the_chunk_that_completed_it():
    """STATUS's latency is measured from the receive stamp of the data that closed the epoch
    (it had been measured from the chunk before, one frame interval more)."""
    service, _, _ = _backlogged(60)
    stamps: list[tuple[int | None, int]] = []  # (latency reference, stamp being handled)
    handling: list[int] = []

    class Probe(_Recorder):
        def write(self, estimates) -> None:
            stamps.append((service.health.last_data_ns, handling[-1]))

    service.outputs.append(Probe())
    while not service._queue.empty():
        item = service._queue.get_nowait()
        handling.append(item[1])
        service._handle(item)
    assert len(stamps) > 100
    assert all(reference == stamp for reference, stamp in stamps)


def test_the_clock_closes_no_epoch_ahead_of_a_read_still_in_flight():
    """A reader stamps a read, then is held up (a loaded host) before queueing it; the main
    loop, finding the queue empty, must not close that read's epoch on its clock: the live
    run would lose data that a replay of the same recording keeps."""
    service, out, expected = _backlogged(100)
    items = []
    while not service._queue.empty():
        items.append(service._queue.get_nowait())
    held = items[-8:]  # the last epoch's frames: stamped, not yet queued
    for item in items[:-8]:
        service._handle(item)
    device, stamp = held[0][0], held[0][1]
    service.readers[device].in_flight_ns = stamp
    time.sleep(0.1)  # the clock is now well past that epoch's latency bound
    service._advance_on_clock()
    assert max(e.t_ns for e in out.estimates) < stamp  # the held read's epoch is still open
    service.readers[device].in_flight_ns = None
    for item in held:
        service._handle(item)
    service._emit_stages(service.session.flush_stages())
    assert service.session.batcher.counters["late_ranges"] == 0
    assert out.estimates == expected


def test_a_ready_that_could_not_be_sent_is_sent_again(tmp_path):
    """systemd's notify queue full at boot: the first READY=1 is refused (EAGAIN); the service
    tries again on the next turns instead of counting it sent (systemd would kill it at
    TimeoutStartSec), and READY arrives once the queue has room."""
    import socket
    import threading

    from runtime.notify import Notifier

    path = str(tmp_path / "notify.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(path)
    filler = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    filler.setblocking(False)
    try:
        while True:  # until the listener's queue is full
            filler.sendto(b"X=1", path)
    except BlockingIOError:
        pass
    notifier = Notifier({"NOTIFY_SOCKET": path})
    service, _out, _expected = _backlogged(100, notifier=notifier, report_period_s=0.05)
    thread = threading.Thread(target=service.run, kwargs={"duration_s": 30.0})
    thread.start()
    try:
        deadline = time.monotonic() + 25
        while not (service.health.epochs_run and notifier.notify("PROBE=1") is False):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.3)  # READY tried (and refused) meanwhile
        assert not service.heartbeat.ready_sent
        listener.settimeout(0.5)
        got: list[str] = []
        deadline = time.monotonic() + 25  # its own: a loaded host may have spent the first
        while time.monotonic() < deadline and "READY=1" not in got:
            with contextlib.suppress(TimeoutError):
                got += listener.recv(65536).decode().split("\n")
        assert "READY=1" in got
        # the service thread marks itself ready only after its sendto() returned: the
        # datagram can be here before that line has run (a loaded host switches threads
        # in between), so wait for the flag too, with its own deadline
        deadline = time.monotonic() + 10
        while not service.heartbeat.ready_sent and time.monotonic() < deadline:
            time.sleep(0.01)
        assert service.heartbeat.ready_sent
    finally:
        service.stop()
        thread.join(10)
        listener.close()
        filler.close()


def test_a_chunk_lost_to_a_full_queue_breaks_its_devices_stream():
    """A full queue loses a chunk (or a disconnect marker): the device's next chunk is
    preceded by a disconnect, so its decoder drops the unfinished frame before the gap and
    the recording shows it; the loss is counted for that device."""
    config = fleet_config()
    service = Service(config, outputs=[_Recorder()], queue_size=4)
    on_chunk = service._make_callback("uwb0")
    for k in range(4):
        on_chunk(b"x", k)  # fills the queue
    on_chunk(b"lost", 4)
    service._on_state("uwb1", False)  # a disconnect marker lost too
    assert service.health.dropped_chunks == 2
    assert service.health.dropped_by_device == {"uwb0": 1, "uwb1": 1}
    assert service.device_health()["uwb0"]["dropped_chunks"] == 1
    while not service._queue.empty():
        service._handle(service._queue.get_nowait())
    on_chunk(b"next", 5)
    service._make_callback("uwb1")(b"next", 6)
    queued = [service._queue.get_nowait() for _ in range(4)]
    assert queued == [("uwb0", 5, None), ("uwb0", 5, b"next"), ("uwb1", 6, None),
                      ("uwb1", 6, b"next")]  # fmt: skip
    for item in queued:
        service._handle(item)
    assert service.session.counters["disconnects"] == 2


def test_the_status_file_reports_each_devices_recent_rate_and_age(tmp_path):
    """``--status-file``: the health as JSON every report period. The rate is over the last
    period: a device silent for the rest of the run shows 0, not its average since start."""
    import json

    path = tmp_path / "status.json"
    service, _out, _expected = _backlogged(
        100, report_period_s=0.05, status_path=path, shutdown_budget_s=math.inf
    )
    assert service.run(duration_s=1.0) == 0
    stopped = json.loads(path.read_text())  # written last at the stop
    assert stopped["stopped"] is True and stopped["healthy"] is False
    assert stopped["uptime_s"] >= 1.0 and stopped["time_unix_s"] > 1.7e9
    service._report()  # after the stop: all input handled
    service._report()  # a period without new data
    status = json.loads(path.read_text())
    assert status["stopped"] is False
    assert set(status["devices"]) == {f"uwb{n}" for n in (0, 1, 2, 3, 10, 11, 12, 13)}
    assert status["summary"].startswith(("ok", "degraded"))
    assert status["epochs"] > 0 and status["latency_ms_p99"] > 0
    for name, dev in status["devices"].items():
        assert dev["measurements_per_s"] == 0, name  # none in the last period
        assert dev["last_seen_age_s"] > 0.3 and dev["decode_errors"] == 0, name
        assert dev["decoder"]["frames_total"] > 0, name
    assert not path.with_name("status.json.tmp").exists()


def test_corrupt_frames_show_in_the_status_line_and_per_device():
    from drivers.linktrack import encode_node_frame3

    service = Service(fleet_config(), outputs=[_Recorder()])
    frame = bytearray(encode_node_frame3(0, [(10, 2.0, -80.0, -78.0)], local_time_ms=1,
                                         system_time_ms=1))  # fmt: skip
    frame[-1] ^= 0xFF  # its checksum
    service._handle(("uwb0", time.monotonic_ns(), bytes(frame)))
    service._handle(("uwb0", time.monotonic_ns(), bytes(64)))  # then 64 bytes of no frame
    discarded = len(frame) + 64
    assert service.device_health()["uwb0"]["decode_errors"] == discarded
    assert f"decode errors {discarded}" in service.summary()
    assert service.device_health()["uwb1"]["decode_errors"] == 0
