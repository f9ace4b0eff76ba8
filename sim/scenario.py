"""Simulator scenarios: robots (fleet schema), bodies, paths, sensor models and rates.

A scenario YAML file reuses the fleet configuration's ``robots`` section
(:func:`runtime.config.parse_robots`) and adds ``area_m``, ``bodies``, ``paths``, ``uwb`` and
``odometry``; see ``docs/sim.md``. Errors are :class:`runtime.config.ConfigError` naming the
file, line and key. Presets live in ``sim/presets/*.yaml`` and are loaded by name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from runtime.config import ConfigError, RobotConfig, YamlTree, parse_robots

PRESET_DIR = Path(__file__).resolve().parent / "presets"

FRAME_KINDS = ("node_frame2", "node_frame3", "node_frame5")
ODOMETRY_FORMATS = ("odometry", "local_position_ned", "wheel_distance", "pose", "ticks")
PATH_KINDS = ("static", "waypoints", "random_waypoints")
BODY_SHAPES = ("disc", "box")


@dataclass(frozen=True, slots=True)
class BodyConfig:
    """A robot body as an occluder: a disc (radius) or box (half extents) from floor to top_m."""

    shape: str = "disc"
    radius_m: float = 0.15
    half_extent_m: tuple[float, float] = (0.15, 0.15)
    top_m: float = 0.4


@dataclass(frozen=True, slots=True)
class PathConfig:
    """How one robot moves (see :mod:`sim.paths`)."""

    kind: str = "static"
    start: tuple[float, float, float] | None = None  # None: origin, or random for random paths
    waypoints: tuple[tuple[float, float], ...] = ()
    loop: bool = True
    count: int = 20
    margin_m: float = 0.5
    max_speed_mps: float = 0.2
    max_accel_mps2: float = 0.3
    max_yaw_rate_rad_s: float = 0.6
    max_yaw_accel_rad_s2: float = 1.5
    line: int = field(default=0, compare=False)


@dataclass(frozen=True, slots=True)
class UwbModel:
    """UWB range error model (metres unless named otherwise); see ``docs/sim.md``."""

    rate_hz: float = 50.0
    frame: str = "node_frame3"
    intra_robot: bool = True
    noise_m: float = 0.04
    node_bias_sigma_m: float = 0.0
    common_offset_m: float = 0.0
    multipath_sigma_m: float = 0.0
    multipath_length_m: float = 0.7
    multipath_features: int = 64
    nlos_mean_m: float = 0.25
    outlier_rate: float = 0.0
    outlier_max_m: float = 2.0
    dropout_rate: float = 0.0
    max_range_m: float = 50.0
    clock_offset_max_s: float = 100.0
    latency_s: float = 0.002
    jitter_s: float = 0.0005
    split_rate: float = 0.1


@dataclass(frozen=True, slots=True)
class OdometryModel:
    """Odometry error model and output format; see ``docs/sim.md``."""

    rate_hz: float = 20.0
    format: str = "odometry"
    scale_sigma: float = 0.01
    heading_drift_rad_per_m: float = 0.005
    noise_frac: float = 0.02
    noise_rad_per_rad: float = 0.02
    noise_rad_per_m: float = 0.002
    wheel_base_m: float = 0.3
    ticks_per_m: float = 10000.0
    clock_offset_max_s: float = 100.0
    latency_s: float = 0.003
    jitter_s: float = 0.0005
    split_rate: float = 0.1


UWB_PRESETS: dict[str, dict[str, Any]] = {
    "ideal": {"noise_m": 0.0, "nlos_mean_m": 0.0, "jitter_s": 0.0, "split_rate": 0.0},
    "default": {},
    # tuned against Table I with sim.paper_noise (docs/sim.md)
    "paper": {
        "noise_m": 0.045,
        "multipath_sigma_m": 0.09,
        "multipath_length_m": 0.7,
        "common_offset_m": 0.2,
        "nlos_mean_m": 0.0,
    },
    "field": {
        "noise_m": 0.05,
        "node_bias_sigma_m": 0.05,
        "multipath_sigma_m": 0.06,
        "outlier_rate": 0.01,
        "dropout_rate": 0.02,
    },
}


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario."""

    name: str
    duration_s: float
    area_m: tuple[tuple[float, float], tuple[float, float]]
    robots: dict[str, RobotConfig]
    bodies: dict[str, BodyConfig]
    paths: dict[str, PathConfig]
    uwb: UwbModel = field(default_factory=UwbModel)
    odometry: OdometryModel = field(default_factory=OdometryModel)
    truth_rate_hz: float = 100.0
    source: str = "<string>"
    # line of each sensor section's rate (of the section when the rate is not given, else 1),
    # for errors found while simulating: {"uwb.rate_hz": line, "odometry.rate_hz": line}
    lines: dict[str, int] = field(default_factory=dict, compare=False)

    def line_of(self, key: str) -> int:
        """The scenario file's line of ``key`` (1 when not known)."""
        return self.lines.get(key, 1)

    def with_duration(self, duration_s: float) -> Scenario:
        """A copy with another duration."""
        if duration_s <= 0:
            raise ValueError(f"duration must be > 0, got {duration_s}")
        return dataclasses.replace(self, duration_s=float(duration_s))


