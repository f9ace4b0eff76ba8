import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.records import OdometrySample, RangeSample
from runtime.batching import EpochBatcher
from runtime.geometry import compose

MS = 1_000_000


def rng_sample(local, peer, r, t_ns):
    return RangeSample(local, peer, r, -80.0, -78.0, None, None, t_ns)


def odo(t_ns, pose, disc=False, cov=None):
    return OdometrySample(t_ns * 1e-9, *pose, 0.0, 0.0, 0.0, cov, disc, t_ns)


def run(batcher, events):
    epochs = []
    for kind, *args in events:
        epochs += batcher.add_range(*args) if kind == "r" else batcher.add_odometry(*args)
    return epochs + batcher.flush()


def test_ranges_grouped_by_pair_and_direction():
    b = EpochBatcher({0: "a", 1: "a", 10: "b", 20: "c"}, period_ns=20 * MS, latency_ns=0)
    epochs = run(
        b,
        [
            ("r", rng_sample(0, 10, 1.0, 1 * MS)),
            ("r", rng_sample(10, 1, 1.1, 2 * MS)),  # measured by b's node
            ("r", rng_sample(20, 0, 3.0, 3 * MS)),
            ("r", rng_sample(0, 1, 0.3, 4 * MS)),  # intra-robot: dropped, counted
            ("r", rng_sample(0, 99, 0.3, 5 * MS)),  # unknown node
            ("r", rng_sample(0, 10, 1.2, 25 * MS)),  # next epoch
        ],
    )
    assert [e.t_ns for e in epochs] == [20 * MS, 40 * MS]
    ab = epochs[0].ranges[("a", "b")]
    np.testing.assert_array_equal(ab.node_a, [0, 1])
    np.testing.assert_array_equal(ab.node_b, [10, 10])
    np.testing.assert_array_equal(ab.measured_by_a, [True, False])
    ac = epochs[0].ranges[("a", "c")]
    np.testing.assert_array_equal(ac.node_a, [0])
    assert not ac.measured_by_a[0]
    assert list(epochs[1].ranges) == [("a", "b")]
    assert b.counters["ranges_intra_robot"] == 1
    assert b.counters["ranges_unknown_node"] == 1


def test_late_ranges_are_dropped_and_counted():
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=0, early_close=False)
    out = b.add_range(rng_sample(0, 10, 1.0, 1 * MS))
    out += b.add_range(rng_sample(0, 10, 1.0, 45 * MS))  # emits epochs ending 20 and 40 ms
    assert [e.t_ns for e in out] == [20 * MS, 40 * MS]
    assert b.add_range(rng_sample(0, 10, 1.0, 10 * MS)) == []
    assert b.counters["late_ranges"] == 1


def test_latency_holds_epoch_for_out_of_order_data():
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=30 * MS, early_close=False)
    assert b.add_range(rng_sample(0, 10, 1.0, 1 * MS)) == []
    assert b.add_range(rng_sample(0, 10, 2.0, 30 * MS)) == []
    assert b.add_range(rng_sample(0, 10, 3.0, 15 * MS)) == []  # out of order, still in time
    out = b.add_range(rng_sample(0, 10, 4.0, 51 * MS))
    assert len(out) == 1
    np.testing.assert_array_equal(out[0].ranges[("a", "b")].range_m, [1.0, 3.0])


def test_odometry_increments_compose_to_motion_and_interpolate():
    # Robot drives a circle arc; samples at 50 ms, epochs every 20 ms.
    b = EpochBatcher({}, ["a"], period_ns=20 * MS, latency_ns=0)
    poses = [np.array([np.sin(0.1 * k), 1 - np.cos(0.1 * k), 0.1 * k]) for k in range(21)]
    events = [("o", "a", odo(50 * MS * k, p)) for k, p in enumerate(poses)]
    epochs = run(b, events)
    total = np.zeros(3)
    for e in epochs:
        inc = e.odometry["a"]
        if inc is not None:
            total = compose(total, inc.delta)
    np.testing.assert_allclose(total, poses[-1], atol=1e-9)
    # An epoch ending between samples carries an interpolated increment (0.4 of a sample).
    first = next(e.odometry["a"] for e in epochs if e.odometry["a"].duration_s > 0)
    assert abs(first.delta[2] - 0.04) < 1e-9


