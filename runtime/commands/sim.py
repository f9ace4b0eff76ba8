"""``relpose sim SCENARIO --out DIR``: write a simulated recording and its fleet config."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from runtime.commands.argtypes import nonnegative_int, positive_float
from runtime.commands.replay import out_dir_error
from runtime.config import ConfigError
from sim.live import LiveSimulation
from sim.scenario import load_scenario, preset_names
from sim.session import simulate, write_session


def _run(args: argparse.Namespace) -> int:
    problem = out_dir_error(args.out)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
        if args.duration is not None:
            scenario = scenario.with_duration(args.duration)
        t0 = time.perf_counter()
        session = simulate(scenario, seed=args.seed)
        rec, fleet = write_session(session, args.out, device_dir=args.device_dir)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: writing under {args.out}: {exc}", file=sys.stderr)
        return 2
    frames = sum(len(d.chunks) for d in session.devices.values())
    print(
        f"{scenario.name}: {scenario.duration_s:g} s, {len(scenario.robots)} robots, "
        f"{len(session.devices)} devices, {frames} chunks in {time.perf_counter() - t0:.1f} s"
    )
    print(f"wrote {rec} and {fleet}")
    if args.live:
        device_dir = args.device_dir or (Path(args.out) / "dev").absolute()
        with LiveSimulation(session, device_dir, speed=args.speed) as live:
            print(
                f"playing {len(live.devices)} fake devices under {device_dir} "
                f"for {live.duration_s():.0f} s (Ctrl-C stops)",
                flush=True,
            )
            live.start()
            try:
                live.wait()
            except KeyboardInterrupt:
                return 130
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose sim``."""
    p = subparsers.add_parser("sim", help="simulate a scenario into a recording + fleet config")
    p.add_argument(
        "scenario", help=f"scenario YAML file or preset name ({', '.join(preset_names())})"
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    p.add_argument("--duration", type=positive_float, default=None, help="override duration (s)")
    p.add_argument(
        "--device-dir",
        default=None,
        help="directory of the fake device paths in fleet.yaml (default OUT/dev)",
    )
    p.add_argument(
        "--live", action="store_true", help="then play the devices live on ptys under DEVICE_DIR"
    )
    p.add_argument("--speed", type=positive_float, default=1.0, help="live playback speed factor")
    p.set_defaults(func=_run)
