"""``relpose dataset murp DIR --trial NN --out OUTDIR``: import a public data set."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calibration.files import CalibrationError
from runtime.commands.replay import out_dir_error
from runtime.datasets.murp import MurpFormatError, MurpTrial, load_trial, write_trial_recording


def convert_murp_trial(
    root: str | Path,
    number: int,
    out: str | Path,
    device_dir: str | Path | None = None,
    calibration: str | Path | None = None,
) -> tuple[MurpTrial, Path, Path] | str:
    """Trial ``number`` of ``root`` written to ``out`` (recording, fleet config); or the error
    message (a malformed MURP file or calibration, or a failed write)."""
    try:
        trial = load_trial(root, number)
        rec, fleet = write_trial_recording(trial, out, device_dir, calibration)
    except (MurpFormatError, CalibrationError) as exc:
        return str(exc)
    except OSError as exc:
        return f"writing under {out}: {exc}"
    return trial, rec, fleet


def _murp(args: argparse.Namespace) -> int:
    problem = out_dir_error(args.out)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    done = convert_murp_trial(args.dir, args.trial, args.out, args.device_dir, args.calibration)
    if isinstance(done, str):
        print(f"error: {done}", file=sys.stderr)
        return 2
    trial, rec, fleet = done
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
