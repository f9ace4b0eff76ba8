"""The estimator pipeline for N robots (Algorithm 1): Eq. 1 → Eq. 2 → Eq. 3-6 per epoch.

Stages (``PipelineOptions.stages``, any subset, each emitting its own estimates):

- ``ranging``: Eq. 1 per robot pair with ranges (:mod:`runtime.estimator.ranging`), warm
  started from the pair's previous usable Eq. 1 fix;
- ``window``: Eq. 2, the fixed-lag pose graph fed by the usable Eq. 1 results
  (:mod:`runtime.estimator.window`);
- ``tight``: Eq. 2 with the ranges themselves in the window (:mod:`.tight_window`);
- ``pf``: Eq. 3-6 fed by the window's T̂ (or Eq. 1's T̄ with ``pf_input="ranging"``,
  Algorithm 1's reading) (:mod:`.particles`);
- ``range_pf``: the particle filter weighted directly by the ranges, the paper's ref. [10];
- ``odometry``: dead reckoning of every pair from its first Eq. 1 fix.

Ranges are corrected by a calibrated :class:`RangeBiasModel` before every stage when one is
given. Pure and deterministic: it consumes :class:`runtime.batching.Epoch` objects and returns
:class:`PairEstimate` lists; the same epochs and seed give identical output. An optional
``clock`` (a callable returning nanoseconds, injected by benchmarks) times each stage.

An epoch runs in two halves that share no state: :meth:`Pipeline.range_epoch` (the entry
checks and Eq. 1) and :meth:`Pipeline.fuse_stages` (every later stage), joined by a
:class:`RangedEpoch`. :meth:`Pipeline.process_stages` runs both; a replay may run the second
half in another process (:mod:`runtime.fusion_worker`) with the same result.
"""

from __future__ import annotations

import functools
import math
import typing
from collections import Counter
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal

import numpy as np

from drivers.base import type_error
from runtime.batching import Epoch, OdometryIncrement
from runtime.estimator.bias import RangeBiasModel
from runtime.estimator.estimates import STAGES, PairEstimate
from runtime.estimator.particles import RelativeParticleFilter
from runtime.estimator.range_pf import RangeParticleFilter
from runtime.estimator.ranging import (
    RangingOptions,
    RangingProblem,
    RangingQuality,
    solve_relative_poses,
)
from runtime.estimator.tight_window import PairRanges, TightWindowEstimator, valid_pair_ranges
from runtime.estimator.window import (
    Constraint,
    RelativeEstimate,
    SlidingWindowEstimator,
    _valid_covariance,
    _valid_pose,
)
from runtime.geometry import compose, inverse


@dataclass(frozen=True)
class RobotNodes:
    """Node ids and positions (K, 3; z from the floor) of one robot."""

    ids: tuple[int, ...]
    positions: np.ndarray


@dataclass(frozen=True)
class PipelineOptions:
    """Estimator parameters (the fleet config's ``estimator`` mapping)."""

    stages: tuple[str, ...] = ("ranging", "window", "pf")
    range_sigma_m: float = 0.1
    window: int = 30
    window_robust: Literal["huber", "cauchy"] | None = "huber"
    # Odometry noise where the source gives no covariance: a random walk of σ·√(duration)
    # in (dx m, dy m, dθ rad) per increment (about 2 mm and 1 mrad per 20 ms epoch).
    odometry_sigma_per_sqrt_s: tuple[float, float, float] = (0.014, 0.014, 0.007)
    # Plus a part proportional to the motion (the wheel-odometry "alpha" model): σ_x, σ_y
    # grow by the first factor times |(dx, dy)|, σ_θ by the second times |dθ|; added to the
    # time part, as the MURP odometry model does (its README).
    odometry_sigma_per_motion: tuple[float, float] = (0.0, 0.0)
    # An increment faster than this (m/s, rad/s over its duration, at least one epoch) is a
    # glitch (an encoder or EKF jump), not motion: counted as ``odometry_implausible`` and
    # treated as missing, as is one with a non-finite motion, duration or covariance
    # (``odometry_invalid``); the fused estimates of that epoch carry ``odometry_rejected``.
    odometry_max_speed: tuple[float, float] = (20.0, 20.0)
    particles: int = 500
    # "window" (T̂, the text) or "ranging" (T̄, Algorithm 1)
    pf_input: Literal["window", "ranging"] = "window"
    # Which of the window's T̂ weigh the particles: "tree", one pair per robot (each robot
    # against the PF's reference, as in the paper, where robot i filters T_i_j; all pairs
    # while the reference is not in the window), or "all" pairs. Every T̂ comes from the
    # window's one joint estimate (T̂_j_k = T̂_i_j⁻¹·T̂_i_k), so "all" weighs each of N robots
    # N−1 times with the same information.
    pf_window_pairs: Literal["tree", "all"] = "tree"
    sigma_d_m: float = 0.1
    sigma_theta_rad: float = 0.05
    lambda_d: float = 1.0
    lambda_theta: float = 0.1
    lambda_is: Literal["variance", "std"] = "variance"
    # Eq. 5-6 with the window's covariance (+ the peer's particle covariance) instead of the
    # paper's fixed λ: consistent covariances (docs/results.md). False: the paper's PF.
    pf_use_covariance: bool = True
    pf_covariance_scale: float = 1.0
    # Eq. 4 plus the odometry's own noise: the increment's covariance, and the reference's
    # increment noise as it moves its peers (a turning reference shakes the frame). False:
    # Eq. 4's fixed σ_d, σ_θ alone (the paper's PF; the range-weighted PF baseline always has
    # only those).
    pf_odometry_noise: bool = True
    # Eq. 1 errors are correlated over time (multipath changes only as the nodes move), so
    # consecutive epochs are not independent: the window sees each Eq. 1 covariance inflated
    # by the errors' correlation time in epochs. None: derived per pair and epoch from the
    # ranging error model, T = √(2π)·L/v with L its correlation length and v the RMS speed
    # of the two robots' nodes from their odometry, at most ranging_correlation_max_s;
    # a number: that fixed time (1 epoch: the paper's independence). Beyond about 30 s gtsam
    # finds the window indeterminate (a joining robot is then too weakly tied): cap 10 s.
    ranging_correlation_s: float | None = None
    ranging_correlation_max_s: float = 10.0
    epoch_period_s: float = 0.02
    ranging: RangingOptions = field(default_factory=RangingOptions)

    def __post_init__(self) -> None:
        if not all(v > 0 for v in self.odometry_max_speed):
            raise ValueError(f"odometry_max_speed: must be > 0, got {self.odometry_max_speed!r}")
        if self.pf_window_pairs not in ("tree", "all"):
            raise ValueError(
                f"pf_window_pairs: must be 'tree' or 'all', got {self.pf_window_pairs!r}"
            )

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PipelineOptions:
        """Build from a config mapping, validating every value against the field types.

        Unknown keys and stage names raise ``KeyError``, bad types and ranges ``ValueError``;
        both messages start with the dotted key (``"estimator.ranging.loss: ..."``).
        """
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            if key == "ranging":
                if not isinstance(value, Mapping):
                    raise ValueError(f"estimator.ranging: expected a mapping, got {value!r}")
                kwargs[key] = _ranging_options(value)
            else:
                kwargs[key] = _checked(cls, "estimator", key, value)
        try:
            opts = cls(**kwargs)
        except ValueError as exc:  # __post_init__'s messages start with the key
            raise ValueError(f"estimator.{exc}") from None
        unknown = [s for s in opts.stages if s not in STAGES]
        if unknown:
            raise KeyError(
                f"estimator.stages: unknown stage {unknown[0]!r} (known: {', '.join(STAGES)})"
            )
        if not opts.stages:
            raise ValueError("estimator.stages: at least one stage is required")
        return opts


