"""systemd notification (sd_notify(3)): READY, WATCHDOG, STATUS, STOPPING.

A no-op outside systemd (``NOTIFY_SOCKET`` unset). The watchdog interval comes from
``WATCHDOG_USEC`` (honouring ``WATCHDOG_PID``); the service pings at half of it, and only
while the pipeline is healthy.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable

# a READY=1 or WATCHDOG=1 the notify socket refused (its queue full) is sent again this later
RETRY_S = 0.1


class Notifier:
    """Sends notify datagrams to ``$NOTIFY_SOCKET`` (abstract names start with ``@``)."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self._address = "\0" + address[1:] if address.startswith("@") else address
        self._sock: socket.socket | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ours = not pid or pid == str(os.getpid())
        self.watchdog_interval_s: float | None = (
            int(usec) / 1e6 / 2 if usec.isdigit() and int(usec) > 0 and ours else None
        )

    @property
    def enabled(self) -> bool:
        return bool(self._address)

    def notify(self, *states: str) -> bool:
        """Send ``states`` in one datagram; return whether anything was sent."""
        if not self._address:
            return False
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)  # a supervisor that does not read never stalls us
        try:
            self._sock.sendto("\n".join(states).encode(), self._address)
        except OSError:  # no listener, or its queue is full (BlockingIOError): dropped
            return False
        return True

    def ready(self, status: str) -> bool:
        return self.notify("READY=1", f"STATUS={status}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, status: str) -> bool:
        return self.notify(f"STATUS={status}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class Heartbeat:
    """READY=1 once, and WATCHDOG=1 every watchdog interval while healthy, over ``notifier``
    (the caller decides whether pings wait for READY: the service's do not, a fleet member's do).

    A datagram the notify socket refused (systemd's queue full at boot) is sent again
    ``RETRY_S`` later, not on every turn of the caller's loop: a READY never sent has systemd
    kill the unit at ``TimeoutStartSec``, a WATCHDOG missed at ``WatchdogSec``. Outside
    systemd READY counts as sent. Times are the caller's monotonic nanoseconds.
    """

    def __init__(self, notifier: Notifier) -> None:
        self.notifier = notifier
        self.ready_sent = False
        self._last_ping_ns: int | None = None
        self._retry_ns = 0  # nothing is sent before this (one was refused)

    def ready(self, now_ns: int, status: str) -> bool:
        """Send READY=1 with ``status`` unless it went out; return whether it has."""
        if not self.ready_sent and now_ns >= self._retry_ns:
            self.ready_sent = self.notifier.ready(status) or not self.notifier.enabled
            if not self.ready_sent:
                self._retry_ns = now_ns + int(RETRY_S * 1e9)
        return self.ready_sent

    def watchdog(self, now_ns: int, healthy: Callable[[int], bool]) -> None:
        """Send WATCHDOG=1 if an interval has passed since the last one and ``healthy(now_ns)``."""
        interval = self.notifier.watchdog_interval_s
        if not interval or now_ns < self._retry_ns:
            return
        if self._last_ping_ns is not None and now_ns - self._last_ping_ns < interval * 1e9:
            return
        if not healthy(now_ns):
            return
        if self.notifier.watchdog():
            self._last_ping_ns = now_ns
        else:
            self._retry_ns = now_ns + int(RETRY_S * 1e9)
