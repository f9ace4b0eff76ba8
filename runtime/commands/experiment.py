"""``relpose experiment <name>``: reproducible experiments; ``relpose bench ranging``.

``experiment crlb`` runs Monte-Carlo per-epoch solves of Eq. 1 with i.i.d. Gaussian range noise
and prints the RMS errors beside the Cramér-Rao bound. Further experiments (``table1``,
``table2``) live in their own modules listed in ``EXPERIMENT_MODULES``, each exposing
``register_experiment(experiment_subparsers)``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import time

import numpy as np

from runtime.commands.argtypes import finite_float, nonnegative_int, positive_float, positive_int
from runtime.estimator.crlb import (
    all_pairs,
    monte_carlo_efficiency,
    square_bound_approximation,
    square_layout,
)
from runtime.estimator.ranging import RangingOptions, solve_relative_pose
from runtime.geometry import node_ranges

# Modules adding ``relpose experiment <name>`` through ``register_experiment(sub)``.
EXPERIMENT_MODULES: tuple[str, ...] = ("runtime.commands.experiment_tables",)


def _pose_from_args(args: argparse.Namespace) -> np.ndarray:
    b = math.radians(args.bearing_deg)
    return np.array(
        [args.distance * math.cos(b), args.distance * math.sin(b), math.radians(args.heading_deg)]
    )


def _crlb(args: argparse.Namespace) -> int:
    pose = _pose_from_args(args)
    nodes_i = square_layout(args.side, 0.3)
    nodes_j = square_layout(args.side, 0.3 + args.height_diff)
    result = monte_carlo_efficiency(
        pose,
        nodes_i,
        nodes_j,
        args.sigma,
        args.trials,
        np.random.default_rng(args.seed),
        both_directions=args.both_directions,
        options=RangingOptions(loss=args.loss),
    )
    rot_approx, lat_approx = square_bound_approximation(args.side, args.sigma, args.distance)
    ratios = result.ratios()
    rows = {
        "translation_m": (result.bound.translation_m, result.rms.translation_m, None),
        "radial_m": (result.bound.radial_m, result.rms.radial_m, None),
        "lateral_m": (result.bound.lateral_m, result.rms.lateral_m, lat_approx),
        "rotation_rad": (result.bound.rotation_rad, result.rms.rotation_rad, rot_approx),
    }
    if args.json:
        out = {
            "pose": pose.tolist(),
            "side_m": args.side,
            "sigma_m": args.sigma,
            "trials": result.n_trials,
            "failed": result.n_failed,
            "bound": result.bound.to_dict(),
            "rms": result.rms.to_dict(),
            "ratio": ratios,
            "approximation": {"lateral_m": lat_approx, "rotation_rad": rot_approx},
            "within_10_percent": all(
                abs(ratios[k] - 1.0) <= 0.1 for k in ("translation_m", "rotation_rad")
            ),
        }
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"CRLB vs Monte Carlo: square side {args.side} m, σ {args.sigma} m, "
        f"T_i_j = ({pose[0]:.3f} m, {pose[1]:.3f} m, {args.heading_deg:.1f}°), "
        f"{result.n_trials} trials ({result.n_failed} failed), loss {args.loss}"
    )
    print()
    print("| error | CRLB | RMS | RMS/CRLB | far-field approx. |")
    print("|---|---|---|---|---|")
    for name, (bound, rms, approx) in rows.items():
        approx_s = "" if approx is None else f"{approx:.4f}"
        print(f"| {name} | {bound:.4f} | {rms:.4f} | {rms / bound:.3f} | {approx_s} |")
    return 0


def _bench_ranging(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    nodes = square_layout(args.side, 0.3)
    ii, jj = all_pairs(4, 4)
    pose = np.array([args.distance, 0.5, 0.4])
    truth = node_ranges(pose, nodes, nodes, ii, jj)
    out: dict[str, float | int] = {"repeats": args.repeats, "ranges": int(truth.size)}
    for label, warm in (("warm", True), ("cold", False)):
        times = []
        iters = []
        prev = pose.copy()
        for _ in range(args.repeats):
            r = truth + rng.normal(0.0, args.sigma, truth.size)
            t0 = time.perf_counter()
            res = solve_relative_pose(
                nodes, nodes, ii, jj, r, args.sigma, initial_guess=prev if warm else None
            )
            times.append(time.perf_counter() - t0)
            iters.append(res.iterations)
            if res.pose is not None and warm:
                prev = res.pose
        ms = np.asarray(times) * 1e3
        out[f"{label}_ms_p50"] = float(np.percentile(ms, 50))
        out[f"{label}_ms_p99"] = float(np.percentile(ms, 99))
        out[f"{label}_iterations_mean"] = float(np.mean(iters))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for key, value in out.items():
            print(f"{key}: {value:.4f}" if isinstance(value, float) else f"{key}: {value}")
    return 0


def _register_crlb(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("crlb", help="per-epoch RMS errors against the Cramér-Rao bound")
    p.add_argument("--side", type=positive_float, default=0.5, help="square side of 4 nodes (m)")
    p.add_argument("--sigma", type=positive_float, default=0.05, help="range noise σ (m)")
    p.add_argument("--distance", type=positive_float, default=3.0, help="centre distance (m)")
    p.add_argument("--bearing-deg", type=finite_float, default=0.0, help="bearing of j in i (deg)")
    p.add_argument("--heading-deg", type=finite_float, default=30.0, help="heading of j in i (deg)")
    p.add_argument("--height-diff", type=finite_float, default=0.0, help="height of j above i (m)")
    p.add_argument("--trials", type=positive_int, default=500, help="Monte-Carlo trials")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed")
    p.add_argument("--loss", choices=("huber", "cauchy", "linear"), default="huber")
    p.add_argument(
        "--both-directions", action="store_true", help="range every pair twice (k→l, l→k)"
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_crlb)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose experiment`` with its sub-commands."""
    exp = subparsers.add_parser("experiment", help="run a reproducible experiment")
    sub = exp.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    _register_crlb(sub)
    for name in EXPERIMENT_MODULES:
        importlib.import_module(name).register_experiment(sub)


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose bench ranging``: latency of one per-epoch solve (4+4 nodes)."""
    p = bench_subparsers.add_parser("ranging", help="latency of one Eq. 1 solve, warm and cold")
    p.add_argument("--repeats", type=positive_int, default=2000, help="solves per mode")
    p.add_argument("--side", type=positive_float, default=0.5, help="square side (m)")
    p.add_argument("--sigma", type=positive_float, default=0.05, help="range noise σ (m)")
    p.add_argument("--distance", type=positive_float, default=4.0, help="centre distance (m)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_bench_ranging)
