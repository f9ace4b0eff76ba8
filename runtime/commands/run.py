"""``relpose run --config FILE``: the on-robot service."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
from typing import NoReturn

from calibration.files import CalibrationError
from runtime.commands.argtypes import nonnegative_float, nonnegative_int, positive_float
from runtime.config import ConfigError, load_fleet_config
from runtime.service import READY_TIMEOUT_S, Service
from runtime.session import NodeIdMismatch

log = logging.getLogger("relpose.run")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the service on the configured devices")
    p.add_argument("--config", required=True, help="fleet configuration YAML")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="estimator random seed")
    p.add_argument("--duration", type=positive_float, default=None, help="stop after S seconds")
    p.add_argument(
        "--ready-timeout", type=nonnegative_float, default=READY_TIMEOUT_S, metavar="S",
        help="report READY after S seconds even if some ports are not open yet, once an epoch "
        f"ran (default {READY_TIMEOUT_S:g}; keep it below the unit's TimeoutStartSec)",
    )  # fmt: skip
    p.add_argument(
        "--status-file", metavar="PATH",
        help="write the health (per device: rate, last-seen age, dropped reads, decode errors; "
        "latency) as JSON to PATH every second, replaced atomically",
    )  # fmt: skip
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the service; once it has started, the process ends here (:func:`_exit_at_once`),
    so this is for the command line only, never to be called in-process."""
    try:
        config = load_fleet_config(args.config)
        if not config.devices:  # nothing to read: it would wait for ever, never ready
            raise config.error(
                "devices", "relpose run needs at least one device, none is configured"
            )
        service = Service(
            config,
            seed=args.seed,
            ready_timeout_s=args.ready_timeout,
            status_path=args.status_file,
        )
    except (ConfigError, CalibrationError, ValueError, OSError) as exc:
        print(f"relpose run: {exc}", file=sys.stderr)
        return 2
    service.install_signal_handlers()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGHUP})  # held by cli.main: now handled
    try:
        code = service.run(duration_s=args.duration)
    except NodeIdMismatch as exc:
        print(f"relpose run: {exc}", file=sys.stderr)
        code = 2
    _exit_at_once(code)


def _exit_at_once(code: int) -> NoReturn:
    """Exit once the service has closed its outputs and recording, without the interpreter's
    teardown: freeing every object of the pipeline and its modules adds 0.1-0.2 s here and
    0.5 s on a host with 0.4 of a core (measured), all of it counted against the 2 s in which
    a SIGTERM must end the process (systemd's stop timeout)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe must not keep us alive
            stream.flush()
    os._exit(code)
