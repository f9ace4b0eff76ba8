"""Tables I and II of Cao et al., rerun on the simulator's paper presets through the pipeline.

A scenario is simulated (:func:`sim.session.simulate`), its device bytes are decoded and batched
by :class:`runtime.session.Session` (the real decoders and batcher) and the epochs are kept, so
that every method of a table runs on the same epochs:

- "odometry": dead reckoning of every robot from its true initial pose with the odometry the
  devices report (the paper's "Odometry" row);
- "ranging" (Eq. 1), "window_<w>" (Eq. 2, loosely coupled, window of w epochs), "tight",
  "range_pf" (reference [10]) and "pf" (Eq. 3-6 with the optimized pose, window 30): the
  estimates of :class:`runtime.estimator.pipeline.Pipeline` for those stages.

Errors: translation ‖t̂ − t‖ (m) and rotation |wrap(θ̂ − θ)| (deg) per epoch, summarized as
mean ± std, which is what the paper's tables show although its text says "MSE". Table I is
about T_robot2_robot1 (robot1 in the static robot2's frame); Table II pools all three pairs.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from runtime.batching import Epoch
from runtime.config import FleetConfig
from runtime.estimator.bias import RangeBiasModel, select_constant_bias
from runtime.estimator.estimates import PairEstimate
from runtime.estimator.pipeline import Pipeline, PipelineOptions, RobotNodes
from runtime.evaluation import ErrorStats, TruthTrack, relative_pose_errors
from runtime.experiments.stages import StageRunner, percentiles
from runtime.geometry import between, compose, inverse
from runtime.session import Session
from sim.scenario import Scenario, load_scenario
from sim.session import HOST_BASE_NS, simulate
from sim.session import Session as SimSession

SPACINGS_M = (0.3, 0.5, 0.7)
TABLE_I_WINDOWS = (5, 30, 80, 160)
PF_WINDOW = 30

# Table I of the paper: spacing -> method -> ((trans. mean, std) m, (rot. mean, std) deg).
PAPER_TABLE_I: dict[float, dict[str, tuple[tuple[float, float], tuple[float, float]]]] = {
    0.3: {
        "odometry": ((0.96, 0.43), (10.01, 4.54)),
        "ranging": ((0.48, 0.26), (7.57, 5.57)),
        "window_5": ((0.42, 0.18), (7.02, 5.53)),
        "window_30": ((0.38, 0.14), (4.46, 2.24)),
        "window_80": ((0.33, 0.11), (2.99, 2.33)),
        "window_160": ((0.37, 0.18), (3.49, 1.86)),
        "range_pf": ((0.35, 0.20), (5.31, 3.91)),
        "pf": ((0.25, 0.10), (2.91, 2.76)),
    },
    0.5: {
        "odometry": ((0.79, 0.32), (6.27, 3.54)),
        "ranging": ((0.39, 0.24), (5.27, 4.34)),
        "window_5": ((0.35, 0.17), (4.77, 4.15)),
        "window_30": ((0.33, 0.13), (3.75, 2.36)),
        "window_80": ((0.30, 0.10), (2.55, 2.06)),
        "window_160": ((0.30, 0.14), (2.91, 1.76)),
        "range_pf": ((0.49, 0.23), (6.26, 3.84)),
        "pf": ((0.22, 0.10), (2.70, 2.27)),
    },
    0.7: {
        "odometry": ((0.62, 0.23), (3.71, 2.38)),
        "ranging": ((0.37, 0.22), (5.05, 3.63)),
        "window_5": ((0.33, 0.18), (4.69, 3.95)),
        "window_30": ((0.32, 0.13), (3.19, 2.63)),
        "window_80": ((0.30, 0.12), (2.35, 2.56)),
        "window_160": ((0.31, 0.15), (3.09, 2.34)),
        "range_pf": ((0.35, 0.22), (4.84, 3.12)),
        "pf": ((0.25, 0.09), (2.02, 1.47)),
    },
}

# Table II of the paper: method -> (trans. m, rot. deg, consumed time ms or None); no std given.
PAPER_TABLE_II: dict[str, tuple[float, float, float | None]] = {
    "odometry": (1.466, 22.076, None),
    "ranging": (0.528, 7.413, 21.0),
    "window_30": (0.424, 5.648, 41.0),
    "range_pf": (0.534, 7.234, 44.0),
    "pf": (0.312, 4.903, 86.0),
}

LABELS: dict[str, str] = {
    "odometry": "Odometry",
    "ranging": "Pose est. with ranging (Eq. 1)",
    "window_5": "Pose opt. with odom. (w=5)",
    "window_30": "Pose opt. with odom. (w=30)",
    "window_80": "Pose opt. with odom. (w=80)",
    "window_160": "Pose opt. with odom. (w=160)",
    "tight": "Tightly-coupled window (w=30)",
    "range_pf": "PF with UWB rangings [10]",
    "pf": "PF with optimized pose (Eq. 3-6)",
    "window_cal": "Ours: window (w=30), calibrated range bias",
    "pf_cal": "Ours: covariance-weighted PF (default final stage), calibrated range bias",
}

TABLE_I_METHODS = (
    "odometry",
    "ranging",
    "window_5",
    "window_30",
    "window_80",
    "window_160",
    "tight",
    "range_pf",
    "pf",
    "window_cal",
    "pf_cal",
)
TABLE_II_METHODS = (
    "odometry",
    "ranging",
    "window_30",
    "tight",
    "range_pf",
    "pf",
    "window_cal",
    "pf_cal",
)

# Which timed stages add up to a Table II method's consumed time. The paper's 86 ms for its
# PF row is its window's 41 ms plus its particle filter's 45 ms (the text below Table II), so
# ours adds the same two stages; its other rows are one stage each.
_TIMED_STAGES: dict[str, tuple[str, ...]] = {
    "ranging": ("ranging",),
    "window_30": ("window",),
    "tight": ("tight",),
    "range_pf": ("range_pf",),
    "pf": ("window", "pf"),
}


def _method_timing(
    times_ms: dict[str, list[float]], stages: tuple[str, ...], skip: int
) -> dict[str, float] | None:
    """Percentiles of the per-epoch sum of ``stages``' times, None when one was not timed."""
    if not stages or any(s not in times_ms for s in stages):
        return None
    per_epoch = np.sum([np.asarray(times_ms[s], dtype=float) for s in stages], axis=0)
    return percentiles(per_epoch.tolist(), skip)