_TOP = (
    "name",
    "duration_s",
    "area_m",
    "truth_rate_hz",
    "robots",
    "bodies",
    "paths",
    "uwb",
    "odometry",
)


def _dataclass_fields(
    tree: YamlTree,
    node: yaml.Node,
    key: str,
    cls: type,
    base: dict[str, Any],
    skip: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Read scalar fields of a model dataclass, typed after the defaults, onto ``base``."""
    names = tuple(f.name for f in dataclasses.fields(cls))
    m = tree.mapping(node, key, names + skip)
    out = dict(base)
    defaults = cls()
    for name, (_, vnode) in m.items():
        if name in skip:
            continue
        sub = f"{key}.{name}"
        default = getattr(defaults, name)
        if isinstance(default, bool):
            out[name] = tree.boolean(vnode, sub)
        elif isinstance(default, int):
            out[name] = tree.integer(vnode, sub, minimum=1)
        elif isinstance(default, float):
            out[name] = tree.number(vnode, sub, minimum=0.0)
        else:
            out[name] = tree.scalar(vnode, sub)
    return out


def _parse_uwb(tree: YamlTree, node: yaml.Node | None) -> UwbModel:
    if node is None:
        return UwbModel()
    m = tree.mapping(node, "uwb", None)
    base: dict[str, Any] = {}
    if "preset" in m:
        preset = tree.choice(m["preset"][1], "uwb.preset", tuple(UWB_PRESETS))
        base = dict(UWB_PRESETS[preset])
    vals = _dataclass_fields(tree, node, "uwb", UwbModel, base, skip=("preset",))
    if "frame" in m:
        vals["frame"] = tree.choice(m["frame"][1], "uwb.frame", FRAME_KINDS)
    for name in ("rate_hz", "max_range_m", "multipath_length_m"):
        if name in m:
            tree.number(m[name][1], f"uwb.{name}", positive=True)
    for name in ("outlier_rate", "dropout_rate", "split_rate"):
        if name in m and vals[name] > 1.0:
            raise tree.error(m[name][1], f"uwb.{name}", "a probability must be <= 1")
    return UwbModel(**vals)


def _parse_odometry(tree: YamlTree, node: yaml.Node | None) -> OdometryModel:
    if node is None:
        return OdometryModel()
    m = tree.mapping(node, "odometry", None)
    vals = _dataclass_fields(tree, node, "odometry", OdometryModel, {})
    if "format" in m:
        vals["format"] = tree.choice(m["format"][1], "odometry.format", ODOMETRY_FORMATS)
    for name in ("rate_hz", "wheel_base_m", "ticks_per_m"):
        if name in m:
            tree.number(m[name][1], f"odometry.{name}", positive=True)
    return OdometryModel(**vals)


def _parse_body(tree: YamlTree, node: yaml.Node, key: str) -> BodyConfig:
    m = tree.mapping(node, key, ("shape", "radius_m", "half_extent_m", "top_m"))
    vals: dict[str, Any] = {}
    if "shape" in m:
        vals["shape"] = tree.choice(m["shape"][1], f"{key}.shape", BODY_SHAPES)
    if "radius_m" in m:
        vals["radius_m"] = tree.number(m["radius_m"][1], f"{key}.radius_m", positive=True)
    if "half_extent_m" in m:
        he = tree.vector(m["half_extent_m"][1], f"{key}.half_extent_m", 2)
        if min(he) <= 0:
            raise tree.error(m["half_extent_m"][1], f"{key}.half_extent_m", "must be > 0")
        vals["half_extent_m"] = he
    if "top_m" in m:
        vals["top_m"] = tree.number(m["top_m"][1], f"{key}.top_m", positive=True)
    return BodyConfig(**vals)


def _inside(area: tuple[tuple[float, float], tuple[float, float]], x: float, y: float) -> bool:
    return area[0][0] <= x <= area[0][1] and area[1][0] <= y <= area[1][1]


def _parse_path(
    tree: YamlTree,
    node: yaml.Node,
    key: str,
    area: tuple[tuple[float, float], tuple[float, float]],
) -> PathConfig:
    names = tuple(f.name for f in dataclasses.fields(PathConfig) if f.name != "line")
    m = tree.mapping(node, key, names, required=("kind",))
    vals: dict[str, Any] = {"kind": tree.choice(m["kind"][1], f"{key}.kind", PATH_KINDS)}
    vals["line"] = node.start_mark.line + 1
    if "start" in m:
        start = tree.vector(m["start"][1], f"{key}.start", 3)
        if not _inside(area, start[0], start[1]):
            raise tree.error(m["start"][1], f"{key}.start", f"outside the area {area}")
        vals["start"] = start
    if "waypoints" in m:
        wps = []
        for i, wnode in enumerate(tree.sequence(m["waypoints"][1], f"{key}.waypoints")):
            wp = tree.vector(wnode, f"{key}.waypoints[{i}]", 2)
            if not _inside(area, *wp):
                raise tree.error(wnode, f"{key}.waypoints[{i}]", f"outside the area {area}")
            wps.append(wp)
        vals["waypoints"] = tuple(wps)
    if vals["kind"] == "waypoints" and not vals.get("waypoints"):
        raise tree.error(node, f"{key}.waypoints", "a waypoints path needs waypoints")
    if "loop" in m:
        vals["loop"] = tree.boolean(m["loop"][1], f"{key}.loop")
    if "count" in m:
        vals["count"] = tree.integer(m["count"][1], f"{key}.count", minimum=1)
    if "margin_m" in m:
        vals["margin_m"] = tree.number(m["margin_m"][1], f"{key}.margin_m", minimum=0.0)
    for name in (
        "max_speed_mps",
        "max_accel_mps2",
        "max_yaw_rate_rad_s",
        "max_yaw_accel_rad_s2",
    ):
        if name in m:
            vals[name] = tree.number(m[name][1], f"{key}.{name}", positive=True)
    if vals["kind"] == "random_waypoints":
        margin = vals.get("margin_m", PathConfig.margin_m)
        if 2 * margin >= min(area[0][1] - area[0][0], area[1][1] - area[1][0]):
            raise tree.error(node, f"{key}.margin_m", "margin leaves no room in the area")
    return PathConfig(**vals)


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate a scenario YAML text (errors name ``source``, line and key)."""
    tree = YamlTree(text, source)
    if tree.root is None:
        raise ConfigError(source, 1, "robots", "empty scenario")
    m = tree.mapping(tree.root, "", _TOP, required=("robots", "paths", "area_m"))
    name = tree.string(m["name"][1], "name") if "name" in m else Path(source).stem
    duration = (
        tree.number(m["duration_s"][1], "duration_s", positive=True) if "duration_s" in m else 60.0
    )
    am = tree.mapping(m["area_m"][1], "area_m", ("x", "y"), required=("x", "y"))
    area_xy = []
    for axis in ("x", "y"):
        lo, hi = tree.vector(am[axis][1], f"area_m.{axis}", 2)
        if hi <= lo:
            raise tree.error(am[axis][1], f"area_m.{axis}", "expected [min, max] with min < max")
        area_xy.append((lo, hi))
    area = (area_xy[0], area_xy[1])
    truth_rate = (
        tree.number(m["truth_rate_hz"][1], "truth_rate_hz", positive=True)
        if "truth_rate_hz" in m
        else 100.0
    )
    base_dir = Path(source).parent if not source.startswith("<") else None
    robots = parse_robots(tree, m["robots"][1], "robots", base_dir)
    for rid, robot in robots.items():
        if any(n.offset_m is None for n in robot.nodes) or not robot.nodes:
            raise tree.error(m["robots"][1], f"robots.{rid}", "the simulator needs node offsets")
    bodies: dict[str, BodyConfig] = {}
    if "bodies" in m:
        for rid, (knode, vnode) in tree.mapping(m["bodies"][1], "bodies", None).items():
            if rid not in robots:
                raise tree.error(knode, f"bodies.{rid}", f"unknown robot {rid!r}")
            bodies[rid] = _parse_body(tree, vnode, f"bodies.{rid}")
    paths: dict[str, PathConfig] = {}
    pm = tree.mapping(m["paths"][1], "paths", None)
    for rid, (knode, vnode) in pm.items():
        if rid not in robots:
            raise tree.error(knode, f"paths.{rid}", f"unknown robot {rid!r}")
        paths[rid] = _parse_path(tree, vnode, f"paths.{rid}", area)
    for rid in robots:
        if rid not in paths:
            raise tree.error(m["paths"][1], f"paths.{rid}", "robot has no path")
    lines = {}
    for section in ("uwb", "odometry"):
        if section in m:
            sub = m[section][1]
            rate = tree.mapping(sub, section, None).get("rate_hz")
            lines[f"{section}.rate_hz"] = (rate[1] if rate else sub).start_mark.line + 1
    return Scenario(
        name=name,
        duration_s=duration,
        area_m=area,
        robots=robots,
        bodies=bodies,
        paths=paths,
        uwb=_parse_uwb(tree, m["uwb"][1] if "uwb" in m else None),
        odometry=_parse_odometry(tree, m["odometry"][1] if "odometry" in m else None),
        truth_rate_hz=truth_rate,
        source=source,
        lines=lines,
    )


def preset_names() -> list[str]:
    """Names of the bundled scenario presets."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a scenario file, or a bundled preset by name (e.g. ``paper_tc1_0.5``)."""
    path = Path(name_or_path)
    if not path.exists() and (PRESET_DIR / f"{name_or_path}.yaml").exists():
        path = PRESET_DIR / f"{name_or_path}.yaml"
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        known = ", ".join(preset_names())
        raise ConfigError(
            str(path), 0, "<file>", f"cannot read ({exc.strerror or exc}); presets: {known}"
        ) from None
    return parse_scenario(text, str(path))
