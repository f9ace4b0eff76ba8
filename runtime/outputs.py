"""Output writers: JSON lines (file, UDP), CSV, and TUM trajectories that evo reads.

Every writer takes :class:`~runtime.estimator.estimates.PairEstimate` lists, one call per
epoch. File writers can be reopened (SIGHUP, log rotation) and flush on close.
"""

from __future__ import annotations

import contextlib
import csv
import ipaddress
import json
import logging
import math
import os
import socket
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Protocol

from runtime.estimator.estimates import PairEstimate

log = logging.getLogger(__name__)

CSV_COLUMNS = (
    "t",
    "robot_i",
    "robot_j",
    "x",
    "y",
    "theta",
    *(f"cov_{a}{b}" for a in ("x", "y", "t") for b in ("x", "y", "t")),
    "stage",
    "quality",
    "degraded",
)


class Output(Protocol):
    def write(self, estimates: Sequence[PairEstimate]) -> None: ...
    def reopen(self) -> None: ...
    def close(self) -> None: ...


class _FileOutput:
    """A file opened for append (``truncate``: emptied first), reopened by :meth:`reopen`
    (after log rotation). A last line that a crash cut short is dropped when the file is
    opened for append, so the first new row does not join it."""

    def __init__(self, path: str | Path, truncate: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] = self._open("w" if truncate else "a")

    def _open(self, mode: str = "a") -> IO[str]:
        if mode == "a":
            _drop_cut_row(self.path)
        return open(self.path, mode, encoding="utf-8", newline="")

    def reopen(self) -> None:
        # a full disk: the close fails on the rows still buffered (their writes failed and
        # were counted) but closes the file all the same; the path is opened again anyway,
        # or the output would stay on the closed file until the next SIGHUP
        with contextlib.suppress(OSError):
            self._file.close()
        self.path.parent.mkdir(parents=True, exist_ok=True)  # a rotation may move the folder
        self._file = self._open()

    def close(self) -> None:
        self._file.flush()
        self._file.close()


class JsonLinesOutput(_FileOutput):
    """One JSON object per estimate and line."""

    def write(self, estimates: Sequence[PairEstimate]) -> None:
        for e in estimates:
            self._file.write(json.dumps(e.to_json(), allow_nan=False) + "\n")
        self._file.flush()


class CsvOutput(_FileOutput):
    """``t,robot_i,robot_j,x,y,theta`` plus covariance, stage, quality and degraded (0/1)
    columns."""

    def __init__(self, path: str | Path, truncate: bool = False) -> None:
        super().__init__(path, truncate)
        self._start()

    def reopen(self) -> None:
        super().reopen()
        self._start()

    def _start(self) -> None:
        """The header in a new file; a file with other columns (an older version's) is moved
        aside to ``<name>.N`` rather than given rows its header does not describe."""
        if self._file.tell() != 0:
            with open(self.path, encoding="utf-8", newline="") as f:
                header = next(csv.reader([f.readline()]), [])
            if tuple(header) == CSV_COLUMNS:
                self._writer = csv.writer(self._file)
                return
            self._file.close()
            n = 1
            while self.path.with_name(f"{self.path.name}.{n}").exists():
                n += 1
            aside = self.path.with_name(f"{self.path.name}.{n}")
            os.replace(self.path, aside)
            log.warning("%s has other columns: moved to %s, a new file begun", self.path, aside)
            self._file = self._open()
        self._writer = csv.writer(self._file)
        self._writer.writerow(CSV_COLUMNS)

    def write(self, estimates: Sequence[PairEstimate]) -> None:
        for e in estimates:
            self._writer.writerow(
                [
                    f"{e.t_s:.6f}",
                    e.robot_i,
                    e.robot_j,
                    f"{e.x_m:.6f}",
                    f"{e.y_m:.6f}",
                    f"{e.theta_rad:.6f}",
                    *(f"{c:.9g}" for c in e.covariance),
                    e.stage,
                    "|".join(e.quality),
                    int(e.degraded),
                ]
            )
        self._file.flush()  # as the other file outputs: a killed service loses no row