@dataclass(frozen=True)
class MethodRow:
    """One row of a table: our error statistics beside the paper's."""

    method: str
    n: int
    trans_mean_m: float
    trans_std_m: float
    rot_mean_deg: float
    rot_std_deg: float
    paper_trans_m: tuple[float, float | None] | None = None
    paper_rot_deg: tuple[float, float | None] | None = None
    ms_per_epoch_p50: float | None = None
    ms_per_epoch_p99: float | None = None
    paper_ms: float | None = None

    @property
    def label(self) -> str:
        return LABELS.get(self.method, self.method)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""
        out: dict[str, Any] = {"method": self.method, "label": self.label}
        for f in fields(self):
            if f.name == "method":
                continue
            v = getattr(self, f.name)
            out[f.name] = None if isinstance(v, float) and not math.isfinite(v) else v
        return out


@dataclass
class RecordedRun:
    """A simulated scenario decoded into epochs, with its truth and odometry tracks."""

    scenario: Scenario
    seed: int
    sim: SimSession
    config: FleetConfig
    robots: dict[str, RobotNodes]
    epochs: list[Epoch]
    truth: dict[str, TruthTrack]
    odometry: dict[str, TruthTrack]


class _EpochRecorder:
    """Stands in for the Session's pipeline: keeps every epoch the batcher emits."""

    def __init__(self) -> None:
        self.epochs: list[Epoch] = []

    def process_stages(self, epoch: Epoch) -> Iterator[list[PairEstimate]]:
        self.epochs.append(epoch)
        return iter(())


