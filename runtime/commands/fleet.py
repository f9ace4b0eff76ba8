"""``relpose fleet run|keygen``: join the fleet link over Zenoh (``docs/fleet.md``)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

import zenoh

from runtime.commands.argtypes import nonnegative_int
from runtime.config import ConfigError, load_fleet_config
from runtime.fleet.auth import KeyFileError, credential_path, load_key, write_key
from runtime.fleet.node import ROLES, FleetNode, NodeOptions
from runtime.service import build_outputs, check_one_port_each, state_path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fleet", help="share measurements and estimates over Zenoh (fleet link)")
    fsub = p.add_subparsers(dest="fleet_command", metavar="ACTION", required=True)
    run = fsub.add_parser("run", help="run one fleet member (robot, hub or both)")
    run.add_argument("--config", required=True, help="fleet configuration YAML")
    run.add_argument("--robot", default=None, help="this member's robot id (default local_robot)")
    run.add_argument("--role", choices=ROLES, default="robot", help="robot, hub or both")
    run.add_argument(
        "--key", default=None,
        help="fleet key file, mode 0600 (default $CREDENTIALS_DIRECTORY/fleet-key)",
    )  # fmt: skip
    run.add_argument("--fleet", default="default", help="fleet name (key expression chunk)")
    run.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on")
    run.add_argument("--connect", action="append", default=[], help="zenoh endpoint of a peer")
    run.add_argument("--latency", type=float, default=0.1, help="hub batcher latency bound, s")
    run.add_argument("--device-timeout", type=float, default=1.0, help="degraded after S s")
    run.add_argument("--window", type=float, default=5.0, help="replay timestamp window, s")
    run.add_argument("--clock-limit", type=float, default=0.05, help="flag clock offsets > S s")
    run.add_argument("--status", type=Path, default=None, help="write JSON status here each s")
    run.add_argument("--seed", type=nonnegative_int, default=0, help="estimator random seed")
    run.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    run.add_argument(
        "--journal", default=None,
        help="hub roles: record every input of the hub here (MCAP; `relpose replay` gives "
        "its estimates bit for bit; a relative path goes to $STATE_DIRECTORY)",
    )  # fmt: skip
    run.set_defaults(func=main_run)
    keygen = fsub.add_parser("keygen", help="write a new random fleet key file (mode 0600)")
    keygen.add_argument("--out", required=True, type=Path, help="key file to create")
    keygen.set_defaults(func=main_keygen)


def main_run(args: argparse.Namespace) -> int:
    try:
        if args.duration is not None and not args.duration > 0:  # NaN too
            raise ValueError(f"--duration {args.duration}: must be > 0")
        config = load_fleet_config(args.config)
        robot = args.robot or config.local_robot
        if robot is None:
            raise ValueError("no --robot given and the config has no local_robot")
        key_path = args.key or credential_path()
        if key_path is None:
            raise KeyFileError("no --key given and $CREDENTIALS_DIRECTORY is not set")
        options = NodeOptions(
            fleet=args.fleet, robot=robot, role=args.role, key=load_key(key_path),
            listen=tuple(args.listen), connect=tuple(args.connect), latency_s=args.latency,
            device_timeout_s=args.device_timeout, window_s=args.window,
            clock_limit_s=args.clock_limit, status_path=args.status, seed=args.seed,
            journal_path=None if args.journal is None else state_path(args.journal),
        )  # fmt: skip
        check_one_port_each(config, config.devices_of(robot) if args.role != "hub" else ())
        outputs, stages = build_outputs(config)  # (files it creates: after every check)
        node = FleetNode(config, options, outputs, output_stages=stages)
    except (ConfigError, ValueError, OSError, zenoh.ZError) as exc:
        print(f"relpose fleet run: {exc}", file=sys.stderr)
        return 2
    node.install_signal_handlers()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGHUP})  # held by cli.main: now handled
    return node.run(duration_s=args.duration)


def main_keygen(args: argparse.Namespace) -> int:
    try:
        write_key(args.out)
    except OSError as exc:
        print(f"relpose fleet keygen: {args.out}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} (mode 0600)")
    return 0
