"""``relpose experiment table1`` and ``relpose experiment table2``: the paper's tables rerun.

Both simulate the paper presets (``paper_tc1_<spacing>``, ``paper_tc2``) with a fixed seed,
decode the device bytes through :class:`runtime.session.Session`, run every method and print
Markdown with our figures beside the paper's (``--json``: the same rows as JSON), and write PNG
figures (trajectories, translation and rotation error over time) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from runtime.experiments.tables import (
    SPACINGS_M,
    TABLE_I_WINDOWS,
    TableResult,
    format_table1,
    format_table2,
    ranging_ratios,
    table1,
    table2,
)


def _figures(result: TableResult, args: argparse.Namespace) -> list[str]:
    if args.no_plots:
        return []
    from runtime.experiments.plots import write_figures

    return [str(p) for p in write_figures(result, args.out)]


def _run_table1(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    results: dict[float, TableResult] = {}
    figures: list[str] = []
    for spacing in args.spacings:
        results[spacing] = table1(
            spacing, duration_s=args.duration, seed=args.seed, windows=tuple(args.windows)
        )
        figures += _figures(results[spacing], args)
    wall_s = time.perf_counter() - start
    ratios = ranging_ratios(results)
    any_run = next(iter(results.values()))
    out = {
        "table": "table1",
        "seed": args.seed,
        "duration_s": any_run.run.scenario.duration_s,
        "spacings": {
            str(s): {
                "rows": [row.to_json() for row in r.rows],
                "missing": r.missing,
                "epochs": len(r.run.epochs),
            }
            for s, r in results.items()
        },
        "ranging_ratio_to_paper": {
            str(s): {"translation": t, "rotation": r} for s, (t, r) in ratios.items()
        },
        "figures": figures,
        "wall_s": wall_s,
    }
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"Table I (test case 1, T_robot2_robot1), seed {args.seed}, "
        f"{any_run.run.scenario.duration_s:g} s per spacing; mean ± std over epochs"
    )
    print()
    print(format_table1(results))
    print()
    for s, (t, r) in ratios.items():
        print(f"ranging vs paper at {s} m: translation ×{t:.2f}, rotation ×{r:.2f}")
    for s, r in results.items():
        if r.missing:
            print(f"{s} m: not produced by the pipeline: {', '.join(r.missing)}")
    for f in figures:
        print(f"wrote {f}")
    print(f"wall time {wall_s:.1f} s", file=sys.stderr)
    return 0


def _run_table2(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    result = table2(duration_s=args.duration, seed=args.seed, timing_epochs=args.timing_epochs)
    figures = _figures(result, args)
    wall_s = time.perf_counter() - start
    total = result.timing_ms.get("total", {})
    out = {
        "table": "table2",
        "seed": args.seed,
        "duration_s": result.run.scenario.duration_s,
        "epochs": len(result.run.epochs),
        "rows": [row.to_json() for row in result.rows],
        "missing": result.missing,
        "timing_ms": result.timing_ms,
        "figures": figures,
        "wall_s": wall_s,
    }
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"Table II (test case 2, all three pairs pooled), seed {args.seed}, "
        f"{result.run.scenario.duration_s:g} s; mean ± std over epochs (the paper gives means)"
    )
    print()
    print(format_table2(result))
    print()
    if total:
        print(
            f"all timed stages per epoch: p50 {total['p50']:.2f} ms, p99 {total['p99']:.2f} ms "
            f"(paper: about 81 ms on an i5-6300HQ)"
        )
    if result.missing:
        print(f"not produced by the pipeline: {', '.join(result.missing)}")
    for f in figures:
        print(f"wrote {f}")
    print(f"wall time {wall_s:.1f} s", file=sys.stderr)
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=None, help="seconds (default: preset's)")
    p.add_argument("--seed", type=int, default=0, help="simulation and filter seed")
    p.add_argument("--out", type=Path, default=Path("out/experiments"), help="PNG directory")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG figures")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--json-out", type=Path, default=None, help="also write the JSON to a file")


def register_experiment(sub: argparse._SubParsersAction) -> None:
    """Add ``experiment table1`` and ``experiment table2``."""
    p = sub.add_parser("table1", help="paper Table I: test case 1, three node spacings")
    _common(p)
    p.add_argument(
        "--spacings", type=float, nargs="+", default=list(SPACINGS_M), choices=SPACINGS_M
    )
    p.add_argument("--windows", type=int, nargs="+", default=list(TABLE_I_WINDOWS))
    p.set_defaults(func=_run_table1)
    q = sub.add_parser("table2", help="paper Table II: test case 2, three robots, stage times")
    _common(q)
    q.add_argument(
        "--timing-epochs", type=int, default=3000, help="epochs timed per stage (from the start)"
    )
    q.set_defaults(func=_run_table2)
