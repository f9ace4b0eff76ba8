"""Serial wheel odometry: an NMEA-style ASCII line protocol for microcontroller boards.

The protocol is specified in ``docs/odometry-serial.md``. Two sentences::

    $ODPOS,<t_s>,<x_m>,<y_m>,<theta_rad>[,<v_mps>,<omega_radps>]*HH\\r\\n
    $ODTCK,<t_s>,<left_ticks>,<right_ticks>*HH\\r\\n

``HH`` is the XOR of every byte between ``$`` and ``*`` as two hex digits. The decoder turns
either sentence kind into :class:`drivers.records.OdometrySample` (planar convention: x forward,
y left, θ counter-clockwise; increments in the previous body frame). Partial lines, garbage and
bad checksums are counted and skipped; :meth:`SerialOdometryDecoder.feed` never raises.

This module also holds the small pieces shared with :mod:`drivers.mavlink_odometry`: the
decoded item type, its JSON form, the continuity rule and the differential-drive arc model.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.records import OdometrySample

log = logging.getLogger(__name__)

POSE_SENTENCE = "ODPOS"
TICKS_SENTENCE = "ODTCK"
MAX_LINE_BYTES = 128
MIN_LINE_BYTES = len(b"$ODTCK,0,0,0*00\n")  # the shortest valid sentence, bare line end


# --------------------------------------------------------------------------- shared pieces

Pose = tuple[float, float, float]
ZERO: Pose = (0.0, 0.0, 0.0)
_TWO_PI = 2.0 * math.pi


def wrap(theta_rad: float) -> float:
    """Wrap an angle to [-π, π) (scalar twin of :func:`runtime.geometry.wrap_angle`)."""
    return (theta_rad + math.pi) % _TWO_PI - math.pi


def pose_compose(a: Pose, b: Pose) -> Pose:
    """SE(2) product a · b on scalars (the decoders' hot path; numpy is slower per call)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2]))


def pose_between(a: Pose, b: Pose) -> Pose:
    """a^-1 · b: the increment from pose a to pose b in a's frame (mavlink-odometry.md §7)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2]))


@dataclass(frozen=True, slots=True)
class OdometryItem:
    """One decoded odometry item: the sample plus where it came from.

    ``source`` names the message or sentence (``"ODOMETRY"``, ``"LOCAL_POSITION_NED"``,
    ``"WHEEL_DISTANCE"``, ``"ODPOS"``, ``"ODTCK"``); ``reason`` says why the sample is a
    discontinuity (``"start"``, ``"gap"``, ``"time_backwards"``, ``"reset_counter"``,
    ``"marked"``) and is ``None`` otherwise.
    """

    sample: OdometrySample
    source: str
    reason: str | None = None


def odometry_item_json(item: OdometryItem) -> dict[str, Any]:
    """The ``relpose decode --jsonl`` object of an odometry item."""
    s = item.sample
    out: dict[str, Any] = {
        "source": item.source,
        "t": s.t_s,
        "x": s.x_m,
        "y": s.y_m,
        "theta": s.theta_rad,
        "dx": s.dx_m,
        "dy": s.dy_m,
        "dtheta": s.dtheta_rad,
        "host_time_ns": s.host_time_ns,
    }
    if s.covariance is not None:
        out["covariance"] = list(s.covariance)
    if s.discontinuity:
        out["discontinuity"] = True
        out["discontinuity_reason"] = item.reason
    return out


def parse_covariance(
    value: Sequence[float] | None, key: str = "default_covariance"
) -> tuple[float, ...]:
    """Normalise a configured increment covariance to 9 row-major floats (dx, dy, dθ order).

    Accepts ``None`` (no covariance: returns ``()``), 3 variances (a diagonal) or 9 row-major
    floats. Raises ``ValueError`` naming ``key`` for anything else.
    """
    if value is None:
        return ()
    vals = [float(v) for v in value]
    if len(vals) == 3:
        mat = np.diag(vals)
    elif len(vals) == 9:
        mat = np.asarray(vals).reshape(3, 3)
    else:
        raise ValueError(f"{key}: expected 3 variances or 9 row-major floats, got {len(vals)}")
    if not np.all(np.isfinite(mat)) or np.any(np.diag(mat) < 0) or not np.allclose(mat, mat.T):
        raise ValueError(f"{key}: must be finite, symmetric, with non-negative variances")
    return tuple(float(v) for v in mat.ravel())


def arc_increment(ds_m: float, dtheta_rad: float) -> tuple[float, float, float]:
    """Body-frame increment of a circular arc of length ``ds_m`` turning by ``dtheta_rad``.

    The chord is ds·sinc(dθ/2) long and points at dθ/2 (exact for constant curvature; the
    midpoint rule of the MAVLink spec §5.4 times the sin(dθ/2)/(dθ/2) factor).
    """
    half = 0.5 * dtheta_rad
    factor = 1.0 if abs(half) < 1e-9 else math.sin(half) / half
    return ds_m * factor * math.cos(half), ds_m * factor * math.sin(half), dtheta_rad


def diff_drive_increment(
    d_left_m: float, d_right_m: float, wheel_base_m: float
) -> tuple[float, float, float]:
    """Differential-drive increment from the wheel travel: ds = (dR+dL)/2, dθ = (dR-dL)/b."""
    return arc_increment(0.5 * (d_right_m + d_left_m), (d_right_m - d_left_m) / wheel_base_m)


def wheel_travel(
    dx_m: float, dy_m: float, dtheta_rad: float, wheel_base_m: float
) -> tuple[float, float]:
    """Inverse of :func:`diff_drive_increment` for an arc: (left, right) wheel travel in metres.

    The lateral component of a non-arc increment is not representable and is dropped.
    """
    half = 0.5 * dtheta_rad
    factor = 1.0 if abs(half) < 1e-9 else math.sin(half) / half
    chord = math.hypot(dx_m, dy_m)
    ds = math.copysign(chord, dx_m) / factor
    return ds - 0.5 * wheel_base_m * dtheta_rad, ds + 0.5 * wheel_base_m * dtheta_rad


class Continuity:
    """The discontinuity rule shared by all odometry decoders.

    A sample is a discontinuity when it is the first, when its device time goes backwards,
    when the gap to the previous sample exceeds ``max_gap_s``, or when one was marked
    (reconnect, reset counter change) since the previous sample.
    """

    def __init__(self, max_gap_s: float) -> None:
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s: must be > 0, got {max_gap_s!r}")
        self.max_gap_s = float(max_gap_s)
        self.last_t_s: float | None = None
        self.marked: str | None = "start"

    def mark(self, reason: str) -> None:
        """Force the next sample to be a discontinuity."""
        self.marked = self.marked or reason

    def check(self, t_s: float) -> str | None:
        """Reason why the sample at ``t_s`` is a discontinuity, or ``None``; records ``t_s``."""
        reason = self.marked
        if reason is None and self.last_t_s is not None:
            if t_s < self.last_t_s:
                reason = "time_backwards"
            elif t_s - self.last_t_s > self.max_gap_s:
                reason = "gap"
        self.marked = None
        self.last_t_s = t_s
        return reason


def nmea_checksum(body: bytes) -> int:
    """XOR of all bytes of a sentence body (between ``$`` and ``*``)."""
    c = 0
    for b in body:
        c ^= b
    return c


def _fmt(v: float) -> str:
    return f"{v:.6f}"


def _sentence(body: str) -> bytes:
    raw = body.encode("ascii")
    return b"$" + raw + b"*" + f"{nmea_checksum(raw):02X}".encode() + b"\r\n"


def encode_pose_sentence(
    t_s: float,
    x_m: float,
    y_m: float,
    theta_rad: float,
    v: float | None = None,
    omega: float | None = None,
) -> bytes:
    """One ``$ODPOS`` sentence (pose in the board's odometry frame, planar convention)."""
    fields = [POSE_SENTENCE, _fmt(t_s), _fmt(x_m), _fmt(y_m), _fmt(theta_rad)]
    if v is not None or omega is not None:
        fields += [_fmt(v or 0.0), _fmt(omega or 0.0)]
    return _sentence(",".join(fields))


def encode_ticks_sentence(t_s: float, left_ticks: int, right_ticks: int) -> bytes:
    """One ``$ODTCK`` sentence with the cumulative encoder counts."""
    return _sentence(f"{TICKS_SENTENCE},{_fmt(t_s)},{int(left_ticks)},{int(right_ticks)}")


# --------------------------------------------------------------------------- decoder


class OdometryDecoderBase:
    """What the odometry decoders share: items carry one sample; ``_counts["bytes"]``."""

    _counts: dict[str, int]

    def measurements(self, item: OdometryItem, host_time_ns: int) -> list[OdometrySample]:
        """The odometry sample carried by an item."""
        return [item.sample]

    def to_json(self, item: OdometryItem) -> dict[str, Any]:
        """JSON form: t, x, y, theta, dx, dy, dtheta (+ discontinuity, covariance)."""
        return odometry_item_json(item)

    @property
    def bytes_total(self) -> int:
        """Bytes fed so far."""
        return self._counts["bytes"]


# The protocol's numbers (docs/odometry-serial.md): an optional sign, digits, an optional
# fraction and exponent; Python's float() and int() would also take "1_000", " 5" or "inf".
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_INTEGER = re.compile(r"[+-]?\d+")
_CHECKSUM = re.compile(rb"[0-9A-Fa-f]{2}")


def _number(field: str) -> float:
    if not _NUMBER.fullmatch(field):
        raise ValueError(field)
    return float(field)


def _integer(field: str) -> int:
    if not _INTEGER.fullmatch(field):
        raise ValueError(field)
    return int(field)


class SerialOdometryDecoder(OdometryDecoderBase):
    """Streaming decoder of the ODPOS/ODTCK line protocol (driver ``"serial-odometry"``).

    Options (from the device ``options`` of the fleet config):

    - ``source``: ``"pose"`` (use ``$ODPOS``) or ``"ticks"`` (integrate ``$ODTCK``); the other
      sentence kind is counted as ignored.
    - ``ticks_per_m`` and ``wheel_base_m``: required for ``"ticks"``.
    - ``ticks_bits``: counter width of the board (e.g. 32) for wrap-around; ``None``: no wrap.
    - ``max_wheel_speed_mps``: a wheel that moved faster than this since the last sample is a
      counter glitch (a wrap without ``ticks_bits``, a board reset): a discontinuity
      (``tick_jumps``), not motion.
    - ``max_gap_s``: a larger gap between board times is a discontinuity.
    - ``default_covariance``: increment covariance, 3 variances or 9 row-major floats.
    """

    driver = "serial-odometry"

    def __init__(
        self,
        source: str = "pose",
        ticks_per_m: float | None = None,
        wheel_base_m: float | None = None,
        ticks_bits: int | None = None,
        max_gap_s: float = 0.5,
        max_wheel_speed_mps: float = 20.0,
        default_covariance: Sequence[float] | None = None,
        max_line_bytes: int = MAX_LINE_BYTES,
    ) -> None:
        if source not in ("pose", "ticks"):
            raise ValueError(f"source: expected 'pose' or 'ticks', got {source!r}")
        if source == "ticks":
            if ticks_per_m is None or not ticks_per_m > 0:
                raise ValueError("ticks_per_m: required and > 0 when source is 'ticks'")
            if wheel_base_m is None or not wheel_base_m > 0:
                raise ValueError("wheel_base_m: required and > 0 when source is 'ticks'")
        self.source = source
        self.ticks_per_m = None if ticks_per_m is None else float(ticks_per_m)
        self.wheel_base_m = None if wheel_base_m is None else float(wheel_base_m)
        if ticks_bits is not None and not 2 <= ticks_bits <= 64:
            # 0 made every difference 0 modulo 1 (a robot that never moves), < 0 a bare
            # "negative shift count"
            raise ValueError(
                f"ticks_bits: must be 2 ... 64 (the counter width), got {ticks_bits!r}"
            )
        self._tick_mod = None if ticks_bits is None else 1 << int(ticks_bits)
        if not max_wheel_speed_mps > 0:
            raise ValueError(f"max_wheel_speed_mps: must be > 0, got {max_wheel_speed_mps!r}")
        self.max_wheel_speed_mps = float(max_wheel_speed_mps)
        self._cov = parse_covariance(default_covariance) or None
        if not max_line_bytes >= MIN_LINE_BYTES:  # shorter: every sentence is overlong
            raise ValueError(
                f"max_line_bytes: must be >= {MIN_LINE_BYTES} (the shortest sentence), "
                f"got {max_line_bytes!r}"
            )
        self._max_line = int(max_line_bytes)
        self._continuity = Continuity(max_gap_s)
        self._buf = bytearray()
        self._pose: Pose = ZERO
        self._last_pose: Pose | None = None
        self._last_ticks: tuple[int, int] | None = None
        self._counts: dict[str, int] = {
            "bytes": 0,
            "lines": 0,
            "samples": 0,
            "discontinuities": 0,
            "garbage_bytes": 0,
            "partial_lines": 0,
            "overlong_lines": 0,
            "bad_checksum": 0,
            "malformed": 0,
            "unknown_sentence": 0,
            "ignored_sentence": 0,
            "duplicate_time": 0,
            "tick_jumps": 0,
        }

    # -- StreamDecoder ---------------------------------------------------------------------

    def feed(self, chunk: bytes, host_time_ns: int) -> list[OdometryItem]:
        """Consume a chunk of any size; return the odometry items completed by it."""
        self._counts["bytes"] += len(chunk)
        self._buf += chunk
        out: list[OdometryItem] = []
        buf = self._buf
        while buf:
            start = buf.find(b"$")
            if start < 0:
                self._counts["garbage_bytes"] += len(buf)
                buf.clear()
                break
            if start:
                self._counts["garbage_bytes"] += start
                del buf[:start]
            end = buf.find(b"\n")
            nxt = buf.find(b"$", 1)
            if nxt != -1 and (end == -1 or nxt < end):
                self._counts["partial_lines"] += 1
                del buf[:nxt]
                continue
            if end == -1:
                if len(buf) > self._max_line:
                    self._counts["overlong_lines"] += 1
                    self._counts["garbage_bytes"] += len(buf)
                    buf.clear()
                break
            line = bytes(buf[: end + 1])
            del buf[: end + 1]
            if len(line) > self._max_line:
                self._counts["overlong_lines"] += 1
                continue
            item = self._line(line, host_time_ns)
            if item is not None:
                out.append(item)
        return out

    @property
    def frames_total(self) -> int:
        """Valid lines so far (for the port layer's "bytes but no frames" hint)."""
        return self._counts["lines"]

    def counters(self) -> dict[str, int]:
        """Lines, samples, garbage bytes, partial/overlong lines, checksum failures, ..."""
        return {**self._counts, "frames_total": self.frames_total}

    def problems(self) -> list[str]:
        """Human-readable diagnosis of what is wrong with the stream so far."""
        c = self._counts
        msgs = []
        if c["bad_checksum"]:
            msgs.append(f"{c['bad_checksum']} lines failed the XOR checksum (line noise?)")
        if c["ignored_sentence"] and not c["samples"]:
            want = POSE_SENTENCE if self.source == "pose" else TICKS_SENTENCE
            msgs.append(
                f"no ${want} sentences but {c['ignored_sentence']} of the other kind: "
                f"check the 'source' option (now {self.source!r})"
            )
        if c["bytes"] and not c["lines"]:
            msgs.append(f"{c['bytes']} bytes received but no valid line (baud rate, protocol?)")
        return msgs

    def mark_discontinuity(self, reason: str = "marked") -> None:
        """Make the next sample a discontinuity and drop the old stream's unfinished line
        (call after a reconnect): joined to the new stream's first bytes, it could pass the
        checksum and become the new chain's first pose."""
        self._continuity.mark(reason)
        if self._buf:
            self._counts["partial_lines"] += 1
            self._buf.clear()

    # -- internals -------------------------------------------------------------------------

    def _line(self, line: bytes, host_time_ns: int) -> OdometryItem | None:
        text = line.rstrip(b"\r\n")
        star = text.rfind(b"*")
        if star < 0 or len(text) - star != 3:
            self._counts["malformed"] += 1
            return None
        body, digits = text[1:star], text[star + 1 :]
        if not _CHECKSUM.fullmatch(digits):  # two hex digits (int() takes " F" and "+F")
            self._counts["malformed"] += 1
            return None
        given = int(digits, 16)
        if given != nmea_checksum(body):
            self._counts["bad_checksum"] += 1
            return None
        try:
            fields = body.decode("ascii").split(",")
        except UnicodeDecodeError:
            self._counts["malformed"] += 1
            return None
        self._counts["lines"] += 1
        kind = fields[0]
        if kind not in (POSE_SENTENCE, TICKS_SENTENCE):
            self._counts["unknown_sentence"] += 1
            return None
        if (kind == POSE_SENTENCE) != (self.source == "pose"):
            self._counts["ignored_sentence"] += 1
            return None
        try:
            if kind == POSE_SENTENCE:
                if len(fields) not in (5, 7):
                    raise ValueError
                vals = [_number(f) for f in fields[1:]]
                if not all(math.isfinite(v) for v in vals):
                    raise ValueError
                return self._pose_sample(vals[0], (vals[1], vals[2], wrap(vals[3])), host_time_ns)
            if len(fields) != 4:
                raise ValueError
            t_s = _number(fields[1])
            if not math.isfinite(t_s):
                raise ValueError
            return self._ticks_sample(t_s, _integer(fields[2]), _integer(fields[3]), host_time_ns)
        except ValueError:
            self._counts["lines"] -= 1
            self._counts["malformed"] += 1
            return None

    def _duplicate(self, t_s: float) -> bool:
        if self._continuity.last_t_s == t_s and self._continuity.marked is None:
            self._counts["duplicate_time"] += 1
            return True
        return False

    def _emit(self, t_s: float, inc: Pose, reason: str | None, host_time_ns: int) -> OdometryItem:
        if reason is not None:
            inc = ZERO
            self._counts["discontinuities"] += 1
        self._counts["samples"] += 1
        sample = OdometrySample(
            t_s=t_s,
            x_m=float(self._pose[0]),
            y_m=float(self._pose[1]),
            theta_rad=float(self._pose[2]),
            dx_m=float(inc[0]),
            dy_m=float(inc[1]),
            dtheta_rad=float(inc[2]),
            covariance=self._cov,
            discontinuity=reason is not None,
            host_time_ns=host_time_ns,
        )
        return OdometryItem(
            sample, POSE_SENTENCE if self.source == "pose" else TICKS_SENTENCE, reason
        )

    def _pose_sample(self, t_s: float, pose: Pose, host_time_ns: int) -> OdometryItem | None:
        if self._duplicate(t_s):
            return None
        reason = self._continuity.check(t_s)
        inc = pose_between(self._last_pose, pose) if self._last_pose is not None else ZERO
        self._last_pose = pose
        self._pose = pose
        return self._emit(t_s, inc, reason, host_time_ns)

    def _ticks_sample(
        self, t_s: float, left: int, right: int, host_time_ns: int
    ) -> OdometryItem | None:
        if self._duplicate(t_s):
            return None
        last_t = self._continuity.last_t_s
        reason = self._continuity.check(t_s)
        last, self._last_ticks = self._last_ticks, (left, right)
        if reason is not None or last is None:
            return self._emit(t_s, ZERO, reason or "start", host_time_ns)
        d_left, d_right = left - last[0], right - last[1]
        if self._tick_mod is not None:
            half = self._tick_mod // 2
            d_left = (d_left + half) % self._tick_mod - half
            d_right = (d_right + half) % self._tick_mod - half
        assert self.ticks_per_m is not None and self.wheel_base_m is not None
        dt = t_s - last_t if last_t is not None else 0.0
        reach = self.max_wheel_speed_mps * max(dt, 1e-3) * self.ticks_per_m
        if abs(d_left) > reach or abs(d_right) > reach:  # no wheel moves that fast
            self._counts["tick_jumps"] += 1
            if self._counts["tick_jumps"] == 1:
                log.warning(
                    "serial-odometry: wheel ticks jumped by %d / %d in %.3f s, faster than "
                    "max_wheel_speed_mps %.1f: taken as a discontinuity (a counter wrap? set "
                    "ticks_bits)", d_left, d_right, dt, self.max_wheel_speed_mps,
                )  # fmt: skip
            return self._emit(t_s, ZERO, "tick_jump", host_time_ns)
        inc = diff_drive_increment(
            d_left / self.ticks_per_m, d_right / self.ticks_per_m, self.wheel_base_m
        )
        self._pose = pose_compose(self._pose, inc)
        return self._emit(t_s, inc, None, host_time_ns)
