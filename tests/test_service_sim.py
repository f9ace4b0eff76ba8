"""The service on a simulated fleet (UWB and MAVLink odometry on ptys): autopilot unplug."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.recording import RecordingReader
from sim.live import LiveSimulation
from sim.scenario import load_scenario
from sim.session import simulate

REPO = Path(__file__).resolve().parents[1]


def wait_all_open(notify: socket.socket, n_devices: int, proc, timeout_s: float) -> None:
    """Wait for a STATUS= that reports every port open (the service sends one a second)."""
    want, seen = f"devices {n_devices}/{n_devices} open", []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        try:
            seen += notify.recv(65536).decode().split("\n")
        except TimeoutError:
            continue
        if any(m.startswith("STATUS=") and want in m for m in seen):
            return
    raise AssertionError(f"no {want!r} in {timeout_s} s: {seen[-3:]}")


@pytest.mark.timeout(240)
def test_autopilot_unplug_and_replug(tmp_path):
    scenario = load_scenario("paper_tc2").with_duration(12.0)
    sim = simulate(scenario, seed=3, device_dir=tmp_path / "dev")
    live = LiveSimulation(sim, tmp_path / "dev")
    devices = live.devices
    rec = tmp_path / "raw.mcap"
    config = replace(
        sim.fleet_config(tmp_path / "dev"),
        outputs={"jsonl": str(tmp_path / "est.jsonl")},
        recording={"path": str(rec), "flush_interval_s": 0.2},
    )
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(config.to_yaml())
    odom = "robot1-odom"
    assert sim.devices[odom].config.driver == "mavlink"
    notify_path = str(tmp_path / "notify.sock")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.settimeout(0.1)
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "run", "--config", str(cfg)],
        cwd=REPO,
        env=dict(os.environ, NOTIFY_SOCKET=notify_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # the timeline starts once the service has every port open, however slow its start-up
        wait_all_open(notify, len(sim.devices), proc, timeout_s=90.0)
        live.start()
        time.sleep(5.0)
        unplugged_ns = time.monotonic_ns()
        devices[odom].unplug()
        time.sleep(2.0)  # past the 1 s device timeout: robot1's estimates are degraded
        devices[odom].replug()
        replugged_ns = time.monotonic_ns()
        time.sleep(4.0)
        proc.terminate()
        code = proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        live.close()
        notify.close()
    stderr = proc.stderr.read()
    assert code == 0, stderr[-3000:]
    assert odom in stderr  # outage logged with the device name
    reader = RecordingReader(rec)
    after = [t for _, t, _ in reader.chunks([odom]) if t > replugged_ns + 200_000_000]
    assert len(after) > 20, "no odometry after the replug"
    events = list(reader.json_messages(f"/events/{odom}"))
    assert events and events[0][2]["event"] == "disconnected"
    lines = (tmp_path / "est.jsonl").read_text().splitlines()
    assert len(lines) > 500
    # flagged degraded while the autopilot was away (robot1's pairs only), and no longer
    # once its data flows again; the replay of the recording flags the same epochs
    estimates = [json.loads(line) for line in lines]
    flagged = {e["t_s"] for e in estimates if e["degraded"]}
    later = [e for e in estimates if e["degraded"] and e["t_s"] > unplugged_ns / 1e9]
    assert later, "no degraded estimate during a 2 s outage"
    assert all("robot1" in (e["robot_i"], e["robot_j"]) for e in later)
    assert min(e["t_s"] for e in later) > unplugged_ns / 1e9 + 0.9
    recovered = [e for e in estimates if e["t_s"] > replugged_ns / 1e9 + 2.5]  # reopen backoff
    assert recovered and not any(e["degraded"] for e in recovered)
    out = tmp_path / "replay.csv"
    rc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "replay", str(rec), "--out", str(out),
         "--no-progress", "--all-stages"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert rc.returncode == 0, rc.stderr
    with open(out) as f:
        replayed = {float(r["t"]) for r in csv.DictReader(f) if r["degraded"] == "1"}
    assert replayed == {round(t, 6) for t in flagged}
