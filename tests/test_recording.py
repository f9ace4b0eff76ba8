"""The MCAP recording format: round trip, standard-reader compatibility, truncation and crash
safety, rotation, and replay through the real decoders equal to the live run."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from drivers import base
from drivers.fake import FakeSerialDevice
from drivers.linktrack import NLinkReader, decode_frame, encode_node_frame3
from drivers.ports import PortReader
from drivers.recording import (
    FORMAT_NAME,
    FORMAT_VERSION,
    RecordingError,
    RecordingReader,
    RecordingWriter,
    decode_recording,
    part_path,
)

REPO = Path(__file__).resolve().parents[1]
CONFIG_YAML = "robots:\n  r1:\n    body_height_m: 0.2\n"


class LineDecoder:
    """A tiny StreamDecoder for tests: one item per newline-terminated line."""

    driver = "test-lines"

    def __init__(self, upper: bool = False) -> None:
        self.upper = upper
        self.buf = b""
        self.lines = 0

    def feed(self, chunk: bytes, host_time_ns: int) -> list[bytes]:
        self.buf += chunk
        *lines, self.buf = self.buf.split(b"\n")
        self.lines += len(lines)
        return [line.upper() if self.upper else line for line in lines]

    def measurements(self, item: Any, host_time_ns: int) -> list[Any]:
        return []

    def to_json(self, item: bytes) -> dict[str, Any]:
        return {"line": item.decode()}

    def counters(self) -> dict[str, int]:
        return {"lines": self.lines}


@pytest.fixture
def line_driver(monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setitem(base.DRIVERS, "test-lines", f"{__name__}:LineDecoder")
    return "test-lines"


def wait_for(condition: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.005)


def test_round_trip_devices_chunks_json_metadata_config(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    rng = random.Random(1)
    sent: list[tuple[str, int, bytes]] = []
    with RecordingWriter(path, metadata={"site": "lab"}, config_yaml=CONFIG_YAML) as w:
        w.add_device(
            "uwb0",
            driver="linktrack",
            robot="r1",
            port="/dev/ttyACM0",
            baudrate=921600,
            options={"kinds": ["node_frame2"]},
        )
        w.add_device("odom", driver="mavlink", robot="r1", port="udpin:0.0.0.0:14550")
        for i in range(300):
            dev = "uwb0" if i % 3 else "odom"
            data = rng.randbytes(rng.randint(1, 300))
            sent.append((dev, 10_000 + i * 1000, data))
            w.write_chunk(dev, 10_000 + i * 1000, data)
            if i % 30 == 0:
                w.write_json(
                    "/truth/r1", 10_000 + i * 1000, {"x": i * 0.1, "y": -1.0, "theta": 0.5}
                )
        w.write_json("/estimate/r1/r2", 99, {"x": 1.0, "y": 2.0, "theta": 0.0, "stage": "pf"})
    r = RecordingReader(path)
    assert r.metadata == {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "site": "lab"}
    assert r.config_yaml == CONFIG_YAML
    assert r.devices["uwb0"].driver == "linktrack" and r.devices["uwb0"].baudrate == 921600
    assert r.devices["uwb0"].options == {"kinds": ["node_frame2"]}
    assert r.devices["odom"].port == "udpin:0.0.0.0:14550" and r.devices["odom"].baudrate is None
    assert list(r.chunks()) == sent
    assert list(r.chunks(["odom"])) == [s for s in sent if s[0] == "odom"]
    truth = list(r.json_messages("/truth/"))
    assert len(truth) == 10 and truth[1] == (
        "/truth/r1",
        40_000,
        {"x": 3.0, "y": -1.0, "theta": 0.5},
    )
    assert [t for t, _, _ in r.json_messages("/estimate/")] == ["/estimate/r1/r2"]
    assert r.truncated_at == {} and r.corrupt_chunks == 0
    assert r.time_range_ns() == (99, 10_000 + 299 * 1000)
    with pytest.raises(RecordingError, match="unknown devices"):
        list(r.chunks(["nope"]))


def test_opens_in_the_standard_mcap_reader(tmp_path: Path) -> None:
    path = tmp_path / "std.mcap"
    with RecordingWriter(path, config_yaml=CONFIG_YAML) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        for i in range(100):
            w.write_chunk("uwb0", i, b"\x55\x04" * 10)
        w.write_json("/truth/r1", 5, {"x": 0.0, "y": 0.0, "theta": 0.0})
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 101
        channels = {c.topic: c for c in summary.channels.values()}
        assert channels["/raw/uwb0"].message_encoding == "application/octet-stream"
        assert channels["/raw/uwb0"].metadata["driver"] == "linktrack"
        truth = channels["/truth/r1"]
        assert truth.message_encoding == "json"
        assert summary.schemas[truth.schema_id].encoding == "jsonschema"
        assert json.loads(summary.schemas[truth.schema_id].data)["required"] == ["x", "y", "theta"]
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert reader.get_header().profile == "relpose"
        assert [a.name for a in reader.iter_attachments()] == ["fleet.yaml"]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["relpose.recording"]["format"] == FORMAT_NAME


def test_chunks_come_in_log_time_order_across_overlapping_chunks(tmp_path: Path) -> None:
    path = tmp_path / "order.mcap"
    rng = random.Random(7)
    # two devices written by different threads stamp slightly out of order
    times = [10_000 + 1_000 * i + rng.randint(-2_500, 2_500) for i in range(2000)]
    with RecordingWriter(path, chunk_bytes=2_000, compression="lz4") as w:
        w.add_device("a", driver="x", robot="r1", port="loop://")
        w.add_device("b", driver="x", robot="r2", port="loop://")
        for i, t in enumerate(times):
            w.write_chunk("ab"[i % 2], t, i.to_bytes(4, "little"))
    got = list(RecordingReader(path).chunks())
    assert [t for _, t, _ in got] == sorted(times)
    assert sorted(int.from_bytes(d, "little") for _, _, d in got) == list(range(2000))


def test_truncated_file_yields_every_complete_chunk(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    sizes: list[int] = []
    with RecordingWriter(path, config_yaml=CONFIG_YAML, chunk_bytes=1 << 20) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        for k in range(8):
            for i in range(25):
                w.write_chunk("uwb0", k * 1000 + i, bytes([k, i]) * 40)
            w.flush()  # exactly 25 messages per chunk
            sizes.append(path.stat().st_size)
    full = path.read_bytes()
    expected = list(RecordingReader(path).chunks())
    assert len(expected) == 200
    for k, size in enumerate(sizes[:-1]):
        # the next chunk record starts right after this flush; its message indexes follow it
        assert full[size] == 0x06
        chunk_end = size + 9 + int.from_bytes(full[size + 1 : size + 9], "little")
        cuts = {size: k + 1, size + 1: k + 1, size + 20: k + 1, (size + chunk_end) // 2: k + 1}
        cuts[chunk_end - 1] = k + 1
        cuts[chunk_end] = k + 2  # chunk complete, its message indexes cut off
        for cut, n_chunks in cuts.items():
            cut_path = tmp_path / f"cut-{k}-{cut}.mcap"
            cut_path.write_bytes(full[:cut])
            r = RecordingReader(cut_path)
            assert list(r.chunks()) == expected[: 25 * n_chunks], (k, cut)
            assert r.truncated_at[str(cut_path)] <= cut
            assert r.config_yaml == CONFIG_YAML and set(r.devices) == {"uwb0"}
    header_only = tmp_path / "header.mcap"
    header_only.write_bytes(full[: sizes[0] // 2])
    assert list(RecordingReader(header_only).chunks()) == []


_CHILD = """
import sys
from drivers.recording import RecordingWriter
w = RecordingWriter(sys.argv[1], config_yaml="a: 1\\n", flush_interval_s=3600)
w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
i = 0
while True:
    w.write_chunk("uwb0", i, i.to_bytes(8, "little") * 16)
    i += 1
    if i % 50 == 0:
        w.flush()
        print(i, flush=True)
