"""End to end: fake LinkTrack nodes on ptys → ``relpose run`` subprocess → outputs, notify."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.fake import FakeSerialDevice
from drivers.linktrack import encode_node_frame3
from runtime.geometry import between
from tests.fleet_fixtures import circle_path, fleet_config, fleet_yaml, linktrack_chunks

REPO = Path(__file__).resolve().parents[1]
NODES = (0, 1, 2, 3, 10, 11, 12, 13)


class Feeder(threading.Thread):
    """Writes each epoch's frames to the ptys in real time; can pause and skip nodes."""

    def __init__(self, devices, chunks, period_s=0.02):
        super().__init__(daemon=True)
        self.devices, self.period_s = devices, period_s
        self.by_epoch: dict[int, list] = {}
        for d, t, data in chunks:
            self.by_epoch.setdefault(t // 20_000_000, []).append((d, data))
        self.paused = threading.Event()
        self.muted: set[str] = set()
        self.stop = threading.Event()
        self.epochs_sent = 0
        self.bytes_sent = 0
        self.start_s = math.nan  # monotonic time at which epoch 0 is due

    def run(self):
        start = self.start_s = time.monotonic()
        for k in sorted(self.by_epoch):
            if self.stop.is_set():
                return
            delay = start + k * self.period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if self.paused.is_set():
                continue
            for d, data in self.by_epoch[k]:
                dev = self.devices[d]
                if d not in self.muted and dev.plugged:
                    with contextlib.suppress(OSError):  # unplugged meanwhile
                        dev.write(data, timeout_s=0.5)
                        self.bytes_sent += len(data)
            self.epochs_sent += 1


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.1)
    yield path, sock
    sock.close()


def drain(sock) -> list[str]:
    out = []
    while True:
        try:
            out += sock.recv(65536).decode().split("\n")
        except (TimeoutError, BlockingIOError):
            return out


def notified(notify, messages: list[str], text: str, timeout_s: float) -> bool:
    """Whether ``text`` arrives on the notify socket within ``timeout_s`` (kept in
    ``messages``, with everything else received)."""
    return wait_for(lambda: text in (messages.extend(drain(notify)) or messages), timeout_s)


def assert_notified(notify, messages: list[str], text: str, timeout_s: float, proc) -> None:
    """:func:`notified`, failing with the service's stderr if it exited meanwhile."""
    assert notified(notify, messages, text, timeout_s), (
        proc.stderr.read() if proc.poll() is not None else messages
    )


def stop_everything(feeder: Feeder, proc: subprocess.Popen, devices: dict) -> None:
    """A test's clean-up: the feeder, a service still running, the fake devices."""
    feeder.stop.set()
    if proc.poll() is None:
        proc.kill()
    for dev in devices.values():
        dev.close()


