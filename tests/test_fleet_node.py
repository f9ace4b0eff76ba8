"""Two fleet members in one process: pty fake devices, Zenoh on loopback, systemd notify."""

from __future__ import annotations

import contextlib
import json
import math
import socket
import threading
import time

import numpy as np
import pytest

from drivers.base import make_decoder
from drivers.fake import FakeSerialDevice
from runtime.estimator.pipeline import PipelineOptions
from runtime.fleet.auth import Opened
from runtime.fleet.codec import encode_ranges
from runtime.fleet.link import free_ports
from runtime.fleet.node import FleetNode, NodeOptions
from runtime.notify import Notifier
from tests.fleet_fixtures import circle_path, fleet_config, linktrack_chunks

KEY = bytes(range(32))
NODES = (0, 1, 2, 3, 10, 11, 12, 13)


class Collect:
    """An output that keeps what it is given."""

    def __init__(self) -> None:
        self.estimates: list = []
        self.reopened = 0

    def write(self, estimates) -> None:
        self.estimates += list(estimates)

    def reopen(self) -> None:
        self.reopened += 1

    def close(self) -> None:
        pass


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def pinged_within(sock, seconds: float) -> bool:
    """Whether a WATCHDOG=1 arrives within ``seconds`` (what came before is dropped first)."""
    drain(sock)
    return wait_for(lambda: "WATCHDOG=1" in drain(sock), seconds)


def drain(sock) -> list[str]:
    out = []
    while True:
        try:
            out += sock.recv(65536).decode().split("\n")
        except (TimeoutError, BlockingIOError):
            return out


# The waits below are generous (a slow, shared CI host); they cost time only on failure.
@pytest.mark.timeout(300)
def test_robot_and_hub_members_in_one_process(tmp_path):
    devices = {n: FakeSerialDevice(tmp_path / f"uwb{n}") for n in NODES}
    config = fleet_config({n: str(d.path) for n, d in devices.items()})
    # 200 s of data: the feed must outlast every wait below on a slow host (it stops with
    # the test)
    ticks = 10000
    a, b = circle_path(ticks)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(2))
    notify_path = str(tmp_path / "notify.sock")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.settimeout(0.1)
    p_a, p_b = free_ports(2)
    common = {"fleet": "t", "key": KEY, "report_period_s": 0.2}
    out_a, out_b = Collect(), Collect()
    node_a = FleetNode(
        config,
        NodeOptions(robot="a", role="robot", listen=(f"tcp/127.0.0.1:{p_a}",),
                    connect=(f"tcp/127.0.0.1:{p_b}",), **common),
        [out_a],
        output_stages=("window", "pf"),  # its config's outputs.stages
        notifier=Notifier({"NOTIFY_SOCKET": notify_path, "WATCHDOG_USEC": "400000"}),
    )  # fmt: skip
    node_b = FleetNode(
        config,
        NodeOptions(robot="b", role="both", listen=(f"tcp/127.0.0.1:{p_b}",),
                    connect=(f"tcp/127.0.0.1:{p_a}",), status_path=tmp_path / "b.json",
                    **common),
        [out_b],
    )  # fmt: skip
    threads = [threading.Thread(target=n.run, daemon=True) for n in (node_a, node_b)]
    muted = threading.Event()
    quiet = threading.Event()  # set by the feeder once it writes nothing more to a's devices
    stop = threading.Event()

    def feed() -> None:
        start = time.monotonic()
        for k in range(ticks):
            if stop.is_set():
                return
            delay = start + k * 0.02 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            mute = muted.is_set()
            if mute:
                quiet.set()
            for dev, _t, data in chunks[16 * k : 16 * (k + 1)]:
                if mute and int(dev[3:]) < 10:
                    continue
                with contextlib.suppress(OSError, TimeoutError):
                    devices[int(dev[3:])].write(data, timeout_s=0.5)

    feeder = threading.Thread(target=feed, daemon=True)
    try:
        for t in threads:
            t.start()
        assert wait_for(lambda: node_b.link.peers() == 1, 30)
        feeder.start()
        assert wait_for(lambda: len(out_a.estimates) > 50, 60), node_b.status()
        messages = drain(notify)
        assert "READY=1" in messages
        assert wait_for(lambda: "WATCHDOG=1" in drain(notify), 10)
        muted.set()  # robot a's devices go quiet: its watchdog stops
        assert wait_for(quiet.is_set, 10)
        # Robot a's data is judged by when it was read, so the pings stop two device timeouts
        # after its newest read. A fixed sleep from the mute does not say when that is on a
        # slow host (readers and the main loop lag the mute): wait for a whole second without
        # a ping, with a deadline; with data still fresh in healthy() (a broken check) the
        # pings go on every 0.2 s and the wait fails. Silence must come with stale data, the
        # readers alive: the watchdog stopped for the muted devices, not for a stalled loop.
        timeout_ns = node_a._timeout_ns

        def stale() -> bool:
            age_ns = time.monotonic_ns() - max(node_a.device_last_ns.values())
            return age_ns > 2 * timeout_ns and all(r.alive for r in node_a.readers.values())

        assert wait_for(lambda: not pinged_within(notify, 1.0) and stale(), 30)
        assert not node_a.healthy(time.monotonic_ns())  # the silence is the freshness check's
        muted.clear()
        assert wait_for(lambda: "WATCHDOG=1" in drain(notify), 30)
    finally:
        stop.set()
        for n in (node_a, node_b):
            n.stop()
        for t in threads:
            t.join(10)
        for d in devices.values():
            d.close()
        notify.close()
    final = json.loads((tmp_path / "b.json").read_text())  # written at the stop
    assert final["stopped"] is True and final["healthy"] is False
    # robot a received what hub b computed, from b only
    assert node_a.current_hub(time.monotonic_ns()) in (None, "b")
    sent = {(e.t_ns, e.stage) for e in out_b.estimates}
    got = {(e.t_ns, e.stage) for e in out_a.estimates}
    assert got and got <= sent
    # b publishes every stage; a writes the stages of its outputs.stages, b all
    assert {e.stage for e in out_b.estimates} == set(PipelineOptions().stages)
    assert {e.stage for e in out_a.estimates} == {"window", "pf"}
    window = [e for e in out_b.estimates if e.stage == "window" and not e.degraded]
    assert any(e.degraded for e in out_b.estimates)  # while a was quiet
    assert len(window) > 50
    assert node_b.status()["auth"]["accepted"] > 0


