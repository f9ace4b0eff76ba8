"""PNG figures like the paper's Fig. 5 and 6: trajectories, translation and rotation errors.

Trajectories are drawn in the world frame "assuming known robot i position" as the paper does:
robot j's estimated position is T_w_i(t) · T̂_i_j(t) with robot i's true pose. Errors are
plotted per pair against time since the start of the run. Matplotlib's Agg backend: no display.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from runtime.experiments.tables import LABELS, TableResult, pair_errors
from runtime.geometry import compose

# Methods drawn, in legend order (those a run did not produce are left out).
PLOTTED = ("odometry", "ranging", "window_30", "tight", "range_pf", "pf")
COLORS = {
    "odometry": "tab:blue",
    "ranging": "tab:orange",
    "window_30": "tab:green",
    "tight": "tab:purple",
    "range_pf": "tab:gray",
    "pf": "tab:red",
}


def _pairs(result: TableResult) -> list[tuple[str, str]]:
    pairs: set[tuple[str, str]] = set()
    for tracks in result.tracks.values():
        pairs |= set(tracks)
    return sorted(pairs)


def plot_trajectories(result: TableResult, path: str | Path) -> Path:
    """Robot j's world path per method beside the truth, one panel per pair (i, j)."""
    pairs = _pairs(result)
    fig, axes = plt.subplots(1, len(pairs), figsize=(5.5 * len(pairs), 5), squeeze=False)
    truth = result.run.truth
    for ax, (ri, rj) in zip(axes[0], pairs, strict=True):
        t_all = truth[rj].times_s
        true_j = truth[rj].poses
        ax.plot(true_j[:, 0], true_j[:, 1], "k-", lw=2, label="ground truth")
        for method in PLOTTED:
            track = result.tracks.get(method, {}).get((ri, rj))
            if track is None:
                continue
            world = compose(truth[ri].pose_at(track.t_s), track.poses)
            ax.plot(world[:, 0], world[:, 1], lw=0.8, color=COLORS[method], label=LABELS[method])
        xi = truth[ri].pose_at(t_all[:1])[0]
        ax.plot(xi[0], xi[1], "ks", ms=6, label=f"{ri} (start)")
        ax.set_title(f"{rj} seen from {ri}")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def plot_errors(result: TableResult, path: str | Path, kind: str) -> Path:
    """Translation (m) or rotation (deg) error over time per method, one panel per pair."""
    if kind not in ("translation", "rotation"):
        raise ValueError(f"kind must be 'translation' or 'rotation', got {kind!r}")
    pairs = _pairs(result)
    fig, axes = plt.subplots(len(pairs), 1, figsize=(9, 3 * len(pairs)), squeeze=False, sharex=True)
    t0 = result.run.epochs[0].t_s if result.run.epochs else 0.0
    for ax, pair in zip(axes[:, 0], pairs, strict=True):
        for method in PLOTTED:
            track = result.tracks.get(method, {}).get(pair)
            if track is None:
                continue
            t, trans, rot = pair_errors(track, result.run.truth, pair)
            y = trans if kind == "translation" else np.degrees(rot)
            ax.plot(t - t0, y, lw=0.7, color=COLORS[method], label=LABELS[method])
        ax.set_ylabel("translation error (m)" if kind == "translation" else "rotation error (°)")
        ax.set_title(f"T_{pair[0]}_{pair[1]}")
        ax.grid(True, alpha=0.3)
    axes[-1][0].set_xlabel("time (s)")
    axes[0][0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def write_figures(result: TableResult, out_dir: str | Path) -> list[Path]:
    """The three figures of one table run: ``<name>_trajectories.png``, ``_translation``,
    ``_rotation``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_trajectories(result, out / f"{result.name}_trajectories.png"),
        plot_errors(result, out / f"{result.name}_translation.png", "translation"),
        plot_errors(result, out / f"{result.name}_rotation.png", "rotation"),
    ]


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
