"""``--jobs`` of the commands that replay: one process, or the fusion stages in a second one."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from runtime.fusion_worker import fork_available


def quota_cpus(root: Path = Path("/")) -> float | None:
    """CPUs the CPU quota of this process's cgroup allows (v2 ``cpu.max``, v1
    ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``); None without a quota or where unreadable.
    ``root``: the file system root (a test's fake one)."""
    try:
        lines = (root / "proc/self/cgroup").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        _, controllers, path = line.split(":", 2)
        rel = path.lstrip("/")
        try:
            if controllers == "":  # v2
                quota, period = (root / "sys/fs/cgroup" / rel / "cpu.max").read_text().split()
                if quota != "max":
                    return int(quota) / int(period)
            elif "cpu" in controllers.split(","):
                base = root / "sys/fs/cgroup" / controllers / rel
                if not base.exists():
                    base = root / "sys/fs/cgroup/cpu" / rel
                quota_us = int((base / "cpu.cfs_quota_us").read_text())
                if quota_us > 0:
                    return quota_us / int((base / "cpu.cfs_period_us").read_text())
        except (OSError, ValueError):
            continue
    return None


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity, capped by its cgroup's CPU quota."""
    affinity = getattr(os, "sched_getaffinity", None)
    cpus = len(affinity(0)) if affinity is not None else os.cpu_count() or 1
    quota = quota_cpus()
    return cpus if quota is None else max(1, min(cpus, math.floor(quota)))


def default_jobs() -> int:
    """2 where two CPUs are usable (a quota of 1.5 CPUs is one) and fork exists, else 1."""
    return 2 if usable_cpus() >= 2 and fork_available() else 1


def add_jobs_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--jobs",
        type=int,
        choices=(1, 2),
        default=None,
        help="processes: 2 fuses (window, particle filter) in a second process beside decoding"
        " and Eq. 1, with the same estimates (default: 2 with two CPUs, else 1)",
    )


def resolve_jobs(jobs: int | None) -> int:
    """The ``--jobs`` value, its default filled in; 2 without fork is refused."""
    if jobs is None:
        return default_jobs()
    if jobs == 2 and not fork_available():
        raise SystemExit("--jobs 2: this platform cannot fork; use --jobs 1")
    return jobs
