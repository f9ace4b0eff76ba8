"""``relpose dataset murp DIR --trial NN --out OUTDIR``: import a public data set."""

from __future__ import annotations

import argparse
import sys

from calibration.files import CalibrationError
from runtime.commands.replay import out_dir_error
from runtime.datasets.murp import MurpFormatError, load_trial, write_trial_recording


def _murp(args: argparse.Namespace) -> int:
    problem = out_dir_error(args.out)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:
        trial = load_trial(args.dir, args.trial)
        rec, fleet = write_trial_recording(trial, args.out, args.device_dir, args.calibration)
    except (MurpFormatError, CalibrationError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: writing under {args.out}: {exc}", file=sys.stderr)
        return 2
    print(f"trial {trial.trial:02d}: {trial.n_windows} windows -> {rec}, {fleet}")
    if args.calibration:
        print(f"calibration: {args.calibration}/<robot>.yaml copied to {args.out}/calibration/")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose dataset murp``."""
    dataset = subparsers.add_parser("dataset", help="import a public data set as a recording")
    sub = dataset.add_subparsers(dest="dataset", metavar="DATASET", required=True)
    murp = sub.add_parser("murp", help="MURP trial -> OUTDIR/recording.mcap + OUTDIR/fleet.yaml")
    murp.add_argument("dir", help="folder holding the MURP NN/ trial folders")
    murp.add_argument("--trial", type=int, required=True, help="trial number, e.g. 13")
    murp.add_argument("--out", required=True, help="output folder")
    murp.add_argument(
        "--device-dir", default=None, help="device URLs in fleet.yaml (default OUTDIR/dev)"
    )
    murp.add_argument(
        "--calibration",
        metavar="CALDIR",
        help="reference CALDIR/<robot>.yaml (e.g. from `relpose calibrate murp`), copied to "
        "OUTDIR/calibration/",
    )
    murp.set_defaults(func=_murp)
