"""``relpose run`` as a subprocess when something fails: a full disk under one output, an
output folder moved away before SIGHUP, a service behind its queue at SIGTERM, swapped
cables. The service keeps its other outputs, and whatever happens it closes the outputs and
the recording, which replays."""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.fake import FakeSerialDevice
from drivers.recording import RecordingReader
from tests.fleet_fixtures import circle_path, fleet_config, fleet_yaml, linktrack_chunks
from tests.test_service import NODES, Feeder, drain, start_service

pytestmark = pytest.mark.timeout(240)


def run_service(tmp_path: Path, extra: str, seconds: float, swap: bool = False, during=None):
    """Start the service on fake nodes, wait for its READY=1 (or its exit), feed it for
    ``seconds`` more (``during(process, elapsed_s)`` called meanwhile), SIGTERM; return (exit
    code, seconds from SIGTERM to exit, stderr, bytes fed from READY to SIGTERM). Timed from
    READY, not from the start, so a slow start-up (a loaded host) shortens nothing."""
    devices = {f"uwb{n}": FakeSerialDevice(tmp_path / f"uwb{n}") for n in NODES}
    urls = {n: str(devices[f"uwb{n}"].path) for n in NODES}
    if swap:  # the cables of nodes 0 and 1 swapped: each port reports the other's id
        urls[0], urls[1] = urls[1], urls[0]
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(fleet_yaml(urls, extra))
    a, b = circle_path(int(50 * (seconds + 70)))  # enough for a start-up of up to a minute
    feeder = Feeder(devices, linktrack_chunks(fleet_config(), a, b, np.random.default_rng(0)))
    notify_path = str(tmp_path / "notify.sock")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.settimeout(0.05)
    proc = start_service(cfg, notify_path)
    try:
        feeder.start()
        messages: list[str] = []
        deadline = time.monotonic() + 60.0
        while "READY=1" not in messages and proc.poll() is None and time.monotonic() < deadline:
            messages += drain(notify)
        fed_at_ready = feeder.bytes_sent
        start = time.monotonic()
        while time.monotonic() - start < seconds and proc.poll() is None:
            if during is not None:
                during(proc, time.monotonic() - start)
            time.sleep(0.05)
        t0 = time.monotonic()
        fed = feeder.bytes_sent - fed_at_ready
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
        stop_s = time.monotonic() - t0
    finally:
        feeder.stop.set()
        if proc.poll() is None:
            proc.kill()
        for dev in devices.values():
            dev.close()
        notify.close()
    return code, stop_s, proc.stderr.read(), fed


def recorded_chunks(path: Path) -> int:
    return sum(1 for _ in RecordingReader(path).chunks())


def recorded_bytes(path: Path) -> int:
    return sum(len(data) for _, _, data in RecordingReader(path).chunks())


def test_a_full_disk_under_one_output_stops_no_other(tmp_path):
    csv_path, rec = tmp_path / "est.csv", tmp_path / "rec" / "raw.mcap"
    extra = (
        f"outputs: {{jsonl: /dev/full, csv: '{csv_path}'}}\n"
        f"recording: {{path: '{rec}', flush_interval_s: 0.2}}\n"
    )
    code, stop_s, stderr, _ = run_service(tmp_path, extra, seconds=4.0)
    assert code == 0, stderr
    assert stop_s < 2.0
    assert "output JsonLinesOutput /dev/full: write failed" in stderr
    assert len(csv_path.read_text().splitlines()) > 100  # the other file output went on
    assert recorded_chunks(rec) > 100


def test_sighup_after_the_tum_folder_was_moved_reopens_it(tmp_path):
    tum = tmp_path / "tum"
    moved = []

    def rotate(proc: subprocess.Popen, elapsed_s: float) -> None:
        if elapsed_s > 2.0 and not moved and tum.exists():
            tum.rename(tmp_path / "tum.1")  # logrotate moves the folder away, then SIGHUP
            proc.send_signal(signal.SIGHUP)
            moved.append(elapsed_s)

    code, _, stderr, _ = run_service(tmp_path, f"outputs: {{tum: '{tum}'}}\n", 4.0, during=rotate)
    assert moved
    assert code == 0, stderr
    assert "outputs reopened" in stderr
    assert sorted(p.name for p in tum.iterdir())  # new files in a new folder
    assert sorted(p.name for p in (tmp_path / "tum.1").iterdir())


