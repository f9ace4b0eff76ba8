"""The unit file passes systemd's own checks where systemd-analyze exists."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "relpose.service"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


def unit_for_this_machine(tmp_path: Path) -> Path:
    """The unit with ExecStart pointed at this venv's relpose (verify needs a real binary)."""
    exe = Path(sys.executable).with_name("relpose")
    text = UNIT.read_text().replace("/opt/relpose/venv/bin/relpose", str(exe))
    out = tmp_path / "relpose.service"
    out.write_text(text)
    return out


def test_unit_has_required_settings():
    text = UNIT.read_text()
    for line in (
        "Type=notify",
        "Restart=on-failure",
        "SupplementaryGroups=dialout",
        "StateDirectory=relpose",
        "ConfigurationDirectory=relpose",
        "DeviceAllow=char-ttyACM rw",
    ):
        assert re.search(rf"^{re.escape(line)}$", text, re.M), line
    assert re.search(r"^WatchdogSec=\d+", text, re.M)
    assert not re.search(r"^PrivateDevices=yes", text, re.M)


@needs_analyze
def test_systemd_analyze_verify(tmp_path):
    unit = unit_for_this_machine(tmp_path)
    proc = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True)
    # verify also reports unrelated units of the host; only lines about our unit count.
    ours = [ln for ln in proc.stderr.splitlines() if "relpose.service" in ln]
    assert not ours, "\n".join(ours)


@needs_analyze
def test_security_exposure_at_most_3(tmp_path):
    unit = unit_for_this_machine(tmp_path)
    proc = subprocess.run(
        [ANALYZE, "security", "--offline=yes", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", proc.stdout + proc.stderr)
    assert match, proc.stdout + proc.stderr
    assert float(match.group(1)) <= 3.0
