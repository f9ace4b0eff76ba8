"""``relpose config check FILE``: validate a fleet configuration and print its summary."""

from __future__ import annotations

import argparse
import sys

from runtime.config import ConfigError, load_fleet_config, summary_lines


def _check(args: argparse.Namespace) -> int:
    try:
        config = load_fleet_config(args.file)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(summary_lines(config)))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose config check``."""
    config = subparsers.add_parser("config", help="validate and summarize a fleet config")
    sub = config.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="validate FILE and print robots, nodes and devices")
    check.add_argument("file", help="fleet YAML file")
    check.set_defaults(func=_check)
