"""Live simulation: fake pty devices deliver exactly the simulated bytes to real port readers."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from drivers.base import make_decoder
from drivers.ports import PortReader
from sim.live import LiveSimulation, chunks_from_recording
from sim.scenario import load_scenario
from sim.session import simulate, write_session


def _wait_for(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_live_devices_deliver_the_session_bytes(tmp_path: Path) -> None:
    session = simulate(load_scenario("paper_tc1_0.5").with_duration(1.5), seed=4)
    rec, _ = write_session(session, tmp_path / "out", device_dir=tmp_path / "dev")
    chunks = chunks_from_recording(rec)
    assert chunks == {n: d.chunks for n, d in session.devices.items()}
    received: dict[str, bytearray] = {n: bytearray() for n in chunks}
    lock = threading.Lock()
    with LiveSimulation(session, tmp_path / "dev", speed=3.0) as live:
        assert set(live.paths) == set(session.devices)
        assert all(Path(p).parent == tmp_path / "dev" for p in live.paths.values())
        readers = []
        for name, path in live.paths.items():

            def on_chunk(data: bytes, _t: int, name: str = name) -> None:
                with lock:
                    received[name].extend(data)

            baud = session.devices[name].config.baudrate or 115200
            readers.append(PortReader(path, on_chunk, baudrate=baud, name=name))
        for r in readers:
            r.start()
        assert _wait_for(lambda: all(r.stats()["connected"] for r in readers))
        live.start()
        assert live.wait(timeout_s=30.0)
        want = {n: b"".join(c for _, c in ch) for n, ch in chunks.items()}
        assert _wait_for(lambda: all(len(received[n]) >= len(want[n]) for n in want))
        for r in readers:
            r.stop()
        assert not live.errors
    for name, data in want.items():
        assert bytes(received[name]) == data, name
    # and they decode: one frame per simulated UWB frame on a node port
    node = session.uwb.nodes[0]
    name = f"{node.robot}-uwb{node.node_id}"
    dec = make_decoder("linktrack")
    assert len(dec.feed(bytes(received[name]), 0)) == node.t_s.size


def test_close_ends_players_waiting_for_a_late_chunk(tmp_path: Path) -> None:
    """A sparse stream's player sleeps until its next chunk: close() wakes it, instead of
    leaving the thread behind after a 2 s join per device."""
    chunks = {"a": [(0, b"x"), (60_000_000_000, b"y")], "b": [(0, b"z")]}
    live = LiveSimulation(chunks, tmp_path / "dev")
    live.start(lead_s=0.0)
    assert _wait_for(lambda: live.bytes_written.get("b") == 1 or not live.playing(), 5.0)
    t0 = time.monotonic()
    live.close()
    assert not live.playing()
    assert time.monotonic() - t0 < 1.5
