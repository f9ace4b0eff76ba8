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

import dataclasses
import datetime as dt
import hashlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml

from calibration.affine import MAX_ABS_SCALE, AffineBiasModel, PairAffine, affine_table
from runtime.config import ConfigError, FleetConfig, NodeConfig, RobotConfig, YamlTree, dump_yaml
from runtime.estimator.bias import RangeBiasModel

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

    def bias_model(self) -> RangeBiasModel:
        """The per-node biases (and pair affine terms) as the estimator's bias model."""
        return combined_bias_model([self])


def stamp(cal: Calibration) -> Calibration:
    """The calibration with the current UTC time and the tool version filled in."""
    now = dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    return dataclasses.replace(cal, created_utc=now, tool_version=tool_version())


def save_calibration(cal: Calibration, path: str | Path) -> None:
    """Write one robot's calibration YAML."""
    Path(path).write_text(cal.to_yaml())


def _get(tree: Mapping[str, Any], key: str, where: str, kind: type | tuple[type, ...]) -> Any:
    if key not in tree:
        raise CalibrationError(f"{where}: missing key {key!r}")
    value = tree[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise CalibrationError(f"{where}.{key}: expected {kind}, got {value!r}")
    return value


def _float(value: Any, where: str) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CalibrationError(f"{where}: expected a number, got {value!r}")
    return float(value)


def parse_calibration(text: str, source: str = "<string>") -> Calibration:
    """Parse and validate calibration YAML; errors name the file and the key."""
    try:
        tree = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{source}: not valid YAML: {exc}") from None
    if not isinstance(tree, dict):
        raise CalibrationError(f"{source}: expected a mapping at the top level")
    schema = tree.get("schema")
    if schema != SCHEMA:
        raise CalibrationError(f"{source}: schema: expected {SCHEMA!r}, got {schema!r}")
    robot_id = _get(tree, "robot_id", source, (str, int))
    nodes_raw = _get(tree, "nodes", source, list)
    nodes: list[NodeCalibration] = []
    seen: set[int] = set()
    for k, n in enumerate(nodes_raw):
        where = f"{source}: nodes[{k}]"
        if not isinstance(n, dict):
            raise CalibrationError(f"{where}: expected a mapping")
        nid = _get(n, "id", where, int)
        if nid in seen:
            raise CalibrationError(f"{where}.id: duplicate node id {nid}")
        seen.add(nid)
        off = _get(n, "offset_in_body_frame_m", where, list)
        std = n.get("offset_std_m", [None, None, None])
        if len(off) != 3 or not isinstance(std, list) or len(std) != 3:
            raise CalibrationError(
                f"{where}: offset_in_body_frame_m and offset_std_m need 3 values each"
            )
        offset = tuple(_float(v, f"{where}.offset_in_body_frame_m") for v in off)
        if any(math.isnan(v) for v in offset):
            raise CalibrationError(f"{where}.offset_in_body_frame_m: null component")
        nodes.append(
            NodeCalibration(
                id=nid,
                offset_in_body_frame_m=offset,  # type: ignore[arg-type]
                offset_std_m=tuple(_float(v, f"{where}.offset_std_m") for v in std),  # type: ignore[arg-type]
                range_bias_m=_float(n.get("range_bias_m", 0.0), f"{where}.range_bias_m"),
                range_bias_std_m=_float(n.get("range_bias_std_m"), f"{where}.range_bias_std_m"),
                n_samples=int(n.get("n_samples", 0)),
            )
        )
    res = tree.get("residuals") or {}
    tool = tree.get("tool") or {}
    src = tree.get("source") or {}
    affine = _parse_affine(text, source, str(robot_id)) if tree.get(AFFINE_KEY) else ()
    return Calibration(
        robot_id=str(robot_id),
        nodes=tuple(nodes),
        method=str(tree.get("method", "")),
        residual_rmse_m=_float(res.get("range_rmse_m"), f"{source}: residuals.range_rmse_m"),
        residual_median_abs_m=_float(
            res.get("range_median_abs_m"), f"{source}: residuals.range_median_abs_m"
        ),
        n_samples=int(res.get("n_samples", 0)),
        source_recording=str(src.get("recording", "")),
        source_sha256=str(src.get("sha256", "")),
        created_utc=str(tree.get("created_utc", "")),
        tool_version=str(tool.get("version", "")),
        notes=str(tree.get("notes", "")),
        pair_affine=affine,
    )


def _parse_affine(text: str, source: str, robot_id: str) -> tuple[PairAffine, ...]:
    """The ``pair_affine_corrections`` list; errors name the file, the line and the key."""
    try:
        yt = YamlTree(text, source)
        top = yt.mapping(yt.root, "", None)
        out: list[PairAffine] = []
        peers: set[str] = set()
        for k, item in enumerate(yt.sequence(top[AFFINE_KEY][1], AFFINE_KEY)):
            where = f"{AFFINE_KEY}[{k}]"
            m = yt.mapping(item, where, _AFFINE_FIELDS, _AFFINE_FIELDS[:4])

            def opt(name: str, m: dict = m, where: str = where) -> float:
                if name not in m or yt.scalar(m[name][1], f"{where}.{name}") is None:
                    return math.nan
                return yt.number(m[name][1], f"{where}.{name}", minimum=0.0)

            local = str(yt.scalar(m["robot_local"][1], f"{where}.robot_local"))
            peer = str(yt.scalar(m["robot_peer"][1], f"{where}.robot_peer"))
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
            n_node = m.get("n_samples")
            out.append(
                PairAffine(
                    robot_local=local,
                    robot_peer=peer,
                    range_scale=scale,
                    range_offset_m=yt.number(m["range_offset_m"][1], f"{where}.range_offset_m"),
                    range_scale_std=opt("range_scale_std"),
                    range_offset_std_m=opt("range_offset_std_m"),
                    n_samples=(
                        0
                        if n_node is None
                        else yt.integer(n_node[1], f"{where}.n_samples", minimum=0)
                    ),
                    center_distance_span_m=opt("center_distance_span_m"),
                    rmse_before_m=opt("rmse_before_m"),
                    rmse_after_m=opt("rmse_after_m"),
                )
            )
    except ConfigError as exc:
        raise CalibrationError(str(exc)) from None
    return tuple(out)


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate one robot's calibration file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read calibration file: {exc.strerror}") from None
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
    nodes = tuple(NodeConfig(n.id, by_id[n.id].offset_in_body_frame_m) for n in robot_config.nodes)
    return dataclasses.replace(robot_config, nodes=nodes)


def combined_bias_model(calibrations: Iterable[Calibration]) -> RangeBiasModel:
    """One bias model with the node biases of several robots; with pair affine corrections
    an :class:`calibration.affine.AffineBiasModel` (its ``correct`` applies them).

    Raises :class:`CalibrationError` when two robots' files give different corrections for
    the same robot pair.
    """
    node_m: dict[int, float] = {}
    robot_of: dict[int, str] = {}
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


def resolve_calibrations(config: FleetConfig) -> tuple[FleetConfig, dict[str, Calibration]]:
    """Load every robot's referenced calibration and apply it (the runtime's entry point).

    Returns the config with the calibrated node offsets and the calibrations by robot id
    (their per-node biases: :func:`combined_bias_model`). Raises :class:`CalibrationError`
    naming the file on a missing or malformed file or an id mismatch.
    """
    robots = dict(config.robots)
    cals: dict[str, Calibration] = {}
    for rid, robot in config.robots.items():
        if robot.calibration is None:
            continue
        cal = load_calibration(robot.calibration)
        try:
            robots[rid] = apply_calibration(robot, cal)
        except CalibrationError as exc:
            raise CalibrationError(f"{robot.calibration}: {exc}") from None
        cals[rid] = cal
    try:  # the pair corrections in two robots' files must agree
        combined_bias_model(cals.values())
    except CalibrationError as exc:
        files = ", ".join(str(config.robots[rid].calibration) for rid in cals)
        raise CalibrationError(f"{files}: {exc}") from None
    return dataclasses.replace(config, robots=robots), cals