# Value ranges of the options (the types come from the dataclass annotations).
_POSITIVE = frozenset(
    {
        "range_sigma_m",
        "sigma_d_m",
        "sigma_theta_rad",
        "lambda_d",
        "lambda_theta",
        "pf_covariance_scale",
        "ranging_correlation_s",
        "ranging_correlation_max_s",
        "epoch_period_s",
        # RangingOptions
        "loss_scale",
        "max_range_m",
        "step_tolerance",
        "decrement_tolerance",
        "ill_conditioned_threshold",
        "outlier_sigma",
        "warm_restart_sigma",
        "correlation_length_m",
    }
)
_AT_LEAST_ONE = frozenset(
    {"window", "particles", "max_iterations", "grid_bearings", "grid_headings", "refine_candidates"}
)
_NON_NEGATIVE = frozenset({"ambiguity_chi2", "correlated_fraction"})
_VECTORS = {  # lengths
    "odometry_sigma_per_sqrt_s": 3,
    "odometry_sigma_per_motion": 2,
    "odometry_max_speed": 2,
}


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)}


def _checked(cls: type, prefix: str, key: str, value: Any) -> Any:
    """``value`` for field ``key`` of dataclass ``cls``: type and range checked, lists as tuples.

    Raises ``KeyError`` for an unknown key and ``ValueError`` for a bad value, both messages
    starting with ``prefix.key``.
    """
    types_ = _field_types(cls)
    where = f"{prefix}.{key}"
    if key not in types_:
        raise KeyError(f"{where}: unknown key (known: {', '.join(types_)})")
    size = _VECTORS.get(key)
    if size is not None:
        if not (
            isinstance(value, list | tuple)
            and len(value) == size
            and all(
                isinstance(v, int | float)
                and not isinstance(v, bool)
                and math.isfinite(v)
                and v >= 0
                for v in value
            )
        ):
            raise ValueError(f"{where}: {size} finite numbers >= 0, not {value!r}")
        return tuple(value)
    problem = type_error(value, types_[key])
    if problem is not None:
        raise ValueError(f"{where}: {problem}")
    if isinstance(value, bool) or not isinstance(value, int | float):
        return tuple(value) if isinstance(value, list) else value
    if key in _POSITIVE and not value > 0:
        raise ValueError(f"{where}: must be > 0, got {value!r}")
    if key in _AT_LEAST_ONE and value < 1:
        raise ValueError(f"{where}: must be >= 1, got {value!r}")
    if value > _AT_MOST.get(key, math.inf):
        raise ValueError(f"{where}: must be <= {_AT_MOST[key]}, got {value!r}")
    if key in _NON_NEGATIVE and value < 0:
        raise ValueError(f"{where}: must be >= 0, got {value!r}")
    return value


# Sizes beyond any use, which would exhaust the memory (10^12 particles: 44 TiB) or the time
_AT_MOST = {"window": 3000, "particles": 1_000_000, "grid_bearings": 1024, "grid_headings": 1024}


def _ranging_options(values: Mapping[str, Any]) -> RangingOptions:
    """:class:`RangingOptions` from the ``estimator.ranging`` mapping, every value checked."""
    kwargs = {k: _checked(RangingOptions, "estimator.ranging", k, v) for k, v in values.items()}
    try:
        return RangingOptions(**kwargs)
    except ValueError as exc:  # __post_init__: "<field> must be ..."
        name = str(exc).split(" ", 1)[0]
        where = f"estimator.ranging.{name}" if name in kwargs else "estimator.ranging"
        raise ValueError(f"{where}: {exc}") from None


@functools.cache
def _flag_names(flags: RangingQuality) -> tuple[str, ...]:
    return tuple(f.name.lower() for f in RangingQuality if f.value and f in flags and f.name)


@dataclass(frozen=True, slots=True)
class RangedEpoch:
    """One epoch after its entry checks and Eq. 1 (:meth:`Pipeline.range_epoch`): all that the
    later stages (:meth:`Pipeline.fuse_stages`) take, picklable."""

    t_ns: int
    t_s: float
    odometry: dict[str, OdometryIncrement | None]  # checked, with covariances
    rejected: frozenset[str]  # robots whose increment was rejected
    constraints: tuple[Constraint, ...]  # the usable Eq. 1 results, decorrelated
    scales: dict[tuple[str, str], float]  # each ranged pair's decorrelation scale
    pair_ranges: tuple[PairRanges, ...]  # empty unless a stage takes the ranges themselves
    ranged: frozenset[tuple[str, str]]  # the pairs whose Eq. 1 fix became a constraint
    missing: frozenset[str] = frozenset()  # robots with odometry but no increment this epoch
    time_reset: bool = False  # the first epoch of a new timeline: every stage restarts

    def __reduce__(self) -> tuple:  # by constructor arguments: see PairEstimate.__reduce__
        return (
            RangedEpoch,
            (self.t_ns, self.t_s, self.odometry, self.rejected, self.constraints, self.scales,
             self.pair_ranges, self.ranged, self.missing, self.time_reset),
        )  # fmt: skip


