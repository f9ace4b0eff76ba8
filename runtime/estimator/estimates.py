"""What the estimator emits: one relative pose per epoch, robot pair and stage."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

# Stage names, in pipeline order. "odometry" is dead reckoning only, "ranging" Eq. 1,
# "window" Eq. 2 (loosely coupled), "tight" Eq. 2 with ranges in the window, "pf" Eq. 3-6,
# "range_pf" the particle filter weighted directly by ranges (the paper's reference [10]).
STAGES = ("odometry", "ranging", "window", "tight", "range_pf", "pf")


@dataclass(frozen=True, slots=True)
class PairEstimate:
    """T_i_j (pose of robot j in robot i's frame) at ``t_ns`` from one pipeline stage.

    ``covariance`` is the 3x3 covariance of (x, y, θ), row-major; ``quality`` holds the names
    of the flags raised (empty when all is well); ``degraded`` marks an estimate made without
    some expected input (e.g. a device that is unplugged).
    """

    t_ns: int
    robot_i: str
    robot_j: str
    stage: str
    x_m: float
    y_m: float
    theta_rad: float
    covariance: tuple[float, ...]
    quality: tuple[str, ...] = ()
    degraded: bool = False

    def __reduce__(self) -> tuple:
        # by constructor arguments: a frozen slots dataclass otherwise pickles through
        # Python-level state functions, 8x slower (replays send estimates between processes)
        return (
            PairEstimate,
            (self.t_ns, self.robot_i, self.robot_j, self.stage, self.x_m, self.y_m,
             self.theta_rad, self.covariance, self.quality, self.degraded),
        )  # fmt: skip

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9

    def to_json(self) -> dict:
        """The JSON-lines and UDP representation (units in the key names)."""
        return {
            "t_s": self.t_s,
            "robot_i": self.robot_i,
            "robot_j": self.robot_j,
            "stage": self.stage,
            "x_m": self.x_m,
            "y_m": self.y_m,
            "theta_rad": self.theta_rad,
            "covariance": [c if math.isfinite(c) else None for c in self.covariance],
            "quality": list(self.quality),
            "degraded": self.degraded,
        }


def mark_degraded(batch: list[PairEstimate], robots: frozenset[str]) -> list[PairEstimate]:
    """The batch with ``degraded`` set on the estimates of pairs with one of ``robots``."""
    if not robots:
        return batch
    return [
        dataclasses.replace(e, degraded=True) if e.robot_i in robots or e.robot_j in robots else e
        for e in batch
    ]
