"""The hub journal: a hub's inputs in the order it took them, replayed bit for bit."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from drivers.linktrack import NLinkReader
from drivers.recording import RecordingReader, RecordingWriter
from runtime.fleet.codec import encode_ranges
from runtime.fleet.hub import Hub
from runtime.fleet.journal import (
    JOURNAL_SOURCE,
    JOURNAL_TOPIC,
    HubJournal,
    journal_hub,
    replay_journal,
)
from runtime.outputs import CsvOutput
from tests import cli
from tests.fleet_fixtures import circle_path, fleet_config, linktrack_chunks

CONFIG = fleet_config(extra="estimator: {stages: [ranging, window, pf]}\n")


def payloads(epochs: int) -> list[tuple[str, int, bytes]]:
    """(publisher, read time, ranges payload) of every LinkTrack frame of ``epochs`` epochs."""
    a, b = circle_path(epochs)
    readers: dict[str, NLinkReader] = {}
    robot_of = {d.name: d.robot for d in CONFIG.devices}
    out = []
    for device, t, data in linktrack_chunks(CONFIG, a, b, np.random.default_rng(3)):
        reader = readers.setdefault(device, NLinkReader())
        for frame in reader.feed(data, t):
            samples = reader.measurements(frame, t)
            out.append((robot_of[device], t, encode_ranges(device, samples)))
    return out


def run_live_hub(journal: HubJournal | None) -> list:
    """A hub fed as a network delivers: robot b's messages 0-150 ms late (some after the hub
    closed their epoch), the hub's clock advancing every 10 ms in between."""
    hub = Hub(CONFIG, seed=5, latency_s=0.05, journal=journal)
    rng = np.random.default_rng(7)
    arrivals = sorted(
        (t + (int(rng.integers(0, 150_000_000)) if pub == "b" else 1_000_000), pub, p)
        for pub, t, p in payloads(400)
    )
    out = []
    clock = arrivals[0][0]
    for received_ns, publisher, payload in arrivals:
        while clock + 10_000_000 < received_ns:
            clock += 10_000_000
            out += hub.advance(clock)
        out += hub.receive(publisher, "ranges", payload, received_ns)
    out += hub.flush(clock + 1_000_000_000)
    assert hub.session.batcher.counters["ranges_deferred"] > 0  # the arrival order matters
    return out


def test_a_journal_replays_to_the_hubs_estimates_bit_for_bit(tmp_path: Path) -> None:
    path = tmp_path / "hub.mcap"
    journal = HubJournal(path, CONFIG, seed=5, latency_s=0.05, device_timeout_s=1.0,
                         chunk_bytes=16_000)  # fmt: skip
    live = run_live_hub(journal)
    journal.close()
    assert len(live) > 1000
    reader = RecordingReader(path)
    assert reader.metadata["source"] == JOURNAL_SOURCE
    replayed = [e for batch in replay_journal(reader, journal_hub(reader, CONFIG)) for e in batch]
    assert replayed == live
    # relpose replay of the journal writes the CSV the hub's estimates give
    expected = tmp_path / "expected.csv"
    out = CsvOutput(expected, truncate=True)
    out.write(live)
    out.close()
    got = tmp_path / "got.csv"
    proc = cli.relpose("replay", str(path), "--out", str(got), "--all-stages", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert got.read_text() == expected.read_text()
    # a journal cut by a crash replays to a prefix of them
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(path, cut)
    with cut.open("r+b") as f:
        f.truncate(path.stat().st_size // 2)
    proc = cli.relpose("replay", str(cut), "--out", str(tmp_path / "cut.csv"), "--all-stages",
                       "--no-progress")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = (tmp_path / "cut.csv").read_text().splitlines()
    assert 100 < len(lines) < len(expected.read_text().splitlines())
    assert lines == expected.read_text().splitlines()[: len(lines)]


def test_a_gap_in_a_journal_is_an_error_naming_the_entry(tmp_path: Path) -> None:
    path = tmp_path / "gap.mcap"
    meta = {"source": JOURNAL_SOURCE, "time_base": "realtime", "hub_seed": "0",
            "hub_latency_s": "0.1", "hub_device_timeout_s": "1.0"}  # fmt: skip
    with RecordingWriter(path, config_yaml=CONFIG.to_yaml(), metadata=meta) as w:
        for seq, t in ((0, 10), (1, 20), (3, 40)):  # entry 2 lost
            w.write_json(JOURNAL_TOPIC, t, {"seq": seq, "call": "advance", "t_ns": t})
    proc = cli.relpose("replay", str(path), "--out", str(tmp_path / "x.csv"), "--no-progress")
    assert proc.returncode == 2 and "seq 3, expected 2 (lost data)" in proc.stderr, proc.stderr