def test_a_backlogged_hub_flags_nothing_that_arrived_in_time(tmp_path):
    """A hub working off a queue of data received over the last 6 s: its own robot's serial
    data and a peer's messages are judged by when they arrived, so no estimate is degraded,
    and its status says how far behind it is instead of listing everyone as unheard."""
    config = fleet_config()  # robots a (nodes 0-3) and b (10-13); this member is b, the hub
    n_epochs = 300
    a, b = circle_path(n_epochs)
    (port,) = free_ports(1)
    out = Collect()
    node = FleetNode(
        config,
        NodeOptions(fleet="t", robot="b", role="both", key=KEY,
                    listen=(f"tcp/127.0.0.1:{port}",)),
        [out],
    )  # fmt: skip
    try:
        now_mono = time.monotonic_ns()
        start_mono = now_mono - n_epochs * 20_000_000
        real_minus_mono = node._real_minus_mono_ns
        decoder = make_decoder("linktrack", {})
        session = 0
        read_ns: dict[str, int] = {}  # robot b's devices: when their newest chunk was read
        for device, t, data in linktrack_chunks(config, a, b, np.random.default_rng(1)):
            mono = start_mono + t
            if int(device[3:]) >= 10:  # robot b's own ports
                node._put(("chunk", device, mono, data))
                read_ns[device] = mono
                continue
            real = mono + real_minus_mono  # robot a's ranges, as its messages reach the hub
            for item in decoder.feed(data, real):
                records = decoder.measurements(item, real)
                session += 1
                opened = Opened("a", 1, session, real, encode_ranges(device, records))
                node._put(("meas", "relpose/t/a/ranges", opened, real))
        assert node._drain(timeout_s=0.0, budget_s=0.01) is False  # 6 s of data take longer
        node._caught_up = False
        status = node.status()["hub"]
        assert status["behind_s"] > 1.0
        assert status["degraded"] == []  # in the data handled so far, both robots are heard
        assert node._drain(timeout_s=0.0, budget_s=math.inf) is True
        node._caught_up = True
        assert node.status()["hub"]["behind_s"] == 0.0
        # the local devices' freshness (watchdog, health reports) goes by when their data was
        # read, not by when the backlog got to it: a member behind its queue must not count
        # old data as fresh
        assert node.device_last_ns == read_ns
    finally:
        node.link.close()
    window = [e for e in out.estimates if e.stage == "window"]
    assert len(window) > 0.9 * n_epochs
    assert not any(e.degraded for e in out.estimates)


