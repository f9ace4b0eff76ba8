"""``relpose replay`` applies the recorded device events (``/events/<device>``) where the live
service applied them: a port lost during ``relpose run`` is an odometry discontinuity in the
replay too, so the replay gives the estimates of the live session (real subprocesses on a
recording written with the real writer)."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import numpy as np
import pytest

from drivers.recording import RecordingReader, RecordingWriter
from drivers.serial_odometry import encode_pose_sentence
from runtime.commands.replay import final_stage
from runtime.config import parse_fleet_config
from runtime.outputs import CsvOutput
from runtime.session import Session
from tests import cli
from tests.fleet_fixtures import circle_path, fleet_yaml, linktrack_chunks

CONFIG_YAML = fleet_yaml(
    extra="  - {name: odo, driver: serial-odometry, url: /dev/odo, robot: b}\n"
    "estimator: {stages: [ranging, window]}\n"
)
EPOCHS = 100
PERIOD_NS = 20_000_000
UNPLUG_NS = 50 * PERIOD_NS + 2_000_000  # between the 50th and the 51st odometry sample

Chunk = tuple[str, int, bytes]


def fleet_chunks() -> list[Chunk]:
    """2 s of UWB ranges of robots a (static) and b (driving a circle) and b's wheel odometry
    (``$ODPOS`` sentences of its pose), 50 Hz, in arrival order."""
    config = parse_fleet_config(CONFIG_YAML)
    a, b = circle_path(EPOCHS)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(1))
    for k in range(EPOCHS):
        sentence = encode_pose_sentence(k * 0.02, *b[k])
        chunks.append(("odo", k * PERIOD_NS + 1_020_000, sentence))
    return sorted(chunks, key=lambda c: c[1])


def write_recording(
    path: Path,
    chunks: list[Chunk],
    events: list[tuple[str, int, dict]],
    config_yaml: str = CONFIG_YAML,
    robot: str | None = None,
    time_base: str = "monotonic",
) -> None:
    """A recording as ``relpose run`` writes it: raw chunks and ``/events/<device>`` in the
    order the service handled them; with ``robot``, as that robot's fleet member writes it
    (its devices only)."""
    config = parse_fleet_config(config_yaml)
    mine = {d.name for d in config.devices if robot is None or d.robot == robot}
    items = sorted(
        [(t, 0, d, data) for d, t, data in chunks if d in mine]
        + [(t, 1, d, e) for d, t, e in events if d in mine],
        key=lambda i: (i[0], i[1]),
    )
    with RecordingWriter(
        path, config_yaml=config_yaml, metadata={"time_base": time_base}
    ) as writer:
        for d in (d for d in config.devices if d.name in mine):
            writer.add_device(
                d.name, driver=d.driver, robot=d.robot, port=d.url, baudrate=d.baudrate,
                options=d.options,
            )  # fmt: skip
        for t, kind, device, item in items:
            if kind == 0:
                writer.write_chunk(device, t, item)
            else:
                writer.write_json(f"/events/{device}", t, item)


def session_csv(path: Path, chunks: list[Chunk], disconnect: tuple[str, int] | None) -> str:
    """The estimates CSV of a Session fed ``chunks`` with ``disconnected()`` called at the
    given (device, time) as the live service does (final stage, seed 0 as replay)."""
    session = Session(parse_fleet_config(CONFIG_YAML), seed=0)
    keep = final_stage(session.pipeline.options.stages)
    out = CsvOutput(path, truncate=True)
    pending = disconnect
    for device, t, data in chunks:
        if pending is not None and t > pending[1]:
            session.disconnected(pending[0])
            pending = None
        out.write([e for e in session.feed(device, t, data) if e.stage == keep])
    out.write([e for e in session.flush() if e.stage == keep])
    out.close()
    return path.read_text()


def replay(recording: Path, out: Path) -> subprocess.CompletedProcess[str]:
    proc = cli.relpose("replay", str(recording), "--out", str(out), "--no-progress", timeout_s=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


@pytest.fixture(scope="module")
def expected(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("expected")
    chunks = fleet_chunks()
    live = session_csv(tmp / "live.csv", chunks, ("odo", UNPLUG_NS))
    no_event = session_csv(tmp / "plain.csv", chunks, None)
    assert live != no_event, "the disconnect must change the estimates for this test to matter"
    return {"live": live, "no_event": no_event}


def test_reader_yields_events_among_chunks_in_log_time_order(tmp_path: Path) -> None:
    chunks = fleet_chunks()
    path = tmp_path / "run.mcap"
    write_recording(path, chunks, [("odo", UNPLUG_NS, {"event": "disconnected"})])
    reader = RecordingReader(path)
    items = list(reader.chunks_and_events())
    times = [t for _, t, _ in items]
    assert times == sorted(times)
    events = [(i, d, t, e) for i, (d, t, e) in enumerate(items) if isinstance(e, dict)]
    assert [(d, t, e) for _, d, t, e in events] == [("odo", UNPLUG_NS, {"event": "disconnected"})]
    raw = [c for c in items if not isinstance(c[2], dict)]
    assert raw == chunks == list(reader.chunks())  # chunks() itself is unchanged
    before = items[: events[0][0]]
    assert before == [c for c in chunks if c[1] < UNPLUG_NS]
    assert list(reader.chunks_and_events(["uwb0"])) == [c for c in chunks if c[0] == "uwb0"]


def test_replay_applies_recorded_disconnect_like_the_live_session(
    tmp_path: Path, expected: dict[str, str]
) -> None:
    rec = tmp_path / "run.mcap"
    write_recording(rec, fleet_chunks(), [("odo", UNPLUG_NS, {"event": "disconnected"})])
    out = tmp_path / "replay.csv"
    proc = replay(rec, out)
    got = out.read_text()
    assert got == expected["live"]
    assert got != expected["no_event"]
    assert "session: disconnects 1;" in proc.stderr, proc.stderr
    assert "window.odometry_discontinuities 1" in proc.stderr, proc.stderr
    assert "unknown kind" not in proc.stderr


def test_replay_counts_unknown_events_and_reports_them_once(
    tmp_path: Path, expected: dict[str, str]
) -> None:
    rec = tmp_path / "run.mcap"
    events = [
        ("odo", 30 * PERIOD_NS, {"event": "battery_low"}),
        ("odo", 60 * PERIOD_NS, {"event": "battery_low"}),
        ("uwb10", 70 * PERIOD_NS, {"note": "no kind"}),
    ]
    write_recording(rec, fleet_chunks(), events)
    out = tmp_path / "replay.csv"
    proc = replay(rec, out)
    assert out.read_text() == expected["no_event"]  # unknown events change nothing
    lines = [line for line in proc.stderr.splitlines() if "unknown kind" in line]
    assert len(lines) == 1, proc.stderr
    assert "3 recorded events" in lines[0]
    assert "odo:battery_low (2)" in lines[0] and "uwb10:(none) (1)" in lines[0]


def test_replay_merges_the_recordings_of_fleet_members(
    tmp_path: Path, expected: dict[str, str]
) -> None:
    """Robot a's and robot b's recordings (as their fleet members write them, each with its own
    outputs in the embedded config) replay together as the one recording of both."""
    event = [("odo", UNPLUG_NS, {"event": "disconnected"})]
    rec_a, rec_b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_recording(rec_a, fleet_chunks(), event, CONFIG_YAML + "outputs: {jsonl: a.jsonl}\n", "a")
    write_recording(rec_b, fleet_chunks(), event, CONFIG_YAML + "outputs: {jsonl: b.jsonl}\n", "b")
    out = tmp_path / "replay.csv"
    proc = cli.relpose(
        "replay", str(rec_a), str(rec_b), "--out", str(out), "--no-progress", timeout_s=120
    )
    assert proc.returncode == 0, proc.stderr
    assert out.read_text() == expected["live"]
    assert "session: disconnects 1;" in proc.stderr, proc.stderr
    alone = cli.relpose("replay", str(rec_b), "--out", str(out), "--no-progress", timeout_s=120)
    assert alone.returncode == 0 and out.read_text() != expected["live"]  # a's ranges count


def test_replay_refuses_recordings_of_different_fleets(tmp_path: Path) -> None:
    rec_a, rec_b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_recording(rec_a, fleet_chunks(), [], robot="a")
    other = CONFIG_YAML.replace("stages: [ranging, window]", "stages: [ranging]")
    write_recording(rec_b, fleet_chunks(), [], other, "b")
    proc = cli.relpose(
        "replay", str(rec_a), str(rec_b), "--out", str(tmp_path / "x.csv"), "--no-progress"
    )
    assert proc.returncode == 2
    assert f"{rec_b}:config and {rec_a}:config" in proc.stderr and "'estimator'" in proc.stderr
    assert "pass --config" in proc.stderr


def test_replay_reads_a_recording_named_twice_once(
    tmp_path: Path, expected: dict[str, str]
) -> None:
    rec = tmp_path / "run.mcap"
    write_recording(rec, fleet_chunks(), [("odo", UNPLUG_NS, {"event": "disconnected"})])
    out = tmp_path / "replay.csv"
    proc = cli.relpose("replay", str(rec), str(rec), "--out", str(out), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert out.read_text() == expected["live"]
    assert "given twice; read once" in proc.stderr


def test_replay_refuses_recordings_on_different_clocks(tmp_path: Path) -> None:
    """A ``relpose run`` recording (its host's monotonic clock) and a fleet member's (the
    fleet's CLOCK_REALTIME) cannot be merged."""
    rec_a, rec_b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_recording(rec_a, fleet_chunks(), [], robot="a", time_base="realtime")
    write_recording(rec_b, fleet_chunks(), [], robot="b")
    proc = cli.relpose(
        "replay", str(rec_a), str(rec_b), "--out", str(tmp_path / "x.csv"), "--no-progress"
    )
    assert proc.returncode == 2
    assert "different clocks" in proc.stderr and f"{rec_b} (monotonic)" in proc.stderr


def test_replay_uses_the_calibration_recorded_with_the_run(tmp_path: Path) -> None:
    # a calibration changed after the run: the recording carries the one the run used
    from calibration.files import Calibration, NodeCalibration, save_calibration, stamp
    from runtime.config import load_fleet_config
    from runtime.service import build_recording
    from tests.fleet_fixtures import SQUARE

    def calibration(shift_m: float) -> Calibration:
        nodes = tuple(
            NodeCalibration(k, (x + (shift_m if k == 0 else 0.0), y, 0.0), (0, 0, 0), 0.0, 0, 1)
            for k, (x, y) in enumerate(SQUARE)
        )
        return stamp(Calibration("a", nodes, "test", 0.0, 0.0, 1, "x.mcap", "ab" * 32))

    (tmp_path / "cal").mkdir()
    save_calibration(calibration(0.0), tmp_path / "cal" / "a.yaml")
    text = CONFIG_YAML.replace(
        "  - id: a\n    body_height_m: 0.3\n    nodes:\n",
        "  - id: a\n    body_height_m: 0.3\n    calibration: cal/a.yaml\n    nodes:\n",
    )
    text = "".join(
        line.split(", offset_m")[0] + "}\n" if line.startswith("      - {id: ") and
        int(line.split("id: ")[1].split(",")[0]) < 10 else line + "\n"
        for line in text.splitlines()
    )  # fmt: skip
    text += f"recording: {{path: '{tmp_path / 'run.mcap'}'}}\n"
    (tmp_path / "fleet.yaml").write_text(text)
    config = load_fleet_config(tmp_path / "fleet.yaml")
    chunks = fleet_chunks()
    writer = build_recording(config)
    for device, t, data in chunks:
        writer.write_chunk(device, t, data)
    writer.close()
    assert "a" in next(iter(RecordingReader(writer.path).calibrations.values()))
    before = tmp_path / "before.csv"
    replay(writer.path, before)
    save_calibration(calibration(0.2), tmp_path / "cal" / "a.yaml")  # recalibrated since
    after = tmp_path / "after.csv"
    proc = replay(writer.path, after)
    assert after.read_text() == before.read_text()
    assert "robot a:" in proc.stderr and "the recorded one is used" in proc.stderr
    on_disk = tmp_path / "disk.csv"
    proc = cli.relpose("replay", str(writer.path), "--config", str(tmp_path / "fleet.yaml"),
                       "--out", str(on_disk), "--no-progress", timeout_s=120)  # fmt: skip
    assert proc.returncode == 0 and on_disk.read_text() != before.read_text()


def test_replay_flags_degraded_epochs_as_the_live_session_with_or_without_a_fusion_process(
    tmp_path: Path,
) -> None:
    # b's odometry silent from 0.6 s to 1.9 s: b's estimates are degraded once it has been
    # silent for 1 s (device timeout), in the session as the live service runs it, in the
    # session with its fusion stages in a second process, and in the replay's CSV
    chunks = [c for c in fleet_chunks() if not (c[0] == "odo" and 600e6 < c[1] < 1900e6)]
    rows = {}
    for fusion in (False, True):
        session = Session(parse_fleet_config(CONFIG_YAML), seed=0, fusion_process=fusion)
        try:
            estimates = session.feed_all(chunks)
        finally:
            session.close()
        rows[fusion] = [(e.t_ns, e.stage, e.degraded) for e in estimates]
    assert rows[True] == rows[False]
    flagged = sorted({t for t, _, degraded in rows[False] if degraded})
    assert flagged and 1.58e9 < flagged[0] <= 1.62e9 and flagged[-1] <= 1.94e9
    rec = tmp_path / "run.mcap"
    write_recording(rec, chunks, [])
    out = tmp_path / "replay.csv"
    proc = cli.relpose("replay", str(rec), "--out", str(out), "--no-progress", "--jobs", "2")
    assert proc.returncode == 0, proc.stderr
    with open(out) as f:
        csv_rows = list(csv.DictReader(f))
    assert sorted({round(float(r["t"]) * 1e9) for r in csv_rows if r["degraded"] == "1"}) == flagged


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_write_error_during_the_replay_is_a_message_and_exit_3(tmp_path: Path, jobs: str):
    # A full disk had ended the replay in a traceback with exit 1, the code of "nothing was
    # estimated" (found in review).
    recording = tmp_path / "r.mcap"
    write_recording(recording, fleet_chunks(), [])
    proc = cli.relpose(
        "replay", str(recording), "--out", "/dev/full", "--no-progress", "--jobs", jobs,
        timeout_s=120,
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert "No space left on device" in proc.stderr and "/dev/full" in proc.stderr


def test_a_config_whose_driver_differs_from_the_recording_is_warned_about(tmp_path: Path):
    # The odometry device configured as MAVLink over a recording of $ODPOS lines: every byte
    # was garbage, and the replay said nothing but its counters (found in review).
    recording = tmp_path / "r.mcap"
    write_recording(recording, fleet_chunks(), [])
    config = tmp_path / "mavlink.yaml"
    config.write_text(CONFIG_YAML.replace("driver: serial-odometry", "driver: mavlink"))
    proc = cli.relpose(
        "replay", str(recording), "--config", str(config), "--out", str(tmp_path / "e.csv"),
        "--no-progress", timeout_s=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "odo (config: mavlink on b, recorded: serial-odometry on b)" in proc.stderr
    assert "decoded to nothing (wrong driver?): odo (" in proc.stderr
    plain = cli.relpose("replay", str(recording), "--out", str(tmp_path / "f.csv"), "--no-progress")
    assert "warning" not in plain.stderr, plain.stderr
