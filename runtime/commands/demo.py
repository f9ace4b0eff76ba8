"""``relpose demo``: a simulated three-robot fleet behind pty fake devices, read by the service.

The simulator produces the exact bytes of every UWB node and odometry port;
:class:`sim.live.LiveSimulation` plays them into ptys with their original timing; the real
:class:`Service` reads the ptys, estimates, and prints a line per second. At the end the
estimates are scored against the simulator's truth (Markdown table) and the trajectories are
plotted to a PNG.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from runtime.commands.argtypes import nonnegative_int, positive_float
from runtime.commands.replay import out_dir_error
from runtime.config import ConfigError
from runtime.estimator.estimates import STAGES
from runtime.evaluation import EstimateRows, TruthTrack, evaluate, format_table
from runtime.geometry import between
from runtime.service import Service
from sim.live import LiveSimulation
from sim.scenario import Scenario, load_scenario
from sim.session import simulate, truth_messages


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulated 3-robot fleet on ptys through the real service")
    p.add_argument("--seconds", type=positive_float, default=30.0, help="how long the fleet drives")
    p.add_argument("--scenario", default="paper_tc2", help="simulator preset or file")
    p.add_argument("--seed", type=nonnegative_int, default=1)
    p.add_argument("--out", default="out/demo", help="directory for estimates, table and plot")
    p.set_defaults(func=main)


def _load_jsonl(path: Path, offset_ns: int) -> EstimateRows:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return EstimateRows(
        np.array([r["t_s"] + offset_ns * 1e-9 for r in rows], dtype=float),
        np.array([r["robot_i"] for r in rows], dtype=object),
        np.array([r["robot_j"] for r in rows], dtype=object),
        np.array([[r["x_m"], r["y_m"], r["theta_rad"]] for r in rows], dtype=float).reshape(-1, 3),
        np.array([r["stage"] for r in rows], dtype=object),
    )


def _truth(sim) -> dict[str, TruthTrack]:
    acc: dict[str, list] = {}
    for t_ns, topic, pose in truth_messages(sim):
        acc.setdefault(topic.rsplit("/", 1)[-1], []).append(
            (t_ns * 1e-9, pose["x"], pose["y"], pose["theta"])
        )
    return {
        r: TruthTrack(np.array(v)[:, 0], np.array(v)[:, 1:4])
        for r, v in ((r, sorted(v)) for r, v in acc.items())
    }


def plot(rows: EstimateRows, truth: dict[str, TruthTrack], path: Path, stage: str) -> None:
    """Estimated and true T_i_j positions of every pair, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = sorted({(i, j) for i, j in zip(rows.robot_i, rows.robot_j, strict=True)})
    fig, axes = plt.subplots(1, len(pairs), figsize=(5 * len(pairs), 5), squeeze=False)
    for ax, (ri, rj) in zip(axes[0], pairs, strict=True):
        sel = (rows.robot_i == ri) & (rows.robot_j == rj) & (rows.stage == stage)
        t = rows.t_s[sel]
        true = between(truth[ri].pose_at(t), truth[rj].pose_at(t))
        ax.plot(true[:, 0], true[:, 1], "k-", lw=2, label="truth")
        ax.plot(rows.poses[sel, 0], rows.poses[sel, 1], "C1.", ms=2, label=stage)
        ax.set_title(f"T_{ri}_{rj}: robot {rj} in robot {ri}'s frame")
        ax.set_xlabel("x (m, forward)")
        ax.set_ylabel("y (m, left)")
        ax.axis("equal")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    """Simulate, play the fleet into ptys, run the service, score it. SIGINT, SIGTERM and
    SIGHUP stop it as `relpose run` stops (flush) wherever they come, and the time driven
    until then is scored; the exit code is then 128 + the signal."""
    problem = out_dir_error(args.out)
    try:
        if problem:
            raise ValueError(problem)
        scenario = load_scenario(args.scenario).with_duration(args.seconds + 1.0)
    except (ConfigError, ValueError, OSError) as exc:  # before anything is made
        print(f"relpose demo: {exc}", file=sys.stderr)
        return 2
    stopped_by: list[int] = []  # the signal that ended the run early
    service: list[Service] = []  # once built

    def stop(signum: int, _frame: object) -> None:
        stopped_by.append(signum)
        for s in service:
            s.stop()

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM,
                                                          signal.SIGHUP)}  # fmt: skip
    try:
        return _demo(args, scenario, stopped_by, service)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _demo(
    args: argparse.Namespace, scenario: Scenario, stopped_by: list[int], service: list[Service]
) -> int:
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"simulating {scenario.name}: {len(scenario.robots)} robots, {args.seconds:.0f} s ...")
    code = 0
    with tempfile.TemporaryDirectory(prefix="relpose-demo-") as tmp:
        dev_dir = Path(tmp)
        sim = simulate(scenario, seed=args.seed, device_dir=dev_dir)
        jsonl = (out_dir / "estimates.jsonl").absolute()
        jsonl.unlink(missing_ok=True)
        config = replace(sim.fleet_config(dev_dir), outputs={"jsonl": str(jsonl)})
        live = LiveSimulation(sim, dev_dir)
        timer = threading.Timer(1.0, live.start)  # the service has a second to open its ports
        try:
            print(f"{len(live.devices)} fake devices on ptys in {dev_dir}; starting the service")
            service.append(
                Service(config, seed=args.seed, on_report=lambda line: print(line, flush=True))
            )
            t_first = min(d.chunks[0][0] for d in sim.devices.values() if d.chunks)
            if not stopped_by:  # a signal during the set-up: nothing to run
                timer.start()
                code = service[0].run(duration_s=args.seconds + 1.5)
        finally:
            timer.cancel()
            live.close()
    stopped = f"stopped by {signal.Signals(stopped_by[0]).name}" if stopped_by else None
    failed = _player_failures(live)
    if code != 0:
        return code
    if live.start_mono_ns is None or not jsonl.exists() or not jsonl.read_text().strip():
        print(f"relpose demo: {stopped or 'the service stopped'} before any estimate; no table")
        return 128 + stopped_by[0] if stopped_by else 1
    # Live estimates carry host monotonic times; map them back to the simulator's time base.
    rows = _load_jsonl(jsonl, t_first - live.start_mono_ns)
    truth = _truth(sim)
    stats = evaluate(rows, truth)
    table = format_table(stats)
    (out_dir / "accuracy.md").write_text(table + "\n")
    final = max(set(rows.stage), key=STAGES.index)
    plot(rows, truth, out_dir / "trajectories.png", final)
    print("\naccuracy against the simulator's truth (live: the figures depend on the host's")
    print("timing as well as the seed; `relpose sim` + `relpose replay` are reproducible):")
    print(table)
    print(f"\nwrote {jsonl}, {out_dir / 'accuracy.md'}, {out_dir / 'trajectories.png'}")
    if stopped:
        print(f"relpose demo: {stopped}; the table covers the time driven until then")
    sys.stdout.flush()
    if stopped_by:
        return 128 + stopped_by[0]
    return 1 if failed else 0


def _player_failures(live: LiveSimulation) -> bool:
    """Say which fake devices failed or lost chunks to a host that did not read them; True
    when one failed (its stream stopped: the table would not be the whole fleet's)."""
    for name, exc in sorted(live.errors.items()):
        print(f"relpose demo: fake device {name} stopped: {exc}", file=sys.stderr)
    lost = {n: d.dropped_chunks for n, d in live.devices.items() if d.dropped_chunks}
    if lost:
        print(f"relpose demo: chunks the service did not read in time (lost): {lost}")
    return bool(live.errors)