def start_service(config_path: Path, notify_path: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="600000")
    env.pop("STATE_DIRECTORY", None)
    return subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "run", "--config", str(config_path), *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def status_epochs(messages: list[str]) -> int:
    """The epoch count of the last STATUS= in ``messages`` (0 before the first)."""
    counts = [
        int(m.split("; epochs ")[1].split(";")[0])
        for m in messages
        if m.startswith("STATUS=") and "; epochs " in m
    ]
    return counts[-1] if counts else 0


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.timeout(300)
def test_service_end_to_end(tmp_path, notify_socket):
    notify_path, notify = notify_socket
    devices = {f"uwb{n}": FakeSerialDevice(tmp_path / f"uwb{n}") for n in NODES}
    out_jsonl = tmp_path / "out" / "est.jsonl"
    extra = (
        f"outputs: {{jsonl: '{out_jsonl}', stages: [window]}}\n"
        f"recording: {{path: '{tmp_path / 'rec' / 'raw.mcap'}', flush_interval_s: 0.2}}\n"
    )
    cfg_text = fleet_yaml({n: str(devices[f"uwb{n}"].path) for n in NODES}, extra)
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(cfg_text)
    config = fleet_config()
    n_epochs = 50 * (12 + 70)  # fed from the start: 12 s of test after up to 70 s of start-up
    a, b = circle_path(n_epochs)
    feeder = Feeder(devices, linktrack_chunks(config, a, b, np.random.default_rng(0)))
    proc = start_service(cfg_path, notify_path)
    messages: list[str] = []
    try:
        feeder.start()
        assert_notified(notify, messages, "READY=1", 60, proc)
        sent_at_ready = feeder.epochs_sent
        assert notified(notify, messages, "WATCHDOG=1", 5)
        assert any(m.startswith("STATUS=") for m in messages)

        # Stalled input: the pipeline gets no fresh data, so the watchdog pings stop ...
        feeder.paused.set()
        time.sleep(2.5)  # max_data_age_s = 2 s
        drain(notify)
        time.sleep(1.0)
        assert "WATCHDOG=1" not in drain(notify)
        # ... and resume when data flows again.
        feeder.paused.clear()
        assert wait_for(lambda: "WATCHDOG=1" in drain(notify), 5)

        # Unplug one node and plug it back: the service reopens it and keeps estimating.
        devices["uwb2"].unplug()
        time.sleep(0.5)
        devices["uwb2"].replug()
        time.sleep(1.5)

        sent = feeder.epochs_sent - sent_at_ready  # the pause sent none
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        code = proc.wait(timeout=10)
        stop_s = time.monotonic() - t0
    finally:
        stop_everything(feeder, proc, devices)
    stderr = proc.stderr.read()
    assert code == 0, stderr
    assert stop_s < 2.0
    assert "STOPPING=1" in messages + drain(notify)
    assert stderr.count("uwb2") >= 1  # the outage was logged

    estimates = [json.loads(line) for line in out_jsonl.read_text().splitlines()]
    # while the input stalled, the window went on with no_ranging estimates on the clock
    ranged = [e for e in estimates if "no_ranging" not in e["quality"]]
    assert sent > 100 and len(ranged) >= 0.8 * sent  # one window estimate per epoch fed
    assert {e["stage"] for e in estimates} == {"window"}
    # Accuracy against truth: the feeder wrote epoch k at monotonic time start_s + k * 20 ms
    # and an estimate's t_s is on the same clock; the truth is taken within ±3 epochs (60 ms,
    # 2 cm of motion) of that epoch, which covers the reader's and the batcher's delay. (The
    # stall's no_ranging estimates hold the last pose while the truth moves on.)
    true_xy = np.array([between(a[k], b[k])[:2] for k in range(n_epochs)])
    errs = []
    for e in ranged[50:]:
        k = round((e["t_s"] - feeder.start_s) / feeder.period_s)
        near = true_xy[max(k - 3, 0) : k + 4]
        errs.append(np.min(np.hypot(near[:, 0] - e["x_m"], near[:, 1] - e["y_m"])))
    assert np.median(errs) < 0.1

    # The recording replays through the same pipeline.
    replay_out = tmp_path / "replay.csv"
    rc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "replay", str(tmp_path / "rec" / "raw.mcap"),
         "--out", str(replay_out), "--no-progress"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert rc.returncode == 0, rc.stderr
    assert len(replay_out.read_text().splitlines()) > 300


@pytest.mark.timeout(300)
def test_a_node_absent_at_boot_delays_ready_only_until_the_timeout(tmp_path, notify_socket):
    """One LinkTrack node unplugged when the robot boots: the service must report READY (and
    keep pinging the watchdog) with the others, or systemd kills and restarts it for good."""
    notify_path, notify = notify_socket
    present = [n for n in NODES if n != 13]
    devices = {f"uwb{n}": FakeSerialDevice(tmp_path / f"uwb{n}") for n in present}
    urls = {n: str(tmp_path / f"uwb{n}") for n in NODES}  # uwb13's path never appears
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(fleet_yaml(urls))
    a, b = circle_path(50 * 90)  # fed from the start: enough for a start-up of a minute
    chunks = linktrack_chunks(fleet_config(), a, b, np.random.default_rng(4))
    feeder = Feeder(devices, [c for c in chunks if c[0] != "uwb13"])
    proc = start_service(cfg_path, notify_path, "--ready-timeout", "2")
    messages: list[str] = []
    try:
        feeder.start()
        assert notified(notify, messages, "READY=1", 60)
        assert notified(notify, messages, "WATCHDOG=1", 10)
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        stop_everything(feeder, proc, devices)
    stderr = proc.stderr.read()
    assert "without uwb13 (not open yet" in stderr, stderr
    status = [m for m in messages if m.startswith("STATUS=")]
    assert any("devices 7/8 open" in m for m in status), status


