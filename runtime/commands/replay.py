"""``relpose replay RECORDING``: the service pipeline on a recording, as fast as possible."""

from __future__ import annotations

import argparse
import sys
import time

from drivers.recording import RecordingError, RecordingReader
from runtime.config import ConfigError, load_fleet_config, parse_fleet_config
from runtime.estimator.estimates import STAGES
from runtime.outputs import CsvOutput
from runtime.session import Session


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the pipeline on a recording and write estimates CSV")
    p.add_argument("recording", help="recording (.mcap)")
    p.add_argument("--config", help="fleet YAML (default: the one stored in the recording)")
    p.add_argument("--out", required=True, help="estimates CSV")
    p.add_argument("--all-stages", action="store_true", help="write every stage, not the last")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=main)


def open_session(recording: RecordingReader, config_path: str | None, seed: int) -> Session:
    """A session for a recording, configured by ``config_path`` or the embedded config."""
    if config_path is not None:
        config = load_fleet_config(config_path)
    elif recording.config_yaml:
        config = parse_fleet_config(recording.config_yaml, f"{recording.files[0]}:config")
    else:
        raise ValueError(f"{recording.files[0]}: no embedded fleet config; pass --config")
    return Session(config, seed=seed)


def final_stage(stages: tuple[str, ...]) -> str:
    """The last configured stage in pipeline order."""
    return max(stages, key=STAGES.index)


class Progress:
    """A one-line progress bar on stderr (only when it is a terminal)."""

    def __init__(self, start_ns: int, end_ns: int, enabled: bool) -> None:
        self.start, self.span = start_ns, max(end_ns - start_ns, 1)
        self.enabled = enabled and sys.stderr.isatty()
        self._last = 0.0

    def update(self, t_ns: int) -> None:
        if not self.enabled or time.monotonic() - self._last < 0.2:
            return
        self._last = time.monotonic()
        frac = min(max((t_ns - self.start) / self.span, 0.0), 1.0)
        bar = "#" * int(frac * 40)
        print(f"\r[{bar:<40}] {100 * frac:5.1f} %", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.enabled:
            print(f"\r[{'#' * 40}] 100.0 %", file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    try:
        recording = RecordingReader(args.recording)
        session = open_session(recording, args.config, args.seed)
    except (ConfigError, RecordingError, ValueError, OSError) as exc:
        print(f"relpose replay: {exc}", file=sys.stderr)
        return 2
    stages = session.pipeline.options.stages
    keep = set(stages) if args.all_stages else {final_stage(stages)}
    out = CsvOutput(args.out)
    start, end = recording.time_range_ns()
    progress = Progress(start, end, not args.no_progress)
    n = 0
    for device, t, data in recording.chunks():
        estimates = [e for e in session.feed(device, t, data) if e.stage in keep]
        out.write(estimates)
        n += len(estimates)
        progress.update(t)
    estimates = [e for e in session.flush() if e.stage in keep]
    out.write(estimates)
    out.close()
    progress.done()
    n += len(estimates)
    print(f"relpose replay: {n} estimates -> {args.out}", file=sys.stderr)
    return 0
