"""MURP (Fishberg et al., RA-L 2024) trials as arrays: poses, window-mean ranges, odometry.

Layout of a trial folder (see ``shared/data/murp/README.md``): ``DIR/NN/NN_base-A_targ-B_win-1_
step-1.csv`` for every ordered pair of agents A != B, one row per 1-second window. Column
``i_j`` is the window-mean range from base antenna i to target antenna j, ``i_j_t`` the true
range from motion capture. World poses are ``A_x, A_y, A_z, A_yaw`` (metres, degrees); the
precomputed relative pose columns are not used (they drift in moving trials).

Node ids are ``6*(agent-1) + (antenna-1)``. The loader is pure: it reads the CSV files and
returns numpy arrays. :func:`write_trial_recording` (the ``relpose dataset murp`` command) then
turns a trial into a relpose recording and fleet config through the drivers' encoders.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.files import CalibrationError, apply_calibration, load_calibration
from drivers.linktrack import encode_node_frame2
from drivers.recording import RecordingWriter
from drivers.serial_odometry import encode_pose_sentence
from runtime.config import DeviceConfig, FleetConfig, NodeConfig, RobotConfig
from runtime.geometry import between, compose, wrap_angle

FloatArray = NDArray[np.float64]

AGENTS: tuple[int, ...] = (1, 2, 3)
ANTENNAS_PER_AGENT = 6

# The correlated range-error model of Eq. 1 measured on MURP's own trials 08-12 (not 13-15):
# `relpose calibrate error-model --murp ../shared/data/murp --trials 8,9,10,11,12`.
MURP_RANGE_ERROR_MODEL = {"correlated_fraction": 0.37, "correlation_length_m": 0.64}

# Body-frame antenna offsets (x, y) in metres of the MURP README ("Antenna layout"), identical
# on every agent, z offset 0 relative to the body origin whose height is the agent's A_z.
README_LAYOUT_XY_M: FloatArray = np.array(
    [
        [0.284, 0.160],
        [0.006, 0.320],
        [-0.271, 0.160],
        [-0.271, -0.160],
        [0.006, -0.320],
        [0.284, -0.160],
    ]
)

# Odometry noise model of the README ("Odometry (synthesized; the dataset has none)").
ODOM_SCALE_SIGMA = 0.02
ODOM_SIGMA_T_BASE_M = 0.02
ODOM_SIGMA_T_REL = 0.05
ODOM_SIGMA_THETA_BASE_RAD = 0.005
ODOM_SIGMA_THETA_REL = 0.05
# The same model as the pipeline's odometry noise (1 s windows: the base σ is per √s); the
# constant scale error adds to the motion-proportional translation noise in quadrature.
MURP_ODOMETRY_NOISE = {
    "odometry_sigma_per_sqrt_s": [
        ODOM_SIGMA_T_BASE_M,
        ODOM_SIGMA_T_BASE_M,
        ODOM_SIGMA_THETA_BASE_RAD,
    ],
    "odometry_sigma_per_motion": [
        math.hypot(ODOM_SIGMA_T_REL, ODOM_SCALE_SIGMA),
        ODOM_SIGMA_THETA_REL,
    ],
}


class MurpFormatError(ValueError):
    """A MURP CSV file is missing, lacks a column, or holds a value that is not a number."""


def node_id(agent: int, antenna: int) -> int:
    """Node id of 1-based ``antenna`` on 1-based ``agent``: ``6*(agent-1) + (antenna-1)``."""
    return ANTENNAS_PER_AGENT * (agent - 1) + (antenna - 1)


def trial_file(directory: str | Path, trial: int, base: int, target: int) -> Path:
    """Path of the CSV of one ordered agent pair of a trial."""
    name = f"{trial:02d}_base-{base}_targ-{target}_win-1_step-1.csv"
    return Path(directory) / f"{trial:02d}" / name


@dataclass(frozen=True)
class MurpTrial:
    """One MURP trial as arrays over N windows.

    ``poses_w[a-1]`` (N, 3) is agent a's world pose (x, y, yaw in radians) per window,
    ``heights_m[a-1]`` (N,) its body-origin height. ``range_m[(A, B)]`` (N, 6, 6) holds the
    window-mean ranges from base antenna i (axis 1) to target antenna j (axis 2), NaN where the
    file has no value; ``range_std_m`` and ``true_range_m`` likewise.
    """

    trial: int
    t_s: FloatArray
    poses_w: FloatArray
    heights_m: FloatArray
    range_m: dict[tuple[int, int], FloatArray]
    range_std_m: dict[tuple[int, int], FloatArray]
    true_range_m: dict[tuple[int, int], FloatArray]

    @property
    def n_windows(self) -> int:
        """Number of 1-second windows."""
        return int(self.t_s.size)

    def truth(self, base: int, target: int) -> FloatArray:
        """Ground truth T_A_B = T_A^-1 · T_B per window, shape (N, 3)."""
        return between(self.poses_w[base - 1], self.poses_w[target - 1])

    def directed_ranges(
        self, base: int, target: int, *, true: bool = False
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]:
        """Flattened directed ranges of one ordered pair: (local node ids (36,), peer node
        ids (36,), ranges (N, 36)) with local = base agent's antenna."""
        table = (self.true_range_m if true else self.range_m)[(base, target)]
        i, j = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
        local = ANTENNAS_PER_AGENT * (base - 1) + i.ravel()
        peer = ANTENNAS_PER_AGENT * (target - 1) + j.ravel()
        return local, peer, table.reshape(table.shape[0], -1)


