"""``relpose decode`` and ``relpose bench decode`` as real subprocesses."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.fake import FakeSerialDevice
from drivers.linktrack import encode_node_frame2, encode_node_frame3
from drivers.recording import RecordingWriter
from runtime.commands.decode import source_kind
from tests import cli

REPO = Path(__file__).resolve().parents[1]


def relpose(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return cli.relpose(*args, timeout_s=timeout_s, cwd=REPO)


def dr_frame(k: int, local_id: int = 2) -> bytes:
    peers = [(peer, 1.0 + 0.001 * k + peer, -80.5, -78.0 - peer) for peer in (0, 1, 5)]
    return encode_node_frame3(
        local_id, peers, local_time_ms=20 * k, system_time_ms=1000 + 20 * k, voltage_v=4.012
    )


def test_decode_raw_file_jsonl(tmp_path: Path) -> None:
    frames = [dr_frame(k) for k in range(50)]
    broken = bytearray(frames[10])
    broken[-1] ^= 0xFF  # one frame with a bad checksum
    frames[10] = bytes(broken)
    raw = tmp_path / "uwb.bin"
    raw.write_bytes(b"\x00\x55junk" + b"".join(frames) + b"\x55\x05")
    run = relpose("decode", str(raw), "--jsonl")
    assert run.returncode == 0, run.stderr
    lines = [json.loads(line) for line in run.stdout.splitlines()]
    assert len(lines) == 49
    assert [obj["local_time_ms"] for obj in lines] == [20 * k for k in range(50) if k != 10]
    first = lines[0]
    assert first["kind"] == "node_frame3"
    assert (first["role"], first["id"], first["system_time_ms"], first["voltage_v"]) == (
        0,
        2,
        1000,
        4.012,
    )
    assert [p["id"] for p in first["peers"]] == [0, 1, 5]
    assert first["peers"][2] == {
        "role": 0,
        "id": 5,
        "range_m": 6.0,
        "fp_rssi_db": -80.5,
        "rx_rssi_db": -83.0,
    }
    assert "frames_total=49" in run.stderr and "checksum_failures=1" in run.stderr
    assert "bytes_buffered=2" in run.stderr


def test_decode_without_jsonl_prints_readable_lines(tmp_path: Path) -> None:
    raw = tmp_path / "nf2.bin"
    peers = [(p, 2.0 + p, -85.0, -80.0) for p in range(12)]
    raw.write_bytes(encode_node_frame2(7, peers, local_time_ms=5, system_time_ms=9))
    run = relpose("decode", str(raw))
    assert run.returncode == 0, run.stderr
    (line,) = run.stdout.splitlines()
    assert line.startswith("kind=node_frame2 role=0 id=7 ") and "peers[12]" in line


def test_decode_recording_uses_the_recorded_driver(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with RecordingWriter(path, metadata={"robot": "r1"}) as rec:
        rec.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        rec.add_device("uwb1", driver="linktrack", robot="r1", port="/dev/ttyACM1")
        for k in range(10):
            data = dr_frame(k)
            rec.write_chunk("uwb0", 1_000_000 * k, data[:7])
            rec.write_chunk("uwb0", 1_000_000 * k + 10, data[7:])
            rec.write_chunk("uwb1", 1_000_000 * k + 20, dr_frame(k, local_id=3))
    run = relpose("decode", str(path), "--jsonl")
    assert run.returncode == 0, run.stderr
    lines = [json.loads(line) for line in run.stdout.splitlines()]
    assert [(o["device"], o["id"]) for o in lines[:4]] == [
        ("uwb0", 2),
        ("uwb1", 3),
        ("uwb0", 2),
        ("uwb1", 3),
    ]
    assert len(lines) == 20
    assert lines[0]["host_time_ns"] == 10  # the chunk that completed the frame
    assert "[uwb0]" in run.stderr and "[uwb1]" in run.stderr
    only = relpose("decode", str(path), "--jsonl", "--device", "uwb1")
    assert {json.loads(line)["device"] for line in only.stdout.splitlines()} == {"uwb1"}
    missing = relpose("decode", str(path), "--device", "nope")
    assert missing.returncode == 2 and "no device nope" in missing.stderr


def test_decode_from_a_pty_loses_nothing_while_connected() -> None:
    with FakeSerialDevice() as dev:
        proc = subprocess.Popen(
            [sys.executable, "-m", "runtime.cli", "decode", dev.path, "--jsonl", "--seconds", "90"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # Frames are written until the decoder shows it is reading (a slow start-up). Its
        # first output is read from the pipe's descriptor, as communicate() reads the rest: a
        # buffered readline() could take more than one line, which communicate() never sees.
        head = b""
        try:
            k, after, deadline = 0, 0, time.monotonic() + 60.0
            while after < 150 and time.monotonic() < deadline:  # then 3 s at 50 Hz
                dev.write(dr_frame(k))
                k += 1
                after += 1 if head else 0
                time.sleep(0.02)
                if not head and select.select([proc.stdout], [], [], 0)[0]:
                    head = os.read(proc.stdout.fileno(), 65536)
            time.sleep(0.5)
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
        finally:
            proc.kill()
    assert proc.returncode == 0, err
    lines = (head.decode() + out).splitlines()
    times = [json.loads(line)["local_time_ms"] for line in lines if line]
    assert len(times) >= 50, err
    # Once the port is open, every frame arrives: a run of consecutive frames.
    assert times == list(range(times[0], times[0] + 20 * len(times), 20))
    assert "checksum_failures=0" in err


def test_bytes_without_frames_give_a_hint(tmp_path: Path) -> None:
    raw = tmp_path / "wrong_baud.bin"
    raw.write_bytes(bytes(range(256)) * 8)
    run = relpose("decode", str(raw), "--jsonl")
    assert run.returncode == 0 and run.stdout == ""
    assert "2048 bytes but no valid frame" in run.stderr and "baud rate" in run.stderr


def test_bad_sources_are_clear_errors(tmp_path: Path) -> None:
    run = relpose("decode", str(tmp_path / "missing.bin"))
    assert run.returncode == 2 and "no such file, device or port URL" in run.stderr
    raw = tmp_path / "x.bin"
    raw.write_bytes(b"\x00")
    bad = relpose("decode", str(raw), "--driver-options", "[1]")
    assert bad.returncode == 2 and "--driver-options" in bad.stderr
    unknown = relpose("decode", str(raw), "--driver-options", '{"speed": 2}')
    assert unknown.returncode == 2
    assert "driver 'linktrack': --driver-options {'speed': 2}: speed: unknown" in unknown.stderr
    kinds = relpose("decode", str(raw), "--driver-options", '{"kinds": ["node_frame9"]}')
    assert kinds.returncode == 2 and "node_frame9" in kinds.stderr


def test_folders_and_fifos_are_refused_at_once(tmp_path: Path) -> None:
    # a folder is not a port: no endless reconnect loop (the review's `decode /nonexistent`)
    run = relpose("decode", str(tmp_path), timeout_s=30)
    assert run.returncode == 2
    assert f"{tmp_path}: is a folder (expected a byte file" in run.stderr
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    run = relpose("decode", str(fifo), timeout_s=30)
    assert run.returncode == 2 and "is neither a regular file nor a device" in run.stderr


def test_serial_devices_are_ports_even_before_they_appear() -> None:
    with FakeSerialDevice() as dev:
        assert source_kind(dev.path) == "port"  # a pty is a character device
    # an unplugged device under /dev is waited for, as the service does
    missing = "/dev/relpose-test-unplugged-0"
    assert source_kind(missing) == "port"
    run = relpose("decode", missing, "--seconds", "0.5", timeout_s=30)
    assert run.returncode == 0, run.stderr
    assert "retrying" in run.stderr and "opens=0" in run.stderr


def test_driver_choices_come_from_the_registry() -> None:
    run = relpose("decode", "--help")
    assert run.returncode == 0
    assert "linktrack" in run.stdout and "mavlink" in run.stdout


@pytest.mark.parametrize("as_json", [True, False])
def test_bench_decode(as_json: bool) -> None:
    args = ["bench", "decode", "--megabytes", "0.3", "--repeat", "1"]
    run = relpose(*args, *(["--json"] if as_json else []))
    assert run.returncode == 0, run.stderr
    if as_json:
        result = json.loads(run.stdout)
        assert result["peers_per_frame"] == 12 and result["frame_bytes"] == 120 + 13 * 12
        assert result["mb_per_s"] > 0 and result["frames_per_s"] > 0
        assert result["frames"] * result["frame_bytes"] == result["bytes"]
    else:
        assert run.stdout.startswith("decode NodeFrame2 x12 peers: ")


def test_decode_from_a_port_stops_cleanly_on_sigterm() -> None:
    with FakeSerialDevice() as dev:
        proc = subprocess.Popen(
            [sys.executable, "-m", "runtime.cli", "decode", dev.path, "--jsonl"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        first = ""  # its first decoded line: the port is open and SIGTERM handled
        try:
            deadline, k, after = time.monotonic() + 60.0, 0, 0
            while time.monotonic() < deadline and not (first and after >= 100):
                dev.write(dr_frame(k))
                k += 1
                after += 1 if first else 0  # counted once the decoder reads
                time.sleep(0.02)
                if not first and select.select([proc.stdout], [], [], 0)[0]:
                    first = proc.stdout.readline()
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
        finally:
            proc.kill()
    assert first, "no frame decoded within 60 s"
    assert proc.returncode == 0, err
    assert len([first, *out.splitlines()]) >= 10
    assert "relpose decode: " in err and "frames_total=" in err and "opens=1" in err


def test_a_held_frame_is_decoded_with_its_reads_time_from_files_and_recordings(
    tmp_path: Path,
) -> None:
    """A NodeFrame3 inside the span of a false NodeFrame0 header is held until that candidate
    settles. At the end of a file or recording it is given up (``finish``), not lost behind
    a "no valid frame" hint; from a recording it keeps the time of the read that brought it."""
    from tests.test_linktrack_vectors import NF3_DR

    head = b"\x55\x02" + (11 + 4 + 60 + 1).to_bytes(2, "little") + bytes(6) + b"\x01"
    block = b"\x00\x01" + (60).to_bytes(2, "little")
    raw = tmp_path / "held.bin"
    raw.write_bytes(head + block + NF3_DR)
    run = relpose("decode", str(raw), "--jsonl")
    assert run.returncode == 0, run.stderr
    assert [json.loads(line)["kind"] for line in run.stdout.splitlines()] == ["node_frame3"]
    path = tmp_path / "held.mcap"
    with RecordingWriter(path) as rec:
        rec.add_device("uwb0", driver="linktrack", robot="r1", port="/dev/ttyACM0")
        rec.write_chunk("uwb0", 5, head + block + NF3_DR)
        rec.write_chunk("uwb0", 9, bytes(3))  # still inside the false frame's span
    run = relpose("decode", str(path), "--jsonl")
    assert run.returncode == 0, run.stderr
    (line,) = [json.loads(line) for line in run.stdout.splitlines()]
    assert line["kind"] == "node_frame3" and line["host_time_ns"] == 5
