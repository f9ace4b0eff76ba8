"""Per-stage timing of the real pipeline, epoch by epoch.

:class:`StageRunner` runs a :class:`runtime.estimator.pipeline.Pipeline` with its injected
clock and keeps the milliseconds each stage took in every epoch (``Pipeline.stage_ms``): this
thread's CPU time by default (the cost of the epoch on a core of its own, unaffected by other
load on a shared machine), or the elapsed time. It serves ``relpose bench pipeline`` and the
consumed-time column of Table II.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np

from runtime.batching import Epoch
from runtime.estimator.estimates import PairEstimate
from runtime.estimator.pipeline import Pipeline, PipelineOptions, RobotNodes

# "cpu": this thread's CPU time; "wall": elapsed time (includes preemption by other work).
CLOCKS = {"cpu": time.thread_time_ns, "wall": time.perf_counter_ns}


class StageRunner:
    """A clocked :class:`Pipeline`; ``times_ms[stage]`` and ``total_ms`` hold one entry per
    epoch (a stage that runs in every epoch, e.g. the window feeding the PF, is timed even when
    it emits no estimates of its own)."""

    def __init__(
        self,
        robots: Mapping[str, RobotNodes],
        options: PipelineOptions,
        *,
        seed: int = 0,
        clock: str = "cpu",
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        self.pipeline = Pipeline(robots, options, seed=seed, clock=CLOCKS[clock])
        self.times_ms: dict[str, list[float]] = {}
        self.total_ms: list[float] = []

    @property
    def timed_stages(self) -> tuple[str, ...]:
        """The stages timed so far, in the order they run within an epoch."""
        return tuple(self.times_ms)

    def process(self, epoch: Epoch) -> list[PairEstimate]:
        """Run one epoch through the pipeline and record each stage's time."""
        out = self.pipeline.process(epoch)
        if not self.pipeline.stage_ms:  # skipped (time not advancing): no stage ran
            return out
        for stage, ms in self.pipeline.stage_ms.items():
            self.times_ms.setdefault(stage, []).append(ms)
        self.total_ms.append(sum(self.pipeline.stage_ms.values()))
        return out


def percentiles(times_ms: Sequence[float], skip: int = 0) -> dict[str, float]:
    """p50, p99, mean and max of per-epoch times (ms), after ``skip`` warm-up epochs."""
    a = np.asarray(times_ms[skip:], dtype=float)
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "mean": float("nan"), "max": float("nan")}
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "max": float(a.max()),
    }
