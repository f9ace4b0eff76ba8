"""The fleet configuration: one YAML file describing robots, nodes, devices and the pipeline.

Schema (see ``docs/config.md``)::

    local_robot: r1                  # optional: the robot this computer runs on
    robots:
      - id: r1
        body_height_m: 0.30          # height of the body origin above the floor
        calibration: cal/r1.yaml     # optional, resolved relative to this file
        nodes:
          - {id: 0, offset_m: [0.25, 0.25, 0.05]}   # C_i^k, body frame x fwd, y left, z up
    devices:
      - name: uwb0
        driver: linktrack            # linktrack | mavlink | serial-odometry
        url: /dev/uwb0
        baudrate: 921600
        robot: r1
        node_id: 0                   # linktrack only, optional: the node behind this port
        options: {}                  # the driver's decoder options, built on load
    estimator: {epoch_period_s: 0.02, ...}
    outputs: {...}
    recording: {...}

Every error is a :class:`ConfigError` naming the file, the line (1-based) and the key path,
located through PyYAML's compose tree (node marks). The tree is read with the safe YAML 1.1
types only, plus YAML 1.2's plain floats that 1.1 reads as strings (``-.25``, ``3e-1``): merge
keys (``<<: *anchor``) act like the merged keys written in place, any other tag, a scalar its
tag cannot read (``!!float 0.3x``), a recursive alias, aliases that
expand past :data:`MAX_YAML_ITEMS` values and nesting deeper than :data:`MAX_YAML_DEPTH` are
located errors.
Each device's decoder is built on load (:func:`drivers.base.make_decoder`), so a bad option is
reported at its own key; the free-form ``estimator``, ``outputs`` and ``recording`` sections
are checked by their users (:func:`runtime.service.validate_config` runs them all, as
``relpose config check``).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from drivers.base import OptionError, make_decoder
from drivers.net_sources import NETWORK_PREFIXES
from drivers.ports import url_problem

DRIVER_NAMES: tuple[str, ...] = ("linktrack", "mavlink", "serial-odometry")
ESTIMATOR_DEFAULTS: dict[str, Any] = {"epoch_period_s": 0.02}
# Items (list entries, mapping keys) a document may make the loader read, counted each time
# they are read: far above any fleet config or scenario, far below what "billion laughs"
# aliases (``&a [x, x, ...]``, ``&b [*a, *a, ...]``, ...) expand to.
MAX_YAML_ITEMS = 200_000
# Levels of nested collections (through aliases) a document may have: far deeper than any
# fleet config or scenario, far shallower than Python's recursion limit (a RecursionError).
MAX_YAML_DEPTH = 64
MAX_NODE_ID = 255  # LinkTrack ranging frames carry node ids in one byte
_NODE_ID_WHY = " (LinkTrack node ids are one byte)"
_TOP_KEYS = ("local_robot", "robots", "devices", "estimator", "outputs", "recording")
_ROBOT_KEYS = ("id", "body_height_m", "calibration", "nodes")
_NODE_KEYS = ("id", "offset_m")
_DEVICE_KEYS = ("name", "driver", "url", "baudrate", "robot", "node_id", "options")
# Robot ids and device names become file names (TUM outputs T_<i>_<j>.<stage>.tum, calibration
# files <id>.yaml, the fake ports of a live replay) and recording channels (/raw/NAME): letters,
# digits and _ . - only, not starting with '.' (no "..", no hidden files), at most 64 characters.
SAFE_NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}")
ROBOT_ID_RE = DEVICE_NAME_RE = SAFE_NAME_RE
_SAFE_NAME_RULE = "only letters, digits and _ . - allowed, not starting with '.', at most 64"


class ConfigError(ValueError):
    """A configuration error located in its file: ``str()`` reads "FILE:LINE: KEY: message"."""

    def __init__(self, file: str, line: int, key: str, message: str) -> None:
        self.file = file
        self.line = line
        self.key = key
        self.message = message
        super().__init__(f"{file}:{line}: {key}: {message}")

    def __reduce__(self) -> tuple[Any, ...]:
        return (ConfigError, (self.file, self.line, self.key, self.message))


@dataclass(frozen=True, slots=True)
class NodeConfig:
    """One UWB node: its id and its 3-D offset C_i^k in the robot's body frame (metres).

    ``offset_m`` is ``None`` only for robots whose offsets come from a calibration file.
    """

    id: int
    offset_m: tuple[float, float, float] | None


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """One robot: id, body height above the floor and its nodes."""

    id: str
    body_height_m: float
    nodes: tuple[NodeConfig, ...]
    calibration: Path | None = None


@dataclass(frozen=True, slots=True)
class DeviceConfig:
    """One input port: a driver, its URL, the robot it is mounted on and driver options."""

    name: str
    driver: str
    url: str
    baudrate: int | None
    robot: str
    options: dict[str, Any] = field(default_factory=dict)
    node_id: int | None = None


@dataclass(frozen=True)
class FleetConfig:
    """The validated fleet configuration."""

    robots: dict[str, RobotConfig]
    devices: tuple[DeviceConfig, ...]
    estimator: dict[str, Any]
    outputs: dict[str, Any]
    recording: dict[str, Any]
    source: str = "<string>"
    local_robot: str | None = None
    # Line of every key below devices/estimator/outputs/recording ("estimator.window" -> 12),
    # so that the modules that interpret those sections can report located errors.
    key_lines: dict[str, int] = field(default_factory=dict, compare=False, repr=False)

    def error(self, key: str, message: str) -> ConfigError:
        """A :class:`ConfigError` at ``key`` (dotted path), or at its nearest located parent."""
        probe = key
        while probe and probe not in self.key_lines:
            probe = probe[: probe.rindex("[")] if probe.endswith("]") else probe.rpartition(".")[0]
        return ConfigError(self.source, self.key_lines.get(probe, 1), key, message)

    def node_positions(self, robot_id: str) -> tuple[tuple[int, ...], NDArray[np.float64]]:
        """Node ids and their (K, 3) body-frame positions with z measured from the floor.

        z = body height + node z offset, as :func:`runtime.geometry.node_ranges` expects.
        """
        robot = self.robots[robot_id]
        if any(n.offset_m is None for n in robot.nodes):
            raise ValueError(
                f"robot {robot_id!r}: node offsets come from calibration file "
                f"{robot.calibration}; load it first"
            )
        ids = tuple(n.id for n in robot.nodes)
        pos = np.array([n.offset_m for n in robot.nodes], dtype=float).reshape(-1, 3)
        pos[:, 2] += robot.body_height_m
        return ids, pos

    def robot_of_node(self, node_id: int) -> str:
        """The id of the robot carrying node ``node_id`` (KeyError if none does)."""
        for robot in self.robots.values():
            if any(n.id == node_id for n in robot.nodes):
                return robot.id
        raise KeyError(f"node {node_id} belongs to no robot")

    def devices_of(self, robot_id: str) -> tuple[DeviceConfig, ...]:
        """The devices mounted on one robot, in file order."""
        return tuple(d for d in self.devices if d.robot == robot_id)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form that :func:`parse_fleet_config` reads back to an equal config."""
        out: dict[str, Any] = {}
        if self.local_robot is not None:
            out["local_robot"] = self.local_robot
        out["robots"] = [robot_to_dict(r) for r in self.robots.values()]
        out["devices"] = [device_to_dict(d) for d in self.devices]
        out["estimator"] = dict(self.estimator)
        out["outputs"] = dict(self.outputs)
        out["recording"] = dict(self.recording)
        return out

    def to_yaml(self) -> str:
        """The config as YAML text."""
        return dump_yaml(self.to_dict())


