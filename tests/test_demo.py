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


@pytest.mark.timeout(180)
def test_demo_interrupted_stops_the_service_scores_and_cleans_up(tmp_path):
    """Ctrl-C (SIGINT) stops the service as `relpose run` stops (flush), scores what was
    driven, exits 130, and leaves no fake-device folder behind."""
    import os
    import signal

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "demo", "--seconds", "60", "--out",
         str(tmp_path / "out")],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "TMPDIR": str(tmp)},
    )  # fmt: skip
    try:
        seen = []
        for line in proc.stdout:
            seen.append(line)
            if sum("devices 15/15 open" in s for s in seen) >= 2:
                break
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    out = "".join(seen) + out
    assert proc.returncode == 130, err[-3000:]
    assert "stopped by SIGINT" in out and "| window | all |" in out
    assert "Traceback" not in err
    assert list(tmp.iterdir()) == []
