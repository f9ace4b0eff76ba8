"""``relpose config check FILE``: validate a fleet configuration and print its summary.

The check is :func:`runtime.service.validate_config`: the session built exactly as ``relpose
run`` builds it (calibrations, decoders, estimator options, pipeline) and its outputs and
recording sections, without opening a device or a file.
"""

from __future__ import annotations

import argparse
import sys

from calibration.files import CalibrationError
from runtime.config import ConfigError, load_fleet_config, summary_lines
from runtime.service import validate_config


def _check(args: argparse.Namespace) -> int:
    try:
        session = validate_config(load_fleet_config(args.file))
    except (ConfigError, CalibrationError, ValueError, OSError) as exc:  # as relpose run
        print(f"error: {exc}", file=sys.stderr)
        return 2
    config = session.config
    print("\n".join(summary_lines(config)))
    for robot, cal in sorted(session.calibrations.items()):
        print(f"calibration {robot}: {config.robots[robot].calibration} ({len(cal.nodes)} nodes)")
    print(f"stages: {', '.join(session.pipeline.options.stages)}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose config check``."""
    config = subparsers.add_parser("config", help="validate and summarize a fleet config")
    sub = config.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="validate FILE as relpose run does; print a summary")
    check.add_argument("file", help="fleet YAML file")
    check.set_defaults(func=_check)
