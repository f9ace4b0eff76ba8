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


INSTALL = UNIT.with_name("install.sh")
FLEET = """
robots:
  - id: r1
    body_height_m: 0.3
    nodes:
      - {{id: 0, offset_m: [0.25, 0.25, 0.05]}}
  - id: r2
    body_height_m: 0.5
    calibration: {ref}
    nodes:
      - {{id: 7}}
"""
CALIBRATION = """schema: relpose.calibration/v1
robot_id: r2
nodes:
  - {id: 7, offset_in_body_frame_m: [0.2, 0.1, 0.05], range_bias_m: 0.03}
"""


def _install_config(tmp_path: Path, ref: str) -> tuple[subprocess.CompletedProcess[str], Path]:
    """install.sh --config-only into a scratch --etc with this venv as the prefix's venv."""
    bin_dir = tmp_path / "prefix" / "venv" / "bin"
    bin_dir.mkdir(parents=True)
    (bin_dir / "relpose").symlink_to(Path(sys.executable).with_name("relpose"))
    (bin_dir / "python").symlink_to(sys.executable)
    site = tmp_path / "site"
    (site / "cal").mkdir(parents=True)
    (site / "cal" / "r2.yaml").write_text(CALIBRATION)
    (site / "fleet.yaml").write_text(FLEET.format(ref=ref))
    etc = tmp_path / "etc"
    args = ["--config-only", "--config", str(site / "fleet.yaml"), "--etc", str(etc)]
    proc = subprocess.run(
        ["bash", str(INSTALL), *args, "--prefix", str(tmp_path / "prefix")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    return proc, etc


def test_install_copies_the_referenced_calibration(tmp_path: Path) -> None:
    proc, etc = _install_config(tmp_path, "cal/r2.yaml")
    assert proc.returncode == 0, proc.stderr
    assert (etc / "cal" / "r2.yaml").read_text() == CALIBRATION
    assert "calibration: cal/r2.yaml" in (etc / "relpose.yaml").read_text()
    assert f"calibration r2: {etc / 'cal' / 'r2.yaml'} (1 nodes)" in proc.stdout


@pytest.mark.parametrize("where", ["absolute", "parent"])
def test_install_refuses_references_it_cannot_place(tmp_path: Path, where: str) -> None:
    absolute = str(tmp_path / "site" / "cal" / "r2.yaml")
    ref = absolute if where == "absolute" else "../site/cal/r2.yaml"
    # both name the real file (config check passes), neither has a place under --etc
    proc, etc = _install_config(tmp_path, ref)
    assert proc.returncode == 1
    assert f"robot 'r2': calibration {ref}" in proc.stderr, proc.stderr
    assert f"copy it to {etc}/cal/r2.yaml and reference it as cal/r2.yaml" in " ".join(
        proc.stderr.split()
    )
    assert not (etc / "relpose.yaml").exists()


def test_install_again_from_the_installed_config(tmp_path: Path) -> None:
    """Rerunning the install with the installed file as --config (after editing it in place)
    copies nothing onto itself: GNU install refuses "the same file", which had stopped the
    script halfway."""
    proc, etc = _install_config(tmp_path, "cal/r2.yaml")
    assert proc.returncode == 0, proc.stderr
    args = ["--config-only", "--config", str(etc / "relpose.yaml"), "--etc", str(etc)]
    again = subprocess.run(
        ["bash", str(INSTALL), *args, "--prefix", str(tmp_path / "prefix")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert (etc / "cal" / "r2.yaml").read_text() == CALIBRATION
    assert f"calibration r2: {etc / 'cal' / 'r2.yaml'} (1 nodes)" in again.stdout


@pytest.mark.parametrize(
    "prefix", ["relative/dir", "/opt/with space", "/opt/a#b", "/opt/a&b", "/opt/%b", ""]
)
def test_install_refuses_a_prefix_the_unit_cannot_hold(tmp_path: Path, prefix: str) -> None:
    """The prefix goes into ExecStart= (systemd expands % and $) and a sed expression."""
    proc = subprocess.run(
        ["bash", str(INSTALL), "--config-only", "--config", str(tmp_path / "f.yaml"),
         "--etc", str(tmp_path / "etc"), "--prefix", prefix],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert f"--prefix '{prefix}': an absolute path of letters" in proc.stderr


SYSTEMCTL_TIMING_OUT = """#!/bin/sh
echo "$*" >> "$0.log"
if [ "$1" = restart ]; then
  echo "Job for relpose.service failed because a timeout was exceeded." >&2
  exit 1
fi
exit 3
"""


def test_install_warns_and_finishes_when_the_service_is_not_ready(tmp_path: Path) -> None:
    """``systemctl restart`` fails when the service sends no READY=1 within TimeoutStartSec
    (no devices plugged in yet): under ``set -e`` that stopped the script before its last
    messages. The script's start step, run with a systemctl that times out so."""
    text = INSTALL.read_text()
    step = text[text.index('if [ "$start" -eq 1 ]; then') :]
    stub = tmp_path / "systemctl"
    stub.write_text(SYSTEMCTL_TIMING_OUT)
    stub.chmod(0o755)
    proc = subprocess.run(
        ["bash", "-c", "set -euo pipefail\nstart=1\n" + step],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": f"{tmp_path}:/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr
    warning = "service not ready yet: are the devices connected? see journalctl -u relpose"
    assert f"install.sh: warning: {warning}" in proc.stderr
    assert "installed; logs: journalctl -u relpose -f" in proc.stdout
    calls = (tmp_path / "systemctl.log").read_text().splitlines()
    assert calls == ["restart relpose.service", "--no-pager status relpose.service"]
