"""Capture a calibration session from the configured ports, with operator-marked segments.

Every configured device is read by a :class:`drivers.ports.PortReader` into a
:class:`drivers.recording.RecordingWriter` (the same raw-chunk recording as a live run). For
each segment the operator is prompted ("pose 3 of 6: robots at the marked spots, press
Enter"); the segment then runs for ``segment_s`` seconds between a ``start`` and an ``end``
marker on :data:`calibration.sessions.SEGMENT_TOPIC`, with the tape-measured poses when given.
"""

from __future__ import annotations

import math
import string
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from calibration.sessions import SEGMENT_TOPIC
from drivers.ports import PortReader
from drivers.recording import RecordingWriter
from runtime.config import FleetConfig, YamlTree

DEFAULT_PROMPT = "pose {index} of {count}: robots at the marked spots, press Enter"
PROMPT_FIELDS = ("index", "count")


def check_prompt(prompt: str) -> None:
    """Raise ValueError unless ``prompt`` is a format string using only {index} and {count}."""
    try:
        fields = [f for _, f, _, _ in string.Formatter().parse(prompt) if f is not None]
    except ValueError as exc:
        raise ValueError(f"--prompt {prompt!r}: {exc}") from None
    bad = [f for f in fields if f not in PROMPT_FIELDS]
    if bad:
        raise ValueError(
            f"--prompt {prompt!r}: unknown field {{{bad[0]}}} (use {{index}} and {{count}})"
        )


def check_poses(
    poses: Sequence[Mapping[str, Sequence[float]]], robots: Collection[str], where: str = "poses"
) -> None:
    """Raise ValueError unless every pose set maps known robot ids to finite [x, y, θ]."""
    for k, pose_set in enumerate(poses):
        if not isinstance(pose_set, Mapping):
            raise ValueError(f"{where}[{k}]: expected a mapping robot -> [x, y, theta]")
        for rid, pose in pose_set.items():
            if str(rid) not in robots:
                known = ", ".join(sorted(robots))
                raise ValueError(f"{where}[{k}].{rid}: unknown robot {rid!r} (known: {known})")
            ok = isinstance(pose, Sequence) and not isinstance(pose, str) and len(pose) == 3
            if not ok or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in pose
            ):
                raise ValueError(f"{where}[{k}].{rid}: expected [x, y, theta], got {pose!r}")


def parse_poses(text: str, source: str, robots: Collection[str]) -> list[dict[str, tuple]]:
    """The ``--poses`` YAML: a list with one mapping robot id -> world [x_m, y_m, theta_rad] per
    segment. Errors (:class:`runtime.config.ConfigError`) read "FILE:LINE: poses[k].robot: …"."""
    tree = YamlTree(text, source)
    out: list[dict[str, tuple]] = []
    for k, item in enumerate(tree.sequence(tree.root, "poses")):
        entry: dict[str, tuple] = {}
        if not isinstance(item, yaml.MappingNode):
            raise tree.error(item, f"poses[{k}]", "expected a mapping robot -> [x, y, theta]")
        for knode, vnode in item.value:
            rid = str(tree.scalar(knode, f"poses[{k}]"))
            if rid in entry:
                raise tree.error(knode, f"poses[{k}].{rid}", "duplicate robot")
            if rid not in robots:
                known = ", ".join(sorted(robots))
                raise tree.error(knode, f"poses[{k}].{rid}", f"unknown robot (known: {known})")
            entry[rid] = tree.vector(vnode, f"poses[{k}].{rid}", 3)
        out.append(entry)
    return out


def record_session(
    config: FleetConfig,
    out_path: str | Path,
    *,
    segments: int,
    segment_s: float,
    operator: Callable[[str], None],
    prompt: str = DEFAULT_PROMPT,
    poses: Sequence[Mapping[str, Sequence[float]]] | None = None,
    config_yaml: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Record ``segments`` segments of ``segment_s`` seconds each; returns the port stats.

    ``operator(message)`` blocks until the operator confirms (the CLI waits for Enter).
    ``poses[k]`` (robot id → world [x, y, θ]) are written into segment k's markers.
    """
    if segments < 1:
        raise ValueError(f"--segments {segments}: must be at least 1")
    if not (math.isfinite(segment_s) and segment_s > 0):
        raise ValueError(f"--segment-s {segment_s}: must be a finite number of seconds > 0")
    if poses is not None and len(poses) != segments:
        raise ValueError(f"{len(poses)} pose sets given for {segments} segments")
    check_prompt(prompt)
    if poses is not None:
        check_poses(poses, config.robots)
    meta = {"generator": "relpose calibrate record", "segments": str(segments)}
    readers: list[PortReader] = []
    with RecordingWriter(out_path, metadata=meta, config_yaml=config_yaml) as writer:
        for dev in config.devices:
            opts = dict(dev.options)
            writer.add_device(
                dev.name,
                driver=dev.driver,
                robot=dev.robot,
                port=dev.url,
                baudrate=dev.baudrate,
                options=opts,
            )

            def on_chunk(data: bytes, t_ns: int, name: str = dev.name) -> None:
                writer.write_chunk(name, t_ns, data)

            reader = PortReader(dev.url, on_chunk, baudrate=dev.baudrate or 921600, name=dev.name)
            readers.append(reader)
        for reader in readers:
            reader.start()
        try:
            for k in range(segments):
                label = prompt.format(index=k + 1, count=segments)
                operator(label)
                marker: dict[str, Any] = {"index": k, "label": label}
                if poses is not None:
                    marker["poses"] = {str(r): [float(v) for v in p] for r, p in poses[k].items()}
                writer.write_json(SEGMENT_TOPIC, time.monotonic_ns(), {**marker, "event": "start"})
                time.sleep(segment_s)
                writer.write_json(SEGMENT_TOPIC, time.monotonic_ns(), {**marker, "event": "end"})
        finally:
            for reader in readers:
                reader.stop()
    return {r.name: r.stats() for r in readers}