class Pipeline:
    """Relative poses of every robot pair, per epoch, through the configured stages."""

    def __init__(
        self,
        robots: Mapping[str, RobotNodes],
        options: PipelineOptions | None = None,
        *,
        seed: int = 0,
        clock: Callable[[], int] | None = None,
        bias: RangeBiasModel | None = None,
    ) -> None:
        self.options = options or PipelineOptions()
        self.bias = bias
        self.robots = dict(sorted(robots.items()))
        ids = list(self.robots)
        self.pairs: tuple[tuple[str, str], ...] = tuple(
            (a, b) for n, a in enumerate(ids) for b in ids[n + 1 :]
        )
        self._known_pairs = frozenset(self.pairs)
        # one stream per particle filter, so that the final stage's draws do not depend on
        # whether the range-weighted baseline runs beside it (the pf's is the seed's own)
        self._pf_rng = np.random.default_rng(seed)
        self._range_pf_rng = np.random.default_rng([seed, 1])
        self.counters: Counter[str] = Counter()
        self.clock = clock
        self.stage_ms: dict[str, float] = {}  # per-stage time of the last epoch (with clock)
        self._retired: Counter[str] = Counter()  # counters of stages a time reset replaced
        self._make_stages()
        self._index = {r: _node_index(nodes.ids) for r, nodes in self.robots.items()}
        self._node_radius2 = {
            r: float(np.mean(np.sum(n.positions[:, :2] ** 2, axis=1))) if len(n.ids) else 0.0
            for r, n in self.robots.items()
        }
        self._last: dict[tuple[str, str], np.ndarray] = {}  # Eq. 1's last fixes: warm starts
        self._last_t_s: dict[tuple[str, str], float] = {}  # and their times
        self._dead_reckoning: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self._last_t_ns: int | None = None
        self._jumped_from_ns: int | None = None  # the epoch before a jump ahead past TIME_JUMP_NS
        self._window_out: Mapping[tuple[str, str], RelativeEstimate] = {}  # last T̂
        self._disagreements: dict[str, int] = {}  # epochs in a row no fix agreed with T̂
        self._fix_t_s: dict[str, float] = {}  # each robot's last Eq. 1 fix (no window stage)
        self._dead_reckoned: set[tuple[str, str]] = set()  # pairs dead-reckoned so far
        # after a time reset, per stage the pairs estimated on the new timeline (None: none yet)
        self._since_reset: dict[str, set[frozenset[str]]] | None = None

    def _make_stages(self) -> None:
        """The fusion stages, fresh (at the start, and for a new timeline)."""
        opts, ids = self.options, list(self.robots)
        stages = set(opts.stages)
        win = {"robust": opts.window_robust}
        needs_window = "window" in stages or ("pf" in stages and opts.pf_input == "window")
        self._window = (
            SlidingWindowEstimator(ids, opts.window, stale_reset_s=STALE_RESET_S, **win)
            if needs_window
            else None
        )
        self._tight = (
            TightWindowEstimator(
                ids,
                opts.window,
                correlated_fraction=opts.ranging.correlated_fraction,
                correlation_length_m=opts.ranging.correlation_length_m,
                max_range_m=opts.ranging.max_range_m,
                **win,
            )
            if "tight" in stages
            else None
        )
        pf_args = {
            "particles": opts.particles,
            "sigma_d_m": opts.sigma_d_m,
            "sigma_theta_rad": opts.sigma_theta_rad,
            "lambda_d": opts.lambda_d,
            "lambda_theta": opts.lambda_theta,
            "lambda_is": opts.lambda_is,
        }
        self._pf = (
            RelativeParticleFilter(
                ids,
                self._pf_rng,
                use_covariance=opts.pf_use_covariance,
                covariance_scale=opts.pf_covariance_scale,
                odometry_noise=opts.pf_odometry_noise,
                **pf_args,
            )
            if "pf" in stages
            else None
        )
        self._range_pf = (
            RangeParticleFilter(
                ids, self._range_pf_rng, max_range_m=opts.ranging.max_range_m, **pf_args
            )
            if "range_pf" in stages
            else None
        )

    def diagnostics(self) -> dict[str, int]:
        """The pipeline's counters and its stages', the latter prefixed with the stage name
        (``window.odometry_invalid``, ``pf.resamples``): inputs skipped by reason, resets,
        solver failures."""
        out = Counter(self.counters)
        out.update(self._retired)  # (Counter + Counter would drop the zero counts)
        stages = ("window", self._window), ("tight", self._tight), ("pf", self._pf)
        for name, stage in (*stages, ("range_pf", self._range_pf)):
            if stage is not None:
                out.update({f"{name}.{k}": v for k, v in stage.counters().items()})
        return dict(out)

    # -- one epoch ---------------------------------------------------------------------------
    def process(self, epoch: Epoch) -> list[PairEstimate]:
        """Run one epoch; return the estimates of every stage that produced one."""
        return [e for batch in self.process_stages(epoch) for e in batch]

    def process_stages(self, epoch: Epoch) -> Iterator[list[PairEstimate]]:
        """Run one epoch stage by stage, yielding each stage's estimates as soon as they exist
        (the live service writes the window's T̂ before the particle filter runs).

        The epoch is complete once the generator is exhausted; the next epoch must not start
        before that. An epoch whose time is not after the previous one's is counted
        (``epochs_time_not_advancing``) and skipped.
        """
        tick = self._tick()
        first = self.range_epoch(epoch)
        if first is None:
            return
        tick("ranging")
        estimates, ranged = first
        yield estimates
        tick(None)  # the consumer's time between stages is no stage's
        yield from self._fuse(ranged, tick)

    def range_epoch(self, epoch: Epoch) -> tuple[list[PairEstimate], RangedEpoch] | None:
        """The first half of an epoch: odometry entry checks and Eq. 1 for every pair. Returns
        the ranging stage's estimates and the input of :meth:`fuse_stages`; None (counted) for
        an epoch whose time is not after the previous one's."""
        time_reset = False
        last, jumped_from = self._last_t_ns, self._jumped_from_ns
        if last is not None and epoch.t_ns <= last:
            # back to the timeline before a lone jump ahead: that epoch was the glitch (as
            # skipped epochs, one stamped 50 s ahead had blanked 50 s of output)
            glitch = (
                jumped_from is not None and jumped_from < epoch.t_ns <= jumped_from + TIME_JUMP_NS
            )
            if last - epoch.t_ns <= TIME_RESET_NS and not glitch:
                self.counters["epochs_time_not_advancing"] += 1  # skipped: no stage sees it
                return None
            # back by more than a minute, or from a glitch: a new timeline (after an epoch
            # stamped far in the future, every later one would be skipped for good); all
            # restarts without a prior
            self.counters["time_resets"] += 1
            self._last.clear()
            self._last_t_s.clear()
            time_reset = True
        jump = last is not None and epoch.t_ns - last > TIME_JUMP_NS and not time_reset
        self._jumped_from_ns = last if jump else None
        self._last_t_ns = epoch.t_ns
        odometry, rejected = self._checked_odometry(epoch.odometry)
        out: list[PairEstimate] = []
        constraints, pair_ranges, scales, ranged = self._ranging(epoch, odometry, out)
        takes_ranges = self._tight is not None or self._range_pf is not None
        return out, RangedEpoch(
            epoch.t_ns,
            epoch.t_s,
            odometry,
            frozenset(rejected),
            tuple(constraints),
            {(pr.robot_i, pr.robot_j): sc for pr, sc in zip(pair_ranges, scales, strict=True)},
            tuple(pair_ranges) if takes_ranges else (),
            frozenset(ranged),
            frozenset(r for r, inc in epoch.odometry.items() if inc is None),
            time_reset,
        )

    def fuse_stages(self, ranged: RangedEpoch) -> Iterator[list[PairEstimate]]:
        """The second half of an epoch from :meth:`range_epoch`'s result: every stage after
        Eq. 1, yielding each stage's estimates. Consume it to the end before the next."""
        return self._fuse(ranged, lambda stage: None)

    def _fuse(
        self, ranged: RangedEpoch, tick: Callable[[str | None], None]
    ) -> Iterator[list[PairEstimate]]:
        for batch in self._fusion_stages(ranged, tick):
            yield batch
            tick(None)
        self.counters["epochs"] += 1

    def _fusion_stages(
        self, ranged: RangedEpoch, tick: Callable[[str | None], None]
    ) -> Iterator[list[PairEstimate]]:
        stages = self.options.stages
        odometry, constraints, t_s = ranged.odometry, ranged.constraints, ranged.t_s
        emit = functools.partial(self._emit, out_of=ranged.rejected, missing=ranged.missing)
        window_out = None
        lost: set[str] = set()
        if ranged.time_reset:  # a new timeline: fresh stages, as if just started
            stages_now = ("window", self._window), ("tight", self._tight), ("pf", self._pf)
            for name, stage in (*stages_now, ("range_pf", self._range_pf)):
                if stage is not None:
                    self._retired.update({f"{name}.{k}": v for k, v in stage.counters().items()})
            self._make_stages()
            lost = set(self.robots)
            self._dead_reckoning.clear()
            self._dead_reckoned.clear()
            self._since_reset = {}
            self._disagreements.clear()
            self._fix_t_s.clear()
            self._window_out = {}
        fused = [s for s in (self._window, self._tight, self._pf, self._range_pf) if s is not None]
        if self._window is None:  # back after a long absence: as the window's stale resets
            stale = self._stale_robots(t_s, constraints)
            for robot in stale:
                for stage in fused:
                    stage.reset_robot(robot)
            lost |= stale
        else:
            newly_lost = self._lost_robots(constraints, odometry)
            for robot in newly_lost:  # every stage on the same odometry chain too
                for stage in fused:
                    stage.reset_robot(robot)
            lost |= newly_lost
            window_out = self._window.update(t_s, odometry, constraints)
            self._window_out = window_out
            stale = self._window.stale_reset_robots  # back after a long absence
            for robot in stale:  # re-initialized without a prior everywhere, as the lost
                for stage in fused:
                    if stage is not self._window:
                        stage.reset_robot(robot)
            lost |= stale
            out: list[PairEstimate] = []
            if "window" in stages:
                rejoined = lost | self._window.rejoined  # a chain restarted from its fix
                emit(out, ranged.t_ns, "window", window_out, ranged.ranged, rejoined)
            tick("window")
            yield out
        if self._tight is not None:
            # range factors decorrelated over time as Eq. 1's constraints are
            tight_ranges = [
                pr._replace(
                    sigma_m=np.asarray(pr.sigma_m)
                    * math.sqrt(ranged.scales[(pr.robot_i, pr.robot_j)])
                )
                for pr in ranged.pair_ranges
            ]
            tight_out = self._tight.update(t_s, odometry, constraints, tight_ranges)
            out = []
            rejoined = lost | self._tight.rejoined  # its own chains restart as the window's
            emit(out, ranged.t_ns, "tight", tight_out, self._with_ranges(ranged), rejoined)
            tick("tight")
            yield out
        if self._range_pf is not None:
            rpf_out = self._range_pf.step(
                t_s, odometry, list(ranged.pair_ranges), initial=constraints
            )
            out = []
            reset = set(self.robots) if self._range_pf.reference in lost else lost
            emit(out, ranged.t_ns, "range_pf", rpf_out, self._with_ranges(ranged), reset)
            tick("range_pf")
            yield out
        if self._pf is not None:
            if self.options.pf_input == "ranging":
                source: Any = list(constraints)
            else:
                source = window_measurements(
                    window_out, self._pf.reference, list(self.robots), self.options.pf_window_pairs
                )
            pf_out = self._pf.step(t_s, odometry, source)
            redrawn = set(self._pf.reinitialized)
            self.counters["pf_reinitializations"] += len(redrawn)
            if lost:  # reset with the window (the reference: every robot restarts)
                redrawn |= set(self.robots) if self._pf.reference in lost else lost
            out = []
            emit(out, ranged.t_ns, "pf", pf_out, ranged.ranged, redrawn)
            tick("pf")
            yield out
        if "odometry" in stages:
            out = []
            dead_reckoned, restarted = self._odometry(odometry, constraints)
            emit(out, ranged.t_ns, "odometry", dead_reckoned, ranged.ranged, restarted)
            tick("odometry")
            yield out

    def _with_ranges(self, ranged: RangedEpoch) -> set[tuple[str, str]]:
        return _with_ranges(ranged, self.options.ranging.max_range_m)

    def _stale_robots(self, t_s: float, constraints: Sequence[Constraint]) -> set[str]:
        """Robots fixed by Eq. 1 again after more than ``STALE_RESET_S`` without a fix (the
        window's ``stale_reset_s`` rule, for pipelines without a window stage): every stage
        re-initializes them without a prior, and their estimates say ``reinitialized``."""
        stale = set()
        for robot in {r for c in constraints for r in (c.robot_i, c.robot_j)}:
            last = self._fix_t_s.get(robot)
            if last is not None and t_s - last > STALE_RESET_S:
                stale.add(robot)
                self.counters["stale_resets"] += 1
            self._fix_t_s[robot] = t_s
        return stale

    def _lost_robots(
        self,
        constraints: Sequence[Constraint],
        odometry: Mapping[str, OdometryIncrement | None],
    ) -> set[str]:
        """Robots the window has lost: for ``LOST_AFTER`` epochs in a row every Eq. 1 fix of
        the robot disagreed with the window's last T̂ carried forward by the odometry
        (innovation d² with Eq. 1's own covariance plus T̂'s carried with the increments' noise,
        above ``LOST_GATE_CHI2``), as
        when a robot is carried away while its odometry is missing: the window's robust loss
        would take each fix for an outlier and keep the robot where it was, for good. The
        window then restarts the robot's chain at its fix and the particle filter its belief
        (``window_lost_resets``; the window's and the PF's estimates carry ``reinitialized``,
        every robot's when the PF's reference was reset). A run of disagreements is broken by
        an epoch in which the robot is not checked. When every
        robot checked is lost (two robots: both), the window's reference robot keeps its
        chain."""
        agrees: dict[str, bool] = {}
        for c in constraints:
            prior = self._window_out.get((c.robot_i, c.robot_j))
            ua, ub = odometry.get(c.robot_i), odometry.get(c.robot_j)
            if prior is None or _no_motion_known(ua, ub):
                continue
            assert ua is not None and ub is not None
            # T̂ and its covariance carried into this epoch's frames (with the increments'
            # noise: a 1 s epoch may turn a robot by 85°), against Eq. 1's own covariance
            da, db = np.asarray(ua.delta, float), np.asarray(ub.delta, float)
            pose, (ja, jt, jb) = _carried(da, prior.pose_i_j, db)
            carried = jt @ prior.covariance @ jt.T
            for jac, inc in ((ja, ua), (jb, ub)):
                if inc.covariance is not None:
                    carried += jac @ np.asarray(inc.covariance, float) @ jac.T
            d2 = _innovation_d2(c.pose_i_j.tolist(), pose, (c.own_covariance + carried).tolist())
            if d2 is None:
                continue
            ok = d2 <= LOST_GATE_CHI2
            for robot in (c.robot_i, c.robot_j):
                agrees[robot] = agrees.get(robot, False) or ok
        self._disagreements = {  # in a row: an epoch without a check breaks the run
            r: self._disagreements.get(r, 0) + 1 for r, ok in agrees.items() if not ok
        }
        lost = {r for r in agrees if self._disagreements.get(r, 0) >= LOST_AFTER}
        if lost and lost == set(agrees):
            assert self._window is not None
            keeper = self._window.reference
            lost.discard(keeper if keeper in lost else min(lost, key=list(self.robots).index))
        for robot in lost:
            del self._disagreements[robot]
            self.counters["window_lost_resets"] += 1
        return lost

    def _checked_odometry(
        self, raw: Mapping[str, OdometryIncrement | None]
    ) -> tuple[dict[str, OdometryIncrement | None], set[str]]:
        """Each robot's increment (:func:`_checked_increment`) with its noise
        (:meth:`_with_covariance`); one that is malformed or implausible is counted under
        that reason and treated as missing. Returns the increments and the robots whose
        increment was rejected."""
        out: dict[str, OdometryIncrement | None] = {}
        rejected: set[str] = set()
        for robot in self.robots:
            inc, problem = _checked_increment(raw.get(robot), self.options)
            if problem is not None:
                self.counters[problem] += 1
                rejected.add(robot)
            out[robot] = self._with_covariance(inc)
        return out, rejected

    def _with_covariance(self, inc: OdometryIncrement | None) -> OdometryIncrement | None:
        """The increment with the configured noise where its source gave no covariance:
        σ = σ_time·√duration + σ_motion·|motion| per axis.

        The noise grows with the epoch period at least: an increment cut short because the
        odometry lags (down to zero length) leaves the rest of the motion to the next one.
        """
        if inc is None:
            return inc
        if inc.covariance is not None:
            cov = np.asarray(inc.covariance, dtype=float).reshape(3, 3)
            low = np.diag(cov) < ODOMETRY_VARIANCE_FLOOR
            if not low.any():
                return inc
            self.counters["odometry_variance_floored"] += 1
            cov = cov + np.diag(np.where(low, ODOMETRY_VARIANCE_FLOOR - np.diag(cov), 0.0))
            return OdometryIncrement(inc.delta, cov, inc.discontinuity, inc.duration_s)
        duration = max(inc.duration_s, self.options.epoch_period_s)
        sigma = np.asarray(self.options.odometry_sigma_per_sqrt_s) * math.sqrt(duration)
        rel_t, rel_theta = self.options.odometry_sigma_per_motion
        if rel_t or rel_theta:
            dx, dy, dtheta = inc.delta
            step_m = math.hypot(dx, dy)
            sigma = sigma + np.array([rel_t * step_m, rel_t * step_m, rel_theta * abs(dtheta)])
        covariance = np.diag(np.maximum(sigma**2, ODOMETRY_VARIANCE_FLOOR))
        return OdometryIncrement(inc.delta, covariance, inc.discontinuity, inc.duration_s)

    def _tick(self) -> Callable[[str | None], None]:
        """A stage timer (no-op without a clock): ``tick(stage)`` records the time since the
        last tick, ``tick(None)`` restarts it without recording."""
        self.stage_ms = {}
        if self.clock is None:
            return lambda stage: None
        clock = self.clock
        last = [clock()]

        def tick(stage: str | None) -> None:
            now = clock()
            if stage is not None:
                self.stage_ms[stage] = (now - last[0]) * 1e-6
            last[0] = now

        return tick

    def _emit(
        self,
        out: list[PairEstimate],
        t_ns: int,
        stage: str,
        estimates: Mapping[tuple[str, str], RelativeEstimate],
        ranged: set[tuple[str, str]],
        reinitialized: Collection[str] = (),
        *,
        out_of: Collection[str] = (),
        missing: Collection[str] = (),
    ) -> None:
        """Append the stage's estimates with finite poses; quality: ``no_ranging`` (the pair
        is not in ``ranged``: no Eq. 1 fix this epoch, or for the stages that take the ranges
        no usable range), ``reinitialized`` (a robot in ``reinitialized``: its PF
        belief was redrawn, or its window chain restarted, this epoch), ``odometry_rejected``
        (a robot's increment, in ``out_of``, was rejected),
        ``odometry_missing`` (a robot with odometry, in ``missing``, had no increment: not
        started yet, or silent past the batcher's timeout). After a time reset a stage's first
        estimate of each pair says ``reinitialized`` too, in whatever epoch it comes."""
        seen = None if self._since_reset is None else self._since_reset.setdefault(stage, set())
        for (a, b), rel in estimates.items():
            x, y, theta = np.asarray(rel.pose_i_j, dtype=float).tolist()
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
                continue
            cov = tuple(np.asarray(rel.covariance, dtype=float).ravel().tolist())
            quality = () if (a, b) in ranged else ("no_ranging",)
            first = seen is not None and frozenset((a, b)) not in seen
            if first:
                seen.add(frozenset((a, b)))
            if first or a in reinitialized or b in reinitialized:
                quality += ("reinitialized",)
            if a in out_of or b in out_of:
                quality += ("odometry_rejected",)
            if a in missing or b in missing:
                quality += ("odometry_missing",)
            out.append(PairEstimate(t_ns, a, b, stage, x, y, theta, cov, quality))

    def _ranging(
        self,
        epoch: Epoch,
        odometry: Mapping[str, OdometryIncrement | None],
        out: list[PairEstimate],
    ) -> tuple[list[Constraint], list[PairRanges], list[float], set[tuple[str, str]]]:
        """Eq. 1 for every pair with ranges; usable results become window constraints.

        Returns the constraints, each pair's ranges, each pair's decorrelation scale (epochs
        per correlation time, :meth:`_decorrelation`; a constraint's covariance is inflated
        by it) and the pairs solved.
        """
        constraints: list[Constraint] = []
        pair_ranges: list[PairRanges] = []
        ranged: set[tuple[str, str]] = set()
        sigma = self.options.range_sigma_m
        max_range = self.options.ranging.max_range_m
        for pair in [p for p, t in self._last_t_s.items() if epoch.t_s - t > STALE_RESET_S]:
            del self._last[pair], self._last_t_s[pair]  # back after long: no prior (cold start)
        unmatched: set[tuple[str, str]] = set()
        if len(epoch.ranges) > len(self.pairs) or not self._known_pairs.issuperset(epoch.ranges):
            for pair, batch in epoch.ranges.items():  # robots the pipeline does not know
                if pair not in self._known_pairs:
                    self.counters["ranges_unknown_pair"] += len(batch.range_m)
        for pair in self.pairs:
            batch = epoch.ranges.get(pair)
            if batch is None:
                continue
            a, b = pair
            ra, rb = self.robots[a], self.robots[b]
            # The batcher puts robot a's node first whichever node measured.
            idx_a, idx_b = self._index[a](batch.node_a), self._index[b](batch.node_b)
            known = (idx_a >= 0) & (idx_b >= 0)
            ranges = batch.range_m
            if not known.all():
                self.counters["ranges_unmatched"] += int((~known).sum())
                idx_a, idx_b, ranges = idx_a[known], idx_b[known], ranges[known]
                unmatched.add(pair)
            if self.bias is not None:  # NaN where the measured range was invalid (dropped
                ids_a, ids_b = np.asarray(ra.ids), np.asarray(rb.ids)  # and counted)
                ranges = self.bias.correct(
                    ids_a[idx_a], ids_b[idx_b], ranges, self._last.get(pair), max_range
                )
            pair_ranges.append(
                PairRanges(a, b, ra.positions, rb.positions, idx_a, idx_b, ranges, sigma)
            )
        problems = [
            RangingProblem(
                pr.nodes_i,
                pr.nodes_j,
                pr.idx_i,
                pr.idx_j,
                pr.range_m,
                pr.sigma_m,
                self._last.get((pr.robot_i, pr.robot_j)),
            )
            for pr in pair_ranges
        ]
        scales = [
            self._decorrelation(
                odometry.get(pr.robot_i), odometry.get(pr.robot_j), pr.robot_i, pr.robot_j
            )
            for pr in pair_ranges
        ]
        results = solve_relative_poses(problems, self.options.ranging) if problems else []
        for pr, scale, result in zip(pair_ranges, scales, results, strict=True):
            a, b = pr.robot_i, pr.robot_j
            bits = result.flags  # ranges of unknown nodes were dropped before Eq. 1 too
            flags = _flag_names(
                bits | RangingQuality.INVALID_RANGES_DROPPED if (a, b) in unmatched else bits
            )
            for name in flags:
                self.counters[f"ranging_{name}"] += 1
            if result.pose is None:
                continue
            if "ranging" in self.options.stages:
                cov = tuple(result.covariance.ravel().tolist())
                x, y, theta = result.pose.tolist()
                out.append(PairEstimate(epoch.t_ns, a, b, "ranging", x, y, theta, cov, flags))
            if result.ok and not result.flags & RangingQuality.MIRROR_AMBIGUOUS:
                # the next warm start (and facing for the bias): not a fix that may be the
                # mirror image, which would hold Eq. 1 in the mirror's basin
                self._last[(a, b)] = result.pose
                self._last_t_s[(a, b)] = epoch.t_s
                ranged.add((a, b))
                constraints.append(Constraint(a, b, result.pose, result.covariance * scale, scale))
        return constraints, pair_ranges, scales, ranged

    def _decorrelation(
        self, ua: OdometryIncrement | None, ub: OdometryIncrement | None, a: str, b: str
    ) -> float:
        """Epochs per correlation time of the Eq. 1 errors of pair (a, b); 1 without odometry
        on both robots (then nothing carries the information between epochs)."""
        opts = self.options
        if ua is None or ub is None:
            return 1.0
        if opts.ranging_correlation_s is not None:
            return max(1.0, opts.ranging_correlation_s / opts.epoch_period_s)
        v2 = 0.0
        for inc, robot in ((ua, a), (ub, b)):
            dx, dy, dth = (float(v) for v in inc.delta)
            dur = max(inc.duration_s, opts.epoch_period_s)
            v2 += (dx * dx + dy * dy + dth * dth * self._node_radius2[robot]) / (dur * dur)
        length = opts.ranging.correlation_length_m
        t_s = min(
            math.sqrt(2.0 * math.pi) * length / max(math.sqrt(v2), 1e-6),
            opts.ranging_correlation_max_s,
        )
        return max(1.0, t_s / opts.epoch_period_s)

    def _odometry(
        self,
        odometry: Mapping[str, OdometryIncrement | None],
        constraints: Sequence[Constraint],
    ) -> tuple[dict[tuple[str, str], RelativeEstimate], set[str]]:
        """Dead reckoning T_i_j ← u_i^-1 · T_i_j · u_j from each pair's first Eq. 1 fix; and
        the robots of the pairs restarted this epoch (their estimates say ``reinitialized``).

        A pair whose robot has no increment this epoch (none, a discontinuity, or one
        rejected) cannot be dead-reckoned across it: it restarts from its next fix
        (``odometry_restarts``).
        """
        broken = {r for r, inc in odometry.items() if inc is None or inc.discontinuity}
        for pair in [p for p in self._dead_reckoning if broken & set(p)]:
            del self._dead_reckoning[pair]
            self.counters["odometry_restarts"] += 1
        started = set()
        restarted: set[str] = set()
        for c in constraints:
            pair = (c.robot_i, c.robot_j)
            if pair not in self._dead_reckoning:  # a first fix: Eq. 1's own covariance
                pose = np.asarray(c.pose_i_j, float)
                cov = np.asarray(c.own_covariance, float)
                self._dead_reckoning[pair] = (pose, cov)
                started.add(pair)
                if pair in self._dead_reckoned:  # a chain before: a restart
                    restarted.update(pair)
                self._dead_reckoned.add(pair)
        out = {}
        for (a, b), (pose, cov) in list(self._dead_reckoning.items()):
            if (a, b) not in started:
                ua, ub = odometry[a], odometry[b]
                assert ua is not None and ub is not None  # pairs with a broken robot are gone
                da, db = np.asarray(ua.delta, float), np.asarray(ub.delta, float)
                new = compose(compose(inverse(da), pose), db)
                ja, jt, jb = _carried(da, pose, db)[1]
                qa, qb = np.asarray(ua.covariance, float), np.asarray(ub.covariance, float)
                cov = jt @ cov @ jt.T + ja @ qa @ ja.T + jb @ qb @ jb.T
                pose = new
                self._dead_reckoning[(a, b)] = (pose, cov)
            out[(a, b)] = RelativeEstimate(pose, cov)
        return out, restarted


