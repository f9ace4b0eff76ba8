"""MAVLink 2 odometry (PX4, ArduPilot) as a streaming decoder, plus the matching encoder.

Bytes from a serial port, UDP datagrams, a recording or a ``.tlog`` go through pymavlink's
parser object (no mavutil connection); the decoder keeps one configured message set:

- ``"odometry"``: ODOMETRY (#331), pose from ``x, y, q`` in ``frame_id``;
- ``"local_position_ned"``: LOCAL_POSITION_NED (#32) paired with ATTITUDE (#30) yaw;
- ``"wheel_distance"``: WHEEL_DISTANCE (#9000), differential drive from two wheel indices.

NED/FRD is converted to the planar convention (x forward, y left, θ counter-clockwise) as in
``docs/odometry-mavlink.md``: X = x_ned, Y = -y_ned, θ = -ψ. Increments are in the previous
body frame; a reset counter change, a time step backwards or a gap above ``max_gap_s`` is a
discontinuity (zero increment, flagged). MAVLink 1 frames and messages unknown to ``common``
are counted and diagnosed (:meth:`MavlinkOdometryDecoder.problems`), never raised.

Importing this module sets ``MAVLINK20=1`` and the ``common`` dialect once for the process.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (mavlink-odometry.md §3)
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

# imported for its side effect: registers udpin:/udpout:/tcp: with drivers.ports
import drivers.net_sources  # noqa: F401
from drivers.records import OdometrySample
from drivers.serial_odometry import (
    ZERO,
    Continuity,
    OdometryDecoderBase,
    OdometryItem,
    Pose,
    diff_drive_increment,
    parse_covariance,
    pose_between,
    pose_compose,
    wheel_travel,
    wrap,
)

mavutil.set_dialect("common")

log = logging.getLogger(__name__)

MESSAGE_SETS = ("odometry", "local_position_ned", "wheel_distance")
_WANTED = {
    "odometry": ("ODOMETRY",),
    "local_position_ned": ("LOCAL_POSITION_NED", "ATTITUDE"),
    "wheel_distance": ("WHEEL_DISTANCE",),
}
# ODOMETRY frame_id converted with the NED flip (x, -y, -ψ), and those already z-up.
_NED_LIKE = {
    mavlink2.MAV_FRAME_LOCAL_NED,
    mavlink2.MAV_FRAME_LOCAL_FRD,
    mavlink2.MAV_FRAME_BODY_NED,
}
_ZUP = {mavlink2.MAV_FRAME_LOCAL_ENU, mavlink2.MAV_FRAME_LOCAL_FLU}
# ODOMETRY child_frame_id whose velocities are body FRD (covariance flip S = diag(1, -1, -1)).
_BODY_FRD = {mavlink2.MAV_FRAME_BODY_FRD, mavlink2.MAV_FRAME_BODY_NED}
_RESYNC_REASONS = ("invalid MAVLink CRC", "invalid MAVLink message length", "invalid incompat")
_V1_MARKER, _V2_MARKER = 0xFE, 0xFD
# planar block (x, y, yaw) of a 21-float upper-triangle 6x6 covariance (spec §5.5)
_COV_IDX = ((0, 1, 5), (1, 6, 10), (5, 10, 20))
_S = np.diag([1.0, -1.0, -1.0])


def frame_name(frame: int) -> str:
    """MAV_FRAME name of a value, e.g. 1 -> ``MAV_FRAME_LOCAL_NED``."""
    entry = mavlink2.enums["MAV_FRAME"].get(frame)
    return entry.name if entry is not None else f"MAV_FRAME_{frame}"


def quaternion_yaw(q: Sequence[float]) -> float:
    """ZYX yaw ψ of a quaternion in MAVLink order (w, x, y, z): atan2(2(wz+xy), w²+x²-y²-z²),
    which is 1-2(y²+z²) in the denominator for a unit quaternion and right for any length;
    NaN (counted as non-finite by the decoder) for a zero or non-finite quaternion."""
    w, x, y, z = (float(v) for v in q)
    norm2 = w * w + x * x + y * y + z * z
    if not (math.isfinite(norm2) and norm2 > 1e-12):
        return math.nan
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def ned_to_planar(x_ned: float, y_ned: float, yaw_ned: float) -> Pose:
    """NED position and yaw to the planar frame (X north, Y west, θ CCW): (x, -y, -ψ)."""
    return (float(x_ned), -float(y_ned), wrap(-yaw_ned))


def planar_to_ned(x_m: float, y_m: float, theta_rad: float) -> tuple[float, float, float]:
    """Inverse of :func:`ned_to_planar`: (x_ned, y_ned, ψ)."""
    return x_m, -y_m, wrap(-theta_rad)


def planar_covariance(cov21: Sequence[float]) -> np.ndarray | None:
    """3x3 (x, y, yaw) block of a MAVLink 21-float covariance; ``None`` if unknown (NaN)."""
    if not cov21 or math.isnan(cov21[0]):
        return None
    m = np.array([[cov21[k] for k in row] for row in _COV_IDX], dtype=float)
    return m if np.all(np.isfinite(m)) else None


def read_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``: 32 raw bytes or 64 hex digits.

    The key is a secret: keep it out of the fleet YAML (e.g. a systemd credential) and never
    log it; errors name the file, not the content.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"signing_key_file: cannot read {path}: {exc.strerror}") from None
    if len(raw) == 32:
        return raw
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"signing_key_file: {path}: expected 32 raw bytes or 64 hex digits")


class _SignatureFirstMAVLink(mavlink2.MAVLink):
    """pymavlink's MAVLink with the signature checked before the replay timestamp is taken.

    pymavlink (2.4) stores a signed packet's timestamp for its (link, system, component)
    stream before it compares the signature: one forged packet with a timestamp near 2^48
    made every genuine one after it "old", silencing the autopilot until a restart.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        signing = self.signing
        digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()
        if digest[:6] != bytes(msgbuf[-6:]):
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return False  # a replayed (old) packet
        if last is None and timestamp + 6000 * 1000 < signing.timestamp:
            return False  # a new stream more than a minute behind
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


