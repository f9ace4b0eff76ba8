"""Accuracy of relative-pose estimates against ground truth (``relpose eval``).

Truth is a world pose track per robot; the true T_i_j at an estimate's time is
``between(T_w_i(t), T_w_j(t))`` with the tracks interpolated linearly (θ on the circle).
Errors: translation ‖t̂ − t‖ in metres and rotation |wrap(θ̂ − θ)| in degrees, summarized as
mean ± std (the paper's tables) and RMSE.
"""

from __future__ import annotations

import csv
import functools
import io
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.geometry import between, wrap_angle

# A gap in a truth track longer than this many times its median spacing (a motion-capture
# dropout, whose NaN samples are left out) is not interpolated across: no truth there.
MAX_GAP_SPACINGS = 3.0


@dataclass(frozen=True)
class TruthTrack:
    """World poses of one robot: ``times_s`` (N,) increasing, ``poses`` (N, 3)."""

    times_s: np.ndarray
    poses: np.ndarray

    @functools.cached_property
    def max_gap_s(self) -> float:
        """The longest gap interpolated across: ``MAX_GAP_SPACINGS`` median spacings
        (duplicate samples left out of the median)."""
        step = np.diff(self.times_s)
        step = step[step > 0] if (step > 0).any() else step
        return MAX_GAP_SPACINGS * float(np.median(step)) if step.size else math.inf

    def pose_at(self, t_s: np.ndarray) -> np.ndarray:
        """Interpolated poses at ``t_s``; NaN outside the track's time span and inside a gap
        of more than ``MAX_GAP_SPACINGS`` median sample spacings (made-up truth otherwise)."""
        t = np.asarray(t_s, dtype=float)
        out = np.full((t.size, 3), np.nan)
        inside = (t >= self.times_s[0]) & (t <= self.times_s[-1])
        if self.times_s.size > 2:
            hi = np.clip(np.searchsorted(self.times_s, t, side="left"), 1, self.times_s.size - 1)
            gap = self.times_s[hi] - self.times_s[hi - 1]
            exact = (self.times_s[hi] == t) | (self.times_s[hi - 1] == t)  # on a sample
            inside &= exact | (gap <= self.max_gap_s)
        if not inside.any():
            return out
        ti = t[inside]
        out[inside, 0] = np.interp(ti, self.times_s, self.poses[:, 0])
        out[inside, 1] = np.interp(ti, self.times_s, self.poses[:, 1])
        unwrapped = np.unwrap(self.poses[:, 2])
        out[inside, 2] = wrap_angle(np.interp(ti, self.times_s, unwrapped))
        return out


@dataclass(frozen=True)
class ErrorStats:
    """Error summary of one set of estimates."""

    n: int
    trans_mean_m: float
    trans_std_m: float
    trans_rmse_m: float
    rot_mean_deg: float
    rot_std_deg: float
    rot_rmse_deg: float

    @classmethod
    def from_errors(cls, trans_m: np.ndarray, rot_rad: np.ndarray) -> ErrorStats:
        rot = np.degrees(np.asarray(rot_rad, dtype=float))
        tr = np.asarray(trans_m, dtype=float)
        if tr.size == 0:
            return cls(0, *(float("nan"),) * 6)
        return cls(
            int(tr.size),
            float(tr.mean()),
            float(tr.std()),
            float(np.sqrt(np.mean(tr**2))),
            float(rot.mean()),
            float(rot.std()),
            float(np.sqrt(np.mean(rot**2))),
        )


@dataclass(frozen=True)
class EstimateRows:
    """Estimates loaded from the replay CSV."""

    t_s: np.ndarray
    robot_i: np.ndarray
    robot_j: np.ndarray
    poses: np.ndarray
    stage: np.ndarray


def load_estimates_csv(path: str | Path) -> EstimateRows:
    """Read ``t,robot_i,robot_j,x,y,theta[,...,stage]`` (stage defaults to ``final``).

    Raises ValueError naming the file and line on a missing column, a value that is not a
    number or a non-finite time or pose (NaN, inf), and the byte offset of non-UTF-8 bytes.
    """
    path = Path(path)
    data = path.read_bytes()
    try:
        text = data.decode("utf-8-sig")  # a byte-order mark (spreadsheet exports) is no column
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ValueError(f"{path}: line {line}: not UTF-8 text at byte {exc.start}") from None
    with io.StringIO(text, newline="") as f:
        reader = csv.DictReader(f)
        missing = {"t", "robot_i", "robot_j", "x", "y", "theta"} - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: line 1: missing columns {sorted(missing)}")
        t, ri, rj, poses, stage = [], [], [], [], []
        rows = iter(reader)
        while True:
            try:
                row = next(rows)
            except StopIteration:
                break
            except csv.Error as exc:  # a stray quote: a field running to the size limit
                raise ValueError(f"{path}: line {reader.line_num}: {exc}") from None
            line = reader.line_num  # the physical line: blank lines and quoted newlines count
            if None in row:  # more fields than the header names: the columns have shifted
                width = len(reader.fieldnames or [])
                n = width + len(row[None])
                raise ValueError(f"{path}: line {line}: {n} fields, the header has {width}")
            empty = [k for k in ("t", "robot_i", "robot_j", "x", "y", "theta") if not row[k]]
            if empty:
                raise ValueError(f"{path}: line {line}: no value for {', '.join(empty)}")
            values = {}
            for k in ("t", "x", "y", "theta"):
                try:
                    values[k] = float(row[k])
                except (TypeError, ValueError):
                    raise ValueError(
                        f"{path}: line {line}: column {k!r}: not a number: {row[k]!r}"
                    ) from None
            bad = [f"{k}={v}" for k, v in values.items() if not math.isfinite(v)]
            if bad:
                raise ValueError(f"{path}: line {line}: non-finite {', '.join(bad)}")
            t.append(values["t"])
            poses.append((values["x"], values["y"], values["theta"]))
            ri.append(row["robot_i"])
            rj.append(row["robot_j"])
            stage.append(row.get("stage") or "final")
    return EstimateRows(
        np.array(t, dtype=float),
        np.array(ri, dtype=object),
        np.array(rj, dtype=object),
        np.array(poses, dtype=float).reshape(-1, 3),
        np.array(stage, dtype=object),
    )