def window_measurements(
    window_out: Mapping[tuple[str, str], RelativeEstimate] | None,
    reference: str,
    order: Sequence[str],
    mode: str,
) -> Mapping[tuple[str, str], RelativeEstimate]:
    """The window's T̂ that weigh the PF (``pf_window_pairs``): with "tree", one pair per
    robot (:func:`spanning_pairs` from the PF's reference) while the reference is in the
    window; every pair otherwise (a window restarted without it, or "all"), since the PF's
    lost rule tells a lost robot from its peer by a second pair."""
    if not window_out:
        return {}
    if mode == "tree" and any(reference in pair for pair in window_out):
        return spanning_pairs(window_out, reference, order)
    return window_out


def spanning_pairs(
    pairs: Mapping[tuple[str, str], RelativeEstimate], root: str, order: Sequence[str]
) -> dict[tuple[str, str], RelativeEstimate]:
    """A spanning forest of ``pairs`` (Eq. 5-6's measurements from the window's T̂), one
    pair per robot: breadth first from ``root`` (the PF's reference), then from the first
    robot in ``order`` of every part that does not hold it; neighbours in ``order``."""
    rank = {r: k for k, r in enumerate(order)}
    neighbours: dict[str, list[tuple[int, str, tuple[str, str]]]] = {}
    for pair in pairs:
        a, b = pair
        neighbours.setdefault(a, []).append((rank[b], b, pair))
        neighbours.setdefault(b, []).append((rank[a], a, pair))
    starts = ([root] if root in neighbours else []) + sorted(neighbours, key=rank.__getitem__)
    out: dict[tuple[str, str], RelativeEstimate] = {}
    seen: set[str] = set()
    for start in starts:
        if start in seen:
            continue
        seen.add(start)
        frontier = [start]
        while frontier:
            nxt = []
            for robot in frontier:
                for _, peer, pair in sorted(neighbours[robot]):
                    if peer not in seen:
                        seen.add(peer)
                        out[pair] = pairs[pair]
                        nxt.append(peer)
            frontier = nxt
    return out