def _read_csv(path: Path) -> tuple[list[str], FloatArray, list[int]]:
    """Header, values (empty fields NaN) and each row's line number."""
    if not path.is_file():
        raise MurpFormatError(f"{path}: missing MURP file")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise MurpFormatError(f"{path}:{line}: byte {exc.start}: not UTF-8") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        raise MurpFormatError(f"{path}:1: empty file, expected a CSV header") from None
    rows: list[list[float]] = []
    lines: list[int] = []
    for row in reader:
        line_no = reader.line_num  # where the record ends (a quoted field may span lines)
        if not row:
            continue
        if len(row) != len(header):
            raise MurpFormatError(
                f"{path}:{line_no}: {len(row)} fields, the header has {len(header)}"
            )
        values = []
        for name, field in zip(header, row, strict=True):
            try:
                values.append(float(field) if field.strip() else math.nan)
            except ValueError:
                raise MurpFormatError(
                    f"{path}:{line_no}: column {name!r}: not a number: {field!r}"
                ) from None
        rows.append(values)
        lines.append(line_no)
    if not rows:
        raise MurpFormatError(f"{path}: no data rows")
    return header, np.asarray(rows, dtype=float), lines


def _finite_column(
    path: Path, header: list[str], data: FloatArray, lines: list[int], name: str
) -> FloatArray:
    """A column that must hold a number on every row (times and poses)."""
    col = _column(path, header, data, name)
    bad = np.flatnonzero(~np.isfinite(col))
    if bad.size:
        k = int(bad[0])
        raise MurpFormatError(f"{path}:{lines[k]}: column {name!r}: {col[k]} is not finite")
    return col


def _column(path: Path, header: list[str], data: FloatArray, name: str) -> FloatArray:
    try:
        return data[:, header.index(name)]
    except ValueError:
        raise MurpFormatError(f"{path}:1: missing column {name!r}") from None


def _range_table(path: Path, header: list[str], data: FloatArray, suffix: str) -> FloatArray:
    out = np.empty((data.shape[0], 6, 6))
    for i in range(6):
        for j in range(6):
            out[:, i, j] = _column(path, header, data, f"{i + 1}_{j + 1}{suffix}")
    return out


# NodeFrame2 carries a range as int24 millimetres.
MAX_ENCODABLE_RANGE_M = 8388.607


def _check_encodable(path: Path, lines: list[int], ranges: FloatArray) -> None:
    """Ranges the NodeFrame2 of the recording can carry (|r| ≤ 8388.607 m, NaN: missing)."""
    bad = np.argwhere(np.abs(ranges) > MAX_ENCODABLE_RANGE_M)
    if bad.size:
        k, i, j = (int(v) for v in bad[0])
        raise MurpFormatError(
            f"{path}:{lines[k]}: column '{i + 1}_{j + 1}': {ranges[k, i, j]} m is beyond the "
            f"{MAX_ENCODABLE_RANGE_M} m a LinkTrack frame can carry"
        )