"""


def test_kill_9_keeps_every_flushed_chunk(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        flushed = 0
        while flushed < 500:
            flushed = int(child.stdout.readline())
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    r = RecordingReader(path)
    got = list(r.chunks())
    assert len(got) >= 500 and len(got) % 50 == 0
    assert got == [("uwb0", i, i.to_bytes(8, "little") * 16) for i in range(len(got))]
    assert r.config_yaml == "a: 1\n" and str(path) in r.truncated_at


def test_corrupt_chunk_is_counted_and_skipped(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with RecordingWriter(path, compression="none", chunk_bytes=1 << 20) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        for k in range(3):
            for i in range(10):
                w.write_chunk("uwb0", k * 100 + i, b"ABCDEFGH%d" % k)
            w.flush()
    data = bytearray(path.read_bytes())
    where = data.index(b"ABCDEFGH1")  # a message inside the second chunk
    data[where] ^= 0xFF
    path.write_bytes(bytes(data))
    r = RecordingReader(path)
    got = list(r.chunks())
    assert [t for _, t, _ in got] == list(range(10)) + list(range(200, 210))
    assert r.corrupt_chunks == 1


def test_not_an_mcap_file(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"\xaa\x55 not mcap at all")
    with pytest.raises(RecordingError, match=r"x\.mcap: not an MCAP file \(bad magic at byte 0\)"):
        RecordingReader(path)


def test_writer_rejects_bad_use(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="reserved"):
        RecordingWriter(tmp_path / "a.mcap", metadata={"format": "mine"})
    with RecordingWriter(tmp_path / "b.mcap") as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="p")
        with pytest.raises(RecordingError, match="added twice"):
            w.add_device("uwb0", driver="linktrack", robot="r1", port="p")
        with pytest.raises(RecordingError, match="unknown device 'uwb1'"):
            w.write_chunk("uwb1", 0, b"x")
        with pytest.raises(RecordingError, match="not JSON-serializable"):
            w.write_json("/truth/r1", 0, {"x": float("nan")})
        with pytest.raises(RecordingError, match="must start with"):
            w.write_json("/raw/uwb0", 0, {})
    with pytest.raises(RecordingError, match="closed"):
        w.write_chunk("uwb0", 0, b"x")


def test_rotation_parts_read_as_one_recording(tmp_path: Path) -> None:
    path = tmp_path / "long.mcap"
    rng = random.Random(3)
    sent = []
    with RecordingWriter(
        path, config_yaml=CONFIG_YAML, rotate_bytes=20_000, chunk_bytes=4_000
    ) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        for i in range(400):
            data = rng.randbytes(200)  # incompressible
            sent.append(("uwb0", i, data))
            w.write_chunk("uwb0", i, data)
            if i % 40 == 0:
                w.write_json("/truth/r1", i, {"x": 0.0, "y": 0.0, "theta": 0.0})
    assert len(w.files) >= 3 and w.files[0] == part_path(path, 0)
    assert not path.exists()
    for part in w.files:  # each part is a self-contained recording
        single = RecordingReader([part])
        assert set(single.devices) == {"uwb0"} and single.config_yaml == CONFIG_YAML
    r = RecordingReader(path)
    assert list(r.chunks()) == sent
    assert len(list(r.json_messages("/truth/"))) == 10
    assert r.metadata["format"] == FORMAT_NAME


def write_until_failures(w: RecordingWriter, rng: random.Random, i: int, failures: int) -> int:
    """Write 200-byte chunks to ``uwb0`` from stamp ``i`` until ``failures`` of them raised
    OSError; the next stamp."""
    failed = 0
    while failed < failures:
        try:
            w.write_chunk("uwb0", i, rng.randbytes(200))
        except OSError:
            failed += 1
        i += 1
    return i


def rotated_once(folder: Path, rng: random.Random) -> tuple[RecordingWriter, int]:
    """A writer rotating at 20 kB into ``folder`` (made here), written with 200-byte chunks of
    ``uwb0`` up to its first rotation; the writer and the next stamp."""
    folder.mkdir()
    w = RecordingWriter(folder / "r.mcap", config_yaml=CONFIG_YAML, rotate_bytes=20_000,
                        chunk_bytes=4_000)  # fmt: skip
    w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
    i = 0
    while len(w.files) == 1:
        w.write_chunk("uwb0", i, rng.randbytes(200))
        i += 1
    return w, i


def test_a_part_that_cannot_be_opened_is_retried_at_the_next_write(tmp_path: Path) -> None:
    """The folder's path taken by a file under a rotating writer: the write that rotates, and
    each one after it while the part cannot be opened there, raises OSError (the service
    counts it); once the path is a folder again the next write opens the part and the
    recording goes on (it used to keep the closed part and raise ValueError forever, which no
    caller caught)."""
    folder = tmp_path / "rec"
    rng = random.Random(5)
    w, i = rotated_once(folder, rng)
    for part in w.files[:-1]:  # kept aside
        part.rename(tmp_path / part.name)
    w.files[-1].unlink()
    folder.rmdir()
    folder.write_bytes(b"")  # no folder can be made there
    i = write_until_failures(w, rng, i, 5)
    folder.unlink()
    folder.mkdir()
    kept = []
    for k in range(10):
        data = rng.randbytes(200)
        w.write_chunk("uwb0", i + k, data)
        kept.append(("uwb0", i + k, data))
    w.close()
    assert list(RecordingReader(w.files[-1]).chunks())[-10:] == kept


def test_a_folder_removed_under_a_rotating_writer_is_made_again(tmp_path: Path) -> None:
    """The folder removed while the recording runs (an operator freeing space): the next part
    makes it again, and not one write fails (before, every write failed for the rest of the
    run, the part could not be opened in a folder that was gone)."""
    folder = tmp_path / "rec"
    rng = random.Random(6)
    w, i = rotated_once(folder, rng)
    shutil.rmtree(folder)
    kept = []
    for k in range(300):  # past the next rotation
        data = rng.randbytes(200)
        w.write_chunk("uwb0", i + k, data)
        kept.append(("uwb0", i + k, data))
    w.close()
    made_again = w.files[2:]  # part 1 went with the folder
    assert len(made_again) >= 2 and all(part.parent == folder for part in made_again)
    got = list(RecordingReader(made_again).chunks())
    assert len(got) > 100 and got == kept[-len(got) :]  # everything since part 2 began


def test_a_part_whose_head_cannot_be_written_is_closed_and_listed_once(tmp_path: Path) -> None:
    """The next part opens but its head hits a full disk (the part is /dev/full): the handle
    is closed, the part is not listed, and once there is space it is started again and
    listed once (before, each retry leaked a handle and listed the part again)."""
    path = tmp_path / "r.mcap"
    rng = random.Random(6)
    w = RecordingWriter(path, config_yaml=CONFIG_YAML, rotate_bytes=20_000, chunk_bytes=4_000)
    w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
    part_path(path, 1).symlink_to("/dev/full")
    i = write_until_failures(w, rng, 0, 3)
    assert w.files == [part_path(path, 0)]
    part_path(path, 1).unlink()
    kept = [("uwb0", i + k, rng.randbytes(200)) for k in range(10)]
    for device, t, data in kept:
        w.write_chunk(device, t, data)
    w.close()
    assert w.files == [part_path(path, k) for k in range(len(w.files))]
    assert list(RecordingReader(w.files[1]).chunks())[:10] == kept


def _write_run(path: Path, tag: int, n: int, **kwargs: Any) -> tuple[RecordingWriter, list]:
    """One run of ``n`` incompressible chunks whose first byte is ``tag``."""
    rng = random.Random(tag)
    sent = []
    with RecordingWriter(path, chunk_bytes=4_000, **kwargs) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        for i in range(n):
            data = bytes([tag]) + rng.randbytes(199)
            sent.append(("uwb0", i, data))
            w.write_chunk("uwb0", i, data)
    return w, sent


@pytest.mark.parametrize("rotate", [None, 20_000])
def test_a_restarted_run_keeps_the_earlier_recording(tmp_path: Path, rotate: int | None) -> None:
    """``keep_existing`` (the service's mode: systemd restarts it after a failure): the new
    run goes next to the old one, which stays whole, and neither reads parts of the other."""
    path = tmp_path / "run.mcap"
    first, sent_a = _write_run(path, 1, 400, rotate_bytes=rotate, keep_existing=True)
    second, sent_b = _write_run(path, 2, 100, rotate_bytes=rotate, keep_existing=True)
    third, _ = _write_run(path, 3, 10, rotate_bytes=rotate, keep_existing=True)
    assert first.path == path
    assert second.path == tmp_path / "run.1.mcap" and third.path == tmp_path / "run.2.mcap"
    for f in third.files:  # n follows the highest taken (file or parts), not a gap
        f.rename(f.with_name(f.name.replace("run.2", "run.7")))
    fourth, _ = _write_run(path, 4, 10, rotate_bytes=rotate, keep_existing=True)
    assert fourth.path == tmp_path / "run.8.mcap"
    assert list(RecordingReader(path).chunks()) == sent_a
    assert list(RecordingReader(second.path).chunks()) == sent_b


@pytest.mark.parametrize("rotate", [None, 20_000])
def test_restarted_runs_of_a_path_without_suffix_keep_every_run(
    tmp_path: Path, rotate: int | None
) -> None:
    # recording.path "rec": before, the second run went to "rec.1", whose parts part_path
    # named "rec-0000.1", which unused_path did not see: the third run overwrote the second
    path = tmp_path / "rec"
    runs = [
        _write_run(path, tag, 150, rotate_bytes=rotate, keep_existing=True) for tag in (1, 2, 3)
    ]
    assert [w.path.name for w, _ in runs] == ["rec", "rec.1.mcap", "rec.2.mcap"]
    for w, sent in runs:
        assert list(RecordingReader(w.path).chunks()) == sent


def test_a_replaced_rotated_recording_leaves_no_stale_part(tmp_path: Path) -> None:
    """Without ``keep_existing`` a new recording replaces the old one whole: a shorter run's
    parts are not followed by the longer earlier run's leftovers, nor hidden by an old
    unrotated file of the same name."""
    path = tmp_path / "run.mcap"
    path.write_bytes(b"an old unrotated recording")
    long_run, _ = _write_run(path, 1, 400, rotate_bytes=20_000)
    short_run, sent = _write_run(path, 2, 60, rotate_bytes=20_000)
    assert len(long_run.files) > len(short_run.files) + 1
    assert sorted(tmp_path.iterdir()) == sorted(short_run.files)
    assert list(RecordingReader(path).chunks()) == sent


def test_decode_recording_uses_driver_options(tmp_path: Path, line_driver: str) -> None:
    path = tmp_path / "lines.mcap"
    with RecordingWriter(path) as w:
        w.add_device("a", driver=line_driver, robot="r1", port="loop://", options={"upper": True})
        w.add_device("b", driver=line_driver, robot="r2", port="loop://")
        w.write_chunk("a", 1, b"he")
        w.write_chunk("b", 2, b"one\ntw")
        w.write_chunk("a", 3, b"llo\nwor")
        w.write_chunk("b", 4, b"o\n")
    r = RecordingReader(path)
    assert list(decode_recording(r)) == [("b", 2, b"one"), ("a", 3, b"HELLO"), ("b", 4, b"two")]
    assert list(decode_recording(r, ["a"])) == [("a", 3, b"HELLO")]


def _record_live(
    tmp_path: Path, driver: str, make_live: Any, script: Any
) -> tuple[list[tuple[int, Any]], Path, PortReader]:
    """Run a PortReader on a fake device into a live decoder and a recording at once."""
    path = tmp_path / "live.mcap"
    live = make_live()
    decoded: list[tuple[int, Any]] = []
    lock = threading.Lock()
    writer = RecordingWriter(path, flush_interval_s=0.05)
    dev = FakeSerialDevice(tmp_path / "uwb-link")
    writer.add_device("uwb0", driver=driver, robot="r1", port=dev.path, baudrate=921600)

    def on_chunk(data: bytes, host_time_ns: int) -> None:
        writer.write_chunk("uwb0", host_time_ns, data)
        with lock:
            decoded.extend((host_time_ns, item) for item in live.feed(data, host_time_ns))

    reader = PortReader(dev.path, on_chunk, name="uwb0", backoff_s=(0.02, 0.05))
    reader.start()
    try:
        script(dev, reader, live)
    finally:
        reader.stop()
        dev.close()
        writer.close()
    return decoded, path, reader


def test_replay_equals_live_decoding_line_driver(tmp_path: Path, line_driver: str) -> None:
    rng = random.Random(5)
    lines = [b"line %d %s" % (i, rng.randbytes(8).hex().encode()) for i in range(300)]

    def script(dev: FakeSerialDevice, reader: PortReader, live: LineDecoder) -> None:
        wait_for(lambda: reader.stats()["connected"])
        blob = b"".join(line + b"\n" for line in lines)
        pos = 0
        while pos < len(blob):
            n = rng.randint(1, 64)
            dev.write(blob[pos : pos + n])
            pos += n
        wait_for(lambda: live.lines == len(lines))

    decoded, path, _ = _record_live(tmp_path, line_driver, LineDecoder, script)
    assert [item for _, item in decoded] == lines
    replay = [(t, item) for _, t, item in decode_recording(RecordingReader(path))]
    assert replay == decoded


def test_pty_end_to_end_linktrack_unplug_replug_loses_no_frame(tmp_path: Path) -> None:
    """Issue 2 acceptance: real NodeFrame3 frames through a pty with unplug and replug lose no
    frame sent while connected, and the recording replays to exactly the live frames."""
    rng = random.Random(11)
    sent: list[bytes] = []

    def frames(session: int, n: int) -> list[bytes]:
        out = []
        for k in range(n):
            peers = [
                (pid, round(rng.uniform(0.3, 30.0), 3), -rng.uniform(80, 95), -rng.uniform(75, 90))
                for pid in rng.sample(range(2, 40), rng.randint(1, 6))
            ]
            out.append(
                encode_node_frame3(
                    1,
                    peers,
                    local_time_ms=session * 100_000 + 20 * k,
                    system_time_ms=5_000 + 20 * k,
                    voltage_v=4.9,
                )
            )
        return out

    def script(dev: FakeSerialDevice, reader: PortReader, live: NLinkReader) -> None:
        for session in range(3):
            wait_for(lambda: reader.stats()["connected"])
            batch = frames(session, 150)
            for frame in batch:
                if rng.random() < 0.2:
                    dev.write(rng.randbytes(rng.randint(1, 30)))  # line noise between frames
                dev.write(frame)
            sent.extend(batch)
            wait_for(lambda: live.frames_total == len(sent))
            if session < 2:
                failures = reader.stats()["open_failures"]
                dev.unplug()
                # replug only after the reader noticed and failed to reopen twice
                wait_for(
                    lambda f=failures: (
                        not reader.stats()["connected"] and reader.stats()["open_failures"] >= f + 2
                    )
                )
                dev.replug()

    decoded, path, reader = _record_live(tmp_path, "linktrack", NLinkReader, script)
    assert [item for _, item in decoded] == [decode_frame(b) for b in sent]
    assert reader.stats()["outages"] == 2 and reader.stats()["opens"] == 3
    rec = RecordingReader(path)
    replay = [(t, item) for _, t, item in decode_recording(rec)]
    assert replay == decoded
    samples = [s for t, f in replay for s in NLinkReader().measurements(f, t)]
    assert len(samples) == sum(len(f.peers) for _, f in decoded)
    assert all(s.local_node_id == 1 and s.host_time_ns > 0 for s in samples)


def _small_recording(path: Path) -> bytes:
    with RecordingWriter(path, config_yaml=CONFIG_YAML, chunk_bytes=600, compression="zstd") as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0", options={"a": 1})
        for i in range(60):
            w.write_chunk("uwb0", 1000 + i, bytes([i]) * 37)
            if i % 7 == 0:
                w.write_json("/truth/r1", 1000 + i, {"x": 1.0, "y": 2.0, "theta": 3.0})
    return path.read_bytes()


@settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_damaged_files_never_raise(tmp_path: Path, data: st.DataObject) -> None:
    """Flipped bytes anywhere after the magic and truncation at any offset: the reader counts and
    skips, every yielded raw chunk is one that was written."""
    original = _small_recording(tmp_path / "orig.mcap")
    written = {(1000 + i, bytes([i]) * 37) for i in range(60)}
    damaged = bytearray(original)
    for _ in range(data.draw(st.integers(0, 8))):
        pos = data.draw(st.integers(8, len(damaged) - 1))
        damaged[pos] = data.draw(st.integers(0, 255))
    damaged = damaged[: data.draw(st.integers(8, len(damaged)))]
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    r = RecordingReader(path)
    got = list(r.chunks())
    assert {(t, d) for _, t, d in got} <= written
    list(r.json_messages("/"))


def test_concurrent_writers_keep_per_device_order(tmp_path: Path) -> None:
    """One thread per port writes into the same recording (as the service does)."""
    path = tmp_path / "threads.mcap"
    names = [f"dev{k}" for k in range(4)]
    with RecordingWriter(path, chunk_bytes=4096, flush_interval_s=0.01) as w:
        for name in names:
            w.add_device(name, driver="linktrack", robot="r1", port="loop://")

        def pump(name: str) -> None:
            for i in range(500):
                w.write_chunk(name, time.monotonic_ns(), f"{name}:{i};".encode())

        threads = [threading.Thread(target=pump, args=(n,)) for n in names]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    got = list(RecordingReader(path).chunks())
    assert len(got) == 2000
    assert [t for _, t, _ in got] == sorted(t for _, t, _ in got)
    for name in names:
        assert [d for n, _, d in got if n == name] == [f"{name}:{i};".encode() for i in range(500)]


def _two_device_recording(path: Path, close: bool = True) -> tuple[bytes, list]:
    """60 incompressible chunks on two devices, many small chunks; the file's bytes as a
    crashed writer leaves them (``close=False``: flushed, no summary) or closed."""
    rng = random.Random(7)
    sent = []
    w = RecordingWriter(path, config_yaml=CONFIG_YAML, chunk_bytes=600)
    for name in ("uwb0", "uwb1"):
        w.add_device(name, driver="linktrack", robot="r1", port=f"/dev/{name}")
    for i in range(60):
        name = ("uwb0", "uwb1")[i % 2]
        data = rng.randbytes(150)
        sent.append((name, 1000 + i, data))
        w.write_chunk(name, 1000 + i, data)
    w.flush()
    crashed = path.read_bytes()
    w.close()
    return (path.read_bytes() if close else crashed), sent


def _chunk_spans(image: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every chunk record, from the summary of a closed file."""
    import io

    summary = make_reader(io.BytesIO(image)).get_summary()
    assert summary is not None
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


def test_a_crashed_file_whose_first_chunk_is_corrupt_keeps_its_devices(tmp_path: Path) -> None:
    """The channels are declared outside the chunks too: a corrupt first chunk (which holds
    the Channel records) loses its own messages only."""
    closed, sent = _two_device_recording(tmp_path / "closed.mcap")
    crashed, _ = _two_device_recording(tmp_path / "run.mcap", close=False)
    (offset, length), *_ = _chunk_spans(closed)
    damaged = bytearray(crashed)
    damaged[offset + length - 20] ^= 0xFF  # in the first chunk's compressed data
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    r = RecordingReader(path)
    assert set(r.devices) == {"uwb0", "uwb1"} and r.corrupt_chunks == 1
    got = list(r.chunks())
    assert 0 < len(got) < len(sent) and set(got) <= set(sent)
    assert got == sent[len(sent) - len(got) :]  # everything after the damaged chunk


def test_a_file_cut_inside_its_summary_keeps_every_device_and_message(tmp_path: Path) -> None:
    closed, sent = _two_device_recording(tmp_path / "closed.mcap")
    last_offset, last_length = _chunk_spans(closed)[-1]
    end_of_data = last_offset + last_length
    path = tmp_path / "cut.mcap"
    for cut in range(end_of_data, len(closed) - 8, 23):
        path.write_bytes(closed[:cut])
        r = RecordingReader(path)
        assert set(r.devices) == {"uwb0", "uwb1"}, cut
        assert list(r.chunks()) == sent, cut


def test_a_bad_record_length_loses_that_chunk_only(tmp_path: Path) -> None:
    """A corrupt length field (past the end, or a few bytes off) does not end the scan: the
    reader resynchronizes at the next chunk and counts the damage."""
    closed, sent = _two_device_recording(tmp_path / "closed.mcap")
    spans = _chunk_spans(closed)
    assert len(spans) >= 6
    offset, _ = spans[2]
    path = tmp_path / "bad.mcap"
    for length in (1 << 40, spans[2][1] - 9 + 5):
        damaged = bytearray(closed)
        damaged[offset + 1 : offset + 9] = length.to_bytes(8, "little")
        path.write_bytes(bytes(damaged))
        r = RecordingReader(path)
        got = list(r.chunks())
        assert r.corrupt_chunks >= 1 and set(got) <= set(sent)
        assert len(sent) - 8 <= len(got) < len(sent), length  # about one chunk's messages


@pytest.mark.parametrize("left", [0, 5])
def test_an_empty_last_part_does_not_hide_the_others(tmp_path: Path, left: int) -> None:
    """A service killed right after it began a new part leaves it empty (or a few bytes)."""
    path = tmp_path / "run.mcap"
    w, sent = _write_run(path, 1, 400, rotate_bytes=20_000)
    assert len(w.files) >= 3
    w.files[-1].write_bytes(w.files[-1].read_bytes()[:left])
    got = list(RecordingReader(path).chunks())
    assert got == sent[: len(got)] and len(got) > len(sent) // 2


def test_a_quiet_writer_flushes_when_due(tmp_path: Path) -> None:
    """The last record before silence (a device's disconnect event) reaches the file once the
    flush interval has passed, without waiting for another message."""
    path = tmp_path / "quiet.mcap"
    w = RecordingWriter(path, flush_interval_s=0.5)
    w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/uwb0")
    w.write_chunk("uwb0", 1, b"frame")
    w.write_json("/events/uwb0", 2, {"event": "disconnected"})  # then the device is silent
    assert list(RecordingReader([path]).json_messages("/events/")) == []  # in the open chunk
    time.sleep(0.6)
    w.flush_if_due()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(path.read_bytes())  # the file as kill -9 would leave it
    w.close()
    assert [m[2] for m in RecordingReader(crashed).json_messages("/events/")] == [
        {"event": "disconnected"}
    ]


@pytest.mark.parametrize(
    ("spec", "rotated"), [("", True), ("  rotate_bytes: null\n", False)], ids=["default", "null"]
)
def test_the_services_recording_rotates_unless_told_not_to(tmp_path: Path, spec, rotated) -> None:
    """A writer holds about 1 kB of index per chunk (one a second) until its file is
    finished: without rotation a weeks-long run grows by some 80 MB a day, so the service's
    recording rotates at DEFAULT_ROTATE_BYTES unless the config says ``null``."""
    from runtime.config import parse_fleet_config
    from runtime.service import build_recording
    from tests.fleet_fixtures import fleet_yaml

    path = tmp_path / "run.mcap"
    config = parse_fleet_config(fleet_yaml(extra=f"recording:\n  path: '{path}'\n{spec}"))
    writer = build_recording(config)
    assert writer is not None
    writer.close()
    assert writer.files == [part_path(path, 0) if rotated else path]
    assert RecordingReader(path).devices  # read by its base name either way


def test_decode_recording_keeps_a_held_frames_time_and_releases_it_at_the_end(
    tmp_path: Path,
) -> None:
    """A NodeFrame3 inside a false NodeFrame0 header's span is held until that candidate
    fails: decoded from a recording it keeps the time of the read that brought it, and one
    still held when the recording ends is given up (``finish``) instead of lost."""
    from drivers.linktrack import decode_frame
    from drivers.recording import decode_recording
    from tests.test_linktrack_vectors import NF3_DR

    head = b"\x55\x02" + (11 + 4 + 60 + 1).to_bytes(2, "little") + bytes(6) + b"\x01"
    block = b"\x00\x01" + (60).to_bytes(2, "little")
    filler = bytes(76 - len(head + block + NF3_DR) - 1)
    for name, chunks in (
        ("settled", [head + block + NF3_DR, filler, b"\x01"]),
        ("cut", [head + block + NF3_DR]),
    ):
        path = tmp_path / f"{name}.mcap"
        with RecordingWriter(path, config_yaml=CONFIG_YAML) as w:
            w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
            for k, data in enumerate(chunks, start=1):
                w.write_chunk("uwb0", k, data)
        decoded = list(decode_recording(RecordingReader(path)))
        assert decoded == [("uwb0", 1, decode_frame(NF3_DR))], name


@pytest.mark.parametrize("bad", [-1, 1.5e9, 1 << 64, "7"])
def test_a_bad_time_is_refused_and_loses_nothing_else(tmp_path: Path, bad: Any) -> None:
    """A time MCAP cannot hold is a RecordingError naming it, before the writer sees it: it
    used to leave a half-written message in the open chunk, so every later message was lost
    and the close failed (no footer)."""
    path = tmp_path / "run.mcap"
    with RecordingWriter(path) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/null")
        w.write_chunk("uwb0", 1_000, b"before")
        with pytest.raises(RecordingError, match="time"):
            w.write_chunk("uwb0", bad, b"bad")
        with pytest.raises(RecordingError, match="time"):
            w.write_json("/truth/r1", bad, {"x": 0})
        for k in range(100):
            w.write_chunk("uwb0", 2_000 + k, b"after")
    reader = RecordingReader(path)
    assert reader.truncated_at == {}
    assert [d for _, _, d in reader.chunks()] == [b"before"] + [b"after"] * 100


def test_decode_recording_drops_a_frame_cut_by_a_recorded_disconnect(tmp_path: Path) -> None:
    """A node unplugged mid-frame: the replay of its recording marks the decoder at the
    recorded ``disconnected`` event, as the live service did. Without that, the old frame's
    30 bytes joined the new stream's first 13 into a frame (its one-byte checksum passes by
    chance here, 1 in 256 in general), with a peer at 2819 m, and lost the real frame."""
    from drivers.recording import EVENT_DISCONNECTED, EVENTS_PREFIX

    peers = [(2, 1.0, -80.0, -80.0), (3, 2.0, -80.0, -80.0), (4, 3.0, -80.0, -80.0)]
    cut = encode_node_frame3(1, peers, local_time_ms=100, system_time_ms=100)[:30]
    for stamp in range(100_000, 200_000):  # a new first frame whose first bytes complete it
        new = encode_node_frame3(
            1, [(p, r + 0.5, a, b) for p, r, a, b in peers], local_time_ms=200, system_time_ms=stamp
        )
        if sum(cut + new[:12]) & 0xFF == new[12]:
            break
    after = encode_node_frame3(1, [(2, 1.6, -80.0, -80.0)], local_time_ms=220, system_time_ms=1)
    path = tmp_path / "unplug.mcap"
    with RecordingWriter(path) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        w.write_chunk("uwb0", 1000, cut)
        w.write_json(EVENTS_PREFIX + "uwb0", 1500, {"event": EVENT_DISCONNECTED})
        w.write_chunk("uwb0", 2000, new + after)
    decoded = [item for _, _, item in decode_recording(RecordingReader(path))]
    assert decoded == [decode_frame(new), decode_frame(after)]


def test_a_chunk_whose_start_time_is_damaged_is_skipped_not_replayed_out_of_order(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """No CRC covers a chunk header's start time, and the merge loads a chunk by it: one
    flipped bit making it later put the chunk's messages after later ones (a replay then
    dropped them as late, silently). The chunk is skipped and reported instead."""
    closed, sent = _two_device_recording(tmp_path / "closed.mcap")
    spans = _chunk_spans(closed)
    offset, _ = spans[2]
    damaged = bytearray(closed)
    damaged[offset + 9 + 4] ^= 0x01  # message_start_time (u64 after the 9-byte record head)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    r = RecordingReader(path)
    with caplog.at_level("WARNING", logger="drivers.recording"):
        got = list(r.chunks())
    times = [t for _, t, _ in got]
    assert times == sorted(times)
    assert 0 < len(sent) - len(got) <= 8 and set(got) <= set(sent)
    assert got == [m for m in sent if m in set(got)]  # only the damaged chunk's are missing
    assert r.corrupt_chunks == 1
    assert f"{path}: skipping chunk at byte {offset}" in caplog.text
    assert list(RecordingReader(tmp_path / "closed.mcap").chunks()) == sent


def _record_offsets(image: bytes) -> list[int]:
    """The offset of every top-level record of an MCAP file image."""
    offsets, offset = [], 8
    while offset + 9 <= len(image):
        offsets.append(offset)
        offset += 9 + int.from_bytes(image[offset + 1 : offset + 9], "little")
    return offsets


def test_a_damaged_config_attachment_fails_its_crc_and_is_not_used(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The attachment's CRC was not checked: one flipped bit in the embedded fleet.yaml (a
    node offset 0.25 -> 0.21) replayed with another geometry and no word. A damaged config
    or calibration is now refused (file, byte offset); an intact one still reads."""
    config = "robots:\n  r1:\n    body_height_m: 0.25\n"
    path = tmp_path / "run.mcap"
    with RecordingWriter(path, config_yaml=config, calibrations={"r1": "bias_m: 0.25\n"}) as w:
        w.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        w.write_chunk("uwb0", 1000, b"abc")
    intact = RecordingReader(path)
    assert intact.config_yaml == config
    assert intact.calibrations == {str(path): {"r1": "bias_m: 0.25\n"}}
    image = path.read_bytes()
    for text in (b"body_height_m: 0.25", b"bias_m: 0.25"):
        damaged = bytearray(image)
        at = damaged.index(text) + len(text) - 1
        damaged[at] ^= 0x04  # '5' -> '1': still valid YAML, another value
        bad = tmp_path / "bad.mcap"
        bad.write_bytes(bytes(damaged))
        caplog.clear()
        with caplog.at_level("WARNING", logger="drivers.recording"):
            r = RecordingReader(bad)
        head = max(k for k in _record_offsets(image) if k < at)  # the attachment record
        assert image[head] == 0x09
        assert (
            f"{bad}: attachment" in caplog.text and f"at byte {head} fails its CRC" in caplog.text
        )
        if text.startswith(b"body"):
            assert r.config_yaml is None and r.calibrations == {str(bad): {"r1": "bias_m: 0.25\n"}}
        else:
            assert r.config_yaml == config and r.calibrations == {}
        assert list(r.chunks()) == [("uwb0", 1000, b"abc")]


def test_a_missing_rotated_part_is_named_as_a_gap(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A part deleted or not copied (run-0001 of 0000..0003) replayed as one stream with a
    hole in it and no word; the gap is named, the other parts still read in order."""
    path = tmp_path / "run.mcap"
    w, sent = _write_run(path, 1, 400, rotate_bytes=20_000)
    assert len(w.files) >= 4
    with caplog.at_level("WARNING", logger="drivers.recording"):
        RecordingReader(path)
    assert "missing" not in caplog.text
    gone = RecordingReader([w.files[1]])
    lost = set(gone.chunks())
    w.files[1].unlink()
    with caplog.at_level("WARNING", logger="drivers.recording"):
        got = list(RecordingReader(path).chunks())
    assert f"{path}: rotated parts missing: {w.files[1].name};" in caplog.text
    assert lost and got == [m for m in sent if m not in lost]
    # a missing beginning is not a gap, and a stray high number costs no listing of every
    # number below it (a set of range(20 241 225) had been built and 20 million named)
    caplog.clear()
    w.files[0].unlink()
    w.files[-1].rename(part_path(path, 20_241_225))
    with caplog.at_level("WARNING", logger="drivers.recording"):
        RecordingReader(path)
    assert f"the recording begins at {w.files[2].name}" in caplog.text
    assert f"{part_path(path, len(w.files) - 1).name} ... {part_path(path, 20_241_224).name}" in (
        caplog.text
    )
    assert len(caplog.text) < 2000


def test_a_damaged_summary_fails_its_crc_and_the_chunks_channels_are_used(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A closed file's channels were read from its summary without checking the footer's
    CRC: one flipped bit in a topic there (/raw/uwb0 -> /raw/uwb1) gave uwb0's chunks to
    uwb1, and the replay blamed the recording (a device without data). The summary is
    checked; a damaged one yields to the channels inside the chunks (CRC-checked)."""
    closed, sent = _two_device_recording(tmp_path / "closed.mcap")
    end_of_data = sum(_chunk_spans(closed)[-1])
    damaged = bytearray(closed)
    at = damaged.index(b"/raw/uwb0", end_of_data) + len("/raw/uwb0") - 1
    damaged[at] ^= 0x01  # '0' -> '1'
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    with caplog.at_level("WARNING", logger="drivers.recording"):
        r = RecordingReader(path)
    assert set(r.devices) == {"uwb0", "uwb1"} and r.devices["uwb0"].port == "/dev/uwb0"
    assert list(r.chunks()) == sent
    footer = len(closed) - 8 - 29  # the footer record: 9 + 20 bytes before the closing magic
    assert closed[footer] == 0x02
    assert f"{path}: the summary fails the CRC in its footer at byte {footer}" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="drivers.recording"):
        assert list(RecordingReader(tmp_path / "closed.mcap").chunks()) == sent
    assert not caplog.text
    # and with the first chunk (its Channel records) corrupt too, the channels declared in
    # metadata records come before the damaged summary's (which had given uwb0's later
    # chunks to uwb1)
    (offset, length), *_ = _chunk_spans(closed)
    damaged[offset + length - 20] ^= 0xFF
    path.write_bytes(bytes(damaged))
    r = RecordingReader(path)
    assert r.corrupt_chunks == 1 and r.devices["uwb0"].port == "/dev/uwb0"
    got = list(r.chunks())
    assert 0 < len(got) < len(sent) and got == sent[len(sent) - len(got) :]