def _node_index(ids: Sequence[int]) -> Callable[[np.ndarray], np.ndarray]:
    """Node id array -> index into the robot's node array (-1 for an id it does not have)."""
    table = np.full(max(ids, default=-1) + 2, -1, dtype=np.intp)
    table[list(ids)] = np.arange(len(ids))

    def lookup(node_ids: np.ndarray) -> np.ndarray:
        return table[np.minimum(np.maximum(node_ids, -1), table.size - 1)]  # np.clip is slower

    return lookup


# The window has lost a robot when for LOST_AFTER epochs in a row none of its Eq. 1 fixes is
# within χ²(3) at 1 − 1e-4 of T̂ (the particle filter's gate for a lost belief).
LOST_GATE_CHI2 = 21.108
LOST_AFTER = 3
# A robot back after this long without an Eq. 1 fix (gone for minutes) is re-initialized
# without a prior: Eq. 1 cold-starts, the window restarts its chain (``stale_resets``), and
# the tight window and the particle filter forget it (estimates: ``reinitialized``).
STALE_RESET_S = 60.0
# An epoch this much before the previous one starts a new timeline (Pipeline.range_epoch),
# as does one back to within TIME_JUMP_NS (the batcher's max_jump) after the epoch before a
# jump ahead of more than that.
TIME_RESET_NS = int(STALE_RESET_S * 1e9)
TIME_JUMP_NS = 10_000_000_000
# The smallest variance an odometry increment may claim on each axis (σ 0.7 mm, 0.7 mrad per
# increment): odometry far more certain than the window's (decorrelated) Eq. 1 constraints
# makes iSAM2's Cholesky find the window indeterminate, and it restarted every other epoch
# (σ 0.003 per √s at 50 Hz did; a driver's 1e-12, a config σ of 0 always did).
ODOMETRY_VARIANCE_FLOOR = 5e-7


