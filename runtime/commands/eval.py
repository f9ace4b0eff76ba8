"""``relpose eval EST.csv --truth RECORDING``: translation and rotation errors."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from dataclasses import asdict

from drivers.recording import RecordingError, RecordingReader
from runtime.evaluation import (
    evaluate,
    format_table,
    load_estimates_csv,
    robots_without_truth,
    truth_from_messages,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="errors of estimates against a recording's ground truth")
    p.add_argument("estimates", help="CSV from relpose replay")
    p.add_argument("--truth", required=True, help="recording with /truth/<robot> channels")
    p.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    p.set_defaults(func=main)


def _finite_or_none(value: object) -> object:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _warn(what: str, counts: Counter[str], unit: str = "", tail: str = "") -> None:
    """One warning line on stderr: ``what: key (n<unit>), ...<tail>``."""
    listed = ", ".join(f"{k} ({n}{unit})" for k, n in sorted(counts.items()))
    print(f"relpose eval: warning: {what}: {listed}{tail}", file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    """Score the estimates; exit 1 when nothing could be scored, 2 on unreadable input."""
    skipped: Counter[str] = Counter()
    try:
        rows = load_estimates_csv(args.estimates)
        messages = RecordingReader(args.truth).json_messages("/truth/")
        truth = truth_from_messages(messages, skipped)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"relpose eval: {exc}", file=sys.stderr)
        return 2
    if skipped:
        _warn(f"{args.truth}: truth samples with a non-finite value left out", skipped)
    if not truth:
        why = (
            "every /truth/<robot> sample has a non-finite value"
            if skipped
            else "no /truth/<robot> messages"
        )
        print(f"relpose eval: {args.truth}: {why}", file=sys.stderr)
        return 2
    if rows.t_s.size == 0:
        print(f"relpose eval: {args.estimates}: no estimates (header only)", file=sys.stderr)
        return 1
    absent = robots_without_truth(rows, truth)
    if absent:
        _warn(
            f"{args.estimates}: robot ids without truth in {args.truth}, their rows are not scored",
            Counter({repr(r): n for r, n in absent.items()}),
            unit=" rows",
            tail=f"; truth robots: {', '.join(sorted(truth))}",
        )
    unscored: Counter[str] = Counter()
    stats = evaluate(rows, truth, unscored)
    if unscored:
        _warn(
            f"{args.estimates}: estimates outside the truth's time span in {args.truth} are "
            "not scored",
            unscored,
        )
    if not any(s.n for s in stats.values()):
        print(
            f"relpose eval: {args.estimates}: no estimate could be scored against {args.truth}",
            file=sys.stderr,
        )
        return 1
    if args.json:
        records = [
            {"stage": s, "robot_i": i, "robot_j": j, **asdict(v)} for (s, i, j), v in stats.items()
        ]
        clean = [{k: _finite_or_none(v) for k, v in r.items()} for r in records]
        print(json.dumps(clean, allow_nan=False))
    else:
        print(format_table(stats))
    return 0
