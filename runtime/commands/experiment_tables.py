"""``relpose experiment table1|table2|murp|nees``: the paper's tables rerun, MURP trials, NEES.

Both simulate the paper presets (``paper_tc1_<spacing>``, ``paper_tc2``) with a fixed seed,
decode the device bytes through :class:`runtime.session.Session`, run every method and print
Markdown with our figures beside the paper's (``--json``: the same rows as JSON), and write PNG
figures (trajectories, translation and rotation error over time) into ``--out``. ``murp``
converts MURP trials and scores every stage and pair (:mod:`runtime.experiments.murp`).
``nees`` checks the covariances over Monte-Carlo seeds (:mod:`runtime.experiments.consistency`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from runtime.commands.argtypes import nonnegative_int, positive_float, positive_int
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


def _write_json(out: dict, args: argparse.Namespace) -> bool:
    """Write ``--json-out``; print JSON and return True with ``--json``."""
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(out, indent=2))
    return bool(args.json)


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
    if _write_json(out, args):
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
    result = table2(duration_s=args.duration, seed=args.seed)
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
    if _write_json(out, args):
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


def _run_murp(args: argparse.Namespace) -> int:
    from runtime.experiments.murp import GOAL_ROT_DEG, GOAL_TRANS_M, evaluate_trials, format_results

    try:
        evaluations = evaluate_trials(
            args.directory,
            tuple(args.trials),
            window=args.window,
            seed=args.seed,
            calibration_dir=args.calibration,
        )
    except (OSError, ValueError) as exc:
        print(f"relpose experiment murp: {exc}", file=sys.stderr)
        return 2
    final = {ev.name: ev.final_stage() for ev in evaluations}
    goals = {}
    for ev in evaluations:
        overall = next(
            (r for r in ev.results if r.stage == final[ev.name] and r.robot_i == "all"), None
        )
        goals[ev.name] = overall is not None and (
            overall.stats.trans_mean_m <= GOAL_TRANS_M
            and overall.stats.rot_mean_deg <= GOAL_ROT_DEG
            and overall.missing_after_window == 0
        )
    if args.json:
        out = {
            "trials": args.trials,
            "seed": args.seed,
            "evaluations": [
                {
                    "name": ev.name,
                    "epochs": ev.epochs,
                    "window": ev.window,
                    "final_stage": final[ev.name],
                    "meets_goal": goals[ev.name],
                    "results": [r.to_json() for r in ev.results],
                }
                for ev in evaluations
            ],
        }
        print(json.dumps(out, indent=2))
        return 0
    print(f"MURP trials {' '.join(map(str, args.trials))}, seed {args.seed}; mean ± std")
    print()
    print(format_results(evaluations))
    print()
    for name, ok in goals.items():
        print(
            f"{name}: final stage {final[name]}: goal (≤ {GOAL_TRANS_M} m, ≤ {GOAL_ROT_DEG}°, "
            f"none missing) {'met' if ok else 'not met'}"
        )
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--duration", type=positive_float, default=None, help="seconds (default: preset's)"
    )
    p.add_argument("--seed", type=nonnegative_int, default=0, help="simulation and filter seed")
    p.add_argument("--out", type=Path, default=Path("out/experiments"), help="PNG directory")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG figures")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--json-out", type=Path, default=None, help="also write the JSON to a file")


def register_experiment(sub: argparse._SubParsersAction) -> None:
    """Add ``experiment table1``, ``experiment table2`` and ``experiment murp``."""
    p = sub.add_parser("table1", help="paper Table I: test case 1, three node spacings")
    _common(p)
    p.add_argument(
        "--spacings", type=float, nargs="+", default=list(SPACINGS_M), choices=SPACINGS_M
    )
    p.add_argument("--windows", type=positive_int, nargs="+", default=list(TABLE_I_WINDOWS))
    p.set_defaults(func=_run_table1)
    q = sub.add_parser("table2", help="paper Table II: test case 2, three robots, stage times")
    _common(q)
    q.set_defaults(func=_run_table2)
    m = sub.add_parser("murp", help="MURP trials through every stage, all pairs, vs truth")
    m.add_argument("directory", type=Path, help="MURP folder holding the NN/ trial folders")
    m.add_argument("--trials", type=positive_int, nargs="+", default=[13, 14, 15])
    m.add_argument(
        "--window", type=positive_int, default=None, help="window epochs (default: config)"
    )
    m.add_argument("--seed", type=nonnegative_int, default=0, help="filter seed")
    m.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="folder of <robot>.yaml calibrations (relpose calibrate solve) to apply",
    )
    m.add_argument("--json", action="store_true", help="print JSON")
    m.set_defaults(func=_run_murp)
    n = sub.add_parser("nees", help="covariance consistency (NEES) of each stage on a preset")
    n.add_argument("--scenario", default="paper_tc2")
    n.add_argument("--duration", type=float, default=120.0)
    n.add_argument("--seed", type=nonnegative_int, default=0, help="first seed")
    n.add_argument("--runs", type=int, default=1, help="Monte-Carlo runs: seeds SEED … SEED+RUNS−1")
    n.add_argument("--jobs", type=int, default=1, help="runs simulated in parallel processes")
    n.add_argument("--stages", nargs="+", default=["ranging", "window", "pf"])
    n.add_argument(
        "--decorrelation", type=float, default=4.0, help="s between independent epochs (fixed N)"
    )
    n.add_argument("--calibrated", action="store_true", help="with the calibrated range bias")
    n.add_argument("--json", action="store_true")
    n.set_defaults(func=_run_nees)


def _nees_job(job: tuple[str, float | None, int, bool, tuple[str, ...]]) -> dict:
    from runtime.experiments.consistency import simulate_nees_series

    scenario, duration_s, seed, calibrated, stages = job
    return simulate_nees_series(
        scenario, seed, duration_s=duration_s, calibrated=calibrated, stages=stages
    )


def _run_nees(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from runtime.estimator.estimates import STAGES
    from runtime.experiments.consistency import DOF, monte_carlo_nees

    if args.runs < 1 or args.jobs < 1:
        print("relpose experiment nees: --runs and --jobs must be >= 1", file=sys.stderr)
        return 2
    stages = tuple(args.stages)
    seeds = list(range(args.seed, args.seed + args.runs))
    jobs = [(args.scenario, args.duration, s, args.calibrated, stages) for s in seeds]
    try:
        if args.jobs > 1 and len(jobs) > 1:
            with ProcessPoolExecutor(min(args.jobs, len(jobs))) as pool:
                series = list(pool.map(_nees_job, jobs))
        else:
            series = [_nees_job(j) for j in jobs]
        results = [
            monte_carlo_nees(seeds, [s[stage] for s in series], args.decorrelation)
            for stage in stages
        ]
    except (KeyError, OSError, ValueError) as exc:
        print(f"relpose experiment nees: {exc}", file=sys.stderr)
        return 2
    if args.json:
        out = {
            "scenario": args.scenario,
            "duration_s": args.duration,
            "seeds": seeds,
            "calibrated": args.calibrated,
            "decorrelation_s": args.decorrelation,
            "stages": [r.to_json() for r in results],
        }
        print(json.dumps(out, indent=2))
        return 0
    cal = ", calibrated range bias" if args.calibrated else ""
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}…{seeds[-1]}"
    print(f"NEES on {args.scenario}, {seed_text}{cal} (χ²({DOF}): mean {DOF})")
    print()
    d = f"{args.decorrelation:g} s"
    print(f"Per run, fixed decorrelation {d} (N = span / {d} × pairs):")
    print("| seed | stage | estimates | independent | mean NEES | 95 % bounds | consistent |")
    print("|---|---|---|---|---|---|---|")
    for res in results:
        for r in res.runs:
            f = r.fixed
            print(
                f"| {r.seed} | {r.stage} | {f.n} | {f.n_independent} | {f.mean:.2f} | "
                f"{f.lower_95:.2f} … {f.upper_95:.2f} | {'yes' if f.consistent else 'no'} |"
            )
    print()
    print("Per run, effective sample size from the run's own autocorrelation:")
    print("| seed | stage | mean NEES | τ (s) | eff. pairs | N_eff | 95 % bounds | consistent |")
    print("|---|---|---|---|---|---|---|---|")
    for res in results:
        for r in res.runs:
            print(
                f"| {r.seed} | {r.stage} | {r.mean:.2f} | {r.tau_s:.2f} | "
                f"{r.effective_pairs:.2f} | {r.n_effective:.1f} | "
                f"{r.lower_95:.2f} … {r.upper_95:.2f} | {'yes' if r.consistent else 'no'} |"
            )
    if len(seeds) > 1:
        m = len(seeds)
        print()
        print(f"Monte Carlo over {m} runs (ANEES = mean of the run means):")
        print(
            "| stage | ANEES | τ (s) | eff. pairs | N_eff | 95 % bounds | consistent | "
            "t-interval of E[ε] | spread obs/pred | per-epoch coverage |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in results:
            print(
                f"| {r.stage} | {r.mean:.2f} | {r.tau_s:.2f} | {r.effective_pairs:.2f} | "
                f"{r.n_effective:.1f} | {r.lower_95:.2f} … {r.upper_95:.2f} | "
                f"{'yes' if r.consistent else 'no'} | "
                f"{r.t_interval[0]:.2f} … {r.t_interval[1]:.2f} "
                f"({'contains' if r.t_consistent else 'excludes'} {DOF}) | "
                f"{r.spread_ratio:.2f} | {100 * r.epoch_coverage:.1f} % |"
            )
    print()
    print(
        f"Bounds: χ²({DOF}·N)/N at 2.5 % and 97.5 % (Bar-Shalom et al. 2001, 5.4.2). "
        "N_eff = epochs × eff. pairs / τ, τ = 1 + 2Σρ(t) of the per-epoch mean over pairs "
        "(Sokal's automatic window, c = 5; autocovariance averaged over the runs about their "
        "pooled mean), eff. pairs = var(ε) / var(pair mean); the Monte-Carlo N_eff is the sum "
        "over runs; each run's own τ for the per-run bounds."
    )
    if len(seeds) > 1:
        print(
            f"t-interval: mean ± t({m - 1}, 0.975)·s/√{m} of the run means (no correlation "
            "model). Spread obs/pred: variance of the run means over 2n/N_eff (≈ 1 when τ "
            "captures the correlation). Per-epoch coverage: share of (epoch, pair) whose "
            f"{m}-run average lies in χ²({DOF}·{m})/{m} = "
            f"{results[0].epoch_bounds[0]:.2f} … {results[0].epoch_bounds[1]:.2f} (95 % expected)."
        )
        final = max(results, key=lambda r: STAGES.index(r.stage))  # last in pipeline order
        verdict = "within" if final.consistent else "outside"
        print(
            f"Final stage {final.stage}: ANEES {final.mean:.2f} {verdict} its 95 % bounds "
            f"{final.lower_95:.2f} … {final.upper_95:.2f} over {m} runs."
        )
    return 0