class MavlinkFrameParser:
    """pymavlink's MAVLink 2 ``common`` parser with byte-granular resynchronisation.

    pymavlink drops a whole frame when its CRC or length fails, and trusts the length byte of
    a frame whose message id it does not know. This parser instead rescans from the byte after
    a rejected start byte, and treats an unknown-id or MAVLink 1 frame that no start byte
    follows as a false start in noise. Such a frame at the very end of the input is held back
    until the next byte decides (:meth:`flush` releases it), so the result does not depend on
    how the stream is chunked. :meth:`feed` returns well-formed messages (MAVLink 1 frames and
    ``UNKNOWN_<id>`` messages included) and counts the rest; it never raises.
    """

    def __init__(self, signing_key: bytes | None = None, allow_unsigned: bool = False) -> None:
        self._mav = _SignatureFirstMAVLink(None)
        self._mav.robust_parsing = True
        if signing_key is not None:
            self._mav.signing.secret_key = signing_key
            if allow_unsigned:
                self._mav.signing.allow_unsigned_callback = lambda mav, msg_id: True
        self.crc_ids: set[int] = set()
        self._held: Any = None  # unknown-id frame waiting for the byte after it
        self._held_end = 0  # its end in the stream
        self._fed = 0  # bytes fed so far
        self._reads: list[tuple[int, int]] = []  # (stream offset after a read, its time)
        self.arrivals_ns: list[int] = []  # of the messages the last feed returned
        self.counts: dict[str, int] = {
            "bytes_discarded": 0,
            "crc_errors": 0,
            "length_errors": 0,
            "signature_rejected": 0,
        }

    def feed(self, chunk: bytes, host_time_ns: int = 0) -> list[Any]:
        """The well-formed messages completed by ``chunk``, in stream order; their read times
        in :attr:`arrivals_ns` (a frame that waited behind a false start byte keeps the time
        of the read that brought its last byte, not this one's)."""
        out = []
        arrivals = self.arrivals_ns = []
        mav = self._mav
        self._fed += len(chunk)
        self._reads.append((self._fed, host_time_ns))
        if self._held is not None and chunk:
            held, self._held = self._held, None
            if chunk[0] in (_V1_MARKER, _V2_MARKER):
                out.append(held)
                arrivals.append(self._read_time(self._held_end))
            else:  # the parser buffer was empty when the frame was held
                self.counts["bytes_discarded"] += 1
                chunk = bytes(held.get_msgbuf())[1:] + chunk
        self._drain(mav.parse_char(chunk), out)
        # the reads that may still hold bytes of a frame to come (a frame is < 300 bytes)
        keep = self._fed - mav.buf_len() - 300
        while len(self._reads) > 1 and self._reads[0][0] < keep:
            self._reads.pop(0)
        return out

    def _drain(self, msg: Any, out: list[Any]) -> None:
        """Sort ``msg`` and every further message the buffered bytes give into ``out`` (their
        read times into :attr:`arrivals_ns`), the held frame and the counters."""
        mav = self._mav
        while msg is not None:
            kind = msg.get_type()
            end = self._fed - mav.buf_len()  # the stream offset after the message
            if kind == "BAD_DATA":
                self._bad_data(msg)
            elif kind.startswith("UNKNOWN_") or msg.get_msgbuf()[0] == _V1_MARKER:
                # nothing vouches for these: an unknown id has no CRC extra to check, and a
                # 16-bit MAVLink 1 CRC passes by chance in noise. Accept them only when a
                # start byte follows (back-to-back frames), else rescan from the next byte.
                if not mav.buf_len():
                    self._held, self._held_end = msg, end
                elif mav.buf[mav.buf_index] in (_V1_MARKER, _V2_MARKER):
                    out.append(msg)
                    self.arrivals_ns.append(self._read_time(end))
                else:
                    self._resync(bytes(msg.get_msgbuf()))
            else:
                out.append(msg)
                self.arrivals_ns.append(self._read_time(end))
            msg = mav.parse_char(b"")

    def _read_time(self, end: int) -> int:
        """Time of the read that brought stream byte ``end - 1``."""
        for stop, t in self._reads:
            if stop >= end:
                return t
        return self._reads[-1][1]

    def flush(self, release_held: bool = True) -> list[Any]:
        """At the end of the input (or of a stream, before a reconnect): the frames still
        buffered behind the start byte of a frame that can no longer complete (a false start:
        dropped and the rest rescanned, as after a bad CRC, so that no unfinished frame is
        left to join a new stream's bytes), and a held unknown-id frame; their read times in
        :attr:`arrivals_ns`. With ``release_held`` False (a reconnect) the held frame is
        dropped (``bytes_discarded``): no byte of its own stream will vouch for it."""
        out: list[Any] = []
        self.arrivals_ns = []
        mav = self._mav
        while mav.buf_len():
            unfinished = bytes(mav.buf[mav.buf_index :])
            mav.buf_index = len(mav.buf)  # taken out, as pymavlink takes out a rejected frame
            self._resync(unfinished)
            self._drain(mav.parse_char(b""), out)
        if self._held is not None and not release_held:
            self.counts["bytes_discarded"] += len(self._held.get_msgbuf())
        elif self._held is not None:
            out.append(self._held)
            self.arrivals_ns.append(self._read_time(self._held_end))
        self._held = None
        return out

    def _bad_data(self, msg: Any) -> None:
        reason = str(msg.reason)
        data = bytes(msg.data)
        if reason.startswith(_RESYNC_REASONS):
            if reason.startswith("invalid MAVLink CRC"):
                self.counts["crc_errors"] += 1
                with contextlib.suppress(IndexError, ValueError):
                    self.crc_ids.add(int(reason.split("msgID ")[1].split()[0]))
            else:
                self.counts["length_errors"] += 1
            self._resync(data)
        elif reason == "Invalid signature":
            self.counts["signature_rejected"] += 1
        else:
            self.counts["bytes_discarded"] += len(data)

    def _resync(self, frame: bytes) -> None:
        """Drop the start byte of a rejected frame and rescan the rest of it."""
        self.counts["bytes_discarded"] += 1
        mav = self._mav
        mav.buf = bytearray(frame[1:]) + mav.buf[mav.buf_index :]
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2


