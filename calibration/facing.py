"""The facing-dependent range bias as a prior in the static solve.

The range between node k and node l also depends on how the two antennas face each other
(``runtime.estimator.bias``):

    r_kl = d(C_i^k, T_i_j · C_j^l) + b_k + b_l + a_ij · (cos α_k + cos α_l)/2
           + β_ij · cos α_k · cos α_l + e_kl

with α_k the angle between node k's outward direction (its horizontal offset from the body
origin) and the line of sight to l. To first order a common radial offset δ of every antenna
changes the range by −δ (cos α_k + cos α_l), exactly like the a-term with a = −2δ: ranges
alone cannot separate the layout's radius from a. Two ways out:

- :func:`solve_static_with_facing`: a and β are a *prior* from other data
  (:class:`FacingPrior`, one term per robot pair); the term is evaluated at the current
  offsets and subtracted, and the solve repeated until the offsets settle (fixed point; α
  moves little with the offsets).
- :func:`solve_static_with_free_facing`: a is estimated with the layout for some robot pairs
  while the others have no facing term and fix the radius (on MURP the coplanar ground pair
  shows almost none, the pairs with the elevated agent a large one).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calibration.affine import pair_key
from calibration.solve import (
    DEFAULT_F_SCALE_M,
    DEFAULT_LOSS,
    DEFAULT_MAX_STD_M,
    CalibrationResult,
    RangeObservations,
    StaticProblem,
    solve_static_session,
)
from runtime.config import ConfigError, YamlTree, dump_yaml
from runtime.estimator.bias import FacingTerm

FloatArray = NDArray[np.float64]
SCHEMA = "relpose.facing-prior/v1"
# Stop the fixed point when no offset moves by more than this (m).
OFFSET_TOLERANCE_M = 1e-4


class FacingPriorError(ValueError):
    """A facing-prior file is malformed; the message names the file, the line and the key."""


@dataclass(frozen=True)
class FacingPrior:
    """Facing coefficients per undirected robot pair (keys from :func:`pair_key`) and a
    description of the data they were fitted on (never the data being calibrated)."""

    terms: Mapping[tuple[str, str], FacingTerm]
    source: str

    def to_yaml(self) -> str:
        """The prior as YAML (``relpose.facing-prior/v1``)."""
        return dump_yaml(
            {
                "schema": SCHEMA,
                "source": self.source,
                "model": (
                    "facing_bias_m = mean_cos_m * (cos_local + cos_peer) / 2 + product_cos_m *"
                    " cos_local * cos_peer; cos = outward direction of the node (horizontal "
                    "offset from the body origin) . line of sight to the other node"
                ),
                "pairs": [
                    {
                        "robot_local": a,
                        "robot_peer": b,
                        "mean_cos_m": round(t.mean_cos_m, 6),
                        "product_cos_m": round(t.product_cos_m, 6),
                    }
                    for (a, b), t in sorted(self.terms.items())
                ],
            }
        )


def parse_facing_prior(
    text: str, source: str = "<string>", robots: Collection[str] | None = None
) -> FacingPrior:
    """Parse and validate a facing prior; errors name the file, the line and the key. With
    ``robots`` (the fleet's), a pair naming another robot is refused: it would apply to no
    range."""
    try:
        yt = YamlTree(text, source)
        top = yt.mapping(yt.root, "", ("schema", "source", "model", "pairs"), ("schema", "pairs"))
        schema = yt.scalar(top["schema"][1], "schema")
        if schema != SCHEMA:
            raise yt.error(top["schema"][1], "schema", f"expected {SCHEMA!r}, got {schema!r}")
        terms: dict[tuple[str, str], FacingTerm] = {}
        fields = ("robot_local", "robot_peer", "mean_cos_m", "product_cos_m")
        for k, item in enumerate(yt.sequence(top["pairs"][1], "pairs")):
            where = f"pairs[{k}]"
            m = yt.mapping(item, where, fields, fields)
            a = yt.identifier(m["robot_local"][1], f"{where}.robot_local")
            b = yt.identifier(m["robot_peer"][1], f"{where}.robot_peer")
            for name, rid in (("robot_local", a), ("robot_peer", b)):
                if robots is not None and rid not in robots:
                    known = ", ".join(sorted(robots))
                    raise yt.error(
                        m[name][1], f"{where}.{name}", f"unknown robot {rid!r} (known: {known})"
                    )
            key = pair_key(a, b)
            if a == b or key in terms:
                why = "equals robot_local" if a == b else "duplicate robot pair"
                raise yt.error(m["robot_peer"][1], f"{where}.robot_peer", f"{why}: {b!r}")
            terms[key] = FacingTerm(
                yt.number(m["mean_cos_m"][1], f"{where}.mean_cos_m"),
                yt.number(m["product_cos_m"][1], f"{where}.product_cos_m"),
            )
        src = str(yt.scalar(top["source"][1], "source")) if "source" in top else ""
    except ConfigError as exc:
        raise FacingPriorError(str(exc)) from None
    return FacingPrior(terms, src)


def load_facing_prior(path: str | Path, robots: Collection[str] | None = None) -> FacingPrior:
    """Read and validate a facing-prior file (UTF-8 YAML); ``robots`` as
    :func:`parse_facing_prior`."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise FacingPriorError(f"{p}: cannot read facing prior: {exc.strerror}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise FacingPriorError(f"{p}:{line}: <file>: not UTF-8 text at byte {exc.start}") from None
    return parse_facing_prior(text, str(p), robots)


def row_facing_cosines(
    obs: RangeObservations, positions_m: Mapping[int, Sequence[float]]
) -> tuple[FloatArray, FloatArray]:
    """cos α of the local and the peer node of every row at the row's pose, as
    :func:`runtime.estimator.bias.facing_cosines` (vectorised over per-row poses).

    ``positions_m``: node id → body-frame (x, y, z offset); cos is 0 for a node at the origin.
    """
    a = np.array([positions_m[int(n)] for n in obs.local_node], dtype=float).reshape(-1, 3)
    b = np.array([positions_m[int(n)] for n in obs.peer_node], dtype=float).reshape(-1, 3)
    pose = obs.pose_local_peer
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    bx = c * b[:, 0] - s * b[:, 1]
    by = s * b[:, 0] + c * b[:, 1]
    ex = pose[:, 0] + bx - a[:, 0]
    ey = pose[:, 1] + by - a[:, 1]
    ez = obs.dz_m + b[:, 2] - a[:, 2]
    d = np.maximum(np.sqrt(ex * ex + ey * ey + ez * ez), 1e-12)
    na = np.hypot(a[:, 0], a[:, 1])
    nb = np.hypot(b[:, 0], b[:, 1])
    cos_a = np.divide(a[:, 0] * ex + a[:, 1] * ey, na * d, out=np.zeros_like(d), where=na > 1e-9)
    cos_b = np.divide(-(bx * ex + by * ey), nb * d, out=np.zeros_like(d), where=nb > 1e-9)
    return cos_a, cos_b


def facing_bias(
    obs: RangeObservations,
    positions_m: Mapping[int, Sequence[float]],
    prior: FacingPrior,
    robot_of_node: Mapping[int, str],
) -> FloatArray:
    """The prior's facing bias (m) of every row; zero for pairs the prior does not cover."""
    ca, cb = row_facing_cosines(obs, positions_m)
    out = np.zeros(obs.size)
    keys = [
        pair_key(robot_of_node[int(k)], robot_of_node[int(m)])
        for k, m in zip(obs.local_node, obs.peer_node, strict=True)
    ]
    for key, term in prior.terms.items():
        rows = np.array([k == key for k in keys], dtype=bool)
        if rows.any():
            out[rows] = term(ca[rows], cb[rows])
    return out


def solve_static_with_facing(
    obs: RangeObservations,
    problem: StaticProblem,
    prior: FacingPrior,
    robot_of_node: Mapping[int, str],
    *,
    loss: str = DEFAULT_LOSS,
    f_scale_m: float = DEFAULT_F_SCALE_M,
    max_std_m: float | None = DEFAULT_MAX_STD_M,
    max_iterations: int = 10,
) -> tuple[CalibrationResult, int]:
    """:func:`calibration.solve.solve_static_session` with the prior's facing term in the
    range model (module docstring): solve, evaluate the term at the new offsets, subtract it
    from the measured ranges, re-solve warm-started; until no offset moves by more than
    0.1 mm. Returns the last solve and the number of solves."""
    kw = {"loss": loss, "f_scale_m": f_scale_m, "max_std_m": max_std_m}
    nodes = list(problem.nodes)
    obs = obs.between(nodes)

    def resolve(
        pos: Mapping[int, Sequence[float]], start: Mapping[int, Sequence[float]]
    ) -> CalibrationResult:
        corrected = obs.range_m - facing_bias(obs, pos, prior, robot_of_node)
        problem_k = dataclasses.replace(problem, initial_xy_m=start)
        return solve_static_session(dataclasses.replace(obs, range_m=corrected), problem_k, **kw)

    return _fixed_point(solve_static_session(obs, problem, **kw), problem, resolve, max_iterations)


def _fixed_point(
    result: CalibrationResult,
    problem: StaticProblem,
    resolve: Callable[
        [Mapping[int, Sequence[float]], Mapping[int, Sequence[float]]], CalibrationResult
    ],
    max_iterations: int,
) -> tuple[CalibrationResult, int]:
    """Repeat ``resolve(node positions (x, y, z), start offsets per slot)`` from the previous
    solve's offsets until no offset moves by :data:`OFFSET_TOLERANCE_M` (the facing cosines
    move little with the offsets); returns the last solve and the number of solves, the
    first included."""
    solves = 1
    z = problem.z_offset_m
    while solves < max_iterations:
        pos = {n: (x, y, float(z.get(n, 0.0))) for n, (x, y) in result.offsets_xy_m.items()}
        start = {problem.slot(n): xy for n, xy in result.offsets_xy_m.items()}
        new = resolve(pos, start)
        solves += 1
        moved = max(
            float(np.hypot(*np.subtract(new.offsets_xy_m[n], result.offsets_xy_m[n])))
            for n in new.offsets_xy_m
        )
        result = new
        if moved < OFFSET_TOLERANCE_M:
            break
    return result, solves


def facing_term_name(pair: tuple[str, str]) -> str:
    """Name of the estimated facing coefficient of a robot pair (``facing[1-2]``)."""
    return f"facing[{pair[0]}-{pair[1]}]"


def solve_static_with_free_facing(
    obs: RangeObservations,
    problem: StaticProblem,
    pairs: Sequence[tuple[str, str]],
    robot_of_node: Mapping[int, str],
    *,
    loss: str = DEFAULT_LOSS,
    f_scale_m: float = DEFAULT_F_SCALE_M,
    max_std_m: float | None = DEFAULT_MAX_STD_M,
    max_iterations: int = 10,
) -> tuple[CalibrationResult, FacingPrior, int]:
    """:func:`calibration.solve.solve_static_session` with a facing coefficient a_ij per
    listed robot pair, estimated with the layout: r_kl += a_ij·(cos α_k + cos α_l)/2.

    A common radial offset of the antennas changes the ranges like the a-term (module
    docstring), so the robot pairs *not* listed, whose ranges carry no facing term (MURP: the
    coplanar ground pair), fix the radius; the listed pairs then give their coefficients.
    With every pair listed the solve raises :class:`IdentifiabilityError`. The cosines are
    evaluated at the offsets of the previous solve (the first solve has no facing term) and
    the solve repeated warm-started until no offset moves by 0.1 mm. Returns the last solve,
    the coefficients as a :class:`FacingPrior` (product term 0) and the number of solves.
    """
    kw = {"loss": loss, "f_scale_m": f_scale_m, "max_std_m": max_std_m}
    nodes = list(problem.nodes)
    obs = obs.between(nodes)
    keys = [
        pair_key(robot_of_node[int(k)], robot_of_node[int(m)])
        for k, m in zip(obs.local_node, obs.peer_node, strict=True)
    ]
    wanted = [pair_key(*p) for p in pairs]
    rows = {p: np.array([k == p for k in keys], dtype=bool) for p in wanted}
    empty = [p for p, r in rows.items() if not r.any()]
    if empty:
        names = ", ".join(f"{a}-{b}" for a, b in empty)
        raise ValueError(f"facing terms for robot pairs without ranges in the session: {names}")

    def resolve(
        pos: Mapping[int, Sequence[float]], start: Mapping[int, Sequence[float]]
    ) -> CalibrationResult:
        ca, cb = row_facing_cosines(obs, pos)
        mean_cos = 0.5 * (ca + cb)
        terms = {facing_term_name(p): np.where(r, mean_cos, 0.0) for p, r in rows.items()}
        problem_k = dataclasses.replace(problem, initial_xy_m=start)
        return solve_static_session(obs, problem_k, terms=terms, **kw)

    first = solve_static_session(obs, problem, **kw)  # the cosines need a layout first
    result, solves = _fixed_point(first, problem, resolve, max(max_iterations, 2))
    prior = FacingPrior(
        {p: FacingTerm(result.terms_m[facing_term_name(p)], 0.0) for p in wanted},
        "estimated with the layout (free facing terms)",
    )
    return result, prior, solves
