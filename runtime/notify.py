"""systemd notification (sd_notify(3)): READY, WATCHDOG, STATUS, STOPPING.

A no-op outside systemd (``NOTIFY_SOCKET`` unset). The watchdog interval comes from
``WATCHDOG_USEC`` (honouring ``WATCHDOG_PID``); the service pings at half of it, and only
while the pipeline is healthy.
"""

from __future__ import annotations

import os
import socket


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
