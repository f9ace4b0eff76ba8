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


def test_calibration_file_corrects_node_biases(tmp_path):
    from calibration.files import Calibration, NodeCalibration, save_calibration
    from tests.fleet_fixtures import SQUARE, fleet_yaml

    bias = {10: 0.15, 11: -0.10, 12: 0.20, 13: 0.05}  # per node of robot b
    nodes = tuple(
        NodeCalibration(10 + k, (x, y, 0.0), (0.001,) * 3, bias[10 + k], 0.005, 100)
        for k, (x, y) in enumerate(SQUARE)
    )
    save_calibration(
        Calibration("b", nodes, "static", 0.01, 0.01, 400, "x.mcap", "0" * 64), tmp_path / "b.yaml"
    )
    text = fleet_yaml().replace("  - id: b\n", "  - id: b\n    calibration: b.yaml\n")
    (tmp_path / "fleet.yaml").write_text(text)
    from runtime.config import load_fleet_config

    config = load_fleet_config(tmp_path / "fleet.yaml")
    a, b = circle_path(120)
    chunks = linktrack_chunks(fleet_config(), a, b, np.random.default_rng(8), sigma_m=0.01)
    # Every range to or from a node of robot b reads long by that node's bias.
    from drivers.linktrack import decode_frame, encode_node_frame3

    biased = []
    for d, t, data in chunks:
        f = decode_frame(data)
        peers = [
            (
                p.id,
                p.range_m + bias.get(p.id, 0.0) + bias.get(f.id, 0.0),
                p.fp_rssi_db,
                p.rx_rssi_db,
            )
            for p in f.peers
        ]
        frame = encode_node_frame3(
            f.id, peers, local_time_ms=f.local_time_ms, system_time_ms=f.system_time_ms
        )
        biased.append((d, t, frame))

    def mean_error(session):
        errs = []
        for e in session.feed_all(biased):
            if e.stage == "ranging":
                k = round(e.t_ns / 20e6) - 1
                true = between(a[k], b[k])
                errs.append(np.hypot(e.x_m - true[0], e.y_m - true[1]) + abs(e.theta_rad - true[2]))
        return np.mean(errs)

    calibrated = Session(config)
    assert calibrated.calibrations and calibrated.pipeline.bias is not None
    assert mean_error(calibrated) < 0.3 * mean_error(Session(fleet_config()))


def test_block_path_equals_the_record_path_on_a_simulated_fleet():
    """LinkTrack bytes (one range block per frame) and the same frames' RangeSample records
    (fed as decoded measurements) give identical estimates, whatever the chunking."""
    from drivers.linktrack import NLinkReader
    from runtime.commands.bench_service import _time_ordered
    from sim.scenario import load_scenario
    from sim.session import simulate

    sim = simulate(load_scenario("paper_tc2").with_duration(3.0), seed=0)
    chunks = _time_ordered(sim)
    config = sim.fleet_config("/dev/null")
    ranging = {d.name for d in config.devices if d.driver == "linktrack"}
    assert ranging and len(ranging) < len(sim.devices)  # odometry ports too
    by_bytes = Session(config, seed=3)
    estimates = by_bytes.feed_all(chunks)
    by_records = Session(config, seed=3)
    readers = {name: NLinkReader() for name in ranging}
    records = []
    for device, t, data in chunks:
        if device in ranging:
            reader = readers[device]
            for frame in reader.feed(data, t):
                records += by_records.feed_measurements(device, reader.measurements(frame, t))
        else:
            records += by_records.feed(device, t, data)
    records += by_records.flush()
    assert estimates and estimates == records
    assert dict(by_bytes.batcher.counters) == dict(by_records.batcher.counters)
    halves = [(d, t, part) for d, t, data in chunks for part in (data[:7], data[7:]) if part]
    assert Session(config, seed=3).feed_all(halves) == estimates
    state = by_bytes.devices[sorted(ranging)[0]]
    assert state.measurements > 0 and state.node_id_seen == state.config.node_id


def test_flush_gives_up_the_odometry_frames_behind_a_false_start():
    """A MAVLink frame the decoder still holds behind a false start byte at the end of a
    replay reaches the batcher (flush had finished only the LinkTrack decoders)."""
    from drivers.mavlink_odometry import MavlinkOdometryEncoder

    config = fleet_config(extra="  - {name: ap, driver: mavlink, url: 'loop://ap', robot: a}\n")
    enc = MavlinkOdometryEncoder("odometry")
    f0, f1 = (enc.encode(0.1 * k, 0.1 * k, 0, 0) for k in range(2))
    false_start = bytes([0xFD, 0xFF, 0, 0, 0, 1, 1, 0x4B, 0x01, 0x00])  # claims 255 bytes
    session = Session(config)
    session.feed("ap", 100_000_000, f0)
    session.feed("ap", 120_000_000, false_start + f1)
    assert session.devices["ap"].measurements == 1
    session.flush()
    assert session.devices["ap"].measurements == 2