@pytest.mark.timeout(120)
def test_a_member_records_its_devices_and_marks_a_reconnect(tmp_path):
    """With a ``recording`` section a member records the raw bytes of its own devices (not
    the other robots'), stamped in the common time base, and a device's disconnect; after the
    reconnect the odometry decoder's next sample is a discontinuity (board time runs on
    across the unplug, so nothing else would make it one)."""
    from drivers.fake_odometry import FakeWheelBoard
    from drivers.recording import EVENT_DISCONNECTED, RecordingReader

    board = FakeWheelBoard(lambda t: (0.1 * t, 0.0, 0.0), 2.0, rate_hz=20.0)
    rec = tmp_path / "a.mcap"
    extra = (
        f"  - {{name: odo, driver: serial-odometry, url: '{board.path}', robot: a}}\n"
        f"recording:\n  path: '{rec}'\n"
    )
    config = fleet_config(extra=extra)
    (port,) = free_ports(1)
    node = FleetNode(
        config,
        NodeOptions(fleet="t", robot="a", role="robot", key=KEY, listen=(f"tcp/127.0.0.1:{port}",)),
    )
    thread = threading.Thread(target=node.run, daemon=True)
    started_ns = time.time_ns()
    decoder = node.decoders["odo"]
    try:
        thread.start()
        assert wait_for(lambda: node.readers["odo"].stats()["connected"], 10)
        sent = board.play(0.0, 0.975, speed=4.0)
        assert wait_for(lambda: decoder.counters()["bytes"] == sent, 10), decoder.counters()
        board.unplug()
        assert wait_for(lambda: node.counters["disconnects"] == 1, 10)
        board.replug()
        assert wait_for(lambda: node.readers["odo"].stats()["connected"], 10)
        sent += board.play(1.0, 2.0, speed=4.0)
        assert wait_for(lambda: decoder.counters()["bytes"] == sent, 10), decoder.counters()
    finally:
        node.stop()
        thread.join(10)
        board.close()
    assert decoder.counters()["discontinuities"] == 2  # the first sample, and the reconnect
    reader = RecordingReader(rec)
    assert reader.metadata["source"] == "relpose fleet run"
    assert reader.metadata["time_base"] == "realtime"
    assert sorted(reader.devices) == ["odo", "uwb0", "uwb1", "uwb2", "uwb3"]  # robot a's only
    items = list(reader.chunks_and_events())
    assert all(started_ns <= t <= time.time_ns() for _, t, _ in items)  # CLOCK_REALTIME
    kinds = [("event", data["event"]) if isinstance(data, dict) else ("bytes", device)
             for device, _, data in items]  # fmt: skip
    gone = kinds.index(("event", EVENT_DISCONNECTED))
    assert ("bytes", "odo") in kinds[:gone] and ("bytes", "odo") in kinds[gone + 1 :]
    assert sum(len(data) for _, _, data in reader.chunks(["odo"])) == sent


def _recording_member(tmp_path, board_path: str):
    from runtime.fleet.node import FleetNode as Node

    rec = tmp_path / "a.mcap"
    extra = (
        f"  - {{name: odo, driver: serial-odometry, url: '{board_path}', robot: a}}\n"
        f"recording:\n  path: '{rec}'\n"
    )
    (port,) = free_ports(1)
    options = NodeOptions(fleet="t", robot="a", role="robot", key=KEY,
                          listen=(f"tcp/127.0.0.1:{port}",))  # fmt: skip
    return Node(fleet_config(extra=extra), options), rec


