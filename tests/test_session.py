"""The session: LinkTrack bytes through the real decoder, batcher and pipeline."""

import numpy as np

from runtime.geometry import between
from runtime.session import NodeIdMismatch, Session
from tests.fleet_fixtures import circle_path, fleet_config, linktrack_chunks


def test_bytes_to_estimates_track_truth():
    config = fleet_config()
    a, b = circle_path(150)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(1))
    session = Session(config)
    out = session.feed_all(chunks)
    window = [e for e in out if e.stage == "window"]
    assert len(window) >= 140
    errs = []
    for e in window:
        k = round(e.t_ns / 20e6) - 1
        true = between(a[k], b[k])
        errs.append(np.hypot(e.x_m - true[0], e.y_m - true[1]))
    assert np.mean(errs) < 0.1
    counters = session.decoder_counters()["uwb0"]
    assert counters["frames_node_frame3"] == 150 and counters["checksum_failures"] == 0


def test_replay_is_deterministic_and_chunking_invariant():
    config = fleet_config()
    a, b = circle_path(60)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(2))
    first = Session(config, seed=5).feed_all(chunks)
    # Split every chunk into single bytes with the same arrival time: same estimates.
    split = [(d, t, data[i : i + 1]) for d, t, data in chunks for i in range(len(data))]
    second = Session(config, seed=5).feed_all(split)
    assert first == second and first


def test_corrupt_bytes_are_counted_not_raised():
    config = fleet_config()
    a, b = circle_path(40)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    bad = []
    for d, t, data in chunks:
        if d == "uwb1" and rng.random() < 0.5:
            data = bytearray(data)
            data[rng.integers(len(data))] ^= 0x40
            data = bytes(data) + bytes(rng.integers(0, 256, 7, dtype=np.uint8))
        bad.append((d, t, data))
    session = Session(config)
    out = session.feed_all(bad)
    assert out
    c = session.decoder_counters()["uwb1"]
    assert (
        c["checksum_failures"] + c.get("length_mismatches", 0) + c.get("implausible_lengths", 0) > 0
    )


def test_node_id_mismatch_names_the_port():
    config = fleet_config()
    a, b = circle_path(3)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(5))
    wrong = [("uwb1" if d == "uwb0" else d, t, data) for d, t, data in chunks if d == "uwb0"]
    session = Session(config, strict_node_ids=True)
    try:
        session.feed_all(wrong)
    except NodeIdMismatch as exc:
        assert "uwb1" in str(exc) and "node id 0" in str(exc) and "says 1" in str(exc)
    else:
        raise AssertionError("mismatch not detected")
    lenient = Session(config)
    lenient.feed_all(wrong)
    assert lenient.counters["node_id_mismatch"] > 0
