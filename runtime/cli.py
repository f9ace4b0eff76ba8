"""The ``relpose`` command line: argument parsing and wiring only.

Each subcommand lives in its own module, which exposes ``register(subparsers)``; benchmark
targets expose ``register_bench(bench_subparsers)``. A module's parser sets ``func``, a
callable taking the parsed namespace and returning the exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

# Modules that add top-level subcommands, in the order ``relpose --help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "runtime.commands.demo",
    "runtime.commands.run",
    "runtime.commands.replay",
    "runtime.commands.eval",
    "runtime.commands.config_check",
    "runtime.commands.sim",
    "runtime.commands.decode",
    "runtime.commands.experiment",
    "runtime.commands.fleet",
    "runtime.commands.dataset",
    "runtime.commands.calibrate",
)

# Modules that add ``relpose bench <target>`` targets.
BENCH_MODULES: tuple[str, ...] = (
    "runtime.commands.decode",
    "runtime.commands.experiment",
    "runtime.commands.bench_sim",
    "runtime.commands.bench_service",
    "runtime.commands.bench_odometry",
    "runtime.commands.bench_fleet",
    "runtime.commands.bench_pipeline",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the full parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="relpose",
        description="Relative localization of mobile robots with multiple UWB ranging nodes.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    if BENCH_MODULES:
        bench = sub.add_parser("bench", help="measure speed (prints JSON with --json)")
        bench_sub = bench.add_subparsers(dest="target", metavar="TARGET", required=True)
        for name in BENCH_MODULES:
            importlib.import_module(name).register_bench(bench_sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``relpose`` console script."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
