"""``relpose run`` as a subprocess while it starts: a SIGHUP (log rotation) that comes before
the service has installed its handler (imports and devices take seconds) neither kills it nor
is lost: it reopens the outputs once the service runs. A SIGTERM or SIGINT then stops the
start-up with one line, not a traceback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.fleet_fixtures import fleet_yaml
from tests.test_service import drain, start_service

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc/PID/status"),
]


def sighup_state(pid: int) -> tuple[bool, bool]:
    """Whether the process blocks SIGHUP, and whether it has a handler for it."""
    fields = dict(
        line.split(":\t", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
    )
    bit = 1 << (signal.SIGHUP - 1)
    return bool(int(fields["SigBlk"], 16) & bit), bool(int(fields["SigCgt"], 16) & bit)


def wait_until_held(proc: subprocess.Popen) -> None:
    """Until cli.main holds SIGHUP back: a signal sent before that (the interpreter still
    starting) has its default action, which no code of ours can prevent."""
    deadline = time.monotonic() + 30.0
    while not sighup_state(proc.pid)[0]:
        assert proc.poll() is None and time.monotonic() < deadline, "SIGHUP never held"
        time.sleep(0.002)


def test_sighup_during_start_up_neither_kills_nor_is_lost(tmp_path: Path) -> None:
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(fleet_yaml(extra=f"outputs: {{jsonl: '{tmp_path / 'e.jsonl'}'}}\n"))
    notify_path = str(tmp_path / "notify.sock")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.settimeout(0.05)
    proc = start_service(cfg, notify_path)
    try:
        wait_until_held(proc)
        assert not sighup_state(proc.pid)[1], "the service's handler is in already"
        proc.send_signal(signal.SIGHUP)
        messages: list[str] = []
        deadline = time.monotonic() + 60.0  # the first STATUS: the main loop has turned
        while proc.poll() is None and time.monotonic() < deadline:
            messages += drain(notify)
            if any(m.startswith("STATUS=") for m in messages):
                break
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        notify.close()
    stderr = proc.stderr.read()
    assert code == 0, f"exit {code}: {stderr}"
    assert "outputs reopened" in stderr


def test_fleet_run_holds_a_sighup_during_start_up_too(tmp_path: Path) -> None:
    # `relpose fleet run` installs its handler once the member is built (zenoh, devices): a
    # SIGHUP before that had killed it as it did `relpose run`.
    from runtime.fleet.link import free_ports
    from tests.test_fleet_processes import FLEET, REPO, write_key

    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(fleet_yaml(extra=f"outputs: {{jsonl: '{tmp_path / 'e.jsonl'}'}}\n"))
    status = tmp_path / "status.json"
    cmd = [
        sys.executable, "-m", "runtime.cli", "fleet", "run", "--config", str(cfg),
        "--robot", "a", "--role", "hub", "--key", str(write_key(tmp_path / "key")),
        "--fleet", FLEET, "--listen", f"tcp/127.0.0.1:{free_ports(1)[0]}",
        "--status", str(status),
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("NOTIFY_SOCKET", None)
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
    try:
        wait_until_held(proc)
        assert not sighup_state(proc.pid)[1], "the member's handler is in already"
        proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 60.0  # the status file: the main loop has turned
        while proc.poll() is None and time.monotonic() < deadline and not status.exists():
            time.sleep(0.05)
        assert proc.poll() is None, f"exit {proc.returncode}: {proc.stderr.read()}"
        assert sighup_state(proc.pid) == (False, True)  # released, and handled from now on
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read()
    assert code == 0, stderr
    assert "outputs reopened" in stderr  # the held SIGHUP was handled, not lost


def test_a_start_up_that_fails_leaves_no_sighup_held(tmp_path: Path) -> None:
    # cli.main held SIGHUP for `run` and only the running service released it: a config
    # error left it blocked in an in-process caller and in every child it started later.
    from runtime.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("robots: [\n")
    assert main(["run", "--config", str(bad)]) == 2
    assert signal.SIGHUP not in signal.pthread_sigmask(signal.SIG_BLOCK, set())
    child = subprocess.run(
        ["grep", "SigBlk", "/proc/self/status"], capture_output=True, text=True, check=True
    )
    assert int(child.stdout.split()[1], 16) & (1 << (signal.SIGHUP - 1)) == 0


def start_on_fifo(tmp_path: Path) -> tuple[Path, subprocess.Popen]:
    """``relpose run`` on a config that is a FIFO: its start-up waits in the open() until
    the test writes the config."""
    fifo = tmp_path / "fleet.yaml"
    os.mkfifo(fifo)
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "run", "--config", str(fifo)],
        cwd=Path(__file__).resolve().parents[1], stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    return fifo, proc


def test_a_sighup_held_by_a_start_up_that_fails_is_not_fatal_later(tmp_path: Path) -> None:
    # The start-up fails after a SIGHUP arrived (held): restoring the signal mask would
    # deliver it with its default action and kill the process (exit 129) instead of exit 2.
    # The config is a FIFO: the service waits in its open() until the SIGHUP has been sent.
    fifo, proc = start_on_fifo(tmp_path)
    try:
        wait_until_held(proc)
        proc.send_signal(signal.SIGHUP)
        with fifo.open("w") as f:  # once the service opens it
            f.write("robots: [\n")
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read()
    assert code == 2, stderr
    assert "fleet.yaml" in stderr


@pytest.mark.parametrize(
    ("signum", "code"), [(signal.SIGTERM, 0), (signal.SIGINT, 128 + signal.SIGINT)]
)
def test_a_stop_during_start_up_exits_with_a_line_not_a_traceback(
    tmp_path: Path, signum: int, code: int
) -> None:
    # Ctrl-C (or systemd's stop) while the service imported gtsam or opened its config had
    # printed a KeyboardInterrupt traceback, or died by the signal. The config is a FIFO: the
    # start-up waits in its open() until the signal has been sent.
    _, proc = start_on_fifo(tmp_path)
    try:
        wait_until_held(proc)  # cli.main's handlers are in once it holds SIGHUP
        proc.send_signal(signum)
        got = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read()
    assert got == code, stderr
    assert f"stopped by {signal.Signals(signum).name} while starting" in stderr
    assert "Traceback" not in stderr
