"""``relpose sim SCENARIO --out DIR``: write a simulated recording and its fleet config."""

from __future__ import annotations

import argparse
import sys
import time

from runtime.config import ConfigError
from sim.scenario import load_scenario, preset_names
from sim.session import simulate, write_session


def _run(args: argparse.Namespace) -> int:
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
    frames = sum(len(d.chunks) for d in session.devices.values())
    print(
        f"{scenario.name}: {scenario.duration_s:g} s, {len(scenario.robots)} robots, "
        f"{len(session.devices)} devices, {frames} chunks in {time.perf_counter() - t0:.1f} s"
    )
    print(f"wrote {rec} and {fleet}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose sim``."""
    p = subparsers.add_parser("sim", help="simulate a scenario into a recording + fleet config")
    p.add_argument(
        "scenario", help=f"scenario YAML file or preset name ({', '.join(preset_names())})"
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--duration", type=float, default=None, help="override duration (s)")
    p.add_argument(
        "--device-dir",
        default=None,
        help="directory of the fake device paths in fleet.yaml (default OUT/dev)",
    )
    p.set_defaults(func=_run)