@pytest.mark.timeout(300)
def test_a_robot_booted_before_its_peers_is_ready_and_pinging(tmp_path, notify_socket):
    """The nodes range only each other (the other robot is off): no pair can be estimated, yet
    the pipeline runs on fresh data, so READY comes and the watchdog is pinged (before, the
    service waited for a first estimate and systemd restarted it every start timeout); once
    the other robot's ranges arrive it estimates."""
    notify_path, notify = notify_socket
    devices = {f"uwb{n}": FakeSerialDevice(tmp_path / f"uwb{n}") for n in NODES}
    out = tmp_path / "est.jsonl"
    cfg_path = tmp_path / "fleet.yaml"
    urls = {n: str(devices[f"uwb{n}"].path) for n in NODES}
    cfg_path.write_text(fleet_yaml(urls, f"outputs: {{jsonl: '{out}', stages: [window]}}\n"))
    a, b = circle_path(50 * 120)
    ranged = linktrack_chunks(fleet_config(), a, b, np.random.default_rng(5))
    peers_on, stop = threading.Event(), threading.Event()

    def feed() -> None:  # every 20 ms: intra-robot frames, then (peers_on) the real ones
        start = time.monotonic()
        for k in range(len(a)):
            if stop.is_set():
                return
            time.sleep(max(0.0, start + 0.02 * k - time.monotonic()))
            if peers_on.is_set():
                frames = [(d, data) for d, t, data in ranged[16 * k : 16 * (k + 1)]]
            else:
                frames = [
                    (f"uwb{n}", encode_node_frame3(n, [(m, 0.5, -80.0, -78.0) for m in group
                     if m != n], local_time_ms=20 * k, system_time_ms=20 * k))
                    for group in (NODES[:4], NODES[4:]) for n in group
                ]  # fmt: skip
            for d, data in frames:
                with contextlib.suppress(OSError):
                    devices[d].write(data, timeout_s=0.5)

    feeder = threading.Thread(target=feed, daemon=True)
    proc = start_service(cfg_path, notify_path)
    messages: list[str] = []
    try:
        feeder.start()
        assert_notified(notify, messages, "READY=1", 60, proc)
        assert notified(notify, messages, "WATCHDOG=1", 10)
        assert not out.exists() or out.read_text() == ""  # nothing to estimate yet
        peers_on.set()
        assert wait_for(lambda: out.exists() and len(out.read_text().splitlines()) > 20, 30)
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        stop.set()
        feeder.join(5)
        if proc.poll() is None:
            proc.kill()
        for dev in devices.values():
            dev.close()


@pytest.mark.timeout(120)
def test_no_ready_while_nothing_decodes(tmp_path, notify_socket):
    """Ports open but no byte decodes (a wrong baud rate): epochs close on the clock, empty,
    and READY is withheld (the start fails where an operator sees it) until data decodes."""
    notify_path, notify = notify_socket
    devices = {f"uwb{n}": FakeSerialDevice(tmp_path / f"uwb{n}") for n in NODES}
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(fleet_yaml({n: str(devices[f"uwb{n}"].path) for n in NODES}))
    a, b = circle_path(50 * 60)
    chunks = linktrack_chunks(fleet_config(), a, b, np.random.default_rng(6))
    noise = bytes(range(7, 256, 3)) * 2  # no frame in it
    feeder = Feeder(devices, [(d, t, noise) for d, t, _ in chunks])
    proc = start_service(cfg_path, notify_path, "--ready-timeout", "1")
    messages: list[str] = []
    try:
        feeder.start()
        # the main loop runs (its first STATUS is out, however slow the start-up), then for
        # longer than the ready timeout (1 s) after which a READY would go out without data
        status = lambda: any(m.startswith("STATUS=") for m in messages)  # noqa: E731
        assert wait_for(lambda: messages.extend(drain(notify)) or status(), 60), messages
        time.sleep(3.0)
        messages.extend(drain(notify))
        assert "READY=1" not in messages
        feeder.stop.set()  # the noise stops ...
        feeder.join(5)
        good = Feeder(devices, chunks)  # ... and frames come
        good.start()
        assert notified(notify, messages, "READY=1", 30)
        good.stop.set()
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        stop_everything(feeder, proc, devices)


