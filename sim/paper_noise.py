"""Check of the "paper" UWB noise preset against Table I ("Pose est. with ranging").

Simulates the paper's test case 1 for the three node spacings and solves Eq. 1 per epoch with
the project's estimator (:func:`runtime.estimator.ranging.solve_relative_pose`, warm-started
from the previous epoch, as the pipeline does), using the simulated ranges of both directions.
Prints the mean translation and rotation errors of T_robot2_robot1 beside the paper's row.
Run: ``python -m sim.paper_noise [--duration S] [--seed N]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np

from runtime.estimator.ranging import solve_relative_pose
from runtime.geometry import between, wrap_angle
from sim.scenario import load_scenario
from sim.session import Session, simulate

# Table I of Cao et al., row "Pose est. with ranging": spacing -> (translation m, rotation deg)
PAPER_TABLE_I: dict[float, tuple[float, float]] = {
    0.3: (0.48, 7.57),
    0.5: (0.39, 5.27),
    0.7: (0.37, 5.05),
}


def pure_uwb_errors(
    session: Session, robot_i: str, robot_j: str, sigma_m: float = 0.1, stride: int = 1
) -> tuple[float, float, int]:
    """Mean per-epoch |Δt| (m) and |Δθ| (deg) of Eq. 1 solves of T_i_j, and the epoch count.

    Epoch n pools frame n of every node of both robots (ranges in both directions); truth is
    interpolated at the epoch's mean frame time. ``stride`` > 1 solves every stride-th epoch
    only, without warm start (each solve then starts cold, as after a gap).
    """
    lay = session.uwb.layout
    nodes = {n.node_id: n for n in session.uwb.nodes}
    ids_i = [i for i, r in zip(lay.node_ids, lay.robot_ids, strict=True) if r == robot_i]
    ids_j = [i for i, r in zip(lay.node_ids, lay.robot_ids, strict=True) if r == robot_j]
    col = {nid: k for k, nid in enumerate(lay.node_ids)}
    rob = session.scenario.robots
    pts_i = np.array(
        [(*n.offset_m[:2], n.offset_m[2] + rob[robot_i].body_height_m) for n in rob[robot_i].nodes]
    )
    pts_j = np.array(
        [(*n.offset_m[:2], n.offset_m[2] + rob[robot_j].body_height_m) for n in rob[robot_j].nodes]
    )
    n_epochs = min(nodes[i].t_s.size for i in ids_i + ids_j)
    trans, rot = [], []
    guess = None
    for n in range(0, n_epochs, stride):
        idx_i, idx_j, ranges = [], [], []
        for a, ia in enumerate(ids_i):
            for b, jb in enumerate(ids_j):
                for src, dst in ((ia, jb), (jb, ia)):
                    v = nodes[src].measured_m[n, col[dst]]
                    if not math.isnan(v):
                        idx_i.append(a)
                        idx_j.append(b)
                        ranges.append(v)
        res = solve_relative_pose(pts_i, pts_j, idx_i, idx_j, ranges, sigma_m, initial_guess=guess)
        if res.pose is None:
            continue
        guess = res.pose if stride == 1 else None
        t = np.mean([nodes[i].t_s[n] for i in ids_i + ids_j])
        truth = between(session.trajectories[robot_i].at(t), session.trajectories[robot_j].at(t))
        trans.append(float(np.hypot(*(res.pose[:2] - truth[:2]))))
        rot.append(abs(float(wrap_angle(res.pose[2] - truth[2]))))
    return float(np.mean(trans)), math.degrees(float(np.mean(rot))), len(trans)


def main(argv: list[str] | None = None) -> int:
    """Print simulated vs paper figures for the three spacings as JSON lines."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=300.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stride", type=int, default=1, help="solve every N-th epoch only")
    p.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help="override a uwb field"
    )
    args = p.parse_args(argv)
    overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.set)}
    for spacing, (t_paper, r_paper) in PAPER_TABLE_I.items():
        sc = load_scenario(f"paper_tc1_{spacing}").with_duration(args.duration)
        sc = dataclasses.replace(sc, uwb=dataclasses.replace(sc.uwb, **overrides))
        session = simulate(sc, seed=args.seed)
        t_m, r_deg, n = pure_uwb_errors(session, "robot2", "robot1", stride=args.stride)
        print(
            json.dumps(
                {
                    "spacing_m": spacing,
                    "translation_m": round(t_m, 3),
                    "paper_translation_m": t_paper,
                    "translation_ratio": round(t_m / t_paper, 3),
                    "rotation_deg": round(r_deg, 2),
                    "paper_rotation_deg": r_paper,
                    "rotation_ratio": round(r_deg / r_paper, 3),
                    "epochs": n,
                }
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
