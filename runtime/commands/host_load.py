"""What else the machine did while a benchmark ran: load average and the hypervisor's steal.

On a virtual machine the host can hold a runnable vCPU back for other guests ("steal" in
/proc/stat); benchmark figures taken at 30 % steal are not comparable with figures taken at
1 %, so every ``relpose bench`` that times something reports both beside its result. The
host's speed also changes with no steal to show for it (up to 1.8× within an hour on the
project's VM), so each report also times a fixed workload before and after the benchmark
(``host_reference_ms``): figures are comparable between runs whose references agree.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

STAT = Path("/proc/stat")


def cpu_times(stat_text: str, cpu: int | None = None) -> tuple[int, ...]:
    """The ``cpu`` line of /proc/stat (all CPUs), or ``cpuN``: user, nice, system, idle,
    iowait, irq, softirq, steal (jiffies; fields a kernel does not report are 0)."""
    name = "cpu" if cpu is None else f"cpu{cpu}"
    for line in stat_text.splitlines():
        fields = line.split()
        if fields and fields[0] == name:
            values = [int(v) for v in fields[1:9]]
            return tuple(values + [0] * (8 - len(values)))
    raise ValueError(f"/proc/stat: no {name!r} line")


def reference_ms(repeats: int = 5) -> float:
    """This thread's CPU time (ms, median of ``repeats``) for a fixed workload shaped like the
    estimator's: 400 rounds of a batched 3×3 solve, cos · sin of 1500 numbers and a 50-step
    Python loop. No change to the project alters it, so it measures the host."""
    rng = np.random.default_rng(0)
    a = rng.random((12, 3, 3)) + 3.0 * np.eye(3)
    b = rng.random((12, 3, 1))
    v = rng.random(1500)
    times = []
    for _ in range(repeats):
        t0 = time.thread_time_ns()
        acc = 0.0
        for i in range(400):
            x = np.linalg.solve(a, b)
            w = np.cos(v) * np.sin(v) + x.sum()
            acc += float(w[i % 1500])
            s = 0.0
            for k in range(50):
                s += math.sqrt(k + acc * 1e-9)
        times.append((time.thread_time_ns() - t0) / 1e6)
    return sorted(times)[len(times) // 2]


class HostLoad:
    """Start at construction; :meth:`report` covers the time since. ``cpu``: the steal of
    that CPU only (a benchmark pinned to it), else of the whole machine."""

    def __init__(self, cpu: int | None = None) -> None:
        self._cpu = cpu
        self._reference0 = reference_ms()
        self._load0 = os.getloadavg()[0]
        self._times0 = self._read()

    def _read(self) -> tuple[int, ...] | None:
        try:
            return cpu_times(STAT.read_text(), self._cpu)
        except (OSError, ValueError):
            return None

    def report(self) -> dict[str, object]:
        times = self._read()
        steal = None
        if times is not None and self._times0 is not None:
            delta = [b - a for a, b in zip(self._times0, times, strict=True)]
            total = sum(delta)
            steal = round(100.0 * delta[7] / total, 1) if total > 0 else None
        return {
            "loadavg_1min": [round(self._load0, 2), round(os.getloadavg()[0], 2)],
            "cpu_steal_pct": steal,
            "host_reference_ms": [round(self._reference0, 2), round(reference_ms(), 2)],
        }