def test_a_members_recorded_stamps_never_go_back_for_a_device(tmp_path):
    """The monotonic-to-realtime offset moves (refreshed every second; a clock step): a
    device's stamps are held at its previous one, so a replay keeps its bytes in order."""
    from drivers.recording import RecordingReader
    from drivers.serial_odometry import encode_pose_sentence

    node, rec = _recording_member(tmp_path, "/dev/null")
    try:
        sentences = [encode_pose_sentence(0.05 * k, 0.01 * k, 0.0, 0.0) for k in range(4)]
        node._handle(("chunk", "odo", 1_000_000_000, sentences[0]))
        node._real_minus_mono_ns -= 5_000_000_000  # the clock stepped back 5 s
        node._handle(("chunk", "odo", 1_050_000_000, sentences[1]))
        node._handle(("chunk", "odo", 7_000_000_000, sentences[2]))  # past the step
        node._handle(("gone", "odo", 7_000_000_001))
    finally:
        node.recording.close()
        node.link.close()
    items = list(RecordingReader(rec).chunks_and_events())
    stamps = [t for _, t, _ in items]
    assert stamps == sorted(stamps) and stamps[0] == stamps[1] < stamps[2] <= stamps[3]
    assert [d for _, _, d in items[:3]] == sentences[:3]  # in the order read


def test_a_member_that_fails_still_finishes_its_recording(tmp_path):
    """A bug raised on a queued chunk stops the loop (exit 1); the shutdown does not handle
    the queue again, records what is queued, and finishes the file (footer, summary)."""
    from drivers.recording import RecordingReader
    from drivers.serial_odometry import encode_pose_sentence

    node, rec = _recording_member(tmp_path, "/dev/null")
    calls = []

    def broken(device, mono_ns, data):
        calls.append(device)
        raise RuntimeError("a bug")

    node._local_chunk = broken
    for k in range(3):
        node._put(("chunk", "odo", 1_000_000_000 + k, encode_pose_sentence(0.05 * k, 0, 0, 0)))
    assert node.run(duration_s=5.0) == 1
    assert calls == ["odo"]  # the failing item is not handled a second time
    assert node.counters["chunks_recorded_not_handled"] == 2
    reader = RecordingReader(rec)
    assert reader.truncated_at == {}  # finished, not cut
    assert len(list(reader.chunks(["odo"]))) == 2


def test_recording_path_is_said_ignored_only_by_a_member_without_devices(tmp_path, caplog):
    # a hub (no devices of its own) says the recording section does nothing for it, and with
    # --journal still says so; a robot member records and says nothing of the kind
    import logging

    config = fleet_config(extra=f"recording:\n  path: '{tmp_path / 'rec.mcap'}'\n")
    ports = free_ports(3)
    cases = [("hub", None), ("hub", tmp_path / "journal.mcap"), ("robot", None)]
    said = []
    for (role, journal), port in zip(cases, ports, strict=True):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="relpose.fleet"):
            node = FleetNode(
                config,
                NodeOptions(fleet="t", robot="a", role=role, key=KEY, journal_path=journal,
                            listen=(f"tcp/127.0.0.1:{port}",)),
            )  # fmt: skip
        said.append(("recording.path ignored" in caplog.text, "hub journal to" in caplog.text))
        node.link.close()
        for closable in (node.recording, node.journal):
            if closable is not None:
                closable.close()
    assert said == [(True, False), (True, True), (False, False)]


def test_a_member_publishes_the_frames_its_decoder_still_holds_at_shutdown(tmp_path):
    """A complete LinkTrack frame inside a data block of an open NodeFrame0 candidate is held
    by the decoder until that candidate settles; the shutdown publishes it, as the service's
    flush does, instead of losing the member's last ranges."""
    from drivers.linktrack import encode_node_frame3

    held = encode_node_frame3(0, [(10, 2.5, -80.0, -78.0)], local_time_ms=2, system_time_ms=2)
    # a false NodeFrame0 header whose first data block claims 60 bytes (not all arrive)
    head = b"\x55\x02" + (11 + 4 + 60 + 1).to_bytes(2, "little") + bytes(6) + b"\x01"
    block = b"\x00\x01" + (60).to_bytes(2, "little")
    (port,) = free_ports(1)
    options = NodeOptions(fleet="t", robot="a", role="robot", key=KEY,
                          listen=(f"tcp/127.0.0.1:{port}",))  # fmt: skip
    node = FleetNode(fleet_config(), options)
    published = []
    real_put = node.link.put

    def put(key, payload):
        published.append(key)
        real_put(key, payload)

    node.link.put = put
    node._handle(("chunk", "uwb0", 1_000_000_000, head + block + held))
    assert published == []  # held behind the unsettled candidate
    node._shutdown()
    assert published == ["relpose/t/a/ranges"]
    assert node.device_measurements["uwb0"] == 1