def _innovation_d2(
    measured: list[float], predicted: list[float], cov: list[list[float]]
) -> float | None:
    """eᵀ C⁻¹ e of e = measured − predicted (θ wrapped) for a symmetric 3×3 C on Python
    floats (adjugate); None when C is not positive definite or anything is not finite."""
    e0, e1 = measured[0] - predicted[0], measured[1] - predicted[1]
    e2 = (measured[2] - predicted[2] + math.pi) % (2.0 * math.pi) - math.pi
    (a, b, c), (_, d, e), (_, _, f) = cov
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    if not (a > 0.0 and c22 > 0.0 and det > 0.0):
        return None
    quad = (
        c00 * e0 * e0 + c11 * e1 * e1 + c22 * e2 * e2
        + 2.0 * (c01 * e0 * e1 + c02 * e0 * e2 + c12 * e1 * e2)
    )  # fmt: skip
    d2 = quad / det
    return d2 if math.isfinite(d2) else None


def _with_ranges(ranged: RangedEpoch, max_range_m: float) -> set[tuple[str, str]]:
    """The pairs with a range the stages that take the ranges use this epoch (by their own
    check, :func:`valid_pair_ranges`)."""
    return {
        (pr.robot_i, pr.robot_j)
        for pr in ranged.pair_ranges
        if valid_pair_ranges(pr, (pr.robot_i, pr.robot_j), max_range_m)[0] is not None
    }


