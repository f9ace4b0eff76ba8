"""``relpose replay RECORDING``: the service pipeline on a recording, as fast as possible."""

from __future__ import annotations

import argparse
import os
import stat
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivers.recording import (
    EVENT_DISCONNECTED,
    MCAP_MAGIC,
    RecordingError,
    RecordingReader,
    recording_files,
)
from runtime.commands.argtypes import nonnegative_int
from runtime.commands.jobs import add_jobs_argument, resolve_jobs
from runtime.config import ConfigError, FleetConfig, load_fleet_config, parse_fleet_config
from runtime.estimator.estimates import STAGES
from runtime.fleet.hub import Hub
from runtime.fleet.journal import is_journal, journal_hub, replay_journal
from runtime.fusion_worker import FusionWorkerError
from runtime.outputs import CsvOutput
from runtime.session import Session, format_diagnostics


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run the pipeline on a recording and write estimates CSV")
    p.add_argument(
        "recording", nargs="+",
        help="recording (.mcap, or the base name of its rotated parts); several are merged in "
        "time (e.g. the recordings of the members of a fleet)",
    )  # fmt: skip
    p.add_argument("--config", help="fleet YAML (default: the one stored in the recording)")
    p.add_argument("--out", required=True, help="estimates CSV")
    p.add_argument("--all-stages", action="store_true", help="write every stage, not the last")
    p.add_argument(
        "--seed",
        type=nonnegative_int,
        default=None,
        help="estimator seed (default 0; a hub journal: the hub's)",
    )
    p.add_argument("--no-progress", action="store_true")
    add_jobs_argument(p)
    p.set_defaults(func=main)


def out_dir_error(path: str | Path) -> str | None:
    """Why ``path`` cannot be used as an output folder, or None. Nothing is created: a
    command refused later (a bad option) leaves no empty folder behind; the writer makes it."""
    p = Path(path)
    try:
        if p.exists() and not p.is_dir():
            return f"--out {p}: exists and is not a folder"
        probe = p
        while not probe.exists():  # the nearest existing folder: where the new one would go
            probe = probe.parent
    except OSError as exc:  # a path that cannot even be looked at (permissions)
        return f"--out {p}: {exc.strerror or exc}"
    if not probe.is_dir():
        return f"--out {p}: cannot create the folder: {probe} is not a folder"
    try:
        tempfile.TemporaryFile(dir=probe).close()
    except OSError as exc:
        what = "write in" if probe == p else "create"
        return f"--out {p}: cannot {what} the folder: {exc.strerror or exc}"
    return None


def out_file_error(path: str | Path) -> str | None:
    """Why ``path`` cannot be written as an output file (its folder must exist), or None."""
    p = Path(path)
    if p.is_dir():
        return f"--out {p}: is a folder, expected a file name"
    if not p.parent.is_dir():
        return f"--out {p}: folder {p.parent} does not exist"
    existed = p.exists()
    try:
        with p.open("ab"):  # appends nothing: an existing file is left as it is
            pass
        if not existed:
            p.unlink()
    except OSError as exc:
        return f"--out {p}: cannot write: {exc.strerror or exc}"
    return None


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist
        return False


def open_session(
    recording: RecordingReader,
    config_path: str | None,
    seed: int,
    *,
    fusion_process: bool = False,
) -> Session:
    """A session for a recording, configured by ``config_path`` or the embedded config
    (``fusion_process``: see :class:`Session`)."""
    if config_path is not None:
        config = load_fleet_config(config_path)
    elif recording.config_yaml:
        config = _embedded_config(recording)
    else:
        raise ValueError(f"{recording.files[0]}: no embedded fleet config; pass --config")
    if config_path is not None:
        return Session(config, seed=seed, fusion_process=fusion_process)
    with tempfile.TemporaryDirectory(prefix="relpose-replay-") as tmp:  # read by Session()
        config = _with_recorded_calibrations(config, recording, Path(tmp))
        return Session(config, seed=seed, fusion_process=fusion_process)


