"""`relpose config check` loads referenced calibrations and refuses mismatched node ids."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.files import Calibration, NodeCalibration, save_calibration
from drivers.fake import FakeSerialDevice
from drivers.recording import RecordingReader
from runtime.config import load_fleet_config, parse_fleet_config
from runtime.session import Session
from tests.fleet_fixtures import SQUARE, circle_path, fleet_config, fleet_yaml, linktrack_chunks
from tests.test_service import NODES, Feeder

REPO = Path(__file__).resolve().parents[1]


def save_b(path: Path, node_ids=(10, 11, 12, 13)) -> None:
    """A calibration of robot "b" (the fixture's offsets, 2 cm range biases) at ``path``."""
    nodes = tuple(
        NodeCalibration(n, (x, y, 0.0), (0.001,) * 3, 0.02, 0.005, 50)
        for n, (x, y) in zip(node_ids, SQUARE, strict=True)
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    save_calibration(Calibration("b", nodes, "static", 0.01, 0.01, 200, "s.mcap", "0" * 64), path)


def write(tmp_path, node_ids):
    save_b(tmp_path / "b.yaml", node_ids)
    text = fleet_yaml().replace("  - id: b\n", "  - id: b\n    calibration: b.yaml\n")
    (tmp_path / "fleet.yaml").write_text(text)
    return subprocess.run(
        [sys.executable, "-m", "runtime.cli", "config", "check", str(tmp_path / "fleet.yaml")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_matching_calibration_is_reported(tmp_path):
    proc = write(tmp_path, (10, 11, 12, 13))
    assert proc.returncode == 0, proc.stderr
    assert "calibration b:" in proc.stdout


def test_mismatched_node_ids_are_refused(tmp_path):
    proc = write(tmp_path, (10, 11, 12, 14))
    assert proc.returncode == 2
    assert "b.yaml" in proc.stderr and "14" in proc.stderr


def test_config_check_locates_errors_in_free_sections(tmp_path):
    cases = {
        "estimator:\n  windw: 30\n": ("estimator.windw", 2),
        "estimator:\n  stages: [ranging, pff]\n": ("estimator.stages", 2),
        "outputs:\n  jsonl: e.jsonl\n  udpp: 1\n": ("outputs.udpp", 3),
        "recording:\n  path: r.mcap\n  rotate_bytes: -5\n": ("recording.rotate_bytes", 3),
    }
    for extra, (key, offset) in cases.items():
        text = fleet_yaml()
        line = text.count("\n") + offset
        cfg = tmp_path / "fleet.yaml"
        cfg.write_text(text + extra)
        proc = subprocess.run(
            [sys.executable, "-m", "runtime.cli", "config", "check", str(cfg)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 2, extra
        assert f"{cfg}:{line}: {key}" in proc.stderr, (extra, proc.stderr)


def test_relative_calibration_path_survives_a_copy_of_the_config(tmp_path, monkeypatch):
    """The path is stored absolute, so the config embedded in a recording still finds it."""
    save_b(tmp_path / "lv" / "cal" / "b.yaml")
    text = fleet_yaml().replace("  - id: b\n", "  - id: b\n    calibration: cal/b.yaml\n")
    (tmp_path / "lv" / "fleet.yaml").write_text(text)
    monkeypatch.chdir(tmp_path)
    config = load_fleet_config("lv/fleet.yaml")  # relative to the working directory
    assert config.robots["b"].calibration == tmp_path / "lv" / "cal" / "b.yaml"
    copy = parse_fleet_config(config.to_yaml(), "lv/rec/run.mcap:config")
    assert copy.robots == config.robots
    assert set(Session(copy).calibrations) == {"b"}


@pytest.mark.timeout(300)
def test_recording_of_a_run_with_a_relative_calibration_replays_from_its_embedded_config(
    tmp_path,
):
    """`relpose run --config lv/fleet.yaml` (calibration: cal/b.yaml), then `relpose replay`
    of its recording without --config, from another working directory."""
    devices = {f"uwb{n}": FakeSerialDevice(tmp_path / f"uwb{n}") for n in NODES}
    save_b(tmp_path / "lv" / "cal" / "b.yaml")
    extra = "recording: {path: lv/rec/run.mcap, flush_interval_s: 0.2}\n"
    text = fleet_yaml({n: str(devices[f"uwb{n}"].path) for n in NODES}, extra)
    text = text.replace("  - id: b\n", "  - id: b\n    calibration: cal/b.yaml\n")
    (tmp_path / "lv" / "fleet.yaml").write_text(text)
    a, b = circle_path(50 * (4 + 70))  # fed from the start: 4 s of run after a slow start-up
    feeder = Feeder(devices, linktrack_chunks(fleet_config(), a, b, np.random.default_rng(3)))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("STATE_DIRECTORY", None)
    env.pop("NOTIFY_SOCKET", None)
    try:
        feeder.start()
        run = subprocess.run(
            [sys.executable, "-m", "runtime.cli", "run", "--config", "lv/fleet.yaml",
             "--duration", "4"],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=180,
        )  # fmt: skip
    finally:
        feeder.stop.set()
        for dev in devices.values():
            dev.close()
    assert run.returncode == 0, run.stderr
    rec = tmp_path / "lv" / "rec" / "run.mcap"
    embedded = RecordingReader(rec).config_yaml
    assert f"calibration: {tmp_path / 'lv' / 'cal' / 'b.yaml'}" in embedded
    out = tmp_path / "replay.csv"
    replay = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "replay", str(rec), "--out", str(out),
         "--no-progress"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    assert len(out.read_text().splitlines()) > 50, replay.stderr