def load_trial(directory: str | Path, trial: int) -> MurpTrial:
    """Load trial ``trial`` from ``directory`` (which holds the ``NN/`` folders).

    Agent poses are taken from the files where the agent is the base; every file of the trial
    must share the same window times. Raises :class:`MurpFormatError` naming file, line and
    column on bad input.
    """
    t_s: FloatArray | None = None
    t_source: Path | None = None
    poses: dict[int, FloatArray] = {}
    heights: dict[int, FloatArray] = {}
    rng_m: dict[tuple[int, int], FloatArray] = {}
    std_m: dict[tuple[int, int], FloatArray] = {}
    true_m: dict[tuple[int, int], FloatArray] = {}
    for base in AGENTS:
        for target in AGENTS:
            if base == target:
                continue
            path = trial_file(directory, trial, base, target)
            header, data, lines = _read_csv(path)
            t = _finite_column(path, header, data, lines, "t")
            if t_s is None:
                t_s, t_source = t, path
            elif t.shape != t_s.shape or not np.allclose(t, t_s):
                n = min(t.size, t_s.size)
                differ = np.flatnonzero(~np.isclose(t[:n], t_s[:n]))
                where = f"{path}:{lines[int(differ[0])]}" if differ.size else str(path)
                raise MurpFormatError(
                    f"{where}: window times differ from {t_source} "
                    f"({t.size} rows against {t_s.size})"
                )
            if np.any(np.diff(t) <= 0):
                k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
                raise MurpFormatError(f"{path}:{lines[k]}: column 't' is not strictly increasing")
            if t[0] < 0:  # a recording's times are ≥ 0 (MCAP's log time)
                raise MurpFormatError(f"{path}:{lines[0]}: column 't': {t[0]} is negative")
            if base not in poses:
                x = _finite_column(path, header, data, lines, "A_x")
                y = _finite_column(path, header, data, lines, "A_y")
                yaw = np.radians(_finite_column(path, header, data, lines, "A_yaw"))
                poses[base] = np.stack([x, y, wrap_angle(yaw)], axis=-1)
                heights[base] = _finite_column(path, header, data, lines, "A_z")
            rng_m[(base, target)] = _range_table(path, header, data, "")
            _check_encodable(path, lines, rng_m[(base, target)])
            std_m[(base, target)] = _range_table(path, header, data, "_std")
            true_m[(base, target)] = _range_table(path, header, data, "_t")
    assert t_s is not None
    return MurpTrial(
        trial=trial,
        t_s=t_s,
        poses_w=np.stack([poses[a] for a in AGENTS]),
        heights_m=np.stack([heights[a] for a in AGENTS]),
        range_m=rng_m,
        range_std_m=std_m,
        true_range_m=true_m,
    )


def true_increments(poses_w: ArrayLike) -> FloatArray:
    """u_k = T_{k-1}^-1 · T_k, k = 1..N-1, in the body frame of epoch k-1 (dθ wrapped)."""
    poses = np.asarray(poses_w, dtype=float)
    return between(poses[:-1], poses[1:])


