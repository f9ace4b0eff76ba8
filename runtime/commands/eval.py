"""``relpose eval EST.csv --truth RECORDING``: translation and rotation errors."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

from drivers.recording import RecordingError, RecordingReader
from runtime.evaluation import evaluate, format_table, load_estimates_csv, truth_from_messages


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="errors of estimates against a recording's ground truth")
    p.add_argument("estimates", help="CSV from relpose replay")
    p.add_argument("--truth", required=True, help="recording with /truth/<robot> channels")
    p.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    try:
        rows = load_estimates_csv(args.estimates)
        truth = truth_from_messages(RecordingReader(args.truth).json_messages("/truth/"))
    except (RecordingError, ValueError, OSError) as exc:
        print(f"relpose eval: {exc}", file=sys.stderr)
        return 2
    if not truth:
        print(f"relpose eval: {args.truth}: no /truth/<robot> channels", file=sys.stderr)
        return 2
    stats = evaluate(rows, truth)
    if args.json:
        print(
            json.dumps(
                [
                    {"stage": s, "robot_i": i, "robot_j": j, **asdict(v)}
                    for (s, i, j), v in stats.items()
                ]
            )
        )
    else:
        print(format_table(stats))
    return 0
