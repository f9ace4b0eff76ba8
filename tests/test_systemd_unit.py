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


STUB_PYTHON = """#!/bin/sh
# stands in for python3: the version and ensurepip checks pass; -m venv DIR makes a venv whose
# pip does nothing and whose relpose and python are the test run's own
case "$1" in
  -c) exit 0 ;;
  -m) mkdir -p "$3/bin" && touch "$3/pyvenv.cfg"
      printf '#!/bin/sh\\nexit 0\\n' > "$3/bin/pip" && chmod +x "$3/bin/pip"
      ln -sf {relpose} "$3/bin/relpose" && ln -sf {python} "$3/bin/python" ;;
esac
"""
STUB_LOGGING = '#!/bin/sh\necho "$(basename "$0") $*" >> "$(dirname "$0")/calls.log"\n'


def _full_install(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """The whole install.sh under ``INSTALL_ROOT=tmp_path/root`` (/etc/relpose, the unit, the
    rules), the venv in tmp_path/prefix, with stubs for python3 (no pip, no network), id (root),
    systemctl, udevadm and systemd-analyze."""
    stubs = tmp_path / "stubs"
    if not stubs.exists():
        stubs.mkdir()
        exe = Path(sys.executable)
        (stubs / "python3").write_text(
            STUB_PYTHON.format(relpose=exe.with_name("relpose"), python=exe)
        )
        (stubs / "id").write_text("#!/bin/sh\necho 0\n")
        for name in ("systemctl", "udevadm", "systemd-analyze"):
            (stubs / name).write_text(STUB_LOGGING)
        for stub in stubs.iterdir():
            stub.chmod(0o755)
    return subprocess.run(
        ["bash", str(INSTALL), "--prefix", str(tmp_path / "prefix"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={
            "PATH": f"{stubs}:/usr/bin:/bin",
            "INSTALL_ROOT": str(tmp_path / "root"),
            "PYTHON": str(stubs / "python3"),
        },
    )


def _site(tmp_path: Path) -> Path:
    site = tmp_path / "site"
    (site / "cal").mkdir(parents=True)
    (site / "cal" / "r2.yaml").write_text(CALIBRATION)
    (site / "fleet.yaml").write_text(FLEET.format(ref="cal/r2.yaml"))
    return site / "fleet.yaml"


def test_full_install_places_what_the_unit_names(tmp_path: Path) -> None:
    """The unit's ExecStart is the venv's relpose and it reads the installed config."""
    proc = _full_install(tmp_path, "--config", str(_site(tmp_path)), "--no-start")
    assert proc.returncode == 0, proc.stderr
    root, prefix = tmp_path / "root", tmp_path / "prefix"
    unit = (root / "etc/systemd/system/relpose.service").read_text()
    exec_start = re.search(r"^ExecStart=(\S+) run --config (\S+)$", unit, re.M)
    assert exec_start, unit
    assert exec_start.group(1) == f"{prefix}/venv/bin/relpose"
    assert (prefix / "venv/bin/relpose").exists()
    assert exec_start.group(2) == "/etc/relpose/relpose.yaml"  # INSTALL_ROOT/etc/relpose here
    assert (root / "etc/relpose/relpose.yaml").read_text() == FLEET.format(ref="cal/r2.yaml")
    assert (root / "etc/udev/rules.d/70-relpose.rules").exists()
    assert (prefix / "docs/deploy.md").exists()
    calls = (tmp_path / "stubs/calls.log").read_text().splitlines()
    assert "systemctl enable relpose.service" in calls
    assert not any(c.startswith("systemctl restart") for c in calls)  # --no-start


def test_install_again_keeps_what_was_edited_in_place(tmp_path: Path) -> None:
    """A rerun with --config (the update path after a calibration) had overwritten an edit
    made in /etc/relpose/relpose.yaml, and every rerun rewrote the unit, silently dropping a
    DeviceAllow= uncommented there: both are now kept beside the new file, with a warning.
    The user's udev rules are never replaced."""
    config = _site(tmp_path)
    assert _full_install(tmp_path, "--config", str(config), "--no-start").returncode == 0
    etc = tmp_path / "root/etc"
    installed = etc / "relpose/relpose.yaml"
    unit = etc / "systemd/system/relpose.service"
    rules = etc / "udev/rules.d/70-relpose.rules"
    installed.write_text(installed.read_text() + "# edited on the robot\n")
    unit.write_text(unit.read_text() + "DeviceAllow=char-ttyAMA rw\n")
    rules.write_text("# my rules\n")
    again = _full_install(tmp_path, "--config", str(config), "--no-start")
    assert again.returncode == 0, again.stderr
    assert installed.read_text() == config.read_text()
    (kept_config,) = installed.parent.glob("relpose.yaml.bak-*")
    assert kept_config.read_text().endswith("# edited on the robot\n")
    (kept_unit,) = unit.parent.glob("relpose.service.bak-*")
    assert kept_unit.read_text().endswith("DeviceAllow=char-ttyAMA rw\n")
    assert "\nDeviceAllow=char-ttyAMA" not in unit.read_text()
    err = " ".join(again.stderr.split())
    assert f"{installed} differs from the new one; the old one is kept as {kept_config}" in err
    assert "drop-in (sudo systemctl edit relpose)" in err
    assert rules.read_text() == "# my rules\n"
    # unchanged files: no further copies
    third = _full_install(tmp_path, "--config", str(config), "--no-start")
    assert third.returncode == 0, third.stderr
    assert "differs" not in third.stderr
    assert len(list(etc.rglob("*.bak-*"))) == 2


def test_install_without_config_keeps_the_installed_one(tmp_path: Path) -> None:
    config = _site(tmp_path)
    assert _full_install(tmp_path, "--config", str(config), "--no-start").returncode == 0
    installed = tmp_path / "root/etc/relpose/relpose.yaml"
    installed.write_text(installed.read_text() + "# edited on the robot\n")
    again = _full_install(tmp_path, "--no-start")
    assert again.returncode == 0, again.stderr
    assert installed.read_text().endswith("# edited on the robot\n")
    assert not list(installed.parent.glob("*.bak-*"))


def test_uninstall_removes_the_unit_and_venv_and_keeps_config_and_rules(tmp_path: Path) -> None:
    assert _full_install(tmp_path, "--config", str(_site(tmp_path))).returncode == 0
    proc = _full_install(tmp_path, "--uninstall")
    assert proc.returncode == 0, proc.stderr
    etc = tmp_path / "root/etc"
    assert not (etc / "systemd/system/relpose.service").exists()
    assert not (tmp_path / "prefix").exists()
    assert (etc / "relpose/relpose.yaml").exists()
    assert (etc / "relpose/cal/r2.yaml").exists()
    assert (etc / "udev/rules.d/70-relpose.rules").exists()
    calls = (tmp_path / "stubs/calls.log").read_text().splitlines()
    assert calls[-3:-1] == ["systemctl disable --now relpose.service", "systemctl daemon-reload"]
    # twice is fine
    assert _full_install(tmp_path, "--uninstall").returncode == 0


def test_uninstall_leaves_a_prefix_that_holds_no_venv_alone(tmp_path: Path) -> None:
    (tmp_path / "prefix/venv").mkdir(parents=True)  # --prefix /usr by mistake, say
    (tmp_path / "prefix/venv/keep").write_text("")
    proc = _full_install(tmp_path, "--uninstall")
    assert proc.returncode == 1
    assert "is not a venv; left alone" in proc.stderr
    assert (tmp_path / "prefix/venv/keep").exists()
    assert (
        not (tmp_path / "stubs/calls.log").exists()
        or "disable" not in (tmp_path / "stubs/calls.log").read_text()
    )  # refused before the unit was touched


def test_uninstall_empties_no_prefix_without_a_venv(tmp_path: Path) -> None:
    (tmp_path / "prefix/docs").mkdir(parents=True)  # a checkout given as --prefix, say
    (tmp_path / "prefix/docs/important.md").write_text("")
    proc = _full_install(tmp_path, "--uninstall")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "prefix/docs/important.md").exists()
