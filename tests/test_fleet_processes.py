"""Fleet link end to end: three `relpose fleet run` processes on loopback, fake devices."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from runtime.config import dump_yaml
from runtime.fleet.auth import Signer
from runtime.fleet.link import free_ports, measurement_key, zenoh_config
from sim.live import LiveSimulation
from sim.scenario import load_scenario
from sim.session import Session, simulate

REPO = Path(__file__).resolve().parents[1]
FLEET = "testfleet"


def make_session(duration_s: float, seed: int, device_dir: Path) -> Session:
    """paper_tc2 (three robots, four nodes each, odometry) for ``duration_s``."""
    return simulate(load_scenario("paper_tc2").with_duration(duration_s), seed, device_dir)


def member_config(session: Session, device_dir: Path) -> dict:
    """The session's fleet config without the particle filter: the tests check the ranging
    and window stages, and a loaded host keeps up better with half the hub's work."""
    data = session.fleet_config(device_dir).to_dict()
    data["estimator"]["stages"] = ["ranging", "window"]
    return data


def write_key(path: Path) -> Path:
    path.write_text("00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\n")
    path.chmod(0o600)
    return path


@dataclass
class Member:
    """One ``relpose fleet run`` process and its files."""

    robot: str
    role: str
    port: int
    config: Path
    status: Path
    jsonl: Path
    log: Path
    peers: list[int] = field(default_factory=list)
    extra_args: list[str] = field(default_factory=list)  # more ``fleet run`` options
    proc: subprocess.Popen | None = None

    def start(self, key: Path) -> None:
        cmd = [
            sys.executable, "-m", "runtime.cli", "fleet", "run", "--config", str(self.config),
            "--robot", self.robot, "--role", self.role, "--key", str(key), "--fleet", FLEET,
            "--listen", f"tcp/127.0.0.1:{self.port}", "--status", str(self.status),
        ]  # fmt: skip
        for p in self.peers:
            cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
        cmd += self.extra_args
        self.status.unlink(missing_ok=True)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        env.pop("NOTIFY_SOCKET", None)
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=log)

    def read_status(self) -> dict | None:
        try:
            return json.loads(self.status.read_text())
        except (OSError, ValueError):
            return None

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
            try:  # a slow host: the member first works off its queue and flushes the hub
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def newest_t_s(self) -> float:
        """Epoch time of the newest estimate written (the output file's last whole line)."""
        try:
            with self.jsonl.open("rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 8192))
                lines = f.read().splitlines()
        except OSError:
            return -math.inf
        for line in reversed(lines):
            try:
                return float(json.loads(line)["t_s"])
            except (ValueError, KeyError):  # a line cut in the middle
                continue
        return -math.inf

    def estimates(self) -> list[dict]:
        if not self.jsonl.exists():
            return []
        out = []
        for line in self.jsonl.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:  # a line cut by kill -9
                continue
        return out


def make_members(
    session: Session,
    device_dir: Path,
    tmp: Path,
    roles: dict[str, str],
    estimator: dict | None = None,
    record: bool = False,
) -> list[Member]:
    """One member per robot, each with its own config (outputs, ``estimator`` options on top
    of the session's, with ``record`` a recording ``<robot>.mcap``) and a port on 127.0.0.1."""
    ports = free_ports(len(roles))
    members = []
    for (robot, role), port in zip(roles.items(), ports, strict=True):
        data = member_config(session, device_dir)
        data["estimator"].update(estimator or {})
        jsonl = tmp / f"{robot}.jsonl"
        data["outputs"] = {"jsonl": str(jsonl)}
        if record:
            data["recording"] = {"path": str(tmp / f"{robot}.mcap")}
        cfg = tmp / f"{robot}.yaml"
        cfg.write_text(dump_yaml(data))
        status, log = tmp / f"{robot}.status.json", tmp / f"{robot}.log"
        m = Member(robot, role, port, cfg, status, jsonl, log)
        m.peers = [p for p in ports if p != port]
        members.append(m)
    return members


def wait_for(predicate, timeout_s: float, what: str, members: list[Member]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        for m in members:
            if m.proc is not None and m.proc.poll() is not None:
                raise AssertionError(f"{m.robot} exited early:\n{m.log.read_text()[-3000:]}")
        time.sleep(0.1)

    def brief(status):  # the hub's part first: the devices' part is long and rarely the news
        if not status:
            return str(status)
        rest = {k: v for k, v in status.items() if k not in ("hub", "devices", "clock_offset_s")}
        return f"hub {status.get('hub')}\n{rest}"[:2000]

    logs = "\n".join(
        f"--- {m.robot} status {brief(m.read_status())}\n{m.log.read_text()[-1500:]}"
        for m in members
    )
    raise AssertionError(f"timed out waiting for {what}\n{logs}")


def connected(members: list[Member], n_peers: int) -> bool:
    for m in members:
        st = m.read_status()
        if st is None or st["peers"] < n_peers:
            return False
    return True


def devices_open(members: list[Member]) -> bool:
    """Every member's status lists its devices, all connected (their ptys opened)."""
    for m in members:
        devices = (m.read_status() or {}).get("devices")
        if not devices or not all(d["connected"] for d in devices.values()):
            return False
    return True


# --- tests ------------------------------------------------------------------------------------


def replay_estimates(session: Session, device_dir: Path) -> list:
    """The single-process replay of the same session (all devices in one Session)."""
    from runtime.config import parse_fleet_config
    from runtime.session import Session as Runtime

    chunks = sorted(
        ((name, t, data) for name, d in session.devices.items() for t, data in d.chunks),
        key=lambda c: c[1],
    )
    config = parse_fleet_config(dump_yaml(member_config(session, device_dir)))
    return Runtime(config).feed_all(chunks)


@pytest.mark.timeout(600)  # generous waits for a slow host; they cost time only on failure
def test_three_processes_match_single_process_replay(tmp_path):
    device_dir = tmp_path / "dev"
    # Seed 1: with the simulator's per-robot streams (stop 22), seed 3 starts ambiguously, and
    # the live hub's window and the replay's settle 0.2 m apart (median) over the first 10 s
    # from arrival jitter alone; seeds 1 and 2 match within the tolerances below.
    session = make_session(10.0, 1, device_dir)
    key = write_key(tmp_path / "fleet.key")
    # Live ranges are stamped when read; a reader starved of the CPU reads several frames at
    # once under one stamp (the likely cause of what follows, not proven), so the epochs
    # before it lose ranges that a replay of the simulated session keeps: whole epochs
    # without ranging, for all pairs at once. On a quiet host every epoch matches; at 0.3 of a core
    # the test passes; at 0.25 of a core 16 % of robot1's ranging epochs had no live match
    # (25 Hz epochs and a 10-epoch window did worse there, 60-68 %). The members record what
    # they read, and the replay of those recordings, which does not depend on the host, must
    # give the hub's estimates (checked at the end).
    members = make_members(
        session, device_dir, tmp_path, {"robot1": "both", "robot2": "robot", "robot3": "robot"},
        record=True,
    )  # fmt: skip
    # A hub latency bound of 1 s instead of 0.1 s: a hub process descheduled for a few
    # hundred ms on a slow host would otherwise time out the epochs whose remote data is
    # still in its sockets and drop that data as late. The bound only decides when epochs
    # close, which this test does not check. (A robot steadily more than five epochs behind
    # is still left out of early closes and loses ranges: late_ranges in the messages below.)
    for m in members:
        m.extra_args = ["--latency", "1.0"]
    journal = tmp_path / "hub-journal.mcap"
    members[0].extra_args += ["--journal", str(journal)]
    ref = replay_estimates(session, device_dir)
    t0_sim_ns = min(d.chunks[0][0] for d in session.devices.values() if d.chunks)
    try:
        with LiveSimulation(session, device_dir) as live:
            for m in members:
                m.start(key)
            wait_for(lambda: connected(members, 2), 60, "three members connected", members)
            # a port opened after playback began is read in one burst, stamped late: wait for
            # every reader before the first chunk is due
            wait_for(lambda: devices_open(members), 60, "every member's devices open", members)
            live.start()
            assert live.wait(live.duration_s() + 60)
            shift_ns = live.start_real_ns - t0_sim_ns  # the simulated start as played
            # Instead of a fixed sleep: wait until the hub's output and what each robot
            # received reach the replay's last epoch (on a slow host the robots publish
            # their last data, and the hub closes and sends the last epochs, seconds later)
            end_s = (max(e.t_ns for e in ref) + shift_ns) / 1e9 - 0.1
            wait_for(lambda: all(m.newest_t_s() >= end_s for m in members), 60,
                     "the members' estimates up to the end of the playback", members)  # fmt: skip
        hub_status = members[0].read_status()
    finally:
        codes = [m.stop() for m in members]
    assert codes == [0, 0, 0]
    assert hub_status["auth"]["accepted"] > 0
    assert hub_status["auth"]["bad_mac"] == hub_status["auth"]["replayed"] == 0
    assert hub_status["clock_flagged"] == []
    batcher = hub_status["hub"]["batcher"]  # late_ranges: data the hub got too late for
    # Tolerance (docs/fleet.md): live arrival times differ from the simulated ones by the pty
    # and scheduling jitter, so a few ranges fall into neighbouring epochs. The window emits
    # every epoch: 95 % matched. Ranging needs the epoch's ranges, and on a starved host whole
    # epochs lose them (the comment at the top of this test): 100 % matched on a quiet host,
    # 82-92 % at 0.3 of a core and 84 % at 0.25, so 75 % here.
    for stage, share, median_m, p95_m in (
        ("window", 0.95, 0.05, 0.15),
        ("ranging", 0.75, 0.25, 0.8),
    ):
        for source in members:  # the hub's own output and what each robot received
            diffs, matched, total = compare(source.estimates(), ref, stage, shift_ns)
            assert total > 1200 and matched >= share * total, (
                source.robot, stage, matched, total, batcher
            )  # fmt: skip
            p50, p95 = np.percentile(diffs, [50, 95])
            assert p50 <= median_m and p95 <= p95_m, (source.robot, stage, p50, p95, batcher)
    recordings = [tmp_path / f"{m.robot}.mcap" for m in members]
    recorded_bytes(recordings, session)
    replayed = replay_recordings(recordings, tmp_path / "recorded.csv")
    for stage, share, median_m, p95_m in (  # the tolerances above
        ("window", 0.95, 0.05, 0.15),
        ("ranging", 0.75, 0.25, 0.8),
    ):
        diffs, matched, total = compare(members[0].estimates(), replayed, stage, 0)
        assert total > 1200 and matched >= share * total, ("recorded", stage, matched, total)
        p50, p95 = np.percentile(diffs, [50, 95])
        assert p50 <= median_m and p95 <= p95_m, ("recorded", stage, p50, p95, batcher)
    # The hub's journal replays to the hub's estimates exactly: every one, to the CSV's 1e-6
    hub_rows = sorted(
        (round(e["t_s"] * 1e6), e["robot_i"], e["robot_j"], e["stage"], e["x_m"], e["y_m"])
        for e in members[0].estimates()
    )
    from_journal = sorted(
        (round(r.t_ns / 1e3), r.robot_i, r.robot_j, r.stage, r.x_m, r.y_m)
        for r in replay_recordings([journal], tmp_path / "journal.csv")
    )
    assert len(from_journal) == len(hub_rows) > 3000
    for live, again in zip(hub_rows, from_journal, strict=True):
        assert live[:4] == again[:4] and np.allclose(live[4:], again[4:], atol=6e-7), (live, again)


def recorded_bytes(recordings: list[Path], session: Session) -> None:
    """Each member recorded the bytes its devices sent, in order, and only those: all of
    them but what was still unread when the devices were unplugged (the test waits for the
    estimates up to 0.1 s before the end, so at most the chunks of the last 0.2 s)."""
    from drivers.recording import RecordingReader, recording_files

    reader = RecordingReader([f for r in recordings for f in recording_files(r)])
    got: dict[str, bytearray] = {}
    for device, _, data in reader.chunks():
        got.setdefault(device, bytearray()).extend(data)
    assert sorted(got) == sorted(session.devices)
    for name, d in session.devices.items():
        end_ns = d.chunks[-1][0] - 200_000_000
        sent = b"".join(c for _, c in d.chunks)
        must = sum(len(c) for t, c in d.chunks if t <= end_ns)
        n = len(got[name])
        assert must <= n <= len(sent) and bytes(got[name]) == sent[:n], (name, must, n, len(sent))


def replay_recordings(recordings: list[Path], out: Path) -> list:
    """``relpose replay`` of the members' recordings together (merged in their common time
    base), as PairEstimate-like rows. It gives the hub's estimates up to what the hub's
    early epoch closes moved (``ranges_deferred``: a remote frame that arrives after the
    hub closed its epoch goes into the next; docs/fleet.md), not bit for bit."""
    from types import SimpleNamespace

    done = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "replay", *map(str, recordings), "--out", str(out),
         "--all-stages", "--no-progress"],
        cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    with open(out, newline="") as f:
        return [
            SimpleNamespace(
                t_ns=round(float(r["t"]) * 1e9), robot_i=r["robot_i"], robot_j=r["robot_j"],
                x_m=float(r["x"]), y_m=float(r["y"]), stage=r["stage"],
            )
            for r in csv.DictReader(f)
        ]  # fmt: skip


def compare(live: list[dict], ref: list, stage: str, shift_ns: int) -> tuple[np.ndarray, int, int]:
    """Position differences of ``stage`` estimates matched by pair and nearest epoch time."""
    by_pair: dict[tuple[str, str], list[dict]] = {}
    for e in live:
        if e["stage"] == stage:
            by_pair.setdefault((e["robot_i"], e["robot_j"]), []).append(e)
    diffs, total = [], 0
    for pair, rows in by_pair.items():
        t_live = np.array([round(r["t_s"] * 1e9) - shift_ns for r in rows])
        xy_live = np.array([[r["x_m"], r["y_m"]] for r in rows])
        for e in ref:
            if e.stage != stage or (e.robot_i, e.robot_j) != pair:
                continue
            total += 1
            k = int(np.argmin(np.abs(t_live - e.t_ns)))
            if abs(t_live[k] - e.t_ns) <= 30_000_000:
                diffs.append(float(np.hypot(*(xy_live[k] - (e.x_m, e.y_m)))))
    return np.array(diffs), len(diffs), total


def estimates_of(rows: list[dict], robot: str, t0_s: float, t1_s: float) -> list[dict]:
    return [r for r in rows if robot in (r["robot_i"], r["robot_j"]) and t0_s <= r["t_s"] < t1_s]


def first_degraded(rows: list[dict], robot: str, t0_s: float) -> float:
    """Epoch time of the first degraded estimate of ``robot``'s pairs at or after ``t0_s``."""
    times = [r["t_s"] for r in estimates_of(rows, robot, t0_s, math.inf) if r["degraded"]]
    assert times, f"no degraded estimate of {robot}'s pairs after {t0_s}"
    return min(times)


# The waits are generous for a slow, shared host (they cost time only on failure); they add
# up to more than the suite's 300 s timeout.
@pytest.mark.timeout(900)
def test_rogue_messages_pause_and_restarts(tmp_path):
    device_dir = tmp_path / "dev"
    # The steps below take about 25 s on a quiet host and over 60 s on a loaded one (CI ran
    # out of a 45 s session, and 150 s is a tight budget on a host 3-5x slower); the playback
    # stops when they are done, and the session's length costs only its simulation (~6 s).
    session = make_session(300.0, 5, device_dir)
    key = write_key(tmp_path / "fleet.key")
    roles = {"robot1": "both", "robot2": "robot", "robot3": "robot"}
    # 25 Hz epochs and a short window: a third of the hub's work, so that a starved host (one
    # core under a CPU hog: the hub had fallen 22 s behind) keeps up; this test checks the
    # link's and the hub's behaviour, not the estimates
    members = make_members(
        session, device_dir, tmp_path, roles, {"epoch_period_s": 0.04, "window": 10}
    )
    hub, r2, r3 = members
    ranges_key = measurement_key(FLEET, "robot2", "ranges")

    def hub_hears(robot: str) -> bool:  # the hub's status lists the robots it does not hear
        status = hub.read_status()
        return status is not None and robot not in status["hub"]["degraded"]

    captured: list[bytes] = []
    rogue, sub = None, None
    try:
        with LiveSimulation(session, device_dir) as live:
            for m in members:
                m.start(key)
            wait_for(lambda: connected(members, 2), 60, "three members connected", members)
            # the rogue joins once the members listen, and must link to each of them directly
            # (peers do not forward): a put that reached only robot2 would never be counted
            rogue = zenoh.open(zenoh_config([], [f"tcp/127.0.0.1:{m.port}" for m in members]))
            sub = rogue.declare_subscriber(
                ranges_key, lambda s: captured.append(s.payload.to_bytes())
            )
            wait_for(lambda: len(list(rogue.info.peers_zid())) >= 3, 30, "rogue linked", members)
            live.start()
            wait_for(lambda: len(captured) > 10, 30, "robot2 traffic", members)
            # unauthenticated, wrong key, tampered, replayed: all on robot2's ranges key
            genuine = captured[-1]  # the freshest, well inside the verifier's 5 s window
            tampered = bytearray(genuine)
            tampered[-40] ^= 0x01  # a payload byte
            forged = Signer(b"not the fleet key, 32 bytes long", "robot2").seal(ranges_key, genuine)
            for message in (b"plain payload", forged, bytes(tampered), genuine, genuine):
                rogue.put(ranges_key, message)
            wait_for(
                lambda: (hub.read_status() or {}).get("auth", {}).get("replayed", 0) >= 2,
                30, "replays counted", members,  # a loaded CI host: the status lags seconds
            )  # fmt: skip
            auth = hub.read_status()["auth"]
            assert auth["unauthenticated"] == 1 and auth["bad_mac"] == 2, auth

            # pause robot3: its pairs degrade, then recover
            time.sleep(0.3)
            r3.proc.send_signal(signal.SIGSTOP)
            paused_s = time.time()
            # 1 s device timeout, a status written every second, a hub behind its queue on a
            # slow host: seconds, so a generous deadline
            wait_for(
                lambda: "robot3" in (hub.read_status() or {}).get("hub", {}).get("degraded", []),
                30, "robot3 degraded", members,
            )  # fmt: skip
            time.sleep(2.0)  # a long stretch of degraded epochs to check
            r3.proc.send_signal(signal.SIGCONT)
            resumed_s = time.time()
            wait_for(lambda: hub_hears("robot3"), 30, "the hub hears robot3 again", members)
            heard3_s = time.time()  # a loaded host: the resumed robot3 works off its backlog

            # kill -9 robot2 and restart it: it rejoins, the hub hears it again
            time.sleep(1.6)
            r2.proc.kill()
            r2.proc.wait(5)
            killed_s = time.time()
            time.sleep(2.5)  # a long stretch of degraded epochs to check
            restart2_s = time.time()  # nothing of robot2's can reach the hub before this
            r2.start(key)
            # a starved host: a restarted member takes seconds to import and catch up
            wait_for(lambda: (r2.read_status() or {}).get("received_estimates", 0) > 0, 60,
                     "restarted robot2 receives estimates", members)  # fmt: skip
            wait_for(lambda: hub_hears("robot2"), 60, "the hub hears the restarted robot2", members)
            rejoined_s = time.time()
            time.sleep(2.0)
            wait_for(lambda: hub.newest_t_s() >= rejoined_s + 2.0, 30,  # a hub behind its queue
                     "the hub's estimates past the rejoin window", members)  # fmt: skip

            # kill -9 the hub and restart it: it recovers, robots receive estimates again
            assert live.playing(), "the session ended before the hub restart: lengthen it"
            hub.proc.kill()
            hub.proc.wait(5)
            time.sleep(1.0)
            hub.start(key)
            hub_restart_s = time.time()
            wait_for(lambda: (hub.read_status() or {}).get("hub", {}).get("estimates", 0) > 100,
                     60, "restarted hub estimates", members)  # fmt: skip
            time.sleep(1.5)
            end_s = time.time()
    finally:
        if sub is not None:
            sub.undeclare()
        if rogue is not None:
            rogue.close()
        for m in members:
            m.stop()
    rows = hub.estimates()
    # The windows are anchored on the hub's data, not on the test's clock alone: the hub
    # degrades a robot 1 s (the device timeout) after its last message reached the hub, which
    # on a slow host comes a few hundred ms after the signal (messages in flight), so a fixed
    # pause + 1.3 s left too little slack. The first degraded epoch must still come within
    # 2.0 s of the pause (epoch time), and every epoch from it until the robot is back
    # (0.2 s of slack for the epochs closing as it returns) must be degraded.
    degraded3_s = first_degraded(rows, "robot3", paused_s)
    assert degraded3_s <= paused_s + 2.0, (degraded3_s - paused_s, "robot3 degraded late")
    pause = estimates_of(rows, "robot3", degraded3_s, resumed_s - 0.2)
    assert len(pause) > 10 and all(r["degraded"] for r in pause), [
        r["t_s"] for r in pause if not r["degraded"]
    ]
    after = estimates_of(rows, "robot3", heard3_s + 0.5, killed_s)
    assert after and not any(r["degraded"] for r in after)
    # killed_s: after the kill was reaped, so no message of robot2 is sent after it
    degraded2_s = first_degraded(rows, "robot2", killed_s)
    assert degraded2_s <= killed_s + 2.0, (degraded2_s - killed_s, "robot2 degraded late")
    down = estimates_of(rows, "robot2", degraded2_s, restart2_s)
    assert len(down) > 10 and all(r["degraded"] for r in down), [
        r["t_s"] for r in down if not r["degraded"]
    ]
    # A freshly restarted process on a starved host may still go quiet for over a second
    # (the hub rightly flags those epochs): the pairs must recover, mostly at once.
    back = estimates_of(rows, "robot2", rejoined_s + 0.5, rejoined_s + 2.0)
    flags = [r["degraded"] for r in back]
    assert flags and flags.count(False) >= 0.5 * len(flags), flags
    recovered = [r for r in rows if hub_restart_s < r["t_s"] < end_s and r["stage"] == "window"]
    assert {(r["robot_i"], r["robot_j"]) for r in recovered} == {
        ("robot1", "robot2"),
        ("robot1", "robot3"),
        ("robot2", "robot3"),
    }
    received = [r for r in r3.estimates() if r["t_s"] > hub_restart_s]
    assert received, "robot3 receives the restarted hub's estimates"
