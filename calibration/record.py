"""Capture a calibration session from the configured ports, with operator-marked segments.

Every configured device is read by a :class:`drivers.ports.PortReader` into a
:class:`drivers.recording.RecordingWriter` (the same raw-chunk recording as a live run). For
each segment the operator is prompted ("pose 3 of 6: robots at the marked spots, press
Enter"); the segment then runs for ``segment_s`` seconds between a ``start`` and an ``end``
marker on :data:`calibration.sessions.SEGMENT_TOPIC`, with the tape-measured poses when given.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from calibration.sessions import SEGMENT_TOPIC
from drivers.ports import PortReader
from drivers.recording import RecordingWriter
from runtime.config import FleetConfig

DEFAULT_PROMPT = "pose {index} of {count}: robots at the marked spots, press Enter"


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
        raise ValueError("segments must be at least 1")
    if poses is not None and len(poses) != segments:
        raise ValueError(f"{len(poses)} pose sets given for {segments} segments")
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
