"""`relpose config check` loads referenced calibrations and refuses mismatched node ids."""

import subprocess
import sys
from pathlib import Path

from calibration.files import Calibration, NodeCalibration, save_calibration
from tests.fleet_fixtures import SQUARE, fleet_yaml

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path, node_ids):
    nodes = tuple(
        NodeCalibration(n, (x, y, 0.0), (0.001,) * 3, 0.02, 0.005, 50)
        for n, (x, y) in zip(node_ids, SQUARE, strict=True)
    )
    save_calibration(
        Calibration("b", nodes, "static", 0.01, 0.01, 200, "s.mcap", "0" * 64), tmp_path / "b.yaml"
    )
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