def odometry_sigmas(increments: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """σ_t = 0.02 m + 0.05·|(dx, dy)| and σ_θ = 0.005 rad + 0.05·|dθ| of the MURP README."""
    u = np.asarray(increments, dtype=float)
    sigma_t = ODOM_SIGMA_T_BASE_M + ODOM_SIGMA_T_REL * np.hypot(u[..., 0], u[..., 1])
    sigma_theta = ODOM_SIGMA_THETA_BASE_RAD + ODOM_SIGMA_THETA_REL * np.abs(u[..., 2])
    return sigma_t, sigma_theta


def synthesize_odometry(poses_w: ArrayLike, trial: int, agent: int) -> FloatArray:
    """Reported odometry increments (N-1, 3) by the MURP README's fixed model.

    ``rng = default_rng(1000*trial + agent)``; draws s, then e (N-1, 2), then f (N-1,);
    λ = 1 + 0.02·s; (dx', dy') = λ·(dx, dy) + σ_t·e_k; dθ' = wrap(dθ + σ_θ·f_k), with σ_t and
    σ_θ evaluated at the true increment.
    """
    u = true_increments(poses_w)
    n = u.shape[0]
    rng = np.random.default_rng(1000 * trial + agent)
    s = rng.standard_normal()
    e = rng.standard_normal((n, 2))
    f = rng.standard_normal(n)
    scale = 1.0 + ODOM_SCALE_SIGMA * s
    sigma_t, sigma_theta = odometry_sigmas(u)
    out = np.empty_like(u)
    out[:, :2] = scale * u[:, :2] + sigma_t[:, None] * e
    out[:, 2] = wrap_angle(u[:, 2] + sigma_theta * f)
    return out


def integrate_increments(start_pose: ArrayLike, increments: ArrayLike) -> FloatArray:
    """Odometry-frame poses (N, 3) from a start pose and N-1 body-frame increments."""
    inc = np.asarray(increments, dtype=float)
    poses = np.empty((inc.shape[0] + 1, 3))
    poses[0] = np.asarray(start_pose, dtype=float)
    for k in range(inc.shape[0]):
        poses[k + 1] = compose(poses[k], inc[k])
    return poses


# MURP has no RSSI; frames carry this level (dB) for both fp_rssi and rx_rssi.
NO_RSSI_DB = 0.0
# The odometry board's gap limit: MURP windows are 1 s apart, so allow more than that.
ODOMETRY_MAX_GAP_S = 2.5


def uwb_device_name(agent: int, node: int) -> str:
    """Device name of one node's port in a MURP recording."""
    return f"{agent}-uwb{node}"


def odometry_device_name(agent: int) -> str:
    """Device name of one agent's odometry port in a MURP recording."""
    return f"{agent}-odom"


def fleet_config(trial: MurpTrial, device_dir: str | Path) -> FleetConfig:
    """Fleet config of a MURP trial: robots "1", "2", "3" with six nodes each at the README
    layout (z offset 0, body height = the agent's median motion-capture height), one LinkTrack
    device per node and one serial-odometry (pose sentence) device per robot."""
    device_dir = Path(device_dir)
    robots: dict[str, RobotConfig] = {}
    devices: list[DeviceConfig] = []
    for a in AGENTS:
        nodes = tuple(
            NodeConfig(node_id(a, k + 1), (float(x), float(y), 0.0))
            for k, (x, y) in enumerate(README_LAYOUT_XY_M)
        )
        robots[str(a)] = RobotConfig(str(a), float(np.median(trial.heights_m[a - 1])), nodes)
        for n in nodes:
            name = uwb_device_name(a, n.id)
            devices.append(
                DeviceConfig(name, "linktrack", str(device_dir / name), 921600, str(a), {}, n.id)
            )
        name = odometry_device_name(a)
        devices.append(
            DeviceConfig(
                name,
                "serial-odometry",
                str(device_dir / name),
                115200,
                str(a),
                {"source": "pose", "max_gap_s": ODOMETRY_MAX_GAP_S},
            )
        )
    return FleetConfig(
        robots=robots,
        devices=tuple(devices),
        estimator={
            "epoch_period_s": 1.0,
            "ranging": dict(MURP_RANGE_ERROR_MODEL),
            **MURP_ODOMETRY_NOISE,
        },
        outputs={},
        recording={},
    )


def node_frames(trial: MurpTrial, k: int) -> dict[int, bytes]:
    """One NodeFrame2 per node for window k: each node reports its window-mean ranges to the
    other agents' nodes (NaN ranges left out); device times are ms from trial start."""
    t_ms = round(float(trial.t_s[k]) * 1000.0)
    out: dict[int, bytes] = {}
    for a in AGENTS:
        for i in range(ANTENNAS_PER_AGENT):
            peers = []
            for b in AGENTS:
                if b == a:
                    continue
                row = trial.range_m[(a, b)][k, i]
                for j in range(ANTENNAS_PER_AGENT):
                    if np.isfinite(row[j]) and row[j] >= 0.0:
                        peers.append((node_id(b, j + 1), float(row[j]), NO_RSSI_DB, NO_RSSI_DB))
            out[node_id(a, i + 1)] = encode_node_frame2(
                node_id(a, i + 1), peers, local_time_ms=t_ms, system_time_ms=t_ms
            )
    return out


def with_calibration(
    config: FleetConfig, calibration_dir: str | Path, out_dir: Path
) -> FleetConfig:
    """The config with every robot referencing ``calibration/<robot>.yaml`` under ``out_dir``,
    copied there from ``calibration_dir`` (``relpose calibrate murp`` or ``calibrate solve``
    output) after checking that each file is for that robot and its node ids.

    Raises :class:`calibration.files.CalibrationError` naming the file that is missing, is
    malformed or belongs to other hardware.
    """
    source = Path(calibration_dir)
    target = out_dir / "calibration"
    checked = []
    for rid, robot in config.robots.items():  # every file checked before anything is written
        path = source / f"{rid}.yaml"
        cal = load_calibration(path)  # raises, naming the file
        try:
            apply_calibration(robot, cal)
        except CalibrationError as exc:  # located at the key at fault, as in a fleet config
            key = "robot_id" if cal.robot_id != rid else "nodes"
            line = cal.key_lines.get(key)
            raise CalibrationError(
                f"{path}:{line}: {key}: {exc}" if line else f"{path}: {exc}"
            ) from None
        checked.append((rid, robot, path))
    robots = {}
    for rid, robot, path in checked:
        target.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target / path.name)
        robots[rid] = dataclasses.replace(robot, calibration=Path("calibration") / path.name)
    return dataclasses.replace(config, robots=robots)