def test_bad_config_names_file_line_and_key(tmp_path):
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(fleet_yaml().replace("body_height_m: 0.3", "body_hieght_m: 0.3", 1))
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "run", "--config", str(cfg)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert f"{cfg}:3:" in proc.stderr and "body_hieght_m" in proc.stderr


@pytest.mark.parametrize("devices", ["devices: []\n", ""])
def test_a_config_without_devices_stops_start_up_with_a_located_error(tmp_path, devices):
    """Nothing to read (``devices: []`` or no devices key): relpose run used to wait for
    ever, never READY, until systemd's start timeout killed it and restarted it in a loop."""
    robots = fleet_yaml().split("devices:")[0]
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(robots + devices)
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "run", "--config", str(cfg)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    line = robots.count("\n") + 1 if devices else 1
    assert f"{cfg}:{line}: devices: relpose run needs at least one device" in proc.stderr


@pytest.mark.timeout(300)
def test_kill_9_during_recording_leaves_a_replayable_file(tmp_path, notify_socket):
    notify_path, notify = notify_socket
    devices = {f"uwb{n}": FakeSerialDevice(tmp_path / f"uwb{n}") for n in NODES}
    rec = tmp_path / "rec" / "raw.mcap"
    extra = f"recording: {{path: '{rec}', flush_interval_s: 0.2, chunk_bytes: 4096}}\n"
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(fleet_yaml({n: str(devices[f"uwb{n}"].path) for n in NODES}, extra))
    a, b = circle_path(50 * 150)  # the restarted service must still get data on a slow host
    feeder = Feeder(devices, linktrack_chunks(fleet_config(), a, b, np.random.default_rng(9)))
    proc = start_service(cfg_path, notify_path)
    try:
        feeder.start()
        assert wait_for(lambda: "READY=1" in drain(notify), 60)
        # 200 epochs estimated (each recorded before it is estimated), then 0.5 s for the
        # 0.2 s flush: killed however slowly the host runs, the file holds those epochs
        seen: list[str] = []
        assert wait_for(lambda: status_epochs(seen.extend(drain(notify)) or seen) >= 200, 60)
        time.sleep(0.5)
        proc.kill()  # SIGKILL: no flush, no footer
        proc.wait(timeout=10)
        drain(notify)
        proc = start_service(cfg_path, notify_path)  # as systemd's Restart=on-failure does
        if not wait_for(lambda: "READY=1" in drain(notify), 60):
            proc.kill()
            raise AssertionError(f"the restarted service never got ready: {proc.communicate()}")
        proc.terminate()
        assert proc.wait(timeout=10) == 0
    finally:
        stop_everything(feeder, proc, devices)
    # the restarted run records next to the killed one, which it must not overwrite (each
    # in parts: the service rotates by default)
    assert sorted(p.name for p in rec.parent.iterdir()) == ["raw-0000.mcap", "raw.1-0000.mcap"]
    out = tmp_path / "replay.csv"
    rc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "replay", str(rec), "--out", str(out),
         "--no-progress"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert rc.returncode == 0, rc.stderr
    rows = out.read_text().splitlines()
    # At least 200 epochs were recorded and flushed before the kill: one final-stage row each.
    assert len(rows) > 200, rc.stderr
