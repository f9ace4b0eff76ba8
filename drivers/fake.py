"""Pty-backed fake serial devices: bytes in, bytes out, unplug and replug.

The fake owns the master side of a pseudo-terminal; a driver opens the slave path exactly like
a real tty (field-practice.md 1.4), with termios, ``select()``, exclusive locks and real
disconnect errors. Closing the master simulates pulling the USB cable; :meth:`replug` creates a
new pty and re-points the optional stable symlink (the ``/dev/serial/by-id/...`` analogue) at
it. The device is protocol-agnostic: a fake LinkTrack node plays encoder output or a
recording, a fake autopilot or wheel board writes its own bytes and reads commands.
"""

from __future__ import annotations

import errno
import math
import os
import pty
import select
import threading
import time
import tty
from collections.abc import Iterable
from pathlib import Path


class FakeSerialDevice:
    """A fake device behind a pty; ``path`` is what a driver opens.

    ``path`` is the stable symlink ``link_path`` when given (removed on :meth:`unplug`,
    re-pointed on :meth:`replug`), else the pty slave path (a new one after each replug, like
    a ``cdc_acm`` device that comes back as ``ttyACM1``).
    """

    def __init__(self, link_path: str | os.PathLike[str] | None = None) -> None:
        self._link = Path(link_path) if link_path is not None else None
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_path = ""
        self.plugged = False
        self.dropped_chunks = 0  # chunks play() lost to a host that stopped reading
        self._plug()

    @property
    def path(self) -> str:
        """The path a driver opens (stable symlink or current pty slave)."""
        return str(self._link) if self._link is not None else self.slave_path

    def _plug(self) -> None:
        master, slave = pty.openpty()
        try:
            tty.setraw(slave)  # raw: no echo, no CR/LF translation
            os.set_blocking(master, False)
            self.slave_path = os.ttyname(slave)
            if self._link is not None:
                tmp = self._link.with_name(self._link.name + ".tmp")
                tmp.unlink(missing_ok=True)
                tmp.symlink_to(self.slave_path)
                os.replace(tmp, self._link)  # atomic re-point
        except BaseException:  # e.g. the link's folder is gone: no pty left open
            os.close(master)
            os.close(slave)
            raise
        # The fake keeps the slave open itself so the master never sees a hang-up while the
        # driver closes and reopens; it never reads from it.
        self._master, self._slave = master, slave
        self.plugged = True

    def _require_master(self) -> int:
        if self._master is None:
            raise OSError(errno.ENODEV, "fake device is unplugged")
        return self._master

    def write(self, data: bytes, timeout_s: float = 5.0) -> None:
        """Send bytes device-to-host; raises ``TimeoutError`` if the host stops draining the
        pty for ``timeout_s`` and ``OSError`` when unplugged."""
        view = memoryview(data)
        deadline = time.monotonic() + timeout_s
        with self._lock:
            master = self._require_master()
            while view:
                try:
                    written = os.write(master, view)
                    view = view[written:]
                    continue
                except BlockingIOError:
                    pass
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"fake device {self.path}: host not reading, {len(view)} bytes unsent"
                    )
                select.select([], [master], [], min(remaining, 0.05))

    def read(self, max_bytes: int, timeout_s: float) -> bytes:
        """Host-to-device bytes (commands written by the driver); ``b""`` on timeout,
        ``OSError`` when unplugged."""
        master = self._require_master()
        ready, _, _ = select.select([master], [], [], timeout_s)
        if not ready:
            return b""
        try:
            return os.read(master, max_bytes)
        except (BlockingIOError, OSError):
            return b""

    def play(
        self,
        chunks: Iterable[tuple[int, bytes]],
        speed: float = 1.0,
        *,
        drop_while_unplugged: bool = False,
        start_s: float | None = None,
        stall_s: float = 0.5,
        stop: threading.Event | None = None,
    ) -> int:
        """Write ``(time_ns, data)`` chunks with their original spacing divided by ``speed``
        (``math.inf``: as fast as the host drains the pty); returns the bytes written.

        The first chunk is due at ``start_s`` (``time.monotonic()`` seconds; default now):
        devices given one start keep their relative timing however late their threads run.
        With ``drop_while_unplugged`` the device behaves as real hardware, which does not wait
        for the host: the chunks due while it is unplugged are lost and playback goes on after
        :meth:`replug`, and a chunk the host leaves undrained for ``stall_s`` (a full pty
        buffer: nobody reading, e.g. a killed service) is lost too (``dropped_chunks``), and
        after such a stall so is every chunk already ``stall_s`` overdue when its turn comes
        (the hardware sent it meanwhile, and the host's buffer overran), so that a slow host's
        backlog stays bounded; a player thread merely late (a busy host) loses nothing.
        ``stop`` set ends the playback, also during the wait for a chunk."""
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        if start_s is None:
            start_s = time.monotonic()
        first_ns: int | None = None
        total = 0
        stalled = False  # a write timed out: the pty was full, nobody drained it
        for time_ns, data in chunks:
            if first_ns is None:
                first_ns = time_ns
            if not math.isinf(speed):
                due_s = start_s + (time_ns - first_ns) / 1e9 / speed
                delay_s = due_s - time.monotonic()
                if delay_s > 0:
                    if stop is None:
                        time.sleep(delay_s)
                    elif stop.wait(delay_s):
                        break
                    stalled = False
                elif stalled and -delay_s > stall_s and data:
                    self.dropped_chunks += 1
                    continue
                else:
                    stalled = False  # back on time
            if stop is not None and stop.is_set():
                break
            if drop_while_unplugged and not self.plugged:
                continue
            try:
                self.write(data, timeout_s=stall_s if drop_while_unplugged else 5.0)
            except TimeoutError:
                if not drop_while_unplugged:
                    raise
                self.dropped_chunks += 1
                stalled = True
                continue
            except OSError:
                if drop_while_unplugged and not self.plugged:
                    continue
                raise
            total += len(data)
        return total

    def unplug(self) -> None:
        """Pull the cable: close the pty (the driver's reads fail) and remove the symlink."""
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    os.close(fd)
            self._master = self._slave = None
            self.plugged = False
            if self._link is not None:
                self._link.unlink(missing_ok=True)

    def replug(self) -> None:
        """Plug back in: a new pty, and the symlink (if any) pointing at it."""
        with self._lock:
            if self.plugged:
                raise RuntimeError(f"fake device {self.path} is already plugged in")
            self._plug()

    def close(self) -> None:
        """Unplug for good (idempotent)."""
        if self.plugged:
            self.unplug()

    def __enter__(self) -> FakeSerialDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
