"""``relpose bench sim``: time the generation of a 10-minute, 3-robot, 4-node, 50 Hz session."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from runtime.commands.argtypes import nonnegative_int, positive_float
from sim.scenario import load_scenario
from sim.session import simulate, write_session

GOAL_S = 60.0


def _bench(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario).with_duration(args.duration)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        session = simulate(scenario, seed=args.seed)
        t1 = time.perf_counter()
        rec, _ = write_session(session, Path(tmp))
        t2 = time.perf_counter()
        size = rec.stat().st_size
    uwb = [n for n in session.uwb.nodes]
    result = {
        "scenario": scenario.name,
        "duration_s": scenario.duration_s,
        "robots": len(scenario.robots),
        "nodes": len(uwb),
        "uwb_rate_hz": scenario.uwb.rate_hz,
        "uwb_frames": int(sum(n.t_s.size for n in uwb)),
        "chunks": int(sum(len(d.chunks) for d in session.devices.values())),
        "simulate_s": round(t1 - t0, 3),
        "write_s": round(t2 - t1, 3),
        "total_s": round(t2 - t0, 3),
        "recording_bytes": size,
        "goal_s": GOAL_S,
        "ok": (t2 - t0) < GOAL_S,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose bench sim``."""
    p = bench_subparsers.add_parser("sim", help="time generating a 10-min 3-robot session")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--scenario", default="random_waypoints", help="scenario (default preset)")
    p.add_argument("--duration", type=positive_float, default=600.0, help="seconds (default 600)")
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.set_defaults(func=_bench)
