"""The latency benchmark's reference byte: the write that completed the epoch, not a later one."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.commands.bench_service import epoch_latencies_ms
from tests import cli

MS = 1_000_000
PERIOD = 20 * MS


def test_latency_counts_from_the_frame_that_completed_the_epoch() -> None:
    # Epoch (0, 20 ms]: node a's frame in two chunks (2.0, 2.1 ms), node b's at 15 ms, then an
    # odometry write at 17 ms while the estimate was computed; the estimate arrived at 18 ms.
    writes = [2 * MS, 2 * MS + 100_000, 15 * MS, 17 * MS]
    devices = ["a", "a", "b", "odom"]
    received = [(18 * MS, 20 * MS), (18 * MS + 5, 20 * MS)]  # first arrival counts
    lat = epoch_latencies_ms(writes, devices, {"a", "b"}, received, PERIOD)
    # From b's frame (15 ms), not from the odometry write at 17 ms.
    assert lat.tolist() == pytest.approx([3.0])


def test_a_frame_that_slipped_past_the_end_holds_the_epoch_to_its_end() -> None:
    # Node b wrote nothing in (0, 20 ms]: its frame came at 21 ms; the epoch's last byte is
    # the last write up to 20 ms (a's second frame at 19 ms), whatever a wrote first.
    writes = [1 * MS, 19 * MS, 21 * MS]
    devices = ["a", "a", "b"]
    lat = epoch_latencies_ms(writes, devices, {"a", "b"}, [(23 * MS, 20 * MS)], PERIOD)
    assert lat.tolist() == pytest.approx([4.0])


def test_first_frame_of_a_node_in_the_epoch_counts() -> None:
    # a sends twice in the epoch (jitter); the epoch is complete after a's first frame and b.
    writes = [3 * MS, 10 * MS, 18 * MS]
    devices = ["a", "b", "a"]
    lat = epoch_latencies_ms(writes, devices, {"a", "b"}, [(19 * MS, 20 * MS)], PERIOD)
    assert lat.tolist() == pytest.approx([9.0])


def test_never_less_than_from_the_last_write_before_arrival_when_that_is_earlier() -> None:
    # The estimate arrived (5 ms) before b's frame (15 ms): measured from the last write before
    # arrival; an epoch with no write at all before its estimate is skipped.
    writes = [2 * MS, 15 * MS, 41 * MS]
    devices = ["a", "b", "a"]
    received = [(5 * MS, 20 * MS), (30 * MS, 40 * MS)]
    lat = epoch_latencies_ms(writes, devices, {"a", "b"}, received, PERIOD)
    assert lat.tolist() == pytest.approx([3.0])


def test_empty_epochs_give_no_figure() -> None:
    lat = epoch_latencies_ms([1 * MS], ["a"], {"a"}, [(50 * MS, 60 * MS)], PERIOD)
    assert isinstance(lat, np.ndarray) and lat.size == 0


def test_a_ranging_device_that_never_wrote_holds_every_epoch_to_its_end() -> None:
    writes = [2 * MS, 12 * MS]
    lat = epoch_latencies_ms(writes, ["a", "a"], {"a", "silent"}, [(14 * MS, 20 * MS)], PERIOD)
    assert lat.tolist() == pytest.approx([2.0])  # from the last write up to the end (12 ms)


def test_bench_memory_samples_the_replay_process() -> None:
    proc = cli.relpose(
        "bench", "memory", "--minutes", "1", "--sample-s", "0.5", "--json", timeout_s=300
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    rss = result["rss_mib"]
    assert len(rss) >= 4 and 20 < result["rss_mib_max"] == max(rss)
    assert result["rss_growth_mib_over_second_half"] == pytest.approx(rss[-1] - rss[len(rss) // 2])