def test_a_members_read_lost_to_a_full_queue_breaks_that_devices_stream(tmp_path):
    """As in the service: the device's next chunk is preceded by a disconnect, so its decoder
    drops the unfinished frame before the gap."""
    import queue as queue_module

    (port,) = free_ports(1)
    options = NodeOptions(fleet="t", robot="a", role="robot", key=KEY,
                          listen=(f"tcp/127.0.0.1:{port}",))  # fmt: skip
    node = FleetNode(fleet_config(), options)
    try:
        node._queue = queue_module.Queue(maxsize=2)
        on_chunk = node._on_chunk("uwb0")
        on_chunk(b"a", 1)
        on_chunk(b"b", 2)
        on_chunk(b"lost", 3)
        assert node.counters["queue_full"] == 1
        node._queue.get_nowait()
        node._queue.get_nowait()
        on_chunk(b"next", 4)
        assert [node._queue.get_nowait() for _ in range(2)] == [
            ("gone", "uwb0", 4),
            ("chunk", "uwb0", 4, b"next"),
        ]
    finally:
        node.link.close()


def test_a_hub_is_healthy_while_nothing_reaches_it_and_judged_by_its_epochs_after():
    """A hub started before its robots (or with the fleet gone quiet) keeps pinging the
    watchdog: a restart would not bring the robots. While measurements reach it, its
    pipeline must process epochs."""
    (port,) = free_ports(1)
    options = NodeOptions(fleet="t", robot="a", role="hub", key=KEY,
                          listen=(f"tcp/127.0.0.1:{port}",))  # fmt: skip
    node = FleetNode(fleet_config(), options)
    try:
        now = time.monotonic_ns()
        assert node.healthy(now)  # nothing heard yet
        age = 2 * node._timeout_ns
        node._fed_hub()  # measurements reach it, and no epoch runs
        fed = node._hub_fed_ns
        assert node.healthy(fed)  # the first epoch is not due yet
        node._hub_fed_ns = fed + age  # still fed
        assert not node.healthy(fed + age + 1)
        node.hub.session.pipeline.counters["epochs"] += 1  # an epoch processed
        assert node.healthy(fed + age + 2)
        assert node.healthy(fed + 10 * age)  # quiet again: nothing to estimate
    finally:
        node.link.close()


def test_a_members_ready_and_watchdog_refused_by_a_full_notify_queue_are_sent_again(tmp_path):
    """systemd's notify queue full at boot: the member's READY=1 and WATCHDOG=1 are refused
    (EAGAIN). It sends them again (as the service does) instead of counting them sent:
    systemd would kill a member that never said READY at TimeoutStartSec."""
    path = str(tmp_path / "notify.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(path)
    filler = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    filler.setblocking(False)
    with contextlib.suppress(BlockingIOError):
        while True:  # until the listener's queue is full
            filler.sendto(b"X=1", path)
    (port,) = free_ports(1)
    options = NodeOptions(fleet="t", robot="a", role="hub", key=KEY, report_period_s=60.0,
                          listen=(f"tcp/127.0.0.1:{port}",))  # fmt: skip
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "60000000"})
    node = FleetNode(fleet_config(), options, notifier=notifier)
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    try:
        time.sleep(0.5)  # READY and the first WATCHDOG tried (and refused) meanwhile
        listener.settimeout(0.5)
        got: list[str] = []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not {"READY=1", "WATCHDOG=1"} <= set(got):
            with contextlib.suppress(TimeoutError):
                got += listener.recv(65536).decode().split("\n")
        assert "READY=1" in got and "WATCHDOG=1" in got
    finally:
        node.stop()
        thread.join(10)
        listener.close()
        filler.close()
