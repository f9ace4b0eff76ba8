"""`relpose demo` runs the simulated fleet through the real service and exits 0 by itself."""

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(180)
def test_demo_short_run(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "demo", "--seconds", "4", "--out", str(tmp_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=170,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "accuracy against the simulator's truth" in proc.stdout
    assert (tmp_path / "trajectories.png").stat().st_size > 10_000
    table = (tmp_path / "accuracy.md").read_text()
    assert "| window | all |" in table
    # The per-second summary lines were printed while it ran.
    assert proc.stdout.count("devices 15/15 open") >= 2
