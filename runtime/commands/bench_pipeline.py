"""``relpose bench pipeline``: per-stage and total per-epoch latency of the estimator.

Synthetic epochs are built in memory: N robots with K nodes each (a regular polygon of
``--spacing`` side for K ≥ 3, 0.3 m up), driving circles, every node ranging every node of the
other robots in both directions with Gaussian noise, odometry increments with noise, 50 Hz.
Each epoch goes through the real :class:`runtime.estimator.pipeline.Pipeline` with its
injected clock (:class:`runtime.experiments.stages.StageRunner`), timing each stage. The process
is pinned to one CPU (``sched_setaffinity``) so that no library thread pool can spread the
work; no threads are used.
Stage times are this thread's CPU time by default (``--clock wall`` for elapsed time): on a
machine shared with other work, CPU time is what an epoch costs a core of its own.
``--scaling`` repeats the run for 2 to 10 robots and says whether the total per-epoch time fits
50 Hz on one core (mean per-epoch time ≤ 20 ms).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from runtime.batching import Epoch, OdometryIncrement, RangeBatch
from runtime.commands.argtypes import nonnegative_int, positive_int
from runtime.commands.host_load import HostLoad
from runtime.estimator.estimates import STAGES
from runtime.estimator.pipeline import PipelineOptions, RobotNodes
from runtime.experiments.stages import StageRunner, percentiles
from runtime.geometry import between, node_ranges

RATE_HZ = 50.0


def polygon_nodes(k: int, side_m: float, height_m: float = 0.3) -> np.ndarray:
    """K node positions (K, 3) on a regular polygon of side ``side_m`` at ``height_m``."""
    if k < 1:
        raise ValueError(f"nodes must be >= 1, got {k}")
    if k == 1:
        return np.array([[0.0, 0.0, height_m]])
    radius = side_m / (2.0 * math.sin(math.pi / k)) if k > 2 else side_m / 2.0
    a = 2.0 * math.pi * np.arange(k) / k + math.pi / k
    return np.c_[radius * np.cos(a), radius * np.sin(a), np.full(k, height_m)]


def synthetic_epochs(
    robots: int,
    nodes: int,
    epochs: int,
    rng: np.random.Generator,
    *,
    spacing_m: float = 0.5,
    range_sigma_m: float = 0.05,
) -> tuple[dict[str, RobotNodes], list[Epoch]]:
    """Robots on circles of 2 m radius, 6 m apart; all node pairs ranged both ways per epoch."""
    names = [f"robot{n + 1}" for n in range(robots)]
    layout = polygon_nodes(nodes, spacing_m)
    fleet = {
        r: RobotNodes(tuple(range(100 * n, 100 * n + nodes)), layout) for n, r in enumerate(names)
    }
    dt = 1.0 / RATE_HZ
    k = np.arange(epochs + 1)
    paths = {}
    cols = math.ceil(math.sqrt(robots))
    for n, r in enumerate(names):
        cx, cy = 6.0 * (n % cols), 6.0 * (n // cols)
        a = 0.1 * dt * k + n  # 0.2 m/s on a 2 m circle
        paths[r] = np.c_[cx + 2 * np.cos(a), cy + 2 * np.sin(a), a + math.pi / 2]
    ia, ib = (g.ravel() for g in np.meshgrid(np.arange(nodes), np.arange(nodes), indexing="ij"))
    ia2, ib2 = np.r_[ia, ia], np.r_[ib, ib]
    by_a = np.r_[np.ones(ia.size, bool), np.zeros(ia.size, bool)]
    out = []
    for e in range(1, epochs + 1):
        ranges = {}
        for n, a in enumerate(names):
            for b in names[n + 1 :]:
                rel = between(paths[a][e], paths[b][e])
                r = node_ranges(rel, layout, layout, ia2, ib2)
                ranges[(a, b)] = RangeBatch(
                    np.asarray(fleet[a].ids)[ia2],
                    np.asarray(fleet[b].ids)[ib2],
                    r + rng.normal(0.0, range_sigma_m, r.size),
                    by_a,
                    np.zeros(r.size, np.int64),
                )
        odometry = {}
        for r in names:
            delta = between(paths[r][e - 1], paths[r][e]) + rng.normal(0, [1e-3, 1e-3, 5e-4])
            odometry[r] = OdometryIncrement(delta, np.diag([1e-6, 1e-6, 2.5e-7]), False, dt)
        out.append(Epoch(e - 1, round(e * dt * 1e9), ranges, odometry))
    return fleet, out


def _pin_one_core() -> int | None:
    """Pin this process to one CPU; return it (None where unsupported)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def measure(
    robots: int,
    nodes: int,
    options: PipelineOptions,
    epochs: int,
    warmup: int,
    seed: int,
    clock: str = "cpu",
    cpu: int | None = None,
) -> dict:
    """Per-stage and total per-epoch ms (p50, p99, mean) over ``epochs`` after ``warmup``;
    the steal of CPU ``cpu`` (the pinned one) beside them."""
    fleet, data = synthetic_epochs(
        robots, nodes, epochs + warmup, np.random.default_rng(seed), spacing_m=0.5
    )
    runner = StageRunner(fleet, options, seed=seed, clock=clock)
    host = HostLoad(cpu)
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    for epoch in data:
        runner.process(epoch)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    out: dict = {"robots": robots, "nodes": nodes, "epochs": epochs}
    out["timed_stages"] = list(runner.timed_stages)
    for stage, times in runner.times_ms.items():
        p = percentiles(times, warmup)
        out[f"{stage}_ms_p50"] = p["p50"]
        out[f"{stage}_ms_p99"] = p["p99"]
        out[f"{stage}_ms_mean"] = p["mean"]
    p = percentiles(runner.total_ms, warmup)
    out |= {"total_ms_p50": p["p50"], "total_ms_p99": p["p99"], "total_ms_mean": p["mean"]}
    out["total_ms_max"] = p["max"]
    out["cpu_over_wall"] = cpu / wall if wall > 0 else float("nan")
    out["max_rate_hz"] = 1e3 / p["mean"] if p["mean"] > 0 else float("inf")
    out["fits_50hz_one_core"] = bool(p["mean"] <= 1e3 / RATE_HZ)
    return out | host.report()