def relative_pose_errors(est: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and absolute rotation (rad) errors of T̂_i_j against T_i_j, row-wise."""
    trans = np.linalg.norm(est[:, :2] - truth[:, :2], axis=1)
    rot = np.abs(wrap_angle(est[:, 2] - truth[:, 2]))
    return trans, rot


def evaluate(
    rows: EstimateRows,
    truth: Mapping[str, TruthTrack],
    unscored: Counter[str] | None = None,
) -> dict[tuple[str, str, str], ErrorStats]:
    """Error statistics per (stage, robot_i, robot_j), plus (stage, "all", "all").

    ``unscored`` counts, per stage, the rows of robots with truth that fall outside either
    robot's truth span (they are left out of the statistics)."""
    groups: dict[tuple[str, str, str], list[int]] = defaultdict(list)
    for k in range(rows.t_s.size):
        groups[(rows.stage[k], rows.robot_i[k], rows.robot_j[k])].append(k)
    per_stage: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    out: dict[tuple[str, str, str], ErrorStats] = {}
    for (stage, ri, rj), idx in sorted(groups.items()):
        if ri not in truth or rj not in truth:
            continue
        t = rows.t_s[idx]
        true_rel = between(truth[ri].pose_at(t), truth[rj].pose_at(t))
        ok = np.all(np.isfinite(true_rel), axis=1)
        if unscored is not None and not ok.all():
            unscored[stage] += int((~ok).sum())
        trans, rot = relative_pose_errors(rows.poses[idx][ok], true_rel[ok])
        out[(stage, ri, rj)] = ErrorStats.from_errors(trans, rot)
        per_stage[stage].append((trans, rot))
    for stage, parts in per_stage.items():
        trans = np.concatenate([p[0] for p in parts])
        rot = np.concatenate([p[1] for p in parts])
        out[(stage, "all", "all")] = ErrorStats.from_errors(trans, rot)
    return out


def robots_without_truth(rows: EstimateRows, truth: Mapping[str, TruthTrack]) -> Counter[str]:
    """Robot ids of the estimates that have no truth track, with their number of rows
    (:func:`evaluate` cannot score those rows)."""
    absent: Counter[str] = Counter()
    for ri, rj in zip(rows.robot_i, rows.robot_j, strict=True):
        for rid in {ri, rj}:
            if rid not in truth:
                absent[rid] += 1
    return absent


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def truth_from_messages(
    messages: Iterable[tuple[str, int, dict]], skipped: Counter[str] | None = None
) -> dict[str, TruthTrack]:
    """Build truth tracks from ``/truth/<robot>`` JSON messages (x, y, theta).

    A sample with a non-finite value (a motion-capture dropout written as NaN) is left out
    and counted per topic in ``skipped``; one that is not numbers x, y, theta raises
    ValueError naming its topic and time."""
    acc: dict[str, list[tuple[float, float, float, float]]] = defaultdict(list)
    for topic, time_ns, obj in messages:
        robot = topic.rsplit("/", 1)[-1]
        try:
            if not all(_is_number(obj[k]) for k in ("x", "y", "theta")):  # "1.0", True: no
                raise TypeError
            pose = tuple(float(obj[k]) for k in ("x", "y", "theta"))
        except (KeyError, TypeError, ValueError, OverflowError):
            raise ValueError(
                f"{topic} at log time {time_ns} ns: expected numbers x, y, theta, "
                f"got {str(obj)[:200]}"
            ) from None
        if not all(math.isfinite(v) for v in pose):
            if skipped is not None:
                skipped[topic] += 1
            continue
        acc[robot].append((time_ns * 1e-9, *pose))
    tracks = {}
    for robot, samples in acc.items():
        a = np.array(sorted(samples), dtype=float)
        tracks[robot] = TruthTrack(a[:, 0], a[:, 1:4])
    return tracks


def format_table(stats: Mapping[tuple[str, str, str], ErrorStats]) -> str:
    """A Markdown table: mean ± std and RMSE per stage and pair."""
    lines = [
        "| stage | pair | n | trans. error (m) | trans. RMSE (m) | rot. error (°) "
        "| rot. RMSE (°) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (stage, ri, rj), s in stats.items():
        pair = "all" if ri == "all" else f"T_{ri}_{rj}"
        lines.append(
            f"| {stage} | {pair} | {s.n} | {s.trans_mean_m:.3f} ± {s.trans_std_m:.3f} | "
            f"{s.trans_rmse_m:.3f} | {s.rot_mean_deg:.2f} ± {s.rot_std_deg:.2f} | "
            f"{s.rot_rmse_deg:.2f} |"
        )
    return "\n".join(lines)
