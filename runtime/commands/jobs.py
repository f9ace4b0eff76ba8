"""``--jobs`` of the commands that replay: one process, or the fusion stages in a second one."""

from __future__ import annotations

import argparse
import os

from runtime.fusion_worker import fork_available


def usable_cpus() -> int:
    """CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def default_jobs() -> int:
    """2 where there are two CPUs to use and fork exists, else 1."""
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