def _open_journal_hub(recording: RecordingReader, config_path: str | None, seed: int | None) -> Hub:
    """The hub of a journal: its embedded config (with the recorded calibrations) or
    ``config_path``'s, its recorded seed unless ``seed`` is given."""
    if config_path is not None:
        return journal_hub(recording, load_fleet_config(config_path), seed)
    if not recording.config_yaml:
        raise ValueError(f"{recording.files[0]}: no embedded fleet config; pass --config")
    with tempfile.TemporaryDirectory(prefix="relpose-replay-") as tmp:  # read by Hub()
        config = _with_recorded_calibrations(_embedded_config(recording), recording, Path(tmp))
        return journal_hub(recording, config, seed)


def _open_out(args: argparse.Namespace, recording: RecordingReader) -> CsvOutput | None:
    """A new estimates CSV at ``--out``, or None (said on stderr) when it is one of the
    inputs (truncating it would destroy it) or cannot be opened."""
    inputs = [*recording.files, *([Path(args.config)] if args.config else [])]
    clash = next((p for p in inputs if _same_file(p, Path(args.out))), None)
    if clash is not None:
        print(f"relpose replay: --out {args.out}: is an input ({clash})", file=sys.stderr)
        return None
    if _is_recording(Path(args.out)):  # another run's recording: a slip of the tab key
        print(
            f"relpose replay: --out {args.out}: is an MCAP recording, not overwritten",
            file=sys.stderr,
        )
        return None
    try:
        return CsvOutput(args.out, truncate=True)  # a new file each replay
    except OSError as exc:
        print(f"relpose replay: --out {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return None


def _is_recording(path: Path) -> bool:
    """Whether ``path`` is a regular file that starts with the MCAP magic (a pipe or FIFO is
    not opened: reading one would wait for a writer)."""
    try:
        if not stat.S_ISREG(path.stat().st_mode):
            return False
        with path.open("rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:  # absent, or not readable: the writer says what is wrong
        return False


def _kept_stages(args: argparse.Namespace, stages: tuple[str, ...]) -> set[str]:
    """The stages written: all with ``--all-stages``, else the last configured."""
    return set(stages) if args.all_stages else {final_stage(stages)}


def _replay_journal(args: argparse.Namespace, recording: RecordingReader, hub: Hub) -> int:
    """Replay a hub journal: the hub's calls again, its estimates to the CSV."""
    out = _open_out(args, recording)
    if out is None:
        return 2
    keep = _kept_stages(args, hub.session.pipeline.options.stages)
    n = 0
    try:
        for estimates in replay_journal(recording, hub):
            chosen = [e for e in estimates if e.stage in keep]
            out.write(chosen)
            n += len(chosen)
    except ValueError as exc:  # a gap or a damaged entry: what came before is written
        print(f"relpose replay: {exc}", file=sys.stderr)
        return 2
    finally:
        out.close()
    print(f"relpose replay: hub journal, {n} estimates -> {args.out}", file=sys.stderr)
    print(f"relpose replay: hub counters: {dict(hub.counters)}", file=sys.stderr)
    if n == 0:
        print("relpose replay: error: nothing was estimated", file=sys.stderr)
        return 1
    return 0


def _with_recorded_calibrations(
    config: FleetConfig, recording: RecordingReader, folder: Path
) -> FleetConfig:
    """The embedded config with each robot's calibration the one recorded with it (the run's),
    written to ``folder``; a warning where the file it names says otherwise now."""
    recorded = next(iter(recording.calibrations.values()), {})
    robots = dict(config.robots)
    for rid, text in recorded.items():
        robot = robots.get(rid)
        if robot is None or robot.calibration is None:
            continue
        try:
            current = Path(robot.calibration).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            current = None
        if current is not None and current != text:
            print(
                f"relpose replay: warning: robot {rid}: {robot.calibration} differs from the "
                "calibration recorded with the run; the recorded one is used (pass --config "
                "to use the file)",
                file=sys.stderr,
            )
        path = folder / f"{rid}.yaml"
        path.write_text(text, encoding="utf-8")
        robots[rid] = replace(robot, calibration=path)
    return replace(config, robots=robots)


def _embedded_config(recording: RecordingReader) -> FleetConfig:
    """The first file's embedded config; recordings merged from several runs (fleet members)
    must agree on the robots, devices and estimator (outputs and recording paths may differ,
    as may where each host finds a port or a calibration file)."""
    configs = [parse_fleet_config(text, f"{f}:config") for f, text in recording.configs.items()]
    first = configs[0]
    for other in configs[1:]:
        for part, key in (("robots", _robots_key), ("devices", _devices_key),
                          ("estimator", lambda c: c.estimator)):  # fmt: skip
            if key(other) != key(first):
                raise ValueError(
                    f"{other.source} and {first.source}: the embedded configs differ in "
                    f"{part!r}; pass --config"
                )
    return first


def _robots_key(config: FleetConfig) -> list[tuple[Any, ...]]:
    return [(r.id, r.body_height_m, r.nodes) for r in config.robots.values()]


def _devices_key(config: FleetConfig) -> list[tuple[Any, ...]]:
    return [(d.name, d.driver, d.robot, d.node_id, d.options) for d in config.devices]


def recording_inputs(paths: Sequence[str]) -> list[Path]:
    """The files of the recordings named on the command line (each a file or the base name of
    rotated parts), each once: a file named twice (or a part beside its base name) would be
    replayed twice over."""
    files: list[Path] = []
    for path in paths:
        for f in recording_files(path):
            if any(_same_file(f, seen) for seen in files):
                print(f"relpose replay: warning: {f} given twice; read once", file=sys.stderr)
                continue
            files.append(f)
    return files


def check_time_bases(recording: RecordingReader) -> None:
    """Refuse files stamped on different clocks (``relpose run``: its host's monotonic clock;
    a fleet member: the fleet's CLOCK_REALTIME): merged, their times would mean nothing."""
    bases = {f: m.get("time_base", "monotonic") for f, m in recording.file_metadata.items()}
    if len(set(bases.values())) > 1:
        listed = ", ".join(f"{f} ({b})" for f, b in bases.items())
        raise ValueError(f"recordings on different clocks cannot be merged: {listed}")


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


def device_match_warnings(
    recording_chunks: Counter[str], session: Session, recorded: Mapping[str, Any] | None = None
) -> tuple[list[str], bool]:
    """Warnings about recording devices the config does not name, config devices that got
    no data, devices whose config driver or robot differs from ``recorded`` (the recording's
    device records) and devices whose data decoded to nothing; and whether any recorded
    chunk reached a configured device."""
    config_devices = sorted(session.devices)
    unmatched = sorted(d for d in recording_chunks if d not in session.devices)
    silent = [d for d in config_devices if session.devices[d].chunks == 0]
    recorded_names = ", ".join(sorted(recording_chunks)) or "none"
    lines = []
    if unmatched:
        counts = ", ".join(f"{d} ({recording_chunks[d]} chunks)" for d in unmatched)
        lines.append(
            f"recording devices match no device of the config, their data was ignored: "
            f"{counts}; config devices: {', '.join(config_devices) or 'none'}"
        )
    if silent:
        lines.append(
            f"config devices without data in the recording: {', '.join(silent)}; "
            f"recording devices: {recorded_names}"
        )
    differ = []
    for name in config_devices:
        rec, cfg = (recorded or {}).get(name), session.devices[name].config
        if rec is not None and (rec.driver, rec.robot) != (cfg.driver, cfg.robot):
            differ.append(
                f"{name} (config: {cfg.driver} on {cfg.robot}, recorded: {rec.driver} on "
                f"{rec.robot})"
            )
    if differ:
        lines.append(f"devices configured unlike the recording: {', '.join(differ)}")
    nothing = [
        f"{name} ({state.chunks} chunks)"
        for name, state in sorted(session.devices.items())
        if state.chunks and not state.measurements
    ]
    if nothing:
        lines.append(f"devices whose data decoded to nothing (wrong driver?): {', '.join(nothing)}")
    return lines, len(silent) < len(config_devices)


def apply_event(session: Session, device: str, event: dict[str, object]) -> bool:
    """Apply one recorded ``/events/<device>`` event to the session as the live service did
    (``{"event": "disconnected"}``: :meth:`Session.disconnected`); False for an unknown kind.
    An event of a device the config does not name is known but changes nothing (its data is
    ignored as well)."""
    if event.get("event") != EVENT_DISCONNECTED:
        return False
    if device in session.devices:
        session.disconnected(device)
    return True


def unknown_events_warning(unknown: Counter[str]) -> str | None:
    """The one warning line about recorded events of kinds replay does not know, or None."""
    if not unknown:
        return None
    kinds = ", ".join(f"{kind} ({n})" for kind, n in sorted(unknown.items()))
    return f"ignored {sum(unknown.values())} recorded events of unknown kind: {kinds}"


def main(args: argparse.Namespace) -> int:
    """Replay a recording through the session; exit 1 when nothing was estimated, 2 on bad
    input, 3 when the replay failed part way (a write error, the fusion process lost), 130
    when stopped by SIGINT (Ctrl-C: the estimates written before stay, whole rows)."""
    try:
        return _main(args)
    except KeyboardInterrupt:  # the session is closed (its fusion process stopped) by now
        print(
            "relpose replay: stopped by SIGINT"
            + (
                f" ({args.out} holds the estimates written before)"
                if Path(args.out).exists()
                else ""
            ),
            file=sys.stderr,
        )
        return 130


def _main(args: argparse.Namespace) -> int:
    problem = out_file_error(args.out)
    if problem:
        print(f"relpose replay: {problem}", file=sys.stderr)
        return 2
    jobs = resolve_jobs(args.jobs)
    try:
        recording = RecordingReader(recording_inputs(args.recording))
        check_time_bases(recording)
        if is_journal(recording):
            if len(args.recording) > 1:
                raise ValueError("one hub journal at a time (its parts: by the base name)")
            hub = _open_journal_hub(recording, args.config, args.seed)
        else:
            seed = 0 if args.seed is None else args.seed
            session = open_session(recording, args.config, seed, fusion_process=jobs == 2)
    except (ConfigError, RecordingError, ValueError, OSError) as exc:
        print(f"relpose replay: {exc}", file=sys.stderr)
        return 2
    if is_journal(recording):
        return _replay_journal(args, recording, hub)
    try:
        return _replay(args, recording, session)
    except (OSError, FusionWorkerError) as exc:  # a full disk, the fusion process killed
        print(
            f"relpose replay: stopped: {exc} ({args.out} holds the estimates written before)",
            file=sys.stderr,
        )
        return 3
    finally:
        session.close()


def _replay(args: argparse.Namespace, recording: RecordingReader, session: Session) -> int:
    out = _open_out(args, recording)
    if out is None:
        return 2
    keep = _kept_stages(args, session.pipeline.options.stages)
    start, end = recording.time_range_ns()
    progress = Progress(start, end, not args.no_progress)
    n = 0
    recorded: Counter[str] = Counter()
    unknown_events: Counter[str] = Counter()
    try:
        # Chunks and device events in log-time order: the sequence the live service handled.
        for device, t, data in recording.chunks_and_events():
            if isinstance(data, dict):
                if not apply_event(session, device, data):
                    unknown_events[f"{device}:{data.get('event', '(none)')}"] += 1
                progress.update(t)
                continue
            recorded[device] += 1
            estimates = [e for e in session.feed(device, t, data) if e.stage in keep]
            out.write(estimates)
            n += len(estimates)
            progress.update(t)
        estimates = [e for e in session.flush() if e.stage in keep]
        out.write(estimates)
        n += len(estimates)
    finally:  # what was estimated before an error is in the file
        out.close()
    progress.done()
    warnings, matched = device_match_warnings(recorded, session, recording.devices)
    unknown_line = unknown_events_warning(unknown_events)
    if unknown_line:
        warnings.append(unknown_line)
    for line in warnings:
        print(f"relpose replay: warning: {line}", file=sys.stderr)
    print(f"relpose replay: {n} estimates -> {args.out}", file=sys.stderr)
    print(f"relpose replay: counters: {format_diagnostics(session.diagnostics())}", file=sys.stderr)
    if n == 0:
        if not recorded:  # e.g. a run whose devices were all unplugged
            why = "the recording holds no device data"
        elif not matched:
            why = "no recorded device matches the config"
        else:
            why = f"session counters: {dict(session.counters) or 'none'}"
        print(f"relpose replay: error: nothing was estimated ({why})", file=sys.stderr)
        return 1
    return 0