def test_no_increment_spans_a_discontinuity():
    b = EpochBatcher({}, ["a"], period_ns=100 * MS, latency_ns=0)
    events = [
        ("o", "a", odo(0, (0, 0, 0))),
        ("o", "a", odo(40 * MS, (0.4, 0, 0))),
        ("o", "a", odo(60 * MS, (50.0, 7.0, 0.0), disc=True)),  # reset
        ("o", "a", odo(90 * MS, (50.3, 7.0, 0.0))),
        ("o", "a", odo(250 * MS, (51.0, 7.0, 0.0))),
    ]
    epochs = run(b, events)
    # The first sample lies on the grid: the epoch ending at 0 holds it (a zero increment).
    assert epochs[0].t_ns == 0 and epochs[0].odometry["a"].duration_s == 0.0
    inc = epochs[1].odometry["a"]
    assert inc.discontinuity
    # Only the motion after the reset sample: 0.3 m, then 10 of the 160 ms towards 51.0.
    np.testing.assert_allclose(inc.delta, [0.3 + 0.7 * 10 / 160, 0, 0], atol=1e-9)
    assert not epochs[2].odometry["a"].discontinuity


def test_break_after_epoch_end_is_not_interpolated_towards():
    b = EpochBatcher({}, ["a"], period_ns=100 * MS, latency_ns=0)
    events = [
        ("o", "a", odo(0, (0, 0, 0))),
        ("o", "a", odo(80 * MS, (0.8, 0, 0))),
        ("o", "a", odo(120 * MS, (90.0, 0, 0), disc=True)),
        ("o", "a", odo(300 * MS, (90.5, 0, 0))),
    ]
    epochs = run(b, events)[1:]  # [0]: the epoch ending at 0, at the first sample
    np.testing.assert_allclose(epochs[0].odometry["a"].delta, [0.8, 0, 0], atol=1e-12)
    assert epochs[1].odometry["a"].discontinuity


def test_memory_stays_bounded():
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=0)
    for k in range(5000):
        b.add_range(rng_sample(0, 10, 1.0, k * 10 * MS))
        b.add_odometry("a", odo(k * 10 * MS + 5 * MS, (0.001 * k, 0, 0)))
    assert len(b._ranges) < 10
    assert len(b._odometry["a"].times_ns) < 10