def _no_motion_known(*increments: OdometryIncrement | None) -> bool:
    """Whether some increment is missing or breaks the chain (nothing carries T̂ forward)."""
    return any(inc is None or inc.discontinuity for inc in increments)


def _checked_increment(
    inc: OdometryIncrement | None, opts: PipelineOptions
) -> tuple[OdometryIncrement | None, str | None]:
    """The increment in the forms the stages read (motion (3,), covariance 3×3 or None,
    duration a float) and None; or None and why it cannot be used (``odometry_invalid``: a
    non-finite motion or duration, or a covariance that is not symmetric positive definite;
    ``odometry_implausible``: faster than ``odometry_max_speed``, or with a standard deviation
    above that bound, i.e. no information the speed bound does not give).

    The checks take any shape that reshapes to those forms (a flat 9-element covariance, a
    (1, 3) motion), which had then failed the lost gate's and the decorrelation's arithmetic.
    A discontinuous increment carries no motion to check (no chain uses it): an unusable
    motion or duration reads zero, an unusable covariance none."""
    if inc is None:
        return None, None
    delta = _valid_pose(inc.delta)
    try:
        duration = float(inc.duration_s)
    except (TypeError, ValueError):
        duration = math.nan
    duration_ok = math.isfinite(duration) and duration >= 0.0
    cov = None if inc.covariance is None else _valid_covariance(inc.covariance, True)
    if inc.discontinuity:
        motion = np.zeros(3) if delta is None else delta
        return OdometryIncrement(motion, cov, True, duration if duration_ok else 0.0), None
    if delta is None or not duration_ok or (inc.covariance is not None and cov is None):
        return None, "odometry_invalid"
    dt = max(duration, opts.epoch_period_s)
    dx, dy, dtheta = delta.tolist()
    max_v, max_w = opts.odometry_max_speed
    if math.hypot(dx, dy) > max_v * dt or abs(dtheta) > max_w * dt:
        return None, "odometry_implausible"
    if cov is not None:
        (vx, _, _), (_, vy, _), (_, _, vt) = cov.tolist()
        bound_xy, bound_t = (max_v * dt) ** 2, (max_w * dt) ** 2
        if vx > bound_xy or vy > bound_xy or vt > bound_t:
            return None, "odometry_implausible"
    raw_cov = inc.covariance
    if (
        isinstance(inc.delta, np.ndarray)
        and inc.delta.shape == (3,)
        and (raw_cov is None or (isinstance(raw_cov, np.ndarray) and raw_cov.shape == (3, 3)))
        and isinstance(inc.duration_s, float)
    ):
        return inc, None  # already in the stages' forms (the batcher's): no per-epoch copy
    return OdometryIncrement(delta, cov, False, duration), None