class MavlinkOdometryDecoder(OdometryDecoderBase):
    """Streaming MAVLink 2 odometry decoder (driver ``"mavlink"``).

    Options: ``message_set`` (one of :data:`MESSAGE_SETS`); ``system_id``/``component_id``
    (``None``: any; the wanted messages are then taken from the first (system, component) that
    sends one and those of any other sender are counted in ``filtered_source`` and warned
    about once: an autopilot and a VIO unit behind one MAVLink router both send ODOMETRY, and
    interleaved they are two paths, not one); ``wheel_base_m`` and
    ``wheel_indices`` (left, right) for ``wheel_distance``; ``max_gap_s``; ``default_covariance``
    (increment covariance, 3 variances or 9 row-major floats) used when the message has none;
    ``attitude_max_age_s``: largest time difference for pairing ATTITUDE with
    LOCAL_POSITION_NED; ``signing_key_file``: verify MAVLink 2 signatures with this key
    (:func:`read_signing_key`), rejecting unsigned packets unless ``allow_unsigned``.
    """

    driver = "mavlink"

    def __init__(
        self,
        message_set: str = "odometry",
        system_id: int | None = None,
        component_id: int | None = None,
        wheel_base_m: float | None = None,
        wheel_indices: Sequence[int] = (0, 1),
        max_gap_s: float = 0.5,
        default_covariance: Sequence[float] | None = None,
        attitude_max_age_s: float = 0.1,
        signing_key_file: str | None = None,
        allow_unsigned: bool = False,
    ) -> None:
        if message_set not in MESSAGE_SETS:
            raise ValueError(f"message_set: expected one of {MESSAGE_SETS}, got {message_set!r}")
        idx = tuple(int(i) for i in wheel_indices)
        if len(idx) != 2 or min(idx) < 0 or max(idx) > 15 or idx[0] == idx[1]:
            raise ValueError(f"wheel_indices: expected two distinct indices 0..15, got {idx}")
        if message_set == "wheel_distance" and (wheel_base_m is None or not wheel_base_m > 0):
            raise ValueError("wheel_base_m: required and > 0 for message_set 'wheel_distance'")
        for name, value in (("system_id", system_id), ("component_id", component_id)):
            if value is not None and not 0 <= value <= 255:  # else no message ever matches
                raise ValueError(f"{name}: MAVLink ids are 0 ... 255, got {value!r}")
        if not attitude_max_age_s >= 0:  # < 0 or NaN: no ATTITUDE would ever pair with an LPN
            raise ValueError(f"attitude_max_age_s: must be >= 0, got {attitude_max_age_s!r}")
        self.message_set = message_set
        self.system_id = system_id
        self.component_id = component_id
        self.source: tuple[int, int] | None = None  # (system, component) followed
        self.wheel_base_m = None if wheel_base_m is None else float(wheel_base_m)
        self.wheel_indices = idx
        self.attitude_max_age_s = float(attitude_max_age_s)
        self._default_cov = parse_covariance(default_covariance) or None
        self._continuity = Continuity(max_gap_s)
        key = None if signing_key_file is None else read_signing_key(signing_key_file)
        self._parser = MavlinkFrameParser(key, allow_unsigned)
        self._released: list[OdometryItem] = []  # decoded at a reconnect, for the next feed
        self._wanted = _WANTED[message_set]
        self._last_pose: Pose | None = None
        self._pose: Pose = ZERO
        self._last_reset: int | None = None
        self._last_wheels: tuple[float, float] | None = None
        self._attitude: tuple[float, float] | None = None  # (t_s, yaw_ned)
        self._pending_lpn: tuple[float, float, float, int] | None = None  # (t_s, x, y, host ns)
        self._unknown_ids: set[int] = set()
        self._bad_frames: set[tuple[int, int]] = set()
        self._seen: dict[str, int] = {}
        self._warned: set[str] = set()
        self._counts: dict[str, int] = {
            "bytes": 0,
            "messages": 0,
            "samples": 0,
            "discontinuities": 0,
            "mavlink1_frames": 0,
            "unknown_msgid": 0,
            "filtered_source": 0,
            "unsupported_frame": 0,
            "wheel_count_short": 0,
            "unpaired": 0,
            "duplicate_time": 0,
            "handler_errors": 0,
            "non_finite": 0,
            "quality_failed": 0,
        }

    # -- StreamDecoder ---------------------------------------------------------------------

    def feed(self, chunk: bytes, host_time_ns: int) -> list[OdometryItem]:
        """Consume bytes (a serial chunk or one datagram); return the odometry items."""
        self._counts["bytes"] += len(chunk)
        out, self._released = self._released, []
        parser = self._parser.counts
        crc, signing = parser["crc_errors"], parser["signature_rejected"]
        self._handle_all(self._parser.feed(chunk, host_time_ns), out)
        if parser["signature_rejected"] != signing:
            self._warn_once("signing")
        if parser["crc_errors"] != crc and parser["crc_errors"] >= 10:
            self._warn_once("crc")
        return out

    def finish(self, host_time_ns: int) -> list[OdometryItem]:
        """The end of the stream: the items of the frames the parser still buffers behind a
        false start byte (:meth:`MavlinkFrameParser.flush`). The decoder stays usable."""
        out, self._released = self._released, []
        self._handle_all(self._parser.flush(), out)
        return out

    def _handle_all(self, messages: list[Any], out: list[OdometryItem]) -> None:
        """Handle the messages the parser just returned, each at its read time."""
        for msg, read_ns in zip(messages, self._parser.arrivals_ns, strict=True):
            try:
                self._handle(msg, read_ns, out)
            except Exception as exc:  # a decoder never raises out of feed
                self._counts["handler_errors"] += 1
                self._warn_once("handler", f"skipped a {msg.get_type()} message: {exc!r}")

    @property
    def frames_total(self) -> int:
        """Well-formed MAVLink frames so far, usable or not (for the port layer's
        "bytes but no frames: wrong baud rate?" hint)."""
        c = self._counts
        rejected = self._parser.counts["signature_rejected"]
        return c["messages"] + c["mavlink1_frames"] + c["unknown_msgid"] + rejected

    def counters(self) -> dict[str, int]:
        """Bytes, messages, samples, CRC errors, MAVLink 1 frames, unknown ids, ..."""
        out = {**self._counts, **self._parser.counts, "frames_total": self.frames_total}
        for name, n in self._seen.items():
            out[f"rx_{name}"] = n
        return out

    def problems(self) -> list[str]:
        """Human-readable diagnosis of what is wrong with the stream so far."""
        keys = ("v1", "dialect", "crc", "signing", "frame", "wheels", "source", "nothing")
        return [text for text in (self._problem(k) for k in keys) if text]

    def _problem(self, key: str) -> str | None:
        c = self.counters()
        if key == "v1" and c["mavlink1_frames"]:
            return (
                f"received {c['mavlink1_frames']} MAVLink 1 frames (start byte 0xFE); the driver "
                "needs MAVLink 2: set the autopilot port to MAVLink 2 (ArduPilot "
                "SERIALn_PROTOCOL=2, PX4 MAV_PROTO_VER=2)"
            )
        if key == "dialect" and c["unknown_msgid"]:
            ids = ", ".join(str(i) for i in sorted(self._unknown_ids)[:10])
            return (
                f"received {c['unknown_msgid']} frames with message ids unknown to the MAVLink 2 "
                f"'common' dialect (ids {ids}): the sender uses another dialect; those messages "
                "are ignored"
            )
        if key == "crc" and c["crc_errors"]:
            ids = ", ".join(str(i) for i in sorted(self._parser.crc_ids)[:10])
            return (
                f"{c['crc_errors']} frames failed the CRC check (message ids {ids}): line noise, a "
                "wrong baud rate, or a dialect whose message definitions differ from 'common'"
            )
        if key == "frame" and c["unsupported_frame"]:
            pairs = ", ".join(
                f"{frame_name(a)}/{frame_name(b)}" for a, b in sorted(self._bad_frames)
            )
            return (
                f"{c['unsupported_frame']} ODOMETRY messages with unsupported frame_id/"
                f"child_frame_id {pairs}; supported frame_id: LOCAL_NED, LOCAL_FRD, BODY_NED, "
                "LOCAL_ENU, LOCAL_FLU"
            )
        if key == "wheels" and c["wheel_count_short"]:
            return (
                f"{c['wheel_count_short']} WHEEL_DISTANCE messages report fewer wheels than "
                f"wheel_indices {self.wheel_indices} need"
            )
        if key == "source" and c["filtered_source"] and not c["samples"]:
            return (
                f"{c['filtered_source']} wanted messages came from other systems/components than "
                f"system_id={self.system_id} component_id={self.component_id}"
            )
        if key == "signing" and c["signature_rejected"]:
            return (
                f"{c['signature_rejected']} packets rejected by MAVLink 2 signing (unsigned, "
                "signed with another key, or a replayed timestamp): check signing_key_file and "
                "that the autopilot signs its link"
            )
        if key == "nothing" and c["messages"] and not c["samples"]:
            seen = ", ".join(f"{k}x{v}" for k, v in sorted(self._seen.items()))
            return (
                f"no {' + '.join(self._wanted)} messages decoded (message_set "
                f"{self.message_set!r}); received: {seen}"
            )
        return None

    def mark_discontinuity(self, reason: str = "marked") -> None:
        """Make the next sample a discontinuity (call after a reconnect): the old stream's
        frames still buffered behind a false start byte are decoded first and come with the
        next feed, and its unfinished frame and a held unknown-id frame are dropped."""
        self._handle_all(self._parser.flush(release_held=False), self._released)
        self._continuity.mark(reason)
        self._pending_lpn = None

    # -- internals -------------------------------------------------------------------------

    def _warn_once(self, key: str, text: str | None = None) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning("mavlink: %s", text or self._problem(key))

    def _handle(self, msg: Any, host_time_ns: int, out: list[OdometryItem]) -> None:
        kind = msg.get_type()
        buf = msg.get_msgbuf()
        if buf and buf[0] == _V1_MARKER:
            self._counts["mavlink1_frames"] += 1
            self._warn_once("v1")
            return
        if kind.startswith("UNKNOWN_"):
            self._counts["unknown_msgid"] += 1
            self._unknown_ids.add(int(kind[len("UNKNOWN_") :]))
            self._warn_once("dialect")
            return
        self._counts["messages"] += 1
        self._seen[kind] = self._seen.get(kind, 0) + 1
        if kind not in self._wanted:
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if (self.system_id is not None and source[0] != self.system_id) or (
            self.component_id is not None and source[1] != self.component_id
        ):
            self._counts["filtered_source"] += 1
            return
        if self.source is not None and source != self.source:
            self._counts["filtered_source"] += 1
            self._warn_once(
                "mixed",
                f"{kind} from system {source[0]} component {source[1]} ignored: following "
                f"system {self.source[0]} component {self.source[1]}, the first sender; set "
                "the system_id and component_id options to choose",
            )
            return
        before = len(out)
        if kind == "ODOMETRY":
            self._odometry(msg, host_time_ns, out)
        elif kind == "ATTITUDE":
            self._attitude_msg(msg, out)
        elif kind == "LOCAL_POSITION_NED":
            self._local_position(msg, host_time_ns, out)
        else:
            self._wheel_distance(msg, host_time_ns, out)
        if (
            self.source is None
            and kind != "ATTITUDE"
            and (len(out) > before or kind == "LOCAL_POSITION_NED")
        ):
            # the first sender whose position message is usable is the one followed (not
            # merely the first to send: e.g. a VIO unit's ODOMETRY in a frame not supported);
            # an ATTITUDE that settles a waiting LOCAL_POSITION_NED is not that message
            self.source = source

    def _covariance(self, cov: np.ndarray | None) -> tuple[float, ...] | None:
        if cov is None:
            return self._default_cov
        return tuple(float(v) for v in cov.ravel())

    def _emit(
        self,
        source: str,
        t_s: float,
        pose: Pose | None,
        inc: Pose | None,
        cov: np.ndarray | None,
        host_time_ns: int,
        extra_reason: str | None,
        out: list[OdometryItem],
    ) -> None:
        """Apply the continuity rule; ``pose`` for absolute sources, ``inc`` for wheels."""
        if extra_reason:  # a reset announced on a message dropped below still breaks the chain
            self._continuity.mark(extra_reason)
        values = pose if pose is not None else inc
        if values is not None and not all(math.isfinite(v) for v in values):
            self._counts["non_finite"] += 1  # e.g. NaN position before the EKF has converged
            return
        if (
            self._continuity.last_t_s == t_s
            and self._continuity.marked is None
            and not extra_reason
        ):
            self._counts["duplicate_time"] += 1
            return
        reason = self._continuity.check(t_s)
        if pose is not None:
            step = pose_between(self._last_pose, pose) if self._last_pose is not None else None
            self._last_pose = pose
            self._pose = pose
        else:
            step = inc
            if reason is None and inc is not None:
                self._pose = pose_compose(self._pose, inc)
        if reason is not None or step is None:
            reason = reason or "start"
            step = ZERO
            self._counts["discontinuities"] += 1
        self._counts["samples"] += 1
        sample = OdometrySample(
            t_s=t_s,
            x_m=float(self._pose[0]),
            y_m=float(self._pose[1]),
            theta_rad=float(self._pose[2]),
            dx_m=float(step[0]),
            dy_m=float(step[1]),
            dtheta_rad=float(step[2]),
            covariance=self._covariance(cov),
            discontinuity=reason is not None,
            host_time_ns=host_time_ns,
        )
        out.append(OdometryItem(sample, source, reason))

    def _odometry(self, msg: Any, host_time_ns: int, out: list[OdometryItem]) -> None:
        if int(getattr(msg, "quality", 0)) < 0:  # -1: "odometry failed" (VIO lost tracking)
            self._counts["quality_failed"] += 1
            self._continuity.mark("quality_failed")  # the next good sample starts a chain
            return
        frame, child = int(msg.frame_id), int(msg.child_frame_id)
        psi = quaternion_yaw(msg.q)
        if frame in _NED_LIKE:
            pose = ned_to_planar(msg.x, msg.y, psi)
        elif frame in _ZUP:
            pose = (float(msg.x), float(msg.y), wrap(psi))
        else:
            self._counts["unsupported_frame"] += 1
            self._bad_frames.add((frame, child))
            self._warn_once("frame")
            return
        reset = int(msg.reset_counter)
        extra = None
        if self._last_reset is not None and reset != self._last_reset:
            extra = "reset_counter"
        self._last_reset = reset
        t_s = msg.time_usec / 1e6
        cov = None
        vcov = planar_covariance(msg.velocity_covariance)
        last_t = self._continuity.last_t_s
        if vcov is not None and last_t is not None and t_s > last_t:
            # increment ≈ body velocity · dt: Σ_inc = dt² · S Σ_v S (FRD -> FLU flip)
            dt = t_s - last_t
            if child in _BODY_FRD:
                cov = dt * dt * (_S @ vcov @ _S)
            elif child in (mavlink2.MAV_FRAME_LOCAL_FLU,) and math.isfinite(pose[2]):
                # earth-fixed axes: into the body frame at the heading, R(-θ) Σ R(-θ)ᵀ
                c, s_ = math.cos(pose[2]), math.sin(pose[2])
                rot = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
                cov = dt * dt * (rot @ vcov @ rot.T)
        self._emit("ODOMETRY", t_s, pose, None, cov, host_time_ns, extra, out)

    def _attitude_msg(self, msg: Any, out: list[OdometryItem]) -> None:
        t_s = msg.time_boot_ms / 1e3
        previous, self._attitude = self._attitude, (t_s, float(msg.yaw))
        if self._pending_lpn is not None:  # the closer of the ATTITUDEs around it
            lpn_t = self._pending_lpn[0]
            known = [a for a in (previous, self._attitude) if a is not None]
            self._settle_lpn(min(known, key=lambda a: abs(a[0] - lpn_t)), out)

    def _local_position(self, msg: Any, host_time_ns: int, out: list[OdometryItem]) -> None:
        """Pair with the ATTITUDE closest in time: one at or after the LPN at once (no later
        one is closer); with only older ones the LPN waits for the next ATTITUDE, or for the
        next LPN, which settles it with the newest ATTITUDE known."""
        t_s = msg.time_boot_ms / 1e3
        att = self._attitude
        if self._pending_lpn is not None:
            self._settle_lpn(att, out)
        if att is not None and att[0] >= t_s and att[0] - t_s <= self.attitude_max_age_s:
            pose = ned_to_planar(msg.x, msg.y, att[1])
            self._emit("LOCAL_POSITION_NED", t_s, pose, None, None, host_time_ns, None, out)
            return
        self._pending_lpn = (t_s, float(msg.x), float(msg.y), host_time_ns)

    def _settle_lpn(self, att: tuple[float, float] | None, out: list[OdometryItem]) -> None:
        """Emit the waiting LPN with ``att``'s yaw, or count it unpaired (none within
        ``attitude_max_age_s``)."""
        pend, self._pending_lpn = self._pending_lpn, None
        assert pend is not None
        if att is not None and abs(pend[0] - att[0]) <= self.attitude_max_age_s:
            pose = ned_to_planar(pend[1], pend[2], att[1])
            self._emit("LOCAL_POSITION_NED", pend[0], pose, None, None, pend[3], None, out)
        else:
            self._counts["unpaired"] += 1

    def _wheel_distance(self, msg: Any, host_time_ns: int, out: list[OdometryItem]) -> None:
        left_i, right_i = self.wheel_indices
        if int(msg.count) <= max(left_i, right_i):
            self._counts["wheel_count_short"] += 1
            self._warn_once("wheels")
            return
        wheels = (float(msg.distance[left_i]), float(msg.distance[right_i]))
        if not (math.isfinite(wheels[0]) and math.isfinite(wheels[1])):
            self._counts["non_finite"] += 1  # keep the last good reading: no travel is lost
            return
        t_s = msg.time_usec / 1e6
        if self._continuity.last_t_s == t_s and self._continuity.marked is None:
            self._counts["duplicate_time"] += 1  # before the reading is taken: the next
            return  # message's increment then holds this one's travel too
        last, self._last_wheels = self._last_wheels, wheels
        inc = None
        if last is not None:
            assert self.wheel_base_m is not None
            inc = diff_drive_increment(wheels[0] - last[0], wheels[1] - last[1], self.wheel_base_m)
        self._emit("WHEEL_DISTANCE", t_s, None, inc, None, host_time_ns, None, out)


