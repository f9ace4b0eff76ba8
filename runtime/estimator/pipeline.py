"""The estimator pipeline for N robots (Algorithm 1): Eq. 1 → Eq. 2 → Eq. 3-6 per epoch.

Pure and deterministic: it consumes :class:`runtime.batching.Epoch` objects and returns
:class:`PairEstimate` lists; the same epochs and seed give identical output.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from runtime.batching import Epoch
from runtime.estimator.estimates import STAGES, PairEstimate
from runtime.estimator.ranging import (
    RangingOptions,
    RangingQuality,
    index_ranges,
    solve_relative_pose,
)
from runtime.estimator.window import Constraint, SlidingWindowEstimator

INFINITE = (float("inf"),) * 9


@dataclass(frozen=True)
class RobotNodes:
    """Node ids and positions (K, 3; z from the floor) of one robot."""

    ids: tuple[int, ...]
    positions: np.ndarray


@dataclass(frozen=True)
class PipelineOptions:
    """Estimator parameters (the fleet config's ``estimator`` mapping)."""

    stages: tuple[str, ...] = ("ranging", "window")
    range_sigma_m: float = 0.1
    window: int = 30
    window_robust: str | None = "huber"
    odometry_sigma: tuple[float, float, float] = (0.01, 0.01, 0.005)
    ranging: RangingOptions = field(default_factory=RangingOptions)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PipelineOptions:
        """Build from a config mapping; unknown keys raise ``KeyError`` naming the key."""
        known = {f.name for f in fields(cls)}
        ranging_known = {f.name for f in fields(RangingOptions)}
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            if key == "ranging":
                bad = set(value) - ranging_known
                if bad:
                    raise KeyError(f"estimator.ranging.{sorted(bad)[0]}")
                kwargs[key] = RangingOptions(**value)
            elif key in known:
                kwargs[key] = tuple(value) if isinstance(value, list) else value
            else:
                raise KeyError(f"estimator.{key}")
        opts = cls(**kwargs)
        unknown = [s for s in opts.stages if s not in STAGES]
        if unknown:
            raise KeyError(f"estimator.stages: unknown stage {unknown[0]!r}")
        return opts


def _flag_names(flags: RangingQuality) -> tuple[str, ...]:
    return tuple(f.name.lower() for f in RangingQuality if f.value and f in flags and f.name)


class Pipeline:
    """Relative poses of every robot pair, per epoch, through the configured stages."""

    def __init__(
        self,
        robots: Mapping[str, RobotNodes],
        options: PipelineOptions | None = None,
        *,
        seed: int = 0,
    ) -> None:
        self.options = options or PipelineOptions()
        self.robots = dict(sorted(robots.items()))
        ids = list(self.robots)
        self.pairs: tuple[tuple[str, str], ...] = tuple(
            (a, b) for n, a in enumerate(ids) for b in ids[n + 1 :]
        )
        self.rng = np.random.default_rng(seed)
        self.counters: Counter[str] = Counter()
        self._last: dict[tuple[str, str], np.ndarray] = {}
        self._window = (
            SlidingWindowEstimator(
                ids,
                self.options.window,
                robust=self.options.window_robust,
                odometry_sigma=self.options.odometry_sigma,
            )
            if "window" in self.options.stages
            else None
        )

    def process(self, epoch: Epoch) -> list[PairEstimate]:
        """Run one epoch; return the estimates of every stage that produced one."""
        out: list[PairEstimate] = []
        constraints: list[Constraint] = []
        for pair in self.pairs:
            batch = epoch.ranges.get(pair)
            if batch is None:
                continue
            est, constraint = self._ranging(epoch.t_ns, pair, batch)
            if est is not None and "ranging" in self.options.stages:
                out.append(est)
            if constraint is not None:
                constraints.append(constraint)
        if self._window is not None:
            odometry = {r: epoch.odometry.get(r) for r in self.robots}
            for (a, b), rel in self._window.update(epoch.t_s, odometry, constraints).items():
                if not np.all(np.isfinite(rel.pose_i_j)):
                    continue
                self._last[(a, b)] = np.asarray(rel.pose_i_j, dtype=float)
                out.append(
                    PairEstimate(
                        epoch.t_ns,
                        a,
                        b,
                        "window",
                        *map(float, rel.pose_i_j),
                        tuple(map(float, np.ravel(rel.covariance))),
                        ()
                        if (a, b) in {(c.robot_i, c.robot_j) for c in constraints}
                        else ("no_ranging",),
                    )
                )
        self.counters["epochs"] += 1
        return out

    def _ranging(
        self, t_ns: int, pair: tuple[str, str], batch: Any
    ) -> tuple[PairEstimate | None, Constraint | None]:
        """Eq. 1 for one pair; the result feeds the window as a constraint when usable."""
        a, b = pair
        ra, rb = self.robots[a], self.robots[b]
        idx_a, idx_b, ranges, unmatched = index_ranges(
            ra.ids, rb.ids, batch.node_a, batch.node_b, batch.range_m
        )
        self.counters["ranges_unmatched"] += unmatched
        result = solve_relative_pose(
            ra.positions,
            rb.positions,
            idx_a,
            idx_b,
            ranges,
            self.options.range_sigma_m,
            initial_guess=self._last.get(pair),
            options=self.options.ranging,
        )
        flags = _flag_names(result.flags)
        for name in flags:
            self.counters[f"ranging_{name}"] += 1
        if result.pose is None:
            return None, None
        if "window" not in self.options.stages:
            self._last[pair] = result.pose
        cov = tuple(map(float, result.covariance.ravel()))
        est = PairEstimate(t_ns, a, b, "ranging", *map(float, result.pose), cov, flags)
        usable = result.ok and not result.flags & RangingQuality.MIRROR_AMBIGUOUS
        constraint = Constraint(a, b, result.pose, result.covariance) if usable else None
        return est, constraint


def pipeline_for(
    node_ids: Mapping[str, Sequence[int]],
    node_positions: Mapping[str, np.ndarray],
    options: PipelineOptions | None = None,
    *,
    seed: int = 0,
    stages: Sequence[str] | None = None,
) -> Pipeline:
    """Convenience constructor from per-robot id lists and position arrays."""
    robots = {
        r: RobotNodes(tuple(int(i) for i in node_ids[r]), np.asarray(node_positions[r], float))
        for r in node_ids
    }
    opts = options or PipelineOptions()
    if stages is not None:
        opts = replace(opts, stages=tuple(stages))
    return Pipeline(robots, opts, seed=seed)