def robot_to_dict(robot: RobotConfig) -> dict[str, Any]:
    """Plain-data form of one robot entry."""
    out: dict[str, Any] = {"id": robot.id, "body_height_m": robot.body_height_m}
    if robot.calibration is not None:
        out["calibration"] = str(robot.calibration)
    nodes = []
    for n in robot.nodes:
        entry: dict[str, Any] = {"id": n.id}
        if n.offset_m is not None:
            entry["offset_m"] = [float(v) for v in n.offset_m]
        nodes.append(entry)
    out["nodes"] = nodes
    return out


def device_to_dict(dev: DeviceConfig) -> dict[str, Any]:
    """Plain-data form of one device entry."""
    out: dict[str, Any] = {"name": dev.name, "driver": dev.driver, "url": dev.url}
    if dev.baudrate is not None:
        out["baudrate"] = dev.baudrate
    out["robot"] = dev.robot
    if dev.node_id is not None:
        out["node_id"] = dev.node_id
    out["options"] = dict(dev.options)
    return out


class _FlowListDumper(yaml.SafeDumper):
    """Dumps short lists of scalars in flow style ([x, y, z]) for readability."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    flow = len(data) <= 4 and all(isinstance(v, int | float | str) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_FlowListDumper.add_representer(list, _represent_list)


def dump_yaml(data: Any) -> str:
    """YAML text of plain data, key order kept, short scalar lists in flow style."""
    return yaml.dump(data, Dumper=_FlowListDumper, sort_keys=False, default_flow_style=False)


# --- located access to the compose tree -----------------------------------------------------


_YAML_TAG = "tag:yaml.org,2002:"
_MAP_TAG = _YAML_TAG + "map"
_SEQ_TAG = _YAML_TAG + "seq"
_NULL_TAG = _YAML_TAG + "null"
_MERGE_TAG = _YAML_TAG + "merge"  # a plain `<<` key (a quoted '<<' is an ordinary string)


class _ComposeError(Exception):
    """A document refused while composing (a recursive alias, too deep a nesting), at
    ``mark`` with the key path ``key``."""

    def __init__(self, message: str, mark: yaml.Mark, key: str) -> None:
        super().__init__(message)
        self.message = message
        self.mark = mark
        self.key = key


_INT_TAG, _FLOAT_TAG = _YAML_TAG + "int", _YAML_TAG + "float"
_PLAIN_INT = re.compile(r"[-+]?(0|[1-9][0-9]*|0x[0-9a-fA-F]+)")
_PLAIN_FLOAT = re.compile(
    r"[-+]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][-+]?[0-9]+)?|[-+]?\.(inf|Inf|INF)|\.(nan|NaN|NAN)"
)
_FLOAT_MAX = 1.7976931348623157e308


class _Loader(yaml.SafeLoader):
    """The safe loader, refusing recursive aliases and nestings deeper than
    :data:`MAX_YAML_DEPTH` where they are, with the key path to them.

    ``compose_node(parent, index)`` runs once per node with its parent collection (``index``:
    the key node of a mapping value, None for a mapping key, the position in a sequence), so
    the open calls are the path from the root; an alias to a node on that path is recursive.
    An alias nests its target's depth (``_depth``: levels from a node down) where it is used.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._open: list[tuple[yaml.Node | None, Any]] = []
        self._depth: dict[int, int] = {}  # id of a composed collection -> its levels

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        here = (parent, index)
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            target = self.anchors.get(event.anchor)
            path = [*self._open, here]
            if target is not None and any(target is p for p, _ in path):
                message = f"recursive alias *{event.anchor} (it refers to a node that contains it)"
                raise _ComposeError(message, event.start_mark, _compose_path(path))
            if target is not None and len(self._open) + self._levels(target) > MAX_YAML_DEPTH:
                message = f"alias *{event.anchor} nests more than {MAX_YAML_DEPTH} levels deep"
                raise _ComposeError(message, event.start_mark, _compose_path(path))
            return super().compose_node(parent, index)
        if len(self._open) >= MAX_YAML_DEPTH:
            message = f"nested more than {MAX_YAML_DEPTH} levels deep"
            raise _ComposeError(message, event.start_mark, _compose_path([*self._open, here]))
        self._open.append(here)
        try:
            node = super().compose_node(parent, index)
        finally:
            self._open.pop()
        if isinstance(node, yaml.CollectionNode):  # a mapping's value: (key, value) pairs
            items = node.value if isinstance(node, yaml.SequenceNode) else chain(*node.value)
            self._depth[id(node)] = 1 + max(map(self._levels, items), default=0)
        return node

    def _levels(self, node: yaml.Node) -> int:
        return self._depth.get(id(node), 1)  # a scalar is one level