class MavlinkOdometryEncoder:
    """Encode a planar trajectory as MAVLink 2 odometry bytes (simulator, fake autopilot).

    ``encode(t_s, x_m, y_m, theta_rad)`` returns the bytes of one epoch: one ODOMETRY
    (LOCAL_NED pose, BODY_FRD twist), or ATTITUDE followed by LOCAL_POSITION_NED, or one
    WHEEL_DISTANCE (cumulative wheel travel of a differential drive of ``wheel_base_m``).
    Velocities not given are finite differences of consecutive calls. With ``signing_key``
    every packet is MAVLink 2 signed (link ``signing_link_id``, timestamps from
    ``signing_timestamp`` up).
    """

    def __init__(
        self,
        message_set: str = "odometry",
        system_id: int = 1,
        component_id: int = 1,
        *,
        wheel_base_m: float | None = None,
        wheel_indices: Sequence[int] = (0, 1),
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        signing_timestamp: int = 0,
    ) -> None:
        if message_set not in MESSAGE_SETS:
            raise ValueError(f"message_set: expected one of {MESSAGE_SETS}, got {message_set!r}")
        if message_set == "wheel_distance" and (wheel_base_m is None or not wheel_base_m > 0):
            raise ValueError("wheel_base_m: required and > 0 for message_set 'wheel_distance'")
        self.message_set = message_set
        self.wheel_base_m = wheel_base_m
        self.wheel_indices = tuple(int(i) for i in wheel_indices)
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("signing_key: must be 32 bytes")
            self._mav.signing.secret_key = signing_key
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = signing_link_id
            self._mav.signing.timestamp = signing_timestamp  # 10 µs units since 2015-01-01
        self._last: tuple[float, Pose] | None = None
        self._wheels = [0.0] * 16

    def _pack(self, msg: Any) -> bytes:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return bytes(buf)

    def heartbeat(self) -> bytes:
        """A HEARTBEAT of a ground rover running a generic autopilot."""
        return self._pack(
            self._mav.heartbeat_encode(
                mavlink2.MAV_TYPE_GROUND_ROVER,
                mavlink2.MAV_AUTOPILOT_GENERIC,
                0,
                0,
                mavlink2.MAV_STATE_ACTIVE,
            )
        )

    def encode(
        self,
        t_s: float,
        x_m: float,
        y_m: float,
        theta_rad: float,
        *,
        v_mps: float | None = None,
        omega_radps: float | None = None,
        reset_counter: int = 0,
        velocity_variance: Sequence[float] | None = None,
    ) -> bytes:
        """Bytes of one epoch at time ``t_s`` for the planar pose (x, y, θ) of the robot.

        ``velocity_variance`` (var v_forward, var v_left, var ω) fills the ODOMETRY velocity
        covariance (FRD signs); without it the covariance is marked unknown (NaN first).
        """
        return b"".join(
            self.encode_messages(
                t_s,
                x_m,
                y_m,
                theta_rad,
                v_mps=v_mps,
                omega_radps=omega_radps,
                reset_counter=reset_counter,
                velocity_variance=velocity_variance,
            )
        )

    def encode_messages(
        self,
        t_s: float,
        x_m: float,
        y_m: float,
        theta_rad: float,
        *,
        v_mps: float | None = None,
        omega_radps: float | None = None,
        reset_counter: int = 0,
        velocity_variance: Sequence[float] | None = None,
    ) -> list[bytes]:
        """Like :meth:`encode`, one packet per list entry (one UDP datagram each)."""
        pose = (float(x_m), float(y_m), float(theta_rad))
        inc = ZERO
        dt = 0.0
        if self._last is not None:
            dt = t_s - self._last[0]
            inc = pose_between(self._last[1], pose)
        self._last = (t_s, pose)
        v = v_mps if v_mps is not None else (inc[0] / dt if dt > 0 else 0.0)
        w = omega_radps if omega_radps is not None else (inc[2] / dt if dt > 0 else 0.0)
        x_n, y_n, psi = planar_to_ned(x_m, y_m, theta_rad)
        mav = self._mav
        if self.message_set == "odometry":
            q = [math.cos(psi / 2.0), 0.0, 0.0, math.sin(psi / 2.0)]
            unknown = [math.nan] + [0.0] * 20
            vcov = unknown
            if velocity_variance is not None:
                vcov = [0.0] * 21
                vcov[0], vcov[6], vcov[20] = (float(s) for s in velocity_variance)
            return [
                self._pack(
                    mav.odometry_encode(
                        round(t_s * 1e6),
                        mavlink2.MAV_FRAME_LOCAL_NED,
                        mavlink2.MAV_FRAME_BODY_FRD,
                        x_n,
                        y_n,
                        0.0,
                        q,
                        v,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        -w,
                        unknown,
                        vcov,
                        reset_counter=reset_counter % 256,
                        estimator_type=mavlink2.MAV_ESTIMATOR_TYPE_NAIVE,
                    )
                )
            ]
        if self.message_set == "local_position_ned":
            t_ms = round(t_s * 1e3) & 0xFFFFFFFF
            v_north = v * math.cos(theta_rad)
            v_east = -v * math.sin(theta_rad)
            return [
                self._pack(mav.attitude_encode(t_ms, 0.0, 0.0, psi, 0.0, 0.0, -w)),
                self._pack(
                    mav.local_position_ned_encode(t_ms, x_n, y_n, 0.0, v_north, v_east, 0.0)
                ),
            ]
        assert self.wheel_base_m is not None
        d_left, d_right = wheel_travel(inc[0], inc[1], inc[2], self.wheel_base_m)
        self._wheels[self.wheel_indices[0]] += d_left
        self._wheels[self.wheel_indices[1]] += d_right
        return [
            self._pack(
                mav.wheel_distance_encode(
                    round(t_s * 1e6), max(self.wheel_indices) + 1, list(self._wheels)
                )
            )
        ]