def bench_pipeline(args: argparse.Namespace) -> int:
    cpu = _pin_one_core()
    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise SystemExit(f"--stages: unknown stage {bad[0]!r}; known: {', '.join(STAGES)}")
    options = PipelineOptions(stages=stages, window=args.window, particles=args.particles)
    result: dict = {
        "stages": list(stages),
        "window": args.window,
        "particles": args.particles,
        "warmup_epochs": args.warmup,
        "seed": args.seed,
        "cpu": cpu,
        "clock": args.clock,
    }
    result |= measure(
        args.robots, args.nodes, options, args.epochs, args.warmup, args.seed, args.clock, cpu
    )
    if args.scaling:
        result["scaling"] = [
            measure(
                n, args.nodes, options, args.scaling_epochs, args.warmup, args.seed, args.clock, cpu
            )
            for n in range(2, 11)
        ]
        result["ten_robots_fit_50hz_one_core"] = result["scaling"][-1]["fits_50hz_one_core"]
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"pipeline {'+'.join(stages)}: {args.robots} robots x {args.nodes} nodes, w={args.window},"
        f" S={args.particles}, {args.epochs} epochs after {args.warmup} warm-up, one core,"
        f" {args.clock} time"
    )
    print("| stage | p50 (ms) | p99 (ms) | mean (ms) |")
    print("|---|---|---|---|")
    for s in [*result["timed_stages"], "total"]:
        print(
            f"| {s} | {result[f'{s}_ms_p50']:.3f} | {result[f'{s}_ms_p99']:.3f} "
            f"| {result[f'{s}_ms_mean']:.3f} |"
        )
    if args.scaling:
        print()
        print(
            "| robots | pairs | total p50 (ms) | total p99 (ms) | mean (ms) | max rate (Hz) "
            "| 50 Hz on one core |"
        )
        print("|---|---|---|---|---|---|---|")
        for row in result["scaling"]:
            n = row["robots"]
            print(
                f"| {n} | {n * (n - 1) // 2} | {row['total_ms_p50']:.2f} "
                f"| {row['total_ms_p99']:.2f} | {row['total_ms_mean']:.2f} "
                f"| {row['max_rate_hz']:.0f} | {'yes' if row['fits_50hz_one_core'] else 'no'} |"
            )
        fits = "fit" if result["ten_robots_fit_50hz_one_core"] else "do not fit"
        print(f"10 robots at 50 Hz {fits} within one core (mean per-epoch time ≤ 20 ms)")
    return 0


def register_bench(sub: argparse._SubParsersAction) -> None:
    """Add ``relpose bench pipeline``."""
    p = sub.add_parser("pipeline", help="per-stage and total per-epoch latency of the estimator")
    p.add_argument("--robots", type=positive_int, default=3, help="number of robots")
    p.add_argument("--nodes", type=positive_int, default=4, help="UWB nodes per robot")
    p.add_argument("--window", type=positive_int, default=30, help="sliding window (epochs)")
    p.add_argument("--particles", type=positive_int, default=500, help="particles per robot")
    p.add_argument(
        "--stages",
        default="ranging,window,pf",
        help=f"comma-separated, of {','.join(STAGES)} (ranging always runs)",
    )
    p.add_argument("--epochs", type=positive_int, default=1000, help="timed epochs")
    p.add_argument("--warmup", type=nonnegative_int, default=50, help="epochs run before timing")
    p.add_argument("--scaling", action="store_true", help="also 2 to 10 robots")
    p.add_argument(
        "--scaling-epochs", type=positive_int, default=200, help="timed epochs per fleet size"
    )
    p.add_argument(
        "--clock",
        choices=("cpu", "wall"),
        default="cpu",
        help="time stages by thread CPU time (default) or elapsed time",
    )
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=bench_pipeline)
