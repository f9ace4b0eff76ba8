"""MURP trials (13-15 by default) through every pipeline stage, all three pairs, against truth.

A trial is converted by :func:`runtime.datasets.murp.write_trial_recording` (the
``relpose dataset murp`` command) into a recording and fleet config; the recording's device
bytes are decoded into epochs by a real :class:`runtime.session.Session`, run through a
:class:`runtime.estimator.pipeline.Pipeline` with all stages, and every estimate is compared
with the ``/truth/<robot>`` channel: mean ± std and RMSE of translation (m) and rotation (°) per
stage and pair, and the number of epochs after the first window without an estimate.
:func:`evaluate_recording` works on any recording with truth (tests use a simulated one).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration.files import combined_bias_model, fleet_node_robots, resolve_calibrations
from drivers.recording import RecordingReader
from runtime.batching import Epoch
from runtime.config import parse_fleet_config
from runtime.estimator.estimates import STAGES, PairEstimate
from runtime.evaluation import ErrorStats, TruthTrack, truth_from_messages
from runtime.experiments.tables import Track, decode_epochs, pair_errors, run_pipeline
from runtime.session import pipeline_options

DEFAULT_TRIALS = (13, 14, 15)
# Goal for the final stage (issue 5, Targets).
GOAL_TRANS_M = 0.20
GOAL_ROT_DEG = 3.0


@dataclass(frozen=True)
class StagePairResult:
    """Errors of one stage for one pair, and estimates missing after the first window."""

    stage: str
    robot_i: str
    robot_j: str
    stats: ErrorStats
    missing_after_window: int

    def to_json(self) -> dict[str, Any]:
        s = self.stats
        return {
            "stage": self.stage,
            "robot_i": self.robot_i,
            "robot_j": self.robot_j,
            "n": s.n,
            "trans_mean_m": s.trans_mean_m,
            "trans_std_m": s.trans_std_m,
            "trans_rmse_m": s.trans_rmse_m,
            "rot_mean_deg": s.rot_mean_deg,
            "rot_std_deg": s.rot_std_deg,
            "rot_rmse_deg": s.rot_rmse_deg,
            "missing_after_window": self.missing_after_window,
        }


@dataclass
class RecordingEvaluation:
    """Every stage and pair of one recording."""

    name: str
    epochs: int
    window: int
    stages: tuple[str, ...]
    results: list[StagePairResult]

    def final_stage(self) -> str | None:
        """The last stage in pipeline order that produced estimates."""
        produced = {r.stage for r in self.results if r.stats.n > 0}
        return max(produced, key=STAGES.index) if produced else None


def evaluate_recording(
    path: str | Path,
    *,
    stages: tuple[str, ...] = STAGES,
    window: int | None = None,
    seed: int = 0,
    name: str | None = None,
    calibration_dir: str | Path | None = None,
) -> RecordingEvaluation:
    """Run a recording (with its embedded fleet config) through the pipeline; score it.

    The embedded config's ``calibration:`` references are applied (node offsets and
    range-bias model) from the files they name now, as ``dataset murp --calibration`` lays
    them out beside the recording; unlike ``relpose replay``, not from the copies recorded
    with a live run. ``calibration_dir``, a folder of ``<robot>.yaml`` calibration files
    (``relpose calibrate solve``), replaces them.
    """
    reader = RecordingReader(path)
    if not reader.config_yaml:
        raise ValueError(f"{path}: the recording has no embedded fleet config")
    config = parse_fleet_config(reader.config_yaml, f"{path}:config")
    if calibration_dir is not None:
        refs = {
            r: replace(c, calibration=Path(calibration_dir) / f"{r}.yaml")
            for r, c in config.robots.items()
        }
        config = replace(config, robots=refs)
    config, cals = resolve_calibrations(config)
    bias = combined_bias_model(cals.values(), fleet_node_robots(config)) if cals else None
    opts = pipeline_options(config)
    known = tuple(s for s in stages if s in STAGES)
    opts = replace(opts, stages=known, window=window or opts.window)
    robots, epochs = decode_epochs(config, reader.chunks())
    estimates = run_pipeline(robots, epochs, opts, seed, bias)
    truth = truth_from_messages(reader.json_messages("/truth/"))
    results = score(estimates, truth, measurement_times(epochs), opts.window, known)
    return RecordingEvaluation(name or str(path), len(epochs), opts.window, known, results)


def measurement_times(epochs: list[Epoch]) -> dict[int, float]:
    """Epoch end time (ns) → mean host time (s) of the epoch's ranges (the end if none).

    The pipeline stamps an epoch's estimates with the epoch's end; its ranges lie in
    (end − period, end]. MURP stamps every window on a whole second, so there the two are
    equal; elsewhere estimates are scored against the truth at the time of their measurements,
    which at 1 s epochs can be worth tens of degrees for a fast-turning robot.
    """
    out = {}
    for e in epochs:
        times = [b.host_time_ns for b in e.ranges.values() if len(b.host_time_ns)]
        out[e.t_ns] = float(np.mean(np.concatenate(times))) * 1e-9 if times else e.t_s
    return out


def score(
    estimates: list[PairEstimate],
    truth: dict[str, TruthTrack],
    epoch_times: dict[int, float],
    window: int,
    stages: tuple[str, ...],
) -> list[StagePairResult]:
    """Per stage and pair: error statistics (truth at ``epoch_times[t_ns]``, see
    :func:`measurement_times`), and epochs after the first ``window`` epochs with no estimate;
    plus each stage over all pairs (robot_i = robot_j = "all")."""
    robots = sorted(truth)
    pairs = [(a, b) for n, a in enumerate(robots) for b in robots[n + 1 :]]
    after = set(sorted(epoch_times)[window:])
    out: list[StagePairResult] = []
    for stage in stages:
        all_trans, all_rot, all_missing = [], [], 0
        for pair in pairs:
            rows = [e for e in estimates if e.stage == stage and (e.robot_i, e.robot_j) == pair]
            if not rows and stage not in {e.stage for e in estimates}:
                continue
            track = Track(
                np.array([epoch_times.get(e.t_ns, e.t_s) for e in rows], dtype=float),
                np.array([(e.x_m, e.y_m, e.theta_rad) for e in rows], dtype=float).reshape(-1, 3),
            )
            _, trans, rot = pair_errors(track, truth, pair)
            missing = len(after - {e.t_ns for e in rows})
            out.append(StagePairResult(stage, *pair, ErrorStats.from_errors(trans, rot), missing))
            all_trans.append(trans)
            all_rot.append(rot)
            all_missing += missing
        if all_trans:
            stats = ErrorStats.from_errors(np.concatenate(all_trans), np.concatenate(all_rot))
            out.append(StagePairResult(stage, "all", "all", stats, all_missing))
    return out


def evaluate_trials(
    directory: str | Path,
    trials: tuple[int, ...] = DEFAULT_TRIALS,
    *,
    window: int | None = None,
    seed: int = 0,
    stages: tuple[str, ...] = STAGES,
    calibration_dir: str | Path | None = None,
) -> list[RecordingEvaluation]:
    """Convert each MURP trial of ``directory`` and evaluate it (see
    :func:`evaluate_recording` for ``calibration_dir``)."""
    from runtime.datasets.murp import load_trial, write_trial_recording

    out = []
    with tempfile.TemporaryDirectory(prefix="relpose-murp-") as tmp:
        for trial in trials:
            rec, _ = write_trial_recording(load_trial(directory, trial), Path(tmp) / f"{trial:02d}")
            out.append(
                evaluate_recording(
                    rec,
                    stages=stages,
                    window=window,
                    seed=seed,
                    name=f"trial {trial:02d}",
                    calibration_dir=calibration_dir,
                )
            )
    return out


def format_results(evaluations: list[RecordingEvaluation]) -> str:
    """Markdown: one row per trial, stage and pair."""
    lines = [
        "| trial | stage | pair | n | trans. (m) | trans. RMSE (m) | rot. (°) | rot. RMSE (°) "
        "| missing after window |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for ev in evaluations:
        for r in ev.results:
            s = r.stats
            pair = "all" if r.robot_i == "all" else f"T_{r.robot_i}_{r.robot_j}"
            lines.append(
                f"| {ev.name} | {r.stage} | {pair} | {s.n} | {s.trans_mean_m:.3f} ± "
                f"{s.trans_std_m:.3f} | {s.trans_rmse_m:.3f} | {s.rot_mean_deg:.2f} ± "
                f"{s.rot_std_deg:.2f} | {s.rot_rmse_deg:.2f} | {r.missing_after_window} |"
            )
    return "\n".join(lines)
