"""The benchmarks' host report: /proc/stat parsed, steal as a share of the elapsed CPU time."""

from __future__ import annotations

import pytest

from runtime.commands import host_load
from runtime.commands.host_load import HostLoad, cpu_times

STAT = "cpu  100 0 50 800 10 0 5 35 0 0\ncpu0 50 0 25 400 5 0 2 18 0 0\nintr 1 2\n"


def test_cpu_times_read_the_aggregate_line():
    assert cpu_times(STAT) == (100, 0, 50, 800, 10, 0, 5, 35)
    assert cpu_times("cpu  1 2 3 4\n") == (1, 2, 3, 4, 0, 0, 0, 0)  # old kernels: no steal
    assert cpu_times(STAT, cpu=0) == (50, 0, 25, 400, 5, 0, 2, 18)
    with pytest.raises(ValueError, match="cpu"):
        cpu_times("cpu0 1 2 3 4\n")


def test_steal_is_the_share_of_the_time_between_start_and_report(tmp_path, monkeypatch):
    stat = tmp_path / "stat"
    stat.write_text(STAT)
    monkeypatch.setattr(host_load, "STAT", stat)
    host = HostLoad()
    # 400 jiffies later: 100 user, 200 idle, 100 stolen by the hypervisor
    stat.write_text("cpu  200 0 50 1000 10 0 5 135 0 0\n")
    report = host.report()
    assert report["cpu_steal_pct"] == 25.0
    assert len(report["loadavg_1min"]) == 2


def test_no_proc_stat_gives_no_steal(tmp_path, monkeypatch):
    monkeypatch.setattr(host_load, "STAT", tmp_path / "missing")
    assert HostLoad().report()["cpu_steal_pct"] is None


def test_the_report_times_the_fixed_workload_before_and_after():
    before, after = HostLoad().report()["host_reference_ms"]
    assert 0.0 < before < 10_000.0 and 0.0 < after < 10_000.0