def _time_ordered(sim: SimSession) -> list[tuple[str, int, bytes]]:
    chunks = [(t, name, data) for name, d in sim.devices.items() for t, data in d.chunks]
    chunks.sort(key=lambda c: c[0])
    return [(name, t, data) for t, name, data in chunks]


def decode_epochs(
    config: FleetConfig, chunks: Iterable[tuple[str, int, bytes]]
) -> tuple[dict[str, RobotNodes], list[Epoch]]:
    """Raw ``(device, host_time_ns, bytes)`` chunks → epochs, through a real :class:`Session`
    (its decoders and batcher; its pipeline is replaced by a recorder)."""
    session = Session(config)
    robots = dict(session.pipeline.robots)
    recorder = _EpochRecorder()
    session.pipeline = recorder  # type: ignore[assignment]
    session.feed_all(chunks)
    return robots, recorder.epochs


def record(scenario: Scenario, seed: int) -> RecordedRun:
    """Simulate ``scenario`` and decode its device bytes into epochs through a real Session."""
    sim = simulate(scenario, seed=seed)
    config = sim.fleet_config("/dev/null")
    robots, epochs = decode_epochs(config, _time_ordered(sim))
    base_s = HOST_BASE_NS * 1e-9
    truth = {r: TruthTrack(base_s + tr.t_s, tr.pose) for r, tr in sim.trajectories.items()}
    odometry = {r: TruthTrack(base_s + o.t_s, o.pose) for r, o in sim.odometry.items()}
    return RecordedRun(scenario, seed, sim, config, robots, epochs, truth, odometry)


def pipeline_options(**values: Any) -> PipelineOptions:
    """PipelineOptions with the given fields; fields this Pipeline does not have are dropped."""
    known = {f.name for f in fields(PipelineOptions)}
    return replace(PipelineOptions(), **{k: v for k, v in values.items() if k in known})


def run_pipeline(
    robots: dict[str, RobotNodes],
    epochs: list[Epoch],
    options: PipelineOptions,
    seed: int,
    bias: RangeBiasModel | None = None,
) -> list[PairEstimate]:
    """All ``epochs`` through a fresh :class:`Pipeline` (with a range-bias model if given)."""
    pipe = Pipeline(robots, options, seed=seed, bias=bias)
    out: list[PairEstimate] = []
    for epoch in epochs:
        out += pipe.process(epoch)
    return out


@dataclass(frozen=True)
class Track:
    """Estimates of T_i_j of one method for one pair: times (host s) and poses (N, 3)."""

    t_s: np.ndarray
    poses: np.ndarray


def tracks_by_method(
    estimates: list[PairEstimate], rename: dict[str, str]
) -> dict[str, dict[tuple[str, str], Track]]:
    """Group pipeline estimates as method -> (robot_i, robot_j) -> track; stage names are
    mapped through ``rename`` (stages not in it are dropped)."""
    acc: dict[str, dict[tuple[str, str], list[tuple[float, float, float, float]]]] = {}
    for e in estimates:
        method = rename.get(e.stage)
        if method is None:
            continue
        acc.setdefault(method, {}).setdefault((e.robot_i, e.robot_j), []).append(
            (e.t_s, e.x_m, e.y_m, e.theta_rad)
        )
    out: dict[str, dict[tuple[str, str], Track]] = {}
    for method, pairs in acc.items():
        out[method] = {}
        for pair, rows in pairs.items():
            a = np.asarray(rows, dtype=float)
            out[method][pair] = Track(a[:, 0], a[:, 1:4])
    return out


