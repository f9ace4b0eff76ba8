"""``relpose config check FILE``: validate a fleet configuration and print its summary."""

from __future__ import annotations

import argparse
import sys

from calibration.files import CalibrationError, resolve_calibrations
from runtime.config import ConfigError, load_fleet_config, summary_lines
from runtime.service import check_sections
from runtime.session import pipeline_options


def _check(args: argparse.Namespace) -> int:
    try:
        config, calibrations = resolve_calibrations(load_fleet_config(args.file))
        pipeline_options(config)
        check_sections(config)
    except (ConfigError, CalibrationError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(summary_lines(config)))
    for robot, cal in sorted(calibrations.items()):
        print(f"calibration {robot}: {config.robots[robot].calibration} ({len(cal.nodes)} nodes)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose config check``."""
    config = subparsers.add_parser("config", help="validate and summarize a fleet config")
    sub = config.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="validate FILE and print robots, nodes and devices")
    check.add_argument("file", help="fleet YAML file")
    check.set_defaults(func=_check)