def tum_stem(robot_i: str, robot_j: str) -> str:
    """The name of T_i_j's TUM files before ``.<stage>.tum``."""
    return f"T_{robot_i}_{robot_j}"


class TumOutput:
    """One TUM file per (robot_i, robot_j, stage): ``t x y z qx qy qz qw`` (evo's format).

    evo needs strictly increasing, finite timestamps in a file. A row not later than the
    file's last one (a fleet member that changed hubs) and a non-finite row are left out and
    counted (``skipped``). ``relpose run`` stamps with the host's monotonic clock, seconds
    since its boot, so a file holds one boot: it begins with ``# boot_id <id>`` (a comment to
    evo; ``boot_id`` defaults to :func:`host_boot_id`). A run appends to the newest file of
    its key only if that file is empty, or this boot's with its last time before the first
    new row; otherwise (another boot's, an older file without the line, or times that would
    not increase) it writes ``T_i_j.<stage>.1.tum`` (``.2``, ...) next to it.
    """

    def __init__(
        self,
        directory: str | Path,
        stages: Iterable[str] | None = None,
        boot_id: str | None = None,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.stages = None if stages is None else set(stages)
        self._boot_line = f"# boot_id {boot_id or host_boot_id()}\n"
        self._files: dict[tuple[str, str, str], IO[str]] = {}
        self._paths: dict[tuple[str, str, str], Path] = {}  # this run's file of each key
        self._last_t: dict[tuple[str, str, str], float] = {}
        self.skipped = 0

    def path_for(self, robot_i: str, robot_j: str, stage: str) -> Path:
        return self.directory / f"{tum_stem(robot_i, robot_j)}.{stage}.tum"

    def _open(self, key: tuple[str, str, str], t_s: float) -> IO[str]:
        self.directory.mkdir(parents=True, exist_ok=True)  # moved away by a rotation
        path = self._paths.get(key)
        if path is None:  # this run's first row of the key: after the newest file, if later
            base = self.path_for(*key)

            def numbered(n: int) -> Path:
                return base if n == 0 else base.with_name(f"{base.name[: -len('.tum')]}.{n}.tum")

            n = 0
            while numbered(n + 1).exists():
                n += 1
            _drop_cut_row(numbered(n))  # its last whole row, not a cut one, decides
            last = _last_time(numbered(n))
            ours = _first_line(numbered(n)) in ("", self._boot_line)  # empty, or this boot's
            path = numbered(n if ours and (last is None or last < t_s) else n + 1)
            self._paths[key] = path
        _drop_cut_row(path)
        f = open(path, "a", encoding="utf-8")
        if not f.tell():  # a new file (or one a rotation moved away): the boot of its times
            f.write(self._boot_line)
        return f

    def write(self, estimates: Sequence[PairEstimate]) -> None:
        for e in estimates:
            if self.stages is not None and e.stage not in self.stages:
                continue
            key = (e.robot_i, e.robot_j, e.stage)
            t = float(f"{e.t_s:.6f}")  # as written: two rows 0.4 µs apart would read equal
            finite = all(map(math.isfinite, (t, e.x_m, e.y_m, e.theta_rad)))
            if not finite or t <= self._last_t.get(key, -math.inf):
                self.skipped += 1
                continue
            f = self._files.get(key)
            if f is None:
                f = self._files[key] = self._open(key, t)
            qz, qw = math.sin(e.theta_rad / 2), math.cos(e.theta_rad / 2)
            f.write(f"{t:.6f} {e.x_m:.6f} {e.y_m:.6f} 0 0 0 {qz:.9f} {qw:.9f}\n")
            self._last_t[key] = t
        for f in self._files.values():
            f.flush()

    def reopen(self) -> None:
        # as _FileOutput.reopen: a close that a full disk fails still closes its file; every
        # key is opened again at its next row all the same
        with contextlib.suppress(OSError):
            self.close()

    def close(self) -> None:
        """Close every file, also after one whose close failed (a full disk: that file is
        closed all the same); then raise the first failure."""
        failure: OSError | None = None
        for f in self._files.values():
            try:
                f.close()
            except OSError as exc:
                failure = failure or exc
        self._files.clear()
        if failure is not None:
            raise failure


def _drop_cut_row(path: Path) -> None:
    """Truncate a row a crash cut short (no newline at the end), which evo cannot read."""
    try:
        with open(path, "r+b") as f:
            end = f.seek(0, 2)
            if not end:
                return
            start = max(0, end - 4096)
            f.seek(start)
            tail = f.read()
            if tail.endswith(b"\n"):
                return
            cut = tail.rfind(b"\n")
            f.truncate(start + cut + 1 if cut >= 0 else (0 if start == 0 else end))
    except FileNotFoundError:
        return


def host_boot_id() -> str:
    """The id of this boot of the host (Linux), ``unknown`` where there is none."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return "unknown"


def _first_line(path: Path) -> str:
    """The first line of a file with its newline; "" for an empty file or none."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.readline()
    except FileNotFoundError:
        return ""


def _last_time(path: Path) -> float | None:
    """The timestamp of the last row of a TUM file, or None (no file, no row)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, 2) - 4096))
            lines = f.read().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            return float(line.split(maxsplit=1)[0])
        except (IndexError, ValueError):  # empty, the boot_id comment, or a line cut by a kill
            continue
    return None


class UdpOutput:
    """One JSON datagram per write: ``{"estimates": [...]}`` to host:port (localhost default);
    ``relpose run`` writes each stage of an epoch as soon as it is computed.

    A datagram that would exceed ``max_datagram`` bytes is split into several: by default
    60 000 to a loopback address, and 1472 (an Ethernet MTU less the IP and UDP headers) to
    any other, where a datagram in IP fragments is lost whole with any one of them (Wi-Fi).
    A broadcast address is a destination like any other (the socket has ``SO_BROADCAST``).
    The destination is checked and resolved once here (:func:`udp_destination`), so a send
    can only fail with an ``OSError`` (nobody listening, buffer full: the socket never
    blocks), which is counted in ``dropped``.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 27183, max_datagram: int | None = None):
        self.address = udp_destination(host, port)
        if max_datagram is None:
            loopback = ipaddress.ip_address(self.address[0]).is_loopback
            max_datagram = 60000 if loopback else 1472
        self.max_datagram = max_datagram
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # a broadcast destination (255.255.255.255, a subnet's) is refused without it (EACCES)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self._sock.setblocking(False)
        self.dropped = 0

    def write(self, estimates: Sequence[PairEstimate]) -> None:
        if not estimates:
            return
        items = [e.to_json() for e in estimates]
        chunks = [items]
        while chunks:
            part = chunks.pop(0)
            data = json.dumps({"estimates": part}, allow_nan=False).encode()
            if len(data) > self.max_datagram and len(part) > 1:
                half = len(part) // 2
                chunks[:0] = [part[:half], part[half:]]
                continue
            try:
                self._sock.sendto(data, self.address)
            except OSError:
                self.dropped += 1  # nobody listening, buffer full: never block the pipeline

    def reopen(self) -> None:
        pass

    def close(self) -> None:
        self._sock.close()


def udp_destination(host: str, port: int) -> tuple[str, int]:
    """The IPv4 socket address of ``host:port``; ``ValueError`` for a port outside 1-65535 or
    a host that does not resolve."""
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ValueError(f"UDP port must be an integer in 1-65535, got {port!r}")
    if not isinstance(host, str) or not host:
        raise ValueError(f"UDP host must be a non-empty string, got {host!r}")
    try:
        info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as exc:
        raise ValueError(f"UDP host {host!r} does not resolve to an IPv4 address: {exc}") from None
    address = info[0][4]
    return str(address[0]), int(address[1])