def odometry_tracks(run: RecordedRun) -> dict[tuple[str, str], Track]:
    """Dead reckoning T_i_j at every epoch from the true poses at the first epoch.

    T̂_w_r(t) = T_w_r(t0) · O_r(t0)^-1 · O_r(t), with O_r the reported odometry pose and t0
    the first epoch that every robot's odometry covers.
    """
    t = np.array([e.t_s for e in run.epochs])
    ids = sorted(run.robots)
    first = max(run.odometry[r].times_s[0] for r in ids)
    last = min(run.odometry[r].times_s[-1] for r in ids)
    t = t[(t >= first) & (t <= last)]
    world = {}
    for r in ids:
        start = run.truth[r].pose_at(t[:1])[0]
        odo = run.odometry[r].pose_at(t)
        world[r] = compose(start, between(np.broadcast_to(odo[0], odo.shape), odo))
    out = {}
    for n, a in enumerate(ids):
        for b in ids[n + 1 :]:
            rel = between(world[a], world[b])
            ok = np.all(np.isfinite(rel), axis=1)
            out[(a, b)] = Track(t[ok], rel[ok])
    return out


def pair_errors(
    track: Track, truth: dict[str, TruthTrack], pair: tuple[str, str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, translation errors (m) and rotation errors (rad) of a track of T_i_j."""
    true = between(truth[pair[0]].pose_at(track.t_s), truth[pair[1]].pose_at(track.t_s))
    ok = np.all(np.isfinite(true), axis=1)
    trans, rot = relative_pose_errors(track.poses[ok], true[ok])
    return track.t_s[ok], trans, rot


def inverted(track: Track) -> Track:
    """The track of T_j_i from that of T_i_j."""
    return Track(track.t_s, inverse(track.poses))


@dataclass
class TableResult:
    """A table's rows plus what the plots need (tracks and errors per method)."""

    name: str
    rows: list[MethodRow]
    tracks: dict[str, dict[tuple[str, str], Track]]
    run: RecordedRun
    missing: list[str]
    timing_ms: dict[str, dict[str, float]] = field(default_factory=dict)


def _stats(tracks: dict[tuple[str, str], Track], truth: dict[str, TruthTrack]) -> ErrorStats:
    parts = [pair_errors(tr, truth, pair) for pair, tr in sorted(tracks.items())]
    trans = np.concatenate([p[1] for p in parts]) if parts else np.empty(0)
    rot = np.concatenate([p[2] for p in parts]) if parts else np.empty(0)
    return ErrorStats.from_errors(trans, rot)


def _row(method: str, stats: ErrorStats, **paper: Any) -> MethodRow:
    return MethodRow(
        method,
        stats.n,
        stats.trans_mean_m,
        stats.trans_std_m,
        stats.rot_mean_deg,
        stats.rot_std_deg,
        **paper,
    )


def _all_methods(
    run: RecordedRun, windows: tuple[int, ...], seed: int
) -> tuple[dict[str, dict[tuple[str, str], Track]], StageRunner]:
    """Every method of the tables on one recorded run, and the clocked run of the main
    pipeline (all stages, window 30) with its per-stage times."""
    main = pipeline_options(  # the paper's PF (fixed λ) for its row
        stages=("ranging", "window", "tight", "range_pf", "pf"),
        window=PF_WINDOW,
        particles=500,
        pf_use_covariance=False,
        pf_odometry_noise=False,
    )
    rename = {"ranging": "ranging", "window": f"window_{PF_WINDOW}"}
    rename |= {"tight": "tight", "range_pf": "range_pf", "pf": "pf"}
    runner = StageRunner(run.robots, main, seed=seed)
    estimates: list[PairEstimate] = []
    for epoch in run.epochs:
        estimates += runner.process(epoch)
    methods = tracks_by_method(estimates, rename)
    for w in windows:
        if w == PF_WINDOW:
            continue
        opts = pipeline_options(stages=("ranging", "window"), window=w)
        estimates = run_pipeline(run.robots, run.epochs, opts, seed)
        methods |= tracks_by_method(estimates, {"window": f"window_{w}"})
    methods["odometry"] = odometry_tracks(run)
    opts = pipeline_options(stages=("window", "pf"), window=PF_WINDOW, particles=500)
    pipe = Pipeline(run.robots, opts, seed=seed, bias=calibration_bias(run.scenario, seed))
    estimates = [e for epoch in run.epochs for e in pipe.process(epoch)]
    methods |= tracks_by_method(estimates, {"window": "window_cal", "pf": "pf_cal"})
    return methods, runner


CALIBRATION_S = 60.0


def calibration_bias(scenario: Scenario, seed: int) -> RangeBiasModel:
    """Constant range bias, measured as a calibration would measure it.

    Two separate ``CALIBRATION_S`` sessions of the same scenario with other seeds (each with
    its own multipath field and noise) are compared with their ground truth, as motion
    capture or tape-measured poses allow (docs/calibration.md); nothing of the evaluated run
    is used, and only ranges between robots count (the estimator uses no other). The
    granularity (one constant, per node, per node pair) is the one whose fit on the first
    session predicts the second best (:func:`runtime.estimator.bias.select_constant_bias`);
    it is then fitted on both.
    """
    local, peer, err, held_out = [], [], [], []
    for n, cal_seed in enumerate((seed + 1000, seed + 2000)):
        cal = simulate(scenario.with_duration(CALIBRATION_S), seed=cal_seed)
        ids = np.asarray(cal.uwb.layout.node_ids)
        owner = np.asarray(cal.uwb.layout.robot_ids)
        for node in cal.uwb.nodes:
            # ranges between robots only: the batcher drops a robot's ranges to its own
            # nodes (ranges_intra_robot), and their errors differ (own-body NLOS)
            ok = node.valid & np.isfinite(node.measured_m) & (owner != node.robot)[None, :]
            rows, cols = np.nonzero(ok)
            local.append(np.full(rows.size, node.node_id))
            peer.append(ids[cols])
            err.append(node.measured_m[ok] - node.true_m[ok])
            held_out.append(np.full(rows.size, n == 1))
    return select_constant_bias(
        np.concatenate(local), np.concatenate(peer), np.concatenate(err), np.concatenate(held_out)
    ).model


def table1(
    spacing_m: float,
    *,
    duration_s: float | None = None,
    seed: int = 0,
    windows: tuple[int, ...] = TABLE_I_WINDOWS,
) -> TableResult:
    """Table I for one node spacing: every method's error of T_robot2_robot1."""
    scenario = load_scenario(f"paper_tc1_{spacing_m}")
    if duration_s is not None:
        scenario = scenario.with_duration(duration_s)
    run = record(scenario, seed)
    methods, _ = _all_methods(run, windows, seed)
    # robot1 with respect to robot2, as the paper reports it
    tracks = {
        m: {("robot2", "robot1"): inverted(t[("robot1", "robot2")])}
        for m, t in methods.items()
        if ("robot1", "robot2") in t
    }
    paper = PAPER_TABLE_I[spacing_m]
    wanted = [
        m
        for m in TABLE_I_METHODS
        if not m[7:].isdigit() or int(m[7:]) in windows  # window_<w>: only the sizes asked for
    ]
    rows = [
        _row(
            m,
            _stats(tracks[m], run.truth),
            paper_trans_m=paper[m][0] if m in paper else None,
            paper_rot_deg=paper[m][1] if m in paper else None,
        )
        for m in wanted
        if m in tracks
    ]
    return TableResult(
        f"table1_{spacing_m}", rows, tracks, run, [m for m in wanted if m not in tracks]
    )


def table2(*, duration_s: float | None = None, seed: int = 0) -> TableResult:
    """Table II: errors pooled over the three pairs, and per-epoch time per stage.

    Stage times are this thread's CPU time per epoch in the clocked run of the pipeline with
    every stage (:class:`StageRunner`), after the first window of epochs.
    """
    scenario = load_scenario("paper_tc2")
    if duration_s is not None:
        scenario = scenario.with_duration(duration_s)
    run = record(scenario, seed)
    tracks, runner = _all_methods(run, (PF_WINDOW,), seed)
    skip = min(PF_WINDOW, len(runner.total_ms) // 2)
    rows = []
    for m in TABLE_II_METHODS:
        if m not in tracks:
            continue
        paper = PAPER_TABLE_II.get(m)
        timing = _method_timing(runner.times_ms, _TIMED_STAGES.get(m, ()), skip)
        rows.append(
            _row(
                m,
                _stats(tracks[m], run.truth),
                paper_trans_m=None if paper is None else (paper[0], None),
                paper_rot_deg=None if paper is None else (paper[1], None),
                ms_per_epoch_p50=None if timing is None else timing["p50"],
                ms_per_epoch_p99=None if timing is None else timing["p99"],
                paper_ms=None if paper is None else paper[2],
            )
        )
    timing = {s: percentiles(t, skip) for s, t in runner.times_ms.items()}
    timing["total"] = percentiles(runner.total_ms, skip)
    missing = [m for m in TABLE_II_METHODS if m not in tracks]
    return TableResult("table2", rows, tracks, run, missing, timing)


def _pm(mean: float, std: float | None, digits: int) -> str:
    if mean is None or not math.isfinite(mean):
        return "—"
    if std is None or not math.isfinite(std):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _paper(value: tuple[float, float | None] | None, digits: int) -> str:
    return "—" if value is None else _pm(value[0], value[1], digits)


def format_table1(results: dict[float, TableResult]) -> str:
    """Markdown: Table I with our mean ± std beside the paper's for every spacing."""
    spacings = list(results)
    head = "| approach |" + "".join(
        f" {s} m trans. ours (m) | paper | rot. ours (°) | paper |" for s in spacings
    )
    lines = [head, "|---|" + "---|---|---|---|" * len(spacings)]
    methods = [m for m in TABLE_I_METHODS if any(m in r.tracks for r in results.values())]
    for m in methods:
        cells = []
        for s in spacings:
            row = next((r for r in results[s].rows if r.method == m), None)
            if row is None:
                cells += ["—", "—", "—", "—"]
                continue
            cells += [
                _pm(row.trans_mean_m, row.trans_std_m, 3),
                _paper(row.paper_trans_m, 2),
                _pm(row.rot_mean_deg, row.rot_std_deg, 2),
                _paper(row.paper_rot_deg, 2),
            ]
        lines.append(f"| {LABELS[m]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ranging_ratios(results: dict[float, TableResult]) -> dict[float, tuple[float, float]]:
    """Our per-epoch ranging error over the paper's (translation, rotation), per spacing."""
    out = {}
    for s, r in results.items():
        row = next((x for x in r.rows if x.method == "ranging"), None)
        if row is not None and row.paper_trans_m and row.paper_rot_deg:
            out[s] = (
                row.trans_mean_m / row.paper_trans_m[0],
                row.rot_mean_deg / row.paper_rot_deg[0],
            )
    return out


def format_table2(result: TableResult) -> str:
    """Markdown: Table II, our mean ± std and per-epoch stage time beside the paper's."""
    lines = [
        "| approach | trans. ours (m) | paper | rot. ours (°) | paper "
        "| time ours p50 / p99 (ms) | paper (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in result.rows:
        ours_ms = (
            "—"
            if row.ms_per_epoch_p50 is None
            else f"{row.ms_per_epoch_p50:.2f} / {row.ms_per_epoch_p99:.2f}"
        )
        paper_ms = "—" if row.paper_ms is None else f"{row.paper_ms:.0f}"
        lines.append(
            f"| {row.label} | {_pm(row.trans_mean_m, row.trans_std_m, 3)} | "
            f"{_paper(row.paper_trans_m, 3)} | {_pm(row.rot_mean_deg, row.rot_std_deg, 2)} | "
            f"{_paper(row.paper_rot_deg, 3)} | {ours_ms} | {paper_ms} |"
        )
    return "\n".join(lines)