def _carried(
    da: np.ndarray, pose: np.ndarray, db: np.ndarray
) -> tuple[list[float], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """T_i_j carried over one epoch's odometry, u_a⁻¹ · T · u_b (θ not wrapped), and its
    Jacobians in (x, y, θ) with respect to u_a, T and u_b (3×3 each).

    With q = T · u_b and r = u_a⁻¹ · q: r_xy = R(−θ_a)·(q_xy − a_xy), r_θ = θ_T + θ_b − θ_a.
    """
    (ax, ay, at), (tx, ty, tt), (bx, by, bt) = da.tolist(), pose.tolist(), db.tolist()
    ct, st, ca, sa = math.cos(tt), math.sin(tt), math.cos(at), math.sin(at)
    qx, qy = tx + ct * bx - st * by - ax, ty + st * bx + ct * by - ay
    rx, ry = ca * qx + sa * qy, ca * qy - sa * qx
    gx, gy = -st * bx - ct * by, ct * bx - st * by  # ∂q_xy/∂θ_T
    c, s = math.cos(tt - at), math.sin(tt - at)
    j_a = np.array([[-ca, -sa, ry], [sa, -ca, -rx], [0.0, 0.0, -1.0]])
    j_t = np.array([[ca, sa, ca * gx + sa * gy], [-sa, ca, ca * gy - sa * gx], [0.0, 0.0, 1.0]])
    j_b = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return [rx, ry, tt + bt - at], (j_a, j_t, j_b)
