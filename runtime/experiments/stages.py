"""Every estimator stage built and run separately, so that each can be timed on its own.

:class:`StageRunner` constructs the stage objects the way :class:`runtime.estimator.pipeline.
Pipeline` does (Eq. 1 per pair with a warm start from the last fused estimate, the Eq. 2
window fed by the usable Eq. 1 results, the tightly-coupled window fed by the ranges, the
Eq. 3-6 particle filter fed by the window's T̂, and the range-weighted PF of reference [10])
and measures the time of each per epoch: this thread's CPU time by default (the cost of the
epoch on a core of its own, unaffected by other load), or the elapsed time. It serves
``relpose bench pipeline`` and the consumed-time column of Table II; accuracy figures come
from the real :class:`Pipeline`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from runtime.batching import Epoch
from runtime.estimator.particles import RelativeParticleFilter
from runtime.estimator.pipeline import RobotNodes
from runtime.estimator.range_pf import RangeParticleFilter
from runtime.estimator.ranging import (
    RangingOptions,
    RangingQuality,
    index_ranges,
    solve_relative_pose,
)
from runtime.estimator.tight_window import PairRanges, TightWindowEstimator
from runtime.estimator.window import Constraint, SlidingWindowEstimator

# "cpu": this thread's CPU time (what the epoch costs, unaffected by other processes on a
# shared machine); "wall": elapsed time (includes preemption).
CLOCKS = {"cpu": time.thread_time_ns, "wall": time.perf_counter_ns}

# Stages the runner can time, in the order they run within an epoch.
TIMED_STAGES = ("ranging", "window", "tight", "range_pf", "pf")


@dataclass(frozen=True)
class StageConfig:
    """Parameters of the timed stages (paper defaults, Sect. IV)."""

    stages: tuple[str, ...] = ("ranging", "window", "pf")
    window: int = 30
    particles: int = 500
    range_sigma_m: float = 0.1
    window_robust: str | None = "huber"
    odometry_sigma: tuple[float, float, float] = (0.01, 0.01, 0.005)
    ranging: RangingOptions = field(default_factory=RangingOptions)


class StageRunner:
    """Run the configured stages on epochs, recording milliseconds per stage per epoch."""

    def __init__(
        self,
        robots: Mapping[str, RobotNodes],
        config: StageConfig,
        *,
        seed: int = 0,
        clock: str = "cpu",
    ) -> None:
        unknown = [s for s in config.stages if s not in TIMED_STAGES]
        if unknown:
            raise ValueError(f"unknown stage {unknown[0]!r}; known: {', '.join(TIMED_STAGES)}")
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        self._clock = CLOCKS[clock]
        self.config = config
        self.robots = dict(sorted(robots.items()))
        ids = list(self.robots)
        self.pairs = tuple((a, b) for n, a in enumerate(ids) for b in ids[n + 1 :])
        rng = np.random.default_rng(seed)
        win = {"robust": config.window_robust, "odometry_sigma": config.odometry_sigma}
        stages = set(config.stages)
        self._window = (
            SlidingWindowEstimator(ids, config.window, **win) if stages & {"window", "pf"} else None
        )
        self._tight = TightWindowEstimator(ids, config.window, **win) if "tight" in stages else None
        self._pf = (
            RelativeParticleFilter(ids, rng, particles=config.particles) if "pf" in stages else None
        )
        self._range_pf = (
            RangeParticleFilter(ids, rng, particles=config.particles)
            if "range_pf" in stages
            else None
        )
        self._last: dict[tuple[str, str], np.ndarray] = {}
        self.times_ms: dict[str, list[float]] = {s: [] for s in self.timed_stages}
        self.total_ms: list[float] = []

    @property
    def timed_stages(self) -> tuple[str, ...]:
        """The stages timed per epoch (ranging always runs: every other stage needs it)."""
        order = [s for s in TIMED_STAGES if s in self.config.stages or s == "ranging"]
        if "pf" in self.config.stages and "window" not in order:
            order.insert(1, "window")
        return tuple(order)

    def process(self, epoch: Epoch) -> dict[str, float]:
        """Run one epoch through every stage; return the milliseconds each took."""
        out: dict[str, float] = {}
        t0 = self._clock()
        constraints, pair_ranges = self._ranging(epoch)
        t1 = self._clock()
        out["ranging"] = (t1 - t0) * 1e-6
        odometry = {r: epoch.odometry.get(r) for r in self.robots}
        window_out = None
        if self._window is not None:
            t0 = self._clock()
            window_out = self._window.update(epoch.t_s, odometry, constraints)
            out["window"] = (self._clock() - t0) * 1e-6
            for pair, rel in window_out.items():
                if np.all(np.isfinite(rel.pose_i_j)):
                    self._last[pair] = np.asarray(rel.pose_i_j, dtype=float)
        if self._tight is not None:
            t0 = self._clock()
            self._tight.update(epoch.t_s, odometry, constraints, pair_ranges)
            out["tight"] = (self._clock() - t0) * 1e-6
        if self._range_pf is not None:
            t0 = self._clock()
            self._range_pf.step(epoch.t_s, odometry, pair_ranges, initial=constraints)
            out["range_pf"] = (self._clock() - t0) * 1e-6
        if self._pf is not None and window_out is not None:
            t0 = self._clock()
            self._pf.step(epoch.t_s, odometry, window_out)
            out["pf"] = (self._clock() - t0) * 1e-6
        for stage, ms in out.items():
            self.times_ms[stage].append(ms)
        self.total_ms.append(sum(out.values()))
        return out

    def _ranging(self, epoch: Epoch) -> tuple[list[Constraint], list[PairRanges]]:
        """Eq. 1 for every pair with ranges, as the pipeline does it."""
        constraints: list[Constraint] = []
        pair_ranges: list[PairRanges] = []
        sigma = self.config.range_sigma_m
        for pair in self.pairs:
            batch = epoch.ranges.get(pair)
            if batch is None:
                continue
            ra, rb = self.robots[pair[0]], self.robots[pair[1]]
            idx_a, idx_b, ranges, _ = index_ranges(
                ra.ids, rb.ids, batch.node_a, batch.node_b, batch.range_m
            )
            pair_ranges.append(
                PairRanges(*pair, ra.positions, rb.positions, idx_a, idx_b, ranges, sigma)
            )
            result = solve_relative_pose(
                ra.positions,
                rb.positions,
                idx_a,
                idx_b,
                ranges,
                sigma,
                initial_guess=self._last.get(pair),
                options=self.config.ranging,
            )
            if result.pose is None:
                continue
            if self._window is None:
                self._last[pair] = result.pose
            if result.ok and not result.flags & RangingQuality.MIRROR_AMBIGUOUS:
                constraints.append(Constraint(*pair, result.pose, result.covariance))
        return constraints, pair_ranges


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