# Plain numbers that YAML 1.1 reads as strings and YAML 1.2 as floats (-.25, 3e-1, 1.0e1) are
# floats; the resolvers of YAML 1.1 come first, and a quoted or tagged scalar keeps its type.
# The dumper knows them too, so that it quotes a string such as robot id '1e3'.
for _cls in (_Loader, _FlowListDumper):
    _cls.add_implicit_resolver(
        _FLOAT_TAG,
        re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?$"),
        list("-+.0123456789"),
    )


def _port_key(url: str) -> str:
    """A device URL as one port: a path normalized (``/dev//x``, ``/dev/./x``), others as
    written (symlinks such as udev's by-id names are not resolved: they need not exist when
    the config is checked)."""
    return os.path.normpath(url) if url.startswith("/") else url


def _compose_path(frames: list[tuple[yaml.Node | None, Any]]) -> str:
    key = ""
    for parent, index in frames:
        if isinstance(parent, yaml.SequenceNode):
            key += f"[{index}]"
        elif isinstance(parent, yaml.MappingNode):
            name = index.value if isinstance(index, yaml.ScalarNode) else "<key>"
            key = _join(key, str(name))
    return key or "<yaml>"


def _short_tag(tag: str) -> str:
    return "!!" + tag[len(_YAML_TAG) :] if tag.startswith(_YAML_TAG) else tag


def _is_null(node: yaml.Node | None) -> bool:
    return isinstance(node, yaml.ScalarNode) and node.tag == _NULL_TAG


