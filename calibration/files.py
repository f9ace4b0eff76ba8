"""Versioned per-robot calibration files (YAML) and their use by the runtime.

One file per robot (field practice 4.6): node ids, node offsets C_i^k in the body frame with
standard deviations, per-node range biases, optional per-robot-pair affine corrections
(:mod:`calibration.affine`), residual statistics, sample counts, creation date, tool version
and the source recording's SHA-256.
Key names carry the frame and the unit; the range model is written into the file::

    schema: relpose.calibration/v1
    robot_id: "1"
    nodes:
      - {id: 0, offset_in_body_frame_m: [0.28, 0.16, 0.0], offset_std_m: [...], range_bias_m: 0.1}

The runtime loads a calibration by reference from the fleet config
(:func:`load_calibration`) and :func:`apply_calibration` refuses one whose robot or node ids do
not match the configured robot.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import logging
import math
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from calibration.affine import MAX_ABS_SCALE, AffineBiasModel, PairAffine, affine_table
from runtime.config import (
    ConfigError,
    FleetConfig,
    NodeConfig,
    RobotConfig,
    YamlTree,
    _join,
    dump_yaml,
)
from runtime.estimator.bias import RangeBiasModel

log = logging.getLogger(__name__)

SCHEMA = "relpose.calibration/v1"
CONVENTIONS = {
    "body_frame": "x forward, y left, z up, theta counter-clockwise; origin = odometry reference",
    "offset": "offset_in_body_frame_m = position of the node in the robot body frame (C_i^k)",
    "range_model": "measured = |p_k - p_l| + range_bias_m[k] + range_bias_m[l]",
    "transform_naming": "T_a_b = pose of b in frame a",
    "pair_affine": (
        "for every range between a node k of robot_local and a node l of robot_peer, measured by"
        " either robot: corrected_range_m = measured_range_m - range_bias_m[k] - range_bias_m[l]"
        " - (range_scale * measured_range_m + range_offset_m)"
    ),
}
AFFINE_KEY = "pair_affine_corrections"
_AFFINE_FIELDS = (
    "robot_local",
    "robot_peer",
    "range_scale",
    "range_offset_m",
    "range_scale_std",
    "range_offset_std_m",
    "n_samples",
    "center_distance_span_m",
    "rmse_before_m",
    "rmse_after_m",
)


class CalibrationError(ValueError):
    """A calibration file is malformed, or does not match the configured robot."""


def tool_version() -> str:
    """Version of the installed relpose distribution."""
    try:
        return metadata.version("relpose")
    except metadata.PackageNotFoundError:
        return "unknown"


def file_sha256(path: str | Path) -> str:
    """SHA-256 hex digest of a file (the source recording's hash)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True, slots=True)
class NodeCalibration:
    """One node: offset C_i^k in the body frame (m) with its standard deviation (NaN where the
    component was not estimated), range bias (m) with its standard deviation, sample count."""

    id: int
    offset_in_body_frame_m: tuple[float, float, float]
    offset_std_m: tuple[float, float, float]
    range_bias_m: float
    range_bias_std_m: float
    n_samples: int


@dataclass(frozen=True)
class Calibration:
    """A robot's calibration (see the module docstring for the file format)."""

    robot_id: str
    nodes: tuple[NodeCalibration, ...]
    method: str
    residual_rmse_m: float
    residual_median_abs_m: float
    n_samples: int
    source_recording: str
    source_sha256: str
    created_utc: str = ""
    tool_version: str = ""
    notes: str = ""
    pair_affine: tuple[PairAffine, ...] = ()
    # line of "robot_id" and "nodes" in the file read (for located id-mismatch errors)
    key_lines: dict[str, int] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @property
    def node_ids(self) -> tuple[int, ...]:
        """Node ids in file order."""
        return tuple(n.id for n in self.nodes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form, as written to YAML."""

        def num(v: float) -> float | None:
            return None if math.isnan(v) else round(float(v), 6)

        return {
            "schema": SCHEMA,
            "robot_id": self.robot_id,
            "created_utc": self.created_utc,
            "tool": {"name": "relpose calibrate", "version": self.tool_version},
            "method": self.method,
            "source": {"recording": self.source_recording, "sha256": self.source_sha256},
            "conventions": dict(CONVENTIONS),
            "nodes": [
                {
                    "id": n.id,
                    "offset_in_body_frame_m": [num(v) for v in n.offset_in_body_frame_m],
                    "offset_std_m": [num(v) for v in n.offset_std_m],
                    "range_bias_m": num(n.range_bias_m),
                    "range_bias_std_m": num(n.range_bias_std_m),
                    "n_samples": n.n_samples,
                }
                for n in self.nodes
            ],
            AFFINE_KEY: [
                {
                    "robot_local": p.robot_local,
                    "robot_peer": p.robot_peer,
                    "range_scale": num(p.range_scale),
                    "range_offset_m": num(p.range_offset_m),
                    "range_scale_std": num(p.range_scale_std),
                    "range_offset_std_m": num(p.range_offset_std_m),
                    "n_samples": p.n_samples,
                    "center_distance_span_m": num(p.center_distance_span_m),
                    "rmse_before_m": num(p.rmse_before_m),
                    "rmse_after_m": num(p.rmse_after_m),
                }
                for p in self.pair_affine
            ],
            "residuals": {
                "range_rmse_m": num(self.residual_rmse_m),
                "range_median_abs_m": num(self.residual_median_abs_m),
                "n_samples": self.n_samples,
            },
            "notes": self.notes,
        }

    def to_yaml(self) -> str:
        """The calibration as YAML text."""
        return dump_yaml(self.to_dict())


def stamp(cal: Calibration) -> Calibration:
    """The calibration with the current UTC time and the tool version filled in."""
    now = dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    return dataclasses.replace(cal, created_utc=now, tool_version=tool_version())


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to a temporary file of its own beside ``path``, fsync it, rename it over
    ``path`` and fsync the folder: a reader never sees a partial file, a power cut leaves the
    old file or the new one, and two writers into one folder do not share a temporary file
    (which is removed if the write fails)."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the file from the service's user
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(p.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_calibration(cal: Calibration, path: str | Path) -> None:
    """Write one robot's calibration YAML (atomically)."""
    write_text_atomic(path, cal.to_yaml())


_TOP_KEYS = (
    "schema",
    "robot_id",
    "created_utc",
    "tool",
    "method",
    "source",
    "conventions",
    "nodes",
    AFFINE_KEY,
    "residuals",
    "notes",
)
_NODE_KEYS = (
    "id",
    "offset_in_body_frame_m",
    "offset_std_m",
    "range_bias_m",
    "range_bias_std_m",
    "n_samples",
)
_RESIDUAL_KEYS = ("range_rmse_m", "range_median_abs_m", "n_samples")


def _optional_number(yt: YamlTree, m: Mapping[str, Any], name: str, where: str) -> float:
    """A finite number >= 0 at ``where.name``, NaN when absent or null (not estimated)."""
    if name not in m or yt.scalar(m[name][1], _join(where, name)) is None:
        return math.nan
    return yt.number(m[name][1], _join(where, name), minimum=0.0)


def _text(yt: YamlTree, m: Mapping[str, Any], name: str, where: str = "") -> str:
    """A string field (empty when absent or null); numbers are refused, not stringified."""
    if name not in m:
        return ""
    value = yt.scalar(m[name][1], _join(where, name))
    if value is None:
        return ""
    if isinstance(value, dt.date | dt.datetime):  # an unquoted ISO date in a hand-edited file
        return value.isoformat().replace("+00:00", "Z")
    if not isinstance(value, str):
        raise yt.error(m[name][1], _join(where, name), f"expected a string, got {value!r}")
    return value


def _count(yt: YamlTree, m: Mapping[str, Any], name: str, where: str) -> int:
    return 0 if name not in m else yt.integer(m[name][1], _join(where, name), minimum=0)


def _sub_mapping(
    yt: YamlTree, m: Mapping[str, Any], name: str, allowed: tuple[str, ...]
) -> dict[str, Any]:
    """An optional nested mapping (null or absent = empty) with only ``allowed`` keys."""
    if name not in m or m[name][1].tag == "tag:yaml.org,2002:null":
        return {}
    return yt.mapping(m[name][1], name, allowed)


def parse_calibration(text: str, source: str = "<string>") -> Calibration:
    """Parse and validate calibration YAML; errors read "FILE:LINE: KEY: message".

    Unknown keys, wrong types and non-finite numbers are refused.
    """
    try:
        return _parse(text, source)
    except ConfigError as exc:
        raise CalibrationError(str(exc)) from None


def _parse(text: str, source: str) -> Calibration:
    yt = YamlTree(text, source)
    if yt.root is None:
        raise ConfigError(source, 1, "<file>", "empty calibration file")
    top = yt.mapping(yt.root, "", _TOP_KEYS, required=("schema", "robot_id", "nodes"))
    schema = yt.scalar(top["schema"][1], "schema")
    if schema != SCHEMA:
        raise yt.error(top["schema"][1], "schema", f"expected {SCHEMA!r}, got {schema!r}")
    rnode = top["robot_id"][1]
    robot_id = yt.identifier(rnode, "robot_id")
    lines = {"robot_id": rnode.start_mark.line + 1, "nodes": top["nodes"][0].start_mark.line + 1}
    nodes: list[NodeCalibration] = []
    for k, item in enumerate(yt.sequence(top["nodes"][1], "nodes")):
        where = f"nodes[{k}]"
        n = yt.mapping(item, where, _NODE_KEYS, required=("id", "offset_in_body_frame_m"))
        nid = yt.integer(n["id"][1], f"{where}.id", minimum=0)
        if any(c.id == nid for c in nodes):
            raise yt.error(n["id"][1], f"{where}.id", f"duplicate node id {nid}")
        offset = yt.vector(n["offset_in_body_frame_m"][1], f"{where}.offset_in_body_frame_m", 3)
        std = (math.nan, math.nan, math.nan)
        if "offset_std_m" in n:
            skey = f"{where}.offset_std_m"
            items = yt.sequence(n["offset_std_m"][1], skey)
            if len(items) != 3:
                raise yt.error(n["offset_std_m"][1], skey, f"expected 3 values, got {len(items)}")
            std = tuple(
                math.nan
                if yt.scalar(v, f"{skey}[{i}]") is None
                else yt.number(v, f"{skey}[{i}]", minimum=0.0)
                for i, v in enumerate(items)
            )
        bias = 0.0
        if "range_bias_m" in n:
            bias = yt.number(n["range_bias_m"][1], f"{where}.range_bias_m")
        nodes.append(
            NodeCalibration(
                id=nid,
                offset_in_body_frame_m=offset,  # type: ignore[arg-type]
                offset_std_m=std,  # type: ignore[arg-type]
                range_bias_m=bias,
                range_bias_std_m=_optional_number(yt, n, "range_bias_std_m", where),
                n_samples=_count(yt, n, "n_samples", where),
            )
        )
    res = _sub_mapping(yt, top, "residuals", _RESIDUAL_KEYS)
    tool = _sub_mapping(yt, top, "tool", ("name", "version"))
    src = _sub_mapping(yt, top, "source", ("recording", "sha256"))
    conventions = _sub_mapping(yt, top, "conventions", tuple(CONVENTIONS))
    for name in conventions:
        _text(yt, conventions, name, "conventions")
    _text(yt, tool, "name", "tool")
    has_affine = AFFINE_KEY in top and top[AFFINE_KEY][1].tag != "tag:yaml.org,2002:null"
    affine = _parse_affine(yt, top, robot_id, lines) if has_affine else ()
    return Calibration(
        robot_id=robot_id,
        nodes=tuple(nodes),
        method=_text(yt, top, "method"),
        residual_rmse_m=_optional_number(yt, res, "range_rmse_m", "residuals"),
        residual_median_abs_m=_optional_number(yt, res, "range_median_abs_m", "residuals"),
        n_samples=_count(yt, res, "n_samples", "residuals"),
        source_recording=_text(yt, src, "recording", "source"),
        source_sha256=_text(yt, src, "sha256", "source"),
        created_utc=_text(yt, top, "created_utc"),
        tool_version=_text(yt, tool, "version", "tool"),
        notes=_text(yt, top, "notes"),
        pair_affine=affine,
        key_lines=lines,
    )


def _parse_affine(
    yt: YamlTree, top: Mapping[str, Any], robot_id: str, lines: dict[str, int]
) -> tuple[PairAffine, ...]:
    """The ``pair_affine_corrections`` list; errors name the file, the line and the key.
    The line of each entry's ``robot_peer`` goes into ``lines`` (checked against a config
    later: :func:`check_pair_corrections`)."""
    out: list[PairAffine] = []
    peers: set[str] = set()
    for k, item in enumerate(yt.sequence(top[AFFINE_KEY][1], AFFINE_KEY)):
        where = f"{AFFINE_KEY}[{k}]"
        m = yt.mapping(item, where, _AFFINE_FIELDS, _AFFINE_FIELDS[:4])
        local = yt.identifier(m["robot_local"][1], f"{where}.robot_local")
        peer = yt.identifier(m["robot_peer"][1], f"{where}.robot_peer")
        lines[f"{where}.robot_peer"] = m["robot_peer"][1].start_mark.line + 1
        if local != robot_id:
            raise yt.error(
                m["robot_local"][1],
                f"{where}.robot_local",
                f"must be this file's robot_id {robot_id!r}, got {local!r}",
            )
        if peer == local or peer in peers:
            why = "equals robot_local" if peer == local else "duplicate pair"
            raise yt.error(m["robot_peer"][1], f"{where}.robot_peer", f"{why}: {peer!r}")
        peers.add(peer)
        scale = yt.number(m["range_scale"][1], f"{where}.range_scale")
        if abs(scale) >= MAX_ABS_SCALE:
            raise yt.error(
                m["range_scale"][1],
                f"{where}.range_scale",
                f"|range_scale| must be below {MAX_ABS_SCALE}, got {scale}",
            )
        out.append(
            PairAffine(
                robot_local=local,
                robot_peer=peer,
                range_scale=scale,
                range_offset_m=yt.number(m["range_offset_m"][1], f"{where}.range_offset_m"),
                range_scale_std=_optional_number(yt, m, "range_scale_std", where),
                range_offset_std_m=_optional_number(yt, m, "range_offset_std_m", where),
                n_samples=_count(yt, m, "n_samples", where),
                center_distance_span_m=_optional_number(yt, m, "center_distance_span_m", where),
                rmse_before_m=_optional_number(yt, m, "rmse_before_m", where),
                rmse_after_m=_optional_number(yt, m, "rmse_after_m", where),
            )
        )
    return tuple(out)


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate one robot's calibration file (UTF-8 YAML)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read calibration file: {exc.strerror}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise CalibrationError(f"{p}:{line}: <file>: not UTF-8 text at byte {exc.start}") from None
    return parse_calibration(text, str(p))


def apply_calibration(robot_config: RobotConfig, calibration: Calibration) -> RobotConfig:
    """The robot config with its node offsets taken from ``calibration``.

    Raises :class:`CalibrationError` when the robot id differs or the node ids are not
    exactly the configured ones (a calibration of other hardware must not be used).
    """
    if calibration.robot_id != robot_config.id:
        raise CalibrationError(
            f"calibration is for robot {calibration.robot_id!r}, config robot is "
            f"{robot_config.id!r}"
        )
    want = sorted(n.id for n in robot_config.nodes)
    have = sorted(calibration.node_ids)
    if want != have:
        missing = sorted(set(want) - set(have))
        extra = sorted(set(have) - set(want))
        raise CalibrationError(
            f"robot {robot_config.id!r}: calibration node ids {have} do not match the "
            f"configured ids {want} (missing {missing}, unexpected {extra})"
        )
    by_id = {n.id: n for n in calibration.nodes}
    replaced = [
        n.id
        for n in robot_config.nodes
        if n.offset_m is not None
        and max(abs(a - b) for a, b in zip(n.offset_m, by_id[n.id].offset_in_body_frame_m,
                                           strict=True)) > 1e-9
    ]  # fmt: skip
    if replaced:  # not silently: the config says one thing and the calibration another
        log.warning(
            "robot %r: the calibration's node offsets replace the config's offset_m of nodes %s",
            robot_config.id, replaced,
        )  # fmt: skip
    nodes = tuple(NodeConfig(n.id, by_id[n.id].offset_in_body_frame_m) for n in robot_config.nodes)
    return dataclasses.replace(robot_config, nodes=nodes)


def combined_bias_model(
    calibrations: Iterable[Calibration], node_robot: Mapping[int, str] | None = None
) -> RangeBiasModel:
    """One bias model with the node biases of several robots; with pair affine corrections
    an :class:`calibration.affine.AffineBiasModel` (its ``correct`` applies them).

    ``node_robot``: the robot of every node of the fleet (:func:`fleet_node_robots`), so that
    a pair correction to a peer without a calibration file of its own still finds the peer's
    nodes (without it, only the calibrated robots' nodes are known, and a range to any other
    robot's node is left uncorrected).

    Raises :class:`CalibrationError` when two robots' files give different corrections for
    the same robot pair.
    """
    node_m: dict[int, float] = {}
    robot_of: dict[int, str] = dict(node_robot or {})
    affine: list[PairAffine] = []
    for cal in calibrations:
        node_m.update({n.id: n.range_bias_m for n in cal.nodes})
        robot_of.update(dict.fromkeys(cal.node_ids, cal.robot_id))
        affine.extend(cal.pair_affine)
    if not affine:
        return RangeBiasModel(node_m=node_m)
    try:
        table = affine_table(affine, robot_of)
    except ValueError as exc:
        raise CalibrationError(f"{AFFINE_KEY}: {exc}") from None
    return AffineBiasModel(node_m=node_m, affine=table)


def fleet_node_robots(config: FleetConfig) -> dict[int, str]:
    """Node id -> robot id over the whole fleet config."""
    return {n.id: rid for rid, robot in config.robots.items() for n in robot.nodes}


def _fleet_reference(config: FleetConfig, index: int, robot_id: str) -> str:
    """Where the fleet config references robot ``index``'s calibration: "FLEET:LINE:
    robots[i].calibration (robot 'r2')", without the line when the config did not come from a
    readable YAML file (a recording's embedded config, a config built in code)."""
    key = f"robots[{index}].calibration (robot {robot_id!r})"
    try:
        yt = YamlTree(Path(config.source).read_text(encoding="utf-8"), config.source)
        top = yt.mapping(yt.root, "", None)
        robot = yt.mapping(yt.sequence(top["robots"][1], "robots")[index], "robots", None)
        if str(yt.scalar(robot["id"][1], "id")) == robot_id:
            return f"{config.source}:{robot['calibration'][0].start_mark.line + 1}: {key}"
    except (OSError, UnicodeDecodeError, ConfigError, KeyError, IndexError):
        pass
    return f"{config.source}: {key}"


def calibrated_robot(robot: RobotConfig, cal: Calibration, source: str | Path) -> RobotConfig:
    """``robot`` with ``cal``'s node offsets, once ``cal`` is checked to be that robot's;
    errors name ``source`` (the file, or where a recording carries it) and the key's line."""
    if cal.robot_id != robot.id:
        raise _located(cal, source, "robot_id", f"is {cal.robot_id!r}, expected {robot.id!r}")
    try:
        return apply_calibration(robot, cal)
    except CalibrationError as exc:
        raise _located(cal, source, "nodes", str(exc)) from None


def _located(cal: Calibration, path: str | Path, key: str, message: str) -> CalibrationError:
    line = cal.key_lines.get(key)
    return CalibrationError(f"{path}:{line}: {key}: {message}" if line else f"{path}: {message}")


def check_pair_corrections(
    cals: Mapping[str, Calibration], paths: Mapping[str, str | Path], robots: Iterable[str]
) -> None:
    """Every pair correction of ``cals`` (robot id → calibration read from ``paths[id]``) must
    name a configured robot as ``robot_peer``, and appear in the peer's file too when that
    file is among ``cals``; raises :class:`CalibrationError` naming the file, line and key."""
    known = sorted(robots)
    for rid, cal in cals.items():
        for k, p in enumerate(cal.pair_affine):
            key = f"{AFFINE_KEY}[{k}].robot_peer"
            if p.robot_peer not in known:
                message = f"unknown robot {p.robot_peer!r} (known: {', '.join(known)})"
                raise _located(cal, Path(paths[rid]), key, message)
            peer = cals.get(p.robot_peer)
            if peer is not None and not any(q.robot_peer == rid for q in peer.pair_affine):
                raise _located(
                    cal,
                    Path(paths[rid]),
                    key,
                    f"robot pair {rid}-{p.robot_peer} is missing from {paths[p.robot_peer]} "
                    "(each pair appears in both robots' files)",
                )


def resolve_calibrations(config: FleetConfig) -> tuple[FleetConfig, dict[str, Calibration]]:
    """Load every robot's referenced calibration and apply it (the runtime's entry point).

    Returns the config with the calibrated node offsets and the calibrations by robot id
    (their per-node biases: :func:`combined_bias_model`). Raises :class:`CalibrationError` on
    a missing or malformed file or an id mismatch, naming the fleet config's reference
    (``robots[i].calibration`` and the robot) and the calibration file, line and key.
    """
    robots = dict(config.robots)
    cals: dict[str, Calibration] = {}
    paths: dict[str, Path] = {}
    for index, (rid, robot) in enumerate(config.robots.items()):
        if robot.calibration is None:
            continue
        try:
            cal = load_calibration(robot.calibration)
            robots[rid] = calibrated_robot(robot, cal, robot.calibration)
        except CalibrationError as exc:
            raise CalibrationError(f"{_fleet_reference(config, index, rid)}: {exc}") from None
        cals[rid] = cal
        paths[rid] = robot.calibration
    check_pair_corrections(cals, paths, config.robots)
    try:  # the pair corrections in two robots' files must agree
        combined_bias_model(cals.values(), fleet_node_robots(config))
    except CalibrationError as exc:
        files = ", ".join(str(p) for p in paths.values())
        raise CalibrationError(f"{files}: {exc}") from None
    return dataclasses.replace(config, robots=robots), cals
