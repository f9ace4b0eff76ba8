"""``relpose calibrate record|solve|murp|check|...``: node offsets C_i^k and range biases."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from calibration.affine import DEFAULT_MIN_SPAN_M, PairAffine, affine_table, pair_key
from calibration.check import (
    ResidualStats,
    calibrations_from_result,
    positions_and_biases,
    range_residuals,
    residual_report,
)
from calibration.facing import (
    FacingPriorError,
    facing_bias,
    facing_term_name,
    load_facing_prior,
    solve_static_with_facing,
    solve_static_with_free_facing,
)
from calibration.files import (
    Calibration,
    CalibrationError,
    NodeCalibration,
    apply_calibration,
    calibrated_robot,
    check_pair_corrections,
    file_sha256,
    load_calibration,
    parse_calibration,
    resolve_calibrations,
    stamp,
    write_text_atomic,
)
from calibration.joint import solve_with_pair_affine
from calibration.methods import solve_intra_robot, solve_rotation
from calibration.murp import ANTENNAS_PER_AGENT, murp_error_correlation, murp_facing_prior
from calibration.problem import config_problem
from calibration.record import DEFAULT_PROMPT, check_prompt, parse_poses, record_session
from calibration.sessions import median_per_group, rotation_rows, session_observations
from calibration.solve import (
    DEFAULT_LOSS,
    DEFAULT_MAX_STD_M,
    LOSSES,
    IdentifiabilityError,
    RangeObservations,
    concat_observations,
    solve_static_session,
)
from drivers.recording import RecordingError, RecordingReader
from runtime.commands.argtypes import finite_float, positive_float
from runtime.commands.dataset import convert_murp_trial
from runtime.commands.replay import out_dir_error, out_file_error
from runtime.config import ConfigError, FleetConfig, load_fleet_config, parse_fleet_config
from runtime.datasets.murp import MurpFormatError

# MURP's calibration trials (README: static, rotating, varying distance, circles, patterns);
# 13-15 are the test trials.
MURP_CALIBRATION_TRIALS = tuple(range(1, 13))


def _config(reader: RecordingReader, path: str | None) -> FleetConfig:
    """The fleet config (``--config`` or the recording's) with every node's offset known:
    a robot whose offsets come from its calibration gets them from the file the recording
    carries (embedded config) or the one the config names, so that node heights enter the
    range geometry and a recalibration starts from the current calibration."""
    if path is not None:
        config, recorded = load_fleet_config(path), {}
    elif reader.config_yaml:
        config = parse_fleet_config(reader.config_yaml, f"{reader.files[0]}:config")
        recorded = next(iter(reader.calibrations.values()), {})
    else:
        raise ValueError(f"{reader.files[0]}: no embedded fleet config; pass --config")
    robots = dict(config.robots)
    for rid, robot in config.robots.items():
        if robot.calibration is None or all(n.offset_m is not None for n in robot.nodes):
            continue
        if rid in recorded:
            source = f"{reader.files[0]}:calibration/{rid}.yaml"
            cal = parse_calibration(recorded[rid], source)
        else:
            source = str(robot.calibration)
            cal = load_calibration(robot.calibration)
        robots[rid] = calibrated_robot(robot, cal, source)
    return dataclasses.replace(config, robots=robots)


def _reader(path: str) -> RecordingReader:
    """The recording at ``path``; one that cannot be read (a folder, no permission) is a
    :class:`RecordingError` naming it."""
    try:
        return RecordingReader(path)
    except OSError as exc:
        raise RecordingError(f"{exc.filename or path}: cannot read: {exc.strerror}") from None


def _read(
    paths: list[str], config_path: str | None, static: bool
) -> tuple[FleetConfig, RangeObservations, list[str]]:
    config: FleetConfig | None = None
    parts = []
    lines = []
    for k, path in enumerate(paths):
        reader = _reader(path)
        cfg = _config(reader, config_path)
        config = config or cfg
        obs, stats = session_observations(reader, cfg)
        if static:
            obs = RangeObservations(
                obs.local_node,
                obs.peer_node,
                obs.range_m,
                obs.pose_local_peer,
                obs.dz_m,
                obs.group if stats.segments else np.zeros_like(obs.group),
            )
            obs = median_per_group(obs)
        obs = RangeObservations(
            obs.local_node,
            obs.peer_node,
            obs.range_m,
            obs.pose_local_peer,
            obs.dz_m,
            obs.group + (k << 40),
        )
        skipped = ", ".join(f"{n} {why}" for why, n in stats.skipped.items()) or "none skipped"
        lines.append(
            f"{path}: {stats.ranges} ranges, {stats.segments} segments, {obs.size} rows ({skipped})"
        )
        parts.append(obs)
    assert config is not None
    return config, concat_observations(parts), lines


def _robot_ids(text: str | None, config: FleetConfig) -> list[str]:
    """``--robots 1,2`` → ["1", "2"] (default: every robot); unknown ids are refused."""
    if not text:
        return sorted(config.robots)
    robots = [r.strip() for r in text.split(",")]
    for rid in robots:
        if rid not in config.robots:
            known = ", ".join(sorted(config.robots))
            raise ValueError(f"--robots: unknown robot {rid!r} (known: {known})")
    return robots


def _facing_pairs(text: str, robots: list[str]) -> list[tuple[str, str]]:
    """``1-2,1-3`` → [("1", "2"), ("1", "3")]; each robot must be calibrated. Robot ids may
    hold '-': the one split of an item into two calibrated robots is taken."""
    pairs = []
    for item in (i.strip() for i in text.split(",")):
        splits = [(item[:k], item[k + 1 :]) for k, ch in enumerate(item) if ch == "-"]
        found = [(a, b) for a, b in splits if a in robots and b in robots and a != b]
        if len(found) != 1:
            why = "is not a pair A-B of two calibrated robots"
            if found:
                ways = ", or ".join(f"{a!r} and {b!r}" for a, b in found)
                why = f"is ambiguous (robots {ways}): rename a robot"
            raise ValueError(f"--facing-free: {item!r} {why} ({', '.join(robots)})")
        pairs.append(found[0])
    return pairs


def _positions(text: str | None, flag: str) -> list[int]:
    """``--x-axis-nodes 1,6`` → [1, 6]: 1-based node positions (empty when not given)."""
    if not text:
        return []
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(
            f"{flag} {text!r}: expected comma-separated node positions (1, 2, …)"
        ) from None


def _node_ids(positions: list[int], ids: list[int], flag: str, robot: str) -> list[int]:
    """The node ids at 1-based ``positions`` of a robot's node list; refused outside 1..K."""
    for p in positions:
        if not 1 <= p <= len(ids):
            raise ValueError(
                f"{flag}: node position {p} outside 1..{len(ids)} (robot {robot!r} has "
                f"{len(ids)} nodes)"
            )
    return [ids[p - 1] for p in positions]


# solve flags (argparse dest, default None or False) and the methods that use them
_METHOD_FLAGS = {
    "--robots": ("robots", ("static", "intra")),
    "--static": ("static", ("static",)),
    "--shared-layout": ("shared_layout", ("static",)),
    "--origin-centroid": ("origin_centroid", ("static",)),
    "--x-axis-nodes": ("x_axis_nodes", ("static", "intra")),
    "--left-node": ("left_node", ("intra",)),
    "--rotating-robot": ("rotating_robot", ("rotation",)),
    "--static-node": ("static_node", ("rotation",)),
    "--bearing-deg": ("bearing_deg", ("rotation",)),
    "--bias-from": ("bias_from", ("rotation",)),
    "--fix-offsets": ("fix_offsets", ("static",)),
    "--no-bias": ("no_bias", ("static", "intra")),
    "--per-pair-affine": ("per_pair_affine", ("static",)),
    "--per-pair-offset": ("per_pair_offset", ("static",)),
    "--affine-from": ("affine_from", ("static",)),
    "--affine-min-span": ("affine_min_span", ("static",)),
    "--facing-prior": ("facing_prior", ("static",)),
    "--facing-free": ("facing_free", ("static",)),
    "--initial": ("initial", ("static",)),
    "--max-std": ("max_std", ("static", "intra")),
}


def _max_std(args: argparse.Namespace) -> float:
    return DEFAULT_MAX_STD_M if args.max_std is None else args.max_std


def _unused_flag(args: argparse.Namespace) -> str | None:
    """Why a given ``solve`` flag would be ignored (None when every flag is used)."""
    for flag, (dest, methods) in _METHOD_FLAGS.items():
        value = getattr(args, dest)
        if value is not None and value is not False and args.method not in methods:
            used = " or ".join(f"--method {m}" for m in methods)
            return f"{flag} applies only to {used} (got --method {args.method})"
    pair = args.per_pair_affine or args.per_pair_offset
    if args.affine_from and not pair:
        return "--affine-from needs --per-pair-affine or --per-pair-offset"
    if args.affine_min_span is not None and not args.per_pair_affine:
        return "--affine-min-span needs --per-pair-affine (a range scale is fitted only there)"
    if args.fix_offsets and args.initial is not None:
        return (
            "--initial sets where the offset estimate starts; with --fix-offsets the offsets "
            "are not estimated but kept as configured"
        )
    if args.method == "rotation" and len(args.recordings) > 1:
        return (
            f"--method rotation takes one recording, got {len(args.recordings)}: the static "
            "node's distance and bearing are fitted for one rotation session"
        )
    return None


def _solve(args: argparse.Namespace) -> int:
    unused = _unused_flag(args)
    if unused:
        print(f"error: {unused}", file=sys.stderr)
        return 2
    problem_out = out_dir_error(args.out)
    if problem_out:
        print(f"error: {problem_out}", file=sys.stderr)
        return 2
    if args.method == "intra":
        return _solve_intra(args)
    if args.method == "rotation":
        return _solve_rotation(args)
    lines: list[str] = []
    try:
        config, obs, lines = _read(args.recordings, args.config, args.static)
        robots = _robot_ids(args.robots, config)
        x_axis = _positions(args.x_axis_nodes, "--x-axis-nodes")
        problem = config_problem(
            config,
            robots,
            shared_layout=args.shared_layout,
            origin_at_centroid=args.origin_centroid,
            x_axis_positions=x_axis,
            initial=args.initial or "config",
            estimate_offsets=not args.fix_offsets,
            estimate_bias=not args.no_bias,
        )
        affine: dict[tuple[str, str], PairAffine] = {}
        robot_of = {n.id: rid for rid, r in config.robots.items() for n in r.nodes}
        kw = {"loss": args.loss, "f_scale_m": args.f_scale, "max_std_m": _max_std(args)}
        prior = load_facing_prior(args.facing_prior, config.robots) if args.facing_prior else None
        pair_terms = args.per_pair_affine or args.per_pair_offset
        if (prior is not None or args.facing_free) and pair_terms:
            raise ValueError("the facing terms are not combined with the pair corrections")
        if prior is not None and args.facing_free:
            raise ValueError("--facing-prior and --facing-free exclude each other")
        free_pairs = _facing_pairs(args.facing_free, robots) if args.facing_free else []
        if free_pairs:
            result, prior, solves = solve_static_with_free_facing(
                obs,
                problem,
                free_pairs,
                robot_of,
                **kw,
            )
            for (a, b), term in sorted(prior.terms.items()):
                std = result.terms_std_m[facing_term_name((a, b))]
                lines.append(
                    f"facing term pair {a}-{b}: mean_cos {term.mean_cos_m:+.4f} ± {std:.4f} m"
                )
            lines.append(f"free facing terms: {solves} solves to a fixed point")
        elif prior is not None:
            result, solves = solve_static_with_facing(
                obs,
                problem,
                prior,
                robot_of,
                **kw,
            )
            lines.append(f"facing prior {args.facing_prior}: {solves} solves to a fixed point")
        elif args.per_pair_affine or args.per_pair_offset:
            affine_obs = (
                _read(args.affine_from, args.config, False)[1] if args.affine_from else None
            )
            result, affine, fits = solve_with_pair_affine(
                obs,
                problem,
                robot_of,
                affine_obs=affine_obs,
                estimate_scale=bool(args.per_pair_affine),
                min_span_m=DEFAULT_MIN_SPAN_M
                if args.affine_min_span is None
                else args.affine_min_span,
                **kw,
            )
            lines.append(f"per-node solve and pair fit alternated: {fits} pair fits")
        else:
            result = solve_static_session(obs, problem, **kw)
    except IdentifiabilityError as exc:
        for line in lines:  # what was read: ranges without a known pose are counted there
            print(line, file=sys.stderr)
        print(f"error: cannot calibrate: {exc}", file=sys.stderr)
        return 3
    except (ConfigError, RecordingError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in lines:
        print(line)
    method = "static-session, per-node constant bias" + (
        ", offsets fixed" if args.fix_offsets else ", planar offsets"
    )
    if args.shared_layout:
        method += ", layout shared by all robots"
    if free_pairs:
        names = ", ".join(f"{a}-{b}" for a, b in free_pairs)
        method += f", facing term estimated for robot pairs {names} (written to facing.yaml)"
    elif prior is not None:
        method += f", facing term from the prior {args.facing_prior} ({prior.source})"
    if affine:
        method += ", per-robot-pair " + ("affine" if args.per_pair_affine else "offset")
        if args.affine_from:
            method += " from " + ", ".join(args.affine_from)
    cals = calibrations_from_result(
        result,
        {rid: [n.id for n in config.robots[rid].nodes] for rid in robots},
        z_offset_m=problem.z_offset_m,
        method=method,
        source_recording=_sources(args.recordings)[0],
        source_sha256=_sources(args.recordings)[1],
        estimated_offsets=not args.fix_offsets,
        estimated_bias=not args.no_bias,
    )
    for rid, cal in cals.items():
        mine = tuple(
            p.seen_from(rid) for p in affine.values() if rid in (p.robot_local, p.robot_peer)
        )
        cals[rid] = dataclasses.replace(cal, pair_affine=mine)
    # the solve's residuals are over the rows between calibrated nodes only
    report = residual_report(obs.between(problem.nodes), result.residuals_m)
    extra = {"residuals.csv": _pairs_csv(report.per_pair)}
    if free_pairs:
        assert prior is not None
        sources = ", ".join(args.recordings)
        prior = dataclasses.replace(prior, source=f"{prior.source}, from {sources}")
        extra["facing.yaml"] = prior.to_yaml()
    _write_outputs(Path(args.out), cals, extra)
    if free_pairs:
        print(f"facing terms: {Path(args.out) / 'facing.yaml'} (use with check --facing-prior)")
    for p in affine.values():
        print(
            f"pair {p.robot_local}-{p.robot_peer}: range_scale {p.range_scale:+.5f} ± "
            f"{p.range_scale_std:.5f}, range_offset {p.range_offset_m:+.4f} ± "
            f"{p.range_offset_std_m:.4f} m on {p.n_samples} ranges (centre distance span "
            f"{p.center_distance_span_m:.2f} m); rmse(|r|<0.5 m) {p.rmse_before_m:.4f} -> "
            f"{p.rmse_after_m:.4f} m"
        )
    print(
        f"residuals: rmse {result.rmse_m:.4f} m (inliers), median |r| {result.median_abs_m:.4f} m,"
        f" {result.n_samples} rows; per pair in {Path(args.out) / 'residuals.csv'}"
    )
    return 0


# The files a solve writes besides <robot>.yaml.
_EXTRA_OUTPUTS = ("residuals.csv", "facing.yaml")


def _write_outputs(
    out: Path, cals: Mapping[str, Calibration], extra: Mapping[str, str] | None = None
) -> None:
    """Write ``<robot>.yaml`` per calibration and the ``extra`` files (name → text) into
    ``out``: every text is made before the first file is written, each file atomically. An
    :data:`_EXTRA_OUTPUTS` file this solve does not write is removed (an earlier solve's would
    read as this one's)."""
    texts = {f"{rid}.yaml": stamp(cal).to_yaml() for rid, cal in cals.items()}
    texts.update(extra or {})
    out.mkdir(parents=True, exist_ok=True)
    for name in _EXTRA_OUTPUTS:
        if name not in texts:
            (out / name).unlink(missing_ok=True)
    for name, text in texts.items():
        write_text_atomic(out / name, text)
    for rid, cal in cals.items():
        print(f"robot {rid}: {out / f'{rid}.yaml'}")
        for n in cal.nodes:
            x, y, z = n.offset_in_body_frame_m
            sx, sy, _ = n.offset_std_m
            print(
                f"  node {n.id:3d}: offset ({x:+.3f}, {y:+.3f}, {z:+.3f}) m "
                f"± ({sx:.3f}, {sy:.3f}), bias {n.range_bias_m:+.3f} ± {n.range_bias_std_m:.3f} m"
            )


def _sources(paths: list[str]) -> tuple[str, str]:
    return ";".join(str(Path(p)) for p in paths), ";".join(file_sha256(p) for p in paths)


def _solve_intra(args: argparse.Namespace) -> int:
    try:
        config, obs, lines = _read(args.recordings, args.config, static=False)
        robots = _robot_ids(args.robots, config)
        cals: dict[str, Calibration] = {}
        src, sha = _sources(args.recordings)
        x_positions = _positions(args.x_axis_nodes, "--x-axis-nodes") or [1]
        left = _positions(args.left_node, "--left-node")
        if len(left) > 1:
            raise ValueError(f"--left-node {args.left_node!r}: expected one node position")
        for rid in robots:
            nodes = config.robots[rid].nodes
            ids = [n.id for n in nodes]
            mask = np.isin(obs.local_node, ids) & np.isin(obs.peer_node, ids)
            x_axis = _node_ids(x_positions, ids, "--x-axis-nodes", rid)
            left_ids = _node_ids(left, ids, "--left-node", rid)
            if not left_ids and len(ids) >= 3:
                raise ValueError(
                    f"robot {rid!r}: --method intra needs --left-node (a node with y > 0): "
                    "ranges among one robot's nodes cannot tell its layout from the mirror image"
                )
            z = {n.id: (n.offset_m[2] if n.offset_m else 0.0) for n in nodes}
            result = solve_intra_robot(
                ids,
                obs.local_node[mask],
                obs.peer_node[mask],
                obs.range_m[mask],
                x_axis_nodes=x_axis,
                left_node=left_ids[0] if left_ids else None,
                z_offset_m=z,
                estimate_bias=not args.no_bias,
                loss=args.loss,
                f_scale_m=args.f_scale,
                max_std_m=_max_std(args),
            )
            cals.update(
                calibrations_from_result(
                    result,
                    {rid: ids},
                    z_offset_m=z,
                    method="intra-robot: MDS + robust refinement, origin at the node centroid",
                    source_recording=src,
                    source_sha256=sha,
                    estimated_bias=not args.no_bias,
                )
            )
    except IdentifiabilityError as exc:
        print(f"error: cannot calibrate: {exc}", file=sys.stderr)
        return 3
    except (ConfigError, RecordingError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in lines:
        print(line)
    _write_outputs(Path(args.out), cals)
    return 0


def _solve_rotation(args: argparse.Namespace) -> int:
    if args.rotating_robot is None or args.static_node is None:
        print("error: --method rotation needs --rotating-robot and --static-node", file=sys.stderr)
        return 2
    if args.bearing_deg is None:  # without it the solved layout is turned by an unknown angle
        print(
            "error: --method rotation needs --bearing-deg (the static node's bearing in the "
            "rotating robot's body frame at odometry heading 0): without it only the angles "
            "between the nodes are determined, and the offsets written as body-frame offsets "
            "would be turned by the unknown bearing",
            file=sys.stderr,
        )
        return 2
    try:
        reader = _reader(args.recordings[0])
        config = _config(reader, args.config)
        if args.rotating_robot not in config.robots:
            known = ", ".join(sorted(config.robots))
            raise ValueError(
                f"--rotating-robot: unknown robot {args.rotating_robot!r} (known: {known})"
            )
        rows, stats = rotation_rows(reader, config, args.rotating_robot, args.static_node)
        bias: dict[int, float] = {}
        for path in args.bias_from or []:  # checked against the config, as `calibrate check`
            bias.update({n.id: n.range_bias_m for n in _checked_calibration(path, config).nodes})
        corr = np.array([bias.get(int(n), 0.0) for n in rows.node_id])
        corr += bias.get(args.static_node, 0.0)
        bearing = float(np.radians(args.bearing_deg))
        res = solve_rotation(
            rows.heading_rad,
            rows.node_id,
            rows.range_m - corr,
            dz_m=rows.dz_m,
            bearing_rad=bearing,
            loss=args.loss,
            f_scale_m=args.f_scale,
        )
    except IdentifiabilityError as exc:
        print(f"error: cannot calibrate: {exc}", file=sys.stderr)
        return 3
    except (ConfigError, RecordingError, CalibrationError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.recordings[0]}: {stats.ranges} ranges, {stats.used} to node {args.static_node}")
    robot = config.robots[args.rotating_robot]
    nan = float("nan")
    by_id = dict(zip(res.node_ids, res.offsets_xy_m.tolist(), strict=True))
    nodes = []
    for n in robot.nodes:
        if n.id not in by_id:
            print(f"error: no ranges from node {n.id} to the static node", file=sys.stderr)
            return 3
        x, y = by_id[n.id]
        z = n.offset_m[2] if n.offset_m else 0.0
        counts = int(np.sum(rows.node_id == n.id))
        b = bias.get(n.id, 0.0)
        nodes.append(NodeCalibration(n.id, (x, y, z), (nan, nan, nan), b, nan, counts))
    ref = f"the given bearing ({args.bearing_deg:g}°)"
    src, sha = _sources(args.recordings)
    cal = Calibration(
        robot_id=robot.id,
        nodes=tuple(nodes),
        method=(
            f"rotation in place next to node {args.static_node}; angles from {ref}; biases "
            + ("from " + ", ".join(args.bias_from) if args.bias_from else "not estimated (0)")
        ),
        residual_rmse_m=res.rmse_m,
        residual_median_abs_m=nan,
        n_samples=res.n_samples,
        source_recording=src,
        source_sha256=sha,
    )
    _write_outputs(Path(args.out), {robot.id: cal})
    print(f"static node at {res.distance_m:.3f} m, bearing {np.degrees(res.bearing_rad):.1f}°")
    return 0


def _pairs_csv(per_pair: dict[tuple[int, int], ResidualStats]) -> str:
    """``residuals.csv``: one row per directed node pair."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["local_node", "peer_node", "n", "mean_m", "rmse_m", "median_abs_m"])
    for (a, b), s in sorted(per_pair.items()):
        w.writerow([a, b, s.n, f"{s.mean_m:.5f}", f"{s.rmse_m:.5f}", f"{s.median_abs_m:.5f}"])
    return buf.getvalue()


def _stats_dict(s: ResidualStats, res: np.ndarray | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "n": s.n,
        "mean_m": s.mean_m,
        "rmse_m": s.rmse_m,
        "median_abs_m": s.median_abs_m,
    }
    if res is not None:
        keep = np.abs(res) < 0.5
        out["rmse_below_0.5m_m"] = float(np.sqrt(np.mean(res[keep] ** 2))) if keep.any() else None
        out["n_below_0.5m"] = int(keep.sum())
    return out


def _check(args: argparse.Namespace) -> int:
    try:
        config, obs, _ = _read([args.recording], args.config, static=False)
        cals: list[Calibration] = []
        if args.calibration:
            cals = _checked_calibrations(args.calibration, config)
        else:
            cals = list(resolve_calibrations(config)[1].values())
        if not cals:
            raise ValueError("no calibration: pass --calibration or reference one in the config")
    except (ConfigError, RecordingError, CalibrationError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    pos, bias = positions_and_biases(cals)
    known = np.isin(obs.local_node, list(pos)) & np.isin(obs.peer_node, list(pos))
    obs = obs.select(known)
    if obs.size == 0:
        robots = ", ".join(sorted(c.robot_id for c in cals))
        print(
            f"error: {args.recording}: no ranges between nodes of the calibrated robots "
            f"({robots}); pass the calibrations of at least two robots that ranged",
            file=sys.stderr,
        )
        return 2
    robot_of = {n.id: rid for rid, r in config.robots.items() for n in r.nodes}
    try:
        table = affine_table([p for c in cals for p in c.pair_affine], robot_of)
    except ValueError as exc:
        print(f"error: pair_affine_corrections: {exc}", file=sys.stderr)
        return 2
    node_only = range_residuals(obs, pos, bias)
    if args.facing_prior:
        try:
            prior = load_facing_prior(args.facing_prior, config.robots)
        except FacingPriorError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        node_only = node_only - facing_bias(obs, pos, prior, robot_of)
    after = node_only - table.correction(obs.local_node, obs.peer_node, obs.range_m)
    report = residual_report(obs, after)
    out: dict[str, Any] = {"recording": args.recording, "after": _stats_dict(report.overall, after)}
    if table.terms:
        out["after_node_bias_only"] = _stats_dict(ResidualStats.of(node_only), node_only)
    nominal = {
        n.id: n.offset_m for r in config.robots.values() for n in r.nodes if n.offset_m is not None
    }
    before = None
    if all(k in nominal for k in pos):
        before = range_residuals(obs, nominal)
        out["before"] = _stats_dict(residual_report(obs, before).overall, before)
    out["per_robot_pair"] = _robot_pairs(obs, robot_of, before, node_only, after, table.terms)
    out["per_node"] = {str(k): _stats_dict(s) for k, s in report.per_node.items()}
    if args.per_pair:
        out["per_pair"] = {f"{a}->{b}": _stats_dict(s) for (a, b), s in report.per_pair.items()}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{args.recording}: {obs.size} ranges")
    labels = {
        "before": "configured offsets, no bias",
        "after_node_bias_only": "calibrated, per-node bias only",
        "after": "calibrated" + (" with the pair affine terms" if table.terms else ""),
    }
    for key, label in labels.items():
        if key in out:
            s = out[key]
            below = s["rmse_below_0.5m_m"]
            below_text = "none" if below is None else f"{below:.4f} m"
            print(
                f"  {key:6s} ({label}): rmse {s['rmse_m']:.4f} m, rmse(|r|<0.5 m) "
                f"{below_text}, median |r| {s['median_abs_m']:.4f} m, "
                f"mean {s['mean_m']:+.4f} m"
            )
    print("  robot pair        n  scale     offset_m  rmse before / node bias / after (m)")
    for key, p in out["per_robot_pair"].items():
        rm = [p[k]["rmse_m"] if k in p else float("nan") for k in ("before", "node_bias", "after")]
        print(
            f"  {key:12s} {p['n']:7d} {p['range_scale']:+.5f} {p['range_offset_m']:+8.4f}   "
            f"{rm[0]:.4f} / {rm[1]:.4f} / {rm[2]:.4f}"
        )
    print("  node      n   mean_m   rmse_m  median_abs_m")
    for k, s in sorted(report.per_node.items()):
        print(f"  {k:4d} {s.n:6d} {s.mean_m:+8.4f} {s.rmse_m:8.4f} {s.median_abs_m:8.4f}")
    if args.per_pair:
        print("  pair         n   mean_m   rmse_m  median_abs_m")
        for (a, b), s in sorted(report.per_pair.items()):
            print(
                f"  {a:3d}->{b:<3d} {s.n:6d} {s.mean_m:+8.4f} {s.rmse_m:8.4f} {s.median_abs_m:8.4f}"
            )
    return 0


def _checked_calibration(path: str, config: FleetConfig) -> Calibration:
    """``calibrate check --calibration PATH``: loaded and matched against the config's robot;
    errors name the file, the line and the key."""
    cal = load_calibration(path)
    line = cal.key_lines.get("robot_id", 1)
    if cal.robot_id not in config.robots:
        known = ", ".join(sorted(config.robots))
        raise CalibrationError(
            f"{path}:{line}: robot_id: unknown robot {cal.robot_id!r} in {config.source} "
            f"(known: {known})"
        )
    try:
        apply_calibration(config.robots[cal.robot_id], cal)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}:{cal.key_lines.get('nodes', 1)}: nodes: {exc}") from None
    return cal


def _checked_calibrations(paths: list[str], config: FleetConfig) -> list[Calibration]:
    """``calibrate check --calibration PATH ...``: each file checked, at most one per robot,
    and their pair corrections naming configured robots and present in both files."""
    by_robot: dict[str, Calibration] = {}
    path_of: dict[str, str] = {}
    for path in paths:
        cal = _checked_calibration(path, config)
        if cal.robot_id in by_robot:
            line = cal.key_lines.get("robot_id", 1)
            raise CalibrationError(
                f"{path}:{line}: robot_id: robot {cal.robot_id!r} is also calibrated by "
                f"{path_of[cal.robot_id]} (pass one file per robot)"
            )
        by_robot[cal.robot_id] = cal
        path_of[cal.robot_id] = path
    check_pair_corrections(by_robot, path_of, config.robots)
    return list(by_robot.values())


def _robot_pairs(
    obs: RangeObservations,
    robot_of: Mapping[int, str],
    before: np.ndarray | None,
    node_only: np.ndarray,
    after: np.ndarray,
    terms: Mapping[tuple[str, str], tuple[float, float]],
) -> dict[str, Any]:
    """Residual statistics per undirected robot pair, with its affine term (0 if none)."""
    pairs = [
        pair_key(robot_of[int(a)], robot_of[int(b)])
        for a, b in zip(obs.local_node, obs.peer_node, strict=True)
    ]
    out: dict[str, Any] = {}
    for pair in sorted(set(pairs)):
        m = np.array([p == pair for p in pairs], dtype=bool)
        scale, offset = terms.get(pair, (0.0, 0.0))
        entry: dict[str, Any] = {"n": int(m.sum()), "range_scale": scale, "range_offset_m": offset}
        if before is not None:
            entry["before"] = _stats_dict(ResidualStats.of(before[m]), before[m])
        entry["node_bias"] = _stats_dict(ResidualStats.of(node_only[m]), node_only[m])
        entry["after"] = _stats_dict(ResidualStats.of(after[m]), after[m])
        out[f"{pair[0]}-{pair[1]}"] = entry
    return out


def _murp(args: argparse.Namespace) -> int:
    """Convert MURP trials into ``OUT/trials/NN/`` and run ``calibrate solve`` on them with the
    recipe of docs/results.md (free per-agent layout, per-node biases, the pair correction)."""
    problem_out = out_dir_error(args.out)
    if problem_out:
        print(f"error: {problem_out}", file=sys.stderr)
        return 2
    try:
        trials = [int(t) for t in args.trials.split(",")]
    except ValueError:
        print(f"error: --trials {args.trials!r}: expected comma-separated numbers", file=sys.stderr)
        return 2
    recordings = []
    for number in trials:
        done = convert_murp_trial(args.dir, number, Path(args.out) / "trials" / f"{number:02d}")
        if isinstance(done, str):
            print(f"error: {done}", file=sys.stderr)
            return 2
        trial, rec, _ = done
        print(f"trial {number:02d}: {trial.n_windows} windows -> {rec}")
        recordings.append(str(rec))
    argv = [*recordings, "--out", args.out, "--loss", args.loss]
    if args.pair != "none":
        argv.append(f"--per-pair-{args.pair}")
    solve = argparse.ArgumentParser(prog="relpose calibrate solve")
    add_solve_arguments(solve)
    print(f"solve {' '.join(argv[len(recordings) :])} on the {len(recordings)} recordings")
    return _solve(solve.parse_args(argv))


def _murp_layout(path: str) -> list[tuple[float, float]]:
    """The antenna xy of a MURP calibration file in antenna order 1..6: node id k sits in
    slot k mod 6 (ids 6·(agent − 1) + antenna − 1), whatever order the file lists them in."""
    cal = load_calibration(path)
    slots = sorted(n.id % ANTENNAS_PER_AGENT for n in cal.nodes)
    if slots != list(range(ANTENNAS_PER_AGENT)):
        raise ValueError(
            f"{path}: MURP needs the 6 antennas of one agent (node ids 6·(agent − 1) + 0..5), "
            f"the file has node ids {sorted(n.id for n in cal.nodes)}"
        )
    by_slot = {n.id % ANTENNAS_PER_AGENT: n.offset_in_body_frame_m[:2] for n in cal.nodes}
    return [tuple(by_slot[k]) for k in range(ANTENNAS_PER_AGENT)]


def _facing_prior(args: argparse.Namespace) -> int:
    problem_out = out_file_error(args.out)
    if problem_out:
        print(f"error: {problem_out}", file=sys.stderr)
        return 2
    try:
        trials = [int(t) for t in args.trials.split(",")]
        prior, fits = murp_facing_prior(args.murp, trials, _murp_layout(args.layout_from))
    except (CalibrationError, MurpFormatError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_text_atomic(args.out, prior.to_yaml())
    for (a, b), f in fits.items():
        print(
            f"pair {a}-{b}: mean_cos {f.facing.mean_cos_m:+.4f} m, product_cos "
            f"{f.facing.product_cos_m:+.4f} m, intercept {f.intercepts_m[None]:+.4f} m; rms "
            f"{f.rms_before_m:.4f} -> {f.rms_after_m:.4f} m on {f.n_used} ranges"
        )
    print(f"facing prior: {args.out}")
    return 0


def _error_model(args: argparse.Namespace) -> int:
    try:
        trials = [int(t) for t in args.trials.split(",")]
        fit = murp_error_correlation(args.murp, trials)
    except (MurpFormatError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(dataclasses.asdict(fit)))
        return 0
    print(
        f"range error std {fit.range_std_m:.4f} m after the node-pair constants; "
        f"{fit.n_correlations} node-pair correlations; fleet config:\n"
        f"estimator:\n  ranging:\n    correlated_fraction: {fit.correlated_fraction:.2f}\n"
        f"    correlation_length_m: {fit.correlation_length_m:.2f}"
    )
    return 0


def _record(args: argparse.Namespace) -> int:
    try:
        problem_out = out_file_error(args.out)
        if problem_out:
            raise ValueError(problem_out)
        check_prompt(args.prompt)
        config = load_fleet_config(args.config)
        # as the service does: calibration paths made absolute, valid from any folder
        config_yaml = config.to_yaml()
        poses = None
        if args.poses:
            try:
                text = Path(args.poses).read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                raise ValueError(f"--poses {args.poses}: cannot read: {exc}") from None
            poses = parse_poses(text, args.poses, config.robots)
            if len(poses) != args.segments:
                raise ValueError(
                    f"--poses {args.poses}: {len(poses)} pose sets for --segments {args.segments}"
                )
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def operator(message: str) -> None:
        print(message, file=sys.stderr, flush=True)
        if not sys.stdin.readline():  # EOF (nohup, </dev/null): nobody moved the robots
            raise ValueError(
                "standard input closed before the operator confirmed; stopped (the recording "
                "holds the segments before this one). Run it from a terminal"
            )

    try:
        stats = record_session(
            config,
            args.out,
            segments=args.segments,
            segment_s=args.segment_s,
            operator=operator,
            prompt=args.prompt,
            poses=poses,
            config_yaml=config_yaml,
        )
    except (RecordingError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name, s in stats.items():
        print(f"{name}: {s['bytes']} bytes in {s['chunks']} chunks, {s['outages']} outages")
    print(f"recorded {args.segments} segments to {args.out}")
    return 0


def add_solve_arguments(sol: argparse.ArgumentParser) -> None:
    """The arguments of ``relpose calibrate solve`` (also parsed by ``calibrate murp``)."""
    sol.add_argument("recordings", nargs="+", help="calibration recording(s) (.mcap)")
    sol.add_argument("--config", help="fleet YAML (default: the one in the first recording)")
    sol.add_argument("--out", required=True, help="folder for <robot>.yaml and residuals.csv")
    sol.add_argument(
        "--method",
        choices=("static", "intra", "rotation"),
        default="static",
        help="static: known poses; intra: ranges among a robot's own nodes; rotation: in place",
    )
    sol.add_argument("--robots", help="comma-separated robot ids (default: all)")
    sol.add_argument(
        "--static", action="store_true", help="each segment (or recording) is one static pose"
    )
    sol.add_argument(
        "--shared-layout", action="store_true", help="k-th node of every robot: one offset"
    )
    sol.add_argument("--origin-centroid", action="store_true", help="origin = node centroid")
    sol.add_argument("--x-axis-nodes", help="1-based node positions whose mean lies on +x")
    sol.add_argument(
        "--left-node", help="intra: 1-based position of a node with y > 0 (3+ nodes: required)"
    )
    sol.add_argument("--rotating-robot", help="rotation: the robot turning in place")
    sol.add_argument("--static-node", type=int, help="rotation: id of the static peer node")
    sol.add_argument(
        "--bearing-deg", type=finite_float, help="rotation: static node bearing at θ=0"
    )
    sol.add_argument("--bias-from", nargs="+", help="rotation: correct ranges by these biases")
    sol.add_argument(
        "--initial", choices=("config", "zero"), help="static: initial offsets (default config)"
    )
    sol.add_argument("--fix-offsets", action="store_true", help="biases only")
    sol.add_argument("--no-bias", action="store_true", help="offsets only")
    sol.add_argument(
        "--loss", choices=LOSSES, default=DEFAULT_LOSS, help="scipy least_squares loss"
    )
    sol.add_argument("--f-scale", type=positive_float, default=0.05, help="robust loss scale (m)")
    sol.add_argument(
        "--max-std",
        type=positive_float,
        help="static, intra: refuse a solve whose offset or bias std exceeds this (m; "
        f"default {DEFAULT_MAX_STD_M})",
    )
    pair = sol.add_mutually_exclusive_group()
    pair.add_argument(
        "--per-pair-affine",
        action="store_true",
        help="static: also fit r − (a·r + c) per robot pair on the per-node residuals",
    )
    pair.add_argument(
        "--per-pair-offset",
        action="store_true",
        help="static: also fit a constant c per robot pair (a = 0) on the per-node residuals",
    )
    sol.add_argument(
        "--affine-from",
        nargs="+",
        help="fit the pair correction on these recordings (default: the solve's rows)",
    )
    sol.add_argument(
        "--affine-min-span",
        type=positive_float,
        help="--per-pair-affine: refuse a range scale when the robot-centre distance spans "
        f"less (m; default {DEFAULT_MIN_SPAN_M})",
    )
    sol.add_argument(
        "--facing-prior",
        help="static: facing-dependent bias per robot pair from other data (YAML) in the model",
    )
    sol.add_argument(
        "--facing-free",
        metavar="PAIRS",
        help="static: estimate a facing coefficient for these robot pairs (e.g. 1-2,1-3) with "
        "the layout; the other pairs, without one, fix the radius",
    )
    sol.set_defaults(func=_solve)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose calibrate record|solve|murp|check|error-model|facing-prior``."""
    cal = subparsers.add_parser(
        "calibrate",
        help="node offsets and range biases: record, solve, murp, check, error-model, facing-prior",
    )
    sub = cal.add_subparsers(dest="calibrate_command", metavar="ACTION", required=True)

    rec = sub.add_parser("record", help="capture a calibration session with operator prompts")
    rec.add_argument("--config", required=True, help="fleet YAML (the ports to record)")
    rec.add_argument("--out", required=True, help="recording to write (.mcap)")
    rec.add_argument("--segments", type=int, default=6, help="number of static poses")
    rec.add_argument("--segment-s", type=float, default=10.0, help="seconds per segment")
    rec.add_argument("--prompt", default=DEFAULT_PROMPT, help="prompt ({index}, {count})")
    rec.add_argument("--poses", help="YAML list, per segment {robot: [x, y, theta]} (world)")
    rec.set_defaults(func=_record)

    sol = sub.add_parser("solve", help="estimate offsets and biases, write one YAML per robot")
    add_solve_arguments(sol)

    mrp = sub.add_parser(
        "murp", help="MURP: convert the calibration trials and solve them (the documented recipe)"
    )
    mrp.add_argument("dir", help="folder holding the MURP NN/ trial folders")
    mrp.add_argument("--out", required=True, help="folder for <robot>.yaml, residuals.csv, trials/")
    mrp.add_argument(
        "--trials",
        default=",".join(str(t) for t in MURP_CALIBRATION_TRIALS),
        help="comma-separated trial numbers (default: the calibration trials 1-12)",
    )
    mrp.add_argument("--loss", choices=LOSSES, default="cauchy", help="scipy least_squares loss")
    mrp.add_argument(
        "--pair",
        choices=("affine", "offset", "none"),
        default="affine",
        help="per-robot-pair range correction (solve --per-pair-affine / --per-pair-offset)",
    )
    mrp.set_defaults(func=_murp)

    fac = sub.add_parser(
        "facing-prior", help="facing-bias coefficients per robot pair from MURP mocap truth"
    )
    fac.add_argument("--murp", required=True, help="MURP folder (holding NN/)")
    fac.add_argument("--trials", required=True, help="comma-separated trial numbers")
    fac.add_argument(
        "--layout-from",
        required=True,
        help="calibration YAML whose node offsets (antenna 1..6) give the antenna directions",
    )
    fac.add_argument("--out", required=True, help="facing prior YAML to write")
    fac.set_defaults(func=_facing_prior)

    err = sub.add_parser(
        "error-model", help="range-error correlation (ρ, L) of Eq. 1 from MURP mocap truth"
    )
    err.add_argument("--murp", required=True, help="MURP folder (holding NN/)")
    err.add_argument("--trials", required=True, help="comma-separated trial numbers")
    err.add_argument("--json", action="store_true")
    err.set_defaults(func=_error_model)

    chk = sub.add_parser("check", help="residuals of a calibration per node and per pair")
    chk.add_argument("recording", help="recording with ranges and known poses")
    chk.add_argument("--config", help="fleet YAML (default: the one in the recording)")
    chk.add_argument("--calibration", nargs="+", help="calibration YAML(s) (default: config's)")
    chk.add_argument("--per-pair", action="store_true", help="also list every directed pair")
    chk.add_argument("--facing-prior", help="also subtract this facing prior's term (YAML)")
    chk.add_argument("--json", action="store_true", help="print JSON")
    chk.set_defaults(func=_check)
