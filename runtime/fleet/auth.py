"""Message-level authentication of the fleet link: HMAC-SHA256 with replay protection.

Envelope (``docs/fleet.md``)::

    b"RZ" | version u8 | publisher (u8 len + UTF-8) | session u64 | sequence u64
          | timestamp_ns i64 | payload length u32 | payload | HMAC-SHA256 tag (32 bytes)

The tag covers the version, the key expression the message was put on (so a message cannot
be moved to another key), the publisher, session, sequence, timestamp and payload. A
publisher draws a random 64-bit session id when it starts and numbers its messages 1, 2, ...;
a receiver accepts a message only if its sequence is above the last one accepted from that
(publisher, session) and its timestamp lies within ``window_ns`` of the receiver's clock.
Sessions not heard for two windows are forgotten: any replay of them is outside the window.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

AUTH_VERSION = 1
MAGIC = b"RZ"
TAG_BYTES = 32
MIN_KEY_BYTES = 16
_FIELDS = struct.Struct("<QQqI")  # session, sequence, timestamp, payload length
REJECT_REASONS = ("unauthenticated", "bad_mac", "replayed", "stale")


class KeyFileError(ValueError):
    """The fleet key file is missing, too permissive or too short (names the file)."""


def load_key(path: str | Path) -> bytes:
    """Read the fleet key; refuse a file that group or others can read or write.

    The file holds at least 16 bytes of secret (raw, or hex text as written by
    ``relpose fleet keygen``); surrounding whitespace is ignored.
    """
    path = Path(path)
    try:
        info = path.stat()
        raw = path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the fleet key: {exc.strerror}") from None
    mode = stat.S_IMODE(info.st_mode)
    if mode & 0o077:
        raise KeyFileError(
            f"{path}: mode {mode:04o} lets group/others access the fleet key; chmod 600 it"
        )
    text = raw.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = text
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"{path}: fleet key has {len(key)} bytes, need >= {MIN_KEY_BYTES}")
    return key


def write_key(path: str | Path) -> None:
    """Create a new random 32-byte key file (hex text, mode 0600); never overwrites."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")


def credential_path(name: str = "fleet-key") -> Path | None:
    """``$CREDENTIALS_DIRECTORY/<name>`` when systemd passed credentials (LoadCredential=)."""
    directory = os.environ.get("CREDENTIALS_DIRECTORY")
    return Path(directory) / name if directory else None


def _mac(key: bytes, key_expr: str, header: bytes, payload: bytes) -> bytes:
    expr = key_expr.encode()
    msg = b"".join((bytes((AUTH_VERSION,)), struct.pack("<H", len(expr)), expr, header, payload))
    return hmac.new(key, msg, hashlib.sha256).digest()


class Signer:
    """Seals the messages of one publisher session (thread-safe)."""

    def __init__(
        self,
        key: bytes,
        publisher: str,
        *,
        session_id: int | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        raw = publisher.encode()
        if not 0 < len(raw) < 256:
            raise ValueError(f"publisher id must be 1-255 bytes, got {publisher!r}")
        self.key = key
        self.publisher = publisher
        self.session_id = secrets.randbits(64) if session_id is None else session_id
        self.clock_ns = clock_ns
        self.sequence = 0
        self._prefix = MAGIC + bytes((AUTH_VERSION, len(raw))) + raw
        self._lock = threading.Lock()

    def seal(self, key_expr: str, payload: bytes) -> bytes:
        """The envelope of ``payload`` for ``key_expr``, with the next sequence number."""
        with self._lock:
            self.sequence += 1
            seq = self.sequence
        fields = _FIELDS.pack(self.session_id, seq, self.clock_ns(), len(payload))
        header = self._prefix[3:] + fields  # publisher and fields; version is in the MAC input
        return self._prefix + fields + payload + _mac(self.key, key_expr, header, payload)


@dataclass(frozen=True, slots=True)
class Opened:
    """An accepted message."""

    publisher: str
    session_id: int
    sequence: int
    timestamp_ns: int
    payload: bytes


class Verifier:
    """Accepts authentic, fresh, in-order messages; counts every rejection by reason.

    Counters: ``accepted``, ``unauthenticated`` (not an envelope: wrong magic, version or
    framing), ``bad_mac`` (tampered, or sealed with another key), ``replayed`` (sequence not
    above the last accepted of its publisher session), ``stale`` (timestamp outside the window,
    or sealed more than ``start_slack_ns`` before this verifier started: a restarted receiver
    has no record of what it accepted before, so a message captured then would pass again).
    """

    def __init__(
        self,
        key: bytes,
        *,
        window_ns: int = 5_000_000_000,
        start_slack_ns: int = 500_000_000,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.key = key
        self.window_ns = int(window_ns)
        self.clock_ns = clock_ns
        self._oldest_ns = clock_ns() - int(start_slack_ns)  # clock offsets and transit
        # past one window after start the window check alone refuses what was sealed before
        # it; until then (on the monotonic clock: a wall-clock step must not prolong it)
        self._start_check_until = time.monotonic_ns() + self.window_ns + int(start_slack_ns)
        self.counters: Counter[str] = Counter({r: 0 for r in ("accepted", *REJECT_REASONS)})
        self._last: dict[tuple[str, int], tuple[int, int]] = {}  # -> (sequence, heard_ns)
        self._lock = threading.Lock()
        self._next_prune_ns = 0

    def open(self, key_expr: str, message: bytes) -> Opened | None:
        """The message's content if it is accepted, else ``None`` (and a counter bumped)."""
        parsed = _parse(message)
        if parsed is None:
            return self._reject("unauthenticated")
        publisher, header, session, seq, ts, payload, tag = parsed
        if not hmac.compare_digest(tag, _mac(self.key, key_expr, header, payload)):
            return self._reject("bad_mac")
        now = self.clock_ns()
        if abs(now - ts) > self.window_ns or (
            ts < self._oldest_ns and time.monotonic_ns() < self._start_check_until
        ):
            return self._reject("stale")
        with self._lock:
            last = self._last.get((publisher, session))
            if last is not None and seq <= last[0]:
                self.counters["replayed"] += 1
                return None
            self._last[(publisher, session)] = (seq, now)
            self.counters["accepted"] += 1
            if now >= self._next_prune_ns:
                self._prune(now)
        return Opened(publisher, session, seq, ts, payload)

    def _reject(self, reason: str) -> None:
        with self._lock:
            self.counters[reason] += 1

    def _prune(self, now_ns: int) -> None:
        horizon = now_ns - 2 * self.window_ns
        for k in [k for k, (_, heard) in self._last.items() if heard < horizon]:
            del self._last[k]
        self._next_prune_ns = now_ns + self.window_ns

    def sessions(self) -> int:
        """Publisher sessions currently tracked."""
        return len(self._last)


def _parse(message: bytes) -> tuple[str, bytes, int, int, int, bytes, bytes] | None:
    if len(message) < 4 + _FIELDS.size + TAG_BYTES or message[:2] != MAGIC:
        return None
    if message[2] != AUTH_VERSION:
        return None
    n = message[3]
    start = 4 + n
    if n == 0 or len(message) < start + _FIELDS.size + TAG_BYTES:
        return None
    try:
        publisher = message[4:start].decode()
    except UnicodeDecodeError:
        return None
    session, seq, ts, length = _FIELDS.unpack_from(message, start)
    body = start + _FIELDS.size
    if body + length + TAG_BYTES != len(message):
        return None
    header = message[3:body]
    payload = message[body : body + length]
    return publisher, header, session, seq, ts, payload, message[body + length :]