def test_epoch_closes_early_once_every_active_node_reported():
    b = EpochBatcher({0: "a", 1: "a", 10: "b"}, period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for k in range(3):
        for node, peer, dt in ((0, 10, 5), (1, 10, 6), (10, 0, 15)):
            out += b.add_range(rng_sample(node, peer, 1.0, (k * 20 + dt) * MS))
    # Epoch 0 waits for the latency bound (no active set known yet); it teaches the set
    # {0, 1, 10}, and epochs 1 and 2 then close as soon as their last node has reported.
    assert [e.t_ns for e in out] == [20 * MS, 40 * MS, 60 * MS]
    out += b.add_range(rng_sample(0, 10, 1.0, 65 * MS))
    out += b.add_range(rng_sample(1, 10, 1.0, 66 * MS))
    assert len(out) == 3  # node 10 has not reported in this epoch yet
    out += b.add_range(rng_sample(10, 1, 1.0, 75 * MS))
    assert len(out) == 4 and out[-1].t_ns == 80 * MS
    assert b.counters["late_ranges"] == 0


def test_an_epoch_longer_than_the_frame_interval_waits_for_all_its_frames():
    # 50 Hz frames, 10 Hz epochs: each node sends five frames per epoch; the epoch closes
    # after the fifth (the next one is due after its end), and nothing is late.
    b = EpochBatcher({0: "a", 1: "a", 10: "b"}, period_ns=100 * MS, latency_ns=200 * MS)
    out = []
    for k in range(50):
        for node, peer, dt in ((0, 10, 3), (1, 10, 4), (10, 0, 13)):
            out += b.add_range(rng_sample(node, peer, 1.0, (k * 20 + dt) * MS))
    # the last epoch closed as soon as its last fifth frame came, not at the latency bound
    assert [e.t_ns // MS for e in out] == list(range(100, 1100, 100))
    assert all(e.ranges[("a", "b")].range_m.size == 15 for e in out)
    assert b.counters["late_ranges"] == 0 and b.counters["ranges_deferred"] == 0


def test_a_frame_in_an_epoch_closed_early_is_deferred_not_dropped():
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for k in range(4):
        out += b.add_range(rng_sample(0, 10, 1.0, (k * 20 + 5) * MS))
        out += b.add_range(rng_sample(10, 0, 1.0, (k * 20 + 6) * MS))
    assert [e.t_ns // MS for e in out] == [20, 40, 60, 80]  # each closed early at its 2nd frame
    # Two frames of node 10 read at once, stamped alike: the first closes the epoch early,
    # the second is not late (the epoch's latency bound is far) and goes into the next one.
    out += b.add_range(rng_sample(0, 10, 1.0, 85 * MS))
    out += b.add_range(rng_sample(10, 0, 1.0, 96 * MS))
    out += b.add_range(rng_sample(10, 0, 2.0, 96 * MS))
    assert out[-1].t_ns // MS == 100 and list(out[-1].ranges[("a", "b")].range_m) == [1.0, 1.0]
    assert b.counters["ranges_deferred"] == 1 and b.counters["late_ranges"] == 0
    out += b.add_range(rng_sample(0, 10, 1.0, 105 * MS))
    out += b.add_range(rng_sample(10, 0, 1.0, 116 * MS))
    assert out[-1].t_ns // MS == 120 and sorted(out[-1].ranges[("a", "b")].range_m) == [1, 1, 2]
    # An epoch closed by the latency bound takes nothing more: a frame for it is late.
    out += b.add_range(rng_sample(0, 10, 1.0, 125 * MS))
    out += b.add_range(rng_sample(0, 10, 1.0, 175 * MS))  # 140 closes on the bound
    out += b.add_range(rng_sample(10, 0, 1.0, 136 * MS))
    assert b.counters["late_ranges"] == 1 and b.counters["ranges_deferred"] == 1


def test_silent_node_drops_out_of_the_active_set():
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=60 * MS, active_epochs=2)
    out = []
    for k in range(4):
        out += b.add_range(rng_sample(0, 10, 1.0, (k * 20 + 1) * MS))
        out += b.add_range(rng_sample(10, 0, 1.0, (k * 20 + 2) * MS))
    # Node 10 is unplugged: after two silent periods epochs close on node 0 alone, well
    # before the 60 ms latency bound.
    for k in range(4, 12):
        out += b.add_range(rng_sample(0, 10, 1.0, (k * 20 + 1) * MS))
    assert [e.t_ns // MS for e in out] == list(range(20, 260, 20))
    assert b.counters["late_ranges"] == 0


def test_node_whose_frame_slips_past_the_boundary_does_not_hold_the_epoch():
    # Node 10's frames sit near the epoch boundary; its frame for the epoch ending at 100 ms
    # arrives at 101 ms. That epoch then closes at once (node 10 cannot send anything older
    # any more) instead of waiting 30 ms for the latency bound; the frame goes to the next.
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for k in range(4):
        out += b.add_range(rng_sample(0, 10, 1.0, (k * 20 + 5) * MS))
        out += b.add_range(rng_sample(10, 0, 1.0, (k * 20 + 19) * MS))
    assert [e.t_ns // MS for e in out] == [20, 40, 60, 80]
    out += b.add_range(rng_sample(0, 10, 1.0, 85 * MS))
    assert len(out) == 4  # node 10 may still report in this epoch
    out += b.add_range(rng_sample(10, 0, 1.0, 101 * MS))
    assert [e.t_ns // MS for e in out] == [20, 40, 60, 80, 100]
    assert out[-1].ranges[("a", "b")].range_m.size == 1
    out += b.add_range(rng_sample(0, 10, 1.0, 105 * MS))
    out += b.flush()
    assert out[-1].t_ns // MS == 120 and out[-1].ranges[("a", "b")].range_m.size == 2
    assert b.counters["late_ranges"] == 0


def test_range_and_odometry_at_the_same_instant_share_an_epoch():
    # MURP-like 1 Hz data: every record of a window stamped on the whole second.
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=1000 * MS, latency_ns=0)
    events = []
    for k in range(4):
        events.append(("o", "a", odo(k * 1000 * MS, (0.5 * k, 0.0, 0.0))))
        events.append(("r", rng_sample(0, 10, 2.0 + k, k * 1000 * MS)))
        events.append(("r", rng_sample(10, 0, 2.0 + k, k * 1000 * MS)))
    epochs = run(b, events)
    assert [e.t_ns for e in epochs[:4]] == [0, 1000 * MS, 2000 * MS, 3000 * MS]
    for k, e in enumerate(epochs[:4]):
        # the ranges of second k with the odometry up to second k, not one period ahead
        np.testing.assert_array_equal(e.ranges[("a", "b")].range_m, [2.0 + k, 2.0 + k])
        assert e.odometry["a"].duration_s == (0.0 if k == 0 else 1.0)


# -- block path against the record path and a per-sample reference --------------------------

NODES = {0: "a", 1: "a", 10: "b", 11: "b", 20: "c"}  # 99 and 7 are unknown
frame_st = st.tuples(
    st.sampled_from([0, 1, 10, 11, 20, 99]),  # measuring node
    st.integers(0, 400),  # arrival, ms
    st.lists(
        st.tuples(st.sampled_from([0, 1, 10, 11, 20, 7]), st.integers(-50_000, 50_000)),
        max_size=6,
    ),
)


def samples_of(frame) -> list[RangeSample]:
    node, t_ms, peers = frame
    return [rng_sample(node, peer, r_mm / 1000, t_ms * MS) for peer, r_mm in peers]


def exact(epochs) -> list:
    """Every array of every epoch with its dtype and bytes."""
    out = []
    for e in epochs:
        pairs = []
        for pair, rb in e.ranges.items():
            arrays = (rb.node_a, rb.node_b, rb.range_m, rb.measured_by_a, rb.host_time_ns)
            pairs.append((pair, [(a.dtype.str, a.tobytes()) for a in arrays]))
        out.append((e.index, e.t_ns, pairs))
    return out


def reference_grouping(samples: list[RangeSample]) -> dict:
    """The straightforward per-sample grouping (the batcher before range blocks)."""
    rows: dict = {}
    for s in sorted(samples, key=lambda s: s.host_time_ns):
        ra, rb = NODES.get(s.local_node_id), NODES.get(s.peer_node_id)
        if ra is None or rb is None or ra == rb:
            continue
        if ra < rb:
            row = (s.local_node_id, s.peer_node_id, s.range_m, True, s.host_time_ns)
            rows.setdefault((ra, rb), []).append(row)
        else:
            row = (s.peer_node_id, s.local_node_id, s.range_m, False, s.host_time_ns)
            rows.setdefault((rb, ra), []).append(row)
    return {pair: [list(c) for c in zip(*r, strict=True)] for pair, r in sorted(rows.items())}


@settings(max_examples=150, deadline=None)
@given(frames=st.lists(frame_st, max_size=40), latency_ms=st.sampled_from([0, 10, 30]))
def test_blocks_and_records_give_identical_epochs_and_counters(frames, latency_ms) -> None:
    kw = dict(period_ns=20 * MS, latency_ns=latency_ms * MS)
    blocks, records = EpochBatcher(NODES, **kw), EpochBatcher(NODES, **kw)
    out_blocks, out_records = [], []
    for frame in frames:
        samples = samples_of(frame)
        peers = np.array([s.peer_node_id for s in samples], dtype=np.uint32)
        ranges = np.array([s.range_m for s in samples])
        out_blocks += blocks.add_range_block(frame[0], peers, ranges, frame[1] * MS)
        out_records += records.add_ranges(samples)
    out_blocks += blocks.flush()
    out_records += records.flush()
    assert exact(out_blocks) == exact(out_records)
    assert list(blocks.counters.items()) == list(records.counters.items())  # order too


@settings(max_examples=150, deadline=None)
@given(frames=st.lists(frame_st, max_size=40), split=st.integers(1, 5))
def test_epoch_ranges_equal_the_per_sample_reference(frames, split) -> None:
    # Times in order and no early close: nothing is late and epoch k holds (t_k - P, t_k].
    frames = sorted(frames, key=lambda f: f[1])
    b = EpochBatcher(NODES, period_ns=20 * MS, latency_ns=0, early_close=False)
    epochs = []
    for k in range(0, len(frames), split):  # several frames in one add_ranges call too
        epochs += b.add_ranges([s for f in frames[k : k + split] for s in samples_of(f)])
    epochs += b.flush()
    every = [s for f in frames for s in samples_of(f)]
    for e in epochs:
        inside = [s for s in every if e.t_ns - 20 * MS < s.host_time_ns <= e.t_ns]
        got = {
            pair: [
                rb.node_a.tolist(),
                rb.node_b.tolist(),
                rb.range_m.tolist(),
                rb.measured_by_a.tolist(),
                rb.host_time_ns.tolist(),
            ]
            for pair, rb in e.ranges.items()
        }
        assert list(got.items()) == list(reference_grouping(inside).items())  # pair order too
    kept = sum(e.ranges[p].range_m.size for e in epochs for p in e.ranges)
    c = b.counters
    assert kept + c["ranges_unknown_node"] + c["ranges_intra_robot"] == len(every)
    assert c["late_ranges"] == 0
    unknown = [s for s in every if s.local_node_id not in NODES or s.peer_node_id not in NODES]
    assert c["ranges_unknown_node"] == len(unknown)


def test_late_block_is_counted_per_range():
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=0, early_close=False)
    b.add_range_block(0, np.array([10]), np.array([1.0]), 1 * MS)
    assert len(b.add_range_block(0, np.array([10]), np.array([1.0]), 45 * MS)) == 2
    assert b.add_range_block(10, np.array([0, 0, 0]), np.array([1.0, 2.0, 3.0]), 10 * MS) == []
    assert b.counters["late_ranges"] == 3 and b.counters["ranges"] == 2
    assert b.add_range_block(10, np.array([], dtype=np.int64), np.array([]), 50 * MS) == []


def _frames(b, start_ms, count, out):
    """50 Hz frames of nodes 0 and 10 from ``start_ms``."""
    for k in range(count):
        out += b.add_range(rng_sample(0, 10, 1.0, (start_ms + k * 20 + 5) * MS))
        out += b.add_range(rng_sample(10, 0, 1.0, (start_ms + k * 20 + 6) * MS))


def test_a_lone_record_far_ahead_is_a_clock_glitch():
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    _frames(b, 0, 50, out)
    out += b.add_range(rng_sample(0, 10, 1.0, 600_000 * MS))  # 10 min ahead: a glitch
    out += b.add_range(rng_sample(10, 0, 1.0, 600_000 * MS))  # the same read: no confirmation
    _frames(b, 1000, 50, out)
    out += b.flush()
    assert b.counters["records_far_ahead"] == 2
    assert b.counters["late_ranges"] == 0 and b.counters["time_jumps"] == 0
    assert [e.t_ns // MS for e in out] == list(range(20, 2020, 20))


def test_a_real_clock_jump_is_followed_without_its_empty_epochs():
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    _frames(b, 0, 50, out)
    _frames(b, 3_600_000, 50, out)  # an hour later, and on from there
    out += b.flush()
    assert b.counters["records_far_ahead"] == 0  # the first record after the jump is kept
    assert b.counters["time_jumps"] == 1
    assert b.counters["epochs_skipped"] == 179_950  # the hour of empty 20 ms epochs
    assert len(out) == 100
    assert all(("a", "b") in e.ranges for e in out)
    assert out[50].t_ns // MS == 3_600_020
    assert sum(len(e.ranges[("a", "b")].range_m) for e in out) == 200  # every range


def test_a_lone_odometry_sample_far_ahead_is_a_clock_glitch():
    """One odometry stamp a day ahead (a clock step of the odometry's source) moves no time:
    the ranges after it are not late, and the odometry goes on from its true samples."""
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for k in range(20):
        if k == 10:
            out += b.add_odometry("a", odo(86_400_000 * MS, (100.0, 0.0, 0.0)))  # a day ahead
        out += b.add_odometry("a", odo(k * 20 * MS, (0.01 * k, 0.0, 0.0)))
        _frames(b, k * 20, 1, out)
    out += b.flush()
    assert b.counters["records_far_ahead"] == 1 and b.counters["time_jumps"] == 0
    assert b.counters["late_ranges"] == 0 and b.counters["epochs_skipped"] == 0
    assert [e.t_ns // MS for e in out] == list(range(0, 420, 20))
    moved = sum(e.odometry["a"].delta[0] for e in out if e.odometry["a"] is not None)
    assert moved == pytest.approx(0.19)  # the glitch's 100 m never entered


def test_the_odometry_break_after_a_long_silence_is_kept():
    # every device silent for 15 s (unplugged), then the odometry's first sample, flagged as a
    # break by the driver: it is not taken for a clock glitch, and no increment spans the gap
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for k in range(10):
        out += b.add_odometry("a", odo(k * 20 * MS, (0.01 * k, 0.0, 0.0)))
    _frames(b, 0, 10, out)
    out += b.add_odometry("a", odo(15_200 * MS, (5.0, 0.0, 0.0), disc=True))
    out += b.add_odometry("a", odo(15_220 * MS, (5.01, 0.0, 0.0)))
    _frames(b, 15_200, 10, out)
    out += b.flush()
    assert b.counters["records_far_ahead"] == 0  # the odometry moved time on: no frame lost
    increments = [e.odometry["a"] for e in out if e.odometry.get("a") is not None]
    assert any(inc.discontinuity for inc in increments)
    assert all(abs(inc.delta[0]) < 0.1 for inc in increments)  # none spans the 5 m jump


def test_no_increment_bridges_a_silence_of_every_device_that_is_skipped():
    # every device silent for 20 s (a USB hub reset) and the odometry's next sample not
    # flagged: the skipped stretch is a silence like any other, so the chain restarts at the
    # first sample after it instead of one increment carrying the gap's 4.5 m
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for k in range(50):
        out += b.add_odometry("a", odo(k * 20 * MS, (0.01 * k, 0.0, 0.0)))
        _frames(b, k * 20, 1, out)
    t2 = 49 * 20 + 20_000
    for k in range(10):
        out += b.add_odometry("a", odo((t2 + 20 * k) * MS, (5.0 + 0.01 * k, 0.0, 0.0)))
        _frames(b, t2 + 20 * k, 1, out)
    out += b.flush()
    assert b.counters["epochs_skipped"] > 900 and b.counters["odometry_stale"] == 1
    after = [e.odometry["a"] for e in out if e.t_ns > t2 * MS - 20 * MS]
    after = [inc for inc in after if inc is not None]
    assert any(inc.discontinuity for inc in after)
    assert all(abs(inc.delta[0]) < 0.1 for inc in after)  # none spans the 4.5 m of the gap
    assert sum(inc.delta[0] for inc in after) == pytest.approx(0.09)


def test_odometry_through_a_silence_of_the_nodes_keeps_its_epochs():
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    _frames(b, 0, 10, out)
    for k in range(1, 301):  # 30 s of 10 Hz odometry, no ranges
        out += b.add_odometry("a", odo(200 * MS + k * 100 * MS, (0.01 * k, 0.0, 0.0)))
    _frames(b, 30_200, 10, out)
    out += b.flush()
    assert b.counters["epochs_skipped"] == 0
    assert [e.t_ns for e in out] == [20 * MS * (k + 1) for k in range(len(out))]


def test_odometry_samples_of_one_read_are_all_kept_with_their_reset():
    """A loaded host or a slow UART hands two 50 Hz odometry messages over in one read: both
    carry the read's stamp. Each is kept, in order, and a reset in the second still breaks
    the chain (it had been dropped as out of order, and one 20 ms increment spanned it)."""
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for k in range(0, 40, 2):
        read_ns = (k + 1) * 20 * MS + 2 * MS
        origin = 21 if k > 20 else 0  # the second sample of read k = 20 restarts at 0
        first, second = (0.01 * (k - origin), 0.0, 0.0), (0.01 * (k + 1 - origin), 0.0, 0.0)
        reset = k == 20
        if reset:
            second = (0.0, 0.0, 0.0)
        out += b.add_odometry("a", odo(read_ns, first))
        out += b.add_odometry("a", odo(read_ns, second, disc=reset))
        _frames(b, k * 20, 2, out)
    out += b.flush()
    assert b.counters["odometry"] == 40 and b.counters["odometry_out_of_order"] == 0
    increments = [e.odometry["a"] for e in out if e.odometry.get("a") is not None]
    assert sum(inc.discontinuity for inc in increments) == 1
    assert all(abs(inc.delta[0]) < 0.05 for inc in increments)  # none spans the reset


def test_a_silent_odometry_source_gives_no_increments_then_a_new_chain():
    """Robot a's 20 Hz odometry stops for 2 s while the nodes go on: past the timeout (0.5 s)
    the epochs carry no increment for a (None, counted once), not zero-length ones that would
    say it stands still; its next sample starts a new chain, so no increment spans the gap.
    Before the timeout an epoch between samples still gets the short increment."""
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for t in range(0, 4000, 20):
        k = t // 50
        if t % 50 < 20 and not 1000 <= t < 3000:  # one sample per 50 ms outside the silence
            out += b.add_odometry("a", odo(50 * MS * k, (0.05 * k, 0.0, 0.0)))
        _frames(b, t, 1, out)
    out += b.flush()
    incs = {e.t_ns // MS: e.odometry["a"] for e in out}
    assert b.counters["odometry_stale"] == 1
    silent = [t for t, inc in incs.items() if inc is None]
    assert silent and min(silent) > 950 + 500 and max(silent) <= 3000
    assert all(incs[t] is not None for t in range(20, 1440, 20))  # within the timeout
    after = [incs[t] for t in sorted(incs) if t > 3000]
    assert after[0].discontinuity or after[1].discontinuity
    assert all(abs(inc.delta[0]) < 0.1 for inc in after)  # none spans the 2 s of motion


def test_a_source_back_for_one_sample_after_a_long_silence_is_silent_again_soon():
    """The gap before a sample after a silence is not the source's sample interval: it had
    lifted the silence limit to 5 gaps, so a source that died again (8 s silence, one sample)
    gave 40 s of zero increments, "standing still", instead of none."""
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=40 * MS)
    t = 0
    for _ in range(50):  # 20 Hz
        b.add_odometry("a", odo(t, (1e-9 * t, 0.0, 0.0)))
        t += 50 * MS
    t += 8000 * MS
    b.add_odometry("a", odo(t, (1e-9 * t, 0.0, 0.0)))  # one sample, then dead again
    out = []
    for k in range(1, 500):  # the service's clock, 10 s without data
        out += b.advance_to(t + k * 20 * MS)
    given = [e.t_ns - t for e in out if e.odometry["a"] is not None]
    assert given and max(given) <= 600 * MS  # silent well before 5 × 8 s
    assert b.counters["odometry_stale"] == 2


def test_a_device_in_a_reconnect_loop_is_not_taken_for_a_slow_source():
    """One sample every 8 s after a 20 Hz source died: two equal gaps, but past the 2 s a
    slow source may have, so not its rate (a review of the steady-gap rule: it had lifted
    the limit to 40 s, and the robot stood still in zero increments between samples)."""
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=40 * MS)
    t = 0
    for _ in range(50):  # 20 Hz
        b.add_odometry("a", odo(t, (1e-9 * t, 0.0, 0.0)))
        t += 50 * MS
    out = []
    for _ in range(3):  # a sample every 8 s
        t += 8000 * MS
        out += b.add_odometry("a", odo(t, (1e-9 * t, 0.0, 0.0)))
    for k in range(1, 500):  # the service's clock, 10 s without data
        out += b.advance_to(t + k * 20 * MS)
    given = [e.t_ns - t for e in out if e.t_ns > t and e.odometry["a"] is not None]
    assert given and max(given) <= 600 * MS  # silent again well before 5 × 8 s


def test_a_silence_of_every_device_is_batched_alike_live_and_in_a_replay():
    """A 3 s silence of every device (the robot moved 3 m meanwhile): live, the clock closes
    the epochs inside it before the next sample comes; in a replay that sample is in first.
    Both give no increment inside the silence and one break after it (a replay had spread
    the 3 m over the silence's epochs, unflagged)."""

    def run(live: bool):
        b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=40 * MS)
        out, t = [], 0
        for _ in range(40):
            out += b.add_odometry("a", odo(t, (0.0, 0.0, 0.0)))
            t += 50 * MS
        last = t - 50 * MS
        if live:
            for k in range(1, 150):
                out += b.advance_to(last + k * 20 * MS)
        t = last + 3000 * MS
        for k in range(20):
            out += b.add_odometry("a", odo(t + k * 50 * MS, (3.0, 0.0, 0.0)))
        out += b.flush()
        gap = [e.odometry["a"] for e in out if last + 1000 * MS < e.t_ns <= t]
        incs = [e.odometry["a"] for e in out if e.odometry["a"] is not None]
        breaks = sum(1 for inc in incs if inc.discontinuity)
        moved = sum(inc.delta[0] for inc in incs)
        return [inc is None for inc in gap], breaks, moved, dict(b.counters)

    replay, live = run(False), run(True)
    assert replay == live
    gap_none, breaks, moved, counters = replay
    assert all(gap_none) and breaks == 1 and moved == pytest.approx(0.0)
    assert counters["odometry_stale"] == 1


@pytest.mark.parametrize("dropped", ["non-finite", "out of order"])
def test_a_dropped_sample_keeps_the_reset_it_announced(dropped):
    """An EKF reset (5 m back to 0) whose flagged sample is dropped (a NaN heading, or
    stamped out of order): the chain still restarts at the next sample kept, instead of an
    unflagged 5 m increment bridging the reset."""
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=40 * MS)
    out, t = [], 0
    for _ in range(20):
        out += b.add_odometry("a", odo(t, (5.0, 0.0, 0.0)))
        t += 20 * MS
    if dropped == "non-finite":
        out += b.add_odometry("a", odo(t, (0.0, 0.0, float("nan")), disc=True))
    else:
        out += b.add_odometry("a", odo(t - 30 * MS, (0.0, 0.0, 0.0), disc=True))
    t += 20 * MS
    for _ in range(20):
        out += b.add_odometry("a", odo(t, (0.0, 0.0, 0.0)))
        t += 20 * MS
    out += b.flush()
    incs = [e.odometry["a"] for e in out if e.odometry["a"] is not None]
    assert all(abs(inc.delta[0]) < 1e-9 for inc in incs)
    assert sum(inc.discontinuity for inc in incs) == 1


def test_a_range_at_the_end_of_an_emitted_epoch_is_late():
    # Epoch k holds (t_k − period, t_k]: a range stamped exactly t_k belongs to epoch k, so
    # once that epoch is out it is late, not taken into epoch k + 1.
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=0, early_close=False)
    out = b.add_range(rng_sample(0, 10, 1.0, 1 * MS))
    out += b.add_range(rng_sample(0, 10, 2.0, 45 * MS))
    assert [e.t_ns for e in out] == [20 * MS, 40 * MS]
    assert b.add_range(rng_sample(0, 10, 3.0, 40 * MS)) == []
    assert b.counters["late_ranges"] == 1
    (last,) = b.flush()
    assert last.t_ns == 60 * MS and list(last.ranges[("a", "b")].range_m) == [2.0]


def test_odometry_heading_is_interpolated_across_the_wrap():
    # θ from π − 0.1 to −π + 0.1 in 100 ms is a 0.2 rad turn: each 20 ms epoch turns 0.04
    b = EpochBatcher({}, ["a"], period_ns=20 * MS, latency_ns=0)
    epochs = run(
        b,
        [
            ("o", "a", odo(0, (0.0, 0.0, np.pi - 0.1))),
            ("o", "a", odo(100 * MS, (0.0, 0.0, -np.pi + 0.1))),
        ],
    )
    turns = [e.odometry["a"].delta[2] for e in epochs if e.odometry["a"].duration_s > 0]
    np.testing.assert_allclose(turns, [0.04] * 5, atol=1e-9)


def test_increment_covariance_is_the_samples_pro_rata_by_time():
    # 10 Hz samples, each with covariance C for its 100 ms: a 20 ms epoch inside one
    # interval carries C/5, and the increments' covariances add up to the samples'.
    c = np.diag([1e-4, 2e-4, 5e-5])
    b = EpochBatcher({}, ["a"], period_ns=20 * MS, latency_ns=0)
    events = [("o", "a", odo(100 * MS * k, (0.01 * k, 0.0, 0.0), cov=c)) for k in range(5)]
    incs = [e.odometry["a"] for e in run(b, events) if e.odometry["a"].duration_s > 0]
    assert len(incs) == 20
    for inc in incs:
        np.testing.assert_allclose(inc.covariance, c / 5, rtol=1e-9)
    np.testing.assert_allclose(sum(inc.covariance for inc in incs), 4 * c, rtol=1e-9)


def _odometry_every(interval_ms, until_ms, gap_ms=(0, 0)):
    """Robot a's odometry (1 m/s along x) every ``interval_ms`` but none strictly inside
    ``gap_ms``, with 50 Hz ranges, up to ``until_ms``: the batcher and its epochs."""
    b = EpochBatcher({0: "a", 10: "b"}, ["a"], period_ns=20 * MS, latency_ns=30 * MS)
    out = []
    for t in range(0, until_ms, 20):
        if t % interval_ms == 0 and not gap_ms[0] < t < gap_ms[1]:
            out += b.add_odometry("a", odo(t * MS, (1e-3 * t, 0.0, 0.0)))
        _frames(b, t, 1, out)
    return b, out + b.flush()


def test_a_gap_within_five_sample_intervals_is_no_silence():
    # The silence limit is at least 5 of the source's own sample intervals: a 5 Hz source
    # missing two samples (a 600 ms gap, past the 500 ms timeout) has not gone silent.
    b, out = _odometry_every(200, 3000, gap_ms=(1000, 1600))
    incs = [e.odometry["a"] for e in out if 0 < e.t_ns <= 2800 * MS]
    assert all(inc is not None and not inc.discontinuity for inc in incs)
    assert b.counters["odometry_stale"] == 0
    total = sum(e.odometry["a"].delta[0] for e in out if e.odometry["a"] is not None)
    assert total == pytest.approx(2.8)  # nothing lost across the gap


def test_one_late_frame_does_not_set_when_a_nodes_next_frame_is_due():
    # Node 0 sends every 10 ms; one frame comes 7 ms late (68 instead of 61 ms). Its next
    # frame is due by the median of its last intervals (10 ms), not by that one 17 ms gap:
    # the epoch (60, 80] waits for the frame at 71 ms instead of closing at 68 and deferring it.
    b = EpochBatcher({0: "a", 10: "b"}, period_ns=20 * MS, latency_ns=10 * MS)
    out = []
    for t in (1, 11, 21, 31, 41, 51, 68, 71, 81, 91, 101):
        out += b.add_range(rng_sample(0, 10, float(t), t * MS))
    by_end = {e.t_ns // MS: list(e.ranges[("a", "b")].range_m) for e in out}
    assert by_end[80] == [68.0, 71.0]
    assert b.counters["ranges_deferred"] == 0 and b.counters["late_ranges"] == 0


def test_odometry_slower_than_its_timeout_is_not_a_silence_between_samples():
    """A 1 Hz source against the 0.5 s timeout: every gap had been judged a silence, so it
    never learned its interval, every sample started a new chain and all of its motion was
    lost (found by a mutation review). Two equal gaps tell its rate; from then on the chain
    holds and the increments add up to its motion."""
    b, out = _odometry_every(1000, 10_000)
    incs = [e.odometry["a"] for e in out if e.t_ns > 2500 * MS]
    assert all(inc is not None and not inc.discontinuity for inc in incs)
    # its second gap equalled the first: the chain holds from the sample at 2 s to 9 s
    assert sum(inc.delta[0] for inc in incs) == pytest.approx(7.0)
    assert b.counters["odometry_stale"] == 2  # the gaps before its rate was known
    # a real silence of that source is still one: 6 s without a sample (5 intervals is
    # its limit), then back
    b, out = _odometry_every(1000, 14_000, gap_ms=(6000, 12_000))
    after = [e.odometry["a"] for e in out if 11_000 * MS < e.t_ns <= 12_100 * MS]
    assert any(inc is not None and inc.discontinuity for inc in after)