def write_trial_recording(
    trial: MurpTrial,
    out_dir: str | Path,
    device_dir: str | Path | None = None,
    calibration_dir: str | Path | None = None,
) -> tuple[Path, Path]:
    """Write ``out_dir/recording.mcap`` and ``out_dir/fleet.yaml`` for a MURP trial.

    Per window t (host_time_ns = t·1e9, seconds from trial start): one NodeFrame2 per node,
    one ``$ODPOS`` pose sentence per agent with the odometry synthesized by the README model
    (:func:`synthesize_odometry`, integrated from the origin), and ground truth on
    ``/truth/<agent>`` ({"x", "y", "theta", "z"}, world frame). Returns both paths.

    With ``calibration_dir`` the fleet config (in ``fleet.yaml`` and embedded in the
    recording) references copies of its ``<robot>.yaml`` files in ``out_dir/calibration/``,
    relative to the folder, so replays apply the calibrated offsets and range biases.
    """
    out_dir = Path(out_dir)
    device_dir = Path(device_dir) if device_dir is not None else (out_dir / "dev").absolute()
    config = fleet_config(trial, device_dir)
    if calibration_dir is not None:  # checked before the folder is made
        config = with_calibration(config, calibration_dir, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    header = f"# relpose fleet config written by `relpose dataset murp`, trial {trial.trial:02d}\n"
    if calibration_dir is not None:
        header += "# node offsets: the README layout, replaced by each robot's calibration file\n"
    text = header + config.to_yaml()
    fleet_path = out_dir / "fleet.yaml"
    odometry = {
        a: integrate_increments(
            np.zeros(3), synthesize_odometry(trial.poses_w[a - 1], trial.trial, a)
        )
        for a in AGENTS
    }
    rec_path = out_dir / "recording.mcap"
    # written under a temporary name and renamed when complete: a failed conversion leaves
    # the previous recording (and fleet.yaml) as they were, not a short one that scores
    part = out_dir / ".recording.part.mcap"
    metadata = {
        "generator": "relpose dataset murp",
        "dataset": "MURP",
        "trial": f"{trial.trial:02d}",
    }
    try:
        _write_recording(part, text, metadata, config, trial, odometry)
    except BaseException:  # a full disk, an interrupt: no half-written file left behind
        part.unlink(missing_ok=True)
        raise
    os.replace(part, rec_path)
    fleet_tmp = out_dir / ".fleet.yaml.part"
    fleet_tmp.write_text(text, encoding="utf-8")
    os.replace(fleet_tmp, fleet_path)
    return rec_path, fleet_path


def _write_recording(
    part: Path,
    text: str,
    metadata: dict[str, str],
    config: FleetConfig,
    trial: MurpTrial,
    odometry: dict[int, FloatArray],
) -> None:
    """The trial's recording (truth, odometry sentences, one NodeFrame2 per node per window)."""
    with RecordingWriter(
        part,
        metadata=metadata,
        config_yaml=text,
        flush_interval_s=math.inf,
        attachment_time_ns=0,
    ) as writer:
        for dev in config.devices:
            writer.add_device(
                dev.name,
                driver=dev.driver,
                robot=dev.robot,
                port=dev.url,
                baudrate=dev.baudrate,
                options=dev.options,
            )
        for k in range(trial.n_windows):
            t_ns = round(float(trial.t_s[k]) * 1e9)
            for a in AGENTS:
                x, y, th = trial.poses_w[a - 1, k].tolist()
                z = float(trial.heights_m[a - 1, k])
                writer.write_json(f"/truth/{a}", t_ns, {"x": x, "y": y, "theta": th, "z": z})
            for a in AGENTS:
                ox, oy, oth = odometry[a][k].tolist()
                sentence = encode_pose_sentence(float(trial.t_s[k]), ox, oy, oth)
                writer.write_chunk(odometry_device_name(a), t_ns, sentence)
            for nid, frame in node_frames(trial, k).items():
                writer.write_chunk(uwb_device_name(nid // ANTENNAS_PER_AGENT + 1, nid), t_ns, frame)