class YamlTree:
    """Typed, located access to a composed YAML document, raising :class:`ConfigError`.

    Reused by the simulator's scenario files so that both report errors the same way.
    Mappings are read through merge keys (``<<``); only the safe YAML 1.1 tags are accepted.
    """

    def __init__(self, text: str, source: str) -> None:
        self.source = source
        # dotted key -> line of the `<<` that merged it in (named in errors below that key)
        self._merge_lines: dict[str, int] = {}
        try:
            self.root: yaml.Node | None = yaml.compose(text, Loader=_Loader)
        except _ComposeError as exc:
            raise ConfigError(source, exc.mark.line + 1, exc.key, exc.message) from None
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = mark.line + 1 if mark is not None else 1
            raise ConfigError(source, line, "<yaml>", f"syntax error: {exc.problem}") from None
        except yaml.YAMLError as exc:
            raise ConfigError(source, 1, "<yaml>", f"syntax error: {exc}") from None
        self._constructor = yaml.SafeLoader("")
        self._items_left = MAX_YAML_ITEMS  # read through aliases, a few lines can hold billions

    def _spend(self, node: yaml.Node, key: str, n: int) -> None:
        """Count ``n`` items read; past :data:`MAX_YAML_ITEMS` the document is refused."""
        self._items_left -= n
        if self._items_left < 0:
            raise self.error(
                node, key, f"more than {MAX_YAML_ITEMS} values read (aliases expanding?)"
            )

    def error(self, node: yaml.Node | None, key: str, message: str) -> ConfigError:
        """A ConfigError at ``node``'s line (naming the ``<<`` that merged ``key`` in, if any)."""
        line = node.start_mark.line + 1 if node is not None else 1
        probe = key
        while probe and self._merge_lines:
            if probe in self._merge_lines:
                where = "" if probe == key else f" into {probe}"
                message += f" (merged{where} by '<<' on line {self._merge_lines[probe]})"
                break
            probe = probe[: probe.rindex("[")] if probe.endswith("]") else probe.rpartition(".")[0]
        return ConfigError(self.source, line, key, message)

    def mapping(
        self,
        node: yaml.Node | None,
        key: str,
        allowed: tuple[str, ...] | None,
        required: tuple[str, ...] = (),
    ) -> dict[str, tuple[yaml.Node, yaml.Node]]:
        """Keys of a mapping node -> (key node, value node); unknown/duplicate/missing keys fail.

        ``allowed=None`` accepts any string key. Merge keys (``<<: *anchor`` or a list of
        them) bring in the keys of the merged mappings as if written in place of the ``<<``;
        keys written in the mapping override merged ones, earlier merged mappings later ones.
        """
        out: dict[str, tuple[yaml.Node, yaml.Node]] = {}
        for name, (knode, vnode, merge_line) in self._items(node, key).items():
            sub = _join(key, name)
            if merge_line is None:
                self._merge_lines.pop(sub, None)
            else:
                self._merge_lines[sub] = merge_line
            if allowed is not None and name not in allowed:
                raise self.error(knode, sub, f"unknown key (allowed: {', '.join(allowed)})")
            out[name] = (knode, vnode)
        for name in required:
            if name not in out:
                raise self.error(node, _join(key, name), "missing required key")
        return out

    def _items(
        self, node: yaml.Node | None, key: str
    ) -> dict[str, tuple[yaml.Node, yaml.Node, int | None]]:
        """A mapping's keys -> (key node, value node, line of the ``<<`` that merged it)."""
        self._check_tag(node, key, yaml.MappingNode, _MAP_TAG, "a mapping")
        assert isinstance(node, yaml.MappingNode)
        self._spend(node, key, len(node.value))
        explicit: dict[str, tuple[yaml.Node, yaml.Node]] = {}
        merge_knode: yaml.Node | None = None
        for knode, vnode in node.value:
            if isinstance(knode, yaml.ScalarNode) and knode.tag == _MERGE_TAG:
                if merge_knode is not None:
                    raise self.error(knode, _join(key, "<<"), "duplicate key")
                merge_knode = knode
                continue
            name = self.scalar(knode, key)
            if not isinstance(name, str):
                raise self.error(knode, key, f"keys must be strings, got {name!r}")
            if name in explicit:
                raise self.error(knode, _join(key, name), "duplicate key")
            explicit[name] = (knode, vnode)
        out: dict[str, tuple[yaml.Node, yaml.Node, int | None]] = {}
        for knode, vnode in node.value:
            if knode is not merge_knode:
                name = self.scalar(knode, key)
                out[name] = (*explicit[name], None)
                continue
            line = knode.start_mark.line + 1
            mkey = _join(key, "<<")
            what = "a mapping or a list of mappings"
            sources = [vnode]
            if isinstance(vnode, yaml.SequenceNode):
                self._check_tag(vnode, mkey, yaml.SequenceNode, _SEQ_TAG, what)
                sources = list(vnode.value)
            for src in sources:
                if not isinstance(src, yaml.MappingNode):
                    raise self.error(src, mkey, f"a merge key takes {what}, got {_kind(src)}")
                for name, (k, v, _) in self._items(src, key).items():
                    if name not in explicit and name not in out:  # earlier sources win
                        out[name] = (k, v, line)
        return out

    def _check_tag(
        self, node: yaml.Node | None, key: str, cls: type[yaml.Node], tag: str, what: str
    ) -> None:
        if not isinstance(node, cls):
            raise self.error(node, key, f"expected {what}, got {_kind(node)}")
        if node.tag != tag:
            short = _short_tag(node.tag)
            raise self.error(node, key, f"unsupported YAML tag {short!r} (expected {what})")

    def sequence(self, node: yaml.Node | None, key: str) -> list[yaml.Node]:
        """Items of a sequence node."""
        self._check_tag(node, key, yaml.SequenceNode, _SEQ_TAG, "a list")
        assert isinstance(node, yaml.SequenceNode)
        self._spend(node, key, len(node.value))
        return list(node.value)

    def scalar(self, node: yaml.Node | None, key: str) -> Any:
        """The Python value of a scalar node (YAML 1.1 safe types)."""
        if not isinstance(node, yaml.ScalarNode):
            raise self.error(node, key, f"expected a scalar, got {_kind(node)}")
        try:
            value = self._constructor.construct_object(node, deep=True)
        except Exception as exc:  # any failure of a safe constructor is the value's fault
            self._constructor = yaml.SafeLoader("")  # a failed construction leaves it dirty
            short = _short_tag(node.tag)
            if node.tag not in yaml.SafeLoader.yaml_constructors:
                raise self.error(node, key, f"unsupported YAML tag {short!r}") from None
            detail = f" ({exc.problem})" if isinstance(exc, yaml.MarkedYAMLError) else ""
            raise self.error(node, key, f"{node.value!r} is not a valid {short}{detail}") from None
        if node.style is None and node.tag in (_INT_TAG, _FLOAT_TAG):  # a plain number
            pattern = _PLAIN_INT if node.tag == _INT_TAG else _PLAIN_FLOAT
            if not pattern.fullmatch(node.value):  # YAML 1.1: 010 is 8, 1:30 is 90, 0b11 is 3
                raise self.error(
                    node, key,
                    f"{node.value!r} reads as {value!r} in YAML 1.1 (octal, base 60, binary or "
                    "digit groups); write the number in decimal, or quote a string",
                )  # fmt: skip
            if isinstance(value, int) and not -_FLOAT_MAX <= value <= _FLOAT_MAX:
                raise self.error(
                    node, key, f"must be finite, got an integer of {len(node.value)} digits"
                )
        return value

    def plain(self, node: yaml.Node | None, key: str) -> Any:
        """The Python value of any node (mappings, lists, scalars), for free-form sections."""
        if node is None:
            return None
        if isinstance(node, yaml.MappingNode):
            items = self.mapping(node, key, None).items()
            return {k: self.plain(v, _join(key, k)) for k, (_, v) in items}
        if isinstance(node, yaml.SequenceNode):
            return [self.plain(v, f"{key}[{i}]") for i, v in enumerate(self.sequence(node, key))]
        return self.scalar(node, key)

    def string(self, node: yaml.Node | None, key: str) -> str:
        """A non-empty string."""
        value = self.scalar(node, key)
        if not isinstance(value, str) or not value:
            raise self.error(node, key, f"expected a non-empty string, got {value!r}")
        return value

    def identifier(self, node: yaml.Node | None, key: str) -> str:
        """A non-empty string or an integer (booleans rejected), as a string: e.g. a robot id
        in a calibration file, where ``robot_id: 1`` and ``robot_id: '1'`` are one robot."""
        value = self.scalar(node, key)
        if isinstance(value, bool) or not isinstance(value, str | int) or value == "":
            raise self.error(node, key, f"expected a string or an integer, got {value!r}")
        return str(value)

    def integer(
        self,
        node: yaml.Node | None,
        key: str,
        *,
        minimum: int | None = None,
        maximum: int | None = None,
        why: str = "",
    ) -> int:
        """An integer (booleans rejected), optionally bounded (``why`` says why the maximum)."""
        value = self.scalar(node, key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(node, key, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(node, key, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.error(node, key, f"must be <= {maximum}{why}, got {value}")
        return value

    def number(
        self,
        node: yaml.Node | None,
        key: str,
        *,
        minimum: float | None = None,
        maximum: float | None = None,
        positive: bool = False,
    ) -> float:
        """A finite float (integers accepted), optionally >= minimum, <= maximum or > 0."""
        value = self.scalar(node, key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(node, key, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(node, key, f"must be finite, got {value}")
        if positive and value <= 0.0:
            raise self.error(node, key, f"must be > 0, got {value}")
        if minimum is not None and value < minimum:
            raise self.error(node, key, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.error(node, key, f"must be <= {maximum}, got {value}")
        return value

    def vector(self, node: yaml.Node | None, key: str, length: int) -> tuple[float, ...]:
        """A list of ``length`` finite numbers."""
        items = self.sequence(node, key)
        if len(items) != length:
            raise self.error(node, key, f"expected {length} numbers, got {len(items)}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(items))

    def boolean(self, node: yaml.Node | None, key: str) -> bool:
        """A boolean."""
        value = self.scalar(node, key)
        if not isinstance(value, bool):
            raise self.error(node, key, f"expected true or false, got {value!r}")
        return value

    def choice(self, node: yaml.Node | None, key: str, choices: tuple[str, ...]) -> str:
        """One of a fixed set of strings."""
        value = self.scalar(node, key)
        if value not in choices:
            raise self.error(node, key, f"expected one of {', '.join(choices)}, got {value!r}")
        return str(value)


def _kind(node: yaml.Node | None) -> str:
    if node is None:
        return "nothing"
    if isinstance(node, yaml.MappingNode):
        return "a mapping"
    if isinstance(node, yaml.SequenceNode):
        return "a list"
    return f"{node.value!r}" if node.value else "an empty value"


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _safe_name(tree: YamlTree, node: yaml.Node, key: str) -> str:
    """A robot id or device name: a non-empty string that is safe as a file name."""
    name = tree.string(node, key)
    if not SAFE_NAME_RE.fullmatch(name):
        raise tree.error(node, key, f"{name!r}: {_SAFE_NAME_RULE} characters")
    return name


# --- schema ---------------------------------------------------------------------------------


def parse_robots(
    tree: YamlTree, node: yaml.Node, key: str, base_dir: Path | None
) -> dict[str, RobotConfig]:
    """Parse a list of robot entries (shared by fleet configs and simulator scenarios).

    Robot ids and node ids must be unique across the whole list. ``calibration`` paths are
    resolved relative to ``base_dir`` when given.
    """
    robots: dict[str, RobotConfig] = {}
    node_owner: dict[int, str] = {}
    for i, rnode in enumerate(tree.sequence(node, key)):
        rkey = f"{key}[{i}]"
        m = tree.mapping(rnode, rkey, _ROBOT_KEYS, required=("id", "body_height_m"))
        rid = _safe_name(tree, m["id"][1], f"{rkey}.id")
        if rid in robots:
            raise tree.error(m["id"][1], f"{rkey}.id", f"duplicate robot id {rid!r}")
        height = tree.number(m["body_height_m"][1], f"{rkey}.body_height_m", minimum=0.0)
        calibration: Path | None = None
        if "calibration" in m:
            cal = Path(tree.string(m["calibration"][1], f"{rkey}.calibration"))
            # absolute, so that a copy of the config (a recording's) still finds the file
            calibration = cal if cal.is_absolute() or base_dir is None else base_dir / cal
            calibration = calibration.absolute()
        if "nodes" not in m:
            hint = " (list the node ids; their offsets come from the calibration)"
            raise tree.error(rnode, f"{rkey}.nodes", "missing" + (hint if calibration else ""))
        node_items = tree.sequence(m["nodes"][1], f"{rkey}.nodes")
        if not node_items:
            raise tree.error(m["nodes"][1], f"{rkey}.nodes", "a robot needs at least one node")
        nodes = []
        for k, nnode in enumerate(node_items):
            nkey = f"{rkey}.nodes[{k}]"
            nm = tree.mapping(nnode, nkey, _NODE_KEYS, required=("id",))
            nid = tree.integer(
                nm["id"][1], f"{nkey}.id", minimum=0, maximum=MAX_NODE_ID, why=_NODE_ID_WHY
            )
            if nid in node_owner:
                raise tree.error(
                    nm["id"][1],
                    f"{nkey}.id",
                    f"duplicate node id {nid} (already on robot {node_owner[nid]!r})",
                )
            node_owner[nid] = rid
            if "offset_m" in nm:
                offset = tree.vector(nm["offset_m"][1], f"{nkey}.offset_m", 3)
            elif calibration is None:
                raise tree.error(nnode, f"{nkey}.offset_m", "missing (no calibration file given)")
            else:
                offset = None
            nodes.append(NodeConfig(id=nid, offset_m=offset))  # type: ignore[arg-type]
        robots[rid] = RobotConfig(rid, height, tuple(nodes), calibration)
    if not robots:
        raise tree.error(node, key, "at least one robot is required")
    return robots


def _parse_devices(
    tree: YamlTree, node: yaml.Node, robots: Mapping[str, RobotConfig]
) -> tuple[DeviceConfig, ...]:
    devices: list[DeviceConfig] = []
    names: set[str] = set()
    urls: dict[str, str] = {}
    node_ports: dict[int, str] = {}  # node id -> the LinkTrack device behind which it sits
    odometry: dict[str, str] = {}  # robot -> its odometry device (one pose stream per robot)
    for i, dnode in enumerate(tree.sequence(node, "devices")):
        key = f"devices[{i}]"
        m = tree.mapping(dnode, key, _DEVICE_KEYS, required=("name", "driver", "url"))
        name = _safe_name(tree, m["name"][1], f"{key}.name")
        if name in names:
            raise tree.error(m["name"][1], f"{key}.name", f"duplicate device name {name!r}")
        names.add(name)
        driver = tree.choice(m["driver"][1], f"{key}.driver", DRIVER_NAMES)
        url = tree.string(m["url"][1], f"{key}.url")
        problem = url_problem(url)
        if problem:
            raise tree.error(m["url"][1], f"{key}.url", f"{url!r}: {problem}")
        same = _port_key(url)  # /dev/uwb0 and /dev//uwb0 are one port
        if same in urls:
            raise tree.error(m["url"][1], f"{key}.url", f"URL already used by {urls[same]!r}")
        urls[same] = name
        baud = None
        if "baudrate" in m:
            baud = tree.integer(m["baudrate"][1], f"{key}.baudrate", minimum=1)
            if url.startswith(NETWORK_PREFIXES):
                raise tree.error(
                    m["baudrate"][0], f"{key}.baudrate", f"{url.split(':')[0]}: URLs have no "
                    "baud rate (it applies to serial ports only)",
                )  # fmt: skip
        if "robot" not in m:
            raise tree.error(dnode, f"{key}.robot", "device without a robot")
        robot = tree.string(m["robot"][1], f"{key}.robot")
        if robot not in robots:
            raise tree.error(
                m["robot"][1],
                f"{key}.robot",
                f"unknown robot {robot!r} (known: {', '.join(robots)})",
            )
        node_id = None
        if "node_id" in m:
            if driver != "linktrack":
                raise tree.error(m["node_id"][0], f"{key}.node_id", "only linktrack devices")
            node_id = tree.integer(
                m["node_id"][1], f"{key}.node_id", minimum=0, maximum=MAX_NODE_ID, why=_NODE_ID_WHY
            )
            owned = {n.id for n in robots[robot].nodes}
            if owned and node_id not in owned:
                raise tree.error(
                    m["node_id"][1],
                    f"{key}.node_id",
                    f"node {node_id} is not a node of robot {robot!r} (its nodes: {sorted(owned)})",
                )
            if node_id in node_ports:
                raise tree.error(
                    m["node_id"][1], f"{key}.node_id", f"node {node_id} is already behind "
                    f"device {node_ports[node_id]!r}",
                )  # fmt: skip
            node_ports[node_id] = name
        if driver != "linktrack":
            if robot in odometry:
                raise tree.error(
                    m["robot"][1], f"{key}.robot", f"robot {robot!r} already has odometry device "
                    f"{odometry[robot]!r} (one odometry source per robot)",
                )  # fmt: skip
            odometry[robot] = name
        options: dict[str, Any] = {}
        if "options" in m and not _is_null(m["options"][1]):
            tree.mapping(m["options"][1], f"{key}.options", None)
            options = tree.plain(m["options"][1], f"{key}.options")
        _check_decoder(tree, m, key, driver, options)
        devices.append(DeviceConfig(name, driver, url, baud, robot, options, node_id))
    return tuple(devices)


def _check_decoder(
    tree: YamlTree,
    m: Mapping[str, tuple[yaml.Node, yaml.Node]],
    key: str,
    driver: str,
    options: dict[str, Any],
) -> None:
    """Build the device's decoder as the session will: a bad option fails here, located."""
    try:
        make_decoder(driver, options)
    except OptionError as exc:
        onode = m["options"][1] if "options" in m else None
        if exc.option is None or not isinstance(onode, yaml.MappingNode):
            raise tree.error(onode, f"{key}.options", str(exc)) from None
        knode = tree.mapping(onode, f"{key}.options", None)[exc.option][0]
        raise tree.error(knode, f"{key}.options.{exc.option}", exc.message) from None


def _free_mapping(
    tree: YamlTree,
    m: Mapping[str, tuple[yaml.Node, yaml.Node]],
    key: str,
    lines: dict[str, int],
) -> dict:
    if key not in m or _is_null(m[key][1]):
        return {}
    tree.mapping(m[key][1], key, None)
    lines[key] = m[key][0].start_mark.line + 1
    _record_lines(tree, m[key][1], key, lines)
    return tree.plain(m[key][1], key)


def _record_lines(tree: YamlTree, node: yaml.Node, prefix: str, lines: dict[str, int]) -> None:
    """Record the line of every mapping key below ``node`` under its dotted path.

    Merged keys (``<<``) are recorded at the line they are written on, like the others.
    """
    if isinstance(node, yaml.MappingNode):
        for name, (knode, vnode) in tree.mapping(node, prefix, None).items():
            path = f"{prefix}.{name}"
            lines[path] = knode.start_mark.line + 1
            _record_lines(tree, vnode, path, lines)
    elif isinstance(node, yaml.SequenceNode):
        for i, vnode in enumerate(tree.sequence(node, prefix)):
            path = f"{prefix}[{i}]"
            lines[path] = vnode.start_mark.line + 1
            _record_lines(tree, vnode, path, lines)


def parse_fleet_config(text: str, source: str = "<string>") -> FleetConfig:
    """Parse and validate fleet YAML text; ``source`` names the file in errors.

    Relative calibration paths are resolved against ``source``'s directory when ``source`` is
    a path.
    """
    tree = YamlTree(text, source)
    if tree.root is None:
        raise ConfigError(source, 1, "robots", "empty configuration")
    m = tree.mapping(tree.root, "", _TOP_KEYS, required=("robots",))
    base_dir = Path(source).parent if not source.startswith("<") else None
    robots = parse_robots(tree, m["robots"][1], "robots", base_dir)
    devices = _parse_devices(tree, m["devices"][1], robots) if "devices" in m else ()
    local_robot = None
    if "local_robot" in m:
        local_robot = tree.string(m["local_robot"][1], "local_robot")
        if local_robot not in robots:
            raise tree.error(m["local_robot"][1], "local_robot", f"unknown robot {local_robot!r}")
    lines: dict[str, int] = {}
    if "devices" in m:  # relpose run refuses a configuration without devices there
        lines["devices"] = m["devices"][0].start_mark.line + 1
    if devices:  # for the checks made when the devices are opened (runtime.service)
        _record_lines(tree, m["devices"][1], "devices", lines)
    estimator = dict(ESTIMATOR_DEFAULTS)
    estimator.update(_free_mapping(tree, m, "estimator", lines))
    if "estimator" in m and not _is_null(m["estimator"][1]):
        em = tree.mapping(m["estimator"][1], "estimator", None)
        if "epoch_period_s" in em:
            # at most 1 kHz: a shorter period rounds to 0 ns in the batcher or only spins
            # through empty epochs (LinkTrack nodes run at 50 Hz in the field, specs); at
            # most an hour, as the latency: the batcher counts in ns (1e300 s overflowed it)
            tree.number(
                em["epoch_period_s"][1], "estimator.epoch_period_s",
                positive=True, minimum=0.001, maximum=3600.0,
            )  # fmt: skip
        if "latency_s" in em:  # the batcher's hold-back (runtime/batching.py)
            tree.number(em["latency_s"][1], "estimator.latency_s", minimum=0.0, maximum=3600.0)
    return FleetConfig(
        robots=robots,
        devices=devices,
        estimator=estimator,
        outputs=_free_mapping(tree, m, "outputs", lines),
        recording=_free_mapping(tree, m, "recording", lines),
        source=source,
        local_robot=local_robot,
        key_lines=lines,
    )


def load_fleet_config(path: str | Path) -> FleetConfig:
    """Load and validate a fleet YAML file (errors name this path)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), 0, "<file>", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), 1, "<file>", f"not UTF-8 text at byte {exc.start}") from None
    return parse_fleet_config(text, str(path))


def _node_text(n: NodeConfig) -> str:
    if n.offset_m is None:
        return f"{n.id}@calibration"
    x, y, z = n.offset_m
    return f"{n.id}@({x:+.3f},{y:+.3f},{z:+.3f})"


def summary_lines(config: FleetConfig) -> list[str]:
    """A human-readable summary of robots, nodes and devices (``relpose config check``)."""
    lines = [f"{config.source}: {len(config.robots)} robots, {len(config.devices)} devices"]
    for r in config.robots.values():
        extra = f", calibration {r.calibration}" if r.calibration else ""
        local = " [local]" if r.id == config.local_robot else ""
        lines.append(
            f"robot {r.id}{local}: body height {r.body_height_m:.3f} m, {len(r.nodes)} nodes"
            f"{extra}: " + " ".join(_node_text(n) for n in r.nodes)
        )
    for d in config.devices:
        baud = f" @{d.baudrate}" if d.baudrate else ""
        node = f" node {d.node_id}" if d.node_id is not None else ""
        lines.append(f"device {d.name}: {d.driver} {d.url}{baud} on {d.robot}{node}")
    period = config.estimator.get("epoch_period_s")
    lines.append(f"estimator: epoch period {period} s, {len(config.estimator)} keys")
    return lines