def test_sigterm_behind_the_queue_exits_in_time_and_records_everything(tmp_path):
    rec = tmp_path / "rec" / "raw.mcap"
    extra = (
        "estimator: {particles: 100000}\n"  # about 50 ms an epoch: the queue grows
        f"recording: {{path: '{rec}', flush_interval_s: 0.2}}\n"
    )
    code, stop_s, stderr, fed = run_service(tmp_path, extra, seconds=5.0)
    assert code == 0, stderr
    assert stop_s < 2.0, stderr
    assert "recorded but not estimated" in stderr
    assert "queued)" in stderr and "; behind " in stderr  # the status says how far behind
    written = int(stderr.split("shutdown: ")[1].split(" queued chunks")[0])
    assert written > 0
    # all of what was fed in those 5 s is recorded (and what came before READY); the reads,
    # not the frames, make the chunks, and a slow host reads several frames at once, so the
    # bytes are counted. 10 % for what was still in the ptys when the readers stopped.
    assert fed > 2 * 8 * 50 * 50  # over 2 s of the 8 nodes' 50-byte frames at 50 Hz
    assert recorded_bytes(rec) >= 0.9 * fed


def test_swapped_cables_exit_2_and_leave_a_replayable_recording(tmp_path):
    rec = tmp_path / "rec" / "raw.mcap"
    csv_path = tmp_path / "est.csv"
    extra = f"outputs: {{csv: '{csv_path}'}}\nrecording: {{path: '{rec}', flush_interval_s: 0.2}}\n"
    code, _, stderr, _ = run_service(tmp_path, extra, seconds=3.0, swap=True)
    assert code == 2, stderr
    assert "frames report node id" in stderr
    assert "Traceback" not in stderr
    assert recorded_chunks(rec) > 0  # the evidence of the swap is kept
    assert csv_path.read_text().startswith("t,robot_i")  # the output was closed properly


def test_sighup_while_the_disk_is_full_leaves_the_output_writing_once_it_has_room(tmp_path):
    """A write to a full disk leaves the row in the file's buffer, so the close that SIGHUP's
    reopen begins with fails too: the output must still reopen its path (and write there
    once the disk has room), not stay on the closed file until the next SIGHUP."""
    link, real = tmp_path / "est.jsonl", tmp_path / "est-real.jsonl"
    link.symlink_to("/dev/full")  # the disk is full
    done = []

    def free_and_rotate(proc: subprocess.Popen, elapsed_s: float) -> None:
        if elapsed_s > 1.5 and not done:
            tmp = tmp_path / "est.jsonl.tmp"
            tmp.symlink_to(real)  # room again: the path now leads to a writable file
            tmp.replace(link)
            proc.send_signal(signal.SIGHUP)
            done.append(elapsed_s)

    code, _, stderr, _ = run_service(
        tmp_path, f"outputs: {{jsonl: '{link}'}}\n", 4.0, during=free_and_rotate
    )
    assert done
    assert code == 0, stderr
    assert "No space left on device" in stderr
    assert "closed file" not in stderr
    assert len(real.read_text().splitlines()) > 100  # written after the reopen


def test_a_recording_folder_removed_while_running_is_made_again(tmp_path):
    """The recording's folder removed under the service (an operator freeing space): the
    next part makes it again and the recording goes on, no write failing (before, every
    write failed for the rest of the run: nothing more was recorded)."""
    folder = tmp_path / "rec"
    removed = []

    def remove(proc: subprocess.Popen, elapsed_s: float) -> None:
        if elapsed_s > 1.5 and not removed and folder.exists():
            shutil.rmtree(folder)
            removed.append(elapsed_s)

    extra = f"recording: {{path: '{folder / 'raw.mcap'}', rotate_bytes: 20000}}\n"
    code, _, stderr, _ = run_service(tmp_path, extra, seconds=4.0, during=remove)
    assert removed
    assert code == 0, stderr
    assert "RecordingWriter" not in stderr  # no write failed
    parts = sorted(folder.glob("raw-*.mcap"))
    assert len(parts) >= 2  # rotated on in the folder made again
    assert sum(1 for _ in RecordingReader(parts).chunks()) > 400  # 2 s of 8 nodes at 50 Hz


def vm_rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmRSS:"))
    except (OSError, StopIteration):
        return None


def test_long_epochs_leave_the_services_memory_flat(tmp_path):
    """Epochs of a second (estimator.epoch_period_s: 1.0, as the MURP config has) hold some
    1600 ranges each in an order new every epoch: the service's memory must stay flat (the
    Eq. 1 kernel cache kept an n x n matrix per epoch, about 18 MB more every second)."""
    rss: list[tuple[float, float]] = []

    def sample(proc: subprocess.Popen, elapsed_s: float) -> None:
        mb = vm_rss_mb(proc.pid)
        if mb is not None:
            rss.append((elapsed_s, mb))

    extra = "estimator: {epoch_period_s: 1.0}\n"
    code, _, stderr, _ = run_service(tmp_path, extra, seconds=14.0, during=sample)
    assert code == 0, stderr
    settled = [mb for t, mb in rss if 3.0 <= t <= 4.0]  # a few epochs in
    last = [mb for t, mb in rss if t >= 13.0]
    assert settled and last, rss
    assert max(last) - min(settled) < 80, rss  # 10 epochs: about 180 MB before
